//! A structured interior-point solver for the local QP: the same [`QpProblem`] Clarabel solves,
//! read as the optimal-control problem it is, and solved with a Riccati recursion per Newton step.
//!
//! The local QP is an LQ problem with stage-wise constraints (see [`crate::formulation`]): stage
//! `t` holds `y_t = (x_t, u_t)`, with `x_t ∈ R³` the pose and `u_t ∈ R²` the input (at `t = T` the
//! terminal box's slack and one unused slot); the equalities are `x_0 = x̂` and the dynamics
//! `x_{t+1} = A_t x_t + B_t u_t + c_t`; the cost is block diagonal per stage; every inequality row
//! touches one stage only. A general sparse interior-point method (Clarabel) factors the whole
//! ~300-row KKT system at each iteration; here the same Newton step is `T + 1` eliminations of
//! 5 × 5 blocks, backwards (the Riccati recursion: each stage's cost-to-go as a quadratic in
//! `x_t`), then one forward rollout.
//!
//! The method is Mehrotra's predictor-corrector on the nonnegative cone (as Clarabel's and
//! CVXOPT's for this cone), with Clarabel's stopping rule (`1e-8` on the gap and the residuals).
//! [`StagedQp::from_qp`] refuses a QP that is not of this shape (the `paper` mode's slacks couple
//! steps through their auxiliaries): the caller then uses Clarabel. The answer goes through the
//! controller's acceptance check exactly as Clarabel's does, with Clarabel behind it.
//!
//! Equality multipliers are never stored: the `x`-rows of the KKT system determine them
//! uniquely from `(y, λ)` (a backward costate sweep, [`StagedQp::residuals`]), and the Newton step
//! does not depend on them, because the dynamics' Jacobian is invertible in `x`.

use crate::qp::{QpProblem, QpSolution};
use clarabel::solver::SolverStatus;
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x2, Matrix5, Vector2, Vector3, Vector5};

/// Slots per stage: `x` (3) then `u` (2).
const NY: usize = 5;

/// One inequality row `aᵀ y_t ≤ h` of a stage.
#[derive(Debug, Clone, Copy)]
struct Row {
    a: Vector5<f64>,
    h: f64,
}

#[derive(Debug, Clone)]
struct Stage {
    /// Cost `½ yᵀ H y + gᵀ y`.
    h: Matrix5<f64>,
    g: Vector5<f64>,
    /// Rows `rows.start..rows.end` of [`StagedQp::rows`].
    rows: std::ops::Range<usize>,
    /// Dynamics to the next stage (unused at `T`).
    a: Matrix3<f64>,
    b: Matrix3x2<f64>,
    c: Vector3<f64>,
}

/// The local QP in stage form.
#[derive(Debug, Clone)]
pub struct StagedQp {
    stages: Vec<Stage>,
    rows: Vec<Row>,
    x0: Vector3<f64>,
    /// Where each stage slot sits in the original `z` (`None`: the unused slot at `T`).
    slot_of: Vec<[Option<usize>; NY]>,
    n: usize,
    /// Scales of the data, for the relative stopping rule.
    norm_b: f64,
    norm_q: f64,
}

/// Where a variable of `z` sits: `(stage, slot)`.
fn locate(qp: &QpProblem, i: usize) -> Option<(usize, usize)> {
    let l = &qp.layout;
    if l.x.contains(&i) {
        let k = i - l.x.start;
        Some((k / 3, k % 3))
    } else if l.u.contains(&i) {
        let k = i - l.u.start;
        Some((k / 2, 3 + k % 2))
    } else if i == l.s_terminal {
        Some((l.x.len() / 3 - 1, 3))
    } else {
        None
    }
}

impl StagedQp {
    /// The controller's cap on Newton steps: of the controllers' QPs (`fleet/tests/riccati.rs`,
    /// 2344 QPs) the median takes 11, 2 take more than 50 (at most 62), and about 0.4 % do not
    /// finish (QPs whose feasible set is a sliver and whose multipliers grow without bound); those
    /// go to Clarabel, and should not cost 100 steps first.
    pub const ITERATION_CAP: u32 = 50;

