//! The local QP of one cycle, part by part: cost, dynamics, input bounds, heading trust region,
//! arena, terminal guiding box, collision rows ([`crate::collision`]). Every part writes through
//! the same [`VarLayout`]; [`build`] puts them together.
//!
//! The cycle's own QP is linearised about the *nominal*: the robot's previous plan shifted to
//! this tick (padded at rest) and rolled out with the exact unicycle from the measured state. The
//! nominal satisfies every hard row (dynamics exactly through the affine term; bounds and
//! collision rows because their right-hand sides are capped by the nominal's own values), so that
//! QP is always feasible; only the terminal box is soft. A robot whose plan barely moves also
//! tries the QP linearised about turn-then-drive guesses ([`Problem::guess`],
//! [`turn_then_drive`]): those may be infeasible and are then dropped; their rows still keep the
//! nominal's distances, and every answer goes through the same safety filter.

use crate::collision::{add_collision_rows, step_is_active, CollisionPair};
use crate::controller::Neighbour;
use crate::qp::{QpBuilder, QpProblem, VarLayout};
use crate::safety::usable;
use common::messages::Pose;
use common::model::{dist, jacobians_midpoint, wrap_angle, Input};
use common::scenario::Arena;
use common::{CollisionMode, MpcSettings};

/// What one cycle's QP is built from.
#[derive(Debug, Clone, Copy)]
pub struct Problem<'a> {
    pub id: u32,
    pub settings: &'a MpcSettings,
    pub dt: f64,
    pub arena: &'a Arena,
    pub robot_radius: f64,
    /// The measured state.
    pub pose: Pose,
    pub neighbours: &'a [Neighbour],
    /// The nominal: `T` inputs and their exact rollout (`T + 1` poses, `nominal[0] = pose`).
    pub nominal_inputs: &'a [Input],
    pub nominal: &'a [Pose],
    /// A turn-then-drive guess to linearise the model about instead of the nominal (dynamics,
    /// look-ahead point, heading pull, heading trust region, collision rows): `(inputs, their
    /// exact rollout)`. It gives the QP back the turns a model linearised at rest cannot see (see
    /// `crate::controller`); the rows still never ask more than the distance the nominal keeps.
    /// `None`: the cycle's own QP, about the nominal.
    pub guess: Option<(&'a [Input], &'a [Pose])>,
    /// The point the cost and the terminal box pull the look-ahead point towards.
    pub target: [f64; 2],
    /// A heading to face (the operator's, once at the final goal).
    pub facing: Option<f64>,
}

/// The QP of one cycle, with what it was built from.
#[derive(Debug, Clone)]
pub struct LocalQp {
    pub qp: QpProblem,
    /// Neighbours with at least one collision row in the QP.
    pub active: Vec<u32>,
    /// The point the cost and the terminal box pull towards (goal, or a detour waypoint).
    pub target: [f64; 2],
}

/// The variable layout: states `x_0..=x_T`, inputs `u_0..u_T`, the terminal box's slack, and in
/// mode `paper` the paper's slacks and auxiliaries per (pair, step).
pub fn layout(t_len: usize, pairs: usize, mode: CollisionMode) -> VarLayout {
    let n_x = 3 * (t_len + 1);
    let n_u = 2 * t_len;
    let paper = mode == CollisionMode::Paper;
    let n_slack = if paper { pairs * t_len } else { 0 };
    let n_aux = 2 * n_slack;
    let s0 = n_x + n_u + 1;
    VarLayout {
        x: 0..n_x,
        u: n_x..n_x + n_u,
        s_terminal: n_x + n_u,
        s_collision: s0..s0 + n_slack,
        aux: s0 + n_slack..s0 + n_slack + n_aux,
        n: s0 + n_slack + n_aux,
    }
}

fn xi(l: &VarLayout, t: usize, k: usize) -> usize {
    l.x.start + 3 * t + k
}
fn ui(l: &VarLayout, t: usize, k: usize) -> usize {
    l.u.start + 2 * t + k
}

/// The look-ahead point `h = p + ℓ (cos θ, sin θ)` linearised in θ about the nominal heading:
/// per coordinate, the terms on `(p_k, θ)` and the constant.
fn lookahead_terms(
    l: &VarLayout,
    t: usize,
    nominal: &Pose,
    ell: f64,
) -> [([(usize, f64); 2], f64); 2] {
    let th = nominal[2];
    let (s, c) = th.sin_cos();
    [
        (
            [(xi(l, t, 0), 1.0), (xi(l, t, 2), -ell * s)],
            ell * (c + s * th),
        ),
        (
            [(xi(l, t, 1), 1.0), (xi(l, t, 2), ell * c)],
            ell * (s - c * th),
        ),
    ]
}

