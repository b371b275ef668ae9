"""One source per rule, where a test can see it: keys are built and split only in keys.py.

The scan reads every module of the package and the simulator (syntax trees, docstrings left out) for what
building or splitting a key looks like: a string with a key segment (``.../robot/...``,
``ubswarm/...``), an f-string that starts from a ``prefix``, a ``split("/")`` or
``rsplit("/")``.  A module that must do so for now is listed in ``PENDING`` with why, and a
line that splits something else (a URL, an endpoint) in ``NOT_KEYS``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("ubswarm_mesh", "sim")
HOME = {"ubswarm_mesh/keys.py", "ubswarm_mesh/names.py"}  # where keys are built and names checked
SEGMENT = re.compile(r"(^|/)(robot|mission|alive|client|auction|claim|round)/|^ubswarm/")

# Modules of other branches' work, still building keys by hand: each goes when its owner
# moves it onto keys.py (a module that no longer needs its entry may keep it until then).
PENDING = {
    "ubswarm_mesh/mesh/proxy.py": "the proxy's queryable, drop labels and liveliness ids (core)",
    "ubswarm_mesh/mesh/exchange.py": "the proxy's network side: drop labels and liveliness ids (core)",
    "ubswarm_mesh/mesh/supervisor.py": "liveliness ids and a claim's writer (core)",
    "ubswarm_mesh/mesh/control.py": "liveliness ids (core)",
    "ubswarm_mesh/mesh/halclient.py": "liveliness ids (core)",
    "ubswarm_mesh/dashboard/server.py": "catch-up selectors, liveliness ids, _belongs (dashboard)",
    "ubswarm_mesh/bench/failover.py": "its subscription and status filter (perf)",
    "ubswarm_mesh/foxglove/translate.py": "a liveliness token's id (foxglove)",
}
# Lines that split or spell something else than a key: (module, a piece of the line, why).
NOT_KEYS = [
    ("ubswarm_mesh/wire/jsonschema.py", '"$id": f"ubswarm/{type_name}"', "a JSON-schema $id names a schema"),
    ("ubswarm_mesh/kb/loader.py", 'rest.split("/", 1)', "a board's socket:// URL"),
    ("ubswarm_mesh/mesh/connect.py", '.split("/", 1)[-1]', "a Zenoh endpoint, tcp/<host>:<port>"),
]


def _exempt(rel: str, line: str) -> bool:
    return any(rel == m and piece in line for m, piece, _ in NOT_KEYS)


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _text(node: ast.JoinedStr) -> str:
    return "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)


def offences(path: Path, base: Path = ROOT) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    docs = _docstrings(tree)
    inner = {id(v) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for v in n.values}
    found = []
    for node in ast.walk(tree):
        where = f"{path.relative_to(base)}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs | inner:
            if SEGMENT.search(node.value):
                found.append(f"{where}: {node.value!r}")
        elif isinstance(node, ast.JoinedStr):
            first = node.values[0] if node.values else None
            starts_at_prefix = (isinstance(first, ast.FormattedValue) and isinstance(first.value, ast.Attribute)
                                and first.value.attr == "prefix")
            if starts_at_prefix or SEGMENT.search(_text(node)):
                found.append(f"{where}: f{_text(node)!r}")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("split", "rsplit")
              and node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value == "/"):
            found.append(f"{where}: {node.func.attr}('/')")
    return found


def test_keys_are_built_and_split_only_in_keys_py():
    bad = []
    for path in sorted(p for d in SCANNED for p in (ROOT / d).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in HOME or rel in PENDING:
            continue
        lines = path.read_text().splitlines()
        bad += [o for o in offences(path) if not _exempt(rel, lines[int(o.split(":")[1]) - 1])]
    assert not bad, "build and split keys with ubswarm_mesh.keys:\n" + "\n".join(bad)


def test_the_scan_sees_a_key_built_by_hand(tmp_path):
    f = tmp_path / "x.py"
    f.write_text('"""robot/R1/status in a docstring is prose."""\n'
                 'def k(keys, rid, key):\n'
                 '    a = f"{keys.prefix}/robot/{rid}/status"\n'
                 '    b = "ubswarm/demo/alive/*"\n'
                 '    return key.rsplit("/", 1)[-1]\n')
    assert [o.split(": ", 1)[1] for o in offences(f, tmp_path)] == [
        "f'{}/robot/{}/status'", "'ubswarm/demo/alive/*'", "rsplit('/')"]
