//! The fleet on a real Zenoh mesh: embedded, as processes, through a real `zenohd`, watched by an
//! outside Python client, and with a robot whose agent never starts.
//!
//! Every test uses its own fleet name and loopback ports, multicast scouting off.

use common::messages::Summary;
use common::zenoh_args::ZenohArgs;
use common::Scenario;
use fleet::launcher::{free_port, run_embedded, RunOptions};
use fleet::reference::ReferenceLoop;
use fleet_tests::{binary, read_summary, repo, run_ok, start_zenohd, tmp, ChildGuard};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn scenario(name: &str) -> (PathBuf, Scenario) {
    let p = repo().join("scenarios").join(name);
    let s = Scenario::load(&p).unwrap();
    (p, s)
}

fn reference(s: &Scenario) -> (Summary, String) {
    let mut r = ReferenceLoop::new(s);
    let sum = r.run();
    (sum, fleet::trace_csv(&s.ids(), &r.trajectory))
}

fn same_result(a: &Summary, b: &Summary) {
    assert_eq!(
        a.deterministic_part(),
        b.deterministic_part(),
        "summaries differ:\n{}\n{}",
        a.table(),
        b.table()
    );
}

/// Asserts that a run's summary and trace files, as `fleet run --summary --trace` wrote them,
/// are the reference loop's.
fn written_equals_reference(summary: &Path, trace: &Path, ref_sum: &Summary, ref_trace: &str) {
    same_result(&read_summary(summary), ref_sum);
    assert_eq!(
        std::fs::read_to_string(trace).unwrap(),
        ref_trace,
        "trajectories differ"
    );
}

/// Runs `s` embedded as fleet `fleet` (lockstep) and asserts it succeeds with the reference loop's
/// summary and trajectories, bit for bit; returns the run's summary.
async fn embedded_equals_reference(s: &Scenario, fleet: &str) -> Summary {
    embedded_equals_reference_with(s, RunOptions::new(fleet, ZenohArgs::default())).await
}

async fn embedded_equals_reference_with(s: &Scenario, mut opts: RunOptions) -> Summary {
    let (ref_sum, ref_trace) = reference(s);
    opts.keep_trajectory = true;
    let (sum, traj) = run_embedded(s, &opts).await.unwrap();
    assert!(sum.success, "{}", sum.table());
    // Lockstep: every agent acts on every tick, so none is ever known by a stand-in plan.
    assert_eq!(sum.skipped_by_neighbours, 0, "{}", sum.table());
    same_result(&sum, &ref_sum);
    assert_eq!(
        fleet::trace_csv(&s.ids(), &traj),
        ref_trace,
        "trajectories differ"
    );
    sum
}

#[tokio::test(flavor = "multi_thread")]
async fn embedded_run_equals_reference_loop_bit_for_bit() {
    let (_, s) = scenario("intersection4.toml");
    let sum = embedded_equals_reference(&s, "it-embedded").await;
    assert_eq!(sum.barrier_timeouts, 0);
}

/// A fleet whose parked robots step aside for each other (a cyclic shift of four robots 0.3 m
/// apart): whether a neighbour is itself giving way travels in its plan (`giving_way`), and a
/// parked robot does not make room for one that is; lost on the way, the run would differ from
/// the reference (12.0 s; 13.4 s without the rule). The same run, bit for bit.
#[tokio::test(flavor = "multi_thread")]
async fn a_fleet_whose_robots_step_aside_equals_the_reference() {
    let (_, s) = scenario("invented/cycle4.toml");
    let sum = embedded_equals_reference(&s, "it-step-aside").await;
    assert!(sum.detours > 0, "{}", sum.table());
}

/// A wall of idle robots that opens for the robots crossing it (`scenarios/probes-idle`): idle
/// robots make room and come back, which reaches the others through their plans (status,
/// `en_route`) and the fleet's setting, never through anything the reference loop has and the
/// node lacks. The same run, bit for bit, with idle robots that did make room.
#[tokio::test(flavor = "multi_thread")]
async fn a_fleet_whose_idle_robots_make_room_equals_the_reference() {
    let (_, s) = scenario("probes-idle/wall14-s43000.toml");
    let sum = embedded_equals_reference(&s, "it-idle-room").await;
    assert!(sum.success && sum.detours > 0, "{}", sum.table());
}

