//! Operators from Python (eclipse-zenoh, `scripts/send_goal.py`): a new goal is accepted and
//! reached; bad input of every kind gets a clear error reply (get) or event (put), and the agent
//! keeps its last valid goal and keeps running.

use fleet_tests::{
    assert_bad_goals_rejected, read_summary, repo, send_goal, spawn_fleet, tmp, RunningFleet,
};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn goals_from_python_accepted_rejected_and_reached() {
    let fleet = "it-goals";
    let (summary, trace, watch) = (tmp("goals.json"), tmp("goals.csv"), tmp("goals-watch.json"));
    let trace_arg = trace.to_string_lossy().into_owned();
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet(
        "crossing2.toml",
        fleet,
        &summary,
        &["--wait-observers", "2", "--trace", &trace_arg],
    );
    let watcher = |out: Option<&std::path::Path>| {
        let mut c = Command::new("python3");
        c.arg(repo().join("scripts/watch_fleet.py")).args([
            "-e",
            &endpoint,
            "--fleet",
            fleet,
            "--quiet",
            "--timeout",
            "120",
        ]);
        if let Some(p) = out {
            c.arg("--json-out").arg(p);
        }
        c.stdout(Stdio::null()).spawn().unwrap()
    };
    // Observer 1 watches everything, events included; the run waits for a second one.
    let mut first = watcher(Some(&watch));
    std::thread::sleep(Duration::from_secs(2)); // let it subscribe before the events it must see

    // The valid goal first (retrying until agent 0 is up and answers).
    let deadline = Instant::now() + Duration::from_secs(30);
    let ok = loop {
        let out = send_goal(
            &endpoint,
            fleet,
            &["--id", "0", "--x", "-1.0", "--y", "1.2"],
        );
        if out.status.code() != Some(2) {
            break out;
        }
        assert!(Instant::now() < deadline, "agent 0 never answered");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stdout)
    );
    let reply: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    assert_eq!(reply["ok"], true);

    // Bad input, each with its reason.
    assert_bad_goals_rejected(&endpoint, fleet, 0);
    // A bad put has no reply: it becomes an event.
    let out = send_goal(
        &endpoint,
        fleet,
        &["--id", "1", "--raw", "not json", "--put"],
    );
    assert!(out.status.success());
    std::thread::sleep(Duration::from_millis(300));

    // Now let the run start (the second observer) and finish.
    let mut second = watcher(None);
    assert!(first.wait().unwrap().success());
    let _ = second.wait();
    assert_eq!(
        run.0.wait().unwrap().code(),
        Some(0),
        "the run should succeed with the new goal"
    );
    let sum = read_summary(&summary);
    assert!(sum.success && sum.collisions == 0, "{}", sum.table());
    let traj = fleet::plot::trajectory_from_csv(&std::fs::read_to_string(&trace).unwrap()).unwrap();
    let last = traj.last().unwrap()[0];
    assert!(
        (last[0] + 1.0).hypot(last[1] - 1.2) <= 0.05,
        "robot 0 ended at {last:?}, not at its new goal"
    );
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&watch).unwrap()).unwrap();
    let kinds: Vec<(u64, String)> = w["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["id"].as_u64().unwrap(),
                e["kind"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert!(kinds.contains(&(0, "goal_accepted".into())), "{kinds:?}");
    assert!(kinds.contains(&(0, "route_finished".into())), "{kinds:?}");
    assert!(kinds.contains(&(1, "route_finished".into())), "{kinds:?}");
    assert!(
        kinds.contains(&(1, "goal_rejected".into())),
        "the bad put must become an event: {kinds:?}"
    );
    assert!(
        kinds
            .iter()
            .filter(|k| **k == (0, "goal_rejected".to_string()))
            .count()
            >= 6,
        "{kinds:?}"
    );
}

/// One robot's answers to a `send_goal.py --all` get, one JSON line each, by robot id.
fn answers_by_id(out: &std::process::Output) -> std::collections::BTreeMap<u64, serde_json::Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .map(|v| (v["id"].as_u64().unwrap_or(u64::MAX), v))
        .collect()
}

