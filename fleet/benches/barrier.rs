//! The sequence barrier on a real Zenoh mesh (embedded fleet: one process, one session per role,
//! loopback TCP). `cargo bench -p fleet --bench barrier` prints, for N = 4 and N = 16 robots on an
//! antipodal circle in lockstep:
//! * hop: from a plan's publication to its successor's solve start (p50 / p99), the time the
//!   barrier adds per agent in the sequence;
//! * wall time per simulated second and the real-time factor.
//!
//! An observer session subscribes to the plans and is waited for before the first tick.

use common::messages::PlanMsg;
use common::metrics::percentile;
use common::zenoh_args::{open, ZenohArgs};
use common::Scenario;
use fleet::launcher::{free_port, run_embedded, RunOptions};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// `(tick, id) -> (solve_started_us, published_us, barrier_wait_us)`.
type PlanTimes = BTreeMap<(u64, u32), (u64, u64, u64)>;

fn circle(n: usize, radius: f64, max_time: f64) -> Scenario {
    let text = format!("name = 'circle{n}'\nmax_time = {max_time}\narena = {{ min = [-4, -4], max = [4, 4] }}\n[circle]\nn = {n}\nradius = {radius}\n");
    Scenario::parse(&text, "bench", "bench").unwrap()
}

async fn measure(s: &Scenario) -> (Vec<u64>, Vec<u64>, f64, f64) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let fleet = format!("bench-{}", s.agents.len());
    let mut opts = RunOptions::new(&fleet, ZenohArgs::loopback(vec![endpoint.clone()], vec![]));
    opts.wait_observers = 1;
    let plans: Arc<Mutex<PlanTimes>> = Arc::default();
    let p2 = plans.clone();
    let (fleet2, ep2) = (fleet.clone(), endpoint.clone());
    let observer = tokio::spawn(async move {
        let z = open(&ZenohArgs::loopback(vec![], vec![ep2])).await.unwrap();
        let _sub = z
            .declare_subscriber(format!("dmpc/{fleet2}/agent/*/plan"))
            .callback(move |s| {
                if let Ok(p) = serde_json::from_slice::<PlanMsg>(&s.payload().to_bytes()) {
                    p2.lock().unwrap().insert(
                        (p.tick, p.id),
                        (
                            p.solve_started_unix_us,
                            p.published_unix_us,
                            p.barrier_wait_us,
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
    let (mut hops, mut waits) = (Vec::new(), Vec::new());
    for tick in 0..sum.ticks {
        for w in ids.windows(2) {
            if let (Some(pred), Some(succ)) = (plans.get(&(tick, w[0])), plans.get(&(tick, w[1]))) {
                hops.push(succ.0.saturating_sub(pred.1));
                waits.push(succ.2);
            }
        }
    }
    let sim_s = sum.ticks as f64 * s.dt;
    (hops, waits, sum.wall_s / sim_s, sim_s)
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    println!("sequence barrier, embedded fleet on loopback TCP, lockstep (cargo bench -p fleet --bench barrier)");
    println!(
        "{:>3} {:>8} {:>9} {:>9} {:>13} {:>14} {:>11}",
        "N", "sim_s", "hop p50", "hop p99", "barrier p50", "wall/sim s", "x realtime"
    );
    for (n, radius) in [(4usize, 1.6), (16, 3.2)] {
        let s = circle(n, radius, 20.0);
        let (hops, waits, per_sim_s, sim_s) = rt.block_on(measure(&s));
        println!(
            "{:>3} {:>8.1} {:>6} us {:>6} us {:>10} us {:>12.3} s {:>11.1}",
            n,
            sim_s,
            percentile(&hops, 50.0),
            percentile(&hops, 99.0),
            percentile(&waits, 50.0),
            per_sim_s,
            1.0 / per_sim_s
        );
    }
}