/// Agents grouped onto shared sessions (3, 3 and 2 robots: one host serving several robots),
/// so that some barrier queries and plans stay inside one session and others cross TCP: the
/// same run, bit for bit.
#[tokio::test(flavor = "multi_thread")]
async fn agents_sharing_sessions_equal_the_reference() {
    let (_, s) = scenario("circle8.toml");
    let mut opts = RunOptions::new("it-shared", ZenohArgs::default());
    opts.agents_per_session = 3;
    assert_eq!(
        opts.session_groups(&s),
        vec![vec![0, 1, 2], vec![3, 4, 5], vec![6, 7]]
    );
    let sum = embedded_equals_reference_with(&s, opts).await;
    assert_eq!((sum.barrier_timeouts, sum.missing_plans), (0, 0));
}

/// In lockstep the last agent of a ring waits for everyone's cycle before it, so its barrier
/// timeout grows with its place in the chain (`common::CHAIN_ALLOWANCE` per agent before it; the
/// simulator's wait for commands likewise). Here the base timeout is 1 ms, far less than the 15
/// hops of a 16-robot ring: with the allowance no agent times out on its predecessor; without it
/// (a flat 1 ms, as a flat 2 s was for 64 agent processes on 2 cores) the agents late in the ring
/// do. (Plans fetched past the barrier keep their own short timeout, so this run is not compared
/// with the reference.)
#[tokio::test(flavor = "multi_thread")]
async fn the_barrier_timeout_grows_with_the_chain_before_an_agent() {
    let text =
        "name = 'ring16'\nmax_time = 2.0\narena = { min = [-2.3, -2.3], max = [2.3, 2.3] }\n\
        [circle]\nn = 16\nradius = 1.4\n";
    let s = Scenario::parse(text, "ring16", "ring16").unwrap();
    let run = |fleet: &str, allowance: Duration| {
        let mut opts = RunOptions::new(fleet, ZenohArgs::default());
        opts.until = common::RunEnd::MaxTime;
        opts.barrier_timeout = Duration::from_millis(1);
        opts.chain_allowance = allowance;
        opts
    };
    let (sum, _) = run_embedded(&s, &run("it-chain", common::CHAIN_ALLOWANCE))
        .await
        .unwrap();
    assert_eq!(sum.barrier_timeouts, 0, "{}", sum.table());
    let (flat, _) = run_embedded(&s, &run("it-chain-flat", Duration::ZERO))
        .await
        .unwrap();
    assert!(flat.barrier_timeouts > 0, "{}", flat.table());
    eprintln!(
        "barrier timeouts: {} with the allowance, {} with a flat 1 ms",
        sum.barrier_timeouts, flat.barrier_timeouts
    );
}

/// Coloured rounds on Zenoh: agents of one round solve at the same time, each waiting only for
/// its neighbours of earlier rounds; the run equals the reference loop's rounds bit for bit. On
/// circle8 the rounds are fewer than the robots (opposite robots are not neighbours), so this is
/// not the sequence under another name.
#[tokio::test(flavor = "multi_thread")]
async fn coloured_rounds_run_equals_the_coloured_reference() {
    let (_, mut s) = scenario("circle8.toml");
    s.controller.schedule = common::Schedule::Coloured;
    let states: Vec<common::StateMsg> = simulator::World::new(&s).states();
    let positions: Vec<(u32, [f64; 2])> = states
        .iter()
        .map(|st| (st.id, [st.pose[0], st.pose[1]]))
        .collect();
    let rounds = agent::neighbours::SolveOrder::new(
        s.controller.schedule,
        s.controller.neighbours,
        &s.ids(),
        &positions,
        s.controller.neighbour_radius,
    )
    .rounds();
    assert!(
        rounds < s.agents.len(),
        "{rounds} rounds for {} robots",
        s.agents.len()
    );
    let sum = embedded_equals_reference(&s, "it-coloured").await;
    assert_eq!((sum.barrier_timeouts, sum.missing_plans), (0, 0));
}

