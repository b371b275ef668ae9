"""Hardware abstraction layer: one interface (:class:`Hal`), backends chosen by a robot's URL.

Backends are found by name in the entry-point group ``ubswarm_mesh.hal`` (as
python-can finds its interfaces) and imported only when used, so the library
never imports a backend it does not run.  Each entry point names a factory
``make(robot, clock, *, world=None, seed=0) -> Hal``.  This package registers:

=============  =================================================================
``kinematic``  :class:`.kinematic.KinematicHal`, a simple body (default for ``virtual``)
``sim``        the simulator's pymunk robot (``ubswarm_sim``, registers itself; needs ``world=``)
``serial``     a board running the ubswarm firmware over a serial URL (``/dev/ttyACM0``,
               ``socket://``, ``rfc2217://``, ``loop://``): :class:`ubswarm_mesh.serial.hal.SerialHal`
=============  =================================================================

Register your own in your package's ``pyproject.toml``::

    [project.entry-points."ubswarm_mesh.hal"]
    mybot = "mypkg.hal:make"
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..clock import Clock
from ..errors import HalError
from ..kb.model import Robot
from .base import BATTERY, WHEELS, DeviceInfo, Hal

__all__ = ["Hal", "DeviceInfo", "WHEELS", "BATTERY", "ENTRY_POINT_GROUP", "backends", "make_hal"]

ENTRY_POINT_GROUP = "ubswarm_mesh.hal"

HalFactory = Callable[..., Hal]


def backends() -> dict[str, Any]:
    """Registered backend names -> their (not yet loaded) entry points."""
    # lazy: importlib.metadata loads email, zipfile and csv (~2 MiB) that a plain peer never needs
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def _load(name: str) -> HalFactory:
    if name == "kinematic":  # built in: no need to scan the installed packages' metadata
        return make_kinematic
    found = backends()
    ep = found.get(name)
    if ep is None:
        raise ValueError(
            f"unknown HAL backend {name!r}; registered: {', '.join(sorted(found)) or 'none'} "
            f"(entry-point group {ENTRY_POINT_GROUP!r}; is the package that provides it installed?)"
        )
    try:
        factory = ep.load()
    except ImportError as exc:
        raise HalError(f"HAL backend {name!r} cannot be imported ({exc}); install what it needs", op="open") from exc
    return factory  # type: ignore[no-any-return]


def make_hal(robot: Robot, clock: Clock, *, backend: str | None = None, world: Any = None, seed: int = 0) -> Hal:
    """The HAL for ``robot``: by ``backend`` if given, else by its URL."""
    if backend is None:
        backend = ("sim" if world is not None else "kinematic") if robot.url == "virtual" else "serial"
    if backend == "serial" and "serial" not in backends():
        raise HalError(
            f"robot {robot.id}: serial boards ({robot.url}) need the serial backend, which is not "
            "installed; set url = \"virtual\" in the fleet file to run it simulated",
            op="open",
        )
    return _load(backend)(robot, clock, world=world, seed=seed)


def make_kinematic(robot: Robot, clock: Clock, *, world: Any = None, seed: int = 0) -> Hal:
    """Entry point ``kinematic``."""
    from .kinematic import KinematicHal

    return KinematicHal(robot, clock, seed=seed)
