"""Helpers for the firmware tests: make sure the Debian tools are there, build once per session.

``ensure_tools()`` runs ``firmware/ensure-tools.sh`` (which installs the packages when it
runs as root).  When the tools still are not there the tests are skipped on a developer's
machine, and fail loudly in CI (``CI=true``): firmware tests never silently skip in CI.
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "firmware"
BUILD = FIRMWARE / "build"
ELF = BUILD / "ubswarm.elf"
SIM = BUILD / "ubswarm-sim"


def _unavailable(why: str) -> None:
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"firmware tools unavailable in CI: {why}", pytrace=False)
    pytest.skip(f"firmware tools unavailable: {why}")


@functools.cache
def _ensure() -> str | None:
    proc = subprocess.run([str(FIRMWARE / "ensure-tools.sh")], capture_output=True, text=True)
    return None if proc.returncode == 0 else (proc.stderr.strip() or f"ensure-tools.sh exited {proc.returncode}")


def ensure_tools() -> None:
    why = _ensure()
    if why:
        _unavailable(why)


@functools.cache
def _make(target: str) -> tuple[int, str]:
    proc = subprocess.run(["make", "-C", str(FIRMWARE), target], capture_output=True, text=True)
    return proc.returncode, proc.stdout + proc.stderr


def make(target: str) -> str:
    """Run ``make -C firmware TARGET`` once per session; the test fails with make's output if it fails."""
    ensure_tools()
    rc, out = _make(target)
    if rc != 0:
        pytest.fail(f"make -C firmware {target} failed:\n{out[-3000:]}", pytrace=False)
    return out


def build_firmware_and_sim() -> tuple[Path, Path]:
    make("all")
    make("sim")
    return ELF, SIM
