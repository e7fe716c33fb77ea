//! Helpers shared by the integration tests in `tests/tests/`: where the repository and the built
//! binaries are, scratch files, and running a command that must succeed.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root. Read at run time (Cargo sets `CARGO_MANIFEST_DIR` for every test it runs):
/// the compile-time value names the checkout that *built* the binary, and two clones sharing one
/// target directory (`scripts/env.sh`) get each other's up-to-date binaries — seen: a fresh clone's
/// tests looking for scenarios in a checkout that no longer existed.
pub fn repo() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("..")
}

/// A workspace binary: they sit next to the test executable's `deps/` directory.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let p = exe.parent().unwrap().parent().unwrap().join(name);
    assert!(
        p.exists(),
        "{} not built (cargo test --workspace --no-run)",
        p.display()
    );
    p
}

/// A scratch path, unique to this test process.
pub fn tmp(name: &str) -> PathBuf {
    scratch_dir("fleet-it").join(name)
}

/// This test process's scratch directory, `$TMPDIR/PREFIX-RUN-PID` (`RUN`: the process that
/// started the test binaries, `cargo test`; `PID`: this one), made on first use. The first use in
/// a process also removes the `PREFIX-*` directories of earlier runs, whose processes have all
/// exited: the files of the last run, every test binary's, stay to be read after a failure, and
/// runs do not pile up in the temporary directory (they did: 196 directories, 600 MB, after a day
/// of test runs). Whether a process is alive is read from `/proc`; without it (not Linux) nothing
/// is removed.
pub fn scratch_dir(prefix: &str) -> PathBuf {
    static SWEPT: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let tmp = std::env::temp_dir();
    let mut swept = SWEPT.lock().unwrap();
    if !swept.iter().any(|p| p == prefix) {
        swept.push(prefix.to_string());
        remove_scratch_of_earlier_runs(&tmp, prefix);
    }
    let d = tmp.join(format!(
        "{prefix}-{}-{}",
        std::os::unix::process::parent_id(),
        std::process::id()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Removes `tmp/PREFIX-N[-N…]` where no process `N` is alive (a run's starter and its test
/// process; the older `PREFIX-PID` names too).
fn remove_scratch_of_earlier_runs(tmp: &Path, prefix: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return;
    };
    let alive = |pid: &u32| Path::new(&format!("/proc/{pid}")).exists();
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pids) = name
            .to_str()
            .and_then(|n| n.strip_prefix(prefix))
            .and_then(|n| n.strip_prefix('-'))
            .and_then(|n| {
                n.split('-')
                    .map(|p| p.parse::<u32>().ok())
                    .collect::<Option<Vec<u32>>>()
            })
        else {
            continue;
        };
        if !pids.iter().any(alive) {
            // Another user's directory that we may not remove is left.
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Writes a 32-robot antipodal circle (0.55 m between neighbours) as `name` in [`tmp`]: the
/// fleet of the tests that need more robots than `scenarios/` has.
pub fn circle32_scenario(name: &str) -> PathBuf {
    let path = tmp(name);
    std::fs::write(
        &path,
        "name = \"circle32\"\ndt = 0.1\nmax_time = 120.0\nd_safe = 0.2\n\
         arena = { min = [-3.5, -3.5], max = [3.5, 3.5] }\n[circle]\nn = 32\nradius = 2.8\n",
    )
    .unwrap();
    path
}

/// Runs `cmd` to completion and asserts exit status 0, showing its output otherwise.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{:?}\n{}\n{}",
        cmd,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Reads a summary JSON file.
pub fn read_summary(path: &Path) -> common::messages::Summary {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Waits (at most `within`) for a run to exit 0, reads its summary, prints its table, and checks
/// what every fault test must leave true: `arrived` robots home and no pair closer than d_safe.
pub fn ended_safely(
    run: &mut ChildGuard,
    summary: &Path,
    within: std::time::Duration,
    arrived: usize,
) -> common::messages::Summary {
    let status = run.wait_for(within).expect("the run did not end");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(summary);
    eprintln!("{}", sum.table());
    assert_eq!(
        (sum.arrived, sum.collisions),
        (arrived, 0),
        "{}",
        sum.table()
    );
    assert!(sum.min_distance >= 0.2, "{}", sum.table());
    sum
}

/// A recording read back by the real Python rerun-sdk (`scripts/read_rrd.py`), as its JSON.
pub fn read_rrd(path: &Path) -> serde_json::Value {
    let out = Command::new("python3")
        .arg(repo().join("scripts/read_rrd.py"))
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "read_rrd.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The texts of a recording's `events` log (`r1 goal_accepted {...}`), from [`read_rrd`].
pub fn rrd_event_texts(r: &serde_json::Value) -> Vec<&str> {
    r["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[1].as_str().unwrap())
        .collect()
}

/// Runs `scripts/send_goal.py` (eclipse-zenoh) against a fleet and returns its output.
pub fn send_goal(endpoint: &str, fleet: &str, args: &[&str]) -> Output {
    Command::new("python3")
        .arg(repo().join("scripts/send_goal.py"))
        .args(["-e", endpoint, "--fleet", fleet])
        .args(args)
        .output()
        .unwrap()
}

/// Bad goals for robot `id`, each with the words its error reply must contain: malformed JSON,
/// NaN, outside the arena, an empty route, a wrong shape, a 10 MB payload, an unknown id.
pub fn bad_goal_cases(id: u32) -> Vec<(Vec<String>, &'static str)> {
    let big = tmp("10MB.json");
    if !big.exists() {
        std::fs::write(&big, vec![b' '; 10 << 20]).unwrap();
    }
    let id = id.to_string();
    let with_id = |rest: &[&str]| -> Vec<String> {
        ["--id", id.as_str()]
            .iter()
            .chain(rest)
            .map(|s| s.to_string())
            .collect()
    };
    vec![
        (with_id(&["--raw", "{\"x\": 1,"]), "malformed JSON"),
        (
            with_id(&["--raw", "{\"x\": NaN, \"y\": 0}"]),
            "not a finite number",
        ),
        (with_id(&["--x", "9", "--y", "0"]), "outside the arena"),
        (with_id(&["--waypoints", "[]"]), "empty route"),
        (with_id(&["--raw", "{\"speed\": 3}"]), "need {x, y}"),
        (
            with_id(&["--raw-file", &big.to_string_lossy()]),
            "larger than the limit",
        ),
        (
            ["--id", "42", "--x", "0", "--y", "0"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            "unknown agent id 42",
        ),
    ]
}

/// Sends every bad goal of [`bad_goal_cases`] as a `get` and checks that each is answered with
/// an error reply that says why.
pub fn assert_bad_goals_rejected(endpoint: &str, fleet: &str, id: u32) {
    for (args, reason) in bad_goal_cases(id) {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = send_goal(endpoint, fleet, &args);
        let text = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {text}");
        let r: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
        assert_eq!(r["ok"], false);
        assert!(
            r["error"].as_str().unwrap().contains(reason),
            "{args:?}: {text} should say {reason:?}"
        );
    }
}

/// A running `fleet run`: the child (killed if the test fails) and the loopback endpoint it
/// listens on, for outside clients.
pub struct RunningFleet {
    pub child: ChildGuard,
    pub endpoint: String,
}

/// Starts `fleet run scenarios/{scenario} --fleet {fleet} -l {free loopback port} --summary
/// {summary} {extra...}` with stdout discarded.
pub fn spawn_fleet(scenario: &str, fleet: &str, summary: &Path, extra: &[&str]) -> RunningFleet {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let child = Command::new(binary("fleet"))
        .arg("run")
        .arg(repo().join("scenarios").join(scenario))
        .args(["--fleet", fleet, "-l", &endpoint, "--summary"])
        .arg(summary)
        .args(extra)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    RunningFleet {
        child: ChildGuard(child),
        endpoint,
    }
}

/// Starts `scripts/watch_fleet.py` on `endpoint`, as an operator would watch a fleet, and returns
/// once it says it is watching (it has seen every agent's token, so it has a link to every session
/// of the fleet, and has declared its own observer token) — or after `limit`, with `false`. With
/// `lease_ms`, its zenoh session announces that lease instead of zenoh's 10 s: the fleet's
/// sessions drop their links to it that long after it stops answering.
pub fn spawn_watcher(
    endpoint: &str,
    fleet: &str,
    lease_ms: Option<u64>,
    limit: std::time::Duration,
) -> (ChildGuard, bool) {
    use std::io::BufRead;
    let mut cmd = Command::new("python3");
    cmd.arg(repo().join("scripts/watch_fleet.py")).args([
        "-e",
        endpoint,
        "--fleet",
        fleet,
        "--timeout",
        "0",
        "--quiet",
    ]);
    if let Some(ms) = lease_ms {
        let config = tmp(&format!("{fleet}-watcher.json5"));
        let text = format!("{{ transport: {{ link: {{ tx: {{ lease: {ms} }} }} }} }}");
        std::fs::write(&config, text).unwrap();
        cmd.arg("--config").arg(&config);
    }
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    // Reads stderr to its end, so that the watcher never blocks on a full pipe.
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if line.starts_with("watch_fleet: watching") {
                let _ = tx.send(());
            }
        }
    });
    let watching = rx.recv_timeout(limit).is_ok();
    (ChildGuard(child), watching)
}

/// A child process that is killed if the test fails before it ends (a real-time fleet would
/// otherwise run on after the test).
pub struct ChildGuard(pub std::process::Child);

impl ChildGuard {
    /// SIGINT: for `fleet run` and `simulator`, "stop the run, with a summary".
    pub fn interrupt(&self) {
        // SAFETY: kill(2) on a pid we spawned and have not reaped.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGINT);
        }
    }

    /// Waits at most `limit` for the exit status.
    pub fn wait_for(&mut self, limit: std::time::Duration) -> Option<std::process::ExitStatus> {
        let deadline = std::time::Instant::now() + limit;
        while std::time::Instant::now() < deadline {
            if let Some(s) = self.0.try_wait().unwrap() {
                return Some(s);
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        None
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts a real `zenohd` (`$ZENOHD`, else `zenohd` on the PATH) with `args` and waits until it
/// listens on 127.0.0.1:`port`; killed when the guard drops (a failing test must not leave it).
/// Whether some socket on this machine is bound to UDP `port` (`/proc/net/udp{,6}`).
fn udp_port_bound(port: u16) -> bool {
    let hex = format!(":{port:04X} ");
    ["/proc/net/udp", "/proc/net/udp6"].iter().any(|f| {
        std::fs::read_to_string(f).is_ok_and(|t| t.lines().skip(1).any(|l| l.contains(&hex)))
    })
}

pub fn start_zenohd(args: &[&std::ffi::OsStr], port: u16) -> ChildGuard {
    let zenohd = std::env::var("ZENOHD").unwrap_or_else(|_| "zenohd".into());
    let child = Command::new(&zenohd)
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap_or_else(|e| {
            panic!("cannot start {zenohd} ({e}): .ci/run installs it with cargo install zenohd --version 1.10.2 --locked")
        });
    let guard = ChildGuard(child);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    // A TCP or TLS listener accepts a connection; a QUIC one (UDP) shows as a bound UDP port.
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() && !udp_port_bound(port) {
        assert!(
            std::time::Instant::now() < deadline,
            "zenohd did not listen on port {port}"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    guard
}

#[cfg(test)]
mod scratch_tests {
    use super::*;

    /// The sweep removes the directories of runs whose processes cannot exist (beyond any
    /// `pid_max`), and keeps those of a run still going — this one's, and another test binary's
    /// of the same run, whose starter is alive though it has exited — and names that only look
    /// alike.
    #[test]
    fn scratch_of_earlier_runs_is_removed_and_the_rest_kept() {
        let tmp = std::env::temp_dir().join(format!("fleet-sweep-{}", std::process::id()));
        let (prefix, gone, me) = ("probe", 4_000_000_000u32, std::process::id());
        let run = std::os::unix::process::parent_id();
        let dead_run = tmp.join(format!("{prefix}-{gone}-{}", gone + 1));
        let old_name = tmp.join(format!("{prefix}-{gone}"));
        let own = tmp.join(format!("{prefix}-{run}-{me}"));
        let same_run = tmp.join(format!("{prefix}-{run}-{gone}"));
        let alike = tmp.join(format!("{prefix}-{gone}.keep"));
        let other = tmp.join(format!("probes-{gone}"));
        for d in [&dead_run, &old_name, &own, &same_run, &alike, &other] {
            std::fs::create_dir_all(d.join("inner")).unwrap();
        }
        remove_scratch_of_earlier_runs(&tmp, prefix);
        if Path::new("/proc/self").exists() {
            for d in [&dead_run, &old_name] {
                assert!(!d.exists(), "{} not removed", d.display());
            }
        }
        for d in [&own, &same_run, &alike, &other] {
            assert!(d.exists(), "{} removed", d.display());
        }
        std::fs::remove_dir_all(&tmp).unwrap();
    }
}
