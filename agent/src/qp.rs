//! The local QP as plain data, in Clarabel's standard conic form
//!
//! ```text
//! minimise  ½ zᵀ P z + qᵀ z   subject to   A z + s = b,   s ∈ K = {0}^e × R_+^m
//! ```
//!
//! built row by row through [`QpBuilder`], solved by [`QpProblem::solve`] or, across cycles, by a
//! [`SolverCache`] that updates a kept Clarabel solver in place, checked by
//! [`QpProblem::max_violation`], and exported (docs/design.md's JSON) by [`QpProblem::export_json`].
//!
//! The builder keeps explicit zeros (a coefficient or cost term that happens to be 0 this cycle):
//! the sparsity pattern then depends only on which rows exist, not on the data, which is what lets
//! the cache reuse a solver's symbolic factorisation from one cycle to the next.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use serde::Serialize;
use serde_json::json;
use std::ops::Range;

/// Where each group of decision variables sits in `z`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct VarLayout {
    /// `x_t = z[x.start + 3t .. +3]`, `t = 0..=T`.
    pub x: Range<usize>,
    /// `u_t = z[u.start + 2t .. +2]`, `t = 0..T`.
    pub u: Range<usize>,
    /// The terminal guiding box's slack.
    pub s_terminal: usize,
    /// Collision slacks of mode `paper`, one per (active neighbour, step `t = 1..=T`); empty in
    /// the convex modes, whose rows need none.
    pub s_collision: Range<usize>,
    /// The paper's Manhattan auxiliaries `a_x, a_y` (mode `paper` only), two per slack.
    pub aux: Range<usize>,
    pub n: usize,
}

/// A QP in standard conic form, with the zero-cone rows first.
#[derive(Debug, Clone)]
pub struct QpProblem {
    pub n: usize,
    /// Upper-triangular `P` as triplets `(row, col, value)`.
    pub p: Vec<(usize, usize, f64)>,
    pub q: Vec<f64>,
    /// `A` as triplets.
    pub a: Vec<(usize, usize, f64)>,
    pub b: Vec<f64>,
    /// Rows `0..n_eq` are equalities, the rest nonnegative.
    pub n_eq: usize,
    pub layout: VarLayout,
}

/// The solver's outcome, before our own acceptance checks.
#[derive(Debug, Clone)]
pub struct QpSolution {
    pub z: Vec<f64>,
    pub status: SolverStatus,
    pub objective: f64,
    pub iterations: u32,
}

/// Appends rows to a QP; equalities must all come before inequalities.
#[derive(Debug)]
pub struct QpBuilder {
    qp: QpProblem,
    /// Upper-triangular `P` entries, summed per `(row, col)` (a cost term may touch an entry that
    /// another term touched too, e.g. the heading's diagonal and the look-ahead point's).
    p: std::collections::BTreeMap<(usize, usize), f64>,
    rows: usize,
    in_inequalities: bool,
}

impl QpBuilder {
    pub fn new(layout: VarLayout) -> Self {
        let n = layout.n;
        QpBuilder {
            qp: QpProblem {
                n,
                p: Vec::new(),
                q: vec![0.0; n],
                a: Vec::new(),
                b: Vec::new(),
                n_eq: 0,
                layout,
            },
            p: std::collections::BTreeMap::new(),
            rows: 0,
            in_inequalities: false,
        }
    }

    /// Adds `w * z_i^2` to the objective (diagonal `P` entry `2w`, kept when 0).
    pub fn quadratic(&mut self, i: usize, w: f64) {
        *self.p.entry((i, i)).or_insert(0.0) += 2.0 * w;
    }

    /// Adds `w * (sum c_k z_k - reference)^2` to the objective (dropping the constant): `P`
    /// gains `2w c cᵀ` (upper triangle), `q` gains `-2 w reference c`. The indices in `terms`
    /// must be distinct. Entries are kept when they are 0 (a weight that fades to 0 keeps the
    /// pattern).
    pub fn square(&mut self, terms: &[(usize, f64)], reference: f64, w: f64) {
        debug_assert!(terms
            .iter()
            .enumerate()
            .all(|(a, t)| terms[a + 1..].iter().all(|u| u.0 != t.0)));
        for (a, &(i, ci)) in terms.iter().enumerate() {
            for &(j, cj) in &terms[a..] {
                let v = 2.0 * w * ci * cj;
                *self.p.entry((i.min(j), i.max(j))).or_insert(0.0) += v;
            }
            self.qp.q[i] -= 2.0 * w * reference * ci;
        }
    }

