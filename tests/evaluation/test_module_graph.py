"""The layering: every package imports only what the layout table of docs/index.md allows (DESIGN's table:
``core <- datasets <- stages <- pipelines``; evaluation and reports never import stages or pipelines), dask and
mlflow stay in their modules, and the evaluation package's modules import each other without cycles
(function-level imports included everywhere: a lazy import hides a dependency from Python, not from a reader)."""
import ast
from pathlib import Path

import bopbench.evaluation as ev

PKG = Path(ev.__file__).parent


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 and node.module:
                out.add(node.module.split(".")[0])
            elif node.level == 1:
                out |= {a.name for a in node.names}
            elif (node.module or "").startswith("bopbench.evaluation."):
                out.add(node.module.split(".")[2])
    return out


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_no_import_cycles():
    mods = {p.stem for p in PKG.glob("*.py") if p.stem != "__init__"}
    graph = {m: _imports(PKG / f"{m}.py") & mods for m in mods}
    assert graph["vsd_render"] >= {"vsd"} and "vsd_render" not in graph["pose_error"]
    assert _cycle(graph) is None, _cycle(graph)


def test_cycle_finder_finds_one():
    assert _cycle({"a": {"b"}, "b": {"a"}}) in (["a", "b", "a"], ["b", "a", "b"])
    assert _cycle({"a": {"b"}, "b": set()}) is None


# -- the layering of the whole tree (docs/index.md's table) ------------------------------------------

ROOT = PKG.parent
TABLE = ROOT / "docs" / "index.md"
THIRD_PARTY_OWNERS = {"dask": {"pipelines/scheduling.py"}, "distributed": {"pipelines/scheduling.py"},
                      "mlflow": {"pipelines/*", "reports/runs.py"}}
"""Who may import a third-party package the layering confines (DESIGN: dask in one module; mlflow written by
pipelines/, read by reports/ through one module)."""


def layering_table(text: str) -> dict[str, set[str]]:
    """``{package: the bopbench packages it may import}`` from the docs' layout table (``core/ | ... | core,
    datasets (types)``): ``everything`` = every package; ``datasets (types)`` = only ``datasets.types``."""
    rows = [r.strip().strip("|").split("|") for r in text.splitlines() if r.startswith("| `")]
    pkgs = {r[0].strip().strip("`/") for r in rows}
    out = {}
    for r in rows:
        name, allowed = r[0].strip().strip("`/"), r[-1].strip()
        if allowed == "everything":
            out[name] = set(pkgs)
            continue
        parts = {a.strip() for a in allowed.split(",")}
        out[name] = {name} | {a.replace(" (types)", ".types") for a in parts if a.split(" ")[0] in pkgs}
    return out


def bopbench_imports(path: Path, package: str) -> set[str]:
    """The bopbench modules ``path`` imports (function-level included), as ``pkg`` or ``pkg.module``."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [f"bopbench.{package}"] if node.level else [node.module or ""]
        out |= {".".join(n.split(".")[1:3]) for n in names if n.startswith("bopbench.")}
    return out


def third_party_imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.add(node.module.split(".")[0])
    return out


def _allowed(module: str, allowed: set[str]) -> bool:
    return module.split(".")[0] in allowed or module in allowed


def _owned(rel: str, owners: set[str]) -> bool:
    return any(rel == o or (o.endswith("/*") and rel.startswith(o[:-1])) for o in owners)


def test_the_table_is_read_as_written():
    table = layering_table(TABLE.read_text())
    assert set(table) == {"core", "datasets", "stages", "pipelines", "evaluation", "reports"}
    assert table["core"] == {"core"} and table["stages"] == {"stages", "core", "datasets.types"}
    assert table["pipelines"] == set(table) and table["reports"] == {"reports", "core", "datasets", "evaluation"}


def test_every_package_imports_only_what_the_table_allows():
    table = layering_table(TABLE.read_text())
    bad = []
    for package, allowed in sorted(table.items()):
        for path in sorted((ROOT / package).rglob("*.py")):
            for mod in sorted(bopbench_imports(path, package)):
                if not _allowed(mod, allowed):
                    bad.append(f"{path.relative_to(ROOT)} imports bopbench.{mod}")
    assert not bad, "imports against the layering table of docs/index.md: " + "; ".join(bad)


def test_dask_and_mlflow_stay_where_they_belong():
    bad = []
    for package in ("core", "datasets", "stages", "pipelines", "evaluation", "reports"):
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            for lib in sorted(third_party_imports(path) & set(THIRD_PARTY_OWNERS)):
                if not _owned(rel, THIRD_PARTY_OWNERS[lib]):
                    bad.append(f"{rel} imports {lib}")
    assert not bad, bad


def test_the_checks_catch_a_wrong_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from bopbench.pipelines.run import run_benchmark\n    import mlflow\n")
    table = layering_table(TABLE.read_text())
    assert bopbench_imports(f, "stages") == {"pipelines.run"} and not _allowed("pipelines.run", table["stages"])
    assert not _allowed("datasets.bop", table["stages"]) and _allowed("datasets.types", table["stages"])
    assert "mlflow" in third_party_imports(f) and not _owned("reports/page.py", THIRD_PARTY_OWNERS["mlflow"])
