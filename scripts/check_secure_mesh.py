#!/usr/bin/env python3
"""Check a secured fleet mesh from outside, with eclipse-zenoh clients holding the role configs
that scripts/secure_mesh.py wrote: who may connect, put, serve and ask. Needs the router running
(`zenohd -c DIR/router.json5`).

    python3 scripts/check_secure_mesh.py DIR --fleet demo

Prints one line per check and exits 1 if any failed.
"""
import argparse
import json
import os
import sys
import threading
import time

import zenoh


def config(path: str) -> zenoh.Config:
    return zenoh.Config.from_file(path)


def without_credentials(path: str, user=None, password=None) -> zenoh.Config:
    with open(path) as f:
        c = json.load(f)
    if user is None:
        del c["transport"]["auth"]
    else:
        c["transport"]["auth"]["usrpwd"] = {"user": user, "password": password}
    return config_of(c)


def config_of(c: dict) -> zenoh.Config:
    """A client config from a role config's JSON, as edited by a check."""
    conf = zenoh.Config()
    for k in ("mode", "connect", "scouting", "transport"):
        conf.insert_json5(k, json.dumps(c[k]))
    return conf


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir")
    ap.add_argument("--fleet", default="demo")
    args = ap.parse_args()
    p = f"dmpc/{args.fleet}"
    role = lambda r: os.path.join(args.dir, f"{r}.json5")  # noqa: E731
    results = []

    def check(name, ok, detail=""):
        results.append(ok)
        print(f"{'ok  ' if ok else 'FAIL'} {name}{': ' + str(detail) if detail else ''}")

    def refused(name, conf):
        """Checks that a client with `conf` cannot open a session through the router."""
        try:
            zenoh.open(conf).close()
            check(name, False, "it connected")
        except Exception as e:  # zenoh raises ZError when no router accepts it
            check(name, True, type(e).__name__)

    for label, conf in [("no credentials", without_credentials(role("observer"))),
                        ("wrong password", without_credentials(role("observer"), "observer", "guess")),
                        ("unknown user", without_credentials(role("observer"), "mallory", "x"))]:
        refused(f"a client with {label} is refused", conf)

    def observer_json():
        with open(role("observer")) as f:
            return json.load(f)

    tls = observer_json()["transport"].get("link", {}).get("tls") or {}
    if tls:
        # Right credentials, but a client that does not trust the router's CA: the TLS handshake
        # fails before any password is sent.
        c = observer_json()
        del c["transport"]["link"]
        refused("a TLS client that does not trust the router's CA is refused", config_of(c))
    mtls = tls.get("connect_certificate")
    if mtls:
        # Mutual TLS: the right password without a client certificate is refused at the handshake.
        c = observer_json()
        for k in ("enable_mtls", "connect_certificate", "connect_private_key"):
            c["transport"]["link"]["tls"].pop(k)
        refused("a client without a client certificate is refused (mTLS)", config_of(c))

    sessions = {r: zenoh.open(config(role(r))) for r in ["simulator", "agent-0", "agent-1", "agent-2", "operator", "observer"]}
    got = {}
    lock = threading.Lock()

    def record(who):
        def cb(sample):
            with lock:
                got.setdefault(who, []).append((str(sample.key_expr), sample.payload.to_bytes().decode()))
        return cb

    subs = [
        sessions["simulator"].declare_subscriber(f"{p}/agent/**", record("simulator")),
        sessions["agent-0"].declare_subscriber(f"{p}/sim/tick", record("agent-0 tick")),
        sessions["agent-0"].declare_subscriber(f"{p}/agent/0/goal", record("agent-0 goal")),
        sessions["observer"].declare_subscriber(f"{p}/**", record("observer")),
    ]
    time.sleep(1.0)  # declarations reach the router
    sessions["agent-0"].put(f"{p}/agent/0/plan", "agent-0 own plan")
    sessions["agent-0"].put(f"{p}/agent/0/cmd", "agent-0 own cmd")
    sessions["agent-1"].put(f"{p}/agent/0/plan", "agent-1 forging 0's plan")
    sessions["observer"].put(f"{p}/agent/0/cmd", "observer driving 0")
    sessions["operator"].put(f"{p}/agent/0/cmd", "operator driving 0")
    sessions["simulator"].put(f"{p}/sim/tick", "simulator tick")
    sessions["agent-1"].put(f"{p}/sim/tick", "agent-1 forging a tick")
    sessions["operator"].put(f"{p}/agent/0/goal", "operator goal")
    sessions["observer"].put(f"{p}/agent/0/goal", "observer goal")
    time.sleep(1.0)
    with lock:
        sim = [v for _, v in got.get("simulator", [])]
        ticks = [v for _, v in got.get("agent-0 tick", [])]
        goals = [v for _, v in got.get("agent-0 goal", [])]
        seen_by_observer = [v for _, v in got.get("observer", [])]
    check("agent 0 puts its own plan and command", "agent-0 own plan" in sim and "agent-0 own cmd" in sim, sim)
    check("agent 1 cannot put agent 0's plan", "agent-1 forging 0's plan" not in sim, sim)
    check("observers and operators cannot drive a robot",
          "observer driving 0" not in sim and "operator driving 0" not in sim, sim)
    check("only the simulator puts sim/tick", ticks == ["simulator tick"], ticks)
    check("operators may give goals, observers may not", goals == ["operator goal"], goals)
    check("an observer reads everything that was allowed",
          {"agent-0 own plan", "simulator tick", "operator goal"} <= set(seen_by_observer), seen_by_observer)

    # The barrier: agent 0 serves its plan; agent 2 may ask for it, agent 1 may not serve it, and
    # an operator may not ask.
    q0 = sessions["agent-0"].declare_queryable(f"{p}/agent/0/plan", lambda q: q.reply(f"{p}/agent/0/plan", "from agent-0"))
    q1 = sessions["agent-1"].declare_queryable(f"{p}/agent/0/plan", lambda q: q.reply(f"{p}/agent/0/plan", "from agent-1"))
    time.sleep(1.0)
    # Asked by agent 2: agent 1's own gets would reach its own queryable inside its session,
    # never passing the router.
    replies = [r.ok.payload.to_bytes().decode() for r in sessions["agent-2"].get(f"{p}/agent/0/plan?cycle=1", timeout=2.0) if r.ok is not None]
    check("agent 2 gets agent 0's plan from agent 0 only (agent 1 may not serve it)", replies == ["from agent-0"], replies)
    replies = [r.ok.payload.to_bytes().decode() for r in sessions["operator"].get(f"{p}/agent/0/plan?cycle=1", timeout=2.0) if r.ok is not None]
    check("an operator cannot query the barrier", replies == [], replies)

    if mtls:
        # Agent 0's password with agent 1's certificate: no subject matches, nothing is allowed.
        with open(role("agent-0")) as f:
            c = json.load(f)
        with open(role("agent-1")) as f:
            other = json.load(f)["transport"]["link"]["tls"]
        for k in ("connect_certificate", "connect_private_key"):
            c["transport"]["link"]["tls"][k] = other[k]
        conf = config_of(c)
        mixed = zenoh.open(conf)
        time.sleep(0.5)
        mixed.put(f"{p}/agent/0/plan", "agent-0's password, agent-1's certificate")
        time.sleep(1.0)
        with lock:
            sim = [v for _, v in got.get("simulator", [])]
        check("agent 0's password with agent 1's certificate cannot put agent 0's plan (mTLS)",
              "agent-0's password, agent-1's certificate" not in sim, sim)
        mixed.close()

    tok = sessions["observer"].liveliness().declare_token(f"{p}/alive/agent/0")
    time.sleep(0.5)
    alive = [str(r.ok.key_expr) for r in sessions["simulator"].liveliness().get(f"{p}/alive/agent/*", timeout=2.0) if r.ok is not None]
    check("an observer cannot pose as agent 0", alive == [], alive)
    for x in [tok, q0, q1, *subs]:
        x.undeclare()
    for s in sessions.values():
        s.close()
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
