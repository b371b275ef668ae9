"""One table of message codes (firmware/protocol.def) feeds both sides; the firmware builds and its host tests pass."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.firmware_tools import BUILD, ELF, FIRMWARE, ensure_tools, make
from ubswarm_mesh.serial import codes
from ubswarm_mesh.serial.protocol import Hello, Kind, Msg, ScanEntry, ScanReport, State

TABLES = {
    "MSG": codes.Msg,
    "ERR": codes.Err,
    "KIND": codes.Kind,
    "STATE": codes.State,
    "ATTR": codes.Attr,
    "BOARD": codes.BoardType,
    "REASON": codes.Reason,
}

DUMP = r"""
#include <stdio.h>
#include "protocol.h"
int main(void) {
#define UBS_CONST(n, v, d) printf("CONST %s %lu\n", #n, (unsigned long)UBS_##n);
#include "../protocol.def"
#define UBS_MSG(n, v, d) printf("MSG %s %u\n", #n, (unsigned)UBS_MSG_##n);
#include "../protocol.def"
#define UBS_ERR(n, v, d) printf("ERR %s %u\n", #n, (unsigned)UBS_ERR_##n);
#include "../protocol.def"
#define UBS_KIND(n, v, d) printf("KIND %s %u\n", #n, (unsigned)UBS_KIND_##n);
#include "../protocol.def"
#define UBS_STATE(n, v, d) printf("STATE %s %u\n", #n, (unsigned)UBS_STATE_##n);
#include "../protocol.def"
#define UBS_ATTR(n, v, d) printf("ATTR %s %u\n", #n, (unsigned)UBS_ATTR_##n);
#include "../protocol.def"
#define UBS_BOARD(n, v, d) printf("BOARD %s %u\n", #n, (unsigned)UBS_BOARD_##n);
#include "../protocol.def"
#define UBS_REASON(n, v, d) printf("REASON %s %u\n", #n, (unsigned)UBS_REASON_##n);
#include "../protocol.def"
    return 0;
}
"""


def test_generated_python_codes_are_up_to_date_with_the_table() -> None:
    proc = subprocess.run([sys.executable, str(FIRMWARE / "gen_codes.py"), "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_python_enums_equal_the_compiled_c_header() -> None:
    ensure_tools()
    out_dir = BUILD / "host"
    out_dir.mkdir(parents=True, exist_ok=True)
    src = out_dir / "dump_codes.cpp"
    src.write_text(DUMP)
    exe = out_dir / "dump_codes"
    subprocess.run(["g++", "-std=c++11", f"-I{FIRMWARE / 'include'}", "-o", str(exe), str(src)], check=True)
    lines = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split("\n")
    from_c: dict[str, dict[str, int]] = {}
    for line in filter(None, lines):
        table, name, value = line.split()
        from_c.setdefault(table, {})[name] = int(value)
    assert from_c.pop("CONST") == codes.CONST
    assert set(from_c) == set(TABLES)
    for table, enum in TABLES.items():
        assert from_c[table] == {m.name: m.value for m in enum}, table


def test_codes_are_unique_within_each_table() -> None:
    for enum in TABLES.values():
        assert len({m.value for m in enum}) == len(list(enum)), enum


def test_scan_report_and_hello_bodies_roundtrip() -> None:
    rep = ScanReport(reason=1, entries=(ScanEntry(7, Kind.ULTRASONIC, State.OK), ScanEntry(15, Kind.SONAR, State.ABSENT)))
    assert ScanReport.parse(rep.to_bytes()) == rep
    hello = Hello(board=1, protocol=1, firmware=(0, 1, 0), uid=bytes(range(8)))
    assert Hello.parse(hello.to_bytes()) == hello and hello.board_name == "uno"
    assert Msg.HELLO < Msg.OK


def test_firmware_builds_for_the_uno_with_avr_gcc() -> None:
    out = make("all")
    assert ELF.exists() and (BUILD / "ubswarm.hex").exists()
    # avr-size's table: text + data must fit the Uno's 32 KiB flash (less the 512-byte boot loader)
    sizes = [line.split() for line in out.splitlines() if line.strip().endswith("ubswarm.elf")]
    text, data, bss = (int(x) for x in sizes[-1][:3])
    assert text + data <= 32 * 1024 - 512 and data + bss < 2048 - 512  # leave RAM for the stack
    head = ELF.read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and int.from_bytes(head[18:20], "little") == 83  # EM_AVR


def test_firmware_core_host_unit_tests_pass() -> None:
    out = make("host-test")
    tail = [line for line in out.splitlines() if line.endswith("0 failed")]
    assert tail, out


@pytest.mark.parametrize("target", ["sim"])
def test_simulator_harness_builds(target: str) -> None:
    make(target)
    assert (BUILD / "ubswarm-sim").exists()
