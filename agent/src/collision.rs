//! On-demand collision constraints, one row per (neighbour, step) where the neighbour's predicted
//! distance could fall below `d_min` within the step, in three modes.
//!
//! With own position `p_t`, the neighbour's predicted `q_t`, our nominal `p̄_t` (the shifted
//! previous plan) and `d = d_min + d_margin`:
//! * [`CollisionMode::Hyperplane`]: `n_t·(p_t − q_t) ≥ min(d, n_t·(p̄_t − q_t))`, `n_t` the unit
//!   vector from `q_t` to `p̄_t` (the linearisation of `‖p − q‖ ≥ d`), turned counter-clockwise by
//!   [`yield_angle`]: up to `yield_angle_deg`, but never so far that the nominal stops satisfying
//!   the row (the turn shrinks to zero as the nominal distance approaches `d`).
//! * [`CollisionMode::Manhattan`]: `sx(x_t − qx) + sy(y_t − qy) ≥ min(√2·d, the nominal's value)`,
//!   signs from the predicted offset ([`manhattan_face`]): an L1 distance of `√2·d` guarantees a
//!   Euclidean one of `d`.
//! * [`CollisionMode::Paper`]: eqs. (13)–(14) verbatim, `|x_t − qx| ≤ a_x`, `|y_t − qy| ≤ a_y`,
//!   `a_x + a_y + s ≥ d_min`, `s ∈ [0, s_max]`, cost `lambda_a (a_x + a_y) + lambda_s s`. Any
//!   positions satisfy it with `a_x = max(|dx|, d_min)`, `a_y = |dy|`, `s = 0`: it restricts
//!   nothing.
//!
//! A QP linearised about a turn-then-drive guess instead of the nominal (see
//! `crate::controller`) gets rows square to the line from the neighbour to the guess's position,
//! `n·(p − q) ≥ min(d, ‖p̄ − q‖)` (`row_about_guess`; half-planes in either convex mode):
//! unturned, and still never asking more than the distance the nominal keeps.
//!
//! In the two convex modes the right-hand side is capped by the nominal's own value, so the
//! nominal satisfies every row: the QP is feasible without any slack (recursive feasibility, see
//! [`crate::safety`]). `d_margin` absorbs the linearisation error of the QP's positions, so that
//! the exact rollout of its solution passes the safety filter's `d_min` as it is.

use crate::formulation::Problem;
use crate::qp::{QpBuilder, VarLayout};
use common::messages::Pose;
use common::model::dist;
use common::{CollisionMode, MpcSettings};

/// A neighbour whose constraint is switched on, with its predicted poses `t = 0..=T`.
#[derive(Debug, Clone, Copy)]
pub struct CollisionPair<'a> {
    pub id: u32,
    pub poses: &'a [Pose],
    /// The neighbour stands still over the whole prediction: its rows are not turned (a turned
    /// half-plane is a worse stand-in for a disc, and there is no encounter to break the symmetry
    /// of — measured: turned rows of two parked robots closed a 0.74 m gap for good).
    pub standing: bool,
}

impl CollisionPair<'_> {
    /// The unit separation direction at step `t` from this neighbour's prediction to `point` (our
    /// nominal's or a guess's position), falling back to the offset now (`pose` against the
    /// neighbour's current prediction) ([`separation_direction`]).
    fn direction_to(&self, point: [f64; 2], t: usize, pose: &Pose) -> [f64; 2] {
        let (q, q0) = (self.poses[t], self.poses[0]);
        separation_direction(point, [q[0], q[1]], [pose[0], pose[1]], [q0[0], q0[1]])
    }
}

/// The unit separation direction at one step: from the neighbour's prediction to our nominal,
/// falling back to the current offset, then to +x, when the predictions coincide.
pub fn separation_direction(
    nominal: [f64; 2],
    other: [f64; 2],
    now: [f64; 2],
    other_now: [f64; 2],
) -> [f64; 2] {
    let mut d = [nominal[0] - other[0], nominal[1] - other[1]];
    if d[0].hypot(d[1]) < 1e-6 {
        d = [now[0] - other_now[0], now[1] - other_now[1]];
    }
    let norm = d[0].hypot(d[1]);
    if norm < 1e-6 {
        [1.0, 0.0]
    } else {
        [d[0] / norm, d[1] / norm]
    }
}

/// The symmetry-breaking turn (radians, counter-clockwise) of a row whose nominal distance is
/// `distance`: `min(max_deg, acos(d / distance))`, zero within `d`. Turned by `φ`, the row asks
/// `distance·cos φ ≥ d` of the nominal, which this `φ` keeps true: the turn lets both robots of a
/// head-on pair lean to their right while they are far apart, and fades as they close in, where a
/// fixed turn would demand `d / cos φ` and cut the nominal off (0.42 m at 45° for d = 0.3 m).
pub fn yield_angle(distance: f64, d: f64, max_deg: f64) -> f64 {
    if distance <= d {
        0.0
    } else {
        max_deg.to_radians().min((d / distance).acos())
    }
}

