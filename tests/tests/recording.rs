//! The Rerun logger: a recorded run read back by the real Python `rerun-sdk`, and a logger killed
//! mid-run whose file still loads.

use common::messages::Summary;
use fleet_tests::{binary, read_rrd, read_summary, repo, rrd_event_texts, run_ok, tmp};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// From the file alone: every robot's position at every tick, every robot's plan at every tick
/// but the last, and the minimum-distance series equal to the summary's (f32 in the file).
#[test]
fn recorded_intersection_reads_back_in_python() {
    let (rrd, summary, trace) = (tmp("i4.rrd"), tmp("i4.json"), tmp("i4.csv"));
    run_ok(
        Command::new(binary("fleet"))
            .arg("run")
            .arg(repo().join("scenarios/intersection4.toml"))
            .args(["--fleet", "it-record", "--record"])
            .arg(&rrd)
            .arg("--summary")
            .arg(&summary)
            .arg("--trace")
            .arg(&trace),
    );
    let sum: Summary = read_summary(&summary);
    let r = read_rrd(&rrd);
    // Lockstep has no stretch (the series is for real time only).
    assert!(r["stretch_ms"].as_object().unwrap().is_empty());
    let ticks: Vec<u64> = r["ticks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_u64().unwrap())
        .collect();
    assert_eq!(
        ticks,
        (0..=sum.ticks).collect::<Vec<_>>(),
        "a position for every tick 0..={}",
        sum.ticks
    );
    // Positions equal the simulator's trace (to f32).
    let trace =
        fleet::plot::trajectory_from_csv(&std::fs::read_to_string(&trace).unwrap()).unwrap();
    for (k, poses) in trace.iter().enumerate() {
        let logged = r["positions"][k.to_string()].as_array().unwrap();
        assert_eq!(logged.len(), 4, "tick {k}");
        for (p, l) in poses.iter().zip(logged) {
            let (x, y) = (l[0].as_f64().unwrap(), l[1].as_f64().unwrap());
            assert!(
                (x - p[0]).abs() < 1e-5 && (y - p[1]).abs() < 1e-5,
                "tick {k}: {x},{y} vs {p:?}"
            );
        }
    }
    // What a viewer shows at every tick a plan was made for: every robot's plan. Plans and ticks
    // come from different processes, so a plan can arrive after the next tick (it did, in 12 of
    // 196 ticks: the file then showed one plan of four there) or before its own.
    let plans = r["plans_per_tick"].as_object().unwrap();
    let short: Vec<(u64, u64)> = (0..sum.ticks)
        .map(|k| {
            (
                k,
                plans
                    .get(&k.to_string())
                    .and_then(|n| n.as_u64())
                    .unwrap_or(0),
            )
        })
        .filter(|(_, n)| *n != 4)
        .collect();
    assert!(
        short.is_empty(),
        "(tick, plans shown) short of 4: {short:?}"
    );
    // The paths so far: the trail pieces, joined, are every robot's logged position at every
    // tick, in order (each piece after the first starts where the previous one ended).
    let pieces = r["trails"].as_array().unwrap();
    assert!(!pieces.is_empty(), "no trail pieces in the file");
    for robot in 0..4 {
        let mut path: Vec<(f64, f64)> = Vec::new();
        for (k, piece) in pieces.iter().enumerate() {
            let strip = piece[robot].as_array().unwrap();
            let skip = usize::from(k > 0);
            path.extend(
                strip[skip..]
                    .iter()
                    .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap())),
            );
        }
        assert_eq!(path.len() as u64, sum.ticks + 1, "robot {robot}'s trail");
        for (k, (x, y)) in path.iter().enumerate() {
            let l = &r["positions"][k.to_string()][robot];
            assert!(
                (x - l[0].as_f64().unwrap()).abs() < 1e-6
                    && (y - l[1].as_f64().unwrap()).abs() < 1e-6,
                "robot {robot}'s trail at tick {k}"
            );
        }
    }
    // The file opens as laid out by its blueprint: the world large, the distances in one plot.
    let views = &r["views"];
    assert_eq!(
        views["fleet"],
        serde_json::json!(["2D", "/world"]),
        "{views}"
    );
    assert_eq!(
        views["minimum distance and d_safe"][0], "TimeSeries",
        "{views}"
    );
    assert_eq!(views["events"][0], "TextLog", "{views}");
    // Every robot's arrival is in the events, the last one's too: its agent says it on the
    // final tick, after the simulator has put the summary (the logger used to close on the
    // summary and lose it).
    let texts = rrd_event_texts(&r);
    for robot in 0..4 {
        let wanted = format!("r{robot} route_finished");
        assert!(
            texts.iter().any(|t| t.starts_with(&wanted)),
            "{wanted}: {texts:?}"
        );
    }
    let series: Vec<f64> = (0..=sum.ticks)
        .map(|k| {
            r["min_distance"][k.to_string()]
                .as_f64()
                .unwrap_or_else(|| panic!("min distance at tick {k}"))
        })
        .collect();
    let min = series.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(
        (min - sum.min_distance).abs() < 1e-6,
        "{min} vs {}",
        sum.min_distance
    );
}

/// SIGKILL the logger mid-run: the file still loads, with the ticks before the kill.
#[test]
fn killed_logger_leaves_a_readable_file() {
    let port = fleet::launcher::free_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let rrd = tmp("killed.rrd");
    let mut sim = Command::new(binary("fleet"))
        .arg("run")
        .arg(repo().join("scenarios/circle8.toml"))
        .args([
            "--fleet",
            "it-kill",
            "--realtime",
            "-l",
            &ep,
            "--wait-observers",
            "1",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut viewer = Command::new(binary("viewer"))
        .arg("--save")
        .arg(&rrd)
        .args(["--fleet", "it-kill", "-e", &ep, "--no-multicast-scouting"])
        .spawn()
        .unwrap();
    // Real time: ~10 ticks a second. Let it log a few seconds, then kill it.
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(4) {
        std::thread::sleep(Duration::from_millis(100));
    }
    viewer.kill().unwrap(); // SIGKILL
    viewer.wait().unwrap();
    let _ = sim.kill();
    let _ = sim.wait();
    let r = read_rrd(&rrd);
    let ticks: Vec<u64> = r["ticks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_u64().unwrap())
        .collect();
    assert!(ticks.len() >= 10, "only {} ticks survived", ticks.len());
    assert_eq!(
        ticks,
        (0..ticks.len() as u64).collect::<Vec<_>>(),
        "the ticks before the kill, in order, none missing"
    );
    assert!(r["robots_per_tick"]
        .as_object()
        .unwrap()
        .values()
        .all(|n| n.as_u64() == Some(8)));
    // Real time: the clock's stretch of every tick is in the recording, the first tick's the
    // most (nothing measured yet), then what the cycles ask for, never under the least.
    let stretch = r["stretch_ms"].as_object().unwrap();
    assert!(stretch.len() >= ticks.len() - 1, "{stretch:?}");
    assert_eq!(stretch["0"].as_f64(), Some(2000.0), "{stretch:?}");
    assert!(
        stretch.values().all(|v| v.as_f64().unwrap() >= 300.0),
        "{stretch:?}"
    );
}