/// Real time whose cycle does not fit in dt (2 ms here; four solves in sequence need more on any
/// machine): the clock stretches instead of stepping a robot on a command made for an earlier
/// tick, so the run computes exactly what the reference computes. Before, a late command landed
/// on the next tick and the robots left their plans (32 real-time robots: 95 pairs closer than
/// d_safe).
#[tokio::test(flavor = "multi_thread")]
async fn a_late_real_time_fleet_stretches_its_clock_and_equals_the_reference() {
    let (_, mut s) = scenario("intersection4.toml");
    s.dt = 0.002;
    s.max_time = 0.4;
    s.check("test").unwrap();
    let (_, ref_trace) = reference(&s);
    let mut opts = RunOptions::new("it-rt-stretch", ZenohArgs::default());
    opts.realtime = true;
    opts.until = common::RunEnd::MaxTime;
    opts.keep_trajectory = true;
    let (sum, traj) = run_embedded(&s, &opts).await.unwrap();
    eprintln!("{}", sum.table());
    assert_eq!(sum.ticks, 200, "{}", sum.table());
    // Measured 94–200 of 200 (a tick less than a tenth of dt late counts as on time).
    assert!(
        sum.stretched_ticks >= 20,
        "a 2 ms clock should have stretched: {}",
        sum.table()
    );
    assert_eq!(
        (sum.late_commands, sum.watchdog_holds),
        (0, 0),
        "{}",
        sum.table()
    );
    assert_eq!(
        fleet::trace_csv(&s.ids(), &traj),
        ref_trace,
        "the late real-time run left the reference"
    );
}

/// `fleet run intersection4 --processes EXTRA..` as fleet `fleet`: the summary and the
/// trajectories of the reference loop, bit for bit.
fn processes_equal_reference(fleet: &str, extra: &[&str]) {
    let (path, s) = scenario("intersection4.toml");
    let (ref_sum, ref_trace) = reference(&s);
    let (summary, trace) = (tmp(&format!("{fleet}.json")), tmp(&format!("{fleet}.csv")));
    run_ok(
        Command::new(binary("fleet"))
            .arg("run")
            .arg(&path)
            .args(["--processes", "--fleet", fleet])
            .args(extra)
            .arg("--summary")
            .arg(&summary)
            .arg("--trace")
            .arg(&trace),
    );
    written_equals_reference(&summary, &trace, &ref_sum, &ref_trace);
}

#[test]
fn processes_run_equals_reference_loop() {
    processes_equal_reference("it-processes", &[]);
}

/// Two `agent` processes serving two robots each (`agent --id 0,1`, `agent --id 2,3`): the
/// same run as one process per robot.
#[test]
fn agent_processes_serving_several_robots_equal_the_reference() {
    processes_equal_reference("it-processes2", &["--agents-per-session", "2"]);
}

/// Every process in client mode, through a real zenohd started here.
#[test]
fn run_through_zenohd_router_equals_reference() {
    let (path, s) = scenario("intersection4.toml");
    let (ref_sum, _) = reference(&s);
    let port = free_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let _router = start_zenohd(
        &[
            "-l".as_ref(),
            endpoint.as_ref(),
            "--no-multicast-scouting".as_ref(),
        ],
        port,
    );
    let summary = tmp("router.json");
    run_ok(
        Command::new(binary("fleet"))
            .arg("run")
            .arg(&path)
            .args([
                "--processes",
                "--fleet",
                "it-router",
                "-m",
                "client",
                "-e",
                &endpoint,
                "--no-multicast-scouting",
                "--summary",
            ])
            .arg(&summary),
    );
    let sum: Summary = read_summary(&summary);
    same_result(&sum, &ref_sum);
}