impl Problem<'_> {
    /// The trajectory the model is linearised about: the guess, else the nominal.
    pub fn about(&self) -> (&[Input], &[Pose]) {
        self.guess.unwrap_or((self.nominal_inputs, self.nominal))
    }
}

/// Which neighbours get collision rows: usable predictions with at least one step that could be
/// violated ([`step_is_active`]).
pub fn active_pairs<'a>(p: &Problem<'a>) -> Vec<CollisionPair<'a>> {
    let t_len = p.settings.horizon;
    p.neighbours
        .iter()
        .filter(|n| n.id != p.id && usable(n, t_len))
        .filter(|n| {
            (1..=t_len).any(|t| step_is_active(p.settings, p.dt, t, p.nominal[t], n.poses[t]))
        })
        .map(|n| CollisionPair {
            id: n.id,
            poses: &n.poses,
            standing: crate::planner::is_standing(n),
        })
        .collect()
}

/// Tracking of the target by the look-ahead point on every predicted state (the last one
/// weighted `terminal_weight` times), heading towards the target ([`heading_reference`]: the
/// bearing, the axis through it when near, or the operator's heading once there), input effort, the terminal slack's penalty.
pub fn add_cost(b: &mut QpBuilder, l: &VarLayout, p: &Problem) {
    let s = p.settings;
    let t_len = s.horizon;
    for t in 1..=t_len {
        let w = if t == t_len { s.terminal_weight } else { 1.0 };
        let nom = p.about().1[t];
        for (k, (terms, constant)) in lookahead_terms(l, t, &nom, s.lookahead)
            .into_iter()
            .enumerate()
        {
            b.square(&terms, p.target[k] - constant, w * s.q[k]);
        }
        let (heading_w, heading_ref) = heading_reference(&nom, p.target, p.facing, s);
        b.square(&[(xi(l, t, 2), 1.0)], heading_ref, w * heading_w);
    }
    for t in 0..t_len {
        b.quadratic(ui(l, t, 0), s.r[0]);
        b.quadratic(ui(l, t, 1), s.r[1]);
    }
    b.linear(l.s_terminal, s.lambda_terminal);
}

