"""Compare team compositions, centralized against decentralized, over many simulated runs.

``ubswarm compare rescue`` runs a grid (teams x modes x trials x faults x
dummy masses) of the rescue, each run in its own process, ``--jobs`` at a time
(default: one per core), and prints the paper's table: team, mode, fault,
mass, team utility (time-weighted mean over the run), completion time (mean
± sd over the successful trials), pulled distance, pullers the successful
runs ended with, success k/n, trials; then, where both modes succeeded on the
same seeds, decentralized minus centralized time with its 95 % interval.
``ubswarm compare mapping`` does the same for the mapping experiment: time to
90 % coverage, wall-point error, coverage.

The grid comes from a file (``--grid FILE``; default
sim/grids/compare-rescue.toml for the rescue) and any flag overrides its
entry.  Teams are subsets of the fleet (``--teams R1,R2,R5 R3,R5``); a team
that cannot do the mission is reported as infeasible, not run.  Faults:
``none``, ``camera`` (a camera covered at 100 s) and ``supervisor`` (the
supervisor dies at 100 s, centralized runs only; the proxies go on
decentralized).  Progress goes to stderr; the report folder (default
./ubswarm-compare-<scenario>/) gets compare.json (every run and the
aggregated rows) and PNGs (time, success and, for the rescue, pullers).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from ..extras import require
from .main import UsageError

__all__ = ["add_parser", "run"]


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", choices=("rescue", "mapping"), default="rescue",
                   help="which experiment to compare (default: rescue)")
    p.add_argument("--grid", metavar="FILE", default=None,
                   help="grid file (default: sim/grids/compare-<scenario>.toml if it exists)")
    p.add_argument("--teams", nargs="+", metavar="TEAM", default=None,
                   help="team compositions, each a comma-separated list of robot ids, e.g. R1,R2,R5 R3,R5")
    p.add_argument("--modes", metavar="LIST", default=None,
                   help="comma-separated: centralized,decentralized (default: both)")
    p.add_argument("--trials", "--seeds", dest="trials", type=int, metavar="N", default=None,
                   help="trials per setting, trial k on seed + k - 1, so --seeds 10 is a 10-seed sweep (default 3)")
    p.add_argument("--floor", type=int, metavar="N", default=None,
                   help="multi-robot sub-tasks start with at most N robots and grow by calls for help "
                        "(default: the grid's; 0 keeps the mission's)")
    p.add_argument("--faults", metavar="LIST", default=None,
                   help="comma-separated: none,camera,supervisor,supervisor+camera "
                        "(the supervisor ones only in centralized mode)")
    p.add_argument("--masses", metavar="LIST", default=None, help="rescue: dummy masses in grams, e.g. 300,800,1200")
    p.add_argument("--camera-at", type=float, metavar="S", default=None,
                   help="when the camera is covered (default: the mission's fault time, 100 s)")
    p.add_argument("--supervisor-at", type=float, metavar="S", default=None,
                   help="when the supervisor dies (default 60 s)")
    p.add_argument("--seed", type=int, default=None, help="seed of trial 1; trial k uses seed + k - 1 (default 0)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="simulated seconds per run at most (default: the mission's budget)")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="runs at once (default: number of cores)")
    p.add_argument("--mission", metavar="FILE", default=None, help="another mission file of the same scenario")
    p.add_argument("--fleet", metavar="FILE", default=None, help="fleet file (default: the one the mission names)")
    p.add_argument("--out", metavar="DIR", default=None, help="report folder (default ./ubswarm-compare-<scenario>)")
    p.add_argument("--json", action="store_true", help="print the runs and the aggregated rows as JSON")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record every run into DIR/run-<n>-<team>-<mode>-<fault>-t<trial>.mcap (see `ubswarm replay`)")


def _list(text: str, flag: str) -> tuple[str, ...]:
    items = tuple(x.strip() for x in text.split(","))
    if not items or any(not x for x in items):
        raise UsageError(f"{flag} {text!r}: give a comma-separated list without empty items")
    return items


def grid_from_args(args: argparse.Namespace) -> Any:
    """The grid file (or the default grid) with every given flag applied over it."""
    from dataclasses import replace

    from ubswarm_sim.run import compare as cmp

    grid = cmp.load_grid(args.grid, args.scenario) if args.grid else cmp.default_grid(args.scenario)
    changes: dict[str, Any] = {"source": grid.source if not _flags_given(args) else f"{grid.source} + flags"}
    if args.teams is not None:
        changes["teams"] = tuple(cmp.parse_team(t, "--teams") for t in args.teams)
    if args.modes is not None:
        modes = _list(args.modes, "--modes")
        bad = [m for m in modes if m not in cmp.MODES]
        if bad:
            raise UsageError(f"--modes: unknown mode {bad[0]!r}; use centralized and/or decentralized")
        changes["modes"] = modes
    if args.trials is not None:
        if args.trials < 1:
            raise UsageError(f"--trials must be >= 1, got {args.trials}")
        changes["trials"] = args.trials
    timing = {"camera_at": args.camera_at, "supervisor_at": args.supervisor_at}
    for flag, t in timing.items():
        if t is not None and not t >= 0:
            raise UsageError(f"--{flag.replace('_', '-')} must be >= 0 s, got {t}")
    if args.faults is not None or any(t is not None for t in timing.values()):
        names = _list(args.faults, "--faults") if args.faults is not None else tuple(f.name for f in grid.faults)
        bad = [f for f in names if f not in cmp.FAULTS]
        if bad:
            raise UsageError(f"--faults: unknown fault {bad[0]!r}; use {', '.join(cmp.FAULTS)}")
        template = grid.faults[0]  # every setting of a grid shares its fault timing
        template = replace(template, **{k: v for k, v in timing.items() if v is not None})
        changes["faults"] = tuple(replace(template, name=n) for n in names)
    if args.masses is not None:
        try:
            masses = tuple(float(m) for m in _list(args.masses, "--masses"))
        except ValueError:
            raise UsageError(f"--masses {args.masses!r}: give grams as numbers, e.g. 300,800,1200") from None
        if any(not m > 0 for m in masses):
            raise UsageError(f"--masses {args.masses!r}: every mass must be > 0 g")
        changes["masses"] = masses
    if args.floor is not None:
        if args.floor < 0:
            raise UsageError(f"--floor must be >= 1 robot (0: the mission's own), got {args.floor}")
        changes["floor"] = args.floor or None
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.max_time is not None:
        if not args.max_time > 0:
            raise UsageError(f"--max-time must be > 0 s, got {args.max_time}")
        changes["max_time"] = args.max_time
    if args.mission is not None:
        changes["mission"] = str(Path(args.mission).resolve())
    if args.fleet is not None:
        changes["fleet"] = str(Path(args.fleet).resolve())
    return replace(grid, **changes)


def _flags_given(args: argparse.Namespace) -> bool:
    return any(getattr(args, k) is not None for k in ("teams", "modes", "trials", "faults", "masses", "camera_at", "supervisor_at",
                                                       "seed", "max_time", "mission", "fleet", "floor"))


def _outcome(rec: dict[str, Any]) -> str:
    if rec["status"] != "ok":
        return f"{rec['status']}: {rec.get('reason', '')}"
    t = rec.get("completion_time_s")
    if "pulled_m" in rec:
        what = f"success at {t:.1f} s" if rec["success"] and t is not None else "FAILED"
        return f"{what} (pulled {rec['pulled_m']:.2f} m), {rec['wall_s']:.1f} s wall"
    t90 = rec.get("time_to_90_s")
    reach = f"90 % at {t90:.0f} s" if t90 is not None else "90 % not reached"
    return f"coverage {rec['coverage']:.0%}, {reach}, {rec['wall_s']:.1f} s wall"


def run(args: argparse.Namespace) -> int:
    require("sim", "ubswarm compare")
    from ubswarm_sim.run import compare as cmp

    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    grid = grid_from_args(args)
    fleet, _mission, mpath, fpath = cmp.resolve(grid)
    root_level = logging.getLogger().getEffectiveLevel()
    specs, notes = cmp.expand(grid, fleet, mpath, fpath, log_level=root_level if root_level < logging.WARNING
                              else logging.ERROR)
    if not specs:
        raise UsageError("nothing to run: " + ("; ".join(notes) or "the grid is empty"))
    if args.record:
        from dataclasses import replace

        rdir = Path(args.record)
        rdir.mkdir(parents=True, exist_ok=True)
        specs = [replace(s, record=str(rdir / f"run-{s.index + 1:03d}-{'-'.join(s.team)}-{s.mode}-{s.fault.name}"
                                               f"{f'-{s.mass_g:g}g' if s.mass_g is not None else ''}-t{s.trial + 1}.mcap"))
                 for s in specs]
    jobs = args.jobs or os.cpu_count() or 1
    out = Path(args.out or f"ubswarm-compare-{grid.scenario}")
    err = sys.stderr
    masses = f"{len(grid.masses)} mass(es) x " if grid.scenario == "rescue" else ""
    print(f"ubswarm compare {grid.scenario}: {len(grid.teams)} team(s) x {len(grid.modes)} mode(s) x "
          f"{len(grid.faults)} fault setting(s) x {masses}{grid.trials} trial(s) = "
          f"{len(specs)} runs of fleet {fleet.name!r}, {min(jobs, len(specs))} at a time, each in its own process",
          file=err, flush=True)
    for n in notes:
        print(f"  note: {n}", file=err)
    width = len(str(len(specs)))
    not_run = [0]  # infeasible runs are recorded at once: leave them out of the ETA

    def progress(done: int, total: int, rec: dict[str, Any], elapsed: float) -> None:
        if rec["status"] == "infeasible":
            not_run[0] += 1
        ran = done - not_run[0]
        eta = elapsed / ran * (total - done) if ran else float("nan")
        label = f"{rec['team']} {rec['mode']} {rec['fault']}" + (f" {rec['mass_g']:g} g" if rec.get("mass_g") else "")
        print(f"  [{done:>{width}}/{total}] {label} trial {rec['trial']}: {_outcome(rec)}  "
              f"| elapsed {elapsed:.0f} s, ETA " + (f"{eta:.0f} s" if eta == eta else "-"), file=err, flush=True)

    t0 = time.perf_counter()
    records = cmp.run_grid(specs, fleet, jobs=jobs, progress=progress)
    wall = time.perf_counter() - t0
    rows = cmp.aggregate(records)
    paths = cmp.write_outputs(out, grid, records, rows, notes, round(wall, 2), jobs)
    errors = sum(1 for r in records if r["status"] == "error")
    if args.json:
        print(json.dumps({"scenario": grid.scenario, "wall_s": round(wall, 2), "jobs": jobs, "notes": notes,
                          "groups": rows, "differences": cmp.mode_differences(records), "runs": records,
                          "report": paths}, indent=1, default=str))
    else:
        for line in cmp.table_lines(rows, grid.scenario):
            print(line)
        for line in cmp.difference_lines(cmp.mode_differences(records)):
            print(line)
        for n in notes:
            print(f"note: {n}")
        print(f"{len(records)} runs in {wall:.1f} s wall ({min(jobs, len(specs))} at a time); "
              f"report: {out}/ ({', '.join(Path(p).name for p in paths.values())})")
    return 1 if errors else 0
