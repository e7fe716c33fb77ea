//! Identities and access control with a real `zenohd`: the configuration `scripts/secure_mesh.py`
//! writes (user/password per role, an ACL that lets agent i alone put its plan and command), checked
//! from outside by `scripts/check_secure_mesh.py` (eclipse-zenoh clients holding each role's config),
//! then a whole fleet run through the secured router, one identity per process, over TCP and over
//! TLS with certificates made here.

use common::Scenario;
use fleet::launcher::free_port;
use fleet::reference::ReferenceLoop;
use fleet_tests::{binary, read_summary, repo, run_ok, start_zenohd, tmp, ChildGuard};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

/// Writes the mesh's configuration for `fleet` (robots 0..=3) into a fresh directory: encrypted
/// with the certificates in `tls`, and with a client certificate per role if `mtls`.
fn secure_mesh(name: &str, fleet: &str, endpoint: &str, tls: Option<&Path>, mtls: bool) -> PathBuf {
    let dir = tmp(name);
    let _ = std::fs::remove_dir_all(&dir);
    let mut cmd = Command::new("python3");
    cmd.arg(repo().join("scripts/secure_mesh.py"))
        .args([
            "--fleet",
            fleet,
            "--ids",
            "0-3",
            "--listen",
            endpoint,
            "--connect",
            endpoint,
        ])
        .arg("--out")
        .arg(&dir);
    if let Some(certs) = tls {
        cmd.arg("--tls")
            .arg(certs.join("router.pem"))
            .arg(certs.join("router.key"))
            .arg(certs.join("ca.pem"));
        if mtls {
            cmd.arg("--mtls").arg(certs.join("ca.key"));
        }
    }
    run_ok(&mut cmd);
    dir
}

/// A test CA and a certificate for `localhost` / 127.0.0.1 signed by it (openssl).
fn certificates(name: &str) -> PathBuf {
    let dir = tmp(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let ssl = |args: &[&str]| {
        run_ok(Command::new("openssl").args(args).current_dir(&dir));
    };
    ssl(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=dmpc-test-ca",
    ]);
    ssl(&[
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "router.key",
        "-out",
        "router.csr",
        "-subj",
        "/CN=localhost",
    ]);
    std::fs::write(
        dir.join("ext.cnf"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n",
    )
    .unwrap();
    ssl(&[
        "x509",
        "-req",
        "-in",
        "router.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "router.pem",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
    ]);
    dir
}

/// Starts zenohd with the mesh's router config and waits for its port.
fn router(dir: &Path, port: u16) -> ChildGuard {
    let config = dir.join("router.json5");
    start_zenohd(&["-c".as_ref(), config.as_os_str()], port)
}

/// The outside checks (refused clients, forged puts, the barrier, liveliness) all pass; returns
/// their report.
fn check_from_outside(dir: &Path, fleet: &str) -> String {
    let out = Command::new("python3")
        .arg(repo().join("scripts/check_secure_mesh.py"))
        .arg(dir)
        .args(["--fleet", fleet])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.lines().count() >= 12,
        "fewer checks than expected:\n{text}"
    );
    text.into_owned()
}

/// intersection4 through the secured router: simulator, four agents and the logger, each with its
/// own identity; no pair closer than d_safe and a recording of every tick, and with `exact` the
/// result equals the reference loop's.
fn fleet_through(dir: &Path, fleet: &str, exact: bool) {
    let path = repo().join("scenarios/intersection4.toml");
    let reference = ReferenceLoop::new(&Scenario::load(&path).unwrap()).run();
    let (summary, rrd) = (tmp(&format!("{fleet}.json")), tmp(&format!("{fleet}.rrd")));
    let sim = Command::new(binary("simulator"))
        .arg("--scenario")
        .arg(&path)
        .args(["--fleet", fleet, "--wait-observers", "1", "-c"])
        .arg(dir.join("simulator.json5"))
        .arg("--summary")
        .arg(&summary)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut sim = ChildGuard(sim);
    let _agents: Vec<ChildGuard> = (0..4)
        .map(|i| {
            let child = Command::new(binary("agent"))
                .args(["--id", &i.to_string(), "--fleet", fleet, "-c"])
                .arg(dir.join(format!("agent-{i}.json5")))
                .spawn()
                .unwrap();
            ChildGuard(child)
        })
        .collect();
    run_ok(
        Command::new(binary("viewer"))
            .arg("--save")
            .arg(&rrd)
            .args(["--fleet", fleet, "-c"])
            .arg(dir.join("observer.json5")),
    );
    let status = sim
        .wait_for(Duration::from_secs(120))
        .expect("simulator ended");
    let sum = read_summary(&summary);
    assert_eq!(sum.collisions, 0, "{}", sum.table());
    if exact {
        assert!(status.success(), "simulator: {status}\n{}", sum.table());
        assert_eq!(sum.deterministic_part(), reference.deterministic_part());
        assert_eq!(sum.barrier_timeouts, 0);
    }
    let r = fleet_tests::read_rrd(&rrd);
    assert_eq!(r["ticks"].as_array().unwrap().len() as u64, sum.ticks + 1);
}

