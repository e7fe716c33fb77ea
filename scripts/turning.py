#!/usr/bin/env python3
"""How smoothly the robots of a scene turn: the turn rate read back from the trace.

Runs `fleet reference SCENE --trace T` for every scenario file given and, over every tick on
which a robot drives (|v| > 0.1 m/s), reports

  mean |omega|         rad/s
  mean |d omega / dt|  rad/s^2, tick to tick
  reversals / s        how often the turn rate changes sign between two ticks that both turn
                       faster than 0.3 rad/s, per robot-second of driving: a heading that
                       wobbles tick by tick (a limit cycle of the controller) shows here; a
                       robot that turns one way and then back once does not

per scene and over all of them. Usage:

  scripts/turning.py scenarios/circle8.toml
  fleet bench --suite random --sizes 32 --seeds 2 --no-orca --write-scenes /tmp/s
  scripts/turning.py /tmp/s/*.toml
  scripts/turning.py --set r=[1,0.5] /tmp/s/*.toml   (controller settings, as for
                                                     `fleet reference --set`)

The fleet binary is $FLEET, else the one `cargo build` puts in $CARGO_TARGET_DIR (scripts/env.sh).
"""
import math
import os
import sys
import tempfile

# One rule for the binary, its exit codes and the command line, shared with where_time_goes.py.
from where_time_goes import fleet_binary, settings_and_scenes, traced_run

DRIVING = 0.1  # m/s
TURNING = 0.3  # rad/s


def turning(fleet, scene, settings, tmp):
    """(driving ticks, driving seconds, sum |omega|, sum |d omega/dt|, reversals) of one scene."""
    spec, pos, heading, *_ = traced_run(fleet, scene, settings, tmp)
    dt = spec["dt"]
    poses = {i: {t: pos[i][t] + (heading[i][t],) for t in pos[i]} for i in pos}
    n = 0
    sum_w = sum_dw = 0.0
    reversals = 0
    for p in poses.values():
        for t in sorted(p):
            if t + 1 not in p or t + 2 not in p:
                continue
            a, b, c = p[t], p[t + 1], p[t + 2]
            if math.dist(a[:2], b[:2]) / dt <= DRIVING:
                continue
            w1 = math.remainder(b[2] - a[2], 2 * math.pi) / dt
            w2 = math.remainder(c[2] - b[2], 2 * math.pi) / dt
            n += 1
            sum_w += abs(w1)
            sum_dw += abs(w2 - w1) / dt
            if abs(w1) > TURNING and abs(w2) > TURNING and w1 * w2 < 0:
                reversals += 1
    return n, n * dt, sum_w, sum_dw, reversals


def line(name, n, seconds, sum_w, sum_dw, reversals):
    if n == 0:
        return f"{name}: no robot drove"
    return (
        f"{name}: {seconds:.1f} robot-s driving, mean |omega| {sum_w / n:.3f} rad/s, "
        f"mean |d omega/dt| {sum_dw / n:.2f} rad/s^2, reversals {reversals / seconds:.3f} / s"
    )


def main():
    settings, scenes = settings_and_scenes(sys.argv[1:], __doc__)
    fleet = fleet_binary()
    total = [0, 0.0, 0.0, 0.0, 0]
    with tempfile.TemporaryDirectory() as tmp:
        for scene in scenes:
            counts = turning(fleet, scene, settings, tmp)
            print(line(os.path.basename(scene), *counts))
            total = [a + b for a, b in zip(total, counts)]
    if len(scenes) > 1:
        print(line("all", *total))


if __name__ == "__main__":
    main()
