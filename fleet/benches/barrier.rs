//! The sequence barrier on a real Zenoh mesh (embedded fleet: one process, loopback TCP).
//! `cargo bench -p fleet --bench barrier --profile dev [-- SIM_SECONDS [N,N,..]]` prints, for N =
//! 4, 16, 32, 64 robots (or the Ns given) on an antipodal circle (0.55 m spacing) in lockstep, three runs side by side:
//! the paper's sequential ring and coloured rounds with one session per agent (robots on
//! separate machines), and the sequential ring with every agent on one shared session (one host
//! serving the whole fleet; the simulator keeps its own session, across TCP):
//! * rounds per cycle at tick 0 (sequential: N);
//! * hop (sequential): from a plan's publication to its successor's solve start (p50 / p99), the
//!   time the barrier adds per agent in the sequence;
//! * wait: what an agent waited before it could solve (the predecessor's plan, or the earlier
//!   rounds' plans), p50;
//! * plans received per agent per tick (an agent subscribes to its neighbours' plan keys only)
//!   and plan bytes published per tick;
//! * wall time per simulated second and the real-time factor;
//! * then, for the sequential runs, where a tick's wall time goes: the agents' solves, the hops
//!   between them and the turnaround through the simulator, summed along the ring.
//!
//! An observer session subscribes to the plans and is waited for before the first tick.

use common::messages::PlanMsg;
use common::metrics::percentile;
use common::zenoh_args::{open, ZenohArgs};
use common::Scenario;
use fleet::launcher::{free_port, run_embedded, RunOptions};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// `(tick, id) -> (solve_started_us, published_us, barrier_wait_us, payload bytes)`.
type PlanTimes = BTreeMap<(u64, u32), (u64, u64, u64, usize)>;

/// One run's figures.
struct Measured {
    hops: Vec<u64>,
    waits: Vec<u64>,
    wall_per_sim_s: f64,
    sim_s: f64,
    bytes_per_tick: f64,
    /// Plans the agents' subscriptions delivered, per agent per tick.
    received_per_agent_tick: f64,
    success: bool,
    /// Sequential only: a tick's critical path, per tick (ms, medians over ticks): the agents'
    /// solve-to-publication times summed, the hops summed, and the turnaround from the last
    /// agent's publication to the first agent's solve start of the next tick (its command to the
    /// simulator, the world step, the next tick to every agent).
    path_ms: Option<[f64; 3]>,
}

fn circle(n: usize, max_time: f64, schedule: common::Schedule) -> Scenario {
    let radius = (0.55 * n as f64 / std::f64::consts::TAU).max(1.2);
    let half = radius + 0.8;
    let text = format!("name = 'circle{n}'\nmax_time = {max_time}\narena = {{ min = [-{half}, -{half}], max = [{half}, {half}] }}\n[circle]\nn = {n}\nradius = {radius}\n");
    let mut s = Scenario::parse(&text, "bench", "bench").unwrap();
    s.controller.schedule = schedule;
    s
}

/// Rounds of the solve order at tick 0.
fn rounds(s: &Scenario) -> usize {
    let positions: Vec<(u32, [f64; 2])> = s
        .agents
        .iter()
        .map(|a| (a.id, [a.start[0], a.start[1]]))
        .collect();
    agent::neighbours::SolveOrder::new(
        s.controller.schedule,
        s.controller.neighbours,
        &s.ids(),
        &positions,
        s.controller.neighbour_radius,
    )
    .rounds()
}

