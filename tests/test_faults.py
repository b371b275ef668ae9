"""One Fault type for what a run injects and what the checkers replay."""

import pytest

from ubswarm_mesh.errors import FaultError
from ubswarm_mesh.faults import Fault, FaultKind
from ubswarm_mesh.mesh import eventlog
from ubswarm_sim.run import driver


def test_the_checkers_and_the_simulator_share_the_type_and_a_kill_is_a_crash():
    assert eventlog.Fault is Fault is driver.Fault
    assert Fault(3.0, "R3", "kill").kind is FaultKind.CRASH
    assert Fault(3.0, "R3", "kill").describe() == "kill R3"
    assert Fault(9.0, "R3", "fail", "cam").describe() == "fail R3.cam"


@pytest.mark.parametrize(
    ("args", "kw", "fragment"),
    [
        ((1.0, "R1", "explode"), {}, "use one of kill, restart"),
        ((1.0, "R1", "cover"), {}, "name the device"),
        ((float("nan"), "R1", "kill"), {}, "finite number >= 0"),
        ((-1.0, "R1", "kill"), {}, ">= 0"),
        ((1.0, "R/1", "kill"), {}, "invalid robot id"),
        ((1.0, "R1", "cover", "cam"), {"via": "usb"}, "use 'command' or 'hal'"),
    ],
)
def test_a_bad_fault_is_one_clear_error(args, kw, fragment):
    with pytest.raises(FaultError, match=fragment):
        Fault(*args, **kw)
