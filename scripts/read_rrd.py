#!/usr/bin/env python3
"""Read a fleet recording (.rrd) back with the Rerun SDK and print what it holds, as JSON.

    python3 scripts/read_rrd.py run.rrd

Prints {"ticks": [...], "robots_per_tick": {tick: n}, "positions": {tick: [[x, y], ...]},
"min_distance": {tick: d}, "goals": {tick: [[x, y], ...]}, "events": [[tick, text], ...],
"summary": text or null}: every robot's logged position per tick, the logged minimum pairwise
distance series, the goal points each time they changed, the agents' events and the run's summary,
"plans_per_tick" ({tick: how many robots' plans the file shows at that tick}),
plus "trails" (each `world/trails/{k}` piece as last logged: one strip per robot) and "views"
({name: [kind, origin]} of the blueprint the file carries).
Works on a file whose writer was killed (no footer) as well.
"""
import json
import sys

from rerun.experimental import RrdReader


def column(table, suffix):
    for name in table.column_names:
        if name.endswith(suffix):
            return table.column(name).to_pylist()
    raise KeyError(f"no column ending in {suffix!r} in {table.column_names}")


def trails(cs) -> list:
    """The path pieces `world/trails/0, 1, ...`, each as last logged (one strip per robot)."""
    table = cs.reader(index="tick", contents="/world/trails/**").to_arrow_table()
    pieces = {}
    for name in table.column_names:
        if name.endswith(":LineStrips2D:strips"):
            k = int(name.split(":")[0].rsplit("/", 1)[1])
            logged = [v for v in table.column(name).to_pylist() if v is not None]
            if logged:
                pieces[k] = [[list(map(float, xy)) for xy in strip] for strip in logged[-1]]
    return [pieces[k] for k in sorted(pieces)]


def views(reader) -> dict:
    """The blueprint's views: {display name: [view kind, space origin]}."""
    if not reader.blueprints():
        return {}
    cs = reader.stream(store=reader.blueprints()[0]).collect()
    table = cs.reader(index="blueprint", contents="/view/**").to_arrow_table()
    found = {}
    for name in table.column_names:
        entity, _, field = name.partition(":")
        if not field.startswith("ViewBlueprint:"):
            continue
        values = [v[0] for v in table.column(name).to_pylist() if v]
        if values:
            found.setdefault(entity, {})[field.split(":")[1]] = values[-1]
    return {v.get("display_name", e): [v.get("class_identifier"), v.get("space_origin")]
            for e, v in found.items()}


def main() -> int:
    path = sys.argv[1]
    reader = RrdReader(path)
    cs = reader.stream().collect()
    robots = cs.reader(index="tick", contents="/world/robots").to_arrow_table()
    ticks = column(robots, "tick") if "tick" in robots.column_names else robots.column("tick").to_pylist()
    positions = column(robots, ":Points2D:positions")
    out = {"ticks": [], "robots_per_tick": {}, "positions": {}, "min_distance": {}, "goals": {},
           "events": [], "summary": None}
    for t, p in zip(ticks, positions):
        if p is None:
            continue
        out["ticks"].append(int(t))
        out["robots_per_tick"][str(int(t))] = len(p)
        out["positions"][str(int(t))] = [list(map(float, xy)) for xy in p]
    # What a viewer shows at each tick: the latest row logged there (plans come in batches).
    out["plans_per_tick"] = {}
    plans = cs.reader(index="tick", contents="/world/plans").to_arrow_table()
    if plans.num_rows:
        for t, strips in zip(plans.column("tick").to_pylist(), column(plans, ":LineStrips2D:strips")):
            if strips is not None:
                out["plans_per_tick"][str(int(t))] = len(strips)
    metrics = cs.reader(index="tick", contents="/metrics/min_distance").to_arrow_table()
    for t, v in zip(metrics.column("tick").to_pylist(), column(metrics, ":Scalars:scalars")):
        if v:
            out["min_distance"][str(int(t))] = float(v[0])
    # Real time only: the clock's stretch announced in each tick (absent in lockstep).
    out["stretch_ms"] = {}
    stretch = cs.reader(index="tick", contents="/metrics/clock_stretch_ms").to_arrow_table()
    if stretch.num_rows and any(n.endswith(":Scalars:scalars") for n in stretch.column_names):
        for t, v in zip(stretch.column("tick").to_pylist(), column(stretch, ":Scalars:scalars")):
            if v:
                out["stretch_ms"][str(int(t))] = float(v[0])
    goals = cs.reader(index="tick", contents="/world/goals").to_arrow_table()
    if goals.num_rows:
        for t, p in zip(goals.column("tick").to_pylist(), column(goals, ":Points2D:positions")):
            if p is not None:
                out["goals"][str(int(t))] = [list(map(float, xy)) for xy in p]
    # One row per event on the viewer's `event` timeline (several events can share a tick).
    try:
        events = cs.reader(index="event", contents="/events").to_arrow_table()
    except ValueError:  # a run without a single event has no `event` timeline
        events = None
    if events is not None and events.num_rows:
        for t, texts in zip(column(events, "tick"), column(events, ":TextLog:text")):
            for text in texts or []:
                out["events"].append([int(t), text])
    summary = cs.reader(index=None, contents="/summary").to_arrow_table()
    if any(n.endswith(":TextDocument:text") for n in summary.column_names):  # absent if killed
        texts = column(summary, ":TextDocument:text")
        out["summary"] = texts[0][0] if texts and texts[0] else None
    out["trails"] = trails(cs)
    out["views"] = views(reader)
    json.dump(out, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
