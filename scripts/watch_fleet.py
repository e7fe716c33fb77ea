#!/usr/bin/env python3
"""Watch a running fleet from outside, with nothing but eclipse-zenoh.

Subscribes to dmpc/<fleet>/**, holds an observer liveliness token (so that a simulator started
with --wait-observers waits for it), and computes its own figures from the robots' published
states: ticks seen per robot, plans seen per robot, and the minimum pairwise distance. Stops after
the simulator puts sim/summary, once the agents' last events are in (every agent gone and 0.5 s
more, at most 2 s), or on Ctrl-C. Prints every agent event (goal accepted/rejected/reached, route
finished, fallback) as it arrives.

    python3 scripts/watch_fleet.py --connect tcp/127.0.0.1:7447 --fleet demo --json-out watch.json
"""
import argparse
import itertools
import json
import math
import os
import sys
import threading
import time

import zenoh


class AgentTokens:
    """The ids of the agents whose liveliness tokens are up, kept current by a subscriber."""

    def __init__(self, session, prefix: str):
        self._lock = threading.Lock()
        self._alive = set()
        self._sub = session.liveliness().declare_subscriber(f"{prefix}/alive/agent/*", self._on_token, history=True)

    def _on_token(self, sample):
        try:
            i = int(str(sample.key_expr).rsplit("/", 1)[1])
        except ValueError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(i)
            else:
                self._alive.discard(i)

    def alive(self) -> set:
        with self._lock:
            return set(self._alive)

    def undeclare(self):
        self._sub.undeclare()


def wait_for_agents(session, prefix: str, tokens: AgentTokens, timeout: float) -> list:
    """Waits until every agent of the scenario (asked from sim/scenario) holds its liveliness
    token, and returns the ids still missing after `timeout` seconds.

    In peer mode we see an agent's token only over a direct link to it, and that link carries our
    subscription too: declaring the observer token (which lets the simulator start) before every
    agent is seen lost robot 0's first plan, published before gossip had linked us."""
    deadline = time.monotonic() + timeout
    ids = None
    while ids is None and time.monotonic() < deadline:
        for reply in session.get(f"{prefix}/sim/scenario", timeout=1.0):
            if reply.ok is not None:
                try:
                    ids = [a["id"] for a in json.loads(reply.ok.payload.to_bytes())["agents"]]
                except (ValueError, KeyError, TypeError):
                    pass
        if ids is None:
            time.sleep(0.1)
    if ids is None:
        return ["(no scenario from the simulator)"]
    while time.monotonic() < deadline:
        if tokens.alive().issuperset(ids):
            return []
        time.sleep(0.02)
    return sorted(set(ids) - tokens.alive())


def wait_for_last_events(tokens: AgentTokens):
    """After the summary: the agents' last events (what the final tick completed) come after it.
    Waits until every agent has gone and 0.5 s more (the end of a token can reach us before the
    data put just ahead of it), at most 2 s (docs/design.md, "Recordings")."""
    until = time.monotonic() + 2.0
    while time.monotonic() < until and tokens.alive():
        time.sleep(0.02)
    time.sleep(max(0.0, min(0.5, until - time.monotonic())))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", "-c", help="a zenoh configuration file (JSON5); "
                    "the flags below override it")
    ap.add_argument("--connect", "-e", action="append", default=[], help="endpoint to connect to")
    ap.add_argument("--mode", "-m", choices=["peer", "client"],
                    help="session mode (default: the config file's, else peer)")
    ap.add_argument("--fleet", default="demo")
    ap.add_argument("--timeout", type=float, default=120.0,
                    help="give up after this many seconds without a summary (0: wait until Ctrl-C, "
                         "for a real-time fleet)")
    ap.add_argument("--json-out", help="write the figures here as JSON")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()

    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    if args.mode or not args.config:
        conf.insert_json5("mode", json.dumps(args.mode or "peer"))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")

    prefix = f"dmpc/{args.fleet}"
    states = {}  # id -> {tick: (x, y)}
    plans = {}  # id -> count
    events = []  # {id, tick, kind}
    bad = 0
    summary = {}
    done = threading.Event()
    lock = threading.Lock()

    def on_sample(sample):
        nonlocal bad
        key = str(sample.key_expr)
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            with lock:
                bad += 1
            return
        parts = key.split("/")
        with lock:
            if len(parts) == 5 and parts[2] == "agent" and parts[4] == "state":
                states.setdefault(msg["id"], {})[msg["tick"]] = (msg["pose"][0], msg["pose"][1])
            elif len(parts) == 5 and parts[2] == "agent" and parts[4] == "event":
                events.append({"id": msg["id"], "tick": msg["tick"], "kind": msg["kind"], "detail": msg.get("detail")})
                if not args.quiet:
                    print(f"event r{msg['id']} tick {msg['tick']}: {msg['kind']} {json.dumps(msg.get('detail'))}")
            elif len(parts) == 5 and parts[2] == "agent" and parts[4] == "plan":
                plans[msg["id"]] = plans.get(msg["id"], 0) + 1
            elif key == f"{prefix}/sim/summary":
                summary.update(msg)
                done.set()

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"{prefix}/**", on_sample)
        agents = AgentTokens(session, prefix)
        missing = wait_for_agents(session, prefix, agents, min(args.timeout, 10.0) if args.timeout > 0 else 10.0)
        if missing:
            print(f"watch_fleet: agents {missing} are not up; watching without them", file=sys.stderr)
        token = session.liveliness().declare_token(f"{prefix}/alive/observer/py-{os.getpid()}")
        # On stderr (stdout may be the figures' JSON), flushed: a script or a test may wait for it.
        print(f"watch_fleet: watching {prefix}", file=sys.stderr, flush=True)
        try:
            ended = done.wait(args.timeout if args.timeout > 0 else None)
        except KeyboardInterrupt:
            ended = True  # the operator stopped watching: report what was seen
        if not ended:
            print("watch_fleet: no summary before the timeout", file=sys.stderr)
            return 1
        if done.is_set():
            try:
                wait_for_last_events(agents)
            except KeyboardInterrupt:
                pass  # the operator stopped watching: report what was seen
        token.undeclare()
        agents.undeclare()
        sub.undeclare()

    with lock:
        ticks = sorted(set().union(*[set(t) for t in states.values()])) if states else []
        min_d = math.inf
        for k in ticks:
            pts = [s[k] for s in states.values() if k in s]
            for a, b in itertools.combinations(pts, 2):
                min_d = min(min_d, math.dist(a, b))
        result = {
            "robots": sorted(states),
            "ticks_per_robot": {str(i): len(t) for i, t in states.items()},
            "plans_per_robot": {str(i): n for i, n in plans.items()},
            "last_tick": ticks[-1] if ticks else None,
            "min_distance": min_d,
            "summary_min_distance": summary.get("min_distance"),
            "summary_ticks": summary.get("ticks"),
            "malformed": bad,
            "events": events,
        }
    if not args.quiet:
        print(json.dumps(result, indent=2))
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(result, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