    /// Reads `qp` as stages, or `None` if it is not of that shape (a variable outside `x`, `u`
    /// and the terminal slack, a cost term or row across stages, equalities that are not the
    /// initial condition and the dynamics).
    pub fn from_qp(qp: &QpProblem) -> Option<StagedQp> {
        let l = &qp.layout;
        if !l.x.len().is_multiple_of(3) || l.x.len() < 6 {
            return None;
        }
        let n_stages = l.x.len() / 3;
        let t_len = n_stages - 1;
        if l.u.len() != 2 * t_len
            || !l.s_collision.is_empty()
            || !l.aux.is_empty()
            || qp.n != l.x.len() + l.u.len() + 1
            || l.s_terminal >= qp.n
        {
            return None;
        }
        let mut slot_of = vec![[None; NY]; n_stages];
        for i in 0..qp.n {
            let (t, k) = locate(qp, i)?;
            slot_of[t][k] = Some(i);
        }
        let mut stages: Vec<Stage> = (0..n_stages)
            .map(|_| Stage {
                h: Matrix5::zeros(),
                g: Vector5::zeros(),
                rows: 0..0,
                a: Matrix3::zeros(),
                b: Matrix3x2::zeros(),
                c: Vector3::zeros(),
            })
            .collect();
        // The unused slot at T: a unit cost keeps its block positive definite; no row touches it,
        // so it stays at 0.
        stages[t_len].h[(4, 4)] = 1.0;
        for &(r, c, v) in &qp.p {
            let ((tr, kr), (tc, kc)) = (locate(qp, r)?, locate(qp, c)?);
            if tr != tc || !v.is_finite() {
                return None;
            }
            let h = &mut stages[tr].h;
            h[(kr, kc)] += v;
            if kr != kc {
                h[(kc, kr)] += v;
            }
        }
        for (i, &q) in qp.q.iter().enumerate() {
            let (t, k) = locate(qp, i)?;
            stages[t].g[k] = q;
        }

        // Triplets grouped by row (the builder writes them row by row, but do not rely on it).
        let m = qp.m();
        let mut by_row: Vec<Vec<(usize, f64)>> = vec![Vec::new(); m];
        for &(r, c, v) in &qp.a {
            if r >= m || !v.is_finite() {
                return None;
            }
            by_row[r].push((c, v));
        }

        // Equalities: x_0 = x̂ (3 rows) and the dynamics (3 per step), each row identified by
        // the one state of the later stage it sets.
        let mut x0 = Vector3::zeros();
        let mut seen = vec![[false; 3]; n_stages];
        for (r, terms) in by_row.iter().enumerate().take(qp.n_eq) {
            let mut located = Vec::with_capacity(terms.len());
            for &(c, v) in terms {
                located.push((locate(qp, c)?, v));
            }
            let hi = located.iter().map(|((t, _), _)| *t).max()?;
            let lead: Vec<_> = located
                .iter()
                .filter(|((t, _), v)| *t == hi && *v != 0.0)
                .collect();
            let [((_, k), v)] = lead.as_slice() else {
                return None;
            };
            if *k >= 3 || *v != 1.0 || seen[hi][*k] {
                return None;
            }
            seen[hi][*k] = true;
            let rhs = qp.b[r];
            if hi == 0 {
                if located.len() != 1 {
                    return None;
                }
                x0[*k] = rhs;
                continue;
            }
            let st = &mut stages[hi - 1];
            st.c[*k] = rhs;
            for &((t, slot), v) in &located {
                if t == hi {
                    if slot != *k && v != 0.0 {
                        return None;
                    }
                    continue;
                }
                if t != hi - 1 {
                    return None;
                }
                if slot < 3 {
                    st.a[(*k, slot)] = -v;
                } else {
                    st.b[(*k, slot - 3)] = -v;
                }
            }
        }
        if seen.iter().any(|s| s.iter().any(|b| !b)) {
            return None;
        }

        // Inequalities, grouped by stage.
        let mut per_stage: Vec<Vec<Row>> = vec![Vec::new(); n_stages];
        for (r, terms) in by_row.iter().enumerate().skip(qp.n_eq) {
            let mut row = Row {
                a: Vector5::zeros(),
                h: qp.b[r],
            };
            if !row.h.is_finite() {
                return None;
            }
            let mut stage = None;
            for &(c, v) in terms {
                let (t, k) = locate(qp, c)?;
                if *stage.get_or_insert(t) != t {
                    return None;
                }
                row.a[k] += v;
            }
            per_stage[stage.unwrap_or(0)].push(row);
        }
        let mut rows = Vec::with_capacity(m - qp.n_eq);
        for (st, rs) in stages.iter_mut().zip(per_stage) {
            let start = rows.len();
            rows.extend(rs);
            st.rows = start..rows.len();
        }
        let inf = |v: &[f64]| v.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        Some(StagedQp {
            norm_b: inf(&qp.b),
            norm_q: inf(&qp.q),
            stages,
            rows,
            x0,
            slot_of,
            n: qp.n,
        })
    }