/// The curvature that linearising the model in the heading leaves out, put back as cost (the
/// second-order term of sequential quadratic programming, with the costate read off the
/// trajectory the model is linearised about).
///
/// Linearised, a turn by `δφ` moves the robot sideways by `v dt δφ` per step and costs it no
/// progress along its way, where the unicycle moves on a circle: `v dt (cos δφ − 1)` of progress
/// is lost, second order in `δφ`. A target beyond the horizon's reach (`R` metres away, `D =
/// v T dt` of reach) is then a lateral error of `R sin(bearing − θ)` that the linearised QP
/// turns to correct `R / D` times too far, up to the heading trust region; the next cycle,
/// linearised about that overshoot, turns back as far. Measured: one robot alone, driving 3 m
/// to a goal, alternated `ω = ±0.5 rad/s` every tick for 7 s (its plans ending 0.1 rad either
/// side of the bearing in turn); in the 8-robot circle 2.5 sign changes of `ω` per robot-second
/// while driving.
///
/// The term: step `s`'s midpoint heading `φ_s = θ_s + ½ ω_s dt` moves the position by
/// `v_s dt (cos φ_s, sin φ_s)`, whose second derivative in `φ_s` is `−v_s dt e(φ_s)`. Weighted by
/// the position costate after step `s`, `λ = Σ_{t>s} 2 w_t Q (h_t − g)` (the cost's gradient
/// carried back; `h_t` the look-ahead point, `g` the target, `w_t` the terminal weight), the
/// Lagrangian's curvature in `φ_s` is `2 v_s dt Σ_{t>s} w_t Q (g − h_t)·e(φ_s)`: positive while
/// the target lies ahead. The look-ahead point's own rotation adds `2 w_t ℓ Q (g − h_t)·e(θ_t)`
/// at each step. Each is added as `½ curvature · (φ − φ̄)²` about the linearisation trajectory,
/// only where positive, so the QP stays convex; where it is added, the QP's curvature in the
/// heading is the unicycle's, as far as the costate carried back (which leaves out the heading
/// terms) is the true one. It is cost only: the rows, and so the safety argument, are unchanged.
pub fn add_turning_curvature(b: &mut QpBuilder, l: &VarLayout, p: &Problem) {
    let s = p.settings;
    let t_len = s.horizon;
    let (inputs, poses) = p.about();
    let q = [s.q[0], s.q[1]];
    // `pull[t] = w_t Q (g − h_t)`, per coordinate.
    let pull: Vec<[f64; 2]> = (0..=t_len)
        .map(|t| {
            if t == 0 {
                return [0.0, 0.0];
            }
            let w = if t == t_len { s.terminal_weight } else { 1.0 };
            let (sn, cs) = poses[t][2].sin_cos();
            let h = [
                poses[t][0] + s.lookahead * cs,
                poses[t][1] + s.lookahead * sn,
            ];
            [
                w * q[0] * (p.target[0] - h[0]),
                w * q[1] * (p.target[1] - h[1]),
            ]
        })
        .collect();
    let mut carried = [0.0, 0.0];
    for st in (0..t_len).rev() {
        carried = [carried[0] + pull[st + 1][0], carried[1] + pull[st + 1][1]];
        let phi = poses[st][2] + 0.5 * p.dt * inputs[st][1];
        let (sn, cs) = phi.sin_cos();
        let half_curvature = inputs[st][0] * p.dt * (carried[0] * cs + carried[1] * sn);
        if half_curvature > 0.0 {
            b.square(
                &[(xi(l, st, 2), 1.0), (ui(l, st, 1), 0.5 * p.dt)],
                phi,
                half_curvature,
            );
        }
    }
    for (t, pt) in pull.iter().enumerate().skip(1) {
        let (sn, cs) = poses[t][2].sin_cos();
        let half_curvature = s.lookahead * (pt[0] * cs + pt[1] * sn);
        if half_curvature > 0.0 {
            b.square(&[(xi(l, t, 2), 1.0)], poses[t][2], half_curvature);
        }
    }
}

/// The heading the predicted state `nom` is pulled towards, and the weight of the pull, unwrapped
/// next to `nom`'s heading.
///
/// Far from the target (beyond `heading_deweight_radius`): the bearing to it. Near it, the *axis*
/// through the target: the bearing or its opposite, whichever is closer to the nominal heading, so
/// the robot may back onto a goal behind it rather than turn around it. This is what keeps the
/// linearised model controllable at rest: about `v = 0` the position rows cannot see that turning
/// and then driving reaches a goal beside the robot (the look-ahead point alone gives a lever of
/// `lookahead·δθ`, 3 cm per radian, and robots crawled 7 cm off their goals for seconds), while
/// the heading is a state that `ω` moves directly. The pull is full down to the goal tolerance
/// and fades to nothing at half of it, where the bearing of a point a few cm away is noise (the
/// robot has arrived by then); an operator's final heading (`facing`) is tracked instead.
fn heading_reference(
    nom: &Pose,
    target: [f64; 2],
    facing: Option<f64>,
    s: &MpcSettings,
) -> (f64, f64) {
    let to_goal = [target[0] - nom[0], target[1] - nom[1]];
    let d = to_goal[0].hypot(to_goal[1]);
    let bearing = to_goal[1].atan2(to_goal[0]);
    let unwrapped = |h: f64| nom[2] + wrap_angle(h - nom[2]);
    if d >= s.heading_deweight_radius {
        return (s.q[2], unwrapped(bearing));
    }
    if let Some(h) = facing {
        return (s.q[2], unwrapped(h));
    }
    // Full weight down to the tolerance: between 2 and 1 tolerances (where it used to fade) a robot
    // that had passed its goal with a few cm to spare lost the only pull that turns it back, and
    // the look-ahead lever alone (3 cm per radian against the turn's cost) took 3–5 s to cover
    // the last 1–2 cm (measured on dense random scenes: the last robot of 4 in 10).
    let half = 0.5 * s.goal_tolerance;
    let fade = ((d - half) / half).clamp(0.0, 1.0);
    let forward = wrap_angle(bearing - nom[2]);
    let axis = if forward.abs() <= std::f64::consts::FRAC_PI_2 {
        forward
    } else {
        wrap_angle(forward + std::f64::consts::PI)
    };
    (s.q[2] * fade, nom[2] + axis)
}

