//! A long real-time run with flat memory: depot8 (8 robots) embedded in this process, on the wall
//! clock, kept busy by an operator session that sends every robot a new goal every 20 s, for
//! MINUTES minutes (default 60). Samples this process's resident memory (simulator, agents and
//! their Zenoh sessions all live in it) every 10 s and prints a table per 5 minutes, the growth
//! after the first 5 minutes, and the run's summary.
//!
//! `cargo bench -p fleet --bench long_run --profile dev [-- MINUTES]`

use common::keys::Keys;
use common::zenoh_args::{open, ZenohArgs};
use common::{RunEnd, Scenario};
use fleet::launcher::{free_port, run_embedded, RunOptions};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// This process's resident set, kB (`VmRSS` in /proc/self/status).
fn rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    let minutes: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(60.0);
    let path = fleet_root().join("scenarios/depot8.toml");
    let mut scenario = Scenario::load(&path).expect("scenarios/depot8.toml");
    scenario.max_time = minutes * 60.0;
    let ep = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let fleet = format!("long-run-{}", std::process::id());
    let mut opts = RunOptions::new(&fleet, ZenohArgs::loopback(vec![ep.clone()], vec![]));
    opts.realtime = true;
    opts.until = RunEnd::MaxTime;
    opts.startup_timeout = Duration::from_secs(60);

    let samples: Arc<Mutex<Vec<(f64, u64, u64)>>> = Arc::default();
    let started = Instant::now();
    let goals_sent = Arc::new(std::sync::atomic::AtomicU64::new(0));
    // The sampler: every 10 s, (elapsed s, RSS kB, goals sent so far).
    let sampler = {
        let (samples, sent) = (samples.clone(), goals_sent.clone());
        tokio::spawn(async move {
            loop {
                let n = sent.load(std::sync::atomic::Ordering::Relaxed);
                samples
                    .lock()
                    .unwrap()
                    .push((started.elapsed().as_secs_f64(), rss_kb(), n));
                tokio::time::sleep(Duration::from_secs(10)).await;
            }
        })
    };
    // The operator: a new random goal for every robot every 20 s.
    let operator = {
        let (ep, keys, ids, arena) = (
            ep.clone(),
            Keys::new(&fleet),
            scenario.ids(),
            scenario.arena,
        );
        let sent = goals_sent.clone();
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_secs(3)).await;
            let z = open(&ZenohArgs::loopback(vec![], vec![ep])).await.unwrap();
            // xorshift64: reproducible goals without another dependency.
            let mut state = 0x9E37_79B9_7F4A_7C15u64;
            let mut uniform = |lo: f64, hi: f64| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                lo + (hi - lo) * (state >> 11) as f64 / (1u64 << 53) as f64
            };
            loop {
                for &id in &ids {
                    let x = uniform(arena.min[0] + 0.4, arena.max[0] - 0.4);
                    let y = uniform(arena.min[1] + 0.4, arena.max[1] - 0.4);
                    let goal = serde_json::json!({ "x": x, "y": y }).to_string();
                    if z.put(keys.goal(id), goal).await.is_ok() {
                        sent.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
                tokio::time::sleep(Duration::from_secs(20)).await;
            }
        })
    };
    let (summary, _) = run_embedded(&scenario, &opts).await.expect("the run");
    sampler.abort();
    operator.abort();
    let samples = samples.lock().unwrap().clone();

    println!(
        "\ndepot8, real time, {minutes} min simulated, a new goal for every robot every 20 s \
         (embedded: simulator, 8 agents, their Zenoh sessions in this process)"
    );
    println!("{:>8} {:>10} {:>11}", "minute", "RSS MB", "goals sent");
    let mut next = 0.0;
    for &(t, kb, n) in &samples {
        if t >= next {
            println!("{:>8.1} {:>10.1} {:>11}", t / 60.0, kb as f64 / 1024.0, n);
            next += 300.0;
        }
    }
    let at = |t: f64| {
        samples
            .iter()
            .find(|s| s.0 >= t)
            .or(samples.last())
            .map_or(0, |s| s.1)
    };
    let (early, last) = (at(300.0), samples.last().map_or(0, |s| s.1));
    let peak = samples.iter().map(|s| s.1).max().unwrap_or(0);
    println!(
        "RSS after 5 min {:.1} MB, at the end {:.1} MB ({:+.1} %), peak {:.1} MB; wall {:.0} s",
        early as f64 / 1024.0,
        last as f64 / 1024.0,
        100.0 * (last as f64 - early as f64) / early.max(1) as f64,
        peak as f64 / 1024.0,
        started.elapsed().as_secs_f64()
    );
    let goals: u32 = summary.per_agent.iter().map(|a| a.goals_reached).sum();
    println!(
        "ticks {}  goals reached {goals}  collisions {}  min distance {:.3} m  late commands {}  \
         stretched ticks {} (+{:.1} s)  barrier timeouts {}",
        summary.ticks,
        summary.collisions,
        summary.min_distance,
        summary.late_commands,
        summary.stretched_ticks,
        summary.stretch_s,
        summary.barrier_timeouts
    );
}

/// The workspace root (benches run with the package directory as the working directory).
fn fleet_root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}
