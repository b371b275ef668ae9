"""One source per rule, where a test can see it.

The scans read every module of the package and the simulator (syntax trees, docstrings left out):

* **keys** are built, split and matched only in keys.py: a string with a key segment
  (``.../robot/...``, ``ubswarm/...``, ``/status``), an f-string that starts from a ``prefix``
  (``keys.prefix``, ``HARNESS_PREFIX``, a local ``prefix``), a
  ``split``/``rsplit``/``partition``/``endswith``/``startswith`` on something with a ``/``, or a
  ``"/".join`` is a key by hand;
* **which key a message goes on** is one table (``keys._PLACES``, read by ``key_for`` and
  ``matches_key``): a function that tests a body's type against two message types and calls two
  of the table's key builders is a second table, and an ``Outbox.send_to`` given one of those
  builders' keys picks by hand what ``send`` derives;
* **which claim wins** is ``mesh.claims.supersedes``: an ordering comparison of two ``.epoch``
  values, or a rank table over ``ClaimState`` members, is a second order;
* **when a robot is stale** is the client's ``RobotTable``, with one default
  (``client.views.DEFAULT_STALE_S``): a ``stale_s`` parameter or ``--stale`` option with a number
  of its own is a second timeout.

A line that only looks like one (a URL, an endpoint, a display label) is listed in ``NOT_RULES``
with why.
"""

from __future__ import annotations

import ast
import functools
import re
from collections.abc import Iterator
from pathlib import Path

from ubswarm_mesh.client.views import DEFAULT_STALE_S, RobotTable
from ubswarm_mesh.dashboard.server import Dashboard
from ubswarm_mesh.dashboard.state import SwarmState

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("ubswarm_mesh", "sim")
KEYS_PY = "ubswarm_mesh/keys.py"
HOME = {
    "keys": {KEYS_PY, "ubswarm_mesh/names.py"},  # where keys are built and names checked
    "table": {KEYS_PY},
    "claims": {"ubswarm_mesh/mesh/claims.py"},
    "stale": {"ubswarm_mesh/client/views.py"},
}
_WORDS = ("robot|mission|alive|client|auction|claim|round|spec|progress|record|hal|status|utility|devices|"
          "cmd|event|scan|team|_bench|_harness")
SEGMENT = re.compile(rf"(^|/)(robot|mission|alive|client|auction|claim|round)/|^ubswarm/|(^|\w)/({_WORDS})$|"
                     rf"^/({_WORDS})(/|$)")
STRING_OPS = ("split", "rsplit", "partition", "rpartition", "endswith", "startswith")

# Lines that look like a rule of one source but are something else: (module, a piece of the line, why).
NOT_RULES = [
    ("ubswarm_mesh/wire/jsonschema.py", '"$id": f"ubswarm/{type_name}"', "a JSON-schema $id names a schema"),
    ("ubswarm_mesh/kb/loader.py", 'rest.split("/", 1)', "a board's socket:// URL"),
    ("ubswarm_mesh/kb/loader.py", 'url.startswith("/")', "a board's device path"),
    ("ubswarm_mesh/kb/loader.py", 'url.partition("://")', "a board's URL"),
    ("ubswarm_mesh/kb/boards.py", '"/".join(caps)', "a board's capabilities shown, e.g. read/write"),
    ("ubswarm_mesh/mesh/connect.py", 'endpoint.partition("/")', "a Zenoh endpoint, tcp/<host>:<port>"),
    ("ubswarm_mesh/security/tls.py", 'endpoint.startswith("tls/")', "a Zenoh endpoint, tls/<host>:<port>"),
    ("ubswarm_mesh/bench/roundtrip.py", '"/proc/self/status"', "a Linux process file"),
    ("ubswarm_mesh/bench/soak.py", "rsplit('site-packages/', 1)", "a source file's path in a traceback"),
    ("ubswarm_mesh/bench/failover.py", "'/'.join(str(len(g))", "gateway group sizes shown, e.g. 3/3"),
    ("ubswarm_mesh/dashboard/state.py", '"/".join(p for p in (e.mission, e.subtask) if p)', "an event's label"),
    ("ubswarm_mesh/dashboard/state.py", 'return "/".join(sorted(modes))', "the modes shown, e.g. centralized/decentralized"),
    ("ubswarm_mesh/mesh/coordinator/authority.py", "claim.epoch > old.epoch",
     "after supersedes took the newer claim: did this robot lose its hold to it"),
    ("ubswarm_mesh/mesh/coordinator/authority.py", "claim.epoch <= (cur.epoch if cur else 0) + 1",
     "a relayed claim at most one epoch ahead can be checked against the claim known here"),
]


