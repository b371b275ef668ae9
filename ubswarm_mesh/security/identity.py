"""Who a fleet file names, as mesh identities: one TLS certificate and one ACL subject each.

=========== ==================================== =====================================
role        from the fleet file                  writes as (keys it may publish on)
=========== ==================================== =====================================
robot       each ``[[robot]]``                   itself
gateway     each ``[[gateway]]``, or one implied the robots it lists (or every robot)
            ``gateway`` of every robot
supervisor  always (``ubswarm supervise``)       commands, mission specs
operator    ``[fleet] operators`` (``operator``) commands, mission specs
router      ``[fleet] routers`` (``router``)     whatever it forwards (it enforces the ACL)
=========== ==================================== =====================================

A certificate's common name is ``<id>.<swarm>``: one PKI serves one swarm.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import ConfigError
from ..kb.loader import IMPLIED_GATEWAY
from ..kb.model import Fleet
from ..keys import SUPERVISOR_ID, check_name

__all__ = ["ROLES", "Identity", "identities", "common_name", "pick_identity"]

ROLES = ("robot", "gateway", "supervisor", "operator", "router")


@dataclass(frozen=True, slots=True)
class Identity:
    id: str
    role: str
    robots: tuple[str, ...] = ()  # the robots whose keys it writes (a robot: itself)

    def cn(self, swarm: str) -> str:
        return common_name(self.id, swarm)


def common_name(ident: str, swarm: str) -> str:
    return f"{check_name(ident, 'identity')}.{check_name(swarm, 'swarm name')}"


def gateways_of(fleet: Fleet) -> tuple[Identity, ...]:
    if fleet.gateways:
        return tuple(Identity(g.id, "gateway", g.robots) for g in fleet.gateways)
    return (Identity(IMPLIED_GATEWAY, "gateway", fleet.ids),)


def identities(fleet: Fleet) -> tuple[Identity, ...]:
    """Every identity of ``fleet``, in a stable order (robots, gateways, supervisor, operators, routers)."""
    return (
        *(Identity(r, "robot", (r,)) for r in fleet.ids),
        *gateways_of(fleet),
        Identity(SUPERVISOR_ID, "supervisor"),
        *(Identity(o, "operator") for o in fleet.operators),
        *(Identity(r, "router") for r in fleet.routers),
    )


def pick_identity(ids: Sequence[Identity], role: str, *, explicit: str | None = None,
                  robots: Sequence[str] = (), where: str = "the PKI") -> Identity:
    """The identity a process of ``role`` runs as: ``explicit`` if given, else the role's default.

    A robot process running one robot is that robot; several robots on one
    session need a gateway listing all of them (the smallest that does).
    """
    by_id = {i.id: i for i in ids}
    if explicit is not None:
        ident = by_id.get(explicit)
        if ident is None:
            raise ConfigError(f"no identity {explicit!r}; known: {', '.join(by_id)}; "
                              "add it to the fleet file and rerun ubswarm certs, or pick a known one", file=where)
        if robots and not set(robots) <= set(ident.robots):
            missing = sorted(set(robots) - set(ident.robots))
            raise ConfigError(f"identity {explicit!r} may not write as robot(s) {', '.join(missing)}; "
                              "run those robots under their own certificate or a gateway listing them", file=where)
        return ident
    if role == "robot":
        want = set(robots)
        unknown = sorted(want - {r for i in ids for r in i.robots})
        if unknown:
            raise ConfigError(f"no certificate for robot(s) {', '.join(unknown)}; rerun ubswarm certs --fleet FLEET "
                              f"--out {where} with the fleet file that lists them", file=where)
        if len(want) == 1 and next(iter(want)) in by_id:
            return by_id[next(iter(want))]
        covering = [i for i in ids if i.role == "gateway" and want <= set(i.robots)]
        if not covering:
            raise ConfigError(
                f"no certificate may write as robots {', '.join(sorted(want))} together; add a [[gateway]] "
                f"with robots = [{', '.join(repr(r) for r in sorted(want))}] to the fleet file and rerun "
                "ubswarm certs, or run one robot per process (--robot ID)", file=where)
        return min(covering, key=lambda i: (len(i.robots), i.id))
    for i in ids:
        if i.role == role:
            return i
    raise ConfigError(f"no {role} identity; add one to the fleet file and rerun ubswarm certs", file=where)
