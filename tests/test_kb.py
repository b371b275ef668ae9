"""The TOML loader: good files become frozen values, every bad file a one-line ConfigError."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ubswarm_mesh.errors import ConfigError
from ubswarm_mesh.kb import (
    Device,
    DeviceClass,
    Fleet,
    Gains,
    Mission,
    Pose,
    Robot,
    SubTask,
    WorkType,
    check_mission_against_fleet,
    fleet_path,
    load_fleet,
    load_fleet_for,
    load_mission,
    parse_fleet,
    parse_mission,
)

FLEET = """\
[fleet]
name = "lab"

[[robot]]
id = "R1"
board = "uno"
url = "socket://r1.local:5000"
slip = 1.2
battery_mah = 2000
capacity_mah = 2500
pose = [1.0, 2.0, 0.5]
speed_mps = 0.25

[[robot.device]]
name = "wheel"
kind = "servo"
model = "FS90R"
pins = [9]
current_ma = 150

[[robot.device]]
name = "range"
kind = "sonar"
model = "LV-EZ1"
pins = ["A0"]
current_ma = 3

[[robot.device]]
name = "arm"
kind = "arm"
pins = [5, 6]
dof = 2
current_ma = 500

[[robot]]
id = "R2"
board = "paper"
battery_mah = 1000

[[robot.device]]
name = "cam"
kind = "camera"
current_ma = 100

[[robot.device]]
name = "enc"
kind = "encoder"
pins = [2]
current_ma = 10
"""

MISSION = """\
[mission]
id = "m1"
task = "test task"
budget_s = 300
robots = ["R1", "R2"]
fleet = "lab.toml"

[mission.gains]
u1 = 0.1
u2 = 2
K = 5
t_out = 1.5

[[subtask]]
id = "look"
work = ["sensing"]
duration_s = 30
requires = ["camera"]

[[subtask]]
id = "lift"
work = ["manipulation", "navigation"]
duration_s = 20
rate_act_ma = 400
location = [3, 4]
after = ["look"]
requires = ["arm"]
allowed = ["R1"]

