"""Optional extras of the package, and the check a command makes before it needs one.

A gateway (``pip install ubswarm-mesh`` on a Pi) runs proxies without the
simulator; the commands that need it (``demo``, ``compare``, ``bench sim``)
call :func:`require` first, so a missing extra is one clear line (exit 2)
instead of a traceback from deep inside the simulator.  The check looks the
modules up without importing them.
"""

from __future__ import annotations

import importlib.util

from .errors import MissingExtraError

__all__ = ["EXTRAS", "missing", "require"]

# extra -> (import name, distribution name) of what it installs (pyproject.toml's optional-dependencies)
EXTRAS: dict[str, tuple[tuple[str, str], ...]] = {
    "sim": (
        ("pymunk", "pymunk"),
        ("cv2", "opencv-python-headless"),
        ("filterpy", "filterpy"),
        ("matplotlib", "matplotlib"),
    ),
    "dashboard": (
        ("starlette", "starlette"),
        ("uvicorn", "uvicorn"),
        ("sse_starlette", "sse-starlette"),
    ),
}


def missing(extra: str) -> tuple[str, ...]:
    """Distribution names of ``extra`` that cannot be imported here (empty when it is installed)."""
    try:
        mods = EXTRAS[extra]
    except KeyError:
        raise ValueError(f"unknown extra {extra!r}; known: {', '.join(EXTRAS)}") from None
    return tuple(dist for mod, dist in mods if importlib.util.find_spec(mod) is None)


def require(extra: str, what: str) -> None:
    """Raise :class:`MissingExtraError` when ``extra`` is not installed; ``what`` names the command."""
    gone = missing(extra)
    if gone:
        raise MissingExtraError(
            f"{what} needs the '{extra}' extra, which is not installed (missing: {', '.join(gone)}); "
            f"install it with: pip install 'ubswarm-mesh[{extra}]' (from a checkout: pip install '.[{extra}]')",
            extra=extra,
            missing=gone,
        )
