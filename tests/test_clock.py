"""The clocks of ubswarm_mesh.clock that need no mesh: the pacer of a simulated run."""

from __future__ import annotations


def test_a_pacer_sleeps_until_the_wall_clock_catches_up_with_the_run(monkeypatch) -> None:
    from ubswarm_mesh import clock as c

    wall = [100.0]
    slept: list[float] = []
    monkeypatch.setattr(c.time, "monotonic", lambda: wall[0])
    monkeypatch.setattr(c.time, "sleep", lambda s: slept.append(s))
    p = c.Pacer(2.0)  # two simulated seconds per wall second
    p.wait(10.0)  # the first call only sets the origin
    wall[0] = 100.5
    p.wait(14.0)  # 4 simulated s = 2 wall s after the origin; 0.5 s went by
    assert slept == [1.5]
    c.Pacer(0).wait(1e9)  # pace 0: never sleeps
    assert slept == [1.5]
