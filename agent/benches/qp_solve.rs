//! One local QP (T = 20), built and solved with Clarabel, with 0, 2 and 4 active neighbours.
//!
//! `cargo bench -p agent --bench qp_solve` runs criterion, then prints a table of p50 / p99 / max
//! over 2000 timed solves per case, with the ratio to the 0-neighbour case measured in the same
//! process.

use agent::{Controller, Neighbour, Observation};
use common::model::rollout_midpoint;
use common::scenario::{AgentSpec, Arena};
use common::MpcSettings;
use criterion::{criterion_group, Criterion};
use std::time::Instant;

/// A robot heading for a goal 2 m away, with `n` neighbours on crossing courses within
/// `d_activate`, after 10 warm-up cycles (so the nominal is a real previous plan).
fn case(n: usize) -> (Controller, [f64; 3], Vec<Neighbour>) {
    let arena = Arena {
        min: [-3.0, -3.0],
        max: [3.0, 3.0],
    };
    let spec = AgentSpec {
        id: 0,
        start: [-1.0, 0.0, 0.0],
        route: vec![[1.0, 0.0]],
    };
    let mut c = Controller::new(&spec, MpcSettings::default(), 0.1, arena, 0.105);
    let nbrs: Vec<Neighbour> = (0..n)
        .map(|k| {
            let a = std::f64::consts::PI * (0.5 + k as f64) / n.max(1) as f64
                * if k % 2 == 0 { 1.0 } else { -1.0 };
            let start = [
                -0.4 + 0.7 * a.cos(),
                0.7 * a.sin(),
                a + std::f64::consts::PI,
            ];
            Neighbour {
                en_route: false,
                id: k as u32 + 1,
                poses: rollout_midpoint(&start, &[[0.15, 0.0]; 20], 0.1),
            }
        })
        .collect();
    let mut pose = spec.start;
    for tick in 0..10 {
        let out = c.step(&Observation {
            tick,
            pose,
            neighbours: &[],
        });
        pose = common::model::step_exact(&pose, &[out.cmd.v, out.cmd.omega], 0.1);
    }
    (c, pose, nbrs)
}

fn solve_once(c: &Controller, pose: [f64; 3], nbrs: &[Neighbour]) -> usize {
    let mut c = c.clone();
    let out = c.step(&Observation {
        tick: 10,
        pose,
        neighbours: nbrs,
    });
    out.plan.active.len()
}

fn bench(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("qp_solve_T20");
    for n in [0, 2, 4] {
        let (c, pose, nbrs) = case(n);
        g.bench_function(format!("{n}_neighbours"), |b| {
            b.iter(|| solve_once(&c, pose, &nbrs))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);

fn percentile_table() {
    println!("\none QP build + solve, T = 20 (2000 solves per row, same process)");
    println!(
        "{:>11} {:>7} {:>5} {:>9} {:>9} {:>9} {:>10}",
        "neighbours", "active", "rows", "p50 us", "p99 us", "max us", "p50 ratio"
    );
    let mut base = None;
    for n in [0, 2, 4] {
        let (c, pose, nbrs) = case(n);
        let active = solve_once(&c, pose, &nbrs);
        let rows = c
            .build_qp(&Observation {
                tick: 10,
                pose,
                neighbours: &nbrs,
            })
            .map_or(0, |q| q.qp.m());
        let mut t: Vec<f64> = (0..2000)
            .map(|_| {
                let s = Instant::now();
                std::hint::black_box(solve_once(&c, pose, &nbrs));
                s.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let p = |q: f64| t[((q * t.len() as f64).ceil() as usize).clamp(1, t.len()) - 1];
        let p50 = p(0.5);
        let b = *base.get_or_insert(p50);
        println!(
            "{:>11} {:>7} {:>5} {:>9.0} {:>9.0} {:>9.0} {:>10.2}",
            n,
            active,
            rows,
            p50,
            p(0.99),
            t[t.len() - 1],
            p50 / b
        );
    }
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    percentile_table();
}
