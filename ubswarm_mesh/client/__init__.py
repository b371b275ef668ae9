"""The Python client of a swarm: :class:`Swarm` (robots, missions, commands, typed event streams)."""

from __future__ import annotations

from .events import Events, Message, Undecodable
from .swarm import FAULTS, MissionHandle, Swarm
from .views import MissionInfo, Robot, SubtaskInfo

__all__ = ["Swarm", "MissionHandle", "Robot", "MissionInfo", "SubtaskInfo", "Events", "Message", "Undecodable", "FAULTS"]