    /// Solves with at most `max_iter` Newton steps (each a predictor and a corrector).
    pub fn solve(&self, max_iter: u32) -> QpSolution {
        Ipm::new(self).run(max_iter)
    }

    fn t_len(&self) -> usize {
        self.stages.len() - 1
    }

    /// The solution in the original variable order.
    fn to_z(&self, y: &[Vector5<f64>]) -> Vec<f64> {
        let mut z = vec![0.0; self.n];
        for (slots, yt) in self.slot_of.iter().zip(y) {
            for (k, slot) in slots.iter().enumerate() {
                if let Some(i) = slot {
                    z[*i] = yt[k];
                }
            }
        }
        z
    }
}

/// How far an iterate is from optimal.
#[derive(Debug, Clone, Copy)]
struct Residuals {
    /// `‖(x_0 − x̂, dynamics defects, G y + s − h)‖∞`.
    primal: f64,
    /// `‖∇_u L‖∞` with the equality multipliers that zero `∇_x L`.
    dual: f64,
    objective: f64,
    /// A bound on the duality gap: `sᵀλ` plus every multiplier times its row's residual
    /// (`Σ |λ_i r_i| + Σ |ν_tᵀ r_t|`). With `sᵀλ` alone, a multiplier of 1e6 on a row left 1e-8
    /// off made a point 1e-3 off the optimum look solved (measured on the controllers' QPs).
    gap: f64,
}

impl Residuals {
    /// Within `eps` (relative to the data and the objective) on all three.
    fn within(&self, eps: f64, qp: &StagedQp) -> bool {
        self.score(qp) <= eps
    }

    /// The largest of the three, each relative to its scale.
    fn score(&self, qp: &StagedQp) -> f64 {
        (self.primal / (1.0 + qp.norm_b))
            .max(self.dual / (1.0 + qp.norm_q))
            .max(self.gap / (1.0 + self.objective.abs()))
    }
}

/// The Cholesky factor `[[l11, 0], [l21, l22]]` of a symmetric 2 × 2 matrix, if it is positive
/// definite to working precision.
fn cholesky2(m: &Matrix2<f64>) -> Option<(f64, f64, f64)> {
    let a = m[(0, 0)];
    if a.is_nan() || a <= 0.0 || !a.is_finite() {
        return None;
    }
    let l11 = a.sqrt();
    let l21 = m[(1, 0)] / l11;
    let d = m[(1, 1)] - l21 * l21;
    if d.is_nan() || d <= 1e-14 * m[(1, 1)].abs() || !d.is_finite() {
        return None;
    }
    Some((l11, l21, d.sqrt()))
}

/// What one Riccati factorisation keeps per stage for its solves.
#[derive(Clone, Copy)]
struct Factor {
    /// Cost-to-go Hessian `P_t`.
    p: Matrix3<f64>,
    /// Feedback `K_t = −Q_uu⁻¹ Q_ux`.
    k: Matrix2x3<f64>,
    quu_inv: Matrix2<f64>,
}

/// The interior-point iterates and work space.
struct Ipm<'a> {
    qp: &'a StagedQp,
    y: Vec<Vector5<f64>>,
    s: Vec<f64>,
    lambda: Vec<f64>,
    factors: Vec<Factor>,
    /// Residuals: stationarity per stage (without the equality multipliers), dynamics
    /// (`r_e[0] = x_0 − x̂`, `r_e[t+1]` the defect of step `t`), rows `G y + s − h`.
    grad: Vec<Vector5<f64>>,
    r_e: Vec<Vector3<f64>>,
    r_p: Vec<f64>,
    /// Feed-forward terms of the last LQ solve.
    kff: Vec<Vector2<f64>>,
}

/// The largest step in `(0, 1]` that keeps `v + α dv ≥ 0`.
fn max_step(v: &[f64], dv: &[f64]) -> f64 {
    v.iter()
        .zip(dv)
        .filter(|(_, d)| **d < 0.0)
        .map(|(x, d)| -x / d)
        .fold(1.0, f64::min)
}

impl<'a> Ipm<'a> {
    fn new(qp: &'a StagedQp) -> Self {
        let n_st = qp.stages.len();
        let m = qp.rows.len();
        Ipm {
            qp,
            y: vec![Vector5::zeros(); n_st],
            s: vec![1.0; m],
            lambda: vec![1.0; m],
            factors: vec![
                Factor {
                    p: Matrix3::zeros(),
                    k: Matrix2x3::zeros(),
                    quu_inv: Matrix2::zeros(),
                };
                n_st
            ],
            grad: vec![Vector5::zeros(); n_st],
            r_e: vec![Vector3::zeros(); n_st],
            r_p: vec![0.0; m],
            kff: vec![Vector2::zeros(); n_st],
        }
    }

