"""The namespace tests' side of :mod:`ubswarm_mesh.netlab` (hosts in network namespaces).

:func:`require_netns` skips a test when root or iproute2 is missing outside
CI and fails it in CI (``CI=true``); as root it installs iproute2 with
apt-get when ``ip`` is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from ubswarm_mesh.netlab import Host, Lab, netns_unavailable

__all__ = ["Host", "Lab", "require_netns", "IN_CI"]

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require_netns() -> None:
    """Skip (outside CI) or fail (in CI) unless this process can make namespaces and veths."""
    if os.geteuid() == 0 and shutil.which("ip") is None and shutil.which("apt-get"):
        subprocess.run(["apt-get", "update", "-qq"], capture_output=True, check=False)
        subprocess.run(["apt-get", "install", "-y", "-qq", "iproute2"], capture_output=True, check=False)
    why = netns_unavailable()
    if why and IN_CI:
        pytest.fail(f"network-namespace tests cannot run in CI: {why}", pytrace=False)
    if why:
        pytest.skip(f"network-namespace tests need root and iproute2: {why}")
