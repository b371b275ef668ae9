"""The proxy's threading contract, on a real loopback mesh: Zenoh's callbacks only decode,
check and enqueue, and its queryables answer from immutable values, so neither ever waits
for the loop thread (a long step, a slow HAL) nor reads the coordinator behind its back."""

from __future__ import annotations

from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh import effects as fx
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Action, Bid, Command, Status, Utility

from .test_mesh_mission import run  # noqa: F401  (the fixture)


def test_callbacks_and_queryables_never_wait_for_the_loop(run) -> None:  # noqa: F811
    r = run(["R1", "R2", "R3"])
    p = r.proxies["R1"]
    k = Keys(r.swarm)
    s = r.ctl.session
    r.wait(lambda: p._last_sent[0] is not None and p.coord.live == {"R1", "R2", "R3"}, what="R1's first status")
    with p._lock:  # the loop is stuck inside a step (a slow HAL call, say): it handles nothing
        # the queryables still answer: status and utility from what the loop last built
        got = {codec.decode(payload).body.__class__ for _, payload in s.get(f"{k.prefix}/robot/R1/*", timeout=10.0)}
        assert {Status, Utility} <= got
        bids = [codec.decode(payload).body for _, payload in
                s.get(k.call_for_bids("m", "s"), fx.Call("help", "R2").encode(), timeout=10.0, expected=3)]
        assert "R1" in {b.robot for b in bids if isinstance(b, Bid)}
        # commands are decoded and queued, not handled: the coordinator is untouched meanwhile (the
        # loop thread may hold the first, waiting for the lock; the second waits in the queue)
        for _ in range(2):
            r.command(Command("R1", Action.REMOVE, args=(("reassign", "0"),)))
        r.wait(lambda: p._q.qsize() >= 1, what="the commands queued")
        assert not p.coord.removed
    r.wait(lambda: p.coord.removed, what="the loop to handle the queued command")
