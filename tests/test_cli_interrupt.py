"""Ctrl-C stops a command even when its shutdown blocks (a real process, a real SIGINT)."""

from __future__ import annotations

import signal
import subprocess
import sys

from .meshproc import ROOT

BLOCKS_ON_THE_WAY_OUT = """
import threading, time
import ubswarm_mesh.cli.main as m
m.INTERRUPT_GRACE_S = 1.0
m._exit_if_stuck_after_interrupt()
print("ready", flush=True)
try:
    time.sleep(120)
except KeyboardInterrupt:
    threading.Event().wait()  # a close that never returns
"""


def test_ctrl_c_exits_130_after_the_grace_when_the_shutdown_blocks() -> None:
    proc = subprocess.Popen([sys.executable, "-c", BLOCKS_ON_THE_WAY_OUT], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
        assert proc.stderr is not None and "after Ctrl-C: exiting now" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
