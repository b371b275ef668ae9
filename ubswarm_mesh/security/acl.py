"""The Zenoh ``access_control`` policy a fleet file implies (docs/design.md "Access control").

Pure: a fleet, a swarm and its identities in, a json-able dict out.  Every
process started with ``--secure`` loads the same policy; Zenoh applies it to
what each *directly connected* node sends (ingress), the node named by the
common name of its certificate.  So a router must run it too: behind a
router, a peer sees only the router.

Rules (``P`` = ``ubswarm/<swarm>``):

* default deny, on both flows;
* every identity of the fleet: subscribe, query, declare queryables and
  liveliness subscribers, liveliness queries on ``P/**``; everything we send
  out (egress) to a fleet identity is allowed: readers are not restricted;
* robot ``R`` (and every gateway listing ``R``) may put ``P/robot/R/<topic>``
  for its own topics (not ``cmd``), its claims and rounds
  ``P/mission/*/claim/*/R``, ``P/mission/*/round/*/R``, and the mission-wide
  ``P/mission/*/progress`` and ``P/mission/*/record``; reply on its bid key
  ``P/auction/*/*/R``, its ``status``/``utility``/``devices``, its claims, and
  the catch-up answers ``P/mission/*/spec`` and ``P/mission/*/record``;
  declare the liveliness token ``P/alive/R``;
* the supervisor and the operators may put ``P/robot/*/cmd`` and
  ``P/mission/*/spec``; the supervisor declares ``P/alive/supervisor`` and
  puts its centralized claims ``P/mission/*/claim/*/supervisor``;
* the remote HAL: only operators may query ``P/robot/*/hal/**`` (a deny for
  every other identity but routers, which forward operators' queries; Zenoh
  lets a deny win over an allow) and declare ``P/client/*`` tokens; robot
  ``R`` (and its gateway) replies on ``P/robot/R/hal/*``;
* a router may send anything on ``P/**``: it forwards what it has checked.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from ..keys import HARNESS_ALL, ROBOT_TOPICS, SUPERVISOR_ID, Keys
from .identity import Identity

__all__ = ["READ_MESSAGES", "ALL_MESSAGES", "acl_policy", "to_json5", "writable_by"]

READ_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query",
                 "declare_queryable")
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
OWN_TOPICS = tuple(t for t in ROBOT_TOPICS if t != "cmd")  # cmd is written to a robot, never by it
ANSWERED_TOPICS = ("status", "utility", "devices")  # what a proxy's robot/<rid>/* queryable answers


def writable_by(keys: Keys, rid: str) -> dict[str, tuple[str, ...]]:
    """What robot ``rid`` (or a gateway running it) may send, by message type."""
    return {
        "put": (
            *(keys.robot(rid, t) for t in OWN_TOPICS),
            keys.claims_by(rid),
            keys.rounds_by(rid),
            keys.progress_all,
            keys.records,
        ),
        "reply": (
            keys.auction_queryable(rid),
            *(keys.robot(rid, t) for t in ANSWERED_TOPICS),
            keys.claims_by(rid),
            keys.spec_all,
            keys.records,
            keys.hal_queryable(rid),
            keys.relays_of(rid),
        ),
        "liveliness_token": (keys.alive(rid),),
    }


def _rule(rid: str, messages: Sequence[str], key_exprs: Sequence[str], flows: Sequence[str] = ("ingress",)) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(key_exprs)}


def acl_policy(swarm: str, ids: Sequence[Identity], *, harness: bool = False) -> dict[str, Any]:
    """The ``access_control`` section for a swarm of these identities.

    ``harness``: also let the fleet declare liveliness tokens under ``ubswarm/_harness/**``
    (outside every swarm), where the simulator's lockstep barrier (``demo --secure``)
    and loopback meshes wait for each other; nothing under the swarm's own keys changes.
    """
    keys = Keys(swarm)
    everything = (keys.all,)
    readable = (*everything, *((HARNESS_ALL,) if harness else ()))
    rules: list[dict[str, Any]] = [
        _rule("read", READ_MESSAGES, readable),
        _rule("send-to-fleet", ALL_MESSAGES, readable, flows=("egress",)),
        _rule("command", ("put",), (keys.robots("cmd"), keys.spec_all)),
        _rule("supervisor-token", ("liveliness_token",), (keys.alive(SUPERVISOR_ID),)),
        _rule("supervisor-claims", ("put",), (keys.claims_by(SUPERVISOR_ID),)),
        _rule("client-token", ("liveliness_token",), (keys.clients_all,)),
        {**_rule("no-hal", ("query",), (keys.hal_all,)), "permission": "deny"},
        _rule("forward", ALL_MESSAGES, everything),
    ]
    if harness:
        rules.append(_rule("harness", ("liveliness_token",), (HARNESS_ALL,)))
    subjects: list[dict[str, Any]] = [{"id": "fleet", "cert_common_names": [i.cn(swarm) for i in ids]}]
    subjects += [{"id": f"{i.role}:{i.id}", "cert_common_names": [i.cn(swarm)]} for i in ids]

    def sid(role: str) -> list[str]:
        return [f"{i.role}:{i.id}" for i in ids if i.role == role]

    policies: list[dict[str, Any]] = [
        {"id": "fleet-reads", "rules": ["read", "send-to-fleet", *(["harness"] if harness else [])], "subjects": ["fleet"]},
        {"id": "commands", "rules": ["command"], "subjects": sid("supervisor") + sid("operator")},
        {"id": "supervisor", "rules": ["supervisor-token", "supervisor-claims"], "subjects": sid("supervisor")},
        {"id": "hal-clients", "rules": ["client-token"], "subjects": sid("operator")},
        {"id": "no-hal", "rules": ["no-hal"],
         "subjects": [f"{i.role}:{i.id}" for i in ids if i.role not in ("operator", "router")]},
    ]
    if sid("router"):
        policies.append({"id": "routers", "rules": ["forward"], "subjects": sid("router")})
    for r in (i for i in ids if i.role == "robot"):
        allowed = writable_by(keys, r.id)
        names = []
        for msg, exprs in allowed.items():
            name = f"robot:{r.id}:{msg}"
            rules.append(_rule(name, (msg,), exprs))
            names.append(name)
        writers = [f"robot:{r.id}"] + [f"gateway:{g.id}" for g in ids if g.role == "gateway" and r.id in g.robots]
        policies.append({"id": f"writes-as:{r.id}", "rules": names, "subjects": writers})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": [p for p in policies if p["subjects"]]}


def to_json5(policy: dict[str, Any], *, header: str = "") -> str:
    """The policy as a readable json5 document (a Zenoh config fragment): one rule, subject or policy a line."""
    out = [f"// {h}" if h else "//" for h in header.splitlines()]
    out += ["{", "  access_control: {"]
    for k, v in policy.items():
        if isinstance(v, list):
            out.append(f"    {k}: [")
            out += [f"      {json.dumps(item)}," for item in v]
            out.append("    ],")
        else:
            out.append(f"    {k}: {json.dumps(v)},")
    out += ["  },", "}", ""]
    return "\n".join(out)
