"""A plain peer's footprint: what its modules import is what it carries in memory (docs/limits.md,
one proxy's RSS).  numpy (~15 MiB resident with its BLAS), OpenSSL through hashlib (~3.5 MiB) and
importlib.metadata (~2 MiB) load only when a peer needs them: a camera read, a sealed spec, a
plug-in looked up by name."""

from __future__ import annotations

import subprocess
import sys

HEAVY = ("numpy", "hashlib", "importlib.metadata")

PEER = """
import sys
from ubswarm_mesh.cli import main
from ubswarm_mesh.mesh import proxy, freshness
from ubswarm_mesh.hal import _load
_load("kinematic")  # the built-in backend, found without scanning the installed packages
freshness.new_run_id(), freshness.new_boot_id()
print(",".join(m for m in {heavy!r} if m in sys.modules))
"""


def test_a_plain_peer_s_modules_load_no_numpy_openssl_or_package_metadata() -> None:
    out = subprocess.run([sys.executable, "-c", PEER.format(heavy=HEAVY)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"loaded by a plain peer: {out.stdout.strip()}"