fn rotate(v: [f64; 2], angle: f64) -> [f64; 2] {
    let (s, c) = angle.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

/// How much smaller (in L1 metres) the turned face's value may be than the best face's before
/// the best face is used instead.
const FACE_SLACK: f64 = 0.05;

/// The L1 face `(sx, sy)` for a predicted offset `off`. The face that maximises `sx*ox + sy*oy` (the
/// signs of the offset) is the consistent choice: it changes only where two faces give the same
/// value, so consecutive plans never demand a jump. The face of the turned normal `dir` breaks
/// symmetry (everyone passes on the right), and is used only while it is within `FACE_SLACK` of the
/// best one — elsewhere (a diagonal offset) it would demand a jump of up to the full L1 distance.
pub fn manhattan_face(off: [f64; 2], dir: [f64; 2]) -> (f64, f64) {
    let sign = |v: f64| if v >= 0.0 { 1.0 } else { -1.0 };
    let best = (sign(off[0]), sign(off[1]));
    let turned = (sign(dir[0]), sign(dir[1]));
    let value = |f: (f64, f64)| f.0 * off[0] + f.1 * off[1];
    if value(turned) >= value(best) - FACE_SLACK {
        turned
    } else {
        best
    }
}

/// Whether step `t` of a pair needs a row: only if the predicted distance could fall below
/// `d_min + d_margin` at that step. Our plan may leave the nominal by at most `2·v·t·dt` (both
/// start at the current state and move at most `v = max |v|`), so a step farther out than that
/// cannot be violated by any plan and needs no row (Algorithm 1's on-demand activation, with a
/// threshold that grows along the horizon instead of a fixed `d_activate`).
pub fn step_is_active(s: &MpcSettings, dt: f64, t: usize, nominal: Pose, other: Pose) -> bool {
    let reach = 2.0 * s.v_max.max(-s.v_min) * dt * t as f64;
    (nominal[0] - other[0]).hypot(nominal[1] - other[1]) < s.d_min + s.d_margin + reach
}

/// Appends every collision row (and, in mode `paper`, its slacks and auxiliaries) to `b`: rows
/// about the nominal, or, for a QP linearised about a guess ([`Problem::guess`]), rows about
/// the guess.
pub fn add_collision_rows(
    b: &mut QpBuilder,
    layout: &VarLayout,
    p: &Problem,
    pairs: &[CollisionPair],
) {
    let (s, dt, nominal, pose) = (p.settings, p.dt, p.nominal, &p.pose);
    for (j, pair) in pairs.iter().enumerate() {
        for t in 1..=s.horizon {
            let active = step_is_active(s, dt, t, nominal[t], pair.poses[t]);
            if s.collision == CollisionMode::Paper {
                add_paper_rows(b, s, layout, j, t, pair.poses[t], active);
            } else {
                // A step that needs no row still gets one that restricts nothing (`0·p ≤ 1`):
                // every pair then has a row per step, and the QP's sparsity pattern depends on
                // the number of pairs only, which lets `qp::SolverCache` reuse its solver.
                let row = if !active {
                    PositionRow {
                        a: [0.0, 0.0],
                        b: 1.0,
                    }
                } else if let Some((_, about)) = p.guess {
                    row_about_guess(s, nominal, about, pose, pair, t)
                } else {
                    separating_row(s, dt, nominal, pose, pair, t)
                };
                b.at_most(
                    &[(xi(layout, t, 0), row.a[0]), (xi(layout, t, 1), row.a[1])],
                    row.b,
                );
            }
        }
    }
}

fn xi(layout: &VarLayout, t: usize, k: usize) -> usize {
    layout.x.start + 3 * t + k
}

/// One row `a·p_t ≤ b` on the position at step `t`.
struct PositionRow {
    a: [f64; 2],
    b: f64,
}

impl PositionRow {
    /// `normal·(p − q) ≥ rhs`, written `−normal·p ≤ −(rhs + normal·q)`.
    fn half_plane(normal: [f64; 2], rhs: f64, q: Pose) -> Self {
        PositionRow {
            a: [-normal[0], -normal[1]],
            b: -(rhs + normal[0] * q[0] + normal[1] * q[1]),
        }
    }
}

/// The convex modes' row at step `t` against `pair`:
/// `normal·(p − q) ≥ min(want, normal·(p̄ − q))`, written `−normal·p ≤ −(rhs + normal·q)`.
fn separating_row(
    s: &MpcSettings,
    dt: f64,
    nominal: &[Pose],
    pose: &Pose,
    pair: &CollisionPair,
    t: usize,
) -> PositionRow {
    let d = s.d_min + s.d_margin;
    let q = pair.poses[t];
    let nom = [nominal[t][0], nominal[t][1]];
    let unit = pair.direction_to(nom, t, pose);
    let distance = dist(&nom, &q);
    // Turn only as much as the pair is closing in: full for a head-on encounter at full
    // speed, none for a robot that stands, follows or moves away.
    let closing = if pair.standing || t == 0 {
        0.0
    } else {
        let q0 = pair.poses[t - 1];
        let rel = [
            (q[0] - q0[0]) - (nominal[t][0] - nominal[t - 1][0]),
            (q[1] - q0[1]) - (nominal[t][1] - nominal[t - 1][1]),
        ];
        ((rel[0] * unit[0] + rel[1] * unit[1]) / (2.0 * s.v_max * dt)).clamp(0.0, 1.0)
    };
    let turn = closing * yield_angle(distance, d, s.yield_angle_deg);
    let dir = rotate(unit, turn);
    let (normal, want) = match s.collision {
        CollisionMode::Manhattan => {
            let (sx, sy) = manhattan_face([nom[0] - q[0], nom[1] - q[1]], dir);
            ([sx, sy], std::f64::consts::SQRT_2 * d)
        }
        _ => (dir, d),
    };
    let at_nominal = normal[0] * (nom[0] - q[0]) + normal[1] * (nom[1] - q[1]);
    PositionRow::half_plane(normal, want.min(at_nominal), q)
}

/// The row at step `t` of a QP linearised about another trajectory than the nominal (`about`,
/// a turn-then-drive guess): the half-plane square to the line from the neighbour's prediction to
/// `about`'s position, `n·(p − q) ≥ min(d, ‖p̄ − q‖)`. Any position on its side keeps at least the
/// distance the nominal keeps (capped at `d`), which is what the safety filter asks; unturned,
/// since this QP is only tried for a robot that stands.
fn row_about_guess(
    s: &MpcSettings,
    nominal: &[Pose],
    about: &[Pose],
    pose: &Pose,
    pair: &CollisionPair,
    t: usize,
) -> PositionRow {
    let d = s.d_min + s.d_margin;
    let q = pair.poses[t];
    let normal = pair.direction_to([about[t][0], about[t][1]], t, pose);
    PositionRow::half_plane(normal, d.min(dist(&nominal[t], &q)), q)
}

/// Mode `paper`, eqs. (13)–(14) at step `t` against the `j`-th pair, with its slack and
/// auxiliaries; a step without a row has its slack pinned to 0 by its cost and one bound.
fn add_paper_rows(
    b: &mut QpBuilder,
    s: &MpcSettings,
    layout: &VarLayout,
    j: usize,
    t: usize,
    q: Pose,
    active: bool,
) {
    let t_len = s.horizon;
    let slack = layout.s_collision.start + j * t_len + (t - 1);
    b.linear(slack, s.lambda_s);
    if !active {
        b.at_most(&[(slack, -1.0)], 0.0);
        return;
    }
    b.bounds(slack, 0.0, s.s_max);
    let ax = layout.aux.start + 2 * (j * t_len + (t - 1));
    let ay = ax + 1;
    b.linear(ax, s.lambda_a);
    b.linear(ay, s.lambda_a);
    let (x, y) = (xi(layout, t, 0), xi(layout, t, 1));
    // |x - qx| <= a_x, |y - qy| <= a_y
    b.at_most(&[(x, 1.0), (ax, -1.0)], q[0]);
    b.at_most(&[(x, -1.0), (ax, -1.0)], -q[0]);
    b.at_most(&[(y, 1.0), (ay, -1.0)], q[1]);
    b.at_most(&[(y, -1.0), (ay, -1.0)], -q[1]);
    // a_x + a_y + s >= d_min, a >= 0
    b.at_most(&[(ax, -1.0), (ay, -1.0), (slack, -1.0)], -s.d_min);
    b.at_most(&[(ax, -1.0)], 0.0);
    b.at_most(&[(ay, -1.0)], 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_on_normals_turn_both_robots_right() {
        // Robot A at the origin heading +x, robot B at (2, 0) heading -x.
        let ua = separation_direction([0.0, 0.0], [2.0, 0.0], [0.0, 0.0], [2.0, 0.0]);
        let ub = separation_direction([2.0, 0.0], [0.0, 0.0], [2.0, 0.0], [0.0, 0.0]);
        let phi = yield_angle(2.0, 0.31, 45.0);
        assert!((phi - 45f64.to_radians()).abs() < 1e-12);
        let (na, nb) = (rotate(ua, phi), rotate(ub, phi));
        // A's allowed side leans to -y (its right), B's to +y (its right).
        assert!(na[1] < 0.0 && nb[1] > 0.0, "{na:?} {nb:?}");
        assert!((na[0].hypot(na[1]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_turn_never_cuts_off_the_nominal() {
        for k in 0..200 {
            let distance = 0.2 + k as f64 * 0.01;
            let phi = yield_angle(distance, 0.31, 45.0);
            assert!(phi >= 0.0 && phi <= 45f64.to_radians() + 1e-12);
            if distance >= 0.31 {
                assert!(distance * phi.cos() >= 0.31 - 1e-12, "{distance} {phi}");
            } else {
                assert_eq!(phi, 0.0);
            }
        }
    }

    #[test]
    fn coincident_predictions_fall_back_to_current_offset() {
        let n = separation_direction([1.0, 1.0], [1.0, 1.0], [0.0, 1.0], [1.0, 1.0]);
        assert!((n[0] + 1.0).abs() < 1e-12 && n[1].abs() < 1e-12);
        let n = separation_direction([1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0]);
        assert_eq!(n, [1.0, 0.0]);
    }
}
