"""A robot proxy's options, and the coordinator parameters they imply (wall seconds scaled to the
proxy's clock)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..kb.model import Fleet
from ..limits import MAX_WAIT_S
from ..security.signing import issuers_for
from .coordinator import Params

__all__ = ["ProxyOptions", "coordinator_params", "silent_wall_s", "DEFAULT_LEASE_S", "CLOSED_WAIT_S"]

DEFAULT_LEASE_S = 10.0  # Zenoh's own default (transport/link/tx/lease)
CLOSED_WAIT_S = 0.1  # wall seconds: a loop's longest step (its pause time) plus a margin
# Liveness is token and status (docs/design.md "Liveness: token and status"): a robot whose status
# was not heard for SILENT_PERIODS of this proxy's status periods (the fleet shares one rate), and
# at least SILENT_FLOOR_S wall seconds, is not live even while its token exists
SILENT_PERIODS = 8  # (5 periods, 2.5 s, let a loaded 2-core machine's late statuses unseat live robots)
SILENT_FLOOR_S = 3.0


@dataclass(frozen=True, slots=True)
class ProxyOptions:
    swarm: str = "default"
    status_hz: float = 2.0  # wall-clock rate of periodic status
    tick_s: float = 0.05  # wall seconds between behaviour steps
    republish_s: float = 2.0  # wall seconds between re-publications of held claims
    eventlog: str | None = None  # JSON-lines file of claim events, for invariant checks
    liars: int | None = None  # lying members tolerated (None: the fleet file's; docs/threat-model.md)
    # driven: no threads of its own; a lockstep simulator calls step() every tick and
    # every period above is read on the proxy's clock instead of the wall clock
    driven: bool = False
    # floor, in wall seconds, of every window that waits for other peers (the gathering of
    # utilities, a call for bids): at a high --speed, t_out in wall time would otherwise be
    # shorter than a loaded machine takes to answer. Gets end early when everyone answered.
    min_wait_s: float = 1.0
    lease_s: float = DEFAULT_LEASE_S  # the Zenoh lease every peer announces (wall seconds)
    fence_s: float = 1.0  # wall seconds without quorum before a robot abandons its jobs
    # driven runs only: the orphan wait in mission seconds (no lease: a kill is seen at once)
    driven_orphan_wait_s: float = 2.0
    local: tuple[str, ...] = ()  # robots sharing this proxy's session (a gateway's), itself included
    seed: int = 0  # the run's seed: with the robot id it seeds the behaviours' random stream
    max_wait_s: float = MAX_WAIT_S  # wall seconds any get may wait, whatever a mission spec says
    # plain mode: accept remote-HAL writes and locks while links leave this machine (--insecure)
    insecure: bool = False
    # a simulator's coordinator parameters, used as they are (the deterministic simulation's)
    params: Params | None = None


def silent_wall_s(o: ProxyOptions) -> float:
    """Wall seconds without a robot's status after which it is not live, token or not."""
    return max(SILENT_PERIODS / o.status_hz, SILENT_FLOOR_S)


def coordinator_params(o: ProxyOptions, fleet: Fleet | Sequence[str], ids: frozenset[str], speed: float,
                       session: Any) -> Params:
    """The coordinator's parameters for a proxy with options ``o`` in ``fleet`` on a clock at ``speed``."""
    if o.params is not None:
        return o.params
    return Params(
        fleet=ids,
        fence_s=o.fence_s * (1.0 if o.driven else speed),
        orphan_wait_s=o.driven_orphan_wait_s if o.driven else (o.lease_s + o.fence_s) * speed,
        republish_s=o.republish_s * speed,
        resync_s=max(0.2, o.min_wait_s) * speed if not o.driven else 1.0,
        request_expiry_s=60.0 if o.driven else 10 * (o.min_wait_s + 1.0) * speed,
        # a token gone less than 3/4 of a lease after the last status heard went by a close (a
        # silent cut is noticed a lease after the last thing heard): its work is re-auctioned
        # after CLOSED_WAIT_S, the holder's pause time plus a margin (docs/design.md "Dead
        # process or silent cut"); a driven run has no lease (a kill is seen at once)
        closed_s=0.0 if o.driven else 0.75 * o.lease_s * speed,
        closed_wait_s=0.0 if o.driven else CLOSED_WAIT_S * speed,
        # not ticked for longer than a lease's half (or an idle loop's status period and a half, up
        # to the lease: an idle proxy steps at its statuses) is a freeze; shorter cannot have lost
        # work, which the others re-auction a lease after noticing a silence a lease long
        stall_s=0.0 if o.driven else min(o.lease_s, max(0.5 * o.lease_s, 1.5 / o.status_hz)) * speed,
        # a token still there a lease plus twice that bound after its robot's last status is a
        # copy (a process's own token goes within a lease of its last message); a driven run
        # has no statuses on a network
        silent_s=0.0 if o.driven else silent_wall_s(o) * speed,
        ghost_s=0.0 if o.driven else (o.lease_s + 2 * silent_wall_s(o)) * speed,
        liars=o.liars if o.liars is not None else fleet.tolerated_liars if isinstance(fleet, Fleet) else None,
        entries=fleet.robots if isinstance(fleet, Fleet) else (),
        issuers=issuers_for(getattr(getattr(session, "config", None), "tls", None)),  # --secure: signed specs only
    )