/// Lockstep, embedded, 32 robots on a circle: an operator's watcher (`scripts/watch_fleet.py`)
/// is paused (SIGSTOP, as Ctrl-Z does) at the start and stays paused. The run still equals the
/// reference loop, bit for bit. With zenoh's TCP link as released (SO_LINGER 10 s) the sessions'
/// closes of their links to the paused process, once its lease ran out, blocked zenoh's RX
/// threads: the simulator stopped hearing commands and held the robots (33,161 late commands),
/// 0 of 32 arrived in the 120 s and the run failed.
#[test]
fn a_paused_observer_leaves_a_lockstep_fleet_equal_to_the_reference() {
    let path = fleet_tests::circle32_scenario("paused-observer-circle32.toml");
    let s = Scenario::load(&path).unwrap();
    let (ref_sum, ref_trace) = reference(&s);
    let fleet = "it-paused-observer";
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let (summary, trace) = (tmp(&format!("{fleet}.json")), tmp(&format!("{fleet}.csv")));
    let mut run = ChildGuard(
        Command::new(binary("fleet"))
            .arg("run")
            .arg(&path)
            .args(["--fleet", fleet, "-l", &endpoint, "--wait-observers", "1"])
            .arg("--summary")
            .arg(&summary)
            .arg("--trace")
            .arg(&trace)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // The simulator starts once the watcher's token is up; the watcher is paused just after (its
    // token has reached the simulator). It announces a lease of 5 s, not zenoh's 10 s, so that its
    // links are dropped well within the run (~15 s here), after its socket buffers have filled:
    // the released link's closes then block.
    let (watcher, watching) =
        fleet_tests::spawn_watcher(&endpoint, fleet, Some(5000), Duration::from_secs(30));
    assert!(watching, "the watcher never said it was watching");
    std::thread::sleep(Duration::from_millis(500));
    let paused_at = Instant::now();
    let pid = watcher.0.id() as libc::pid_t;
    // SAFETY: kill(2) on a process this test started and has not reaped.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let status = run.wait_for(Duration::from_secs(180));
    // SAFETY: as above; the guard then kills it.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    assert_eq!(status.and_then(|s| s.code()), Some(0), "the run failed");
    // The links were dropped while the fleet ran: it ran on for well over the lease.
    assert!(
        paused_at.elapsed() > Duration::from_secs(7),
        "the run ended before the lease"
    );
    written_equals_reference(&summary, &trace, &ref_sum, &ref_trace);
}

/// An outside Python client (eclipse-zenoh, no project code) sees every robot's state for every
/// tick and every plan, as JSON, and its own minimum distance equals the summary's.
#[test]
fn python_subscriber_sees_states_plans_and_min_distance() {
    let (path, s) = scenario("intersection4.toml");
    let port = free_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let (summary, watch) = (tmp("py.json"), tmp("watch.json"));
    let fleet = Command::new(binary("fleet"))
        .arg("run")
        .arg(&path)
        .args([
            "--fleet",
            "it-python",
            "-l",
            &endpoint,
            "--wait-observers",
            "1",
            "--summary",
        ])
        .arg(&summary)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut fleet = ChildGuard(fleet);
    let py = Command::new("python3")
        .arg(repo().join("scripts/watch_fleet.py"))
        .args([
            "-e",
            &endpoint,
            "--fleet",
            "it-python",
            "--timeout",
            "120",
            "--quiet",
            "--json-out",
        ])
        .arg(&watch)
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "watch_fleet.py failed: {}",
        String::from_utf8_lossy(&py.stderr)
    );
    let status = fleet.0.wait().unwrap();
    assert_eq!(status.code(), Some(0));
    let sum: Summary = read_summary(&summary);
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&watch).unwrap()).unwrap();
    for id in s.ids() {
        assert_eq!(
            w["ticks_per_robot"][id.to_string()].as_u64(),
            Some(sum.ticks + 1),
            "robot {id}: states of ticks 0..={}",
            sum.ticks
        );
        assert_eq!(
            w["plans_per_robot"][id.to_string()].as_u64(),
            Some(sum.ticks),
            "robot {id}: one plan per cycle"
        );
    }
    let mine = w["min_distance"].as_f64().unwrap();
    assert!(
        (mine - sum.min_distance).abs() < 1e-12,
        "python {mine} vs summary {}",
        sum.min_distance
    );
    assert_eq!(w["malformed"].as_u64(), Some(0));
}

/// One robot's agent never starts: the others do not wait for it, avoid its robot, and arrive.
#[tokio::test(flavor = "multi_thread")]
async fn missing_agent_does_not_stop_the_others() {
    let text = "name = 'missing'\nmax_time = 40\narena = { min = [-2, -2], max = [2, 2] }\n\
        [[agents]]\nid = 0\nstart = [-1.5, -1.0, 0]\ngoal = [1.5, -1.0]\n\
        [[agents]]\nid = 1\nstart = [0, 0.3, 0]\ngoal = [1.5, 1.5]\n\
        [[agents]]\nid = 2\nstart = [1.5, 1.0, 3.14159]\ngoal = [-1.5, 1.0]\n";
    let s = Scenario::parse(text, "missing", "missing").unwrap();
    let mut opts = RunOptions::new("it-missing", ZenohArgs::default());
    opts.skip_agents = vec![1];
    opts.startup_timeout = Duration::from_secs(2);
    let started = Instant::now();
    let (sum, _) = run_embedded(&s, &opts).await.unwrap();
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "took {:?}",
        started.elapsed()
    );
    let arrived: Vec<u32> = sum
        .per_agent
        .iter()
        .filter(|a| a.arrived)
        .map(|a| a.id)
        .collect();
    assert_eq!(arrived, vec![0, 2], "{}", sum.table());
    assert_eq!(sum.collisions, 0);
    assert!(!sum.success, "robot 1 never moved: the run cannot succeed");
}

