"""The coordinator: who holds what, decided without I/O (a sans-I/O protocol core).

One :class:`Coordinator` per robot, a facade over one module per concern:
:mod:`.membership` (live set, quorum, auctioneer, catch-ups), :mod:`.authority`
(which claim is taken from whom), :mod:`.auctions` (calls for bids and their
outcome), :mod:`.finishes` (a job's end and its confirmation by a majority),
:mod:`.runs` (missions, records, commands), :mod:`.views` (snapshot, utilities,
device health) and :mod:`.timers` (``tick`` and ``next_deadline``), over the shared
fields of :mod:`.state`.  Every handler (``on_spec``, ``on_claim``, ``on_round``,
``on_record``, ``on_command``, ``on_join``, ``on_leave``, ``on_transport``,
``on_bids``, ``on_confirmed``, ``on_gathered``, ``on_answered``, ``on_caught_up``,
``on_view``, ``on_devices``, ``on_overridden``, ``on_job_*``, ``tick``) takes the time
as an argument and returns a list of :mod:`.effects`, refusals (``Refused``) and log
lines (``Log``) included; queries (``snapshot``, ``authority``, ``next_deadline``...)
change nothing.  Nothing here reads a clock, logs, opens a socket or starts a thread,
so the proxy wires it to Zenoh and the HAL, and :mod:`ubswarm_mesh.chaos` drives many
of them on a simulated network from one seed.

Rules (docs/design.md "Coordinator" gives the reasons):

* **Quorum.**  Only robot ids of the fleet count: as live robots, as bidders,
  as holders and as the auctioneer.  A robot has quorum while a majority of
  the fleet (itself included) is live in its view.  Without it the robot
  starts no auction, pauses its jobs at once and, after ``fence_s`` more,
  abandons them.  A new epoch (the initial plan, an auction's outcome) also
  needs answers from a majority: the replies to the call are the proof that
  the caller is on the majority side *now*, not as its liveliness view was a
  lease ago.
* **Orphans.**  A held claim whose holder has left is re-auctioned by the
  auctioneer (the live fleet robot with the smallest id) only after
  ``orphan_wait_s`` (the host sets lease + ``fence_s``): a holder that was
  merely cut off sees its quorum go within a lease and pauses, so two holder
  sets never work at once.  A holder whose links *closed* (its token went
  while the last message heard from it, ``on_heard``, is younger than
  ``closed_s``: a dead process) is re-auctioned ``closed_wait_s`` after it
  left: a live holder sees the same close at the same moment and, if it lost
  its quorum by it, pauses in that call (docs/design.md "Dead process or
  silent cut").  A bidder that still sees a "dead" holder alive
  vetoes the crash auction (a caller cut off link by link must not take the
  work of robots the others still see); one that answers without a veto
  vouches that the holder is gone (``on_answered``): it takes the outcome
  though the holder comes back, and gives that holder's re-reads no claims
  until the outcome can have come.  A process that starts works on nothing
  until a quorum answered its first re-read.
* **Liveness.**  A robot is live while its liveliness token exists *and* its
  status was heard within ``silent_s`` (``check_live``): a copy of a dead
  robot's token, which Zenoh keeps declared, does not keep it live; it leaves
  silent, and a token outliving its status by ``ghost_s`` is reported as a
  second copy (docs/design.md "Liveness: token and status").
* **Initial plan.**  Every robot publishes its utilities; the auctioneer
  gathers them and publishes the epoch-1 claims of the whole plan.  Any robot
  that becomes auctioneer while a mission has no claims gathers again, so a
  planner that dies mid-plan is replaced.
* **Writers.**  A claim from the wire is taken only from its current holder
  releasing it, or from its decider when the holders follow from the round's
  bids it carries (:func:`..claims.decision_refusal`), one epoch at a time; a
  DONE is only its writer's acceptance, and a sub-task is done here once a
  majority's acceptances are known (:meth:`Coordinator.on_done`); records are
  hints, and catch-up answers that cannot be checked need ``Params.liars + 1``
  relayers (docs/threat-model.md); commands only from the supervisor
  or an operator, an assign only from the supervisor of a centralized mission.
  Tables fed from the network are bounded (``limits``) and count what they evict.
* **Convergence.**  Claims merge by :func:`.claims.supersedes` (a total
  order), so any two robots that saw the same claims agree.  After a heal and
  on joins, robots re-read the claims (``CatchUp``) and republish those they
  hold or finished.
"""

from __future__ import annotations

from ...keys import SUPERVISOR_ID
from ...limits import MAX_EPOCH
from ..bids import AUCTIONEER_REASONS, Snapshot, bid_from
from ..effects import Call
from .auctions import Auctions
from .authority import Authority
from .finishes import Finishes
from .membership import Membership
from .runs import Runs
from .state import ADDED, REMOVED, Params, Phase
from .timers import Timers
from .views import Views

__all__ = ["Coordinator", "Params", "Phase", "Snapshot", "Call", "bid_from", "AUCTIONEER_REASONS", "REMOVED", "ADDED",
           "MAX_EPOCH", "SUPERVISOR_ID"]


class Coordinator(Membership, Authority, Auctions, Finishes, Runs, Views, Timers):
    """One robot's protocol state: the facade over its parts (one module per concern).
    Not thread-safe: the host serialises calls."""
