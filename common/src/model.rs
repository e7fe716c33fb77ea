//! The unicycle, defined once: exact integration for the world, the midpoint discretisation and its
//! Jacobians for the controller's linearisation, and angle helpers.
//!
//! State `[x, y, theta]`, input `[v, omega]`. The simulator integrates a zero-order-hold input
//! exactly ([`step_exact`]); the controller predicts with the midpoint rule ([`step_midpoint`]),
//! whose one-step error against the exact solution is `O(v dt (omega dt)^2)` — under 0.1 mm per
//! step at TurtleBot3 speeds — and which, unlike the exact formula, is smooth at `omega = 0`.

use std::f64::consts::PI;

/// `[x, y, theta]` in metres and radians.
pub type State = [f64; 3];
/// `[v, omega]` in m/s and rad/s.
pub type Input = [f64; 2];

/// Wraps an angle into `(-pi, pi]`.
pub fn wrap_angle(a: f64) -> f64 {
    let mut r = (a + PI).rem_euclid(2.0 * PI) - PI;
    if r <= -PI {
        r += 2.0 * PI;
    }
    r
}

/// Exact solution of the unicycle over `dt` with constant `(v, omega)`.
pub fn step_exact(x: &State, u: &Input, dt: f64) -> State {
    let [px, py, th] = *x;
    let [v, w] = *u;
    let th1 = th + w * dt;
    if (w * dt).abs() < 1e-9 {
        // Straight line (and the limit of the arc formula); midpoint heading keeps it O(w^2).
        let thm = th + 0.5 * w * dt;
        [px + v * dt * thm.cos(), py + v * dt * thm.sin(), th1]
    } else {
        let r = v / w;
        [
            px + r * (th1.sin() - th.sin()),
            py - r * (th1.cos() - th.cos()),
            th1,
        ]
    }
}

/// Midpoint-rule prediction: the model the controller linearises.
pub fn step_midpoint(x: &State, u: &Input, dt: f64) -> State {
    let phi = x[2] + 0.5 * u[1] * dt;
    [
        x[0] + u[0] * dt * phi.cos(),
        x[1] + u[0] * dt * phi.sin(),
        x[2] + u[1] * dt,
    ]
}

/// Jacobians `(A, B)` of [`step_midpoint`] at `(x, u)`, row-major.
pub fn jacobians_midpoint(x: &State, u: &Input, dt: f64) -> ([[f64; 3]; 3], [[f64; 2]; 3]) {
    let phi = x[2] + 0.5 * u[1] * dt;
    let (s, c) = phi.sin_cos();
    let v = u[0];
    let a = [
        [1.0, 0.0, -v * dt * s],
        [0.0, 1.0, v * dt * c],
        [0.0, 0.0, 1.0],
    ];
    let b = [
        [dt * c, -0.5 * v * dt * dt * s],
        [dt * s, 0.5 * v * dt * dt * c],
        [0.0, dt],
    ];
    (a, b)
}

/// Rolls `inputs` out from `x0` with the exact model; returns `inputs.len() + 1` states.
pub fn rollout_exact(x0: &State, inputs: &[Input], dt: f64) -> Vec<State> {
    let mut out = Vec::with_capacity(inputs.len() + 1);
    out.push(*x0);
    for u in inputs {
        let next = step_exact(out.last().unwrap(), u, dt);
        out.push(next);
    }
    out
}

/// Rolls `inputs` out from `x0` with the midpoint model.
pub fn rollout_midpoint(x0: &State, inputs: &[Input], dt: f64) -> Vec<State> {
    let mut out = Vec::with_capacity(inputs.len() + 1);
    out.push(*x0);
    for u in inputs {
        let next = step_midpoint(out.last().unwrap(), u, dt);
        out.push(next);
    }
    out
}

/// Euclidean distance between the positions of two states.
pub fn dist(a: &[f64], b: &[f64]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The length of a route driven straight from `from` through every waypoint in turn (the
/// bench's bound, the path ratio's reference). A robot passes a waypoint that is not its last
/// within `MpcSettings::waypoint_pass_radius`, so it can cut each by up to that much.
pub fn route_length(from: &[f64], route: &[[f64; 2]]) -> f64 {
    let mut prev = [from[0], from[1]];
    let mut length = 0.0;
    for w in route {
        length += dist(&prev, w);
        prev = *w;
    }
    length
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_route_is_as_long_as_its_legs() {
        assert_eq!(route_length(&[0.0, 0.0, 1.0], &[]), 0.0);
        assert_eq!(route_length(&[0.0, 0.0], &[[3.0, 4.0]]), 5.0);
        assert_eq!(
            route_length(&[0.0, 0.0], &[[3.0, 4.0], [3.0, 0.0], [0.0, 0.0]]),
            12.0
        );
    }

    #[test]
    fn wrap_angle_range() {
        for k in -20..20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(
                ((a - w) / (2.0 * PI)).fract().abs() < 1e-9
                    || ((a - w) / (2.0 * PI)).fract().abs() > 1.0 - 1e-9
            );
        }
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
    }

    #[test]
    fn exact_matches_fine_midpoint_integration() {
        let x0 = [0.3, -0.2, 1.1];
        let u = [0.22, 2.5];
        let exact = step_exact(&x0, &u, 0.1);
        let mut x = x0;
        for _ in 0..1000 {
            x = step_midpoint(&x, &u, 1e-4);
        }
        assert!(dist(&exact, &x) < 1e-9 && (exact[2] - x[2]).abs() < 1e-12);
    }

    #[test]
    fn straight_line_limit_is_continuous() {
        let x0 = [0.0, 0.0, 0.4];
        let a = step_exact(&x0, &[0.2, 0.0], 0.1);
        let b = step_exact(&x0, &[0.2, 1e-7], 0.1);
        assert!(dist(&a, &b) < 1e-9);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let x = [0.1, 0.2, 0.7];
        let u = [0.15, -1.3];
        let dt = 0.1;
        let (a, b) = jacobians_midpoint(&x, &u, dt);
        let h = 1e-6;
        for j in 0..3 {
            let mut xp = x;
            xp[j] += h;
            let mut xm = x;
            xm[j] -= h;
            let (fp, fm) = (step_midpoint(&xp, &u, dt), step_midpoint(&xm, &u, dt));
            for i in 0..3 {
                assert!(((fp[i] - fm[i]) / (2.0 * h) - a[i][j]).abs() < 1e-7);
            }
        }
        for j in 0..2 {
            let mut up = u;
            up[j] += h;
            let mut um = u;
            um[j] -= h;
            let (fp, fm) = (step_midpoint(&x, &up, dt), step_midpoint(&x, &um, dt));
            for i in 0..3 {
                assert!(((fp[i] - fm[i]) / (2.0 * h) - b[i][j]).abs() < 1e-7);
            }
        }
    }
}
