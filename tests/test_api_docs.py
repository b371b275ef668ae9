"""docs/api.md is what tools/gen_api.py makes of the docstrings now."""

from __future__ import annotations

import subprocess
import sys

from .meshproc import ROOT


def test_api_reference_is_generated_from_the_current_docstrings() -> None:
    r = subprocess.run([sys.executable, "tools/gen_api.py", "--check"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    text = (ROOT / "docs" / "api.md").read_text()
    for name in ("class `Swarm`", "`start(", "`events(", "class `Robot`", "class `MissionInfo`", "class `RequestError`"):
        assert name in text
