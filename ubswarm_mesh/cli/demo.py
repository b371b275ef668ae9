"""Run a virtual swarm through a mission end to end, print what happened, write a report.

``ubswarm demo`` (= ``demo rescue``): the five robots of deploy/fleets/paper.toml
rescue a dummy (sim/scenarios/rescue.toml), decentralized by default, with the
camera of R3 covered at t = 100 s; every robot proxy is its own Zenoh peer on
loopback and the simulation runs in lockstep, many times faster than real
time.  Progress goes to stderr; then the timeline (who held which sub-task
when, the hand-over after the fault, calls for help) and the outcome.  The
report folder (default ./ubswarm-demo-<scenario>/) gets run.json,
trajectories.png and utilities.png.  ``--secure [DIR]``: every peer of the
rescue on mutual TLS as its own identity (robots, supervisor, the tool as
operator) under the fleet's access control; without DIR a throw-away PKI.  ``demo mapping`` runs the mapping
experiment (ubswarm_mesh.cli.demo_mapping).  ``--dashboard`` serves the operator
dashboard on the running rescue (its URL on stderr), paces the run to
``--pace`` times real time (10 by default) so it can be watched, and keeps
serving after the end until Ctrl-C (or ``--linger S`` seconds).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from ..extras import require
from ..keys import check_name
from .main import UsageError

__all__ = ["add_parser", "run", "SCENARIOS"]

SCENARIOS = ("rescue", "mapping")


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", choices=SCENARIOS, default="rescue",
                   help="which experiment of the paper to run (default: rescue)")
    p.add_argument("--mode", choices=("decentralized", "centralized"), default="decentralized",
                   help="decentralized auctions (default) or the central supervisor")
    p.add_argument("--seed", type=int, default=0, help="seed of the run; a seed repeats a run exactly (default 0)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="report folder (default ./ubswarm-demo-<scenario>)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON instead of the timeline")
    p.add_argument("--no-fault", action="store_true", help="do not inject the mission's fault")
    p.add_argument("--mission", metavar="FILE", default=None, help="another mission file of the same scenario")
    p.add_argument("--fleet", metavar="FILE", default=None, help="fleet file (default: the one the mission names)")
    p.add_argument("--mass", type=float, default=None, metavar="G", help="rescue: dummy mass in grams (300, 800, 1200)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="stop after this many simulated seconds (default: the mission's budget)")
    p.add_argument("--record", metavar="FILE", default=None,
                   help="also record every message of the run into this MCAP file (mapping: one per experiment, "
                        "FILE's name + the experiment); see `ubswarm replay`")
    p.add_argument("--no-foxglove", action="store_true",
                   help="with --record: leave the Foxglove channels (3D scene, poses, log) out of the file")
    p.add_argument("--dashboard", action="store_true",
                   help="rescue: serve the operator dashboard on the running demo (prints its URL)")
    p.add_argument("--dashboard-port", type=int, default=8470, metavar="P",
                   help="the dashboard's HTTP port on 127.0.0.1 (default 8470; 0: any free port)")
    p.add_argument("--foxglove", action="store_true",
                   help="rescue: serve the run live to Foxglove (a Foxglove WebSocket server on 127.0.0.1; prints its URL)")
    p.add_argument("--foxglove-port", type=int, default=8765, metavar="P",
                   help="with --foxglove: the WebSocket port on 127.0.0.1 (default 8765; 0: any free port)")
    p.add_argument("--pace", type=float, default=None, metavar="X",
                   help="with --dashboard or --foxglove: run at most X times real time (default 10; 0: as fast as it can)")
    p.add_argument("--linger", type=float, default=None, metavar="S",
                   help="with --dashboard or --foxglove: keep serving S seconds after the run (default: until Ctrl-C)")
    p.add_argument("--liar", metavar="ROBOT", default=None,
                   help="rescue: this robot lies (see --behaviour): what one lying member achieves (docs/threat-model.md)")
    p.add_argument("--behaviour", choices=("veto", "hog", "steal"), default=None,
                   help="with --liar: veto every finish, hog (over-bid, never work) or steal (claim others' work)")
    p.add_argument("--secure", nargs="?", const="", default=None, metavar="DIR",
                   help="rescue: every peer on mutual TLS as its own identity under the fleet's ACL, with the PKI in "
                        "DIR (made there first if DIR has none; without DIR a throw-away one)")


def run(args: argparse.Namespace) -> int:
    require("sim", f"ubswarm demo {args.scenario}")
    if args.scenario == "mapping":
        for flag in ("dashboard", "foxglove"):
            if getattr(args, flag):
                raise UsageError(f"--{flag} works with the rescue demo; run 'ubswarm demo rescue --{flag}'")
        if args.secure is not None:
            raise UsageError("--secure runs the rescue only; drop it for demo mapping")
        return _mapping(args)
    with _dashboard(args) as live, _foxglove(args, live) as fox:
        return _rescue(args, live, fox)


def _dashboard(args: argparse.Namespace) -> Any:
    """The dashboard that will serve this run (attached once the run is built), or nothing."""
    pace = 10.0 if args.pace is None else args.pace
    if not pace >= 0:
        raise UsageError(f"--pace must be >= 0 (0: as fast as it can), got {pace}")
    if args.linger is not None and not args.linger >= 0:
        raise UsageError(f"--linger must be >= 0 seconds, got {args.linger}")
    if not args.dashboard:
        if (args.pace is not None or args.linger is not None) and not args.foxglove:
            raise UsageError("--pace and --linger go with --dashboard or --foxglove")
        return contextlib.nullcontext(None)
    if args.secure is not None:
        raise UsageError("--dashboard does not run over --secure yet (the page's peer has no certificate); "
                         "drop one of them")
    if not 0 <= args.dashboard_port <= 65535:
        raise UsageError(f"--dashboard-port must be 0..65535, got {args.dashboard_port}")
    require("dashboard", "ubswarm demo --dashboard")
    from ..dashboard.hosted import SimDashboard
    from .dashboard import default_compare_dirs, default_mission_dirs

    return SimDashboard(port=args.dashboard_port, pace=pace, mission_dirs=default_mission_dirs(),
                        compare_dirs=default_compare_dirs())


def _foxglove(args: argparse.Namespace, live: Any) -> Any:
    """The Foxglove server that will serve this run (attached once the run is built), or nothing;
    it paces the run unless the dashboard does."""
    if not args.foxglove:
        return contextlib.nullcontext(None)
    if args.secure is not None:
        raise UsageError("--foxglove does not run over --secure yet (its peer has no certificate); drop one of them")
    from ..foxglove.live import SimFoxglove
    from .foxglove import check_server_args

    check_server_args("127.0.0.1", args.foxglove_port, "--foxglove-port")
    pace = 10.0 if args.pace is None else args.pace
    return SimFoxglove(port=args.foxglove_port, pace=0.0 if live is not None else pace)


def _mapping(args: argparse.Namespace) -> int:
    from .demo_mapping import run_demo

    return run_demo(args)


def _load(args: argparse.Namespace, scenario: str) -> tuple[Any, Any]:
    import ubswarm_sim
    from ubswarm_sim.scenarios import FOLDER

    from ..kb.loader import resolve

    root = Path(ubswarm_sim.__file__).resolve().parent.parent  # the repository (editable install)
    r = resolve(Path(args.mission) if args.mission else scenario, args.fleet, roots=(root,), scenarios=FOLDER)
    return r.fleet, r.mission


def _rescue(args: argparse.Namespace, live: Any = None, fox: Any = None) -> int:
    from ubswarm_sim.experiments.rescue import scenario as rescue

    fleet, mission = _load(args, "rescue")
    if args.mass is not None and not args.mass > 0:
        raise UsageError(f"--mass must be a positive number of grams, got {args.mass}")
    if args.max_time is not None and not args.max_time > 0:
        raise UsageError(f"--max-time must be > 0 s, got {args.max_time}")
    out = Path(args.out or f"ubswarm-demo-{args.scenario}")
    if (args.liar is None) != (args.behaviour is None):
        raise UsageError("--liar ROBOT and --behaviour veto|hog|steal go together")
    liar = (check_name(args.liar, "robot id"), args.behaviour) if args.liar is not None else None
    if liar is not None and liar[0] not in fleet.ids:
        raise UsageError(f"--liar {liar[0]}: no such robot in fleet {fleet.name}; robots are {', '.join(fleet.ids)}")
    faults = () if args.no_fault else None
    fault = None if args.no_fault else rescue.mission_fault(mission)
    print(f"ubswarm demo rescue: {len(fleet.robots)} robots of fleet {fleet.name!r}, {args.mode}, seed {args.seed}, "
          f"fault: {fault.describe() + f' at {fault.t:.0f} s' if fault else 'none'}; every proxy on the Zenoh mesh",
          file=sys.stderr)
    with _demo_pki(args, fleet) as pki:
        return _rescue_run(args, fleet, mission, out, faults, pki, live, fox, liar)


def _demo_pki(args: argparse.Namespace, fleet: Any) -> Any:
    """The PKI of ``--secure``: DIR's, made in DIR if it has none, or a temporary one; None without it."""
    import contextlib
    import tempfile

    from ..security.identity import identities
    from ..security.pki import MANIFEST, load_pki, make_pki

    @contextlib.contextmanager
    def pki() -> Any:
        if args.secure is None:
            yield None
            return
        if args.secure == "":
            with tempfile.TemporaryDirectory(prefix="ubswarm-demo-pki-") as d:
                make_pki(d, "demo", fleet.name, identities(fleet))
                print(f"  mutual TLS: a throw-away PKI for fleet {fleet.name!r} (keep one with --secure DIR)",
                      file=sys.stderr)
                yield load_pki(d)
            return
        if not (Path(args.secure) / MANIFEST).is_file():
            make_pki(args.secure, "demo", fleet.name, identities(fleet))
            print(f"  mutual TLS: made a PKI for fleet {fleet.name!r} in {args.secure}", file=sys.stderr)
        p = load_pki(args.secure)
        missing = sorted({r.id for r in fleet.robots} - {i.id for i in p.identities})
        if missing:
            raise UsageError(f"the PKI in {args.secure} has no certificate for {', '.join(missing)}; "
                             f"rerun ubswarm certs --fleet FLEET --out {args.secure}")
        print(f"  mutual TLS with the PKI in {args.secure} (swarm {p.swarm!r})", file=sys.stderr)
        yield p

    return pki()


