//! The structured (Riccati) interior-point solver against Clarabel on the QPs the controllers
//! really solve: every agent's QP of every cycle of two reference runs (an 8-robot antipodal
//! circle, a dense random scene), each solved by both.
//!
//! Some of these QPs are ill-posed on purpose: a collision row capped at the nominal's own value
//! (what keeps the QP feasible, `agent::collision`) leaves a feasible set that is a sliver, on
//! which a 1e-8 violation — what any interior-point method stops at — is worth 1e-3 of the
//! objective. Two correct solvers then differ by as much as relaxing the rows by 1e-7 moves
//! Clarabel's own optimum; that is the tolerance used for them, and they are counted.

use agent::qp::QpProblem;
use agent::riccati::StagedQp;
use clarabel::solver::SolverStatus;
use fleet::bench::{circle, random};
use fleet::reference::ReferenceLoop;

#[derive(Default, Debug)]
struct Tally {
    qps: usize,
    /// Riccati did not finish (the controller then asks Clarabel).
    not_finished: usize,
    /// QPs whose optimum moves by more than 1e-6 (relative) when the rows are relaxed by 1e-7.
    ill_posed: usize,
    /// Of those, Riccati's answers that stopped at `AlmostSolved` (1e-6).
    almost: usize,
    worst_objective: f64,
    worst_input: f64,
    worst_violation: f64,
    iterations: Vec<u32>,
    /// Cycles in which the controllers themselves handed the QP to Clarabel, of all cycles.
    declined: u64,
    cycles: u64,
}

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / (1.0 + b.abs())
}

fn check(qp: &QpProblem, t: &mut Tally) {
    let staged = StagedQp::from_qp(qp).expect("the convex modes' QP is in stage form");
    let ours = staged.solve(100);
    let theirs = qp.solve_refined().expect("clarabel takes the data");
    t.qps += 1;
    if !matches!(
        ours.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    ) {
        t.not_finished += 1;
        return;
    }
    t.iterations.push(ours.iterations);
    let violation = qp.max_violation(&ours.z);
    t.worst_violation = t.worst_violation.max(violation);
    assert!(
        violation < 1e-7,
        "riccati's answer violates a row by {violation}"
    );
    if theirs.status != SolverStatus::Solved {
        return;
    }
    let gap = relative(ours.objective, theirs.objective);
    if gap <= 1e-6 {
        t.worst_objective = t.worst_objective.max(gap);
        let u = qp.layout.u.clone();
        let du = ours.z[u.clone()]
            .iter()
            .zip(&theirs.z[u])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        t.worst_input = t.worst_input.max(du);
        return;
    }
    let mut relaxed = qp.clone();
    for b in &mut relaxed.b[qp.n_eq..] {
        *b += 1e-7;
    }
    let sensitivity = relative(relaxed.solve_refined().unwrap().objective, theirs.objective);
    // `AlmostSolved` stopped with residuals within 1e-6, a hundred times Clarabel's 1e-8, so
    // its objective may be off by a hundred times as much (seen once: 7.2e-5 apart against a
    // sensitivity of 1.2e-5, after 62 iterations — past the controller's cap of 50, where the
    // controller would have asked Clarabel). Such answers are counted, and must stay rare.
    let allowance = if ours.status == SolverStatus::AlmostSolved {
        t.almost += 1;
        100.0
    } else {
        1.0
    };
    assert!(
        gap <= allowance * (2.0 * sensitivity + 1e-6),
        "riccati {:?} after {} iterations: {} against clarabel {}: {gap:.2e} apart, the QP's sensitivity {sensitivity:.2e}",
        ours.status,
        ours.iterations,
        ours.objective,
        theirs.objective
    );
    t.ill_posed += 1;
}

fn compare(scenario: &common::scenario::Scenario, ticks: usize, t: &mut Tally) {
    let mut r = ReferenceLoop::new(scenario);
    for c in &mut r.controllers {
        c.keep_last_qp(true);
    }
    for _ in 0..ticks {
        if r.world.done() {
            break;
        }
        r.step();
        for c in &r.controllers {
            if let Some((local, _)) = c.last_qp() {
                check(&local.qp, t);
            }
        }
    }
    for c in &r.controllers {
        t.declined += c.riccati_declined();
        t.cycles += c.cycle();
    }
}

#[test]
fn riccati_answers_as_clarabel_on_the_controllers_qps() {
    let mut t = Tally::default();
    compare(&circle(8), 150, &mut t);
    compare(&random(8, 0.5, 11), 150, &mut t);
    compare(&random(8, 0.5, 12), 150, &mut t);
    let mut it = t.iterations.clone();
    it.sort();
    println!(
        "{} QPs: {} not finished, {} ill-posed ({} almost solved); iterations median {} max {}, over {} in {}; \
         well-posed: worst objective (relative) {:.1e}, worst input {:.1e}; worst violation {:.1e}",
        t.qps,
        t.not_finished,
        t.ill_posed,
        t.almost,
        it[it.len() / 2],
        it[it.len() - 1],
        StagedQp::ITERATION_CAP,
        it.iter().filter(|&&i| i > StagedQp::ITERATION_CAP).count(),
        t.worst_objective,
        t.worst_input,
        t.worst_violation
    );
    assert!(t.qps > 2000, "only {} QPs", t.qps);
    assert!(
        t.not_finished * 100 < t.qps,
        "{} not finished",
        t.not_finished
    );
    assert!(t.ill_posed * 50 < t.qps, "{} ill-posed", t.ill_posed);
    assert!(t.almost * 200 < t.qps, "{} almost solved", t.almost);
    // What the controllers did with the same QPs: Riccati's answer refused, Clarabel asked.
    println!(
        "controllers: {} of {} cycles handed to Clarabel",
        t.declined, t.cycles
    );
    assert!(t.cycles > 2000 && t.declined * 100 < t.cycles);
    // Where the optimum is flat (the heading's weight fades out at the goal) equal objectives
    // allow inputs a little apart: measured 1.5e-3 and 3.1e-3 (m/s or rad/s) at objectives within 3e-7.
    assert!(t.worst_objective <= 1e-6);
    assert!(t.worst_input < 1e-2, "inputs {} apart", t.worst_input);
}
