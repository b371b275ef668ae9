"""Reports of simulated runs: the timeline as text, ``run.json``, and the PNGs.

Headless: matplotlib is imported lazily with the Agg backend, only when a
figure is drawn.  Everything here reads a :class:`~ubswarm_sim.run.driver.RunResult`
(plus the world's static layout for the map); nothing runs the simulation.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..world.world import WorldLayout
    from .driver import RunResult

__all__ = ["timeline_lines", "summary", "write_report", "plot_trajectories", "plot_utilities"]

_COLOURS = {"R1": "#1f77b4", "R2": "#ff7f0e", "R3": "#2ca02c", "R4": "#9467bd", "R5": "#d62728"}


def _colour(rid: str, i: int) -> str:
    palette = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#d62728", "#8c564b", "#e377c2", "#17becf")
    return _COLOURS.get(rid, palette[i % len(palette)])


def timeline_lines(result: RunResult) -> list[str]:
    """Who held which sub-task when, hand-overs, calls for help, faults: one line each, in time order."""
    rows: list[tuple[float, int, str]] = []
    for f in result.faults:
        what = f"{f['action']} {f['robot']}" + (f".{f['device']}" if f["device"] else "")
        rows.append((f["t"], 0, f"FAULT     {what} (via {f['via']})"))
    for c in result.claims:
        holders = ",".join(c["holders"]) or "-"
        rows.append((c["t"], 2, f"claim     {c['subtask']:<9} {c['state']:<8} epoch {c['epoch']:<3} -> {holders}"))
    for r in result.rounds:
        bids = ", ".join(f"{b['robot']} {b['utility']:.2f}" for b in r["bids"] if b["available"]) or "no fit bidder"
        rows.append((r["t"], 1, f"auction   {r['subtask']:<9} ({r['reason']}, by {r['caller']}): "
                                f"{r['winner'] or 'no winner'}  [{bids}]"))
    for e in result.events:
        rows.append((e["t"], 3, f"event     {e['robot']}: {e['event']} {e['subtask']} {e['detail']}".rstrip()))
    seen_sighting: set[str] = set()
    for e in result.team:
        if e["type"] == "sighting":
            key = f"{e['robot']}:{e['subtask']}"
            if e["basis"] == "camera" and key in seen_sighting:
                continue  # the first sighting per robot and sub-task, and every estimate
            seen_sighting.add(key)
            what = f"sighting  {e['subtask']} x={e['x']:.3f} y={e['y']:.3f} ({e['basis']})"
        else:
            what = f"sync      {e['subtask']} {e['kind']}" + (f" slot {e['slot']}" if e["slot"] >= 0 else "") \
                + (f" at x={e['x']:.3f} y={e['y']:.3f}" if e["kind"] == "parked" else "")
        rows.append((e["t"], 3, f"team      {e['robot']}: {what}"))
    rows.sort(key=lambda r: (round(r[0], 6), r[1]))
    return [f"[{t:7.1f} s] {text}" for t, _, text in rows]


def summary(result: RunResult) -> dict[str, Any]:
    """The run in a few numbers (what ``--json`` prints)."""
    team = [u["team"] for u in result.utilities]
    handovers: list[dict[str, Any]] = []
    held: dict[str, tuple[str, ...]] = {}
    for c in result.claims:  # a sub-task moving from one holder to another, whoever decided it
        before = held.get(c["subtask"], ())
        if c["state"] == "held":
            now = tuple(c["holders"])
            gone, new = [h for h in before if h not in now], [h for h in now if h not in before]
            if before and gone and new:
                handovers.append({"t": c["t"], "subtask": c["subtask"], "from": ",".join(gone), "to": ",".join(new)})
            held[c["subtask"]] = now
        elif c["state"] == "released" and before:
            held[c["subtask"]] = before  # released by its holder: the next holder is a hand-over
    return {
        "mission": result.mission,
        "mode": result.mode,
        "seed": result.seed,
        "complete": result.complete,
        "completion_time_s": result.completed_at,
        "sim_time_s": round(result.sim_time, 1),
        "wall_s": round(result.wall_s, 2),
        "real_time_factor": round(result.rtf, 1),
        "team_utility_mean": round(sum(team) / len(team), 3) if team else 0.0,
        "team_utility_max": round(max(team), 3) if team else 0.0,
        "handovers": handovers,
        "calls_for_help": [{"t": e["t"], "robot": e["robot"], "subtask": e["subtask"]}
                           for e in result.events if e["event"] == "help"],
        "faults": list(result.faults),
        "barrier": dict(result.barrier),
        **{k: v for k, v in result.extra.items() if not isinstance(v, list | dict)},
    }


def write_report(result: RunResult, out: str | Path, layout: WorldLayout | None = None) -> dict[str, str]:
    """Write ``run.json``, ``trajectories.png`` and ``utilities.png`` into ``out``; returns their paths."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    data = result.as_dict()
    data["summary"] = summary(result)
    data["timeline"] = timeline_lines(result)
    paths = {"run": str(folder / "run.json"), "trajectories": str(folder / "trajectories.png"),
             "utilities": str(folder / "utilities.png")}
    Path(paths["run"]).write_text(json.dumps(data, indent=1, default=str), encoding="utf-8")
    plot_trajectories(result, paths["trajectories"], layout)
    plot_utilities(result, paths["utilities"])
    return paths


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(result: RunResult, path: str | Path, layout: WorldLayout | None = None) -> None:
    """Top view: walls, obstacles, goal, each robot's true path (and its own estimate), the dummy's pull."""
    plt = _plt()
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(7.5, 7.0), dpi=110)
    if layout is not None:
        for w in layout.walls:
            ax.plot([w.a[0], w.b[0]], [w.a[1], w.b[1]], color="#444444", lw=3, solid_capstyle="butt")
        for o in layout.obstacles:
            ax.add_patch(Polygon(o.corners(), closed=True, color="#7a6a5a", alpha=0.8))
        if layout.goal is not None:
            ax.add_patch(Polygon(layout.goal.corners(), closed=True, color="#5a9a5a", alpha=0.3, label="goal zone"))
        x0, y0, x1, y1 = layout.bounds
        ax.set_xlim(x0 - 0.3, x1 + 0.3)
        ax.set_ylim(y0 - 0.3, y1 + 0.3)
    robots = sorted(k for k in result.trajectories if not k.startswith("dummy"))
    for i, rid in enumerate(robots):
        pts = result.trajectories[rid]
        c = _colour(rid, i)
        xs, ys = [p[1] for p in pts], [p[2] for p in pts]
        ax.plot(xs, ys, color=c, lw=1.4, label=f"{rid} (true path)")
        est = result.estimates.get(rid, ())
        if est:
            ax.plot([p[1] for p in est], [p[2] for p in est], color=c, lw=0.8, ls=":", alpha=0.8)
        ax.plot(xs[0], ys[0], "o", color=c, ms=6)
        ax.plot(xs[-1], ys[-1], "s", color=c, ms=6)
        ax.annotate(rid, (xs[0], ys[0]), textcoords="offset points", xytext=(6, 6), color=c, fontsize=9)
    for k in sorted(k for k in result.trajectories if k.startswith("dummy")):
        pts = result.trajectories[k]
        xs, ys = [p[1] for p in pts], [p[2] for p in pts]
        ax.plot(xs, ys, color="black", lw=3.0, label="dummy (pulled)")
        ax.plot(xs[0], ys[0], marker="*", color="gold", mec="black", ms=16, label="dummy start")
        ax.plot(xs[-1], ys[-1], marker="*", color="white", mec="black", ms=14, alpha=0.8, label="dummy end", zorder=1)
        x_end, y_end = xs[-1], ys[-1]
        pulled = result.extra.get("pulled_m")
        if pulled is not None:
            ax.annotate(f"pulled {pulled:.2f} m", (x_end, y_end), textcoords="offset points", xytext=(-10, -22),
                        fontsize=9, ha="center")
    for e in result.team:
        if e["type"] == "sighting" and e["basis"] == "estimate" and e["subtask"] == "detect":
            ax.plot(e["x"], e["y"], "x", color="#d62728", ms=11, mew=2.5, label="detected (estimate)")
    outcome = "success" if result.extra.get("success") else ("complete" if result.complete else "not complete")
    t = result.completed_at if result.completed_at is not None else result.sim_time
    ax.set_title(f"{result.mission}: {result.mode}, seed {result.seed} — {outcome} at {t:.0f} s\n"
                 "solid: true paths (o start, ■ end); dotted: each robot's own pose estimate", fontsize=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=False))
    ax.legend(uniq.values(), uniq.keys(), loc="lower right", fontsize=7, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_utilities(result: RunResult, path: str | Path) -> None:
    """Team utility and each robot's utility (sum over the sub-tasks it holds) over mission time."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.0, 4.5), dpi=110)
    pts = list(result.utilities)
    end = result.completed_at if result.completed_at is not None else result.sim_time
    if pts:
        ts = [p["t"] for p in pts] + [end]
        team = [p["team"] for p in pts] + [pts[-1]["team"]]
        ax.step(ts, team, where="post", color="black", lw=2.2, label="team")
        robots = sorted({r for p in pts for r in p["robots"]})
        for i, rid in enumerate(robots):
            ys = [p["robots"].get(rid, 0.0) for p in pts] + [pts[-1]["robots"].get(rid, 0.0)]
            ax.step(ts, ys, where="post", color=_colour(rid, i), lw=1.2, label=rid)
    ymax = ax.get_ylim()[1]
    for f in result.faults:
        ax.axvline(f["t"], color="#d62728", ls="--", lw=1)
        what = f"{f['action']} {f['robot']}" + (f".{f['device']}" if f["device"] else "")
        ax.text(f["t"], ymax * 0.97, f" {what}", color="#d62728", fontsize=8, va="top")
    for r in result.rounds:
        if r["winner"]:
            ax.axvline(r["t"], color="#777777", ls=":", lw=1)
            ax.text(r["t"], ymax * 0.85, f" {r['subtask']}→{r['winner']} ({r['reason']})", fontsize=7,
                    color="#555555", va="top", rotation=90)
    ax.set_xlim(0, max(end, 1.0) * 1.02)
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("utility (eq. 6)")
    ax.set_title(f"{result.mission}: utility of the held sub-tasks over time ({result.mode})", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
