use agent::{Controller, Neighbour, Observation};
use clarabel::solver::*;
use common::model::rollout_midpoint;
use common::scenario::{AgentSpec, Arena};
use common::MpcSettings;
use std::time::Instant;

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
fn med(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}
fn main() {
    for n in [0, 2, 4] {
        let (c, pose, nbrs) = case(n);
        let obs = Observation {
            tick: 10,
            pose,
            neighbours: &nbrs,
        };
        let mut tb = vec![];
        let mut tn = vec![];
        let mut ts = vec![];
        let mut tstep = vec![];
        let mut tu = vec![];
        let mut iters = 0;
        let mut m = 0;
        let tol: f64 = std::env::var("TOL")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(1e-8);
        let settings = || {
            DefaultSettingsBuilder::default()
                .verbose(false)
                .iterative_refinement_enable(false)
                .tol_gap_abs(tol)
                .tol_gap_rel(tol)
                .tol_feas(tol)
                .build()
                .unwrap()
        };
        let q0 = c.build_qp(&obs).unwrap().qp;
        let mut warm = DefaultSolver::new(
            &q0.p_csc(),
            &q0.q,
            &q0.a_csc(),
            &q0.b,
            &q0.cones(),
            settings(),
        )
        .unwrap();
        for _ in 0..500 {
            let s = Instant::now();
            let l = c.build_qp(&obs).unwrap();
            tb.push(s.elapsed().as_secs_f64() * 1e6);
            let s = Instant::now();
            let (p, a) = (l.qp.p_csc(), l.qp.a_csc());
            let mut solver =
                DefaultSolver::new(&p, &l.qp.q, &a, &l.qp.b, &l.qp.cones(), settings()).unwrap();
            tn.push(s.elapsed().as_secs_f64() * 1e6);
            let s = Instant::now();
            solver.solve();
            ts.push(s.elapsed().as_secs_f64() * 1e6);
            iters = solver.solution.iterations;
            m = l.qp.m();
            let s = Instant::now();
            warm.update_data(&p.nzval, &l.qp.q, &a.nzval, &l.qp.b)
                .unwrap();
            warm.solve();
            tu.push(s.elapsed().as_secs_f64() * 1e6);
            let v = l.qp.max_violation(&warm.solution.x);
            let v2 = l.qp.max_violation(&solver.solution.x);
            let du: f64 = warm
                .solution
                .x
                .iter()
                .zip(&solver.solution.x)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if tb.len() == 1 {
                println!(
                    "  viol warm {v:.1e} cold {v2:.1e} |dz| {du:.1e} iters warm {} cold {}",
                    warm.solution.iterations, solver.solution.iterations
                );
            }
            let mut cc = c.clone();
            let s = Instant::now();
            cc.step(&obs);
            tstep.push(s.elapsed().as_secs_f64() * 1e6);
        }
        println!("n={n} m={m} iters={iters} build {:.0} new {:.0} solve {:.0} update+solve {:.0} step {:.0}", med(tb), med(tn), med(ts), med(tu), med(tstep));
    }
}