/// A predecessor that holds a liveliness token but never answers (no queryable, no commands):
/// its successor times out on the barrier and solves anyway; the simulator stops waiting for the
/// silent agent after a few ticks; everyone else arrives.
#[tokio::test(flavor = "multi_thread")]
async fn silent_predecessor_times_out_without_blocking() {
    let text = "name = 'silent'\nmax_time = 40\narena = { min = [-2, -2], max = [2, 2] }\n\
        [[agents]]\nid = 0\nstart = [-1.5, -1.0, 0]\ngoal = [1.5, -1.0]\n\
        [[agents]]\nid = 1\nstart = [0, 0.3, 0]\ngoal = [1.5, 1.5]\n\
        [[agents]]\nid = 2\nstart = [1.5, 1.0, 3.14159]\ngoal = [-1.5, 1.0]\n";
    let s = Scenario::parse(text, "silent", "silent").unwrap();
    let port = free_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut opts = RunOptions::new(
        "it-silent",
        ZenohArgs::loopback(vec![endpoint.clone()], vec![]),
    );
    opts.skip_agents = vec![1];
    opts.startup_timeout = Duration::from_secs(10);
    opts.cmd_timeout = Duration::from_millis(300);
    // The impostor: a token for agent 1, nothing else. It connects once the simulator listens.
    let impostor = tokio::spawn(async move {
        let z = common::zenoh_args::open(&ZenohArgs::loopback(vec![], vec![endpoint]))
            .await
            .unwrap();
        let _t = z
            .liveliness()
            .declare_token("dmpc/it-silent/alive/agent/1")
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_secs(120)).await;
    });
    let (sum, _) = run_embedded(&s, &opts).await.unwrap();
    impostor.abort();
    let arrived: Vec<u32> = sum
        .per_agent
        .iter()
        .filter(|a| a.arrived)
        .map(|a| a.id)
        .collect();
    assert_eq!(arrived, vec![0, 2], "{}", sum.table());
    assert!(
        sum.barrier_timeouts > 0,
        "agent 2 should have timed out on agent 1: {}",
        sum.table()
    );
    assert_eq!(sum.collisions, 0);
}

/// Every binary parses its own flags (clap checks its definitions when it first parses).
#[test]
fn every_binary_answers_help() {
    for b in ["fleet", "agent", "simulator", "viewer"] {
        let out = Command::new(binary(b)).arg("--help").output().unwrap();
        assert!(
            out.status.success(),
            "{b} --help: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout);
        if b != "fleet" {
            for flag in [
                "--fleet",
                "--mode",
                "--connect",
                "--listen",
                "--config",
                "--no-multicast-scouting",
            ] {
                assert!(text.contains(flag), "{b} lacks {flag}");
            }
        }
    }
    let out = Command::new(binary("agent")).output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(2),
        "agent without --id is bad input"
    );
    // Durations a `Duration` could not hold (or NaN) are refused by name, never a panic.
    let scenario = repo().join("scenarios/intersection4.toml");
    let refused: [(&str, Vec<&str>); 7] = [
        (
            "agent",
            vec!["--id", "0", "--chain-allowance-ms", "99999999999"],
        ),
        ("agent", vec!["--id", "0,x"]),
        ("simulator", vec!["--startup-timeout-s", "nan"]),
        (
            "simulator",
            vec!["--cmd-timeout-ms", "18446744073709551615"],
        ),
        ("simulator", vec!["--chain-allowance-ms", "99999999999"]),
        (
            "simulator",
            vec!["--realtime", "--max-stretch-ms", "99999999999"],
        ),
        ("simulator", vec!["--realtime", "--min-stretch-ms", "1.5"]),
    ];
    for (b, args) in refused {
        let mut c = Command::new(binary(b));
        if b == "simulator" {
            c.arg("--scenario").arg(&scenario);
        }
        let out = c.args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{b} {args:?}: {err}");
        assert!(err.contains("invalid value"), "{b} {args:?}: {err}");
    }
}

/// Options of an embedded fleet that listens on a fresh loopback port, and that endpoint.
fn listening_fleet(fleet: &str) -> (RunOptions, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let opts = RunOptions::new(fleet, ZenohArgs::loopback(vec![endpoint.clone()], vec![]));
    (opts, endpoint)
}

