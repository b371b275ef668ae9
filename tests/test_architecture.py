"""The import contracts of .importlinter hold: the layers, and no import circle.

Each contract is checked by import-linter on the installed package's real import graph
(every ``import`` statement, also those inside functions).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint(config: Path, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(sys.argv[1], no_cache=True, no_logo=True))"
    return subprocess.run([sys.executable, "-c", code, str(config)], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_the_import_contracts_hold():
    res = _lint(ROOT / ".importlinter")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout and "BROKEN" not in res.stdout, res.stdout


def test_the_checker_sees_a_broken_layer(tmp_path):
    """The same tool on the same graph fails a contract the code breaks (the wire imports the kb)."""
    cfg = tmp_path / "broken.ini"
    cfg.write_text(textwrap.dedent("""\
        [importlinter]
        root_package = ubswarm_mesh

        [importlinter:contract:upside-down]
        name = the kb above the wire
        type = layers
        layers =
            ubswarm_mesh.kb
            ubswarm_mesh.wire
        """))
    res = _lint(cfg)
    assert res.returncode != 0, res.stdout
    assert "ubswarm_mesh.wire.messages -> ubswarm_mesh.kb.model" in res.stdout, res.stdout


def test_the_checker_sees_an_import_circle(tmp_path):
    """Our acyclic contract, on a package with a circle three modules deep in a subpackage."""
    pkg = tmp_path / "circled"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "a.py").write_text("from . import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from . import c\n")  # inside a function counts too
    (pkg / "sub" / "c.py").write_text("from .a import *\n")
    ours = (ROOT / ".importlinter").read_text()
    acyclic = ours[ours.index("[importlinter:contract:acyclic]"):].split("\n\n")[0]
    cfg = tmp_path / "circle.ini"
    cfg.write_text("[importlinter]\nroot_package = circled\n\n" + acyclic.replace("ubswarm_mesh", "circled") + "\n")
    res = _lint(cfg, cwd=tmp_path)
    assert res.returncode != 0, res.stdout
    assert "No cycles are allowed in circled.sub" in res.stdout, res.stdout
