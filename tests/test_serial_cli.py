"""`ubswarm flash` (in its --dry-run form), `ubswarm boards --url` handshakes, `ubswarm bench serial`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.firmware_tools import FIRMWARE, build_firmware_and_sim, make
from ubswarm_mesh.cli.main import main
from ubswarm_mesh.serial.simboard import SimBoard

FW = FIRMWARE.resolve()


def test_flash_dry_run_prints_the_exact_build_and_avrdude_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["flash", "--port", "/dev/ttyACM0", "--dry-run"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"make -C {FW} BUILD={FW}/build all",
        f"avrdude -p atmega328p -c arduino -P /dev/ttyACM0 -b 115200 -D -U flash:w:{FW}/build/ubswarm.hex:i",
    ]


def test_flash_dry_run_for_a_fleet_robot_compiles_in_its_pins_and_writes_its_id(
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["flash", "--port", "/dev/ttyUSB1", "--fleet", "deploy/fleets/paper.toml", "--robot", "R2",
            "--uid", "0011223344556677", "--dry-run"]
    assert main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "#define UBS_ASSIGNMENTS {5, UBS_KIND_SERVO}, {6, UBS_KIND_SERVO}, {9, UBS_KIND_SERVO}, " \
           "{10, UBS_KIND_SERVO}, {7, UBS_KIND_ULTRASONIC}" in lines[2]
    assert lines[3] == f"make -C {FW} BUILD={FW}/build/R2 ASSIGNMENTS={FW}/build/R2/assignments.h all"
    assert lines[4] == (f"avrdude -p atmega328p -c arduino -P /dev/ttyUSB1 -b 115200 -D -U "
                        f"flash:w:{FW}/build/R2/ubswarm.hex:i -U eeprom:w:0x00,0x11,0x22,0x33,0x44,0x55,0x66,0x77:m")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--uid", "12"], "16 hex digits"),
        (["--fleet", "deploy/fleets/paper.toml", "--robot", "R3"], "'max32' is not supported"),
        (["--fleet", "deploy/fleets/paper.toml", "--robot", "nobody"], "no robot 'nobody'"),
        (["--robot", "R2"], "--fleet and --robot go together"),
    ],
)
def test_flash_bad_input_is_one_line_and_exit_2(argv: list[str], needle: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["flash", "--port", "/dev/ttyACM0", "--dry-run", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1


def test_firmware_built_with_a_robots_assignments_reports_them_in_its_boot_scan(tmp_path: Path) -> None:
    elf, sim = build_firmware_and_sim()
    header = tmp_path / "assignments.h"
    header.write_text("#define UBS_ASSIGNMENTS {7, UBS_KIND_ULTRASONIC}, {16, UBS_KIND_INFRARED}\n")
    out = subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={tmp_path / 'b'}", f"ASSIGNMENTS={header}", "all"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    from ubswarm_mesh.serial.link import BoardLink
    from ubswarm_mesh.serial.protocol import Kind, Msg, ScanReport, State

    with SimBoard(elf=tmp_path / "b" / "ubswarm.elf", sim=sim) as board:
        board.attach(16, "infrared", 0.3)
        link = BoardLink(board.pty, reconnect=False)
        link.open()
        try:
            report = ScanReport.parse(link.request(Msg.SCAN).body)
        finally:
            link.close()
    got = {e.pin: (e.kind, e.state) for e in report.entries}
    assert got == {7: (Kind.ULTRASONIC, State.ABSENT), 16: (Kind.INFRARED, State.OK)}


def test_boards_handshake_lists_port_board_firmware_and_id(capsys: pytest.CaptureFixture[str]) -> None:
    build_firmware_and_sim()
    with SimBoard(uid="0a0b0c0d0e0f1011") as board:
        assert main(["boards", "--url", board.pty, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["port"], r["board"], r["firmware"], r["uid"], r["handshake"]) for r in rows if r["port"] == board.pty] \
        == [(board.pty, "uno", "0.1.0", "0a0b0c0d0e0f1011", "ok")]


def test_boards_handshake_on_a_port_without_firmware_says_why(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["boards", "--url", "loop://", "--reset-wait", "0.3", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)[-1]
    assert row["port"] == "loop://" and "no handshake" in row["handshake"] and row["uid"] == ""


def test_bench_serial_json_reports_simulated_and_wall_figures_beside_the_line_limit() -> None:
    make("all")
    make("sim")
    proc = subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", "bench", "serial", "--rounds", "20",
                           "--stream", "40", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["baud_nominal"] == 115200 and 117000 < r["baud_simulated"] < 118000
    # a round trip cannot beat the two frames' line time, nor a stream the reply line rate
    assert r["rtt_sim_p50_us"] >= r["rtt_limit_us"] > 0
    assert 0 < r["throughput_sim_Bps"] <= r["throughput_limit_Bps"] * 1.001
    # after the handshake nothing is lost; before it, at most the board's boot report, when the
    # port's open (pyserial flushes its input) lands while that report is on the line
    assert r["rtt_wall_p50_us"] > 0 and r["host_rejected"] == 0 and r["open_rejected"] in (0, 1)


def test_a_board_with_a_blank_eeprom_makes_its_own_unique_id(capsys: pytest.CaptureFixture[str]) -> None:
    build_firmware_and_sim()
    with SimBoard() as board:
        assert main(["boards", "--url", board.pty, "--json"]) == 0
    uid = json.loads(capsys.readouterr().out)[-1]["uid"]
    assert len(uid) == 16 and uid != "ff" * 8 and uid != "00" * 8
