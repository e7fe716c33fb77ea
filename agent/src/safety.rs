//! The safety filter: no plan leaves a controller unless its *real* rollout keeps every neighbour
//! as far away as the robot's own shifted previous plan already does (capped at `d_min`). The QP
//! only proposes; this module decides.
//!
//! # Why this is safe (proof sketch)
//!
//! Notation: at tick `k` robot `i` has a *nominal* `p̄ᵢ` = its last published plan shifted by one
//! step and padded with a zero input (beyond its horizon a plan is at rest: the robot pads its own
//! shifted plan with zero inputs, neighbours pad it by holding its last pose, see
//! `PlanMsg::shifted_poses`, and a zero input holds the pose exactly), rolled out with the exact
//! unicycle from the measured state. In lockstep the measured state is the plan's own pose (the
//! world integrates the same exact model; it stores the heading wrapped, which changes the
//! positions by rounding only, ~1e-16 m), so `p̄ᵢ` is the old plan, step for step.
//!
//! Every published plan `pᵢ` satisfies, for every neighbour `j` whose predicted poses `qⱼ` it was
//! given and every step `t = 1..=T`,
//!
//! ```text
//!     ‖pᵢ,ₜ − qⱼ,ₜ‖ ≥ ρᵢⱼ,ₜ := min(d_min, ‖p̄ᵢ,ₜ − qⱼ,ₜ‖)                     (C)
//! ```
//!
//! and stays inside the arena wherever its nominal does. (C) always has a solution, the nominal
//! itself: [`certify`] tries the QP's inputs `u*`, then `ū + α(u* − ū)` for shrinking `α`, and
//! ends at `α = 0`, which reproduces `p̄ᵢ` bit for bit. So the filter never fails and never needs a
//! slack. Nothing here depends on where `u*` came from: the cycle's own QP, or one of the QPs
//! linearised about a turn-then-drive guess (`Controller::try_turning_first`), each certified
//! by (C) against the same nominal before the cheapest is chosen.
//!
//! Sequential order (Algorithm 1): in cycle `k` the robots solve one after the other; robot `i`
//! is given the cycle-`k` plan of every neighbour before it and the cycle-`(k−1)` plan (shifted)
//! of every neighbour after it. Take any pair; let `j` be the one of the two that solved last. Its
//! plan was checked by (C) against the other's *current* plan, and the other has not re-planned
//! since. When the other, `i`, re-plans next, its nominal is its current plan shifted, and `j`'s
//! current plan is exactly what `i` is given (shifted the same way), so `‖p̄ᵢ,ₜ − qⱼ,ₜ‖` is the
//! distance (C) guaranteed at `j`'s solve. By induction over solves, for every pair and every
//! future instant the distance between the two current plans never drops below
//! `min(d_min, the distance at the start)`; and each robot executes the first input of its current
//! plan, so the *robots* keep that distance. Both plans end at rest, so the step that the shift
//! brings into the horizon repeats the last checked one.
//!
//! Robots that are not neighbours (farther than `neighbour_radius` now) cannot meet within the
//! horizon: each moves at most `v·T·dt`, so with `neighbour_radius ≥ d_min + 2·v_max·T·dt`
//! (checked when a scenario is loaded, and again after command-line overrides) their plans stay
//! `d_min` apart at every step. A neighbour whose prediction is unusable (wrong length, not
//! finite) cannot be checked and is left out; the reference loop and the node never produce one.
//!
//! A neighbour that does *not* follow its plan breaks the induction: the shifted plan was checked
//! against where the neighbour was going, not where it is (held by the simulator's watchdog when
//! its commands stopped coming, a dead agent, real time where a late plan is a different plan).
//! Then the shifted plan may drive into it, and it would also pass `ρ` (which it defines). So
//! the reference that `ρ` is measured from and that the filter falls back to is the shifted plan
//! only while it keeps every neighbour at least `min(d_min, the distance now)` away at every
//! step; otherwise it is standing still where the robot is ([`safe_reference`]). Standing keeps
//! the distance to a neighbour that stands; one that moves is predicted from its state or its new
//! plan and is answerable for its own plan, which sees this robot stand. The surprise of one tick
//! (a neighbour held where its plan said it would move) costs at most `2·v_max·dt` = 4.4 cm, inside
//! `d_min − d_safe` = 5 cm (a scenario where it would not be inside is refused when it is
//! loaded, `common::scenario::check_margin`); after it, nobody closes in on a standing robot.
//!
//! What the argument does not cover, stated so that nobody relies on it: the `ring` neighbourhood
//! (robots that are not ring neighbours are never checked against each other, however close);
//! the instants between ticks (two robots `d` apart at two consecutive ticks can be closer in
//! between by up to `d − √(d² − (v·dt)²)`, 0.8 mm at the defaults); two neighbours that both
//! leave their plans in the same tick and move towards each other (each is predicted standing
//! or at constant velocity by the other); the paper's own constraint mode (`paper`), which is
//! reproduced without this filter on purpose. The world integrates the exact unicycle, so in lockstep the
//! plans are where the robots will be; the QP's linearisation error (mm) only costs `α < 1`.

