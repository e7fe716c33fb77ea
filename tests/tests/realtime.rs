//! Real time, driven by operators: `fleet run scenarios/yard4.toml --realtime` (four parked
//! robots, no goals) idles until Python (`scripts/send_goal.py`) sends two goals and a
//! three-waypoint route; bad input mid-route is answered with reasons and changes nothing; the
//! robots' published states show every goal reached, in order (and the goal heading faced), with
//! no pair closer than d_safe; SIGINT ends the run with a summary.

use common::keys::Keys;
use common::messages::{Ended, EventMsg, StateMsg};
use common::zenoh_args::{open, ZenohArgs};
use fleet_tests::{
    assert_bad_goals_rejected, read_rrd, read_summary, rrd_event_texts, send_goal, spawn_fleet,
    tmp, RunningFleet,
};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Positions by tick, as the simulator published them on `agent/{id}/state`.
type Seen = Arc<Mutex<BTreeMap<u64, BTreeMap<u32, StateMsg>>>>;

const D_SAFE: f64 = 0.2;
/// Final goals count within goal_tolerance; intermediate waypoints are passed within 0.1 m.
const TOL: f64 = 0.05;
const PASS: f64 = 0.1;

fn dist(a: &[f64], b: &[f64]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The first tick at or after `from` at which robot `id` is within `tol` of `p`.
fn reached(seen: &Seen, id: u32, p: [f64; 2], tol: f64, from: u64) -> Option<u64> {
    let seen = seen.lock().unwrap();
    seen.range(from..)
        .find(|(_, s)| s.get(&id).is_some_and(|st| dist(&st.pose, &p) <= tol))
        .map(|(k, _)| *k)
}

/// Robot `id`'s newest published state: its tick and pose.
fn latest_state(seen: &Seen, id: u32) -> Option<(u64, common::Pose)> {
    let seen = seen.lock().unwrap();
    seen.iter()
        .rev()
        .find_map(|(k, s)| s.get(&id).map(|st| (*k, st.pose)))
}

/// Asserts that robot `id`, whose controller died when it was at `pose` at tick `killed_at`, is
/// held: the clock ran on (15 ticks or more since) and the robot moved at most the tick in flight
/// and the states still on their way, at v_max (3 × 0.022 m; measured 0.022 m). Driving on its
/// last command it would move 0.44 m in 2 s.
fn assert_held(seen: &Seen, id: u32, (killed_at, pose): (u64, common::Pose)) {
    let (k_later, pose_later) = latest_state(seen, id).unwrap();
    assert!(
        k_later >= killed_at + 15,
        "the clock stopped: {killed_at} -> {k_later}"
    );
    let drift = dist(&pose, &pose_later);
    eprintln!("robot {id}: killed at tick {killed_at} {pose:?}; tick {k_later} {pose_later:?}: drift {drift:.3} m");
    assert!(
        drift <= 3.0 * 0.022 + 1e-9,
        "robot {id} drove {drift:.3} m after its controller died"
    );
}

/// Waits until robot `id` has been seen at tick 10 or later (1 s of driving), at most 40 s.
async fn wait_until_under_way(seen: &Seen, id: u32) {
    let deadline = Instant::now() + Duration::from_secs(40);
    while latest_state(seen, id).is_none_or(|(k, _)| k < 10) {
        assert!(Instant::now() < deadline, "robot {id} never moved");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Every robot's published state, by tick, for as long as the subscriber lives.
async fn record_states(
    session: &zenoh::Session,
    keys: &Keys,
) -> (zenoh::pubsub::Subscriber<()>, Seen) {
    let seen: Seen = Arc::default();
    let sink = seen.clone();
    let sub = session
        .declare_subscriber(keys.states())
        .callback(move |s| {
            if let Ok(st) = serde_json::from_slice::<StateMsg>(&s.payload().to_bytes()) {
                sink.lock()
                    .unwrap()
                    .entry(st.tick)
                    .or_default()
                    .insert(st.id, st);
            }
        })
        .await
        .unwrap();
    (sub, seen)
}

/// Every agent's event, in arrival order, for as long as the subscriber lives.
async fn record_events(
    session: &zenoh::Session,
    keys: &Keys,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<EventMsg>>>) {
    let events: Arc<Mutex<Vec<EventMsg>>> = Arc::default();
    let sink = events.clone();
    let sub = session
        .declare_subscriber(keys.events())
        .callback(move |s| {
            if let Ok(e) = serde_json::from_slice::<EventMsg>(&s.payload().to_bytes()) {
                sink.lock().unwrap().push(e);
            }
        })
        .await
        .unwrap();
    (sub, events)
}

/// Waits (at most 30 s) until states of `n` ticks have been seen.
async fn wait_for_ticks(seen: &Seen, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while seen.lock().unwrap().len() < n {
        assert!(
            Instant::now() < deadline,
            "no states from the real-time fleet"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits (off the async runtime) at most `limit` for a child to exit.
async fn exit_of(
    mut child: fleet_tests::ChildGuard,
    limit: Duration,
) -> Option<std::process::ExitStatus> {
    tokio::task::spawn_blocking(move || child.wait_for(limit))
        .await
        .unwrap()
}

/// A Zenoh session to the fleet's listener, retried while the listener is not up yet.
async fn connect(endpoint: &str) -> zenoh::Session {
    loop {
        match open(&ZenohArgs::loopback(vec![], vec![endpoint.to_string()])).await {
            Ok(s) => return s,
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

async fn send(endpoint: &str, fleet: &str, args: &[&str]) -> serde_json::Value {
    let (e, f) = (endpoint.to_string(), fleet.to_string());
    let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let out = tokio::task::spawn_blocking(move || {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        send_goal(&e, &f, &a)
    })
    .await
    .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(out.status.code(), Some(0), "{text}");
    serde_json::from_str(text.trim()).unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn realtime_fleet_follows_goals_and_routes_from_python() {
    let fleet = "it-realtime";
    let (summary, rrd) = (tmp("realtime.json"), tmp("realtime.rrd"));
    let rrd_arg = rrd.to_string_lossy().into_owned();
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet(
        "yard4.toml",
        fleet,
        &summary,
        &["--realtime", "--record", &rrd_arg],
    );

    // Our own view of the fleet: every published state and event.
    let keys = Keys::new(fleet);
    let session = connect(&endpoint).await;
    let (_states, seen) = record_states(&session, &keys).await;
    let (_events, events) = record_events(&session, &keys).await;

    // Without goals the fleet idles: the clock runs, nobody moves.
    wait_for_ticks(&seen, 20).await;
    let start_tick = {
        let s = seen.lock().unwrap();
        let (&k, last) = s.iter().next_back().unwrap();
        assert_eq!(last.len(), 4);
        assert!(
            last.values().all(|st| st.vel == [0.0, 0.0]),
            "an idle robot moved: {last:?}"
        );
        k
    };

    // Robots 0 and 2 swap corners (head-on through the middle), robot 1 drives a three-waypoint
    // route across their paths, robot 3 stays parked.
    let route = [[0.3, -0.2], [-0.6, -0.2], [-0.4, 0.9]];
    let r = send(&endpoint, fleet, &["--id", "0", "--x", "1", "--y", "1"]).await;
    assert_eq!(r["ok"], true, "{r}");
    let r = send(
        &endpoint,
        fleet,
        &["--id", "2", "--x", "-1", "--y", "-1", "--theta", "0"],
    )
    .await;
    assert_eq!(r["ok"], true, "{r}");
    let r = send(
        &endpoint,
        fleet,
        &[
            "--id",
            "1",
            "--waypoints",
            &serde_json::to_string(&route).unwrap(),
        ],
    )
    .await;
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["goal"]["route"]["waypoints"], serde_json::json!(route));

    // Bad input to robot 1 while it drives: every get answered with its reason, a bad put
    // becomes an event, and the route goes on.
    let (e, f) = (endpoint.clone(), fleet.to_string());
    tokio::task::spawn_blocking(move || {
        assert_bad_goals_rejected(&e, &f, 1);
        let out = send_goal(
            &e,
            &f,
            &["--id", "1", "--raw", "{\"x\": 1e999, \"y\": 0}", "--put"],
        );
        assert!(out.status.success());
    })
    .await
    .unwrap();

    // Everyone gets there: robot 1 through its waypoints in order.
    let deadline = Instant::now() + Duration::from_secs(120);
    let arrivals = loop {
        let a0 = reached(&seen, 0, [1.0, 1.0], TOL, start_tick);
        let a2 = reached(&seen, 2, [-1.0, -1.0], TOL, start_tick);
        let mut from = start_tick;
        let mut a1 = Vec::new();
        for (k, w) in route.into_iter().enumerate() {
            let tol = if k + 1 == route.len() { TOL } else { PASS };
            match reached(&seen, 1, w, tol, from) {
                Some(k) => {
                    a1.push(k);
                    from = k;
                }
                None => break,
            }
        }
        // Robot 2 was asked to face theta = 0 at its goal (it arrives facing about -3pi/4).
        let heading2 = seen
            .lock()
            .unwrap()
            .values()
            .next_back()
            .and_then(|m| m.get(&2))
            .map(|st| st.pose[2]);
        let faced = heading2.is_some_and(|h| common::model::wrap_angle(h).abs() < 0.05);
        if let (Some(a0), Some(a2), 3, true) = (a0, a2, a1.len(), faced) {
            break (a0, a1, a2);
        }
        assert!(
            Instant::now() < deadline,
            "not all goals reached in 120 s: 0 {a0:?}, 1 {a1:?}, 2 {a2:?} facing {heading2:?}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };

    // Collision-free, from the published states alone.
    let (min_d, parked_moved) = {
        let s = seen.lock().unwrap();
        let mut min_d = f64::INFINITY;
        for states in s.values().filter(|m| m.len() == 4) {
            let v: Vec<&StateMsg> = states.values().collect();
            for i in 0..v.len() {
                for j in i + 1..v.len() {
                    min_d = min_d.min(dist(&v[i].pose, &v[j].pose));
                }
            }
        }
        let moved = s
            .values()
            .filter_map(|m| m.get(&3))
            .map(|st| dist(&st.pose, &[-1.0, 1.0]))
            .fold(0.0, f64::max);
        (min_d, moved)
    };
    assert!(min_d >= D_SAFE, "robots came {min_d:.3} m close");
    assert!(
        parked_moved < 1e-9,
        "the parked robot moved {parked_moved} m"
    );

    // The run ends on SIGINT, with a summary that agrees.
    run.interrupt();
    let status = run
        .wait_for(Duration::from_secs(20))
        .expect("fleet did not stop on SIGINT");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    assert_eq!(sum.ended, Ended::Stopped);
    assert!(sum.success && sum.collisions == 0, "{}", sum.table());
    assert!(sum.min_distance >= D_SAFE);
    let goals: Vec<u32> = sum.per_agent.iter().map(|a| a.goals_reached).collect();
    assert_eq!(goals, [1, 1, 1, 0], "{}", sum.table());

    // Events: three waypoints and a finished route for robot 1, the bad put rejected.
    let ev = events.lock().unwrap();
    let of = |id: u32, kind: &str| {
        ev.iter()
            .filter(|e| e.id == id && e.kind.as_str() == kind)
            .count()
    };
    assert_eq!(of(1, "goal_reached"), 3, "{arrivals:?} {ev:?}");
    assert_eq!(of(1, "route_finished"), 1);
    assert!(of(1, "goal_rejected") >= 7, "{ev:?}");
    assert_eq!((of(0, "route_finished"), of(2, "route_finished")), (1, 1));
    assert_eq!(of(3, "goal_accepted"), 0);

    // The recording, read back by rerun-sdk, holds it all up to the stop: the events, the goals
    // as operators changed them, the last tick and the summary.
    let r = read_rrd(&rrd);
    let texts = rrd_event_texts(&r);
    for wanted in [
        "r1 goal_accepted",
        "r1 goal_rejected",
        "r1 route_finished",
        "r2 route_finished",
    ] {
        assert!(
            texts.iter().any(|t| t.starts_with(wanted)),
            "{wanted}: {texts:?}"
        );
    }
    assert_eq!(texts.len(), ev.len(), "every event recorded once");
    let goals = r["goals"].as_object().unwrap();
    let latest = goals
        .iter()
        .max_by_key(|(k, _)| k.parse::<u64>().unwrap())
        .map(|(_, v)| v.as_array().unwrap().len());
    assert_eq!(latest, Some(1 + route.len() + 1), "{goals:?}");
    let last = r["ticks"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .as_u64()
        .unwrap();
    assert_eq!(last, sum.ticks, "the final tick is in the recording");
    assert!(r["summary"].as_str().unwrap().contains("ended stopped"));
}

/// No process is left with this fleet name on its command line (Linux /proc).
fn processes_of(fleet: &str) -> Vec<String> {
    let mut left = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(&format!("--fleet {fleet} ")) {
                left.push(cmd);
            }
        }
    }
    left
}

/// `--processes`: SIGINT to `fleet` stops the simulator first (its children have their own
/// process group), then every agent ends as after a normal run: exit 0, a summary, nothing left.
#[test]
fn processes_fleet_stops_cleanly_on_sigint() {
    let fleet = "it-rt-processes";
    let summary = tmp("rt-processes.json");
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet(
        "yard4.toml",
        fleet,
        &summary,
        &["--realtime", "--processes"],
    );
    // Up when agent 3 answers a goal.
    let deadline = Instant::now() + Duration::from_secs(30);
    while send_goal(
        &endpoint,
        fleet,
        &["--id", "3", "--x", "-0.5", "--y", "0.5"],
    )
    .status
    .code()
        != Some(0)
    {
        assert!(Instant::now() < deadline, "agent 3 never answered");
        std::thread::sleep(Duration::from_millis(200));
    }
    // Ticking: states of a few ticks seen from outside. A fixed second after agent 3 answered
    // was not always enough: under CI's load the run was once stopped at tick 0 and the
    // summary's `ticks > 0` failed (most likely the other agents were not up yet; not caught in
    // the act).
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let session = connect(&endpoint).await;
        let (_states, seen) = record_states(&session, &Keys::new(fleet)).await;
        wait_for_ticks(&seen, 5).await;
    });
    run.interrupt();
    let status = run
        .wait_for(Duration::from_secs(20))
        .expect("fleet --processes did not stop on SIGINT");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    assert_eq!(sum.ended, Ended::Stopped);
    assert!(sum.ticks > 0 && sum.collisions == 0, "{}", sum.table());
    let deadline = Instant::now() + Duration::from_secs(5);
    while !processes_of(fleet).is_empty() {
        assert!(
            Instant::now() < deadline,
            "left running: {:?}",
            processes_of(fleet)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A get on `sim/stop` ends a lockstep run that would otherwise never end (`--until stopped`).
#[tokio::test(flavor = "multi_thread")]
async fn sim_stop_ends_a_run_with_a_summary() {
    let fleet = "it-sim-stop";
    let summary = tmp("sim-stop.json");
    let RunningFleet {
        child: run,
        endpoint,
    } = spawn_fleet("yard4.toml", fleet, &summary, &["--until", "stopped"]);
    let keys = Keys::new(fleet);
    let session = connect(&endpoint).await;
    // Wait until the world runs (past max_time = 600 s would end an `arrived` run).
    let ticks = session.declare_subscriber(keys.sim_tick()).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let s = tokio::time::timeout(Duration::from_secs(30), ticks.recv_async())
            .await
            .expect("no ticks")
            .unwrap();
        let t: common::messages::TickMsg = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
        if t.tick >= 50 {
            break;
        }
        assert!(Instant::now() < deadline);
    }
    let replies = session.get(keys.sim_stop()).await.unwrap();
    let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
        .await
        .expect("sim/stop unanswered")
        .unwrap();
    let body: serde_json::Value =
        serde_json::from_slice(&reply.result().unwrap().payload().to_bytes()).unwrap();
    assert_eq!(body["ok"], true);
    let stopped_at = body["tick"].as_u64().unwrap();
    let status = exit_of(run, Duration::from_secs(20))
        .await
        .expect("the run did not end after sim/stop");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    assert_eq!(sum.ended, Ended::Stopped);
    assert!(
        sum.ticks >= stopped_at && sum.ticks <= stopped_at + 2,
        "stopped at {stopped_at}, ended at {}",
        sum.ticks
    );
}

/// An operator's client gone wrong: thousands of goals a second to every robot of a real-time
/// fleet, junk among them. Each goal is a whole route, so a cycle applies the latest one and puts
/// one event however many came, and rejections are events at a bounded rate: the control loop
/// keeps its clock. Before (every goal queued, up to 64 a robot, and an event put inside the
/// cycle; past 64, every refused goal an event of its own), from Python at ~1300 goals a second:
/// the clock stretched by 18–22 s, 124–164 barrier timeouts, 293–319 late commands, and a `get`
/// right after the flood went unanswered for 5 s.
#[tokio::test(flavor = "multi_thread")]
async fn a_flood_of_goals_costs_the_control_loop_nothing() {
    let fleet = "it-goal-flood";
    let summary = tmp("goal-flood.json");
    let RunningFleet {
        child: run,
        endpoint,
    } = spawn_fleet("yard4.toml", fleet, &summary, &["--realtime"]);
    let keys = Keys::new(fleet);
    let session = connect(&endpoint).await;
    let (_states, seen) = record_states(&session, &keys).await;
    let (_events, events) = record_events(&session, &keys).await;
    wait_for_ticks(&seen, 20).await;

    // 4 s of goals: four valid ones to every robot each millisecond or so (thousands a second,
    // over the 64 a robot could queue before), and a malformed one to robot 1 every tenth round
    // (goals inside ±1.2 m, so every robot can reach every one).
    let mut publishers = Vec::new();
    for id in 0..4 {
        publishers.push(session.declare_publisher(keys.goal(id)).await.unwrap());
    }
    let flood = Duration::from_secs(4);
    let (started, mut sent, mut junk) = (Instant::now(), 0u64, 0u64);
    let mut round = 0u64;
    while started.elapsed() < flood {
        for (id, p) in publishers.iter().enumerate() {
            for burst in 0..4 {
                let r = (4 * round + burst) as f64;
                let a = (r * 0.37 + id as f64 * 1.7).sin();
                let b = (r * 0.23 + id as f64 * 0.9).cos();
                let goal = serde_json::json!({"x": 1.2 * a, "y": 1.2 * b});
                p.put(goal.to_string()).await.unwrap();
                sent += 1;
            }
        }
        if round.is_multiple_of(10) {
            publishers[1].put("{\"x\": ").await.unwrap();
            junk += 1;
        }
        round += 1;
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let flood_s = started.elapsed().as_secs_f64();

    // Right after it, each robot's final goal by `get`: answered at once.
    let finals = [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]];
    let sent_finals_at = Instant::now();
    for (id, g) in finals.iter().enumerate() {
        let replies = session
            .get(keys.goal(id as u32))
            .payload(serde_json::json!({"x": g[0], "y": g[1]}).to_string())
            .timeout(Duration::from_secs(5))
            .await
            .unwrap();
        let reply = replies.recv_async().await.expect("no reply to the goal");
        assert!(reply.result().is_ok(), "robot {id}'s final goal refused");
    }
    let answered_in = sent_finals_at.elapsed();
    let first_tick_after = seen.lock().unwrap().keys().next_back().copied().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while (0..4u32)
        .any(|id| reached(&seen, id, finals[id as usize], TOL, first_tick_after).is_none())
    {
        assert!(
            Instant::now() < deadline,
            "not every robot reached its final goal after the flood"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    run.interrupt();
    let status = exit_of(run, Duration::from_secs(20))
        .await
        .expect("no exit");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    let ev = events.lock().unwrap().clone();
    let of = |id: u32, kind: &str| {
        ev.iter()
            .filter(|e| e.id == id && e.kind.to_string() == kind)
            .collect::<Vec<_>>()
    };
    let accepted: usize = (0..4).map(|id| of(id, "goal_accepted").len()).sum();
    let superseded: u64 = (0..4)
        .flat_map(|id| of(id, "goal_accepted"))
        .filter_map(|e| e.detail["superseded"].as_u64())
        .sum();
    let rejected = of(1, "goal_rejected");
    eprintln!(
        "flood: {sent} goals and {junk} junk in {flood_s:.1} s; {accepted} goal_accepted events \
         ({superseded} goals superseded), {} goal_rejected; finals answered in {answered_in:?}; \
         barrier timeouts {}, late commands {}, stretch {:.2} s, rejected by agents {}, min {:.3} m",
        rejected.len(),
        sum.barrier_timeouts,
        sum.late_commands,
        sum.stretch_s,
        sum.rejected_by_agents,
        sum.min_distance
    );
    // The control loop kept its clock and nothing was late.
    assert_eq!(sum.barrier_timeouts, 0, "{}", sum.table());
    assert_eq!(sum.late_commands, 0, "{}", sum.table());
    assert!(sum.stretch_s < 2.0, "{}", sum.table());
    assert!(answered_in < Duration::from_secs(2), "{answered_in:?}");
    assert!(sum.min_distance >= D_SAFE, "{}", sum.table());
    // One applied goal per robot and cycle at most; the rest were superseded, and said so.
    assert!(
        accepted as u64 <= 4 * (sum.ticks + 1),
        "{accepted} accepted"
    );
    assert!(
        superseded > 0 && superseded + accepted as u64 >= sent / 2,
        "{superseded}"
    );
    // Every malformed goal counted; its events at most 10 a second, the rest said in them.
    assert!(sum.rejected_by_agents >= junk, "{}", sum.table());
    assert!(
        rejected.len() as f64 <= 10.0 * (flood_s + 2.0) && !rejected.is_empty(),
        "{} goal_rejected events",
        rejected.len()
    );
    assert!(
        rejected.iter().any(|e| e
            .detail
            .as_str()
            .is_some_and(|t| t.contains("more rejected goals"))),
        "{rejected:?}"
    );
}

/// A second agent started for a robot that an agent already serves (an operator's slip) is
/// refused with the reason, after the lease a dead predecessor's token would need to go; the
/// fleet runs on. Before: the second `agent --id 0` joined the running fleet, and two controllers
/// commanded robot 0 and published its plans until the end.
#[tokio::test(flavor = "multi_thread")]
async fn a_second_agent_for_a_served_robot_is_refused() {
    let fleet = "it-rt-duplicate";
    let summary = tmp("rt-duplicate.json");
    let RunningFleet {
        child: run,
        endpoint,
    } = spawn_fleet(
        "crossing2.toml",
        fleet,
        &summary,
        &["--realtime", "--until", "arrived"],
    );
    let keys = Keys::new(fleet);
    let session = connect(&endpoint).await;
    let (_states, seen) = record_states(&session, &keys).await;
    wait_until_under_way(&seen, 0).await;
    let started = Instant::now();
    let second = std::process::Command::new(fleet_tests::binary("agent"))
        .args(["--id", "0", "--fleet", fleet])
        .args(["-e", &endpoint, "--no-multicast-scouting"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let out = tokio::task::spawn_blocking(move || second.wait_with_output())
        .await
        .unwrap()
        .unwrap();
    let took = started.elapsed();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the second agent ran: {stderr}");
    assert!(
        stderr.contains("already served by another agent"),
        "{stderr}"
    );
    assert!(took < Duration::from_secs(15), "refused after {took:?}");
    let status = exit_of(run, Duration::from_secs(90))
        .await
        .expect("the run did not end");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    assert_eq!((sum.arrived, sum.collisions), (2, 0), "{}", sum.table());
}

/// The pid of the process whose program name ends with `/{program}` and whose command line
/// contains `needle` (Linux /proc).
fn pid_of(program: &str, needle: &str) -> Option<i32> {
    std::fs::read_dir("/proc")
        .ok()?
        .flatten()
        .find_map(|entry| {
            let cmd = std::fs::read(entry.path().join("cmdline")).ok()?;
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            let argv0 = cmd.split(' ').next()?;
            (argv0.ends_with(&format!("/{program}")) && cmd.contains(needle))
                .then(|| entry.file_name().to_str()?.parse().ok())
                .flatten()
        })
}

/// The pid of `agent --id {id} --fleet {fleet}`.
fn agent_pid(fleet: &str, id: u32) -> Option<i32> {
    pid_of("agent", &format!("--id {id} --fleet {fleet} "))
}

/// The pid of the `simulator` of `fleet`.
fn simulator_pid(fleet: &str) -> Option<i32> {
    pid_of("simulator", &format!("--fleet {fleet} "))
}

/// Real time, processes: SIGKILL one agent while its robot drives. The simulator holds the robot
/// at the first tick without its command (it does not drive on along its last command); the other
/// robot carries on; the same agent started again joins the running fleet and its robot
/// reaches its goal, and the run ends with everyone arrived and nobody too close.
#[tokio::test(flavor = "multi_thread")]
async fn a_killed_agent_stops_its_robot_and_a_restarted_one_rejoins() {
    let fleet = "it-rt-rejoin";
    let summary = tmp("rt-rejoin.json");
    let RunningFleet {
        child: run,
        endpoint,
    } = spawn_fleet(
        "crossing2.toml",
        fleet,
        &summary,
        &["--realtime", "--processes", "--until", "arrived"],
    );
    let keys = Keys::new(fleet);
    let session = connect(&endpoint).await;
    let (_states, seen) = record_states(&session, &keys).await;
    let latest = |id: u32| latest_state(&seen, id);
    wait_until_under_way(&seen, 1).await;
    let pid = agent_pid(fleet, 1).expect("agent 1's process");
    // SAFETY: kill(2) on a process this test's fleet started.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let at_kill = latest(1).unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_held(&seen, 1, at_kill);
    let (_, still) = latest(1).unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(
        latest(1).unwrap().1,
        still,
        "a robot without a controller stands still"
    );
    // Start the same agent again: it joins the running fleet.
    let again = fleet_tests::ChildGuard(
        std::process::Command::new(fleet_tests::binary("agent"))
            .args(["--id", "1", "--fleet", fleet, "--barrier-timeout-ms", "50"])
            .args(["-e", &endpoint, "--no-multicast-scouting"])
            .spawn()
            .unwrap(),
    );
    let status = exit_of(run, Duration::from_secs(90))
        .await
        .expect("the run did not end after agent 1 came back");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    assert_eq!((sum.arrived, sum.collisions), (2, 0), "{}", sum.table());
    assert!(sum.watchdog_holds >= 10, "{}", sum.table());
    assert!(
        exit_of(again, Duration::from_secs(10)).await.is_some(),
        "the restarted agent ended too"
    );
}

/// Real time, processes, two robots to an agent process (`--agents-per-session 2`: `agent --id
/// 0,1` and `agent --id 2,3`, one host serving two robots). SIGKILL of the process that serves
/// robots 2 and 3 holds both (one failure domain, said in docs/design.md), robots 0 and 1 keep
/// clear of them where they stand, and the same process started again brings both back.
#[tokio::test(flavor = "multi_thread")]
async fn a_killed_process_serving_two_robots_holds_both_and_they_rejoin() {
    let fleet = "it-rt-shared-kill";
    let summary = tmp("rt-shared-kill.json");
    let RunningFleet {
        child: run,
        endpoint,
    } = spawn_fleet(
        "intersection4.toml",
        fleet,
        &summary,
        &[
            "--realtime",
            "--processes",
            "--until",
            "arrived",
            "--agents-per-session",
            "2",
        ],
    );
    let keys = Keys::new(fleet);
    let session = connect(&endpoint).await;
    let (_states, seen) = record_states(&session, &keys).await;
    let latest = |id: u32| latest_state(&seen, id);
    wait_until_under_way(&seen, 2).await;
    let pid = pid_of("agent", &format!("--id 2,3 --fleet {fleet} ")).expect("the process of 2,3");
    // SAFETY: kill(2) on a process this test's fleet started.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let at_kill = [latest(2).unwrap(), latest(3).unwrap()];
    tokio::time::sleep(Duration::from_secs(2)).await;
    for (id, at) in [2u32, 3].into_iter().zip(at_kill) {
        assert_held(&seen, id, at);
    }
    let again = fleet_tests::ChildGuard(
        std::process::Command::new(fleet_tests::binary("agent"))
            .args([
                "--id",
                "2,3",
                "--fleet",
                fleet,
                "--barrier-timeout-ms",
                "50",
            ])
            .args(["-e", &endpoint, "--no-multicast-scouting"])
            .spawn()
            .unwrap(),
    );
    let status = exit_of(run, Duration::from_secs(90))
        .await
        .expect("the run did not end after robots 2 and 3 came back");
    assert_eq!(status.code(), Some(0));
    let sum = read_summary(&summary);
    eprintln!("{}", sum.table());
    assert_eq!((sum.arrived, sum.collisions), (4, 0), "{}", sum.table());
    // Both robots held for the 2 s without a controller (20 ticks each, at least).
    assert!(sum.watchdog_holds >= 2 * 15, "{}", sum.table());
    assert!(
        exit_of(again, Duration::from_secs(10)).await.is_some(),
        "the restarted process ended too"
    );
}

/// Real time, processes: SIGSTOP one agent for 3 s, then SIGCONT. Its robot is held while the
/// agent is frozen, the other robots keep clear, and when it thaws it acts on the newest tick and
/// its robot arrives.
#[test]
fn a_frozen_agent_is_held_and_thaws_into_the_running_fleet() {
    let fleet = "it-rt-freeze";
    let summary = tmp("rt-freeze.json");
    let RunningFleet { child: mut run, .. } = spawn_fleet(
        "intersection4.toml",
        fleet,
        &summary,
        &["--realtime", "--processes", "--until", "arrived"],
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    let pid = loop {
        if let Some(pid) = agent_pid(fleet, 2) {
            break pid;
        }
        assert!(Instant::now() < deadline, "agent 2 never started");
        std::thread::sleep(Duration::from_millis(100));
    };
    std::thread::sleep(Duration::from_secs(5));
    // SAFETY: kill(2) on a process this test's fleet started.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let sum = fleet_tests::ended_safely(&mut run, &summary, Duration::from_secs(90), 4);
    // Held while frozen, and the clock kept close to its beat: 25 held ticks in the 3 s, 0.8 s of
    // stretch (measured). While the others still waited a whole fetch timeout on the frozen
    // agent every cycle — one timeout shared by all the plans a robot fetched, the frozen one's
    // among them — it was 12–13 held ticks and 2.0 s of stretch; at under 17 held ticks the
    // silent agent is again costing every cycle a whole wait.
    assert!(sum.watchdog_holds >= 17, "{}", sum.table());
}

/// Real time, every role started by hand as across machines — `simulator --realtime` with
/// `sim_args`, then one `agent --id i` per robot with `agent_args` — all clients of one zenohd;
/// with `freeze`, agent 2 frozen (SIGSTOP) for 3 s once its robot is seen under way. The run
/// must end with every robot arrived and none closer than d_safe; returns its summary.
async fn a_fleet_started_by_hand(
    fleet: &str,
    scenario: &std::path::Path,
    n: u32,
    sim_args: &[&str],
    agent_args: &[&str],
    freeze: bool,
    within: Duration,
) -> common::messages::Summary {
    let port = fleet::launcher::free_port().unwrap();
    let _router =
        fleet_tests::start_zenohd(&router_args(port).each_ref().map(|a| a.as_ref()), port);
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let client = ["-m", "client", "-e", &endpoint, "--no-multicast-scouting"];
    let summary = tmp(&format!("{fleet}.json"));
    let sim = fleet_tests::ChildGuard(
        std::process::Command::new(fleet_tests::binary("simulator"))
            .arg("--scenario")
            .arg(scenario)
            .args(["--fleet", fleet, "--realtime", "--until", "arrived"])
            .args(sim_args)
            .args(client)
            .arg("--summary")
            .arg(&summary)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let agents: Vec<fleet_tests::ChildGuard> = (0..n)
        .map(|i| {
            fleet_tests::ChildGuard(
                std::process::Command::new(fleet_tests::binary("agent"))
                    .args(["--id", &i.to_string(), "--fleet", fleet])
                    .args(client)
                    .args(agent_args)
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .unwrap(),
            )
        })
        .collect();
    if freeze {
        // Frozen once the fleet is under way (robot 2 seen at tick 10), not at a guessed time.
        let session = connect(&endpoint).await;
        let (_sub, seen) = record_states(&session, &Keys::new(fleet)).await;
        wait_until_under_way(&seen, 2).await;
        let pid = agents[2].0.id() as libc::pid_t;
        // SAFETY: kill(2) on a process this test started and has not reaped.
        unsafe { libc::kill(pid, libc::SIGSTOP) };
        tokio::time::sleep(Duration::from_secs(3)).await;
        // SAFETY: as above.
        unsafe { libc::kill(pid, libc::SIGCONT) };
    }
    tokio::task::spawn_blocking(move || {
        let mut sim = sim;
        fleet_tests::ended_safely(&mut sim, &summary, within, n as usize)
    })
    .await
    .unwrap()
}

/// Started by hand with no timing flags, the agents take their barrier waits from the clock that
/// every tick announces (`TickMsg::max_stretch_ms`, `common::barrier_timing`): ¾ of the stretch,
/// no allowance per agent. With the lockstep waits they used to keep unless told otherwise (2 s,
/// plus 0.1 s per agent before them) the others waited out the whole freeze and the ring came
/// apart after it: this test, with those waits given as flags, saw 186 held robot-ticks, and 22
/// with the clock's (one run each; through the secured router of `scripts/secure_mesh.py`
/// 180–191 and 22–24), and 32 robots never recovered (0 of 32 in 120 s).
#[tokio::test(flavor = "multi_thread")]
async fn agents_started_by_hand_wait_as_a_real_time_clock_allows() {
    let scenario = fleet_tests::repo().join("scenarios/circle8.toml");
    let sum = a_fleet_started_by_hand(
        "it-rt-by-hand",
        &scenario,
        8,
        &[],
        &[],
        true,
        Duration::from_secs(90),
    )
    .await;
    // The frozen robot held for its 3 s (about 20 ticks: once its agent is no longer waited for,
    // each tick holds it at once), the others barely: ≤ 60 leaves room for a loaded machine.
    assert!(
        sum.watchdog_holds <= 60,
        "the ring waited out the freeze: {}",
        sum.table()
    );
}

/// The same freeze, 32 robots, the agents given the lockstep waits (2 s, plus 0.1 s per agent
/// before them): what an operator who sets long waits, or a slow link's long fetches, puts in
/// the ring. After the freeze the agents act on the newest tick at different times, so each one
/// skips cycles that a neighbour before it in the order then asks for. Its barrier used to hold
/// such a query until it published a later cycle — which it did only after the asker — so every
/// such ask cost the whole wait, and the ring never came back into step: 0 of 32 arrived in 300 s
/// (46,714 held robot-ticks). A skipped cycle is now answered at once with the latest plan
/// (`Fetched::Skipped`, `neighbours::late`): 32 of 32 in 33.9–34.6 s, 462 held robot-ticks and
/// 190–205 skipped cycles answered (two runs, this 2-core machine).
#[tokio::test(flavor = "multi_thread")]
async fn a_ring_with_long_waits_recovers_from_a_freeze_as_skipped_cycles_are_answered_at_once() {
    let scenario = fleet_tests::circle32_scenario("rt-long-waits-circle32.toml");
    let sum = a_fleet_started_by_hand(
        "it-rt-long-waits",
        &scenario,
        32,
        &[],
        &[
            "--barrier-timeout-ms",
            "2000",
            "--chain-allowance-ms",
            "100",
        ],
        true,
        Duration::from_secs(150),
    )
    .await;
    assert!(sum.skipped_by_neighbours > 0, "{}", sum.table());
    // 462 measured; ≤ 2,000 leaves room for a loaded machine, and is far from a ring that
    // never recovers.
    assert!(
        sum.watchdog_holds <= 2_000,
        "the ring did not recover from the freeze: {}",
        sum.table()
    );
}

/// Real time, every role started by hand, no freeze: a ring whose cycle is longer than the
/// clock's least stretch. The stretch must follow the cycle (1.5 x the longest of the last 50
/// ticks, `simulator::clock`), and the agents' waits with it (¾ of the stretch each tick
/// announces). The least stretch is made 2 ms here so that 8 processes' ring (~25 ms through
/// zenohd) outgrows it, as 64 processes on 2 cores outgrow 300 ms. With a fixed 2 ms stretch
/// (`--max-stretch-ms 2`) the agents waited 1.5 ms for their predecessors: 2,250 barrier
/// timeouts, 1,306 fallbacks, makespan 36.1 s; with the stretch following the cycle, 1 barrier
/// timeout and the reference's 19.5 s (one run each, this 2-core machine).
#[tokio::test(flavor = "multi_thread")]
async fn a_ring_slower_than_the_least_stretch_is_waited_for_as_its_cycle_needs() {
    let scenario = fleet_tests::repo().join("scenarios/circle8.toml");
    let sum = a_fleet_started_by_hand(
        "it-rt-slow-ring",
        &scenario,
        8,
        &["--min-stretch-ms", "2"],
        &[],
        false,
        Duration::from_secs(90),
    )
    .await;
    assert!(sum.peak_stretch_ms > 2, "{}", sum.table());
    // 1 measured; ≤ 100 leaves room for a loaded machine's spikes, and is far from 2,250.
    assert!(
        sum.barrier_timeouts <= 100 && sum.watchdog_holds <= 100,
        "the stretch did not follow the ring's cycle: {}",
        sum.table()
    );
}

/// `scripts/realtime_by_hand.sh`, the probe behind the real-time figures of docs/design.md and
/// docs/operations.md, runs as its header says: zenohd, the simulator and one agent process per
/// robot, one of them frozen for a second; every robot home, the summary read back.
#[test]
fn the_by_hand_probe_script_runs_a_fleet_and_reads_its_summary() {
    let out = tmp("by-hand-probe");
    let run = std::process::Command::new("bash")
        .arg(fleet_tests::repo().join("scripts/realtime_by_hand.sh"))
        .args(["scenarios/crossing2.toml", "2"])
        .env("OUT", &out)
        .env("FREEZE", "1")
        .env("FREEZE_AT", "3")
        .env("FREEZE_FOR", "1")
        .env("WALL", "120")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(text.starts_with("arrived 2/2  collisions 0"), "{text}");
    let sum = read_summary(&out.join("summary.json"));
    assert!(sum.success && sum.watchdog_holds > 0, "{}", sum.table());
}

/// The simulator's own side of a stretch that follows the cycle, with an agent that is slow but
/// working: a stand-in for agent 0 answers every tick with a command, 5 ms after it for the first
/// ten ticks, then 80 ms after it — past the tick's window (dt 20 ms, least stretch 20 ms). The
/// command for the tick just stepped comes in the next tick's window; that must lengthen the
/// stretch (`Clock::command_for_previous_tick`, via the gate's `take_just_late`), so that the
/// robot is held for a few ticks, not from then on: without it every other tick after the tenth
/// held the robot (each command came 40 ms after its window closed).
#[tokio::test(flavor = "multi_thread")]
async fn a_slow_but_working_agent_lengthens_the_stretch_instead_of_being_held() {
    let fleet = "it-rt-slow-agent";
    let text = "name = 'slow-agent'\ndt = 0.02\nmax_time = 4.0\n\
        arena = { min = [-2, -2], max = [2, 2] }\n\
        [[agents]]\nid = 0\nstart = [0, 0, 0]\ngoal = [1.5, 0]\n";
    let scenario = common::Scenario::parse(text, "slow-agent", "slow-agent").unwrap();
    let port = fleet::launcher::free_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut opts = fleet::launcher::RunOptions::new(
        fleet,
        ZenohArgs::loopback(vec![endpoint.clone()], vec![]),
    );
    opts.realtime = true;
    opts.until = common::RunEnd::MaxTime;
    opts.skip_agents = vec![0];
    opts.stretch = simulator::clock::StretchBounds::new(
        Duration::from_millis(20),
        Duration::from_millis(2000),
    );
    let stand_in = tokio::spawn(async move {
        let z = connect(&endpoint).await;
        let keys = Keys::new(fleet);
        let ticks = z.declare_subscriber(keys.sim_tick()).await.unwrap();
        let _token = z
            .liveliness()
            .declare_token(keys.alive("agent", "0"))
            .await
            .unwrap();
        while let Ok(sample) = ticks.recv_async().await {
            let tick: common::messages::TickMsg =
                serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
            let delay = Duration::from_millis(if tick.tick < 10 { 5 } else { 80 });
            let cmd = serde_json::to_vec(&common::messages::CmdMsg {
                id: 0,
                tick: tick.tick,
                v: 0.0,
                omega: 0.0,
            })
            .unwrap();
            let (z, key) = (z.clone(), keys.cmd(0));
            tokio::spawn(async move {
                tokio::time::sleep(delay).await;
                let _ = z.put(key, cmd).await;
            });
        }
    });
    let (sum, _) = fleet::launcher::run_embedded(&scenario, &opts)
        .await
        .unwrap();
    stand_in.abort();
    assert_eq!(sum.ticks, 200, "{}", sum.table());
    // 1.5 x the 80 ms cycle once it is measured.
    assert!(sum.peak_stretch_ms >= 100, "{}", sum.table());
    // The switch costs a few ticks (5–12 held of 200, measured, also beside another fleet's
    // test); without the late command lengthening the stretch, 50 (the robot held every other
    // tick, waited for again after each sign of life, until a tick it was waited for measured
    // the cycle).
    assert!(
        sum.watchdog_holds <= 30,
        "the slow agent's robot was held instead of waited for: {}",
        sum.table()
    );
}

/// Real time, embedded (every role a session of one process, as `fleet run` starts it): an
/// operator's watcher (`scripts/watch_fleet.py`) is paused — Ctrl-Z, SIGSTOP — for the rest of
/// the run. Its links stop being read; once its lease runs out every session drops its link to
/// it. With zenoh's TCP link as released (SO_LINGER 10 s), those closes blocked zenoh's two RX
/// threads, shared by every session of the process, for up to 10 s each: with zenoh's default
/// lease the agents heard no tick for ~30 s and 2,408 robot-ticks were held. With our copy of the
/// link (no linger, `vendor/zenoh-link-tcp`) nobody waits for the paused watcher.
#[test]
fn a_paused_observer_costs_a_real_time_fleet_nothing() {
    let fleet = "it-rt-paused-observer";
    let summary = tmp("rt-paused-observer.json");
    // `--wait-observers 1`: tick 0 waits for the watcher's observer token.
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet(
        "circle8.toml",
        fleet,
        &summary,
        &["--realtime", "--until", "arrived", "--wait-observers", "1"],
    );
    // The simulator starts once the watcher's token is up; the watcher is paused just after (its
    // token has reached the simulator). Zenoh's lease, 10 s, runs out mid-run (circle8: ~20 s),
    // once the paused process's socket buffers have filled: the released link's closes then
    // block. (With a lease of 1 or 5 s the buffers were not yet full and nothing blocked.)
    let (watcher, watching) =
        fleet_tests::spawn_watcher(&endpoint, fleet, None, Duration::from_secs(30));
    assert!(watching, "the watcher never said it was watching");
    std::thread::sleep(Duration::from_millis(500));
    let paused_at = Instant::now();
    let pid = watcher.0.id() as libc::pid_t;
    // SAFETY: kill(2) on a process this test started and has not reaped.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let sum = fleet_tests::ended_safely(&mut run, &summary, Duration::from_secs(90), 8);
    // SAFETY: as above; the guard then kills it.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    // The links were dropped while the fleet ran: it ran on for well over the lease.
    assert!(
        paused_at.elapsed() > Duration::from_secs(12),
        "the run ended before the lease"
    );
    // At most one held tick per robot, for a loaded machine (measured: 0 of each); the released link
    // held thousands.
    assert!(
        sum.watchdog_holds <= 8 && sum.late_commands <= 8,
        "a paused observer held the fleet: {}",
        sum.table()
    );
}

/// Kill the simulator of a running real-time fleet: every agent sees its token go, stops and
/// exits 0 (no agent left waiting on a clock that will not come).
#[test]
fn killing_the_simulator_ends_every_agent_cleanly() {
    let fleet = "it-rt-simkill";
    let summary = tmp("rt-simkill.json");
    let RunningFleet { child: _run, .. } = spawn_fleet(
        "intersection4.toml",
        fleet,
        &summary,
        &["--realtime", "--processes", "--until", "arrived"],
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while (0..4).any(|id| agent_pid(fleet, id).is_none()) || simulator_pid(fleet).is_none() {
        assert!(Instant::now() < deadline, "the fleet never came up");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(3));
    let sim = simulator_pid(fleet).unwrap();
    // SAFETY: kill(2) on a process this test's fleet started.
    unsafe { libc::kill(sim, libc::SIGKILL) };
    let killed = Instant::now();
    while (0..4).any(|id| agent_pid(fleet, id).is_some()) {
        assert!(
            killed.elapsed() < Duration::from_secs(15),
            "agents still running {:?} s after the simulator died",
            killed.elapsed()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!(
        "all agents ended {:.2} s after the simulator was killed",
        killed.elapsed().as_secs_f64()
    );
}

/// Real time, every role a client of one zenohd: kill the router, start it again 2 s later on the
/// same port. The clients reconnect, the robots are held while the mesh is gone, and the run ends
/// with both robots arrived and no pair closer than d_safe.
///
/// Once one agent never came back (572 held ticks, 1 of 2 arrived at max_time, still no pair
/// closer than d_safe), most likely because its barrier gets right after the reconnection ended
/// at once with no reply (the symptom of eclipse-zenoh/zenoh#2767; not caught in the act). Since the
/// barrier asks again on an early empty answer (`agent::node::barrier::get_plan`) it passed 16
/// runs of 16 (8 alone, 3 alone, 5 beside a bench on both cores), so it is in the test command
/// again.
#[test]
fn a_router_killed_and_restarted_costs_time_not_safety() {
    let port = fleet::launcher::free_port().unwrap();
    let (router, mut run, summary) =
        real_time_fleet_through_zenohd(port, "crossing2", "it-rt-router");
    std::thread::sleep(Duration::from_secs(6));
    drop(router);
    std::thread::sleep(Duration::from_secs(2));
    let _router =
        fleet_tests::start_zenohd(&router_args(port).each_ref().map(|a| a.as_ref()), port);
    fleet_tests::ended_safely(&mut run, &summary, Duration::from_secs(120), 2);
}

/// zenohd's arguments for a plain TCP router on loopback `port`.
fn router_args(port: u16) -> [String; 3] {
    [
        "-l".into(),
        format!("tcp/127.0.0.1:{port}"),
        "--no-multicast-scouting".into(),
    ]
}

/// A zenohd on `port` and `fleet run scenarios/SCENE.toml --processes --realtime --until arrived`
/// with every role its client; returns the router, the run and its summary's path.
fn real_time_fleet_through_zenohd(
    port: u16,
    scene: &str,
    fleet: &str,
) -> (
    fleet_tests::ChildGuard,
    fleet_tests::ChildGuard,
    std::path::PathBuf,
) {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let router = fleet_tests::start_zenohd(&router_args(port).each_ref().map(|a| a.as_ref()), port);
    let summary = tmp(&format!("{fleet}.json"));
    let run = fleet_tests::ChildGuard(
        std::process::Command::new(fleet_tests::binary("fleet"))
            .arg("run")
            .arg(fleet_tests::repo().join(format!("scenarios/{scene}.toml")))
            .args(["--processes", "--realtime", "--until", "arrived"])
            .args(["--fleet", fleet, "-m", "client", "-e", &endpoint])
            .args(["--no-multicast-scouting", "--summary"])
            .arg(&summary)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    (router, run, summary)
}

/// Resets (`ss -K`, as root) one established TCP link to the router at `port`, the `n`-th in
/// the order `ss` lists them (mod their number). Whether one was reset; `Err` when this machine
/// cannot (not root, or a kernel without socket destruction).
fn reset_one_link(port: u16, n: usize) -> Result<bool, String> {
    let list = std::process::Command::new("ss")
        .args(["-tnH", "state", "established"])
        .arg(format!("( sport = :{port} )"))
        .output()
        .map_err(|e| format!("ss: {e}"))?;
    let text = String::from_utf8_lossy(&list.stdout);
    let peers: Vec<&str> = text
        .lines()
        .filter_map(|l| l.split_whitespace().nth(3))
        .collect();
    if peers.is_empty() {
        return Ok(false);
    }
    let peer_port = peers[n % peers.len()].rsplit(':').next().unwrap_or("0");
    let kill = std::process::Command::new("ss")
        .args(["-K", "-tnH", "state", "established"])
        .arg(format!("( sport = :{port} and dport = :{peer_port} )"))
        .output()
        .map_err(|e| format!("ss -K: {e}"))?;
    if !kill.status.success() {
        return Err(format!(
            "ss -K failed: {}",
            String::from_utf8_lossy(&kill.stderr).trim()
        ));
    }
    Ok(!String::from_utf8_lossy(&kill.stdout).trim().is_empty())
}

/// Links reset under a running fleet (as a flaky network, a NAT timeout or a TLS link closing
/// does): every 1.5 s for 15 s one of the router's TCP links (simulator's or an agent's) is
/// destroyed, and zenoh reconnects. A reset link also takes the simulator's liveliness token
/// from that client's view until it reconnects; agents that exited on that (before
/// `AgentOptions::simulator_grace`) left their robots held for good: 0–3 of 4 arrived in four
/// such runs by hand. Now every robot arrives, and no pair comes closer than d_safe. Skips,
/// saying so, where sockets cannot be destroyed (not root).
#[test]
fn links_reset_under_a_running_fleet_cost_time_not_robots() {
    let port = fleet::launcher::free_port().unwrap();
    if let Err(why) = reset_one_link(port, 0) {
        eprintln!("SKIPPED: cannot reset TCP links here ({why})");
        return;
    }
    let (_router, mut run, summary) =
        real_time_fleet_through_zenohd(port, "intersection4", "it-rt-resets");
    std::thread::sleep(Duration::from_secs(2));
    let mut resets = 0;
    for n in 0..10 {
        std::thread::sleep(Duration::from_millis(1500));
        resets += reset_one_link(port, 3 * n + 1).unwrap() as usize;
    }
    assert!(resets >= 8, "only {resets} links were reset");
    let sum = fleet_tests::ended_safely(&mut run, &summary, Duration::from_secs(120), 4);
    eprintln!(
        "{resets} link resets cost: makespan {:.1} s (reference 19.5 s), {} barrier timeouts, {} held robot-ticks, closest {:.3} m",
        sum.makespan_s, sum.barrier_timeouts, sum.watchdog_holds, sum.min_distance
    );
}
