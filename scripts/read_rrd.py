#!/usr/bin/env python3
"""Read a fleet recording (.rrd) back with the Rerun SDK and print what it holds, as JSON.

    python3 scripts/read_rrd.py run.rrd

Prints {"ticks": [...], "robots_per_tick": {tick: n}, "positions": {tick: [[x, y], ...]},
"min_distance": {tick: d}}: every robot's logged position per tick, and the logged minimum
pairwise distance series. Works on a file whose writer was killed (no footer) as well.
"""
import json
import sys

from rerun.experimental import RrdReader


def column(table, suffix):
    for name in table.column_names:
        if name.endswith(suffix):
            return table.column(name).to_pylist()
    raise KeyError(f"no column ending in {suffix!r} in {table.column_names}")


def main() -> int:
    path = sys.argv[1]
    cs = RrdReader(path).stream().collect()
    robots = cs.reader(index="tick", contents="/world/robots").to_arrow_table()
    ticks = column(robots, "tick") if "tick" in robots.column_names else robots.column("tick").to_pylist()
    positions = column(robots, ":Points2D:positions")
    out = {"ticks": [], "robots_per_tick": {}, "positions": {}, "min_distance": {}}
    for t, p in zip(ticks, positions):
        if p is None:
            continue
        out["ticks"].append(int(t))
        out["robots_per_tick"][str(int(t))] = len(p)
        out["positions"][str(int(t))] = [list(map(float, xy)) for xy in p]
    metrics = cs.reader(index="tick", contents="/metrics/min_distance").to_arrow_table()
    for t, v in zip(metrics.column("tick").to_pylist(), column(metrics, ":Scalars:scalars")):
        if v:
            out["min_distance"][str(int(t))] = float(v[0])
    json.dump(out, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