    /// Backward Riccati factorisation of `H_t + G_tᵀ W_t G_t` with `W = diag(w)`; `false` if a
    /// stage's input block is not positive definite (numerically).
    fn factor(&mut self, w: &[f64]) -> bool {
        let qp = self.qp;
        let t_len = qp.t_len();
        let mut next_p = Matrix3::zeros();
        for t in (0..=t_len).rev() {
            let st = &qp.stages[t];
            let mut h = st.h;
            for (row, wi) in qp.rows[st.rows.clone()].iter().zip(&w[st.rows.clone()]) {
                h.ger(*wi, &row.a, &row.a, 1.0);
            }
            let mut qxx: Matrix3<f64> = h.fixed_view::<3, 3>(0, 0).into_owned();
            let mut qux: Matrix2x3<f64> = h.fixed_view::<2, 3>(3, 0).into_owned();
            let mut quu: Matrix2<f64> = h.fixed_view::<2, 2>(3, 3).into_owned();
            if t < t_len {
                let pa = next_p * st.a;
                qxx += st.a.transpose() * pa;
                qux += st.b.transpose() * pa;
                quu += st.b.transpose() * next_p * st.b;
            }
            // Q_uu = L Lᵀ (Cholesky), Y = L⁻¹ Q_ux; then P = Q_xx − Yᵀ Y and K = −L⁻ᵀ Y. The
            // Schur complement as a difference of Gram terms keeps P symmetric positive
            // semidefinite to rounding where `Q_xx − Q_xuQ_uu⁻¹Q_ux` with an explicit inverse lost
            // it (an indefinite P, then a Q_uu with a negative diagonal, on random LQ problems).
            // Q_uu is positive definite in exact arithmetic (`R` > 0 plus PSD terms); when rounding
            // makes its second pivot vanish, the diagonal is shifted by a relative 1e-10 (static
            // regularisation, as Clarabel's) rather than give up.
            let Some((l11, l21, l22)) = cholesky2(&quu).or_else(|| {
                let shift = 1e-10 * (quu[(0, 0)].abs() + quu[(1, 1)].abs());
                cholesky2(&(quu + Matrix2::identity() * shift))
            }) else {
                return false;
            };
            let y0 = qux.row(0) / l11;
            let y1 = (qux.row(1) - y0 * l21) / l22;
            let p = qxx - y0.transpose() * y0 - y1.transpose() * y1;
            // K = −L⁻ᵀ Y: back substitution through Lᵀ = [[l11, l21], [0, l22]].
            let k1 = -(y1 / l22);
            let k0 = -(y0 + k1 * l21) / l11;
            let k = Matrix2x3::from_rows(&[k0, k1]);
            let (i11, i21, i22) = (1.0 / l11, -l21 / (l11 * l22), 1.0 / l22);
            // Q_uu⁻¹ = L⁻ᵀ L⁻¹ with L⁻¹ = [[i11, 0], [i21, i22]].
            let quu_inv = Matrix2::new(i11 * i11 + i21 * i21, i21 * i22, i21 * i22, i22 * i22);
            next_p = 0.5 * (p + p.transpose());
            self.factors[t] = Factor {
                p: next_p,
                k,
                quu_inv,
            };
        }
        true
    }

    /// Solves the Newton system's LQ problem: minimise `Σ ½ dyᵀ H̃ dy + g̃ᵀ dy` subject to
    /// `dx_0 = dx0`, `dx_{t+1} = A dx_t + B du_t + c̃_t`, with the last factorisation.
    fn lq_solve(
        &mut self,
        g: &[Vector5<f64>],
        c: &[Vector3<f64>],
        dx0: Vector3<f64>,
        dy: &mut [Vector5<f64>],
    ) {
        let qp = self.qp;
        let t_len = qp.t_len();
        let kff = &mut self.kff;
        let mut next_p_vec = Vector3::zeros();
        for t in (0..=t_len).rev() {
            let f = &self.factors[t];
            let gx: Vector3<f64> = g[t].fixed_rows::<3>(0).into_owned();
            let gu: Vector2<f64> = g[t].fixed_rows::<2>(3).into_owned();
            let (qx, qu) = if t < t_len {
                let st = &qp.stages[t];
                let v = self.factors[t + 1].p * c[t] + next_p_vec;
                (gx + st.a.transpose() * v, gu + st.b.transpose() * v)
            } else {
                (gx, gu)
            };
            kff[t] = -(f.quu_inv * qu);
            next_p_vec = qx + f.k.transpose() * qu;
        }
        let mut dx = dx0;
        for t in 0..=t_len {
            let du = self.factors[t].k * dx + kff[t];
            dy[t] = Vector5::new(dx[0], dx[1], dx[2], du[0], du[1]);
            if t < t_len {
                let st = &qp.stages[t];
                dx = st.a * dx + st.b * du + c[t];
            }
        }
    }

