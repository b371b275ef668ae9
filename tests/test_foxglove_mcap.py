"""The Foxglove channels of a recording: a recorded demo read by the ``mcap`` Python reader and by
Foxglove's own TypeScript reader (@mcap/core, in node), every Foxglove message decoded with its schema
(protobuf from the descriptor set stored in the file, JSON against its JSON Schema); ``--no-foxglove``
leaves them out; replay never republishes them.

The node packages (tests/foxglove_node/package.json, pinned) are installed with npm into a cache
folder this module controls (``$UBSWARM_NODE_CACHE`` or ~/.cache/ubswarm-tests/foxglove-node-<hash>),
once; node and npm come from Debian's packages (installed by the test when it runs as root and they
are missing); without them the node test skips, except under CI=true, where it fails.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from ubswarm_mesh.cli.main import main
from ubswarm_mesh.foxglove.translate import TOPICS
from ubswarm_mesh.recording import format as fmt

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
NODE_DIR = ROOT / "tests" / "foxglove_node"
ROBOTS = {"R1", "R2", "R3", "R4", "R5"}


def ubswarm(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ubswarm_mesh.cli.main", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20 simulated seconds demo recorded with its Foxglove channels (the default)."""
    d = tmp_path_factory.mktemp("fox")
    path = d / "run.mcap"
    p = ubswarm("demo", "--no-fault", "--max-time", "20", "--record", str(path), "--out", str(d / "report"))
    assert p.returncode in (0, 1), p.stderr[-2000:]  # 1: 20 s do not finish the mission (expected)
    return path


def _protobuf_class(schema: Any) -> Any:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)  # the SDK lists dependencies first
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _python_read(path: Path) -> dict[str, Any]:
    """Every Foxglove message of ``path`` decoded with its channel's schema by the mcap Python reader."""
    import jsonschema
    from google.protobuf.json_format import MessageToDict
    from mcap.reader import make_reader

    decoders: dict[int, Any] = {}
    counts: Counter[str] = Counter()
    robots: dict[str, set[str]] = {}
    out: dict[str, Any] = {"frames": set(), "arena": set(), "levels": Counter(), "battery": {}, "truth_ents": set(),
                           "channels": {}}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.metadata.get("ubswarm") != "foxglove":
                continue
            out["channels"][channel.topic] = (schema.name, schema.encoding, channel.message_encoding,
                                              channel.metadata.get("source"))
            dec = decoders.get(schema.id)
            if dec is None:
                if channel.message_encoding == "protobuf":
                    assert schema.encoding == "protobuf"
                    cls = _protobuf_class(schema)
                    dec = decoders[schema.id] = lambda b, cls=cls: MessageToDict(cls.FromString(b))
                else:
                    assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
                    v = jsonschema.Draft202012Validator(json.loads(schema.data))

                    def dec(b: bytes, v: Any = v) -> Any:
                        obj = json.loads(b)
                        v.validate(obj)
                        return obj

                    decoders[schema.id] = dec
            obj = dec(message.data)
            counts[channel.topic] += 1
            if channel.topic == "/robots":
                for e in obj["entities"]:
                    robots.setdefault(e["id"], set()).add({kv["key"]: kv.get("value", "") for kv in e["metadata"]}["state"])
                    assert e["cubes"] and e["texts"][0]["text"].startswith(e["id"])
            elif channel.topic in ("/tf", "/sim/truth/tf"):
                out["frames"].add((channel.topic, obj["parentFrameId"], obj["childFrameId"]))
            elif channel.topic == "/arena":
                out["arena"] |= {e["id"].split("/")[0] for e in obj["entities"]}
            elif channel.topic == "/log":
                out["levels"][obj.get("level", "UNKNOWN")] += 1
                assert obj["message"]
            elif channel.topic == "/battery":
                out["battery"] = obj
            elif channel.topic == "/sim/truth/scene":
                out["truth_ents"] |= {e["id"] for e in obj["entities"]}
    out["counts"], out["robots"] = counts, robots
    return out