def _rescue_run(args: argparse.Namespace, fleet: Any, mission: Any, out: Path, faults: Any, pki: Any,
                live: Any = None, fox: Any = None, liar: tuple[str, str] | None = None) -> int:
    from ubswarm_sim.experiments.rescue import scenario as rescue
    from ubswarm_sim.run.report import summary, timeline_lines, write_report

    err = sys.stderr

    def progress(run: Any) -> None:
        held = run.recorder.holdings()
        robots = "  ".join(
            f"{rid}:{p.state.value}" + (f"[{','.join(held[rid])}]" if rid in held else "")
            for rid, p in run.proxies.items() if run.alive(rid)
        )
        print(f"  [{run.now:6.1f} s] {robots}", file=err, flush=True)

    with rescue.build(fleet, mission, mode=args.mode, seed=args.seed, faults=faults, dummy_mass_g=args.mass,
                      pki=pki, liar=liar) as sim:
        if args.record:
            from ubswarm_sim.run.recording import record_run

            record_run(sim, args.record, foxglove=not args.no_foxglove)
        if live is not None:
            try:
                live.attach(sim)
            except Exception as exc:
                raise UsageError(f"cannot serve the dashboard on port {args.dashboard_port}: {exc}; "
                                 "is the port taken? try --dashboard-port 0") from exc
            print(f"dashboard of swarm {sim.keys.swarm} on {live.url} (the run goes at {live.pace:g}x real time)",
                  file=err, flush=True)
        if fox is not None:
            try:
                fox.attach(sim)
            except Exception as exc:
                raise UsageError(f"cannot serve Foxglove on port {args.foxglove_port}: {exc}; "
                                 "is the port taken? try --foxglove-port 0") from exc
            print(f"Foxglove WebSocket server of swarm {sim.keys.swarm} on {fox.url} (in Foxglove: Open connection, "
                  "Foxglove WebSocket)", file=err, flush=True)
        untils = [u.until for u in (live, fox) if u is not None]
        sim.run(max_time=args.max_time, on_progress=progress, progress_every=10.0,
                until=(lambda run: any([u(run) for u in untils])) if untils else None)
        sim.extra.update(rescue.metrics(sim))
        result = sim.result()
        layout = sim.world.layout
    paths = write_report(result, out, layout)
    s = summary(result)
    if args.json:
        print(json.dumps({**s, "report": paths}, indent=1, default=str))
    else:
        print(f"timeline of mission {result.mission} ({result.mode}, seed {result.seed}):")
        for line in timeline_lines(result):
            print("  " + line)
        outcome = "SUCCESS" if s.get("success") else "FAILED"
        t = f"{result.completed_at:.1f} s" if result.completed_at is not None else f"not complete after {result.sim_time:.0f} s"
        print(f"outcome: {outcome}: dummy of {s.get('dummy_mass_g', 0):.0f} g pulled {s.get('pulled_m', 0):.2f} m "
              f"(needed {s.get('pull_m', 0):.1f} m), in goal: {s.get('dummy_in_goal')}; mission {t}")
        for h in s["handovers"]:
            print(f"hand-over: {h['subtask']} from {h['from']} to {h['to']} at {h['t']:.1f} s")
        for h in s["calls_for_help"]:
            print(f"call for help: {h['robot']} on {h['subtask']} at {h['t']:.1f} s")
        print(f"team utility: mean {s['team_utility_mean']:.2f}, max {s['team_utility_max']:.2f}; "
              f"{result.sim_time:.0f} simulated s in {result.wall_s:.1f} wall s ({result.rtf:.0f}x real time)")
        print(f"report: {out}/ (run.json, trajectories.png, utilities.png)")
        if args.record:
            print(f"recording: {args.record} (ubswarm replay {args.record})")
    for what, u in (("dashboard", live), ("Foxglove", fox)):
        if u is not None:
            print(f"{what} still on {u.url}: " + ("Ctrl-C to end" if args.linger is None else f"for {args.linger:g} s"),
                  file=err, flush=True)
    if live is not None or fox is not None:
        (live or fox).linger(args.linger)
    return 0 if s.get("success") else 1