    /// Residuals at the current iterate, the dual one reduced by the equality multipliers that
    /// zero its `x`-rows.
    fn residuals(&mut self) -> Residuals {
        let qp = self.qp;
        let t_len = qp.t_len();
        let mut obj = 0.0;
        let mut pres = 0.0f64;
        let mut gap = 0.0;
        for (t, st) in qp.stages.iter().enumerate() {
            let hy = st.h * self.y[t];
            obj += 0.5 * self.y[t].dot(&hy) + st.g.dot(&self.y[t]);
            let mut grad = hy + st.g;
            for i in st.rows.clone() {
                let row = &qp.rows[i];
                grad += row.a * self.lambda[i];
                self.r_p[i] = row.a.dot(&self.y[t]) + self.s[i] - row.h;
                pres = pres.max(self.r_p[i].abs());
                gap += self.s[i] * self.lambda[i] + (self.lambda[i] * self.r_p[i]).abs();
            }
            self.grad[t] = grad;
            let x: Vector3<f64> = self.y[t].fixed_rows::<3>(0).into_owned();
            self.r_e[t] = if t == 0 {
                x - qp.x0
            } else {
                let prev = &qp.stages[t - 1];
                let xp: Vector3<f64> = self.y[t - 1].fixed_rows::<3>(0).into_owned();
                let up: Vector2<f64> = self.y[t - 1].fixed_rows::<2>(3).into_owned();
                x - prev.a * xp - prev.b * up - prev.c
            };
            pres = pres.max(self.r_e[t].amax());
        }
        // Costates: ν_{t−1} = A_tᵀ ν_t − ∇_x f_t, ν_T = 0; then the input rows ∇_u f_t − B_tᵀ ν_t.
        let mut dres = self.grad[t_len].fixed_rows::<2>(3).amax();
        let mut nu: Vector3<f64> = -self.grad[t_len].fixed_rows::<3>(0).into_owned();
        for t in (0..t_len).rev() {
            let st = &qp.stages[t];
            let gu: Vector2<f64> = self.grad[t].fixed_rows::<2>(3).into_owned();
            dres = dres.max((gu - st.b.transpose() * nu).amax());
            gap += nu.dot(&self.r_e[t + 1]).abs();
            let gx: Vector3<f64> = self.grad[t].fixed_rows::<3>(0).into_owned();
            nu = st.a.transpose() * nu - gx;
        }
        gap += nu.dot(&self.r_e[0]).abs();
        Residuals {
            primal: pres,
            dual: dres,
            objective: obj,
            gap,
        }
    }

    /// The step `(dy, ds, dλ)` for complementarity target `r_c` (per row, `s∘λ − σμ + …`).
    fn direction(
        &mut self,
        r_c: &[f64],
        dy: &mut [Vector5<f64>],
        ds: &mut [f64],
        dl: &mut [f64],
        g: &mut [Vector5<f64>],
        c: &mut [Vector3<f64>],
    ) {
        let qp = self.qp;
        for (t, st) in qp.stages.iter().enumerate() {
            let mut gt = self.grad[t];
            for i in st.rows.clone() {
                gt += qp.rows[i].a * ((self.lambda[i] * self.r_p[i] - r_c[i]) / self.s[i]);
            }
            g[t] = gt;
            if t > 0 {
                c[t - 1] = -self.r_e[t];
            }
        }
        self.lq_solve(g, c, -self.r_e[0], dy);
        for (t, st) in qp.stages.iter().enumerate() {
            for i in st.rows.clone() {
                let ady = qp.rows[i].a.dot(&dy[t]);
                ds[i] = -self.r_p[i] - ady;
                dl[i] = (self.lambda[i] * (ady + self.r_p[i]) - r_c[i]) / self.s[i];
            }
        }
    }

