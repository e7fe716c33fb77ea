//! On-demand collision constraints, one row per (active neighbour, step), in three modes.
//!
//! With own position `p_t`, the neighbour's predicted `q_t`, our nominal `p̄_t` and slack
//! `s ∈ [0, s_max]` (cost `lambda_s * s`):
//! * [`CollisionMode::Hyperplane`]: `n_t·(p_t − q_t) ≥ d_min − s`, `n_t` the unit vector from
//!   `q_t` to `p̄_t` (the linearisation of `‖p − q‖ ≥ d_min`), turned by `yield_angle_deg`.
//! * [`CollisionMode::Manhattan`]: `sx(x_t − qx) + sy(y_t − qy) ≥ √2·d_min − s`, signs from the
//!   predicted offset ([`manhattan_face`]): an L1 distance of `√2·d` guarantees a Euclidean one of
//!   `d`.
//! * [`CollisionMode::Paper`]: eqs. (13)–(14) verbatim, `|x_t − qx| ≤ a_x`, `|y_t − qy| ≤ a_y`,
//!   `a_x + a_y + s ≥ d_min`, cost `lambda_a (a_x + a_y)`. Any positions satisfy it with
//!   `a_x = max(|dx|, d_min)`, `a_y = |dy|`, `s = 0`: it restricts nothing.

use crate::qp::{QpBuilder, VarLayout};
use common::messages::Pose;
use common::{CollisionMode, MpcSettings};

/// A neighbour whose constraint is switched on, with its predicted poses `t = 0..=T`.
#[derive(Debug, Clone, Copy)]
pub struct CollisionPair<'a> {
    pub id: u32,
    pub poses: &'a [Pose],
}

/// The separation direction at one step: from the neighbour's prediction to our nominal,
/// falling back to the current offset, then to +x, when the predictions coincide; then turned
/// counter-clockwise by `yield_deg` so that both robots of a head-on pair pass on their right.
pub fn separation_direction(
    nominal: [f64; 2],
    other: [f64; 2],
    now: [f64; 2],
    other_now: [f64; 2],
    yield_deg: f64,
) -> [f64; 2] {
    let mut d = [nominal[0] - other[0], nominal[1] - other[1]];
    if d[0].hypot(d[1]) < 1e-6 {
        d = [now[0] - other_now[0], now[1] - other_now[1]];
    }
    let norm = d[0].hypot(d[1]);
    let d = if norm < 1e-6 {
        [1.0, 0.0]
    } else {
        [d[0] / norm, d[1] / norm]
    };
    let (s, c) = yield_deg.to_radians().sin_cos();
    [c * d[0] - s * d[1], s * d[0] + c * d[1]]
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

/// Whether a step of an active pair needs a constraint: its predicted distance is below
/// `d_activate` (Algorithm 1's test, applied per step as well as per neighbour).
fn step_is_active(s: &MpcSettings, nominal: Pose, other: Pose) -> bool {
    (nominal[0] - other[0]).hypot(nominal[1] - other[1]) < s.d_activate
}

/// Appends every collision row (and the slack bounds) to `b`.
pub fn add_collision_rows(
    b: &mut QpBuilder,
    s: &MpcSettings,
    layout: &VarLayout,
    nominal: &[Pose],
    pose: &Pose,
    pairs: &[CollisionPair],
) {
    let t_len = s.horizon;
    let xi = |t: usize, k: usize| layout.x.start + 3 * t + k;
    for (j, pair) in pairs.iter().enumerate() {
        for t in 1..=t_len {
            let slack = layout.s_collision.start + j * t_len + (t - 1);
            b.linear(slack, s.lambda_s);
            let q = pair.poses[t];
            if !step_is_active(s, nominal[t], q) {
                // A step beyond d_activate gets no collision row; its slack is pinned to 0 by
                // its cost and a single bound.
                b.at_most(&[(slack, -1.0)], 0.0);
                continue;
            }
            b.bounds(slack, 0.0, s.s_max);
            let dir = separation_direction(
                [nominal[t][0], nominal[t][1]],
                [q[0], q[1]],
                [pose[0], pose[1]],
                [pair.poses[0][0], pair.poses[0][1]],
                s.yield_angle_deg,
            );
            match s.collision {
                CollisionMode::Hyperplane => {
                    // -n·p - s <= -(d_min + n·q)
                    b.at_most(
                        &[(xi(t, 0), -dir[0]), (xi(t, 1), -dir[1]), (slack, -1.0)],
                        -(s.d_min + dir[0] * q[0] + dir[1] * q[1]),
                    );
                }
                CollisionMode::Manhattan => {
                    let off = [nominal[t][0] - q[0], nominal[t][1] - q[1]];
                    let (sx, sy) = manhattan_face(off, dir);
                    let d = std::f64::consts::SQRT_2 * s.d_min;
                    b.at_most(
                        &[(xi(t, 0), -sx), (xi(t, 1), -sy), (slack, -1.0)],
                        -(d + sx * q[0] + sy * q[1]),
                    );
                }
                CollisionMode::Paper => {
                    let ax = layout.aux.start + 2 * (j * t_len + (t - 1));
                    let ay = ax + 1;
                    b.linear(ax, s.lambda_a);
                    b.linear(ay, s.lambda_a);
                    // |x - qx| <= a_x, |y - qy| <= a_y
                    b.at_most(&[(xi(t, 0), 1.0), (ax, -1.0)], q[0]);
                    b.at_most(&[(xi(t, 0), -1.0), (ax, -1.0)], -q[0]);
                    b.at_most(&[(xi(t, 1), 1.0), (ay, -1.0)], q[1]);
                    b.at_most(&[(xi(t, 1), -1.0), (ay, -1.0)], -q[1]);
                    // a_x + a_y + s >= d_min, a >= 0
                    b.at_most(&[(ax, -1.0), (ay, -1.0), (slack, -1.0)], -s.d_min);
                    b.at_most(&[(ax, -1.0)], 0.0);
                    b.at_most(&[(ay, -1.0)], 0.0);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_on_normals_turn_both_robots_right() {
        // Robot A at the origin heading +x, robot B at (2, 0) heading -x.
        let na = separation_direction([0.0, 0.0], [2.0, 0.0], [0.0, 0.0], [2.0, 0.0], 15.0);
        let nb = separation_direction([2.0, 0.0], [0.0, 0.0], [2.0, 0.0], [0.0, 0.0], 15.0);
        // A's allowed side leans to -y (its right), B's to +y (its right).
        assert!(na[1] < 0.0 && nb[1] > 0.0, "{na:?} {nb:?}");
        assert!((na[0].hypot(na[1]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn coincident_predictions_fall_back_to_current_offset() {
        let n = separation_direction([1.0, 1.0], [1.0, 1.0], [0.0, 1.0], [1.0, 1.0], 0.0);
        assert!((n[0] + 1.0).abs() < 1e-12 && n[1].abs() < 1e-12);
        let n = separation_direction([1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0], 0.0);
        assert_eq!(n, [1.0, 0.0]);
    }
}
