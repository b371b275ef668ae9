"""What a name is: the syntax of one key segment and the reserved identities.

Below the wire and the knowledge base (both check names against it), so it imports
nothing of the package but errors and limits.  :mod:`ubswarm_mesh.keys` re-exports all
of it; build and match keys there, never here.
"""

from __future__ import annotations

import re

from .errors import InvalidNameError
from .limits import MAX_NAME

__all__ = ["NAME_RE", "check_name", "SUPERVISOR_ID", "OPERATOR_IDS"]

NAME_RE = re.compile(rf"[A-Za-z0-9_-]{{1,{MAX_NAME}}}")

SUPERVISOR_ID = "supervisor"  # alive/supervisor is the supervisor's token; its commands' origin
# Origins of the tools people drive (``ubswarm mission``/``watch``/``demo`` and the dashboard).
# Commands and mission specs are taken only from these and the supervisor.
OPERATOR_IDS = frozenset({"tool", "dashboard"})


def _short(name: object) -> str:
    text = repr(name)
    return text if len(text) <= 80 else f"{text[:60]}... ({len(name) if isinstance(name, str) else '?'} characters)"


def check_name(name: object, what: str = "name") -> str:
    """Return ``name`` if it is a valid key segment, else raise InvalidNameError."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise InvalidNameError(
            f"invalid {what} {_short(name)}: use 1 to {MAX_NAME} letters, digits, '_' and '-' "
            "(no '/', '*', '$', '?', '#', spaces or empty names)"
        )
    return name