    fn run(mut self, max_iter: u32) -> QpSolution {
        let qp = self.qp;
        let m = qp.rows.len();
        let n_st = qp.stages.len();
        let mut dy = vec![Vector5::zeros(); n_st];
        let mut g = vec![Vector5::zeros(); n_st];
        let mut c = vec![Vector3::zeros(); n_st];
        let (mut ds, mut dl, mut r_c, mut w) =
            (vec![0.0; m], vec![0.0; m], vec![0.0; m], vec![1.0; m]);

        // Start (as CVXOPT): minimise ½yᵀHy + gᵀy + ½‖Gy − h‖² on the dynamics, then shift the
        // row slacks and multipliers into the interior.
        if !self.factor(&w) {
            return self.solution(SolverStatus::NumericalError, 0);
        }
        for (t, st) in qp.stages.iter().enumerate() {
            let mut gt = st.g;
            for row in &qp.rows[st.rows.clone()] {
                gt -= row.a * row.h;
            }
            g[t] = gt;
            c[t] = st.c;
        }
        self.lq_solve(&g, &c, qp.x0, &mut dy);
        self.y.copy_from_slice(&dy);
        for (t, st) in qp.stages.iter().enumerate() {
            for i in st.rows.clone() {
                self.s[i] = qp.rows[i].h - qp.rows[i].a.dot(&self.y[t]);
            }
        }
        let shift = |v: &mut [f64], sign: f64| {
            let lo = v.iter().map(|x| sign * x).fold(f64::INFINITY, f64::min);
            for x in v.iter_mut() {
                *x = sign * *x + if lo <= 0.0 { 1.0 - lo } else { 0.0 };
            }
        };
        self.lambda.copy_from_slice(&self.s);
        shift(&mut self.s, 1.0);
        shift(&mut self.lambda, -1.0);

        // The best iterate so far: near the end, with multipliers of 1e10 and more, the Newton
        // system loses digits and an iterate can be worse than the one before it (measured: the
        // dual residual went 2e-7 → 1e-4 in the last step before the factorisation failed); a
        // solve that stops early answers with the best one it saw.
        let mut best: Option<(Residuals, Vec<Vector5<f64>>)> = None;
        for iter in 0..max_iter {
            let res = self.residuals();
            if res.within(1e-8, qp) {
                return self.solution(SolverStatus::Solved, iter);
            }
            if best
                .as_ref()
                .is_none_or(|(b, _): &(Residuals, _)| res.score(qp) < b.score(qp))
            {
                best = Some((res, self.y.clone()));
            }
            let gap: f64 = self.s.iter().zip(&self.lambda).map(|(s, l)| s * l).sum();
            let mu = gap / m.max(1) as f64;
            for i in 0..m {
                w[i] = self.lambda[i] / self.s[i];
            }
            if !self.factor(&w) {
                return self.finish_early(best, iter);
            }
            // Predictor (affine scaling).
            for i in 0..m {
                r_c[i] = self.s[i] * self.lambda[i];
            }
            self.direction(&r_c, &mut dy, &mut ds, &mut dl, &mut g, &mut c);
            let alpha = max_step(&self.s, &ds).min(max_step(&self.lambda, &dl));
            let mu_aff: f64 = (0..m)
                .map(|i| (self.s[i] + alpha * ds[i]) * (self.lambda[i] + alpha * dl[i]))
                .sum::<f64>()
                / m.max(1) as f64;
            let sigma = (mu_aff / mu).clamp(0.0, 1.0).powi(3);
            // Corrector: centring and Mehrotra's second-order term.
            for i in 0..m {
                r_c[i] = self.s[i] * self.lambda[i] + ds[i] * dl[i] - sigma * mu;
            }
            self.direction(&r_c, &mut dy, &mut ds, &mut dl, &mut g, &mut c);
            let alpha = (0.99 * max_step(&self.s, &ds).min(max_step(&self.lambda, &dl))).min(1.0);
            if !alpha.is_finite() || alpha < 1e-10 {
                return self.finish_early(best, iter + 1);
            }
            for t in 0..n_st {
                self.y[t] += alpha * dy[t];
            }
            for i in 0..m {
                self.s[i] += alpha * ds[i];
                self.lambda[i] += alpha * dl[i];
            }
        }
        let res = self.residuals();
        if best
            .as_ref()
            .is_none_or(|(b, _)| res.score(qp) < b.score(qp))
        {
            best = Some((res, self.y.clone()));
        }
        self.finish_early(best, max_iter)
    }

    /// Stopped before the full tolerance: the best iterate, `AlmostSolved` if it is within 100
    /// times the tolerance (`1e-6`), else `MaxIterations` (the controller then asks Clarabel).
    fn finish_early(
        mut self,
        best: Option<(Residuals, Vec<Vector5<f64>>)>,
        iter: u32,
    ) -> QpSolution {
        let Some((res, y)) = best else {
            return self.solution(SolverStatus::MaxIterations, iter);
        };
        self.y = y;
        let status = if res.within(1e-6, self.qp) {
            SolverStatus::AlmostSolved
        } else {
            SolverStatus::MaxIterations
        };
        self.solution(status, iter)
    }