def _exempt(rel: str, line: str) -> bool:
    return any(rel == m and piece in line for m, piece, _ in NOT_RULES)


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _text(node: ast.JoinedStr) -> str:
    return "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)


def _slash(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and isinstance(node.value, str) and "/" in node.value


def key_offences(tree: ast.AST) -> Iterator[tuple[int, str]]:
    """Keys built or taken apart by hand."""
    docs = _docstrings(tree)
    inner = {id(v) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for v in n.values}
    for node in ast.walk(tree):
        line = getattr(node, "lineno", 0)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs | inner:
            if SEGMENT.search(node.value):
                yield line, repr(node.value)
        elif isinstance(node, ast.JoinedStr):
            first = node.values[0] if node.values else None
            start = first.value if isinstance(first, ast.FormattedValue) else None
            name = start.attr if isinstance(start, ast.Attribute) else start.id if isinstance(start, ast.Name) else ""
            then = node.values[1] if len(node.values) > 1 else None
            slash_next = isinstance(then, ast.Constant) and str(then.value).startswith("/")
            starts_at_prefix = (isinstance(start, ast.Attribute) and name == "prefix") or (
                slash_next and (name.lower().endswith("prefix") or name in ("ROOT", "ALL_SWARMS")))
            if starts_at_prefix or SEGMENT.search(_text(node)):
                yield line, f"f{_text(node)!r}"
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            attr = node.func.attr
            if attr in STRING_OPS and node.args and _slash(node.args[0]):
                yield line, f"{attr}({node.args[0].value!r})"  # type: ignore[attr-defined]
            elif attr == "join" and isinstance(node.func.value, ast.Constant) and node.func.value.value == "/":
                yield line, "'/'.join(...)"


@functools.cache
def _table_builders() -> frozenset[str]:
    """The key builders keys._PLACES maps message types to (read from its source, so this follows it)."""
    tree = ast.parse((ROOT / KEYS_PY).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == "_PLACES":
            return frozenset(c.func.attr for c in ast.walk(node.value)
                             if isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute))
    raise AssertionError("keys.py has no _PLACES table")


MESSAGE_TYPES = {"Status", "Utility", "Devices", "Event", "Scan", "Sighting", "Sync", "Command", "Claim", "Round",
                 "MissionSpec", "Progress", "Record", "Bid"}


def _names(node: ast.AST) -> set[str]:
    return {n.id if isinstance(n, ast.Name) else n.attr for n in ast.walk(node) if isinstance(n, ast.Name | ast.Attribute)}


def _placed(test: ast.AST) -> set[str]:
    """The message types an ``if`` tests a body against (``isinstance(body, T)``)."""
    return {n for c in ast.walk(test) if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)
            and c.func.id == "isinstance" and len(c.args) == 2 for n in _names(c.args[1]) & MESSAGE_TYPES}


def _built(nodes: list[ast.stmt] | ast.AST, builders: frozenset[str]) -> set[str]:
    roots = nodes if isinstance(nodes, list) else [nodes]
    return {c.func.attr for r in roots for c in ast.walk(r)
            if isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute) and c.func.attr in builders}


