//! `scripts/dispatcher.py` keeps the eight robots of `scenarios/depot8.toml` busy with random goals
//! for five simulated minutes (lockstep, `--until max-time`), with no pair ever closer than d_safe.

use fleet_tests::{read_summary, repo, spawn_fleet, tmp, RunningFleet};
use std::process::Command;
use std::time::Duration;

#[test]
fn dispatcher_keeps_eight_robots_busy_for_five_minutes_without_violations() {
    let fleet = "it-dispatch";
    let (summary, report) = (tmp("dispatch.json"), tmp("dispatch-report.json"));
    let RunningFleet {
        child: mut run,
        endpoint,
    } = spawn_fleet(
        "depot8.toml",
        fleet,
        &summary,
        &["--until", "max-time", "--wait-observers", "1"],
    );
    let dispatcher = Command::new("python3")
        .arg(repo().join("scripts/dispatcher.py"))
        .args(["-e", &endpoint, "--fleet", fleet, "--seed", "1", "--quiet"])
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert_eq!(
        dispatcher.status.code(),
        Some(0),
        "{}\n{}",
        String::from_utf8_lossy(&dispatcher.stdout),
        String::from_utf8_lossy(&dispatcher.stderr)
    );
    let status = run
        .wait_for(Duration::from_secs(60))
        .expect("the fleet did not end after its last tick");
    assert_eq!(status.code(), Some(0));

    // The simulator's own account: five minutes, nobody closer than d_safe, goals reached.
    let sum = read_summary(&summary);
    assert_eq!(sum.ended, common::messages::Ended::MaxTime);
    assert_eq!(sum.ticks, 3000, "{}", sum.table());
    assert_eq!(sum.collisions, 0, "{}", sum.table());
    assert!(sum.min_distance >= 0.2, "{}", sum.table());
    for a in &sum.per_agent {
        assert!(
            a.goals_reached >= 10,
            "robot {} reached only {} goals\n{}",
            a.id,
            a.goals_reached,
            sum.table()
        );
    }

    // The dispatcher's account: every robot had a goal almost all the time, and the goals it
    // counts as finished are the ones the simulator saw reached.
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["ticks"], 3000);
    assert_eq!(r["rejected"], 0);
    for a in &sum.per_agent {
        let robot = &r["robots"][a.id.to_string()];
        let busy = robot["busy_fraction"].as_f64().unwrap();
        assert!(busy >= 0.9, "robot {} busy only {busy}: {r}", a.id);
        // (A goal reached on the very last tick may be reported after the dispatcher stopped.)
        let finished = robot["finished"].as_u64().unwrap();
        assert!(
            finished <= a.goals_reached as u64 && finished + 1 >= a.goals_reached as u64,
            "robot {}: simulator {} vs dispatcher {finished}",
            a.id,
            a.goals_reached
        );
    }
}