    fn solution(&self, status: SolverStatus, iterations: u32) -> QpSolution {
        let qp = self.qp;
        let objective = qp
            .stages
            .iter()
            .zip(&self.y)
            .map(|(st, y)| 0.5 * y.dot(&(st.h * y)) + st.g.dot(y))
            .sum();
        QpSolution {
            z: qp.to_z(&self.y),
            status,
            objective,
            iterations,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qp::QpBuilder;

    /// A 3-step double integrator in the local QP's layout (x = 3 states, u = 2 inputs), with a
    /// terminal slack and a few stage rows: Riccati and Clarabel agree.
    fn toy(t_len: usize, cap: f64) -> QpProblem {
        let n_x = 3 * (t_len + 1);
        let layout = crate::formulation::layout(t_len, 0, common::CollisionMode::Hyperplane);
        let (x, u) = (
            |t: usize, k: usize| 3 * t + k,
            |t: usize, k: usize| n_x + 2 * t + k,
        );
        let mut b = QpBuilder::new(layout.clone());
        for t in 1..=t_len {
            b.square(&[(x(t, 0), 1.0), (x(t, 2), 0.3)], 2.0, 1.0);
            b.square(&[(x(t, 1), 1.0)], -1.0, 0.5);
            b.quadratic(x(t, 2), 0.1);
        }
        for t in 0..t_len {
            b.quadratic(u(t, 0), 0.2);
            b.quadratic(u(t, 1), 0.05);
        }
        b.linear(layout.s_terminal, 10.0);
        for k in 0..3 {
            b.equal(&[(x(0, k), 1.0)], [0.1, 0.2, 0.0][k]);
        }
        for t in 0..t_len {
            b.equal(
                &[
                    (x(t + 1, 0), 1.0),
                    (x(t, 0), -1.0),
                    (u(t, 0), -0.1),
                    (x(t, 2), -0.02),
                ],
                0.0,
            );
            b.equal(
                &[(x(t + 1, 1), 1.0), (x(t, 1), -1.0), (u(t, 1), -0.1)],
                0.01,
            );
            b.equal(&[(x(t + 1, 2), 1.0), (x(t, 2), -1.0), (u(t, 1), 0.0)], 0.0);
        }
        for t in 0..t_len {
            b.bounds(u(t, 0), -0.5, 0.5);
            b.bounds(u(t, 1), -cap, cap);
        }
        for t in 1..=t_len {
            b.at_most(&[(x(t, 0), 1.0), (x(t, 1), 0.5)], 0.4);
            b.at_most(&[(x(t, 0), 0.0), (x(t, 1), 0.0)], 1.0);
        }
        b.at_most(&[(x(t_len, 0), 1.0), (layout.s_terminal, -1.0)], 0.3);
        b.at_most(&[(layout.s_terminal, -1.0)], 0.0);
        b.finish()
    }

    fn agree(qp: &QpProblem) {
        let staged = StagedQp::from_qp(qp).expect("stage form");
        let ours = staged.solve(50);
        let theirs = qp.solve().unwrap();
        assert_eq!(ours.status, SolverStatus::Solved, "{ours:?}");
        assert_eq!(theirs.status, SolverStatus::Solved);
        let gap = ours
            .z
            .iter()
            .zip(&theirs.z)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(gap < 1e-5, "z differs by {gap}");
        assert!((ours.objective - theirs.objective).abs() < 1e-6 * (1.0 + theirs.objective.abs()));
        assert!(qp.max_violation(&ours.z) < 1e-7);
    }

    #[test]
    fn agrees_with_clarabel_on_a_small_lq_problem() {
        agree(&toy(3, 1.0));
        agree(&toy(20, 0.05));
    }

    /// A random LQ problem in the local QP's layout: random PSD stage costs, dynamics near the
    /// identity, random rows that a random rollout satisfies with a margin drawn from [0, 0.1)
    /// (so some are tight there).
    fn random_qp(seed: u64, t_len: usize) -> QpProblem {
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut rnd = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let n_x = 3 * (t_len + 1);
        let layout = crate::formulation::layout(t_len, 0, common::CollisionMode::Hyperplane);
        let x = |t: usize, k: usize| 3 * t + k;
        let u = |t: usize, k: usize| n_x + 2 * t + k;
        let mut b = QpBuilder::new(layout.clone());
        // A feasible point: a rollout of random inputs.
        let mut a_dyn = vec![];
        let mut point = vec![0.0; layout.n];
        let x0 = [rnd(), rnd(), rnd()];
        point[..3].copy_from_slice(&x0);
        for t in 0..t_len {
            let a: [[f64; 3]; 3] = std::array::from_fn(|r| {
                std::array::from_fn(|c| if r == c { 1.0 } else { 0.1 * rnd() })
            });
            let bm: [[f64; 2]; 3] = std::array::from_fn(|_| [0.1 * rnd(), 0.1 * rnd()]);
            let c: [f64; 3] = std::array::from_fn(|_| 0.01 * rnd());
            point[u(t, 0)] = 0.5 * rnd();
            point[u(t, 1)] = 0.5 * rnd();
            for r in 0..3 {
                point[x(t + 1, r)] = c[r]
                    + (0..3).map(|j| a[r][j] * point[x(t, j)]).sum::<f64>()
                    + (0..2).map(|j| bm[r][j] * point[u(t, j)]).sum::<f64>();
            }
            a_dyn.push((a, bm, c));
        }
        point[layout.s_terminal] = 0.1;
        for t in 0..=t_len {
            for k in 0..3 {
                let terms = [(x(t, k), 1.0), (x(t, (k + 1) % 3), 0.5 * rnd())];
                b.square(&terms, rnd(), 1.0 + rnd());
            }
            if t < t_len {
                b.quadratic(u(t, 0), 0.6 + 0.5 * rnd());
                b.quadratic(u(t, 1), 0.6 + 0.5 * rnd());
            }
        }
        b.linear(layout.s_terminal, 5.0);
        for k in 0..3 {
            b.equal(&[(x(0, k), 1.0)], x0[k]);
        }
        for (t, (a, bm, c)) in a_dyn.iter().enumerate() {
            for r in 0..3 {
                let mut terms = vec![(x(t + 1, r), 1.0)];
                terms.extend((0..3).map(|j| (x(t, j), -a[r][j])));
                terms.extend((0..2).map(|j| (u(t, j), -bm[r][j])));
                b.equal(&terms, c[r]);
            }
        }
        let row = |b: &mut QpBuilder, terms: &[(usize, f64)], margin: f64| {
            let at: f64 = terms.iter().map(|(i, c)| c * point[*i]).sum();
            b.at_most(terms, at + margin);
        };
        for t in 0..t_len {
            for k in 0..2 {
                let m = 0.05 * (rnd() + 1.0);
                row(&mut b, &[(u(t, k), 1.0)], m);
                row(&mut b, &[(u(t, k), -1.0)], m);
            }
        }
        for t in 1..=t_len {
            for _ in 0..2 {
                let m = 0.05 * (rnd() + 1.0);
                row(&mut b, &[(x(t, 0), rnd()), (x(t, 1), rnd())], m);
            }
        }
        let m = 0.05 * (rnd() + 1.0);
        row(&mut b, &[(x(t_len, 0), 1.0), (layout.s_terminal, -1.0)], m);
        row(&mut b, &[(layout.s_terminal, -1.0)], 0.1);
        b.finish()
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// On random LQ problems of the local QP's shape, the structured method finds the optimum
        /// Clarabel finds (refined), or says it did not: it never claims a wrong answer.
        #[test]
        fn agrees_with_clarabel_on_random_lq_problems(seed in 0u64..1_000_000, t_len in 2usize..25) {
            let qp = random_qp(seed, t_len);
            let ours = StagedQp::from_qp(&qp).expect("stage form").solve(100);
            let theirs = qp.solve_refined().unwrap();
            proptest::prop_assert_eq!(theirs.status, SolverStatus::Solved);
            if matches!(ours.status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
                let rel = (ours.objective - theirs.objective).abs() / (1.0 + theirs.objective.abs());
                proptest::prop_assert!(rel < 1e-6, "objective {} vs {}", ours.objective, theirs.objective);
                proptest::prop_assert!(qp.max_violation(&ours.z) < 1e-7);
            } else {
                proptest::prop_assert!(false, "not solved: {:?} after {}", ours.status, ours.iterations);
            }
        }
    }

    #[test]
    fn refuses_a_row_across_stages() {
        let mut qp = toy(3, 1.0);
        let m = qp.m();
        qp.a.push((m, 3, 1.0));
        qp.a.push((m, 6, 1.0));
        qp.b.push(1.0);
        assert!(StagedQp::from_qp(&qp).is_none());
    }
}
