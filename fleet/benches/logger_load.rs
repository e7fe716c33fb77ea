//! The logger under load: 64 robots at 10 Hz (lockstep), the fleet run twice in this process —
//! without a logger, then with the `viewer` binary recording to an `.rrd` file — reporting the
//! fleet's wall time both ways, their ratio, and the logger's peak RSS (VmHWM) and file size.
//!
//! `cargo bench --workspace --bench logger_load --profile dev [-- SIM_SECONDS]` (default 60 simulated seconds).

use agent::node::{run_agent, AgentOptions};
use common::zenoh_args::{open, ZenohArgs};
use common::Scenario;
use simulator::node::{run_simulator, SimOptions};
use std::process::{Command, Stdio};
use std::time::Duration;

fn scenario(sim_s: f64) -> Scenario {
    let text = format!("name = 'random64'\nmax_time = {sim_s}\narena = {{ min = [-6, -6], max = [6, 6] }}\n[random]\nn = 64\nseed = 5\nmin_separation = 0.8\n");
    Scenario::parse(&text, "bench", "bench").unwrap()
}

/// One lockstep run; with `log = true`, a viewer process records it. Returns (wall s, ticks,
/// viewer peak RSS in kB, file bytes).
async fn run(s: &Scenario, fleet: &str, log: bool) -> (f64, u64, Option<u64>, Option<u64>) {
    let ep = format!("tcp/127.0.0.1:{}", fleet::launcher::free_port().unwrap());
    let sim_session = open(&ZenohArgs::loopback(vec![ep.clone()], vec![]))
        .await
        .unwrap();
    let mut o = SimOptions::new(fleet);
    o.wait_observers = usize::from(log);
    o.startup_timeout = Duration::from_secs(60);
    let rrd = std::env::temp_dir().join(format!("logger-load-{}.rrd", std::process::id()));
    let mut viewer = log.then(|| {
        Command::new(fleet::launcher::sibling_binary("viewer").expect("viewer built"))
            .arg("--save")
            .arg(&rrd)
            .args(["--fleet", fleet, "-e", &ep, "--no-multicast-scouting"])
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    });
    let sim = tokio::spawn(run_simulator(sim_session, s.clone(), o));
    for id in s.ids() {
        let z = open(&ZenohArgs::loopback(vec![], vec![ep.clone()]))
            .await
            .unwrap();
        tokio::spawn(run_agent(z, AgentOptions::new(id, fleet)));
    }
    let (summary, _) = sim.await.unwrap().unwrap();
    let (mut rss, mut size) = (None, None);
    if let Some(v) = viewer.take() {
        let out = v.wait_with_output().unwrap();
        let text = String::from_utf8_lossy(&out.stderr);
        rss = text
            .split("peak RSS ")
            .nth(1)
            .and_then(|t| t.split_whitespace().next())
            .and_then(|n| n.parse().ok());
        size = std::fs::metadata(&rrd).ok().map(|m| m.len());
        let _ = std::fs::remove_file(&rrd);
    }
    (summary.wall_s, summary.ticks, rss, size)
}

fn main() {
    let sim_s: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(60.0);
    let s = scenario(sim_s);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let (wall_off, ticks, _, _) = rt.block_on(run(&s, "load-off", false));
    let (wall_on, ticks_on, rss, size) = rt.block_on(run(&s, "load-on", true));
    println!(
        "\n64 robots, lockstep, {sim_s} simulated s (cargo bench --workspace --bench logger_load --profile dev)"
    );
    println!(
        "{:>14} {:>8} {:>10} {:>16} {:>12}",
        "logger", "ticks", "wall s", "viewer peak RSS", "file"
    );
    println!(
        "{:>14} {:>8} {:>10.2} {:>16} {:>12}",
        "off", ticks, wall_off, "-", "-"
    );
    println!(
        "{:>14} {:>8} {:>10.2} {:>13} MB {:>9.1} MB",
        "viewer --save",
        ticks_on,
        wall_on,
        rss.map_or("?".into(), |k| format!("{:.1}", k as f64 / 1024.0)),
        size.unwrap_or(0) as f64 / 1e6
    );
    println!("wall ratio with/without logger: {:.3}", wall_on / wall_off);
}