def table_offences(tree: ast.AST, builders: frozenset[str]) -> Iterator[tuple[int, str]]:
    """A second message -> key table (``if isinstance(body, T): ... keys.<builder>(...)`` for two
    types in one function, a ``match`` on them, or a dict from types to builders), or a key picked
    by hand for a body the table places."""
    for fn in ast.walk(tree):
        if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        placed: dict[str, set[str]] = {}
        for node in ast.walk(fn):
            if isinstance(node, ast.If):
                got = _built(node.body, builders)
                for t in _placed(node.test) if got else ():
                    placed.setdefault(t, set()).update(got)
            elif isinstance(node, ast.match_case):
                got = _built(node.body, builders)
                for t in (_names(node.pattern) & MESSAGE_TYPES) if got else ():
                    placed.setdefault(t, set()).update(got)
        if len(placed) >= 2:
            called = sorted(set().union(*placed.values()))
            yield fn.lineno, f"{fn.name}() maps {', '.join(sorted(placed))} to keys.{', keys.'.join(called)}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            types = [k for k in node.keys if k is not None and _names(k) & MESSAGE_TYPES and isinstance(k, ast.Name)]
            if len(types) >= 2 and len(_built(node, builders)) >= 2:
                yield node.lineno, "a dict from message types to key builders"
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "send_to" \
                and node.args and isinstance(node.args[0], ast.Call) and isinstance(node.args[0].func, ast.Attribute) \
                and node.args[0].func.attr in builders:
            yield node.lineno, f"send_to(keys.{node.args[0].func.attr}(...)): Outbox.send derives that key"


def _mentions_epoch(node: ast.AST) -> bool:
    return any(isinstance(n, ast.Attribute) and n.attr == "epoch" for n in ast.walk(node))


