"""Drive ``firmware/build/ubswarm-sim``: the real firmware on a simulated Uno behind a pty.

:class:`SimBoard` starts the harness, reads the pty path it prints, and speaks its
control channel (stdin commands, one reply line each; see ``firmware/sim/board_sim.c``).
Used by the end-to-end tests and ``ubswarm bench serial``; handy by hand too::

    with SimBoard(link="/tmp/uno0") as sim:
        sim.attach(7, "ultrasonic", 1.25)
        hal = ...  # open "/tmp/uno0" with SerialHal
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
from pathlib import Path
from queue import Empty, Queue

from ..errors import HalError

__all__ = ["SimBoard", "firmware_dir", "default_elf", "default_sim"]

log = logging.getLogger(__name__)


def firmware_dir() -> Path:
    """The repository's ``firmware/`` folder (a source checkout; ``UBSWARM_FIRMWARE`` overrides)."""
    env = os.environ.get("UBSWARM_FIRMWARE")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "firmware"


def default_elf() -> Path:
    return firmware_dir() / "build" / "ubswarm.elf"


def default_sim() -> Path:
    return firmware_dir() / "build" / "ubswarm-sim"


class SimBoard:
    def __init__(self, *, elf: Path | None = None, sim: Path | None = None, link: str | Path | None = None,
                 uid: str | None = None, timeout_s: float = 10.0) -> None:
        self.elf = Path(elf or default_elf())
        self.sim = Path(sim or default_sim())
        for path, what in ((self.elf, "firmware"), (self.sim, "simulator")):
            if not path.exists():
                raise HalError(f"no {what} at {path}; build it: make -C firmware all sim", op="open")
        self.link = str(link) if link else None
        self.uid = uid
        self.timeout_s = timeout_s
        self.pty: str = ""
        self.proc: subprocess.Popen[str] | None = None
        self._lines: Queue[str | None] = Queue()
        self._lock = threading.Lock()
        self._pump_thread = threading.Thread()

    def start(self) -> SimBoard:
        args = [str(self.sim), str(self.elf)]
        if self.link:
            args += ["--link", self.link]
        if self.uid:
            args += ["--uid", self.uid]
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, bufsize=1)
        self._pump_thread = threading.Thread(target=self._pump, daemon=True, name="simboard-stdout")
        self._pump_thread.start()
        while True:
            line = self._next_line()
            if line.startswith("pty "):
                self.pty = line.split(None, 1)[1]
            if line == "ready":
                break
        if not self.pty:
            raise HalError("the simulator did not say its pty", op="open")
        return self

    def _pump(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        try:
            for line in self.proc.stdout:
                self._lines.put(line.rstrip("\n"))
        except (ValueError, OSError):  # the stream was closed under us: the simulator is gone
            pass
        self._lines.put(None)

    def _next_line(self) -> str:
        try:
            line = self._lines.get(timeout=self.timeout_s)
        except Empty:
            raise HalError(f"the simulator said nothing for {self.timeout_s} s", op="read") from None
        if line is None:
            err = self.proc.stderr.read() if self.proc and self.proc.stderr else ""
            raise HalError(f"the simulator exited: {err.strip()[-500:]}", op="read")
        return line

    def command(self, line: str) -> list[str]:
        """Send one control command; its reply words (without 'ok'); HalError on 'err ...'."""
        with self._lock:
            if self.proc is None or self.proc.stdin is None:
                raise HalError("the simulator is not running", op="write")
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
            while True:
                reply = self._next_line()
                if reply.startswith("ok") or reply.startswith("err"):
                    break
            if reply.startswith("err"):
                raise HalError(f"simulator: {reply[4:]}", op="write")
            return reply.split()[1:]

    # --- the world ---------------------------------------------------------
    def attach(self, pin: int, kind: str, metres: float | None = None) -> None:
        self.command(f"attach {pin} {kind}" + (f" {metres}" if metres is not None else ""))

    def detach(self, pin: int) -> None:
        self.command(f"detach {pin}")

    def distance(self, pin: int, metres: float) -> None:
        self.command(f"distance {pin} {metres}")

    def click(self) -> None:
        """Press the poll button and let it go 50 ms (simulated) later."""
        self.command("click")

    def servo(self, pin: int) -> tuple[int, int, int]:
        """(pulse_us, period_us, pulses seen) of the PWM on ``pin``."""
        words = self.command(f"servo {pin}")
        return int(words[2]), int(words[3]), int(words[4])

    def cycles(self) -> tuple[int, int, int]:
        """(cycle, hz, cycles per UART byte)."""
        words = self.command("cycles")
        return int(words[1]), int(words[2]), int(words[3])

    def timing(self) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """Frames seen on the UART since the last call: (rx, tx) lists of (first byte, delimiter) cycles."""
        with self._lock:
            assert self.proc is not None and self.proc.stdin is not None
            self.proc.stdin.write("timing\n")
            self.proc.stdin.flush()
            while True:
                head = self._next_line()
                if head.startswith("ok timing"):
                    break
            n_rx, n_tx = (int(x) for x in head.split()[2:4])
            rx, tx = [], []
            for _ in range(n_rx + n_tx):
                kind, a, b = self._next_line().split()
                (rx if kind == "rx" else tx).append((int(a), int(b)))
            return rx, tx

    # --- life ----------------------------------------------------------------
    def kill(self) -> None:
        """Stop the simulator abruptly (SIGKILL): to its host this is an unplugged board."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        if self._pump_thread.ident is not None:
            self._pump_thread.join(timeout=5)

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self._pump_thread.ident is not None:
            self._pump_thread.join(timeout=5)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> SimBoard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