use crate::controller::Neighbour;
use common::messages::Pose;
use common::model::{dist, rollout_exact, Input};
use common::scenario::Arena;

/// What the filter checks a candidate plan against, derived from the nominal.
#[derive(Debug, Clone)]
pub struct ClearanceBounds<'a> {
    neighbours: Vec<(&'a [Pose], Vec<f64>)>,
    /// Per step `t = 1..=T`, per coordinate: the allowed `[lo, hi]` (the arena shrunk by the
    /// robot's radius, widened to the nominal where the nominal is already outside).
    arena: Vec<[[f64; 2]; 2]>,
}

impl<'a> ClearanceBounds<'a> {
    /// `ρⱼ,ₜ = min(d_min, ‖p̄ₜ − qⱼ,ₜ‖)` for every usable neighbour (T + 1 finite poses) and step.
    pub fn new(
        nominal: &[Pose],
        neighbours: &'a [Neighbour],
        d_min: f64,
        arena: &Arena,
        radius: f64,
    ) -> Self {
        let t_len = nominal.len() - 1;
        let neighbours = neighbours
            .iter()
            .filter(|n| usable(n, t_len))
            .map(|n| {
                let rho = (0..=t_len)
                    .map(|t| d_min.min(dist(&nominal[t], &n.poses[t])))
                    .collect();
                (n.poses.as_slice(), rho)
            })
            .collect();
        let arena = nominal
            .iter()
            .map(|p| {
                let mut b = [[0.0; 2]; 2];
                for k in 0..2 {
                    b[k] = [
                        (arena.min[k] + radius).min(p[k]),
                        (arena.max[k] - radius).max(p[k]),
                    ];
                }
                b
            })
            .collect();
        ClearanceBounds { neighbours, arena }
    }

    /// Whether `poses` (T + 1, `poses[0]` the current state) keeps every bound at `t = 1..=T`.
    pub fn admits(&self, poses: &[Pose]) -> bool {
        let inside =
            poses.iter().zip(&self.arena).skip(1).all(|(p, b)| {
                (0..2).all(|k| p[k].is_finite() && p[k] >= b[k][0] && p[k] <= b[k][1])
            });
        inside
            && self
                .neighbours
                .iter()
                .all(|(q, rho)| (1..poses.len()).all(|t| dist(&poses[t], &q[t]) >= rho[t]))
    }

    /// The smallest distance from `poses` to any checked neighbour at `t = 1` (infinite if none).
    pub fn first_step_clearance(&self, poses: &[Pose]) -> f64 {
        self.neighbours
            .iter()
            .map(|(q, _)| dist(&poses[1], &q[1]))
            .fold(f64::INFINITY, f64::min)
    }
}

/// A neighbour's prediction that the filter (and the QP) can use: one finite pose per step.
pub fn usable(n: &Neighbour, t_len: usize) -> bool {
    n.poses.len() == t_len + 1 && n.poses.iter().flatten().all(|v| v.is_finite())
}

/// How much closer than `min(d_min, the distance now)` the shifted previous plan may bring a
/// neighbour before it no longer counts as safe (rounding, not physics: plans that neighbours
/// follow keep the bound exactly).
pub const FALLBACK_TOLERANCE_M: f64 = 1e-6;

/// The plan that the filter falls back to, and measures every candidate against: the shifted
/// previous plan (`nominal`), if it keeps every usable neighbour at least
/// `min(d_min, the distance now)` away at every step, else **standing still** where the robot is.
///
/// The shifted plan is safe only against neighbours that do what their plans said (the proof
/// sketch above). One that does not — held by the simulator's watchdog when its commands stopped
/// coming (a link reset, a dead agent), a stranger's robot, a robot without a plan predicted from
/// its state — can be standing in the way of a plan made while it was still moving along: with
/// the shifted plan as the fallback, a robot whose QP had no room left (the surprise put it inside
/// `d_min`) drove that plan, at full speed, into a held neighbour (0.083 m in a real-time run
/// whose links were reset, `links_reset_under_a_running_fleet_cost_time_not_robots`). Standing
/// still keeps the distance to a standing neighbour as it is, and leaves the rest to the
/// neighbours that move, which see this robot stand in its published plan. Where every
/// neighbour follows its plan (lockstep, every agent alive) the shifted plan passes, so the
/// argument above and the bit-for-bit equality with the reference loop are untouched.
pub fn safe_reference(
    x0: &Pose,
    nominal_inputs: &[Input],
    nominal: &[Pose],
    neighbours: &[Neighbour],
    d_min: f64,
    dt: f64,
) -> (Vec<Input>, Vec<Pose>) {
    let t_len = nominal.len() - 1;
    let keeps_its_distance = neighbours.iter().filter(|n| usable(n, t_len)).all(|n| {
        let now = d_min.min(dist(x0, &n.poses[0]));
        (1..=t_len).all(|t| dist(&nominal[t], &n.poses[t]) >= now - FALLBACK_TOLERANCE_M)
    });
    if keeps_its_distance {
        (nominal_inputs.to_vec(), nominal.to_vec())
    } else {
        let stand = vec![[0.0, 0.0]; nominal_inputs.len()];
        let poses = rollout_exact(x0, &stand, dt);
        (stand, poses)
    }
}