def claim_order_offences(tree: ast.AST) -> Iterator[tuple[int, str]]:
    """A claim ordering of its own: two epochs compared, or ClaimState members ranked."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.Lt | ast.Gt | ast.LtE | ast.GtE) for op in node.ops):
            sides = [node.left, *node.comparators]
            if sum(_mentions_epoch(s) for s in sides) >= 2:
                yield node.lineno, "two epochs compared (use mesh.claims.supersedes)"
        elif isinstance(node, ast.Dict):
            states = [k for k in node.keys if isinstance(k, ast.Attribute) and isinstance(k.value, ast.Name)
                      and k.value.id == "ClaimState"]
            if len(states) >= 2 and all(isinstance(v, ast.Constant) and isinstance(v.value, int) for v in node.values):
                yield node.lineno, "a rank of ClaimState members (use mesh.claims.supersedes)"


def stale_offences(tree: ast.AST) -> Iterator[tuple[int, str]]:
    """A stale-robot timeout of its own."""
    for node in ast.walk(tree):
        if isinstance(node, ast.arguments):
            args = [*node.posonlyargs, *node.args]
            pairs = list(zip(args[len(args) - len(node.defaults):], node.defaults, strict=True)) + \
                [(a, d) for a, d in zip(node.kwonlyargs, node.kw_defaults, strict=True) if d is not None]
            for a, d in pairs:
                if a.arg == "stale_s" and isinstance(d, ast.Constant):
                    yield d.lineno, f"stale_s defaults to {d.value!r} (use client.views.DEFAULT_STALE_S)"
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and node.args[0].value == "--stale":
            for kw in node.keywords:
                if kw.arg == "default" and isinstance(kw.value, ast.Constant):
                    yield kw.value.lineno, f"--stale defaults to {kw.value.value!r} (use client.views.DEFAULT_STALE_S)"


def offences(path: Path, base: Path = ROOT) -> list[str]:
    """Every offence of ``path`` against the rules whose home it is not, as ``module:line: what``."""
    rel = path.relative_to(base).as_posix()
    text = path.read_text()
    tree = ast.parse(text, str(path))
    lines = text.splitlines()
    scans = {"keys": key_offences(tree), "table": table_offences(tree, _table_builders()),
             "claims": claim_order_offences(tree), "stale": stale_offences(tree)}
    found = []
    for rule, hits in scans.items():
        if rel in HOME[rule]:
            continue
        found += [f"{rel}:{n}: {what}" for n, what in hits if not _exempt(rel, lines[n - 1])]
    return sorted(set(found), key=lambda s: (s.split(":")[0], int(s.split(":")[1]), s))


def _tree() -> list[Path]:
    return sorted(p for d in SCANNED for p in (ROOT / d).rglob("*.py"))


def test_every_rule_has_one_source():
    bad = [o for path in _tree() for o in offences(path)]
    assert not bad, ("one source per rule: build, split and match keys with ubswarm_mesh.keys (and publish with "
                     "Outbox.send), order claims with mesh.claims.supersedes, fold robots with "
                     "client.views.RobotTable:\n" + "\n".join(bad))


def test_every_exemption_is_still_needed():
    """A NOT_RULES line that no longer exists is removed, so the list says only what is true."""
    for module, piece, why in NOT_RULES:
        assert piece in (ROOT / module).read_text(), f"{module} no longer has {piece!r} ({why}): drop the exemption"


def test_the_scans_see_each_rule_broken(tmp_path):
    f = tmp_path / "x.py"
    f.write_text('"""robot/R1/status in a docstring is prose."""\n'
                 'def k(keys, rid, key, new, old, stale_s=3.0):\n'
                 '    a = f"{keys.prefix}/robot/{rid}/status"\n'
                 '    b = "ubswarm/demo/alive/*", f"{HARNESS_PREFIX}/sync{rid}"\n'
                 '    c = key.endswith("/status") and "/".join(("x", rid))\n'
                 '    d = (new.epoch, 1) > (old.epoch, 0)\n'
                 '    e = {ClaimState.DONE: 2, ClaimState.HELD: 1}\n'
                 '    return key.rsplit("/", 1)[-1]\n'
                 'def place(keys, body, outbox):\n'
                 '    if isinstance(body, Status):\n'
                 '        return keys.status(body.robot)\n'
                 '    if isinstance(body, Claim):\n'
                 '        outbox.send_to(keys.cmd(body.holders[0]), body)\n'
                 '        return keys.claim(body.mission, body.subtask, "me")\n')
    assert [o.split(": ", 1)[1] for o in offences(f, tmp_path)] == [
        "stale_s defaults to 3.0 (use client.views.DEFAULT_STALE_S)",
        "f'{}/robot/{}/status'",
        "'ubswarm/demo/alive/*'",
        "f'{}/sync{}'",
        "'/'.join(...)",
        "'/status'",
        "endswith('/status')",
        "two epochs compared (use mesh.claims.supersedes)",
        "a rank of ClaimState members (use mesh.claims.supersedes)",
        "rsplit('/')",
        "place() maps Claim, Status to keys.claim, keys.cmd, keys.status",
        "send_to(keys.cmd(...)): Outbox.send derives that key",
    ]


def test_publishing_and_taking_read_one_table():
    """Whatever key_for places a message on, matches_key takes it there and nowhere else."""
    from ubswarm_mesh.keys import Keys, key_for, matches_key
    from ubswarm_mesh.wire.messages import (
        Action,
        Bid,
        Claim,
        Command,
        Event,
        EventType,
        Progress,
        RobotState,
        Round,
        Status,
        Utility,
    )

    k = Keys("demo")
    bodies = [Status("R1", RobotState.IDLE, 0.0, 0.0, 0.0, 100.0, 1.0), Utility("R1", ()),
              Event("R1", EventType.JOINED), Command("R2", Action.KILL), Claim("m", "s", ("R1",), 1.0, 1),
              Round("m", "s", "R1", "failure", (), "R2", 2), Progress("m", ()), Bid("m", "s", "R3", 0.5, 0.5, True)]
    keys = [key_for(k, b, "R1") for b in bodies]
    assert len(set(keys)) == len(keys)
    for i, body in enumerate(bodies):
        assert [matches_key(key, body) for key in keys] == [j == i for j in range(len(keys))], body
    assert key_for(k, bodies[3], "tool") == k.cmd("R2")  # a command goes to its target, whoever sends it


def test_one_stale_timeout_for_every_tool():
    import inspect

    from ubswarm_mesh.client.swarm import Swarm

    assert SwarmState("s").stale_s == RobotTable().stale_s == DEFAULT_STALE_S
    for fn in (Swarm.__init__, Dashboard.__init__):
        assert inspect.signature(fn).parameters["stale_s"].default == DEFAULT_STALE_S
