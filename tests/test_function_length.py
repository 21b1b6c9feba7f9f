"""Functions a reader can hold in mind: no function in stages/, pipelines/, evaluation/ or
reports/ longer than :data:`MAX_LINES` lines of code, unless a reason is written beside it (a
``# long function: <why>`` comment on its ``def`` line or the line above).

``python tests/test_function_length.py`` lists every function over the limit with its length
and its reason (or "NO REASON").
"""
from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("stages", "pipelines", "evaluation", "reports")
MAX_LINES = 60
MARK = "# long function:"


def code_lines(source: str, node: ast.AST) -> int:
    """Lines of ``node`` holding code: not blank, not only a comment, not its docstring."""
    lines = source.splitlines()[node.lineno - 1: node.end_lineno]
    doc = set()
    body = getattr(node, "body", [])
    if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
            and isinstance(body[0].value.value, str):
        doc = set(range(body[0].lineno, body[0].end_lineno + 1))
    comment_only = set()
    for tok in tokenize.generate_tokens(io.StringIO("\n".join(lines) + "\n").readline):
        if tok.type == tokenize.COMMENT and not tok.line[:tok.start[1]].strip():
            comment_only.add(tok.start[0] + node.lineno - 1)
    return sum(1 for i, text in enumerate(lines, node.lineno)
               if text.strip() and i not in doc and i not in comment_only)


def reason(source: str, node: ast.AST) -> str | None:
    """The ``# long function:`` reason on the def line or the line above (decorators included)."""
    lines = source.splitlines()
    first = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
    for i in (node.lineno, first - 1):
        if 1 <= i <= len(lines) and MARK in lines[i - 1]:
            return lines[i - 1].split(MARK, 1)[1].strip() or None
    return None


def long_functions(root: Path = ROOT, max_lines: int = MAX_LINES) -> list[tuple[str, int, str | None]]:
    """``[(path:line name, code lines, reason or None)]`` of the functions over ``max_lines``."""
    out = []
    for folder in FOLDERS:
        for path in sorted((root / folder).rglob("*.py")):
            source = path.read_text(encoding="utf-8")
            for node in ast.walk(ast.parse(source)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = code_lines(source, node)
                    if n > max_lines:
                        out.append((f"{path.relative_to(root)}:{node.lineno} {node.name}", n, reason(source, node)))
    return out


def test_code_lines_counts_code_only():
    src = 'def f(x):\n    """Doc\n    more."""\n    # a comment\n\n    y = x  # trailing\n    return y\n'
    assert code_lines(src, ast.parse(src).body[0]) == 3
    long_src = "def g():\n" + "    x = 1\n" * 61
    tree = ast.parse(long_src)
    assert code_lines(long_src, tree.body[0]) == 62 and reason(long_src, tree.body[0]) is None
    marked = "# long function: one table\n" + long_src
    assert reason(marked, ast.parse(marked).body[0]) == "one table"


def test_no_long_function_without_a_reason():
    bare = [f"{where} ({n} lines)" for where, n, why in long_functions() if not why]
    assert not bare, ("functions over %d lines of code without a '%s <why>' comment beside them "
                      "(split them into named steps, or say why not): %s" % (MAX_LINES, MARK, "; ".join(bare)))


if __name__ == "__main__":
    for where, n, why in long_functions():
        print(f"{n:4d}  {where}  —  {why or 'NO REASON'}")