/// An outside client's session on `endpoint`, retried until the fleet listens there.
async fn stranger_session(endpoint: &str) -> zenoh::Session {
    loop {
        let args = ZenohArgs::loopback(vec![], vec![endpoint.to_string()]);
        match common::zenoh_args::open(&args).await {
            Ok(z) => return z,
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// A stranger on the mesh puts plans that no agent may use — cycle 2⁶⁴ − 1 (which once made every
/// agent panic on `cycle + 1`), poses of the wrong length — every 20 ms on robot 1's plan key.
/// The run neither crashes nor changes: it equals the reference loop.
#[tokio::test(flavor = "multi_thread")]
async fn hostile_plans_change_nothing() {
    let (_, s) = scenario("intersection4.toml");
    let (ref_sum, _) = reference(&s);
    let (opts, endpoint) = listening_fleet("it-hostile");
    let stranger = tokio::spawn(async move {
        let z = stranger_session(&endpoint).await;
        let pose = "[0.0,0.0,0.0]";
        let poses21 = vec![pose; 21].join(",");
        let inputs20 = vec!["[0.0,0.0]"; 20].join(",");
        let huge_cycle = format!(
            r#"{{"id":1,"cycle":18446744073709551615,"tick":0,"dt":0.1,"poses":[{poses21}],"inputs":[{inputs20}],"active":[],"solve_us":0,"status":"solved"}}"#
        );
        let short = r#"{"id":1,"cycle":3,"tick":3,"dt":0.1,"poses":[[0,0,0]],"inputs":[],"active":[],"solve_us":0,"status":"solved"}"#;
        loop {
            for payload in [huge_cycle.as_str(), short] {
                let _ = z.put("dmpc/it-hostile/agent/1/plan", payload).await;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    let (sum, _) = run_embedded(&s, &opts).await.unwrap();
    stranger.abort();
    assert!(sum.success, "{}", sum.table());
    same_result(&sum, &ref_sum);
}

/// A stranger on the mesh forges the fleet's clock once the run is under way: ticks far ahead
/// (2⁶⁴ − 1, which would have made every real tick look stale and stopped every agent), the
/// same with `done` (which would have ended them), a `done` of tick 0, states with an infinite
/// pose or a robot not in the scenario, and junk — every 20 ms on `sim/tick`. The agents refuse
/// them all (counted in the summary) and the run equals the reference loop.
#[tokio::test(flavor = "multi_thread")]
async fn forged_ticks_change_nothing() {
    let (_, s) = scenario("intersection4.toml");
    let (ref_sum, _) = reference(&s);
    let (mut opts, endpoint) = listening_fleet("it-forged-ticks");
    // The first tick waits for the stranger (its observer token, declared once it listens to
    // the ticks): a run of 0.4 s could otherwise end before the stranger is connected.
    opts.wait_observers = 1;
    let stranger = tokio::spawn(async move {
        let z = stranger_session(&endpoint).await;
        let key = "dmpc/it-forged-ticks/sim/tick";
        // Start once the real clock runs (a forged *first* tick is the resynchronisation's case,
        // tested in `agent::node::ticks`; it costs a few ticks, so the run would differ).
        let ticks = z.declare_subscriber(key).await.unwrap();
        let _token = z
            .liveliness()
            .declare_token("dmpc/it-forged-ticks/alive/observer/stranger")
            .await
            .unwrap();
        let _ = ticks.recv_async().await;
        // Undeclared at once: a subscriber that stops draining its queue backs up the
        // simulator's `Block` publisher (docs/design.md, "Delivery") — a different attack.
        drop(ticks);
        let state = |id: u32, x: &str| {
            format!(r#"{{"id":{id},"tick":5,"t":0.5,"pose":[{x},0,0],"vel":[0,0]}}"#)
        };
        let forged = [
            format!(
                r#"{{"tick":18446744073709551615,"t":0,"states":[{}]}}"#,
                state(0, "0")
            ),
            r#"{"tick":18446744073709551615,"t":0,"states":[],"done":true}"#.to_string(),
            r#"{"tick":0,"t":0,"states":[],"done":true}"#.to_string(),
            format!(
                r#"{{"tick":100000,"t":1e4,"states":[{}]}}"#,
                state(0, "1e999")
            ),
            format!(r#"{{"tick":3,"t":0.3,"states":[{}]}}"#, state(77, "0")),
            "not json".to_string(),
            "{}".to_string(),
        ];
        loop {
            for payload in &forged {
                let _ = z.put(key, payload.as_str()).await;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    let (sum, _) = run_embedded(&s, &opts).await.unwrap();
    stranger.abort();
    assert!(sum.success, "{}", sum.table());
    same_result(&sum, &ref_sum);
    assert!(sum.rejected_by_agents > 0, "{}", sum.table());
}