/// The fractions of the step from the nominal to the proposal that [`certify`] tries, largest
/// first; the last is the nominal itself.
const STEP_FRACTIONS: [f64; 6] = [1.0, 0.5, 0.25, 0.125, 0.0625, 0.0];

/// The certified plan: inputs, their exact rollout, and the fraction of the proposal kept.
#[derive(Debug, Clone)]
pub struct Certified {
    pub inputs: Vec<Input>,
    pub poses: Vec<Pose>,
    /// 1 = the proposal as it is, 0 = the nominal.
    pub alpha: f64,
}

/// The first of `ū + α (u* − ū)`, `α` in [`STEP_FRACTIONS`], whose exact rollout from `x0` the
/// bounds admit. `α = 0` is the nominal, which they admit by construction; it is returned even if
/// (through a caller's mistake) they do not, since no other plan is known to be safer.
pub fn certify(
    x0: &Pose,
    nominal_inputs: &[Input],
    proposal: &[Input],
    bounds: &ClearanceBounds,
    dt: f64,
) -> Certified {
    for alpha in STEP_FRACTIONS {
        let inputs: Vec<Input> = if alpha == 1.0 {
            proposal.to_vec()
        } else {
            nominal_inputs
                .iter()
                .zip(proposal)
                .map(|(n, p)| [n[0] + alpha * (p[0] - n[0]), n[1] + alpha * (p[1] - n[1])])
                .collect()
        };
        let poses = rollout_exact(x0, &inputs, dt);
        if alpha == 0.0 || bounds.admits(&poses) {
            return Certified {
                inputs,
                poses,
                alpha,
            };
        }
    }
    unreachable!("the last fraction is 0")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arena() -> Arena {
        Arena {
            min: [-5.0, -5.0],
            max: [5.0, 5.0],
        }
    }

    #[test]
    fn a_proposal_into_a_neighbour_is_cut_back_and_the_nominal_always_passes() {
        // We stand at the origin; a neighbour stands 0.4 m ahead. Driving at it would close the gap
        // to 0.4 - 0.22*2 < 0 within the horizon.
        let x0 = [0.0, 0.0, 0.0];
        let nominal_inputs = vec![[0.0, 0.0]; 20];
        let nominal = rollout_exact(&x0, &nominal_inputs, 0.1);
        let other = Neighbour {
            id: 1,
            poses: vec![[0.4, 0.0, 0.0]; 21],
            ..Default::default()
        };
        let nbrs = [other];
        let bounds = ClearanceBounds::new(&nominal, &nbrs, 0.3, &arena(), 0.105);
        let c = certify(&x0, &nominal_inputs, &[[0.22, 0.0]; 20], &bounds, 0.1);
        assert!(c.alpha < 1.0);
        assert!(bounds.admits(&c.poses));
        assert!(c.poses.iter().all(|p| dist(p, &[0.4, 0.0]) >= 0.3 - 1e-12));
        // Away from it is fine as proposed.
        let c = certify(&x0, &nominal_inputs, &[[-0.22, 0.0]; 20], &bounds, 0.1);
        assert_eq!(c.alpha, 1.0);
    }

    #[test]
    fn a_shifted_plan_into_a_neighbour_that_stopped_is_not_the_fallback() {
        // Our shifted plan follows a neighbour 0.26 m ahead at full speed, as its plan said it
        // would drive on; the neighbour was held and stands. The shifted plan would close the gap
        // to nothing; the reference is to stand, and whatever the filter lets out keeps 0.26 m.
        let (x0, dt, d_min) = ([0.0, 0.0, 0.0], 0.1, 0.25);
        let nominal_inputs = vec![[0.22, 0.0]; 20];
        let nominal = rollout_exact(&x0, &nominal_inputs, dt);
        let held = [Neighbour {
            id: 1,
            poses: vec![[0.26, 0.0, 0.0]; 21],
            ..Default::default()
        }];
        let (inputs, reference) = safe_reference(&x0, &nominal_inputs, &nominal, &held, d_min, dt);
        assert!(inputs.iter().all(|u| *u == [0.0, 0.0]));
        let bounds = ClearanceBounds::new(&reference, &held, d_min, &arena(), 0.105);
        for proposal in [nominal_inputs.clone(), vec![[0.1, 0.3]; 20]] {
            let c = certify(&x0, &inputs, &proposal, &bounds, dt);
            assert!(c
                .poses
                .iter()
                .all(|p| dist(p, &[0.26, 0.0]) >= 0.25 - 1e-12));
        }
        // The same neighbour driving on ahead of us, as its plan said: the shifted plan stays.
        let driving = [Neighbour {
            poses: rollout_exact(&[0.26, 0.0, 0.0], &nominal_inputs, dt),
            ..held[0].clone()
        }];
        let (inputs, _) = safe_reference(&x0, &nominal_inputs, &nominal, &driving, d_min, dt);
        assert_eq!(inputs, nominal_inputs);
    }

    #[test]
    fn a_neighbour_already_too_close_may_not_come_closer() {
        let x0 = [0.0, 0.0, 0.0];
        let nominal_inputs = vec![[0.0, 0.0]; 20];
        let nominal = rollout_exact(&x0, &nominal_inputs, 0.1);
        let nbrs = [Neighbour {
            id: 1,
            poses: vec![[0.2, 0.0, 0.0]; 21],
            ..Default::default()
        }];
        let bounds = ClearanceBounds::new(&nominal, &nbrs, 0.3, &arena(), 0.105);
        let c = certify(&x0, &nominal_inputs, &[[0.05, 0.0]; 20], &bounds, 0.1);
        assert_eq!(c.alpha, 0.0);
        let c = certify(&x0, &nominal_inputs, &[[-0.05, 0.0]; 20], &bounds, 0.1);
        assert_eq!(c.alpha, 1.0);
    }
}

