#!/usr/bin/env python3
"""One robot of a scene, tick by tick: where it is, what it steers for, and who is near it.

Runs `fleet reference SCENE --trace T --steering S` and prints every K-th tick (default 5): the
robot's position, heading, distance to its goal and steering (with the robot it makes room for),
then its three nearest neighbours, each as `id:distance steering (its own distance to its goal)`.
The robot is the one that arrives last, unless `--robot ID`. What it is for: seeing why a scene
took long — two robots standing 0.26 m apart for 4 s, a robot swept off its goal — after
`where_time_goes.py` has said which kind of time it was. Usage:

  scripts/follow_robot.py SCENE [--robot ID] [--every K] [--set KEY=VALUE]...

The fleet binary is $FLEET, else the one `cargo build` puts in $CARGO_TARGET_DIR (scripts/env.sh).
"""
import math
import sys
import tempfile

from where_time_goes import arrivals, fleet_binary, settings_and_scenes, traced_run


def refuse(message):
    """A bad command line: the message on stderr, exit 2 (as the fleet binaries do)."""
    print(message, file=sys.stderr)
    sys.exit(2)


def main():
    args, robot, every = sys.argv[1:], None, 5
    rest = []
    while args:
        arg = args.pop(0)
        if arg in ("--robot", "--every") and args:
            value = args.pop(0)
            if not value.isdigit():
                refuse(f"{arg} takes a whole number, not {value!r}")
            if arg == "--robot":
                robot = int(value)
            else:
                every = max(1, int(value))
        else:
            rest.append(arg)
    settings, scenes = settings_and_scenes(rest, __doc__)
    if len(scenes) != 1:
        refuse(f"one scene, not {len(scenes)}: {scenes}")
    with tempfile.TemporaryDirectory() as tmp:
        spec, pos, heading, kind, making_room_for, goal = traced_run(
            fleet_binary(), scenes[0], settings, tmp
        )
    if not goal:
        sys.exit(f"{scenes[0]}: no robot has a goal")
    arrival = arrivals(pos, goal, spec["controller"]["goal_tolerance"])
    if robot is None:
        robot = max(arrival, key=lambda i: arrival[i])
    elif robot not in pos:
        refuse(f"{scenes[0]}: no robot {robot} (robots: {sorted(pos)})")
    dt = spec["dt"]
    to_goal = lambda i, t: math.dist(pos[i][t], goal[i]) if i in goal else float("nan")
    end = max(pos[robot])
    if robot not in goal:
        when = "no goal"
    elif to_goal(robot, end) >= spec["controller"]["goal_tolerance"]:
        when = "not at its goal when the run ends"
    else:
        when = f"arrives at {arrival[robot] * dt:.1f} s"
    print(f"{spec['name']}: robot {robot}, goal {goal.get(robot)}, {when}; every {every} ticks")
    print("t_s     x      y   heading  to_goal  steering            nearest (id:distance steering (to its goal))")
    for t in sorted(pos[robot])[::every]:
        x, y = pos[robot][t]
        steer = kind.get((robot, t), "-")
        if making_room_for.get((robot, t)):
            steer += f" for {making_room_for[(robot, t)]}"
        near = sorted(
            (math.dist(pos[robot][t], pos[j][t]), j) for j in pos if j != robot and t in pos[j]
        )[:3]
        others = "  ".join(
            f"{j}:{d:.2f} {kind.get((j, t), '-')} ({to_goal(j, t):.2f})" for d, j in near
        )
        print(
            f"{t * dt:5.1f} {x:6.2f} {y:6.2f} {heading[robot][t]:7.2f} {to_goal(robot, t):8.2f}  "
            f"{steer:<18}  {others}"
        )


if __name__ == "__main__":
    main()