#[test]
fn only_the_right_identities_drive_plan_and_route_over_tcp() {
    let port = free_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let dir = secure_mesh("secure-tcp", "it-secure", &endpoint, None, false);
    let _router = router(&dir, port);
    check_from_outside(&dir, "it-secure");
    fleet_through(&dir, "it-secure", true);
}

/// A fresh CA and router certificate, the mesh's configuration for endpoints `scheme/localhost`
/// (`tls` or `quic`) with a client certificate per role if `mtls`, and a zenohd running it.
fn encrypted_mesh(name: &str, fleet: &str, scheme: &str, mtls: bool) -> (PathBuf, ChildGuard) {
    let certs = certificates(&format!("{name}-certs"));
    let port = free_port().unwrap();
    let endpoint = format!("{scheme}/localhost:{port}");
    let dir = secure_mesh(name, fleet, &endpoint, Some(&certs), mtls);
    let router = router(&dir, port);
    (dir, router)
}

/// The two outside checks of mutual TLS passed: no client certificate, refused; agent 0's password
/// with agent 1's certificate, cannot put agent 0's plan.
fn passed_the_mtls_checks(report: &str) {
    for check in [
        "a client without a client certificate is refused (mTLS)",
        "agent 0's password with agent 1's certificate cannot put agent 0's plan (mTLS)",
    ] {
        assert!(
            report.contains(&format!("ok   {check}")),
            "{check}:\n{report}"
        );
    }
}

/// The same identities over TLS over TCP, with mutual TLS (as the QUIC test below): the outside
/// checks, the two of mTLS, and a run equal to the reference. zenoh 1.10.2's own TLS link read and
/// wrote one rustls stream from two tasks at once (eclipse-zenoh/zenoh#2557): links closed under
/// load and 6 of 7 such runs left the reference (one with a collision, docs/operations.md). It passes with
/// our copy of the link (`vendor/zenoh-link-tls`) in the binaries and in zenohd
/// (`scripts/install-zenohd`).
#[test]
fn the_same_identities_work_over_tls_with_client_certificates() {
    let (dir, _router) = encrypted_mesh("secure-tls", "it-secure-tls", "tls", true);
    let text = check_from_outside(&dir, "it-secure-tls");
    passed_the_mtls_checks(&text);
    fleet_through(&dir, "it-secure-tls", true);
}

/// The same identities over QUIC (TLS 1.3 inside, the same certificates and config section),
/// with mutual TLS: every role also holds a client certificate (common name = the role), and the
/// ACL's subjects are password *and* certificate. Exact, as TLS over TCP (above) with our copy of its link:
/// the outside checks, two more for mTLS (no client certificate: refused; agent 0's password with
/// agent 1's certificate: cannot put agent 0's plan), and a run equal to the reference.
#[test]
fn the_same_identities_work_over_quic_with_client_certificates() {
    let (dir, _router) = encrypted_mesh("secure-quic", "it-secure-quic", "quic", true);
    assert!(dir.join("agent-0.pem").exists() && dir.join("agent-0.key").exists());
    let text = check_from_outside(&dir, "it-secure-quic");
    passed_the_mtls_checks(&text);
    fleet_through(&dir, "it-secure-quic", true);
}

/// `scripts/secure_mesh.py --ids` that are not ids: an argparse error naming the part (exit 2),
/// not a traceback, and nothing written.
#[test]
fn ids_that_are_not_ids_are_refused_with_a_clear_error() {
    for bad in ["0--1", "a", "5-2", "0,,3"] {
        let out_dir = tmp(&format!("secure-bad-ids-{}", bad.replace(',', "c")));
        let _ = std::fs::remove_dir_all(&out_dir);
        let out = Command::new("python3")
            .arg(repo().join("scripts/secure_mesh.py"))
            .args(["--ids", bad, "--out"])
            .arg(&out_dir)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--ids {bad}: {err}");
        assert!(err.contains("argument --ids"), "--ids {bad}: {err}");
        assert!(!err.contains("Traceback"), "--ids {bad}: {err}");
        assert!(!out_dir.exists(), "--ids {bad} wrote {}", out_dir.display());
    }
}
