#!/usr/bin/env python3
"""Write the configuration of a fleet mesh with identities and access control: a `zenohd` router
config with user/password authentication and an ACL, the password dictionary, and one client
config per role (simulator, agent-<id> for each robot, operator, observer).

    python3 scripts/secure_mesh.py --fleet demo --ids 0-3 --listen tcp/0.0.0.0:7447 \\
        --connect tcp/ROUTER-HOST:7447 --out deploy/demo
    zenohd -c deploy/demo/router.json5
    simulator --scenario s.toml --fleet demo -c deploy/demo/simulator.json5
    agent --id 2 --fleet demo -c deploy/demo/agent-2.json5

What the ACL allows (everything else is denied; a denied put is dropped silently by the router):
* every role: subscribe to and query liveliness of `dmpc/<fleet>/**`, get `sim/scenario`;
* simulator: put `sim/*` and `agent/*/state`; serve `sim/scenario`, `sim/stop` and the catch-all
  `agent/*/goal` (unknown ids); its liveliness token `alive/simulator/*`;
* agent i: put `agent/i/{cmd,plan,event}`; serve `agent/i/plan` (the barrier) and `agent/i/goal`;
  get `agent/*/plan`; its token `alive/agent/i`;
* operator: put and get `agent/*/goal`, get `sim/stop`;
* observer: its token `alive/observer/*`, nothing else beyond reading.
A client without credentials, or with a wrong password, is refused at the handshake.

Passwords are drawn at random (`secrets`); keep the directory private. With `--tls CERT KEY CA`
the router listens encrypted (give `quic/...` endpoints; `tls/...` works too, but zenoh 1.10.2's
TLS-over-TCP link drops messages under load, docs/operations.md) and clients check its certificate. With
`--mtls CA_KEY` as well (the key of that CA), every role also gets its own client certificate,
common name = the role, signed by the CA (`<role>.pem`, `<role>.key`, with `openssl`); the router
requires one (mutual TLS) and the ACL's subjects are then the password *and* the certificate: a
stolen password is useless without the role's key, and a role's key without its password.
"""
import argparse
import json
import os
import secrets
import subprocess


def parse_ids(text: str) -> list:
    """Robot ids from `0-7`, `0,2,5` or both (`0-3,8`); an argparse error for anything else."""
    ids = []
    for part in text.split(","):
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-"))
            else:
                lo = hi = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r} is not an id or a range of ids (0-7, 0,2,5)")
        if lo < 0 or hi < lo:
            raise argparse.ArgumentTypeError(f"{part!r}: ids are 0 or more, a range low-high")
        ids.extend(range(lo, hi + 1))
    return sorted(set(ids))


