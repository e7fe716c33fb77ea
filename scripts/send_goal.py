#!/usr/bin/env python3
"""Send a robot a goal, a route or a cancel, with nothing but eclipse-zenoh, and print the reply.

    python3 scripts/send_goal.py -e tcp/127.0.0.1:7447 --id 0 --x 1.0 --y 0.5
    python3 scripts/send_goal.py --id 2 --waypoints "[[0, 0], [1, 1], [1.5, -1]]"
    python3 scripts/send_goal.py --id 1 --cancel
    python3 scripts/send_goal.py --id 1 --raw '{"x": 1}'      # any payload, to see the error reply
    python3 scripts/send_goal.py --id 1 --x 1 --y 1 --put     # fire and forget (errors become events)
    python3 scripts/send_goal.py --all --cancel               # stop every robot of the fleet

With --all the key is dmpc/{fleet}/agent/*/goal: every robot gets the payload and answers for
itself, one JSON line each. Only a cancel is taken that way (a fleet-wide stop); a goal or route
for several robots at once is refused by each, since no two of them can stand on one point.

Exit status: 0 = accepted (by every robot that answered), 1 = rejected (the reason is printed),
2 = no answer.
"""
import argparse
import json
import sys
import time

import zenoh


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", "-e", action="append", default=[])
    ap.add_argument("--mode", "-m", default="peer", choices=["peer", "client"])
    ap.add_argument("--fleet", default="demo")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", type=int)
    who.add_argument("--all", action="store_true", help="every robot (agent/*/goal)")
    ap.add_argument("--x", type=float)
    ap.add_argument("--y", type=float)
    ap.add_argument("--theta", type=float)
    ap.add_argument("--waypoints", help="JSON list of [x, y]")
    ap.add_argument("--cancel", action="store_true")
    ap.add_argument("--raw", help="send this payload as it is")
    ap.add_argument("--raw-file", help="send the contents of this file as it is")
    ap.add_argument("--put", action="store_true", help="put instead of get (no reply)")
    ap.add_argument("--timeout", type=float, default=5.0)
    args = ap.parse_args()

    if args.raw_file is not None:
        with open(args.raw_file, "rb") as f:
            payload = f.read()
    elif args.raw is not None:
        payload = args.raw
    elif args.cancel:
        payload = json.dumps({"cancel": True})
    elif args.waypoints is not None:
        payload = json.dumps({"waypoints": json.loads(args.waypoints)})
    elif args.x is not None and args.y is not None:
        goal = {"x": args.x, "y": args.y}
        if args.theta is not None:
            goal["theta"] = args.theta
        payload = json.dumps(goal)
    else:
        ap.error("give --x and --y, --waypoints, --cancel, --raw or --raw-file")
    if args.all and args.put and not args.cancel:
        # Every robot refuses it, and a put has no answer to say so: say it here.
        ap.error("--all --put takes only --cancel: a goal for every robot is refused by each")

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    key = f"dmpc/{args.fleet}/agent/{'*' if args.all else args.id}/goal"
    with zenoh.open(conf) as session:
        if args.all:
            return to_every_robot(session, args, key, payload)
        # A get that reaches no queryable returns at once with no reply: first wait (briefly) for
        # the agent's liveliness token, i.e. for a route to it. An unknown id never shows one; the
        # simulator then answers the get with an error.
        token = f"dmpc/{args.fleet}/alive/agent/{args.id}"
        deadline = time.monotonic() + min(args.timeout, 3.0)
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in session.liveliness().get(token, timeout=0.5)):
                break
            time.sleep(0.1)
        if args.put:
            session.put(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
            print(json.dumps({"sent": True}))
            return 0
        for reply in session.get(key, payload=payload, timeout=args.timeout):
            if reply.ok is not None:
                print(reply.ok.payload.to_string())
                return 0
            print(reply.err.payload.to_string())
            return 1
    print(json.dumps({"ok": False, "error": f"no agent answered on {key}"}))
    return 2


def to_every_robot(session, args, key, payload) -> int:
    """Sends the payload to every robot whose agent is alive, and prints each one's answer."""
    # As for one robot, wait (briefly) until the agents' liveliness tokens are seen, and their
    # number holds for two looks: a get sent before reaches none or some of them.
    tokens = f"dmpc/{args.fleet}/alive/agent/*"
    deadline = time.monotonic() + min(args.timeout, 3.0)
    seen = -1
    while time.monotonic() < deadline:
        now = sum(1 for r in session.liveliness().get(tokens, timeout=0.5) if r.ok is not None)
        if now > 0 and now == seen:
            break
        seen = now
        time.sleep(0.1)
    if args.put:
        session.put(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        print(json.dumps({"sent": True}))
        return 0
    answers = 0
    refused = False
    for reply in session.get(key, payload=payload, timeout=args.timeout):
        answers += 1
        if reply.ok is not None:
            print(reply.ok.payload.to_string())
        else:
            print(reply.err.payload.to_string())
            refused = True
    if answers == 0:
        print(json.dumps({"ok": False, "error": f"no agent answered on {key}"}))
        return 2
    return 1 if refused else 0


if __name__ == "__main__":
    sys.exit(main())