def test_the_mcap_python_reader_decodes_every_foxglove_channel_of_a_recorded_demo(recorded: Path) -> None:
    got = _python_read(recorded)
    ch = got["channels"]
    for topic in ("/robots", "/tf", "/log", "/claims", "/battery", "/utilities", "/arena", "/sim/truth/tf",
                  "/sim/truth/scene"):
        assert got["counts"][topic] > 0, f"no {topic} in {sorted(got['counts'])}"
        t = TOPICS[topic]
        assert ch[topic][0] == t.schema and ch[topic][2] == t.encoding
    assert ch["/robots"][:3] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    assert ch["/tf"][:3] == ("foxglove.FrameTransform", "protobuf", "protobuf")
    # every robot, as a box with its state; its estimated pose as a frame; its true pose only on /sim/truth
    assert set(got["robots"]) == ROBOTS
    assert all(states for states in got["robots"].values())
    assert {f[2] for f in got["frames"] if f[0] == "/tf"} == ROBOTS
    assert {f[2] for f in got["frames"] if f[0] == "/sim/truth/tf"} == {f"{r}/true" for r in ROBOTS}
    assert {f[1] for f in got["frames"]} == {"world"}
    assert ch["/sim/truth/tf"][3] == ch["/sim/truth/scene"][3] == "simulator" and ch["/tf"][3] == "mesh"
    assert "dummy" in got["truth_ents"]
    assert {"wall", "goal"} <= got["arena"]
    assert set(got["battery"]) == ROBOTS and all(v > 0 for v in got["battery"].values())
    assert got["levels"]["INFO"] > 0


def test_replay_reads_only_the_raw_channels_of_a_recording_with_foxglove_ones(recorded: Path) -> None:
    rec = fmt.read(recorded)
    keys = {it.key for it in rec.items()}
    assert rec.complete and keys and all(k.startswith("ubswarm/") for k in keys)
    assert not keys & set(TOPICS)


def test_no_foxglove_leaves_them_out_and_record_from_adds_them_to_an_old_recording(recorded: Path, tmp_path: Path) -> None:
    plain, again = tmp_path / "plain.mcap", tmp_path / "again.mcap"
    assert main(["record", "--from", str(recorded), "--no-foxglove", "-o", str(plain)]) == 0
    assert main(["record", "--from", str(plain), "-o", str(again)]) == 0
    assert _python_read(plain)["counts"] == Counter()
    again_got = _python_read(again)
    assert set(again_got["robots"]) == ROBOTS and again_got["counts"]["/tf"] > 0
    assert "/sim/truth/tf" not in again_got["counts"]  # the simulator's truth is not on the mesh
    items = lambda p: [(i.t_ns, i.key, i.payload, i.alive) for i in fmt.read(p).items()]  # noqa: E731
    assert items(plain) == items(recorded) == items(again)


def test_demo_record_no_foxglove_writes_raw_channels_only(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    p = ubswarm("demo", "--no-fault", "--max-time", "3", "--record", str(path), "--no-foxglove",
                "--out", str(tmp_path / "report"))
    assert p.returncode in (0, 1), p.stderr[-2000:]
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.channels
    assert {c.metadata.get("ubswarm") for c in summary.channels.values()} <= {"message", "liveliness", "raw"}


# ------------------------------------------------------------------ node


def node_reader() -> Path:
    """The folder with tests/foxglove_node's packages installed (npm, once per package.json)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if (node is None or npm is None) and os.geteuid() == 0 and shutil.which("apt-get"):
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
        subprocess.run(["apt-get", "install", "-y", "-qq", "nodejs", "npm"], check=True, env=env)
        node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        why = "node and npm are needed for the @mcap/core reader (apt-get install nodejs npm)"
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    spec = (NODE_DIR / "package.json").read_bytes()
    cache = Path(os.environ.get("UBSWARM_NODE_CACHE") or Path.home() / ".cache" / "ubswarm-tests")
    where = cache / f"foxglove-node-{hashlib.sha256(spec).hexdigest()[:12]}"
    if not (where / "node_modules" / "@mcap" / "core").is_dir():
        where.mkdir(parents=True, exist_ok=True)
        (where / "package.json").write_bytes(spec)
        p = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel=error"], cwd=where,
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, f"npm install in {where} failed:\n{p.stderr[-3000:]}"
    shutil.copy(NODE_DIR / "read.mjs", where / "read.mjs")
    return where


def test_foxglove_s_typescript_reader_decodes_every_channel_of_a_recorded_demo(recorded: Path) -> None:
    where = node_reader()
    p = subprocess.run(["node", "read.mjs", str(recorded)], cwd=where, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout)
    py = _python_read(recorded)
    fox = {t: c for t, c in got["channels"].items() if c["kind"] == "foxglove"}
    assert {t: c["messages"] for t, c in fox.items()} == dict(py["counts"])
    assert fox["/robots"]["schema"] == "foxglove.SceneUpdate" and fox["/tf"]["schema"] == "foxglove.FrameTransform"
    assert {c["encoding"] for c in fox.values()} == {"protobuf", "json"}
    assert set(got["robots"]) == ROBOTS
    assert set(got["frames"]) == ROBOTS | {f"{r}/true" for r in ROBOTS}
    assert got["logs"] and all(isinstance(x, str) and x for x in got["logs"])
    # every message of the file, raw ones included, decoded: the summary's count
    from mcap.reader import make_reader

    with open(recorded, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and got["messages"] == summary.statistics.message_count
