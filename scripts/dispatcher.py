#!/usr/bin/env python3
"""A small routing service on eclipse-zenoh: keeps every idle robot of a running fleet busy with
goals from a queue of random goals.

It reads the fleet's scenario from `sim/scenario` (ids, arena, where the robots stand), watches
`agent/*/event` and `sim/tick`, and whenever a robot is idle (no goal in its scenario, or its
route just finished, or an operator cancelled it) sends it the first goal of the queue that is
at least --min-separation from every other robot's current target and at least --min-leg from
the robot itself (a goal on top of another robot's could never be reached). Goals go out as a
`get` on `agent/{id}/goal`, so a rejection is seen at once. Goals that operators send are
respected: a robot that accepted someone else's goal is busy with it.

It holds an observer liveliness token, so a simulator started with `--wait-observers 1` waits
for it, and stops when the run ends (the final `sim/tick`), printing per-robot figures:

    fleet run scenarios/depot8.toml --until max-time --wait-observers 1 -l tcp/127.0.0.1:7447 &
    python3 scripts/dispatcher.py -e tcp/127.0.0.1:7447 --seed 1 --report dispatch.json

Exit status: 0 = the run ended, 1 = a robot rejected a goal, 2 = no fleet answered.
"""
import argparse
import collections
import json
import math
import os
import queue
import random
import sys
import time

import zenoh