async fn measure(s: &Scenario, agents_per_session: usize) -> Measured {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let fleet = format!(
        "bench-{}-{}-{agents_per_session}",
        s.agents.len(),
        s.controller.schedule
    );
    let mut opts = RunOptions::new(&fleet, ZenohArgs::loopback(vec![endpoint.clone()], vec![]));
    opts.wait_observers = 1;
    opts.agents_per_session = agents_per_session;
    let plans: Arc<Mutex<PlanTimes>> = Arc::default();
    let p2 = plans.clone();
    let (fleet2, ep2) = (fleet.clone(), endpoint.clone());
    let observer = tokio::spawn(async move {
        let z = open(&ZenohArgs::loopback(vec![], vec![ep2])).await.unwrap();
        let _sub = z
            .declare_subscriber(format!("dmpc/{fleet2}/agent/*/plan"))
            .callback(move |s| {
                let bytes = s.payload().to_bytes();
                if let Ok(p) = serde_json::from_slice::<PlanMsg>(&bytes) {
                    p2.lock().unwrap().insert(
                        (p.tick, p.id),
                        (
                            p.solve_started_unix_us,
                            p.published_unix_us,
                            p.barrier_wait_us,
                            bytes.len(),
                        ),
                    );
                }
            })
            .await
            .unwrap();
        let _t = z
            .liveliness()
            .declare_token(format!("dmpc/{fleet2}/alive/observer/bench"))
            .await
            .unwrap();
        tokio::time::sleep(std::time::Duration::from_secs(600)).await;
    });
    let (sum, _) = run_embedded(s, &opts).await.unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    observer.abort();
    let plans = plans.lock().unwrap();
    let ids = s.ids();
    let mut hops = Vec::new();
    if s.controller.schedule == common::Schedule::Sequential {
        for tick in 0..sum.ticks {
            for w in ids.windows(2) {
                if let (Some(pred), Some(succ)) =
                    (plans.get(&(tick, w[0])), plans.get(&(tick, w[1])))
                {
                    hops.push(succ.0.saturating_sub(pred.1));
                }
            }
        }
    }
    let path_ms = (s.controller.schedule == common::Schedule::Sequential).then(|| {
        let (mut solving, mut hopping, mut turnaround) = (Vec::new(), Vec::new(), Vec::new());
        for tick in 0..sum.ticks {
            let row: Option<Vec<_>> = ids.iter().map(|&i| plans.get(&(tick, i))).collect();
            let Some(row) = row else { continue };
            solving.push(row.iter().map(|p| p.1.saturating_sub(p.0)).sum::<u64>());
            hopping.push(
                row.windows(2)
                    .map(|w| w[1].0.saturating_sub(w[0].1))
                    .sum::<u64>(),
            );
            if let Some(next) = plans.get(&(tick + 1, ids[0])) {
                turnaround.push(next.0.saturating_sub(row.last().unwrap().1));
            }
        }
        [solving, hopping, turnaround].map(|v| percentile(&v, 50.0) as f64 / 1000.0)
    });
    let waits: Vec<u64> = plans.values().map(|p| p.2).collect();
    let bytes: usize = plans.values().map(|p| p.3).sum();
    let sim_s = sum.ticks as f64 * s.dt;
    Measured {
        hops,
        waits,
        wall_per_sim_s: sum.wall_s / sim_s,
        sim_s,
        bytes_per_tick: bytes as f64 / sum.ticks.max(1) as f64,
        received_per_agent_tick: sum.plans_received as f64
            / (sum.ticks.max(1) * s.agents.len() as u64) as f64,
        success: sum.collisions == 0,
        path_ms,
    }
}

fn main() {
    // `-- SIM_SECONDS [N,N,..]`: arguments cargo adds (`--bench`) are skipped.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let sim_s: f64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(20.0);
    let sizes: Vec<usize> = args
        .get(1)
        .map(|a| a.split(',').filter_map(|n| n.parse().ok()).collect())
        .unwrap_or_else(|| vec![4, 16, 32, 64]);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    println!(
        "barrier and rounds, embedded fleet on loopback TCP, lockstep, {sim_s} s simulated \
         (cargo bench -p fleet --bench barrier --profile dev)"
    );
    println!(
        "{:>3} {:>10} {:>9} {:>6} {:>9} {:>9} {:>10} {:>10} {:>11} {:>11} {:>9} {:>6}",
        "N",
        "schedule",
        "sessions",
        "rounds",
        "hop p50",
        "hop p99",
        "wait p50",
        "plans/agt",
        "kB/tick",
        "wall/sim s",
        "x real",
        "safe"
    );
    let mut paths = Vec::new();
    for n in sizes {
        let mut base = None;
        let runs = [
            (common::Schedule::Sequential, 1),
            (common::Schedule::Coloured, 1),
            (common::Schedule::Sequential, n),
        ];
        for (schedule, agents_per_session) in runs {
            let s = circle(n, sim_s, schedule);
            let m = rt.block_on(measure(&s, agents_per_session));
            let sessions = if agents_per_session == 1 {
                "each"
            } else {
                "shared"
            };
            let speedup = base.map_or(String::new(), |b: f64| {
                format!(" ({:.2}x)", b / m.wall_per_sim_s)
            });
            base.get_or_insert(m.wall_per_sim_s);
            let hop = |q| {
                if m.hops.is_empty() {
                    "-".to_string()
                } else {
                    format!("{} us", percentile(&m.hops, q))
                }
            };
            println!(
                "{:>3} {:>10} {:>9} {:>6} {:>9} {:>9} {:>7} us {:>10.1} {:>11.1} {:>9.3} s {:>9.2}{} {:>6}",
                n,
                schedule.to_string(),
                sessions,
                rounds(&s),
                hop(50.0),
                hop(99.0),
                percentile(&m.waits, 50.0),
                m.received_per_agent_tick,
                m.bytes_per_tick / 1000.0,
                m.wall_per_sim_s,
                1.0 / m.wall_per_sim_s,
                speedup,
                m.success,
            );
            let _ = m.sim_s;
            let wall_per_tick_ms = m.wall_per_sim_s * s.dt * 1000.0;
            paths.extend(m.path_ms.map(|p| (n, sessions, p, wall_per_tick_ms)));
        }
    }
    println!(
        "\nsequential ring, one tick's critical path (medians over ticks, ms): the agents' solves \
         (solve start to publication, summed), the hops (summed), the turnaround (last plan to the \
         next tick's first solve)"
    );
    println!(
        "{:>3} {:>9} {:>9} {:>9} {:>11} {:>9} {:>13}",
        "N", "sessions", "solves", "hops", "turnaround", "sum", "wall per tick"
    );
    for (n, sessions, [solves, hops, turnaround], wall) in paths {
        println!(
            "{n:>3} {sessions:>9} {solves:>9.1} {hops:>9.1} {turnaround:>11.1} {:>9.1} {wall:>13.1}",
            solves + hops + turnaround
        );
    }
}
