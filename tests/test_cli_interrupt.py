"""Ctrl-C stops a command even when its shutdown blocks (a real process, a real SIGINT): the
backstop ends it and prints where each thread was, so the blocking shutdown can be found.  And
SIGUSR1 prints where each thread of a running command is, and the command goes on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from ubswarm_mesh.cli.main import BACKSTOP_MESSAGE

from .meshproc import ROOT

BLOCKS_ON_THE_WAY_OUT = """
import threading, time
import ubswarm_mesh.cli.main as m
m._exit_if_stuck_after_interrupt()
def close_that_never_returns():
    threading.Event().wait()
try:
    print("ready", flush=True)
    time.sleep(120)
except KeyboardInterrupt:
    close_that_never_returns()
"""


def test_ctrl_c_exits_130_after_the_grace_when_the_shutdown_blocks_and_shows_where() -> None:
    proc = subprocess.Popen([sys.executable, "-c", BLOCKS_ON_THE_WAY_OUT], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, UBSWARM_INTERRUPT_GRACE_S="1"))
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
        err = proc.stderr.read() if proc.stderr is not None else ""
        assert f"still closing down 1 s {BACKSTOP_MESSAGE}" in err, err
        # every thread's stack: the main thread is shown stuck in the close
        assert "most recent call first" in err and "close_that_never_returns" in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_bad_grace_in_the_environment_is_one_clear_error() -> None:
    out = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "status", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, UBSWARM_INTERRUPT_GRACE_S="soon"))
    assert out.returncode == 2 and "UBSWARM_INTERRUPT_GRACE_S must be a number of seconds > 0" in out.stderr
    assert "Traceback" not in out.stderr


WAITS_IN_PLACE = """
import sys, time
import ubswarm_mesh.cli.main as m
m._stacks_on_sigusr1()
def waiting_here():
    print("ready", flush=True)
    for line in sys.stdin:  # goes on after the dump: echoes what it is sent
        print(line.strip(), flush=True)
waiting_here()
"""


def test_sigusr1_prints_every_thread_s_stack_and_the_command_goes_on() -> None:
    import threading

    proc = subprocess.Popen([sys.executable, "-c", WAITS_IN_PLACE], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watchdog = threading.Timer(60.0, proc.kill)  # a read that would wait for ever ends, and fails
    watchdog.start()
    try:
        assert proc.stdout is not None and proc.stderr is not None and proc.stdin is not None
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGUSR1)
        err = []
        while not any("waiting_here" in line for line in err):
            line = proc.stderr.readline()
            assert line, "".join(err)  # stderr closed before the stack came
            err.append(line)
        assert any("most recent call first" in line for line in err), "".join(err)
        proc.stdin.write("still here\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "still here"
    finally:
        watchdog.cancel()
        proc.kill()
        proc.wait()