    /// Adds `c * z_i` to the objective.
    pub fn linear(&mut self, i: usize, c: f64) {
        self.qp.q[i] += c;
    }

    /// `sum coef_k z_k == rhs`.
    pub fn equal(&mut self, terms: &[(usize, f64)], rhs: f64) {
        assert!(
            !self.in_inequalities,
            "equalities must precede inequalities"
        );
        self.row(terms, rhs);
        self.qp.n_eq += 1;
    }

    /// `sum coef_k z_k <= rhs`.
    pub fn at_most(&mut self, terms: &[(usize, f64)], rhs: f64) {
        self.in_inequalities = true;
        self.row(terms, rhs);
    }

    /// `lo <= z_i <= hi` as two rows.
    pub fn bounds(&mut self, i: usize, lo: f64, hi: f64) {
        self.at_most(&[(i, -1.0)], -lo);
        self.at_most(&[(i, 1.0)], hi);
    }

    /// One row; a coefficient that is 0 this cycle is kept as an explicit zero.
    fn row(&mut self, terms: &[(usize, f64)], rhs: f64) {
        for &(col, v) in terms {
            self.qp.a.push((self.rows, col, v));
        }
        self.qp.b.push(rhs);
        self.rows += 1;
    }

    pub fn finish(mut self) -> QpProblem {
        self.qp.p = self.p.into_iter().map(|((r, c), v)| (r, c, v)).collect();
        self.qp
    }
}

fn csc(m: usize, n: usize, triplets: &[(usize, usize, f64)]) -> CscMatrix<f64> {
    let (i, j, v) = triplets
        .iter()
        .fold((vec![], vec![], vec![]), |(mut i, mut j, mut v), t| {
            i.push(t.0);
            j.push(t.1);
            v.push(t.2);
            (i, j, v)
        });
    CscMatrix::new_from_triplets(m, n, i, j, v)
}

impl QpProblem {
    pub fn m(&self) -> usize {
        self.b.len()
    }

    pub fn cones(&self) -> Vec<SupportedConeT<f64>> {
        let mut c = Vec::new();
        if self.n_eq > 0 {
            c.push(SupportedConeT::ZeroConeT(self.n_eq));
        }
        if self.m() > self.n_eq {
            c.push(SupportedConeT::NonnegativeConeT(self.m() - self.n_eq));
        }
        c
    }

    pub fn p_csc(&self) -> CscMatrix<f64> {
        csc(self.n, self.n, &self.p)
    }

    pub fn a_csc(&self) -> CscMatrix<f64> {
        csc(self.m(), self.n, &self.a)
    }

    /// Solves with Clarabel (quiet, default tolerances, no iterative refinement: it costs ~40 % of
    /// the time on these small, well-scaled problems). `None` if Clarabel refused the data.
    pub fn solve(&self) -> Option<QpSolution> {
        self.solve_with(false, 100)
    }

    /// As [`QpProblem::solve`], with Clarabel's iterative refinement on (its default): the retry
    /// when the fast solve is not accepted.
    pub fn solve_refined(&self) -> Option<QpSolution> {
        self.solve_with(true, 100)
    }

    /// Solves with or without iterative refinement, at most `max_iter` interior-point iterations.
    pub fn solve_with(&self, refine: bool, max_iter: u32) -> Option<QpSolution> {
        let mut solver = self.new_solver(&self.p_csc(), &self.a_csc(), refine, max_iter)?;
        solver.solve();
        Some(solution_of(&solver))
    }

    fn new_solver(
        &self,
        p: &CscMatrix<f64>,
        a: &CscMatrix<f64>,
        refine: bool,
        max_iter: u32,
    ) -> Option<DefaultSolver<f64>> {
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(max_iter)
            .iterative_refinement_enable(refine)
            .build()
            .ok()?;
        DefaultSolver::new(p, &self.q, a, &self.b, &self.cones(), settings).ok()
    }

    /// The largest violation of any constraint by `z` (equalities in absolute value,
    /// inequalities by how far `A z` exceeds `b`); infinite if `z` is not finite.
    pub fn max_violation(&self, z: &[f64]) -> f64 {
        if z.len() != self.n || z.iter().any(|v| !v.is_finite()) {
            return f64::INFINITY;
        }
        let mut az = vec![0.0; self.m()];
        for &(r, c, v) in &self.a {
            az[r] += v * z[c];
        }
        az.iter()
            .zip(&self.b)
            .enumerate()
            .map(|(r, (lhs, rhs))| {
                if r < self.n_eq {
                    (lhs - rhs).abs()
                } else {
                    (lhs - rhs).max(0.0)
                }
            })
            .fold(0.0, f64::max)
    }

