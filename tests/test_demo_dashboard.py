"""``ubswarm demo --dashboard`` in a subprocess: the dashboard serves the running demo, a kill from it reaches the
simulator's driver, and it keeps serving after the end until Ctrl-C."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from .dashboard_util import get_json, post_json, wait_for
from .meshproc import ROOT, assert_closed_on_its_own, interrupt_env


def test_demo_dashboard_serves_the_run_takes_a_kill_and_lingers_until_ctrl_c(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "ubswarm_mesh.cli.main", "demo", "--dashboard", "--dashboard-port", "0",
         "--pace", "20", "--max-time", "60", "--out", str(tmp_path / "report")],
        cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=interrupt_env())
    lines: list[str] = []
    got_url = threading.Event()
    lingering = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "dashboard of swarm" in line:
                got_url.set()
            if line.startswith("dashboard still on"):
                lingering.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert got_url.wait(120), "".join(lines)
        url = re.search(r"on (http://127\.0\.0\.1:\d+)/", next(ln for ln in lines if "dashboard of swarm" in ln)).group(1)
        snap = wait_for(lambda: (s := get_json(url, "/api/state")) and len(s["robots"]) == 5
                        and s["missions"].get("rescue", {}).get("claims") and s, 60, "five robots and the plan")
        assert snap["meta"]["swarm"].startswith("sim") and snap["missions"]["rescue"]["status"] == "running"
        code, out = post_json(url, "/api/robots/R4/fault", {"action": "kill"})
        assert code == 200 and out["ok"], out
        wait_for(lambda: get_json(url, "/api/state")["robots"]["R4"]["alive"] is False, 60, "R4 killed by the driver")
        assert lingering.wait(120), "".join(lines[-5:])  # the run ended (60 simulated s) and it still serves
        after = get_json(url, "/api/state")
        assert len(after["robots"]) == 5 and after["missions"]["rescue"]["subtasks"]
        progress = [ln for ln in lines if re.match(r"\s+\[\s*\d+\.\d s\]", ln)]
        assert "R4:" in progress[0] and "R4:" not in progress[-1]  # the driver stepped R4 no more
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
        reader.join(timeout=30)
        assert_closed_on_its_own(code, "".join(lines))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=10)


@pytest.mark.parametrize("argv, words", [
    (["--pace", "5"], "--pace and --linger go with --dashboard"),
    (["--dashboard", "--pace", "-1"], "--pace must be >= 0"),
    (["--dashboard", "--linger", "-2"], "--linger must be >= 0 seconds"),
    (["--dashboard", "--dashboard-port", "70000"], "--dashboard-port must be 0..65535"),
    (["mapping", "--dashboard"], "--dashboard works with the rescue demo"),
    (["--dashboard", "--secure"], "--dashboard does not run over --secure yet"),
])
def test_demo_dashboard_refuses_bad_arguments_with_exit_2(argv: list[str], words: str) -> None:
    out = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "demo", *argv],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and words in out.stderr, out.stderr
