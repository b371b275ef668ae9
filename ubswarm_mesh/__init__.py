"""ubswarm-mesh: deploy and coordinate heterogeneous robot swarms peer to peer over Eclipse Zenoh.

``from ubswarm_mesh import Swarm`` is the Python client (:mod:`ubswarm_mesh.client`);
it is imported on first use, so importing the package stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["__version__", "Swarm"]

if TYPE_CHECKING:  # pragma: no cover
    from .client import Swarm


def __getattr__(name: str) -> Any:
    if name == "Swarm":
        from .client import Swarm

        return Swarm
    raise AttributeError(f"module 'ubswarm_mesh' has no attribute {name!r}")
