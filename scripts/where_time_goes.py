#!/usr/bin/env python3
"""Where the makespan of a scene goes: the robot that arrives last, tick by tick.

Runs `fleet reference SCENE --trace T --steering S` for every scenario file given (for example
the files `fleet bench --write-scenes DIR` writes) and sums, over the scenes, the time of each
scene's last robot by what it was doing:

  after_home_giving_way   it had reached its goal once, and was giving way to another robot
  after_home_returning    it had reached its goal once, and was on its way back from giving way
  after_home_waiting      it had reached its goal once, and stood within the tolerance of it
                          (to arrive for good it still had to leave again: give way, or be nudged)
  after_home_nudged       it had reached its goal once, had not given way since it was last
                          there, and was off the goal again (pushed out of the tolerance, creeping
                          back)
  giving_way              giving way before it first got within the tolerance (parked 5-10 cm off)
  out_of_jam              a detour out of a jam
  around                  steering for a point that is not its waypoint (round standing robots,
                          or keeping right)
  roundabout              round a roundabout where four or more ways meet
  holding_short           waiting short of its goal for a robot with further to go to pass
  waypoint                straight for its waypoint

and its time over its own straight line at v_max (`over_line`). Then, over every robot of the
scenes, its give-way trips: how many, how many robots made one, and how long the way out (while
it steered `giving_way`) and the way back (until it was within the tolerance of its goal again)
took. Usage:

  fleet bench --suite random --sizes 8 --seed-base 1000 --no-orca --write-scenes /tmp/s
  scripts/where_time_goes.py /tmp/s/random8-a0.5-s10*.toml
  scripts/where_time_goes.py --set detour_ticks=30 /tmp/s/*.toml   (controller settings, as for
                                                                  `fleet reference --set`)

The fleet binary is $FLEET, else the one `cargo build` puts in $CARGO_TARGET_DIR (scripts/env.sh).
"""
import collections
import csv
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile


def fleet_binary():
    if os.environ.get("FLEET"):
        return os.environ["FLEET"]
    target = os.environ.get(
        "CARGO_TARGET_DIR", os.path.expanduser("~/.cache/dmpc-fleet/target")
    )
    return os.path.join(target, "debug", "fleet")


def reference(fleet, scene, args):
    """Runs `fleet reference SCENE ARGS`; exits naming the scene if it fails (exit 3, a scene
    that did not succeed, is an answer, not a failure)."""
    run = subprocess.run(
        [fleet, "reference", scene] + args, capture_output=True, text=True
    )
    if run.returncode not in (0, 3):
        sys.exit(f"{scene}: fleet reference failed:\n{run.stderr}")


def traced_run(fleet, scene, settings, tmp):
    """`fleet show` and `fleet reference --trace --steering` of a scene: the scenario (JSON),
    {id: {tick: (x, y)}}, {id: {tick: heading}}, {(id, tick): steering},
    {(id, tick): the robot it makes room for, or ""}, and {id: final goal}."""
    show = subprocess.run([fleet, "show", scene] + settings, capture_output=True, text=True)
    if show.returncode != 0:
        sys.exit(f"{scene}: fleet show failed:\n{show.stderr}")
    spec = json.loads(show.stdout)
    trace, steering = os.path.join(tmp, "trace.csv"), os.path.join(tmp, "steering.csv")
    reference(fleet, scene, ["--trace", trace, "--steering", steering] + settings)
    pos, heading = collections.defaultdict(dict), collections.defaultdict(dict)
    for row in csv.DictReader(open(trace)):
        i, t = int(row["id"]), int(row["tick"])
        pos[i][t] = (float(row["x"]), float(row["y"]))
        heading[i][t] = float(row["theta"])
    kind, making_room_for = {}, {}
    for row in csv.DictReader(open(steering)):
        key = (int(row["id"]), int(row["tick"]))
        kind[key] = row["steering"]
        making_room_for[key] = row["giving_way_to"]
    goal = {a["id"]: a["route"][-1] for a in spec["agents"] if a["route"]}
    return spec, pos, heading, kind, making_room_for, goal


def arrivals(pos, goal, tolerance):
    """{id: arrival tick}: the first tick from which the robot stays within the tolerance of its
    goal to the end."""
    arrival = {}
    for i in goal:
        ticks = sorted(pos[i])
        last = ticks[-1]
        for t in reversed(ticks):
            if math.dist(pos[i][t], goal[i]) >= tolerance:
                break
            last = t
        arrival[i] = last
    return arrival