def rule(rid: str, messages: list, keys: list, flows=("ingress",)) -> dict:
    return {"id": rid, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": keys}


def client_certificate(out: str, role: str, ca: str, ca_key: str) -> tuple:
    """A key and a certificate with common name `role`, signed by the CA, in `out`."""
    key, csr, cert, ext = (os.path.join(out, f"{role}.{x}") for x in ("key", "csr", "pem", "ext"))
    run = lambda *a: subprocess.run(a, check=True, capture_output=True)  # noqa: E731
    run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj", f"/CN={role}")
    # An X.509 v3 end-entity certificate for client authentication (rustls refuses v1).
    with open(ext, "w") as f:
        f.write("basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                "extendedKeyUsage=clientAuth\n")
    run("openssl", "x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial",
        "-out", cert, "-days", "365", "-extfile", ext)
    os.remove(csr)
    os.remove(ext)
    os.chmod(key, 0o600)
    return cert, key


def acl(fleet: str, ids: list, mtls: bool = False) -> dict:
    p = f"dmpc/{fleet}"
    rules = [
        # The router delivers whatever it accepted to whoever subscribed.
        rule("deliver", ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                         "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
             [f"{p}/**"], flows=("egress",)),
        rule("read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], [f"{p}/**"]),
        rule("scenario", ["query"], [f"{p}/sim/scenario"]),
        rule("sim-put", ["put"], [f"{p}/sim/*", f"{p}/agent/*/state"]),
        rule("sim-serve", ["declare_queryable", "reply"],
             [f"{p}/sim/scenario", f"{p}/sim/stop", f"{p}/agent/*/goal"]),
        rule("sim-token", ["liveliness_token"], [f"{p}/alive/simulator/*"]),
        rule("operator", ["put", "query"], [f"{p}/agent/*/goal"]),
        rule("operator-stop", ["query"], [f"{p}/sim/stop"]),
        rule("observer-token", ["liveliness_token"], [f"{p}/alive/observer/*"]),
        rule("agent-get", ["query"], [f"{p}/agent/*/plan"]),
    ]
    def subject(r):
        s = {"id": r, "usernames": [r]}
        if mtls:
            s["cert_common_names"] = [r]
        return s

    subjects = [subject(r) for r in ["simulator", "operator", "observer"]]
    policies = [
        {"rules": ["deliver", "read", "scenario"],
         "subjects": ["simulator", "operator", "observer"] + [f"agent-{i}" for i in ids]},
        {"rules": ["sim-put", "sim-serve", "sim-token"], "subjects": ["simulator"]},
        {"rules": ["operator", "operator-stop"], "subjects": ["operator"]},
        {"rules": ["observer-token"], "subjects": ["observer"]},
    ]
    for i in ids:
        a = f"agent-{i}"
        rules.append(rule(f"{a}-put", ["put"], [f"{p}/agent/{i}/cmd", f"{p}/agent/{i}/plan", f"{p}/agent/{i}/event"]))
        rules.append(rule(f"{a}-serve", ["declare_queryable", "reply"], [f"{p}/agent/{i}/plan", f"{p}/agent/{i}/goal"]))
        rules.append(rule(f"{a}-token", ["liveliness_token"], [f"{p}/alive/agent/{i}"]))
        subjects.append(subject(a))
        policies.append({"rules": [f"{a}-put", f"{a}-serve", f"{a}-token", "agent-get"], "subjects": [a]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fleet", default="demo")
    ap.add_argument("--ids", required=True, type=parse_ids, help="robot ids: 0-7 or 0,2,5")
    ap.add_argument("--listen", action="append", default=[], help="router endpoint(s)")
    ap.add_argument("--connect", action="append", default=[], help="the router as clients reach it")
    ap.add_argument("--tls", nargs=3, metavar=("CERT", "KEY", "CA"),
                    help="router certificate and key, and the CA clients check it against")
    ap.add_argument("--mtls", metavar="CA_KEY",
                    help="with --tls: the CA's key; every role gets a client certificate and needs it")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.mtls and not args.tls:
        ap.error("--mtls needs --tls (the CA that signs the client certificates)")
    ids = args.ids
    users = ["simulator", "operator", "observer"] + [f"agent-{i}" for i in ids]
    passwords = {u: secrets.token_urlsafe(18) for u in users}
    os.makedirs(args.out, exist_ok=True)
    dictionary = os.path.join(os.path.abspath(args.out), "users.txt")
    with open(dictionary, "w") as f:
        f.writelines(f"{u}:{pw}\n" for u, pw in passwords.items())
    os.chmod(dictionary, 0o600)
    router = {
        "mode": "router",
        "listen": {"endpoints": args.listen or ["tcp/0.0.0.0:7447"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary}}},
        "access_control": acl(args.fleet, ids, mtls=bool(args.mtls)),
    }
    client_tls = {}
    if args.tls:
        cert, key, ca = (os.path.abspath(x) for x in args.tls)
        router["transport"]["link"] = {"tls": {"listen_certificate": cert, "listen_private_key": key}}
        client_tls = {"link": {"tls": {"root_ca_certificate": ca}}}
        if args.mtls:
            router["transport"]["link"]["tls"].update({"enable_mtls": True, "root_ca_certificate": ca})
    with open(os.path.join(args.out, "router.json5"), "w") as f:
        json.dump(router, f, indent=2)
    for u in users:
        client = {
            "mode": "client",
            "connect": {"endpoints": args.connect or ["tcp/127.0.0.1:7447"]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": u, "password": passwords[u]}},
                          **json.loads(json.dumps(client_tls))},
        }
        if args.mtls:
            cert, key = client_certificate(os.path.abspath(args.out), u, os.path.abspath(args.tls[2]),
                                           os.path.abspath(args.mtls))
            client["transport"]["link"]["tls"].update(
                {"enable_mtls": True, "connect_certificate": cert, "connect_private_key": key})
        path = os.path.join(args.out, f"{u}.json5")
        with open(path, "w") as f:
            json.dump(client, f, indent=2)
        os.chmod(path, 0o600)
    print(f"secure_mesh: wrote router.json5, users.txt and {len(users)} client configs to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