def session_config(args) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def fetch_scenario(session, prefix: str, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.get(f"{prefix}/sim/scenario", timeout=1.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        time.sleep(0.2)
    return None


class GoalQueue:
    """Random goals inside the arena (less a margin), drawn with a fixed seed, kept `depth` deep.
    A robot gets the oldest queued goal that fits it; a goal that fits no robot now waits for a
    later one, and the oldest is dropped when the queue is full of such goals (else the queue
    could freeze on goals nobody can take while the robots stand still)."""

    def __init__(self, arena, margin: float, seed: int, depth: int = 16):
        (self.x0, self.y0), (self.x1, self.y1) = arena["min"], arena["max"]
        self.margin, self.depth = margin, depth
        self.rng = random.Random(seed)
        self.pending = collections.deque()

    def _draw(self):
        m = self.margin
        return (round(self.rng.uniform(self.x0 + m, self.x1 - m), 3),
                round(self.rng.uniform(self.y0 + m, self.y1 - m), 3))

    def take(self, fits):
        for _ in range(4 * self.depth):
            while len(self.pending) < self.depth:
                self.pending.append(self._draw())
            for g in self.pending:
                if fits(g):
                    self.pending.remove(g)
                    return g
            self.pending.popleft()
        return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", "-e", action="append", default=[], help="endpoint to connect to")
    ap.add_argument("--mode", "-m", default="peer", choices=["peer", "client"])
    ap.add_argument("--fleet", default="demo")
    ap.add_argument("--seed", type=int, default=1, help="seed of the random goal queue")
    ap.add_argument("--margin", type=float, default=0.4, help="keep goals this far inside the arena (m)")
    ap.add_argument("--min-separation", type=float, default=0.8,
                    help="a goal keeps this far from every other robot's target (m)")
    ap.add_argument("--min-leg", type=float, default=1.0, help="a goal is at least this far from its robot (m)")
    ap.add_argument("--goals", type=int, default=0, help="stop assigning after this many goals (0: no limit)")
    ap.add_argument("--timeout", type=float, default=30.0, help="give up if no fleet answers within this (s)")
    ap.add_argument("--report", help="write the per-robot figures here as JSON")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))

    prefix = f"dmpc/{args.fleet}"
    inbox = queue.Queue()  # (kind, message) from the Zenoh callbacks, handled in this thread

    def forward(kind):
        def on_sample(sample):
            try:
                inbox.put((kind, str(sample.key_expr), json.loads(sample.payload.to_bytes())))
            except ValueError:
                pass  # not ours to judge; the agents reject bad goals themselves
        return on_sample

    with zenoh.open(session_config(args)) as session:
        scenario = fetch_scenario(session, prefix, args.timeout)
        if scenario is None:
            print(f"dispatcher: no simulator answered on {prefix}/sim/scenario", file=sys.stderr)
            return 2
        ids = [a["id"] for a in scenario["agents"]]
        position = {a["id"]: tuple(a["start"][:2]) for a in scenario["agents"]}
        # target[id]: where the robot is going; None while idle (then it stands at position[id]).
        target = {a["id"]: (tuple(a["route"][-1]) if a["route"] else None) for a in scenario["agents"]}
        goals = GoalQueue(scenario["arena"], args.margin, args.seed)
        stats = {i: {"assigned": 0, "finished": 0, "idle_ticks": 0} for i in ids}
        idle_since = {i: 0 for i in ids if target[i] is None}
        ours = {}  # id -> the goal we sent and it accepted
        _subs = [
            session.declare_subscriber(f"{prefix}/agent/*/event", forward("event")),
            session.declare_subscriber(f"{prefix}/sim/tick", forward("tick")),
        ]
        _token = session.liveliness().declare_token(f"{prefix}/alive/observer/dispatcher-{os.getpid()}")
        tick, ended, rejected, assigned_total = 0, False, 0, 0
        last_heard = time.monotonic()

        def fits(robot):
            here = position[robot]

            def ok(g):
                if math.dist(g, here) < args.min_leg:
                    return False
                for other in ids:
                    if other != robot:
                        busy_with = target[other] or position[other]
                        if math.dist(g, busy_with) < args.min_separation:
                            return False
                return True
            return ok

        def assign(robot):
            nonlocal rejected, assigned_total
            g = goals.take(fits(robot))
            if g is None:
                return  # nothing fits now; try again next tick
            key = f"{prefix}/agent/{robot}/goal"
            for reply in session.get(key, payload=json.dumps({"x": g[0], "y": g[1]}), timeout=5.0):
                if reply.ok is not None:
                    target[robot], ours[robot] = g, g
                    stats[robot]["assigned"] += 1
                    assigned_total += 1
                    say(f"tick {tick}: robot {robot} -> ({g[0]:.2f}, {g[1]:.2f})")
                else:
                    rejected += 1
                    say(f"tick {tick}: robot {robot} rejected ({g[0]:.2f}, {g[1]:.2f}): "
                        f"{reply.err.payload.to_string()}")
                return

        while not ended:
            try:
                kind, key, msg = inbox.get(timeout=1.0)
            except queue.Empty:
                if time.monotonic() - last_heard > args.timeout:
                    print("dispatcher: the fleet went silent", file=sys.stderr)
                    break
                continue
            last_heard = time.monotonic()
            if kind == "tick":
                tick = msg.get("tick", tick)
                for s in msg.get("states", []):
                    position[s["id"]] = tuple(s["pose"][:2])
                ended = bool(msg.get("done"))
            elif kind == "event":
                # Idle time is counted in the robot's own ticks: from the tick its route
                # finished to the tick it accepted the next goal.
                robot, ev, at = msg.get("id"), msg.get("kind"), msg.get("tick") or tick
                if robot not in stats or key.split("/")[-2] != str(robot):
                    continue
                if ev == "route_finished":
                    if robot in ours:
                        stats[robot]["finished"] += 1
                        ours.pop(robot)
                    target[robot] = None
                    idle_since.setdefault(robot, at)
                elif ev == "cancelled":
                    ours.pop(robot, None)
                    target[robot] = None
                    idle_since.setdefault(robot, at)
                elif ev == "goal_accepted":
                    stats[robot]["idle_ticks"] += max(0, at - idle_since.pop(robot, at))
                    route = msg.get("detail", {}).get("waypoints") or []
                    if route and tuple(route[-1]) != ours.get(robot):
                        ours.pop(robot, None)  # an operator's goal: the robot is busy with it
                        target[robot] = tuple(route[-1])
            if not ended and (args.goals == 0 or assigned_total < args.goals):
                for robot in ids:
                    if target[robot] is None:
                        assign(robot)

        for robot, since in idle_since.items():
            stats[robot]["idle_ticks"] += tick - since
        for s in stats.values():
            s["busy_fraction"] = round(1.0 - s["idle_ticks"] / tick, 4) if tick else 0.0
        report = {"ticks": tick, "ended": ended, "rejected": rejected, "robots": stats,
                  "goals_assigned": sum(s["assigned"] for s in stats.values()),
                  "goals_finished": sum(s["finished"] for s in stats.values())}
        print(f"{'robot':>5} {'assigned':>8} {'finished':>8} {'busy':>6}")
        for i in ids:
            s = stats[i]
            print(f"{i:>5} {s['assigned']:>8} {s['finished']:>8} {100 * s['busy_fraction']:>5.1f}%")
        print(f"ticks {tick}  goals assigned {report['goals_assigned']}  finished {report['goals_finished']}"
              f"  rejected {rejected}")
        if args.report:
            with open(args.report, "w") as f:
                json.dump(report, f, indent=2)
        if not ended:
            return 2
        return 1 if rejected else 0


if __name__ == "__main__":
    sys.exit(main())