/// Initial condition, then the LTV dynamics with the affine term
/// `x_{t+1} = A_t x_t + B_t u_t + c_t`, `c_t = f(x̄_t, ū_t) − A_t x̄_t − B_t ū_t`, where `f` is the
/// exact unicycle (the nominal's own rollout), so the nominal satisfies the dynamics exactly.
pub fn add_dynamics(b: &mut QpBuilder, l: &VarLayout, p: &Problem) {
    for k in 0..3 {
        b.equal(&[(xi(l, 0, k), 1.0)], p.pose[k]);
    }
    for t in 0..p.settings.horizon {
        let (inputs, poses) = p.about();
        let (xb, ub) = (poses[t], inputs[t]);
        let (a, bm) = jacobians_midpoint(&xb, &ub, p.dt);
        let f = poses[t + 1];
        for r in 0..3 {
            let c = f[r]
                - (0..3).map(|j| a[r][j] * xb[j]).sum::<f64>()
                - (0..2).map(|j| bm[r][j] * ub[j]).sum::<f64>();
            let mut terms = vec![(xi(l, t + 1, r), 1.0)];
            terms.extend((0..3).map(|j| (xi(l, t, j), -a[r][j])));
            terms.extend((0..2).map(|j| (ui(l, t, j), -bm[r][j])));
            b.equal(&terms, c);
        }
    }
}

/// Input bounds, and the heading trust region `|θ_t − θ̄_t| ≤ trust_heading`. Without the trust
/// region the QP uses the `−v dt sin θ̄ δθ` coupling as a lever and plans trajectories no unicycle
/// can drive (measured: 0.7 m off within 2 s).
pub fn add_input_bounds(b: &mut QpBuilder, l: &VarLayout, p: &Problem) {
    let s = p.settings;
    for t in 0..s.horizon {
        b.bounds(ui(l, t, 0), s.v_min, s.v_max);
        b.bounds(ui(l, t, 1), -s.omega_max, s.omega_max);
    }
    for t in 1..=s.horizon {
        let th = p.about().1[t][2];
        b.bounds(xi(l, t, 2), th - s.trust_heading, th + s.trust_heading);
    }
}

/// The arena shrunk by the robot's radius (and `d_margin`, for the linearisation error), never
/// tighter than the nominal at that step. A wall the robot cannot reach within the horizon needs
/// no row; a wall it can reach gets a row at *every* step — at a step where it is out of reach the
/// row cannot bind (every plan stays within `v·dt·t` of the current pose), and a fixed set of rows
/// per wall keeps the QP's sparsity pattern, which [`crate::qp::SolverCache`] reuses, from
/// changing as the wall comes into reach step by step.
pub fn add_arena_rows(b: &mut QpBuilder, l: &VarLayout, p: &Problem) {
    let s = p.settings;
    let r = p.robot_radius + s.d_margin;
    let reach_at = |t: usize| s.v_max.max(-s.v_min) * p.dt * t as f64 + 1e-9;
    let bound = |t: usize, k: usize| {
        (
            (p.arena.min[k] + r).min(p.nominal[t][k]),
            (p.arena.max[k] - r).max(p.nominal[t][k]),
        )
    };
    for k in 0..2 {
        let steps = 1..=s.horizon;
        let near_low = steps
            .clone()
            .any(|t| p.pose[k] - reach_at(t) < bound(t, k).0);
        let near_high = steps
            .clone()
            .any(|t| p.pose[k] + reach_at(t) > bound(t, k).1);
        for t in steps {
            let (lo, hi) = bound(t, k);
            if near_low {
                b.at_most(&[(xi(l, t, k), -1.0)], -lo);
            }
            if near_high {
                b.at_most(&[(xi(l, t, k), 1.0)], hi);
            }
        }
    }
}

/// Subgoal `h + alpha (target − h)` from the look-ahead point `h`, clamped to what the robot can
/// reach within the horizon, and the box half-width `eps(k)`, shrinking with the distance to the
/// target, clamped.
pub fn terminal_box(p: &Problem) -> ([f64; 2], f64) {
    let s = p.settings;
    let h = lookahead_point(&p.pose, s.lookahead);
    let d = dist(&h, &p.target);
    let reach = s.reach_fraction * s.v_max * s.horizon as f64 * p.dt;
    let step = (s.alpha * d).min(reach);
    let sub = if d > 1e-12 {
        [
            h[0] + step * (p.target[0] - h[0]) / d,
            h[1] + step * (p.target[1] - h[1]) / d,
        ]
    } else {
        p.target
    };
    (sub, (s.eps_gain * d).clamp(s.eps_min, s.eps_max))
}

