"""The cache shared by several processes: writing the same entries at once never leaves a torn entry.

Two processes start at the same instant and write the same 60 keys, each with its own values (so a
value of one with the other's metadata would show); every entry is then intact (its value is the one
its metadata records), whole (one writer's arrays), and ``bopbench cache verify`` finds nothing bad.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np

from bopbench.pipelines.cache import Cache
from bopbench.pipelines.cli import main

N_KEYS = 60
WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from bopbench.pipelines.cache import Cache

    root, who, start = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    cache = Cache(root)
    while time.time() < start:
        time.sleep(0.001)
    for i in range({n}):
        key = f"matching-{{i:064x}}"
        arrays = {{"who": np.array(who), "v": np.full(200_000, who * 1000 + i, np.float64)}}
        if i % 2:  # the two ways a node stores its entry
            cache.put(key, arrays, {{"key": key, "stage": "matching", "ok": True, "who": who}})
        else:
            cache.put_arrays(key, arrays)
            cache.put(key, None, {{"key": key, "stage": "matching", "ok": True, "who": who}})
""").format(n=N_KEYS)


def test_two_processes_writing_the_same_entries(tmp_path, capsys):
    root = tmp_path / "shared-cache"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    start = time.time() + 3.0  # both import first, then write at once
    procs = [subprocess.Popen([sys.executable, str(script), str(root), str(who), str(start)],
                              stderr=subprocess.PIPE, text=True) for who in (1, 2)]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    cache = Cache(root)
    keys = cache.keys()
    assert len(keys) == N_KEYS
    for key in keys:
        assert cache.problem(key) is None
        v, meta = cache.arrays(key), cache.meta(key)
        who = int(v["who"])
        assert meta["who"] == who  # the metadata of the writer whose value it is
        i = int(key.split("-")[1], 16)
        np.testing.assert_array_equal(v["v"], np.full(200_000, who * 1000 + i, np.float64))
    report = cache.verify()
    assert report["bad"] == {} and report["orphans"] == []
    assert main(["cache", "verify", "--cache", str(root)]) == 0
    assert f"{N_KEYS} entries checked, 0 bad, 0 orphan" in capsys.readouterr().out
    assert "locks" not in "".join(cache.info())  # the lock files are no stage
