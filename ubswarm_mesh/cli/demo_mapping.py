"""``ubswarm demo mapping``: the paper's two mapping experiments on the simulator, as a command.

What runs is :func:`ubswarm_sim.experiments.mapping.scenario.run_mapping`; this
module holds the command's side only: flags checked, progress on stderr, the
outcome (or ``--json``) on stdout, the exit code.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .main import UsageError

__all__ = ["run_demo"]


def _report_lines(s: Mapping[str, Any]) -> list[str]:
    t90 = "not reached" if s["time_to_90_s"] is None else f"{s['time_to_90_s']:.0f} s"
    done = f"finished at {s['completed_at_s']:.0f} s" if s.get("completed_at_s") is not None else "not finished"
    lines = [
        f"{s['mission']}: robots {', '.join(s['robots'])} ({s.get('mode', '')}, seed {s['seed']}), map {done}",
        f"  coverage {s['coverage']:.0%}, 90 % reached at {t90}",
        f"  wall points {s['wall_points']}: error mean {(s['wall_error_mean_m'] or 0) * 100:.1f} cm, "
        f"max {(s['wall_error_max_m'] or 0) * 100:.1f} cm",
    ]
    for rid, p in s["pose_error"].items():
        lines.append(f"  {rid}: pose error EKF {p['ekf_mean_m'] * 100:.1f} cm mean (odometry "
                     f"{p['odometry_mean_m'] * 100:.1f} cm); {s['zero_readings'].get(rid, 0)} zero readings retried")
    for sid, holders in sorted(s["held"].items()):
        lines.append(f"  {sid}: {', '.join(holders)}")
    lines.append(f"  {s['sim_time_s']:.0f} simulated s in {s['wall_time_s']:.1f} wall s "
                 f"({s['real_time_factor']:.0f}x real time); report {s.get('out_dir', '-')}/ (map.png, run.json)")
    return lines


def run_demo(args: Any, out: Any = None, err: Any = None) -> int:
    """``ubswarm demo mapping``: both experiments (or ``--mission``), progress on stderr,
    the outcome (or ``--json``) on stdout; exit 1 if a map stayed below 90 % coverage."""
    from ubswarm_sim.experiments.mapping.scenario import EXPERIMENTS, load_experiment, run_mapping

    out = out or sys.stdout
    err = err or sys.stderr
    if getattr(args, "mass", None) is not None:
        raise UsageError("--mass is for the rescue; the mapping demo has no dummy")
    if args.max_time is not None and not args.max_time > 0:
        raise UsageError(f"--max-time must be > 0 s, got {args.max_time}")
    names = [args.mission] if args.mission else list(EXPERIMENTS)
    root = Path(args.out or "ubswarm-demo-mapping")
    summaries = []
    for name in names:
        fleet, mission = load_experiment(name, args.fleet)
        err.write(f"ubswarm demo mapping: {mission.id} with {', '.join(mission.robots or fleet.ids)} "
                  f"({args.mode}, seed {args.seed}); every proxy and the base station on the Zenoh mesh\n")

        def progress(t: float, c: float) -> None:
            if int(round(t)) % 10 == 0:
                err.write(f"  [{t:6.1f} s] coverage {c:.0%}\n")
                err.flush()

        folder = root / mission.id if len(names) > 1 else root
        record = getattr(args, "record", None)
        if record and len(names) > 1:  # one file per experiment: run-mapping-exp1.mcap, ...
            record = str(Path(record).with_name(f"{Path(record).stem}-{mission.id}{Path(record).suffix or '.mcap'}"))
        summaries.append(run_mapping(fleet, mission, args.seed, folder, mode=args.mode, record=record,
                                     max_time=args.max_time, progress=progress))
    if args.json:
        data: Any = summaries[0] if len(summaries) == 1 else {s["mission"]: s for s in summaries}
        out.write(json.dumps(data, indent=1, default=str) + "\n")
    else:
        for s in summaries:
            out.write("\n".join(_report_lines(s)) + "\n")
    return 0 if all(s["coverage"] >= 0.9 for s in summaries) else 1
