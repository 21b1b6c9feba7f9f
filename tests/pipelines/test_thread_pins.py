"""The stages' library thread pools run one thread in every node, in every run of a process.

OpenBLAS ignores a thread count set from a thread other than the main one once the main thread has
set it, so the second threaded run of one process (the first one restored the counts at its end) ran
BLAS on every core and moved scores by 1e-10. Each check runs in a fresh interpreter: the pins are
process state.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

PROBE = textwrap.dedent("""
    import json
    import numpy, scipy.linalg  # numpy's and SciPy's OpenBLAS, as the stages load them
    from threadpoolctl import threadpool_info
    from bopbench.pipelines.scheduling import Executor
    from bopbench.pipelines.threads import pin_threads

    def node():
        pin_threads()  # what every node does first
        return {"threads": sorted({i["filepath"]: i["num_threads"] for i in threadpool_info()}.items())}

    seen = []
    for run in range(3):
        with Executor(threads=2, progress=False) as ex:
            out = ex.run({f"nms-{run}{i}": (node,) for i in range(4)})
        seen.append([v["threads"] for v in out.values()])
    after = sorted({i["filepath"]: i["num_threads"] for i in threadpool_info()}.items())
    print(json.dumps({"seen": seen, "after": after}))
""")


def _probe(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_every_node_of_every_threaded_run_in_one_process_runs_one_library_thread():
    import json

    proc = _probe(PROBE)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    blas = [lib for lib, _ in got["after"] if "blas" in lib]
    assert len(blas) >= 2, got["after"]  # numpy's and SciPy's own OpenBLAS are both limited
    for run, nodes in enumerate(got["seen"]):
        for threads in nodes:
            assert all(n == 1 for _, n in threads), (run, threads)
    # the process's own counts are given back after each run (the driver's BLAS is not left pinned)
    assert {n for lib, n in got["after"] if "blas" in lib} == {_default_blas_threads()}


def _default_blas_threads() -> int:
    proc = _probe("import numpy, scipy.linalg\nfrom threadpoolctl import threadpool_info\n"
                  "print(max(i['num_threads'] for i in threadpool_info() if 'blas' in i['internal_api']))")
    return int(proc.stdout.strip())


def test_a_pin_that_does_not_take_raises_naming_the_library():
    code = textwrap.dedent("""
        import numpy, scipy.linalg
        from concurrent.futures import ThreadPoolExecutor
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1).restore_original_limits()  # the main thread sets the count once
        from bopbench.pipelines.threads import pin_threads
        with ThreadPoolExecutor(1) as pool:
            try:
                pool.submit(pin_threads).result()
            except RuntimeError as exc:
                print("raised:", exc)
    """)
    proc = _probe(code)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if _default_blas_threads() == 1:  # a one-core machine: every count is 1 already
        return
    assert "raised: could not limit" in proc.stdout and "openblas" in proc.stdout.lower(), proc.stdout
    assert "main thread" in proc.stdout