/// The point `lookahead` ahead of the axle.
pub fn lookahead_point(pose: &Pose, ell: f64) -> [f64; 2] {
    [pose[0] + ell * pose[2].cos(), pose[1] + ell * pose[2].sin()]
}

/// The soft terminal guiding box on the look-ahead point at step `T`: it guides, it never makes
/// the QP infeasible (slack, penalised by `lambda_terminal`).
pub fn add_terminal_box(b: &mut QpBuilder, l: &VarLayout, p: &Problem) {
    let s = p.settings;
    let t_len = s.horizon;
    let (sub, eps) = terminal_box(p);
    for (k, (terms, constant)) in lookahead_terms(l, t_len, &p.about().1[t_len], s.lookahead)
        .into_iter()
        .enumerate()
    {
        let (st, up, down) = (l.s_terminal, sub[k] + eps, sub[k] - eps);
        b.at_most(&[terms[0], terms[1], (st, -1.0)], up - constant);
        b.at_most(
            &[
                (terms[0].0, -terms[0].1),
                (terms[1].0, -terms[1].1),
                (st, -1.0),
            ],
            -(down - constant),
        );
    }
    b.at_most(&[(l.s_terminal, -1.0)], 0.0);
}

/// The cost of a plan as the robot would drive it: the QP's cost terms evaluated on the exact
/// rollout `poses` of `inputs` (no linearisation), the terminal box's violation at its penalty.
/// What plans from QPs linearised about different trajectories are compared by.
pub fn rollout_cost(p: &Problem, poses: &[Pose], inputs: &[Input]) -> f64 {
    let s = p.settings;
    let t_len = s.horizon;
    let mut cost = 0.0;
    for (t, pose) in poses.iter().enumerate().take(t_len + 1).skip(1) {
        let w = if t == t_len { s.terminal_weight } else { 1.0 };
        let h = lookahead_point(pose, s.lookahead);
        cost += w * (s.q[0] * (h[0] - p.target[0]).powi(2) + s.q[1] * (h[1] - p.target[1]).powi(2));
        let (heading_w, heading_ref) = heading_reference(pose, p.target, p.facing, s);
        cost += w * heading_w * (pose[2] - heading_ref).powi(2);
    }
    cost += inputs
        .iter()
        .map(|u| s.r[0] * u[0] * u[0] + s.r[1] * u[1] * u[1])
        .sum::<f64>();
    let (sub, eps) = terminal_box(p);
    let h = lookahead_point(&poses[t_len.min(poses.len() - 1)], s.lookahead);
    let outside = (0..2)
        .map(|k| (h[k] - sub[k]).abs() - eps)
        .fold(0.0, f64::max);
    cost + s.lambda_terminal * outside
}

/// Inputs that turn the robot on the spot towards `heading` (as fast as `omega_max` allows),
/// then drive it straight at `speed`: a trajectory to linearise about where the robot stands
/// still, so that the QP sees what turning first and then driving reaches.
pub fn turn_then_drive(
    pose: &Pose,
    heading: f64,
    speed: f64,
    s: &MpcSettings,
    dt: f64,
) -> Vec<Input> {
    let mut th = pose[2];
    (0..s.horizon)
        .map(|_| {
            let e = wrap_angle(heading - th);
            let w = (e / dt).clamp(-s.omega_max, s.omega_max);
            let v = if e.abs() < 0.3 { speed } else { 0.0 };
            th += w * dt;
            [v, w]
        })
        .collect()
}