/// A client that puts a goal on `agent/*/goal` reaches every robot with the same point. Each
/// robot refuses it, naming its own key, and the simulator's catch-all for unknown ids says
/// nothing (it used to answer "unknown agent id" beside them); a cancel sent that way is taken
/// by every robot, and stops one that was on its way.
#[test]
fn a_goal_for_every_robot_is_refused_by_each_and_a_cancel_for_every_robot_stops_them() {
    let fleet = "it-all";
    let summary = tmp("all.json");
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet("yard4.toml", fleet, &summary, &["--realtime"]);
    let deadline = Instant::now() + Duration::from_secs(30);
    // Every agent answers before the test goes on (a get reaches only the agents alive).
    let refused = loop {
        let out = send_goal(&endpoint, fleet, &["--all", "--x", "-0.5", "--y", "0.5"]);
        if answers_by_id(&out).len() == 4 || Instant::now() > deadline {
            break out;
        }
        std::thread::sleep(Duration::from_millis(300));
    };
    assert_eq!(refused.status.code(), Some(1));
    let answers = answers_by_id(&refused);
    assert_eq!(
        answers.keys().copied().collect::<Vec<_>>(),
        [0, 1, 2, 3],
        "{answers:?}"
    );
    for (id, a) in &answers {
        assert_eq!(a["ok"], false, "{a}");
        let error = a["error"].as_str().unwrap();
        assert!(
            error.contains("is for one robot")
                && error.contains(&format!("dmpc/{fleet}/agent/{id}/goal"))
                && error.contains(&format!("dmpc/{fleet}/agent/*/goal")),
            "{error}"
        );
    }
    // Robot 2 sets off across the yard (2.3 m: about 10 s), and is stopped on its way.
    let sent = send_goal(
        &endpoint,
        fleet,
        &["--id", "2", "--x", "-1.0", "--y", "-0.2"],
    );
    assert_eq!(sent.status.code(), Some(0), "{sent:?}");
    std::thread::sleep(Duration::from_secs(2));
    let stop = send_goal(&endpoint, fleet, &["--all", "--cancel"]);
    assert_eq!(stop.status.code(), Some(0), "{stop:?}");
    let answers = answers_by_id(&stop);
    assert_eq!(answers.len(), 4, "{answers:?}");
    assert!(
        answers
            .values()
            .all(|a| a["ok"] == true && a["goal"] == "cancel"),
        "{answers:?}"
    );
    // The same goal put (fire and forget) on the wildcard, from plain eclipse-zenoh: refused by
    // each robot too (counted in the summary), and nobody moves for it.
    let put = Command::new("python3")
        .args(["-c", WILDCARD_PUT, &endpoint])
        .arg(format!("dmpc/{fleet}/agent/*/goal"))
        .output()
        .unwrap();
    assert!(put.status.success(), "{put:?}");
    std::thread::sleep(Duration::from_secs(2));
    run.interrupt();
    assert!(
        run.wait_for(Duration::from_secs(20)).is_some(),
        "the fleet did not stop"
    );
    let sum = read_summary(&summary);
    let robot2 = sum.per_agent.iter().find(|a| a.id == 2).unwrap();
    assert_eq!(robot2.goals_reached, 0, "{}", sum.table());
    assert!(
        robot2.path_m > 0.05 && robot2.path_m < 1.5,
        "robot 2 should have set off and stopped: {}",
        sum.table()
    );
    assert_eq!(sum.collisions, 0);
    for a in sum.per_agent.iter().filter(|a| a.id != 2) {
        assert!(a.path_m < 0.05, "robot {} moved: {}", a.id, sum.table());
    }
    // Four refusals of the last get, four of the put (and any of the gets before all answered).
    assert!(sum.rejected_by_agents >= 8, "{}", sum.rejected_by_agents);
}

/// Puts `{"x": -0.5, "y": 0.5}` on the key `argv[2]` through a peer session to `argv[1]`, once
/// the session sees the four agents' tokens.
const WILDCARD_PUT: &str = r#"
import json, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as s:
    fleet = sys.argv[2].split("/")[1]
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        alive = s.liveliness().get(f"dmpc/{fleet}/alive/agent/*", timeout=0.5)
        if sum(1 for r in alive if r.ok is not None) == 4:
            break
    s.put(sys.argv[2], json.dumps({"x": -0.5, "y": 0.5}))
    time.sleep(0.5)
"#;

/// Robot 1 stands at its goal in the one gap of a wall of idle robots 0.5 m apart (nobody
/// passes between two of them, nor between the wall's ends and the arena's edge); robot 0 must
/// go through that gap.
const GAP_IN_A_WALL: &str = r#"name = "gap_in_a_wall"
max_time = 25
arena = { min = [-2.0, -1.8], max = [2.0, 1.8] }
agents = [
  { start = [-1.0, 0.0, 0.0], goal = [1.0, 0.0] },
  { start = [0.0, 0.0, 1.5708], goal = [0.0, 0.0] },
  { start = [0.0, 0.5, 1.5708] },
  { start = [0.0, -0.5, 1.5708] },
  { start = [0.0, 1.0, 1.5708] },
  { start = [0.0, -1.0, 1.5708] },
  { start = [0.0, 1.5, 1.5708] },
  { start = [0.0, -1.5, 1.5708] },
]
"#;

/// A robot that leaves its goal to make room says so: the parked robot in the gap puts a
/// `giving_way {to: 0}` event on its event key, which a Python watcher receives, nobody else
/// gives way, and everyone arrives.
#[test]
fn a_robot_that_makes_room_says_so_in_an_event() {
    let fleet = "it-give-way";
    let scene = tmp("gap_in_a_wall.toml");
    std::fs::write(&scene, GAP_IN_A_WALL).unwrap();
    let (summary, watch) = (tmp("give-way.json"), tmp("give-way-watch.json"));
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet(
        scene.to_str().unwrap(),
        fleet,
        &summary,
        &["--wait-observers", "1"],
    );
    let watcher = Command::new("python3")
        .arg(repo().join("scripts/watch_fleet.py"))
        .args(["-e", &endpoint, "--fleet", fleet, "--quiet"])
        .args(["--timeout", "120", "--json-out"])
        .arg(&watch)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(watcher.success());
    assert_eq!(run.0.wait().unwrap().code(), Some(0));
    let sum = read_summary(&summary);
    assert!(sum.success && sum.collisions == 0, "{}", sum.table());
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&watch).unwrap()).unwrap();
    let giving_way: Vec<(u64, u64)> = w["events"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["kind"] == "giving_way")
        .map(|e| {
            (
                e["id"].as_u64().unwrap(),
                e["detail"]["to"].as_u64().unwrap(),
            )
        })
        .collect();
    assert!(!giving_way.is_empty(), "{}", w["events"]);
    assert!(giving_way.iter().all(|&e| e == (1, 0)), "{giving_way:?}");
}