#[cfg(test)]
mod properties {
    use super::*;
    use proptest::prelude::*;

    fn input() -> impl Strategy<Value = Input> {
        (-0.22f64..=0.22, -2.84f64..=2.84).prop_map(|(v, w)| [v, w])
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
        /// Whatever the proposal (here: arbitrary inputs, including ones that drive straight into
        /// a neighbour), the certified plan keeps every moving neighbour at least as far as the
        /// nominal does (capped at d_min) at every step, and stays where the nominal allows in
        /// the arena. A filter that passed proposals through would fail this.
        #[test]
        fn the_certified_plan_never_comes_closer_than_the_nominal(
            x0 in (-1.0f64..1.0, -1.0f64..1.0, -std::f64::consts::PI..std::f64::consts::PI),
            nominal_inputs in proptest::collection::vec(input(), 20),
            proposal in proptest::collection::vec(input(), 20),
            others in proptest::collection::vec(((-1.5f64..1.5, -1.5f64..1.5, -std::f64::consts::PI..std::f64::consts::PI), proptest::collection::vec(input(), 20)), 1..4),
        ) {
            let arena = Arena { min: [-1.6, -1.6], max: [1.6, 1.6] };
            let x0 = [x0.0, x0.1, x0.2];
            let nominal = rollout_exact(&x0, &nominal_inputs, 0.1);
            let nbrs: Vec<Neighbour> = others
                .iter()
                .enumerate()
                .map(|(i, (s, u))| Neighbour {
                    heading_for: Some([0.0, 0.0]),
                    id: i as u32 + 1,
                    poses: rollout_exact(&[s.0, s.1, s.2], u, 0.1),
                    ..Default::default()
                })
                .collect();
            let bounds = ClearanceBounds::new(&nominal, &nbrs, 0.3, &arena, 0.105);
            let c = certify(&x0, &nominal_inputs, &proposal, &bounds, 0.1);
            prop_assert_eq!(c.poses.len(), 21);
            for n in &nbrs {
                for t in 1..=20 {
                    let want = 0.3f64.min(dist(&nominal[t], &n.poses[t]));
                    prop_assert!(dist(&c.poses[t], &n.poses[t]) >= want, "step {} alpha {}", t, c.alpha);
                }
            }
            for t in 1..=20 {
                for k in 0..2 {
                    prop_assert!(c.poses[t][k] >= (arena.min[k] + 0.105).min(nominal[t][k]));
                    prop_assert!(c.poses[t][k] <= (arena.max[k] - 0.105).max(nominal[t][k]));
                }
            }
            if c.alpha == 0.0 {
                prop_assert_eq!(&c.poses, &nominal);
            }
        }
    }
}
