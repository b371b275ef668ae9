"""The library and the simulator import in one direction (docs/design.md "Packages").

``ubswarm_sim`` (``sim/``) uses the library but never its CLI; the library
reaches the simulator only through entry points, and from the command and
bench modules that run it (``ubswarm_mesh/cli/``, ``ubswarm_mesh/bench/``).
Checked on the source: every import statement, and every
``importlib.import_module`` / ``__import__`` of a literal name.
"""

from __future__ import annotations

import ast
from importlib.metadata import entry_points
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIM_RUNNERS = ("ubswarm_mesh/cli/", "ubswarm_mesh/bench/")  # the only library modules that run the simulator


def imported(path: Path, package: str) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved against ``package``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    parts = package.split(".")
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([*parts[: len(parts) - node.level + 1], *([base] if base else [])])
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            out.add(node.args[0].value)
    return out


def modules(folder: str, package: str) -> list[tuple[Path, str]]:
    """(file, the package it is in) for every module under ``folder``."""
    found = []
    for f in sorted((ROOT / folder).rglob("*.py")):
        rel = f.relative_to(ROOT / folder).with_suffix("")
        found.append((f, ".".join([package, *rel.parts[:-1]])))
    return found


def test_the_simulator_never_imports_the_cli() -> None:
    bad = {f"{f.relative_to(ROOT)} imports {name}" for f, pkg in modules("sim", "ubswarm_sim")
           for name in imported(f, pkg) if name == "ubswarm_mesh.cli" or name.startswith("ubswarm_mesh.cli.")}
    assert not bad, sorted(bad)


def test_the_library_imports_the_simulator_only_in_the_commands_that_run_it() -> None:
    users = set()
    for f, pkg in modules("ubswarm_mesh", "ubswarm_mesh"):
        rel = f.relative_to(ROOT).as_posix()
        if any(n == "ubswarm_sim" or n.startswith("ubswarm_sim.") for n in imported(f, pkg)):
            users.add(rel)
    assert users, "the commands that run the simulator import it: the check must see them"
    assert {u for u in users if not u.startswith(SIM_RUNNERS)} == set()


def test_the_check_sees_relative_and_dynamic_imports(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("from ..cli.main import UsageError\nimport importlib\nimportlib.import_module('ubswarm_sim.run')\n")
    assert {"ubswarm_mesh.cli.main", "ubswarm_mesh.cli.main.UsageError", "ubswarm_sim.run"} <= imported(
        f, "ubswarm_mesh.mesh")


def test_the_simulators_entry_points_load() -> None:
    groups = {"ubswarm_mesh.hal": {"sim"}, "ubswarm.behaviours": {"rescue.search", "rescue.detect", "rescue.grip",
                                                                  "rescue.pull", "explore"}}
    for group, names in groups.items():
        eps = {ep.name: ep for ep in entry_points(group=group)}
        assert names <= set(eps), (group, sorted(eps))
        for n in names:
            assert eps[n].value.startswith("ubswarm_sim.") and callable(eps[n].load())