def last_robot_time(fleet, scene, settings, tmp):
    """(seconds by kind, seconds over the straight line) of the robot that arrives last, and
    every robot's give-way trips."""
    spec, pos, _, kind, _, goal = traced_run(fleet, scene, settings, tmp)
    dt = spec["dt"]
    tolerance = spec["controller"]["goal_tolerance"]
    v_max = spec["controller"]["v_max"]
    start = {a["id"]: a["start"] for a in spec["agents"]}

    def home(i, t):
        return math.dist(pos[i][t], goal[i]) < tolerance

    arrival = arrivals(pos, goal, tolerance)
    trips = give_way_trips(pos, kind, goal, tolerance, dt)
    robot = max(arrival, key=lambda i: arrival[i])
    first_home = next((t for t in sorted(pos[robot]) if home(robot, t)), None)
    seconds = collections.Counter()
    gave_way_since_home = False
    for t in range(arrival[robot]):
        k = kind.get((robot, t), "idle")
        if first_home is not None and t > first_home:
            if k == "giving_way":
                gave_way_since_home = True
                label = "after_home_giving_way"
            elif home(robot, t):
                gave_way_since_home = False
                label = "after_home_waiting"
            elif gave_way_since_home:
                label = "after_home_returning"
            else:
                label = "after_home_nudged"
        else:
            label = k
        seconds[label] += dt
    line = math.dist(start[robot][:2], goal[robot]) / v_max
    return seconds, arrival[robot] * dt - line, trips, len(spec["agents"])


def give_way_trips(pos, kind, goal, tolerance, dt):
    """Every robot's give-way trips: {robot: number of trips}, and the seconds of each way out
    and each way back that ended before the run did."""
    count, out, back = collections.Counter(), [], []
    for i in goal:
        state, since = None, 0
        for t in sorted(pos[i]):
            giving_way = kind.get((i, t)) == "giving_way"
            if giving_way and state in (None, "back"):
                if state == "back":
                    back.append((t - since) * dt)
                state, since = "out", t
                count[i] += 1
            elif state == "out" and not giving_way:
                out.append((t - since) * dt)
                state, since = "back", t
            elif state == "back" and math.dist(pos[i][t], goal[i]) < tolerance:
                back.append((t - since) * dt)
                state = None
    return count, out, back


def settings_and_scenes(args, doc):
    """`[--set KEY=VALUE]... SCENE...` from the command line; the usage (`doc`) on `-h`, or
    without arguments (exit 2)."""
    if not args or args[0] in ("-h", "--help"):
        print(doc)
        sys.exit(0 if args else 2)
    settings, scenes = [], []
    while args:
        arg = args.pop(0)
        if arg == "--set" and args:
            settings += ["--set", args.pop(0)]
        else:
            scenes.append(arg)
    return settings, scenes


def main():
    settings, scenes = settings_and_scenes(sys.argv[1:], __doc__)
    fleet = fleet_binary()
    total = collections.Counter()
    over_line = 0.0
    robots, trips, out, back = 0, collections.Counter(), [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n, scene in enumerate(scenes):
            seconds, over, (count, o, b), n_robots = last_robot_time(fleet, scene, settings, tmp)
            total.update(seconds)
            over_line += over
            robots += n_robots
            trips.update({(n, i): c for i, c in count.items()})
            out += o
            back += b
    print(f"the last robot of each of {len(scenes)} scenes, seconds summed:")
    print(f"  {'over_line':24s} {over_line:8.1f}")
    after_home = sum(v for k, v in total.items() if k.startswith("after_home_"))
    share = 100 * after_home / over_line if over_line > 0 else float("nan")
    print(f"  {'after_home (all)':24s} {after_home:8.1f}   ({share:.0f} % of over_line)")
    for k, v in sorted(total.items(), key=lambda kv: -kv[1]):
        print(f"  {k:24s} {v:8.1f}")
    print(f"give-way trips of every robot ({robots} robots):")
    print(f"  {'trips':24s} {sum(trips.values()):8d}")
    print(f"  {'robots_giving_way':24s} {len(trips):8d}")
    for name, ways in (("out", out), ("back", back)):
        median = statistics.median(ways) if ways else 0.0
        print(f"  {name + '_median_s':24s} {median:8.1f}")
        print(f"  {name + '_total_s':24s} {sum(ways):8.1f}")


if __name__ == "__main__":
    main()