    /// The objective `½ zᵀ P z + qᵀ z` (P given as its upper triangle).
    pub fn objective(&self, z: &[f64]) -> f64 {
        let mut quad = 0.0;
        for &(r, c, v) in &self.p {
            quad += if r == c {
                0.5 * v * z[r] * z[c]
            } else {
                v * z[r] * z[c]
            };
        }
        quad + self.q.iter().zip(z).map(|(a, b)| a * b).sum::<f64>()
    }

    /// docs/design.md's export format (Clarabel's CSC field names), with the optimum Clarabel found.
    pub fn export_json(&self, solution: Option<&QpSolution>) -> serde_json::Value {
        let mat = |m: &CscMatrix<f64>| json!({"m": m.m, "n": m.n, "colptr": m.colptr, "rowval": m.rowval, "nzval": m.nzval});
        let cones: Vec<_> = self
            .cones()
            .iter()
            .map(|c| match c {
                SupportedConeT::ZeroConeT(d) => json!({"type": "zero", "dim": d}),
                SupportedConeT::NonnegativeConeT(d) => json!({"type": "nonnegative", "dim": d}),
                _ => unreachable!("the local QP uses zero and nonnegative cones only"),
            })
            .collect();
        let l = &self.layout;
        json!({
            "form": "minimize 0.5 x'Px + q'x subject to Ax + s = b, s in K (P upper triangle)",
            "P": mat(&self.p_csc()),
            "q": self.q,
            "A": mat(&self.a_csc()),
            "b": self.b,
            "cones": cones,
            "objective": solution.map(|s| s.objective),
            "status": solution.map(|s| format!("{:?}", s.status)),
            "solution": solution.map(|s| s.z.clone()),
            "variables": {
                "x": {"range": [l.x.start, l.x.end], "layout": "x_t = [px, py, theta] for t = 0..=T"},
                "u": {"range": [l.u.start, l.u.end], "layout": "u_t = [v, omega] for t = 0..T"},
                "s_terminal": l.s_terminal,
                "s_collision": {"range": [l.s_collision.start, l.s_collision.end], "layout": "paper mode only: per active neighbour, t = 1..=T"},
                "aux": {"range": [l.aux.start, l.aux.end], "layout": "paper mode: [a_x, a_y] per collision slack"},
                "n": l.n,
            },
        })
    }
}

fn solution_of(solver: &DefaultSolver<f64>) -> QpSolution {
    let sol = &solver.solution;
    QpSolution {
        z: sol.x.clone(),
        status: sol.status,
        objective: sol.obj_val,
        iterations: sol.iterations,
    }
}

/// What a kept solver can be reused for: the same dimensions, cones and sparsity of `P` and `A`,
/// and the same iteration cap.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Pattern {
    n: usize,
    m: usize,
    n_eq: usize,
    max_iter: u32,
    p: (Vec<usize>, Vec<usize>),
    a: (Vec<usize>, Vec<usize>),
}

impl Pattern {
    fn of(qp: &QpProblem, p: &CscMatrix<f64>, a: &CscMatrix<f64>, max_iter: u32) -> Self {
        Pattern {
            n: qp.n,
            m: qp.m(),
            n_eq: qp.n_eq,
            max_iter,
            p: (p.colptr.clone(), p.rowval.clone()),
            a: (a.colptr.clone(), a.rowval.clone()),
        }
    }
}

/// Clarabel solvers kept from one cycle to the next, one per sparsity pattern (the most recent
/// [`SolverCache::KEPT`]). A QP whose pattern matches a kept solver's is solved by updating that
/// solver's data in place (`update_data`), which skips Clarabel's setup: the ordering, the symbolic
/// factorisation and the equilibration, about 40 % of a cold solve here (`cargo bench -p agent
/// --bench qp_solve`). The equilibration is the one computed for the first problem of that
/// pattern; the answers are the same within Clarabel's tolerances, and the controller's own
/// acceptance check, with a cold refined solve behind it, decides as for a cold solve.
///
/// The cache is part of the controller's state, so the same sequence of solves gives the same
/// bits in the reference loop and in every agent; a clone starts empty (cold).
#[derive(Default)]
pub struct SolverCache {
    kept: Vec<(Pattern, DefaultSolver<f64>)>,
    /// Solves that reused a kept solver, and solves that had to set one up.
    pub reused: u64,
    pub set_up: u64,
}

impl SolverCache {
    pub const KEPT: usize = 4;

