//! One local QP (T = 20), built and solved, with 0, 2 and 4 active neighbours.
//!
//! `cargo bench -p agent --bench qp_solve` runs criterion, then prints two tables: a whole cycle
//! with each solver setting (p50 / p99 over 2000 timed cycles per case, Riccati against
//! Clarabel), and the QP alone over 20 consecutive cycles, solved by Clarabel cold (a new solver
//! each time) and warm (one kept and updated in place) and by the structured Riccati method
//! (`agent::riccati`, reading the QP as stages included), with the iteration counts, all in the
//! same process.

use agent::{Controller, Neighbour, Observation};
use common::model::rollout_midpoint;
use common::scenario::{AgentSpec, Arena};
use common::{MpcSettings, QpSolver};
use criterion::{criterion_group, Criterion};
use std::time::Instant;

/// A robot heading for a goal 2 m away, with `n` neighbours on crossing courses within
/// `d_activate`, after 10 warm-up cycles (so the nominal is a real previous plan).
fn case(n: usize, solver: QpSolver) -> (Controller, [f64; 3], Vec<Neighbour>) {
    let arena = Arena {
        min: [-3.0, -3.0],
        max: [3.0, 3.0],
    };
    let spec = AgentSpec {
        id: 0,
        start: [-1.0, 0.0, 0.0],
        route: vec![[1.0, 0.0]],
    };
    let settings = MpcSettings {
        solver,
        ..Default::default()
    };
    let mut c = Controller::new(&spec, settings, 0.1, arena, 0.105);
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
                id: k as u32 + 1,
                poses: rollout_midpoint(&start, &[[0.15, 0.0]; 20], 0.1),
                ..Default::default()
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
        let (c, pose, nbrs) = case(n, QpSolver::Riccati);
        g.bench_function(format!("{n}_neighbours"), |b| {
            b.iter(|| solve_once(&c, pose, &nbrs))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);

/// The QPs of 20 consecutive cycles of case `n` (the robot stepping, the neighbours moving on).
fn cycle_sequence(n: usize) -> Vec<agent::formulation::LocalQp> {
    let (mut c, mut pose, nbrs) = case(n, QpSolver::Clarabel);
    let mut qps = Vec::new();
    for i in 0..20u64 {
        let moved: Vec<Neighbour> = nbrs
            .iter()
            .map(|nb| {
                let far = rollout_midpoint(&nb.poses[0], &[[0.15, 0.0]; 40], 0.1);
                Neighbour {
                    poses: far[i as usize..i as usize + 21].to_vec(),
                    ..nb.clone()
                }
            })
            .collect();
        let obs = Observation {
            tick: 10 + i,
            pose,
            neighbours: &moved,
        };
        if let Some(q) = c.build_qp(&obs) {
            qps.push(q);
        }
        let out = c.step(&obs);
        pose = common::model::step_exact(&pose, &[out.cmd.v, out.cmd.omega], 0.1);
    }
    qps
}

fn percentiles(mut t: Vec<f64>) -> (f64, f64, f64) {
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let p = |q: f64| t[((q * t.len() as f64).ceil() as usize).clamp(1, t.len()) - 1];
    (p(0.5), p(0.99), t[t.len() - 1])
}

fn timed<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let s = Instant::now();
    let out = std::hint::black_box(f());
    (out, s.elapsed().as_secs_f64() * 1e6)
}

fn percentile_table() {
    println!(
        "\none controller cycle (build + solve + filter), T = 20, per solver setting (2000 per row; \
         Clarabel cold: the cycle runs on a clone, whose solver cache starts empty)"
    );
    println!(
        "{:>11} {:>7} {:>5} {:>13} {:>13} {:>14} {:>14} {:>15}",
        "neighbours",
        "active",
        "rows",
        "riccati p50",
        "riccati p99",
        "clarabel p50",
        "clarabel p99",
        "riccati/clarabel"
    );
    for n in [0, 2, 4] {
        let mut cells = vec![];
        let mut active = 0;
        let mut rows = 0;
        for solver in [QpSolver::Riccati, QpSolver::Clarabel] {
            let (c, pose, nbrs) = case(n, solver);
            active = solve_once(&c, pose, &nbrs);
            rows = c
                .build_qp(&Observation {
                    tick: 10,
                    pose,
                    neighbours: &nbrs,
                })
                .map_or(0, |q| q.qp.m());
            let t: Vec<f64> = (0..2000)
                .map(|_| timed(|| solve_once(&c, pose, &nbrs)).1)
                .collect();
            let (p50, p99, _) = percentiles(t);
            cells.push((p50, p99));
        }
        println!(
            "{:>11} {:>7} {:>5} {:>13.0} {:>13.0} {:>14.0} {:>14.0} {:>15.2}",
            n,
            active,
            rows,
            cells[0].0,
            cells[0].1,
            cells[1].0,
            cells[1].1,
            cells[0].0 / cells[1].0
        );
    }
    println!(
        "\nthe QP alone, 20 consecutive cycles x 100 (2000 solves per row): a new Clarabel solver \
         each time (cold), one kept and updated in place (warm, qp::SolverCache), and the \
         structured Riccati method (agent::riccati, stage form read from the QP included)"
    );
    println!(
        "{:>11} {:>5} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>11} {:>8} {:>9} {:>9} {:>12}",
        "neighbours",
        "rows",
        "iters",
        "build p50",
        "cold p50",
        "cold p99",
        "warm p50",
        "warm p99",
        "reused",
        "warm/cold",
        "r iters",
        "ricc p50",
        "ricc p99",
        "ricc/warm"
    );
    for n in [0, 2, 4] {
        let qps = cycle_sequence(n);
        let mut cache = agent::qp::SolverCache::default();
        let (mut build, mut cold, mut warm, mut iters) = (vec![], vec![], vec![], vec![]);
        let (mut ricc, mut ricc_iters) = (vec![], vec![]);
        let (c, pose, nbrs) = case(n, QpSolver::Clarabel);
        let obs = Observation {
            tick: 10,
            pose,
            neighbours: &nbrs,
        };
        for round in 0..100 {
            build.push(timed(|| c.build_qp(&obs)).1);
            for l in &qps {
                let (sol, us) = timed(|| l.qp.solve_with(false, 100));
                cold.push(us);
                let (w, us) = timed(|| cache.solve(&l.qp, 100));
                warm.push(us);
                let (r, us) =
                    timed(|| agent::riccati::StagedQp::from_qp(&l.qp).map(|s| s.solve(100)));
                ricc.push(us);
                if round == 0 {
                    iters.push(sol.map_or(0, |s| s.iterations));
                    assert!(w.is_some());
                    let r = r.expect("stage form");
                    assert_eq!(r.status, clarabel::solver::SolverStatus::Solved);
                    ricc_iters.push(r.iterations);
                }
            }
        }
        iters.sort_unstable();
        ricc_iters.sort_unstable();
        let (r50, r99, _) = percentiles(ricc);
        let rows = qps.iter().map(|l| l.qp.m()).max().unwrap_or(0);
        let (b50, _, _) = percentiles(build);
        let (c50, c99, _) = percentiles(cold);
        let (w50, w99, _) = percentiles(warm);
        let reused = cache.reused as f64 / (cache.reused + cache.set_up).max(1) as f64;
        println!(
            "{:>11} {:>5} {:>6} {:>9.0} {:>9.0} {:>9.0} {:>9.0} {:>9.0} {:>8.0}% {:>11.2} {:>8} {:>9.0} {:>9.0} {:>12.2}",
            n,
            rows,
            format!("{}-{}", iters[0], iters[iters.len() - 1]),
            b50,
            c50,
            c99,
            w50,
            w99,
            100.0 * reused,
            w50 / c50,
            format!("{}-{}", ricc_iters[0], ricc_iters[ricc_iters.len() - 1]),
            r50,
            r99,
            r50 / w50
        );
    }
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    percentile_table();
}
