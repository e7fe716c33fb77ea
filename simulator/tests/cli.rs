//! The `simulator` binary's edges: bad input is exit status 2 with a message naming the problem.
//! (Also what makes `cargo test` build the binary that the fleet's integration tests start, with
//! the same features as everything else: one build for the demo and the tests.)

use std::process::Command;

fn simulator() -> Command {
    Command::new(env!("CARGO_BIN_EXE_simulator"))
}

#[test]
fn a_missing_scenario_is_bad_input() {
    let out = simulator()
        .args([
            "--scenario",
            "/nonexistent/scenario.toml",
            "--no-multicast-scouting",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nonexistent"), "{err}");
}

#[test]
fn an_unknown_flag_is_bad_input() {
    let out = simulator().arg("--no-such-flag").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}
