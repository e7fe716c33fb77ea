//! The `viewer` binary's edges: bad input is exit status 2. (Also what makes `cargo test` build
//! the binary that the recording tests start, with the same features as everything else.)

use std::process::Command;

#[test]
fn an_unknown_flag_is_bad_input() {
    let out = Command::new(env!("CARGO_BIN_EXE_viewer"))
        .arg("--no-such-flag")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-flag"));
}

#[test]
fn help_is_not_an_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_viewer"))
        .arg("--help")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stdout).contains("--save"));
}