[scenario]
world = "arena"
goal = [1, 2]
fault = { at = 100, robot = "R2", device = "cam" }
"""


def write(tmp_path: Path, text: str, name: str = "kb.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def fails(loader, path: Path, entry: str | None, *words: str) -> ConfigError:
    """Assert loading fails with one line naming the file, the entry and every word."""
    with pytest.raises(ConfigError) as info:
        loader(path)
    err = info.value
    msg = str(err)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: "), msg
    assert err.file == str(path)
    if entry is not None:
        assert err.entry == entry, msg
        assert f": {entry}: " in msg
    for w in words:
        assert w in msg, msg
    return err


def fleet_with(tmp_path: Path, old: str, new: str, count: int = 1) -> Path:
    assert old in FLEET
    return write(tmp_path, FLEET.replace(old, new, count))


def mission_with(tmp_path: Path, old: str, new: str) -> Path:
    assert old in MISSION
    return write(tmp_path, MISSION.replace(old, new, 1))


# ------------------------------------------------------------------ good files


def test_good_fleet_loads_into_frozen_values(tmp_path: Path) -> None:
    path = write(tmp_path, FLEET)
    fleet = load_fleet(path)
    r1 = Robot(
        id="R1",
        board="uno",
        url="socket://r1.local:5000",
        slip=1.2,
        battery_mah=2000.0,
        capacity_mah=2500.0,
        devices=(
            Device("wheel", DeviceClass.SERVO, "FS90R", (9,), 150.0),
            Device("range", DeviceClass.SONAR, "LV-EZ1", (14,), 3.0),
            Device("arm", DeviceClass.ARM, "", (5, 6), 500.0, dof=2),
        ),
        pose=Pose(1.0, 2.0, 0.5),
        speed_mps=0.25,
    )
    r2 = Robot(
        id="R2",
        board="paper",
        url="virtual",
        slip=1.0,
        battery_mah=1000.0,
        capacity_mah=1000.0,
        devices=(
            Device("cam", DeviceClass.CAMERA, "", (), 100.0),
            Device("enc", DeviceClass.ENCODER, "", (2,), 10.0),
        ),
    )
    assert fleet == Fleet(name="lab", robots=(r1, r2), source=str(path))
    assert fleet.robot("R1").draw_ma(WorkType.MANIPULATION) == 500.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        fleet.robots[0].battery_mah = 1  # type: ignore[misc]
    hash(fleet)


def test_good_mission_loads_into_frozen_values(tmp_path: Path) -> None:
    path = write(tmp_path, MISSION)
    mission = load_mission(path)
    expected = Mission(
        id="m1",
        task="test task",
        subtasks=(
            SubTask(
                id="look",
                work=frozenset({WorkType.SENSING}),
                duration_s=30.0,
                requires=frozenset({DeviceClass.CAMERA}),
            ),
            SubTask(
                id="lift",
                work=frozenset({WorkType.MANIPULATION, WorkType.NAVIGATION}),
                duration_s=20.0,
                rate_act_ma=400.0,
                location=(3.0, 4.0),
                after=("look",),
                requires=frozenset({DeviceClass.ARM}),
                allowed=("R1",),
            ),
        ),
        gains=Gains(u1=0.1, u2=2.0, K=5, t_out=1.5),
        budget_s=300.0,
        robots=("R1", "R2"),
        scenario="arena",
        params=(
            ("fault", (("at", 100), ("device", "cam"), ("robot", "R2"))),
            ("goal", (1, 2)),
            ("world", "arena"),
        ),
        source=str(path),
        fleet="lab.toml",
    )
    assert mission == expected
    assert dict(mission.param("fault"))["robot"] == "R2"  # type: ignore[arg-type]
    hash(mission)
    with pytest.raises(dataclasses.FrozenInstanceError):
        mission.budget_s = 1  # type: ignore[misc]


def test_defaults(tmp_path: Path) -> None:
    mission = parse_mission(
        {"mission": {"id": "m"}, "subtask": [{"id": "a", "work": ["navigation"], "duration_s": 1}]}
    )
    assert mission.task == "m" and mission.gains == Gains() and mission.budget_s == 600.0
    assert mission.scenario is None and mission.params == () and mission.fleet is None
    assert mission.subtasks[0].location is None and mission.subtasks[0].robots == 1


def test_mission_fleet_resolved_and_checked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    write(tmp_path, FLEET, "lab.toml")
    (tmp_path / "sub" / "deeper").mkdir(parents=True)
    path = write(tmp_path / "sub" / "deeper", MISSION, "m.toml")
    monkeypatch.chdir(tmp_path / "sub")
    mission = load_mission(path)
    assert fleet_path(mission) == tmp_path / "lab.toml"
    assert load_fleet_for(mission).name == "lab"


def test_mission_fleet_missing(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'fleet = "lab.toml"', 'fleet = "nowhere/lab.toml"')
    fails(
        lambda p: fleet_path(load_mission(p), cwd=tmp_path), path, "[mission] > fleet", "not found"
    )
    bare = mission_with(tmp_path, 'fleet = "lab.toml"\n', "")
    fails(
        lambda p: load_fleet_for(load_mission(p)),
        bare,
        "[mission]",
        "names no fleet",
        "add fleet =",
    )


# ------------------------------------------------------------------ file-level errors


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.toml"
    fails(load_fleet, path, None, "file not found", "check the path")
    fails(load_mission, path, None, "file not found")


def test_bad_toml_syntax_has_line_and_chains(tmp_path: Path) -> None:
    path = write(tmp_path, '[fleet]\nname = "x"\nbattery = = 3\n')
    err = fails(load_fleet, path, None, "bad TOML syntax", "line 3", "fix")
    assert isinstance(err.__cause__, tomllib.TOMLDecodeError)


# ------------------------------------------------------------------ fleet errors


def test_unknown_board(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'board = "uno"', 'board = "nano"')
    fails(
        load_fleet,
        path,
        "robot R1 > board",
        "unknown board 'nano'",
        "use one of due, max32, mega2560, paper, uno",
    )


def test_pin_out_of_range(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, "pins = [9]", "pins = [42]")
    fails(
        load_fleet,
        path,
        "robot R1 > device wheel > pins",
        "pin 42 is not on uno",
        "use one of 0-19",
    )
    path = fleet_with(tmp_path, 'pins = ["A0"]', 'pins = ["A7"]')
    fails(load_fleet, path, "robot R1 > device range > pins", "A0-A5")


def test_two_devices_on_one_pin(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, "pins = [5, 6]", "pins = [9, 6]")
    fails(
        load_fleet,
        path,
        "robot R1 > device arm",
        "pin 9 is already used by device 'wheel'",
        "free pin",
    )


def test_analog_device_on_digital_pin(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'pins = ["A0"]', "pins = [7]")
    fails(
        load_fleet, path, "robot R1 > device range", "sonar needs an analog pin", "use one of 14-19"
    )


def test_infrared_on_digital_pin(tmp_path: Path) -> None:
    path = fleet_with(
        tmp_path,
        'kind = "sonar"\nmodel = "LV-EZ1"\npins = ["A0"]',
        'kind = "infrared"\nmodel = "LV-EZ1"\npins = [8]',
    )
    fails(load_fleet, path, "robot R1 > device range", "infrared needs an analog pin")


def test_digital_device_on_analog_only_pin(tmp_path: Path) -> None:
    text = FLEET.replace('kind = "encoder"\npins = [2]', 'kind = "servo"\npins = ["A3"]')
    path = write(tmp_path, text)
    fails(
        load_fleet,
        path,
        "robot R2 > device enc",
        "servo needs a digital pin",
        "analog-only",
        "use one of 4-24",
    )


def test_device_on_serial_pins(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, "pins = [9]", "pins = [1]")
    fails(load_fleet, path, "robot R1 > device wheel", "serial TX", "reserved", "move the servo")


def test_encoder_needs_interrupt_pin(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'kind = "encoder"\npins = [2]', 'kind = "encoder"\npins = [5]')
    fails(
        load_fleet,
        path,
        "robot R2 > device enc",
        "encoder needs an interrupt pin",
        "use one of 2, 3",
    )


def test_camera_with_pins(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'kind = "camera"', 'kind = "camera"\npins = [5]')
    fails(load_fleet, path, "robot R2 > device cam", "bus device", "remove 'pins'")


def test_negative_battery(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, "battery_mah = 2000", "battery_mah = -5")
    fails(load_fleet, path, "robot R1 > battery_mah", "below 0", "give a value >= 0")


def test_battery_above_capacity(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, "battery_mah = 2000", "battery_mah = 3000")
    fails(
        load_fleet,
        path,
        "robot R1 > battery_mah",
        "more than capacity_mah = 2500",
        "lower battery_mah",
    )


def test_unknown_key_typo(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, "battery_mah = 2000", "baterry_mah = 2000\nbattery_mah = 2000")
    fails(
        load_fleet,
        path,
        "robot R1",
        "unknown key 'baterry_mah'",
        "did you mean 'battery_mah'?",
        "allowed keys: battery_mah, board",
    )
    path = fleet_with(tmp_path, 'model = "FS90R"', 'modle = "FS90R"')
    fails(
        load_fleet, path, "robot R1 > device wheel", "unknown key 'modle'", "did you mean 'model'?"
    )
    path = write(tmp_path, FLEET.replace("[fleet]", "[flet]", 1))
    fails(load_fleet, path, None, "unknown key 'flet'", "did you mean 'fleet'?")


def test_missing_required_key(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'board = "uno"\n', "")
    fails(load_fleet, path, "robot R1", "missing key 'board'", "add board = ...")
    path = write(tmp_path, FLEET.replace('[fleet]\nname = "lab"\n', ""))
    fails(load_fleet, path, None, "missing table [fleet]", "add a [fleet] table")


@pytest.mark.parametrize(
    ("old", "new", "entry", "words"),
    [
        (
            "battery_mah = 2000",
            'battery_mah = "full"',
            "robot R1 > battery_mah",
            ("expected a number", "a string"),
        ),
        ("slip = 1.2", "slip = true", "robot R1 > slip", ("expected a number", "a boolean")),
        (
            "pins = [9]",
            "pins = 9",
            "robot R1 > device wheel > pins",
            ("expected a list", "pins = ["),
        ),
        ("pins = [9]", "pins = [9.5]", "robot R1 > device wheel > pins", ("a number",)),
        ("dof = 2", "dof = 2.0", "robot R1 > device arm > dof", ("expected a whole number",)),
        ("pose = [1.0, 2.0, 0.5]", "pose = [1.0]", "robot R1 > pose", ("expected 2 or 3 numbers",)),
        ('board = "uno"', "board = 3", "robot R1 > board", ("expected a string", 'board = "..."')),
        ("slip = 1.2", "slip = 0", "robot R1 > slip", ("greater than 0",)),
        (
            'url = "socket://r1.local:5000"',
            'url = "ftp://x"',
            "robot R1 > url",
            ("scheme 'ftp' is unknown", "socket://host:port"),
        ),
        (
            'url = "socket://r1.local:5000"',
            'url = "socket://r1.local"',
            "robot R1 > url",
            ("needs a host and a port",),
        ),
        (
            'url = "socket://r1.local:5000"',
            'url = "ttyUSB0"',
            "robot R1 > url",
            ("not a serial port or URL",),
        ),
    ],
)
def test_wrong_value_types(
    tmp_path: Path, old: str, new: str, entry: str, words: tuple[str, ...]
) -> None:
    fails(load_fleet, fleet_with(tmp_path, old, new), entry, *words)


@pytest.mark.parametrize(
    "url",
    ["virtual", "/dev/ttyACM0", "COM3", "socket://10.0.0.2:5000", "rfc2217://gw:4000", "loop://"],
)
def test_urls_accepted(tmp_path: Path, url: str) -> None:
    fleet = load_fleet(fleet_with(tmp_path, 'url = "socket://r1.local:5000"', f'url = "{url}"'))
    assert fleet.robot("R1").url == url


def test_bad_names(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'id = "R1"', 'id = "R/1"')
    fails(load_fleet, path, "robot #1 > id", "invalid robot id 'R/1'", "use 1 to 64 letters, digits")
    path = fleet_with(tmp_path, 'name = "wheel"', 'name = "wheel left"')
    fails(load_fleet, path, "robot R1 > device #1 > name", "invalid device name")
    path = fleet_with(tmp_path, 'name = "lab"', 'name = "lab*"')
    fails(load_fleet, path, "[fleet] > name", "invalid fleet name")


def test_duplicate_robot_ids(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'id = "R2"', 'id = "R1"')
    fails(load_fleet, path, "robot R1", "robot id 'R1' is used twice", "give each robot its own id")


def test_unknown_device_class(tmp_path: Path) -> None:
    path = fleet_with(tmp_path, 'kind = "sonar"', 'kind = "lidar"')
    fails(
        load_fleet,
        path,
        "robot R1 > device range > kind",
        "unknown device class 'lidar'",
        "use one of arm, button, camera",
    )


def test_no_robot(tmp_path: Path) -> None:
    path = write(tmp_path, '[fleet]\nname = "empty"\n')
    fails(load_fleet, path, "robot", "no robot", "add at least one [[robot]]")


# ------------------------------------------------------------------ mission errors


def test_duplicate_subtask_ids(tmp_path: Path) -> None:
    extra = '\n[[subtask]]\nid = "look"\nwork = ["navigation"]\nduration_s = 5\n'
    path = mission_with(tmp_path, "[scenario]", extra + "\n[scenario]")
    fails(load_mission, path, "subtask look", "used twice", "give each sub-task its own id")


def test_ordering_cycle_named(tmp_path: Path) -> None:
    text = MISSION.replace('requires = ["camera"]', 'requires = ["camera"]\nafter = ["lift"]')
    err = fails(
        load_mission,
        write(tmp_path, text),
        "subtask lift > after",
        "ordering cycle",
        "remove one of these 'after' links",
    )
    assert "look -> lift -> look" in str(err) or "lift -> look -> lift" in str(err)


def test_longer_cycle(tmp_path: Path) -> None:
    subs = [
        {"id": "a", "work": ["navigation"], "duration_s": 1, "after": ["c"]},
        {"id": "b", "work": ["navigation"], "duration_s": 1, "after": ["a"]},
        {"id": "c", "work": ["navigation"], "duration_s": 1, "after": ["b"]},
        {"id": "d", "work": ["navigation"], "duration_s": 1},
    ]
    with pytest.raises(ConfigError, match=r"ordering cycle a -> c -> b -> a"):
        parse_mission({"mission": {"id": "m"}, "subtask": subs}, "x.toml")


def test_after_self(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'after = ["look"]', 'after = ["lift"]')
    fails(load_mission, path, "subtask lift > after", "cannot come after itself")


def test_after_unknown(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'after = ["look"]', 'after = ["lok"]')
    fails(
        load_mission,
        path,
        "subtask lift > after",
        "unknown sub-task 'lok'",
        "use one of lift, look",
    )


def test_requires_unknown_class(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'requires = ["arm"]', 'requires = ["arms"]')
    fails(
        load_mission,
        path,
        "subtask lift > requires",
        "unknown device class 'arms'",
        "use one of arm,",
    )


def test_unknown_work(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'work = ["sensing"]', 'work = ["seeing"]')
    fails(
        load_mission,
        path,
        "subtask look > work",
        "unknown kind of work 'seeing'",
        "manipulation, navigation, sensing",
    )


def test_rate_without_its_work(tmp_path: Path) -> None:
    path = mission_with(tmp_path, "rate_act_ma = 400", "rate_sens_ma = 400")
    fails(load_mission, path, "subtask lift > rate_sens_ma", "lacks", 'add "sensing" to work')


def test_mission_unknown_key_and_types(tmp_path: Path) -> None:
    fails(
        load_mission,
        mission_with(tmp_path, "t_out = 1.5", "tout = 1.5"),
        "[mission.gains]",
        "unknown key 'tout'",
        "did you mean 't_out'?",
    )
    fails(
        load_mission,
        mission_with(tmp_path, "K = 5", "K = 2.5"),
        "[mission.gains] > K",
        "expected a whole number",
    )
    fails(
        load_mission,
        mission_with(tmp_path, "duration_s = 30", 'duration_s = "30"'),
        "subtask look > duration_s",
        "expected a number",
    )
    fails(
        load_mission,
        mission_with(tmp_path, "location = [3, 4]", "location = [3, 4, 5]"),
        "subtask lift > location",
        "expected 2 numbers",
    )
    fails(
        load_mission,
        mission_with(tmp_path, 'id = "m1"', 'id = "m 1"'),
        "[mission] > id",
        "invalid mission id",
    )
    fails(
        load_mission,
        mission_with(tmp_path, 'id = "look"', 'id = "lo#k"'),
        "subtask #1 > id",
        "invalid sub-task id",
    )


def test_allowed_outside_team(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'allowed = ["R1"]', 'allowed = ["R9"]')
    fails(load_mission, path, "subtask lift > allowed", "not in [mission] robots", "add it there")


def test_more_robots_than_allowed(tmp_path: Path) -> None:
    path = mission_with(tmp_path, 'allowed = ["R1"]', 'allowed = ["R1"]\nrobots = 2')
    fails(load_mission, path, "subtask lift > robots", "robots = 2 but only 1", "lower robots")


def test_scenario_dates_refused(tmp_path: Path) -> None:
    path = mission_with(tmp_path, "goal = [1, 2]", "goal = [1, 2]\nwhen = 2016-04-01")
    fails(load_mission, path, "[scenario] > when", "use numbers, strings")


# ------------------------------------------------------------------ mission against fleet


def both(tmp_path: Path, mission_text: str, fleet_text: str = FLEET) -> tuple[Mission, Fleet, Path]:
    mpath = write(tmp_path, mission_text, "m.toml")
    return load_mission(mpath), load_fleet(write(tmp_path, fleet_text, "lab.toml")), mpath


def test_mission_matches_fleet(tmp_path: Path) -> None:
    mission, fleet, _ = both(tmp_path, MISSION)
    check_mission_against_fleet(mission, fleet)


def test_unknown_robot_in_mission(tmp_path: Path) -> None:
    mission, fleet, mpath = both(
        tmp_path, MISSION.replace('robots = ["R1", "R2"]', 'robots = ["R1", "R7"]')
    )
    fails(
        lambda _: check_mission_against_fleet(mission, fleet),
        mpath,
        "[mission] > robots",
        "robot 'R7' is not in fleet 'lab'",
        "use one of R1, R2",
    )


def test_unknown_robot_in_allowed(tmp_path: Path) -> None:
    text = MISSION.replace('robots = ["R1", "R2"]\n', "").replace(
        'allowed = ["R1"]', 'allowed = ["R1", "R8"]'
    )
    mission, fleet, mpath = both(tmp_path, text)
    fails(
        lambda _: check_mission_against_fleet(mission, fleet),
        mpath,
        "subtask lift > allowed",
        "robot 'R8'",
        "remove it from allowed",
    )


def test_subtask_no_robot_can_do(tmp_path: Path) -> None:
    mission, fleet, mpath = both(
        tmp_path, MISSION.replace('requires = ["arm"]', 'requires = ["arm", "gripper"]')
    )
    fails(
        lambda _: check_mission_against_fleet(mission, fleet),
        mpath,
        "subtask lift",
        "no robot of fleet 'lab'",
        "R1 lacks gripper",
        "add robots with those devices",
    )


def test_subtask_needs_more_able_robots(tmp_path: Path) -> None:
    text = MISSION.replace('requires = ["camera"]', 'requires = ["camera"]\nrobots = 2')
    mission, fleet, mpath = both(tmp_path, text)
    fails(
        lambda _: check_mission_against_fleet(mission, fleet),
        mpath,
        "subtask look",
        "needs 2 robots at once but only R2",
    )


# ------------------------------------------------------------------ properties

json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 5000)
    | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=20,
)
KEYS = [
    "fleet",
    "robot",
    "mission",
    "subtask",
    "scenario",
    "name",
    "id",
    "board",
    "pins",
    "kind",
    "work",
    "after",
]


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), json_like, max_size=5))
def test_random_documents_only_raise_config_error(doc: dict) -> None:
    for parse in (parse_fleet, parse_mission):
        try:
            parse(doc, "rand.toml")
        except ConfigError as err:
            assert str(err).startswith("rand.toml")


def _paths(node: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _replace(node: object, path: tuple, value: object) -> object:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(node, dict):
        return {**node, head: _replace(node[head], rest, value)}
    assert isinstance(node, list)
    return [_replace(v, rest, value) if i == head else v for i, v in enumerate(node)]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_good_documents_load_or_raise_config_error(data: st.DataObject) -> None:
    for text, parse in ((FLEET, parse_fleet), (MISSION, parse_mission)):
        doc = tomllib.loads(text)
        path = data.draw(st.sampled_from(_paths(doc)))
        mutated = _replace(doc, path, data.draw(json_like.filter(lambda v: v is not None)))
        try:
            parse(mutated, "mut.toml")  # type: ignore[arg-type]
        except ConfigError as err:
            assert str(err).startswith("mut.toml: ")


def test_kb_exports() -> None:
    import ubswarm_mesh.kb as kb
    from ubswarm_mesh.kb import boards, loader, model

    assert len(set(kb.__all__)) == len(kb.__all__)
    for module in (model, boards, loader):
        for name in module.__all__:
            assert getattr(kb, name) is getattr(module, name)
            assert name in kb.__all__