/// The whole QP of one cycle.
pub fn build(p: &Problem) -> LocalQp {
    let pairs = active_pairs(p);
    let l = layout(p.settings.horizon, pairs.len(), p.settings.collision);
    let mut b = QpBuilder::new(l.clone());
    add_cost(&mut b, &l, p);
    add_turning_curvature(&mut b, &l, p);
    add_dynamics(&mut b, &l, p);
    add_input_bounds(&mut b, &l, p);
    add_arena_rows(&mut b, &l, p);
    add_terminal_box(&mut b, &l, p);
    add_collision_rows(&mut b, &l, p, &pairs);
    LocalQp {
        active: pairs.iter().map(|c| c.id).collect(),
        qp: b.finish(),
        target: p.target,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn close(a: f64, b: f64) -> bool {
        wrap_angle(a - b).abs() < 1e-9
    }

    #[test]
    fn turn_then_drive_turns_on_the_spot_then_drives_straight() {
        let s = MpcSettings::default();
        let u = turn_then_drive(&[0.0, 0.0, 0.0], FRAC_PI_2, 0.1, &s, 0.1);
        assert_eq!(u.len(), s.horizon);
        let poses = common::model::rollout_exact(&[0.0, 0.0, 0.0], &u, 0.1);
        // A quarter turn at 2.84 rad/s takes 6 steps; it drives only once nearly facing the way.
        assert!(
            u[..4].iter().all(|u| u[0] == 0.0 && u[1] == s.omega_max),
            "{u:?}"
        );
        assert!(close(poses[s.horizon][2], FRAC_PI_2));
        assert!(u[8..].iter().all(|u| u[0] == 0.1), "{u:?}");
        let end = poses[s.horizon];
        assert!(end[0].abs() < 0.01 && end[1] > 0.1, "{end:?}");
    }

    #[test]
    fn the_rollout_cost_prefers_the_plan_that_gets_closer() {
        let s = MpcSettings::default();
        let arena = Arena {
            min: [-3.0, -3.0],
            max: [3.0, 3.0],
        };
        let x0 = [0.0, 0.0, 0.0];
        let rest = vec![[0.0, 0.0]; s.horizon];
        let rest_poses = common::model::rollout_exact(&x0, &rest, 0.1);
        let p = Problem {
            id: 0,
            settings: &s,
            dt: 0.1,
            arena: &arena,
            robot_radius: 0.105,
            pose: x0,
            neighbours: &[],
            nominal_inputs: &rest,
            nominal: &rest_poses,
            guess: None,
            target: [0.0, 1.0],
            facing: None,
        };
        let cost = |u: &[Input]| rollout_cost(&p, &common::model::rollout_exact(&x0, u, 0.1), u);
        let turning = turn_then_drive(&x0, FRAC_PI_2, 0.2, &s, 0.1);
        let away = turn_then_drive(&x0, -FRAC_PI_2, 0.2, &s, 0.1);
        assert!(
            cost(&turning) < cost(&rest),
            "{} {}",
            cost(&turning),
            cost(&rest)
        );
        assert!(cost(&away) > cost(&rest), "{} {}", cost(&away), cost(&rest));
    }

    #[test]
    fn far_from_the_target_the_heading_is_its_bearing() {
        let s = MpcSettings::default();
        let (w, h) = heading_reference(&[0.0, 0.0, 0.0], [0.0, -2.0], None, &s);
        assert_eq!(w, s.q[2]);
        assert!(close(h, -FRAC_PI_2), "{h}");
    }

    #[test]
    fn near_the_target_the_heading_is_the_axis_through_it() {
        let s = MpcSettings::default();
        // 12 cm behind the robot: back onto it rather than turn around.
        let (w, h) = heading_reference(&[0.0, 0.0, 0.0], [-0.12, 0.01], None, &s);
        assert_eq!(w, s.q[2]);
        assert!(wrap_angle(h).abs() < 0.1, "{h}");
        // Beside it: turn a quarter, either way is the same axis.
        let (_, h) = heading_reference(&[0.0, 0.0, 0.3], [0.0, 0.12], None, &s);
        assert!(close(h, FRAC_PI_2), "{h}");
        // The result is unwrapped next to the nominal heading.
        let (_, h) = heading_reference(&[0.0, 0.0, 4.0 * PI], [0.12, 0.0], None, &s);
        assert!((h - 4.0 * PI).abs() < 1e-9, "{h}");
    }

    #[test]
    fn the_pull_fades_inside_the_tolerance_and_an_operator_heading_wins() {
        let s = MpcSettings::default();
        let tol = s.goal_tolerance;
        let at = |d: f64| heading_reference(&[0.0, 0.0, 0.0], [0.0, d], None, &s).0;
        assert_eq!(at(0.45 * tol), 0.0);
        assert!((at(0.75 * tol) - 0.5 * s.q[2]).abs() < 1e-9);
        assert_eq!(at(tol), s.q[2]);
        assert_eq!(at(1.5 * tol), s.q[2]);
        let (w, h) = heading_reference(&[0.0, 0.0, 0.0], [0.0, 0.01], Some(1.0), &s);
        assert_eq!(w, s.q[2]);
        assert!(close(h, 1.0));
    }
}
