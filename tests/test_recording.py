"""Recording and replay: a recorded demo opens with the mcap reader and replays into `watch` and `status`;
replay republishes the recorded bytes exactly; a torn file stays readable; bad files are one clear error."""

from __future__ import annotations

import json
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import pytest

from ubswarm_mesh.cli.main import main
from ubswarm_mesh.clock import WallClock
from ubswarm_mesh.errors import RecordingError
from ubswarm_mesh.keys import Keys
from ubswarm_mesh.mesh.net import free_port
from ubswarm_mesh.mesh.outbox import Outbox
from ubswarm_mesh.recording import format as fmt
from ubswarm_mesh.recording.recorder import MAX_QUEUE, MeshRecorder
from ubswarm_mesh.recording.replay import Replayer
from ubswarm_mesh.wire import codec
from ubswarm_mesh.wire.messages import Category, Priority, RobotState, Status
from ubswarm_mesh.wire.qos import qos_for

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = {"R1", "R2", "R3", "R4", "R5"}


def ubswarm(*args: str, cwd: Path = ROOT, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def popen(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "ubswarm_mesh.cli.main", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def demo_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quickest demo that still has every robot, tokens, claims and the spec: 20 simulated seconds."""
    d = tmp_path_factory.mktemp("rec")
    path = d / "run.mcap"
    p = ubswarm("demo", "--no-fault", "--max-time", "20", "--record", str(path), "--out", str(d / "report"))
    assert p.returncode in (0, 1), p.stderr[-2000:]  # 1: the 20 s run did not finish the mission (expected)
    assert f"recording: {path}" in p.stdout
    return path


def test_recorded_demo_opens_with_the_mcap_reader_and_every_message_fits_its_json_schema(demo_recording: Path) -> None:
    import jsonschema
    from mcap.reader import make_reader

    with open(demo_recording, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        names = {s.name for s in summary.schemas.values()}
        assert {"ubswarm.status", "ubswarm.claim", "ubswarm.mission_spec", "ubswarm.utility", "ubswarm.liveliness"} <= names
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        validators = {s.id: jsonschema.Draft202012Validator(json.loads(s.data)) for s in summary.schemas.values()}
        by_type: Counter[str] = Counter()
        status_robots, alive = set(), set()
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema is not None  # nothing fell back to msgpack
            data = json.loads(message.data)
            validators[schema.id].validate(data)
            by_type[schema.name] += 1
            if schema.name == "ubswarm.status":
                assert channel.topic.endswith(f"/robot/{data['body']['robot']}/status")
                status_robots.add(data["body"]["robot"])
            if schema.name == "ubswarm.liveliness" and data["alive"]:
                alive.add(channel.topic.rsplit("/", 1)[-1])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert status_robots == ROBOTS and alive == ROBOTS
    assert by_type["ubswarm.claim"] > 0 and by_type["ubswarm.mission_spec"] == 1
    assert sum(by_type.values()) == summary.statistics.message_count
    assert meta["ubswarm"]["clock"] == "mission" and meta["ubswarm"]["format"] == "ubswarm-recording"


def test_readme_snippet_reads_the_recorded_demo(demo_recording: Path) -> None:
    text = (ROOT / "docs" / "recording.md").read_text()
    m = re.search(r"<!-- mcap-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/recording.md lost its mcap reader example"
    p = subprocess.run([sys.executable, "-c", m.group(1)], cwd=demo_recording.parent, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    robots = {line.split()[1] for line in p.stdout.splitlines()}
    assert robots == ROBOTS


def test_replay_into_a_live_watch_status_and_recorder_shows_the_recorded_robots(demo_recording: Path, tmp_path: Path) -> None:
    """`replay` into a fresh swarm: `watch --json` sees every robot's status, `status` gets answers from the
    replay's tokens and queryable, and a `ubswarm record` process hears it all and closes its file on SIGTERM."""
    swarm = f"replay{secrets.token_hex(4)}"
    port = free_port()
    mesh = ["--swarm", swarm, "--connect", f"tcp/127.0.0.1:{port}"]
    again = tmp_path / "again.mcap"
    recorder = popen("record", "-o", str(again), "--json", *mesh)
    player = None
    try:
        player = popen("replay", str(demo_recording), "--speed", "4", "--hold", "--swarm", swarm,
                       "--listen", f"tcp/127.0.0.1:{port}", "--connect", f"tcp/127.0.0.1:{free_port()}")
        w = ubswarm("watch", "--json", "--count", "40", "--duration", "60", *mesh, timeout=120)
        assert w.returncode == 0, w.stderr
        lines = [json.loads(x) for x in w.stdout.splitlines()]
        seen = {m["body"]["robot"] for m in lines if m["type"] == "status"}
        assert seen == ROBOTS, seen
        assert all(m["key"].startswith(f"ubswarm/{swarm}/") for m in lines)
        deadline = time.monotonic() + 60
        while True:  # the replay holds the robots' tokens and answers status gets once it is past them
            s = ubswarm("status", "--json", "--timeout", "3", *mesh, timeout=60)
            assert s.returncode == 0, s.stderr
            robots = json.loads(s.stdout)["robots"]
            if set(robots) == ROBOTS or time.monotonic() > deadline:
                break
        assert set(robots) == ROBOTS
        assert {r["robot"] for r in robots.values()} == ROBOTS
        second = ubswarm("replay", str(demo_recording), *mesh, "--listen", f"tcp/127.0.0.1:{free_port()}", timeout=60)
        assert second.returncode == 2 and "has live robots (R1, R2, R3, R4, R5)" in second.stderr, second.stderr
    finally:
        recorder.send_signal(signal.SIGTERM)
        rec_out, rec_err = recorder.communicate(timeout=60)
        if player is not None:
            player.send_signal(signal.SIGTERM)
            _, err = player.communicate(timeout=60)
    assert player.returncode == 0, err
    assert re.search(r"replayed \d+ messages and 5 token changes", err)
    assert recorder.returncode == 0, rec_err
    assert re.search(r"recorded \d+ messages and \d+ token changes", rec_err)
    summary = json.loads(rec_out)
    assert (summary["dropped"], summary["dropped_tokens"], summary["max_queue"]) == (0, 0, MAX_QUEUE)
    assert "DROPPED" not in rec_err
    again_rec = fmt.read(again)
    items = list(again_rec.items())
    assert again_rec.complete, again_rec.problem  # SIGTERM closed it: summary and footer written
    heard = {it.key.rsplit("/", 2)[-2] for it in items if it.payload is not None and it.key.endswith("/status")}
    assert heard == ROBOTS
    assert {it.key.rsplit("/", 1)[-1] for it in items if it.alive} == ROBOTS


def test_replay_republishes_the_recorded_bytes_in_order_and_keeps_foreign_ones_verbatim(loopback_mesh, tmp_path: Path) -> None:
    """Real sessions: a recorder hears a status stream, a float32 message and garbage; the replay puts the same bytes."""
    a, b, c = loopback_mesh(3)
    keys = Keys(f"t{secrets.token_hex(4)}")
    path = tmp_path / "live.mcap"
    rec = MeshRecorder(b, fmt.RecordingWriter(path, keyexpr=keys.all), keys.all).start()
    _declared(b, a)
    tok = a.declare_token(keys.alive("R7"))
    out = Outbox(a, keys, "R7", WallClock())
    sent: list[tuple[str, bytes]] = []
    for i in range(20):
        env = out.envelope(Status("R7", RobotState.IDLE, float(i), 0.5, 0.0, 2000.0 - i, 0.1))
        sent.append((keys.status("R7"), codec.encode(env)))
    sent.append((keys.status("R8"), msgpack.packb({"v": 1, "type": "status", "x": 1.5}, use_single_float=True)))
    sent.append((keys.status("R9"), b"\xc1 not msgpack"))
    for key, data in sent:
        a.publish(key, data, qos_for(Category.SIMPLE, Priority.DATA))  # reliable: the comparison needs every one
    _wait(lambda: rec.stats.samples >= 22 and rec.stats.tokens >= 1)
    tok.close()
    _wait(lambda: rec.stats.tokens >= 2)
    rec.stop()
    assert rec.stats.samples == 22 and rec.stats.raw == 2 and rec.stats.by_type["status"] == 20

    got: list[tuple[str, bytes]] = []
    alive: list[tuple[str, bool]] = []
    target = Keys(f"t{secrets.token_hex(4)}")
    c.subscribe(target.all, lambda k, p: got.append((k, p)))
    c.watch_liveliness(target.alive_all, lambda k: alive.append((k, True)), lambda k: alive.append((k, False)))
    _declared(c, b)
    recording = fmt.read(path)
    player = Replayer(b, recording, speed=1000.0, swarm=target.swarm)
    player.run()
    _wait(lambda: len(got) >= 22 and len(alive) >= 2)
    player.close()
    assert [p for _, p in got] == [p for _, p in sent]
    assert [k.split("/", 2)[2] for k, _ in got] == [k.split("/", 2)[2] for k, _ in sent]
    assert all(k.startswith(f"{target.prefix}/") for k, _ in got)
    assert alive == [(target.alive("R7"), True), (target.alive("R7"), False)]
    assert recording.complete


class _HeldWriter(fmt.RecordingWriter):
    """The real file writer, held at its first message until the test lets it go: a writer that fell behind."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.holding = threading.Event()
        self.release = threading.Event()

    def sample(self, key: str, payload: bytes, t_ns: int) -> None:
        self.holding.set()
        self.release.wait(120)
        super().sample(key, payload, t_ns)


def test_a_recorder_whose_writer_is_held_drops_and_counts_what_exceeds_its_bound_instead_of_queueing_it(
    loopback_mesh, tmp_path: Path
) -> None:
    a, b = loopback_mesh(2)
    keys = Keys(f"t{secrets.token_hex(4)}")
    path = tmp_path / "held.mcap"
    writer = _HeldWriter(path, keyexpr=keys.all)
    rec = MeshRecorder(b, writer, keys.all, max_queue=5).start()
    qos = qos_for(Category.SIMPLE, Priority.DATA)  # reliable: every message reaches the recorder
    tok = None
    try:
        _declared(b, a)
        a.publish(keys.event("R7"), msgpack.packb({"i": 0}), qos)
        assert writer.holding.wait(30), "the recorder never handed its first message to the writer"
        for i in range(1, 30):  # 1..5 fill the queue, 6..29 find it full
            a.publish(keys.event("R7"), msgpack.packb({"i": i}), qos)
        _wait(lambda: rec.dropped >= 24)
        tok = a.declare_token(keys.alive("R7"))  # a token change finds the queue full too
        _wait(lambda: rec.dropped_tokens >= 1)
        assert (rec.backlog, rec.dropped, rec.dropped_tokens, rec.stats.samples) == (5, 24, 1, 0)
    finally:
        writer.release.set()
        rec.stop()
        if tok is not None:
            tok.close()
    items = list(fmt.read(path).items())
    assert [msgpack.unpackb(it.payload)["i"] for it in items] == list(range(6))  # the first six, in order
    assert (rec.dropped, rec.dropped_tokens) == (24, 1)
    with pytest.raises(ValueError, match="max_queue"):
        MeshRecorder(b, writer, keys.all, max_queue=0)


def test_record_refuses_a_max_queue_below_one_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["record", "-o", str(tmp_path / "x.mcap"), "--max-queue", "0"]) == 2
    err = capsys.readouterr().err
    assert "--max-queue must be >= 1" in err and err.strip().count("\n") == 0
    assert not (tmp_path / "x.mcap").exists()


def test_replay_keeps_the_recorded_gaps_scaled_by_speed(tmp_path: Path, loopback_mesh) -> None:
    (a,) = loopback_mesh(1)
    path = tmp_path / "gaps.mcap"
    w = fmt.RecordingWriter(path, keyexpr="ubswarm/g/**")
    payload = msgpack.packb({"hello": 1})
    for i in range(3):
        w.sample("ubswarm/g/robot/R1/event", payload, 10**18 + i * 400_000_000)  # 0.4 s apart
    w.close()
    t0 = time.monotonic()
    Replayer(a, fmt.read(path), speed=2.0).run()
    assert time.monotonic() - t0 >= 0.4 - 0.01  # 0.8 s recorded at speed 2 (a lower bound only: the machine may be slow)


def test_a_recording_cut_off_mid_write_is_read_up_to_its_last_chunk(tmp_path: Path) -> None:
    """What a kill -9 leaves: the finished chunks on disk, no summary, no footer."""
    path = tmp_path / "torn.mcap"
    w = fmt.RecordingWriter(path, keyexpr="ubswarm/k/**", chunk_size=4096)
    for i in range(500):
        w.sample("ubswarm/k/robot/R1/event", msgpack.packb({"i": i, "pad": "x" * 50}), 10**18 + i)
    w.flush()
    data = path.read_bytes()  # the writer is never closed: what the OS has now
    torn = tmp_path / "cut.mcap"
    torn.write_bytes(data[: len(data) - 100])  # and a chunk torn mid-way for good measure
    r = fmt.read(torn)
    items = list(r.items())
    assert not r.complete and "not closed" in r.problem
    assert 100 < len(items) < 500
    assert [msgpack.unpackb(it.payload)["i"] for it in items] == list(range(len(items)))


def test_a_quiet_recording_ends_a_chunk_every_few_recorded_seconds_so_a_kill_loses_little(tmp_path: Path) -> None:
    path = tmp_path / "quiet.mcap"
    w = fmt.RecordingWriter(path, keyexpr="ubswarm/q/**")  # the default 256 kB would hold all of these
    t0, step = 10**18, int(fmt.CHUNK_SPAN_S * 1e9 / 2)
    for i in range(7):  # 2 statuses per chunk span: chunks end at items 2, 4, 6
        w.sample("ubswarm/q/robot/R1/event", msgpack.packb({"i": i}), t0 + i * step)
    w.flush()
    (tmp_path / "killed.mcap").write_bytes(path.read_bytes())  # never closed
    items = list(fmt.read(tmp_path / "killed.mcap").items())
    assert [msgpack.unpackb(it.payload)["i"] for it in items] == list(range(6))  # only the open chunk is missing


def test_bad_files_are_one_clear_error_with_exit_2(tmp_path: Path, demo_recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    other = tmp_path / "other.mcap"
    from mcap.writer import Writer

    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    for path, why in ((text, "not an MCAP file"), (other, "not a ubswarm recording"), (tmp_path / "none.mcap", "cannot read")):
        assert main(["replay", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.strip().count("\n") == 0 and why in err and str(path) in err
    assert main(["replay", str(demo_recording), "--speed", "0"]) == 2
    assert "--speed" in capsys.readouterr().err
    assert main(["record", "-o", str(demo_recording)]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err
    with pytest.raises(RecordingError, match="not an MCAP file"):
        fmt.read(text)


def _wait(cond, timeout: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.02)



def _declared(subscriber, publisher) -> None:  # type: ignore[no-untyped-def]
    """Wait until ``publisher`` knows the declarations ``subscriber`` made so far (they travel in order)."""
    key = f"ubswarm/_sync{secrets.token_hex(4)}/x"
    with subscriber.declare_token(key):
        publisher.wait_alive(key.rsplit("/", 1)[0] + "/*", [key], timeout=30.0)


def test_record_from_re_encodes_raw_and_back_keeping_every_item(demo_recording: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    raw, back = tmp_path / "raw.mcap", tmp_path / "back.mcap"
    assert main(["record", "--from", str(demo_recording), "--raw", "-o", str(raw)]) == 0
    assert main(["record", "--from", str(raw), "-o", str(back)]) == 0
    assert "(0 kept verbatim)" in capsys.readouterr().err
    items = lambda p: [(i.t_ns, i.key, i.payload, i.alive) for i in fmt.read(p).items()]  # noqa: E731
    assert items(raw) == items(demo_recording) == items(back)
    assert fmt.read(raw).info["encoding"] == "raw" and fmt.read(back).info["clock"] == "mission"
    assert raw.stat().st_size < demo_recording.stat().st_size