    /// Solves `qp` without iterative refinement, at most `max_iter` iterations, reusing a kept
    /// solver when the pattern allows. `None` if Clarabel refused the data.
    pub fn solve(&mut self, qp: &QpProblem, max_iter: u32) -> Option<QpSolution> {
        let (p, a) = (qp.p_csc(), qp.a_csc());
        let pattern = Pattern::of(qp, &p, &a, max_iter);
        if let Some(i) = self.kept.iter().position(|(k, _)| *k == pattern) {
            let (k, mut solver) = self.kept.remove(i);
            if solver.update_data(&p.nzval, &qp.q, &a.nzval, &qp.b).is_ok() {
                solver.solve();
                let out = solution_of(&solver);
                self.kept.insert(0, (k, solver));
                self.reused += 1;
                return Some(out);
            }
        }
        let mut solver = qp.new_solver(&p, &a, false, max_iter)?;
        solver.solve();
        let out = solution_of(&solver);
        self.kept.insert(0, (pattern, solver));
        self.kept.truncate(Self::KEPT);
        self.set_up += 1;
        Some(out)
    }
}

impl Clone for SolverCache {
    /// A cold cache: Clarabel's solvers cannot be cloned, and a new one gives the same answers.
    fn clone(&self) -> Self {
        SolverCache::default()
    }
}

impl std::fmt::Debug for SolverCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SolverCache")
            .field("kept", &self.kept.len())
            .field("reused", &self.reused)
            .field("set_up", &self.set_up)
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// min (z0-1)^2 + (z1-2)^2  s.t.  z0 + z1 = 1, z1 <= 0.2
    #[test]
    fn tiny_qp_solves_and_checks() {
        let layout = VarLayout {
            n: 2,
            ..Default::default()
        };
        let mut b = QpBuilder::new(layout);
        b.quadratic(0, 1.0);
        b.quadratic(1, 1.0);
        b.linear(0, -2.0);
        b.linear(1, -4.0);
        b.equal(&[(0, 1.0), (1, 1.0)], 1.0);
        b.at_most(&[(1, 1.0)], 0.2);
        let qp = b.finish();
        let sol = qp.solve().unwrap();
        assert_eq!(sol.status, SolverStatus::Solved);
        assert!(
            (sol.z[0] - 0.8).abs() < 1e-6 && (sol.z[1] - 0.2).abs() < 1e-6,
            "{:?}",
            sol.z
        );
        assert!(qp.max_violation(&sol.z) < 1e-7);
        assert!((qp.objective(&sol.z) - sol.objective).abs() < 1e-6);
        assert!(qp.max_violation(&[0.0, 0.0]) > 0.9);
    }

    /// The kept solver, updated in place, gives the cold solver's answer (within tolerance) on a stream of QPs of one
    /// pattern (data changing, explicit zeros included), and a new pattern gets its own solver.
    #[test]
    fn a_kept_solver_updated_in_place_answers_as_a_cold_one() {
        let qp_of = |k: f64, extra_row: bool| {
            let layout = VarLayout {
                n: 3,
                ..Default::default()
            };
            let mut b = QpBuilder::new(layout);
            b.square(&[(0, 1.0), (1, 0.5 * (k - 2.0))], 1.0 + k, 1.0);
            b.quadratic(1, 1.0 + 0.1 * k);
            b.quadratic(2, 0.0);
            b.linear(2, 1.0);
            b.equal(&[(0, 1.0), (1, 1.0), (2, 0.0)], 1.0 - 0.1 * k);
            b.bounds(1, -0.5, 0.2 + 0.05 * k);
            b.bounds(2, 0.0, 1.0);
            if extra_row {
                b.at_most(&[(0, 1.0)], 0.6);
            }
            b.finish()
        };
        let mut cache = SolverCache::default();
        for (k, extra) in [
            (0.0, false),
            (1.0, false),
            (2.0, false),
            (3.0, true),
            (4.0, false),
        ] {
            let qp = qp_of(k, extra);
            let warm = cache.solve(&qp, 100).unwrap();
            let cold = qp.solve().unwrap();
            assert_eq!(warm.status, SolverStatus::Solved, "k = {k}");
            let gap = warm
                .z
                .iter()
                .zip(&cold.z)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            // Both stop within Clarabel's tolerances (1e-8 on the gap), from different scalings:
            // measured 4.4e-7 apart here.
            assert!(gap < 1e-5, "k = {k}: {:?} vs {:?}", warm.z, cold.z);
            assert!(qp.max_violation(&warm.z) < 1e-8);
        }
        // k = 2 makes a coefficient 0 (kept): still one pattern; the extra row is a second one.
        assert_eq!((cache.set_up, cache.reused), (2, 3));
        assert_eq!(cache.clone().set_up, 0, "a clone starts cold");
    }
}
