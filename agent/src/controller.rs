//! One robot's sequential-DMPC controller: `Controller::step(&Observation) -> StepOutput`.
//!
//! Pure: no I/O, no clock except the solve-time measurement that is reported, never used.
//! The reference loop and the Zenoh node drive the same `step`, so they compute the same plans.
//!
//! Per cycle (Algorithm 1 of the paper, corrected as DESIGN.md says):
//! 1. route bookkeeping (advance to the next waypoint on arrival), deadlock monitor;
//! 2. nominal trajectory = own previous plan shifted to this tick, re-rolled from the measured state;
//! 3. local QP: LTV dynamics about the nominal *with* the affine term, input and arena bounds,
//!    initial condition, soft terminal guiding box, and one collision constraint per step for each
//!    neighbour whose predicted distance falls below `d_activate` ([`crate::collision`]);
//! 4. solve with Clarabel, accept only a solution that passes our own residual check, else fall
//!    back to the shifted previous plan, else brake. The command is clamped to the input bounds.

use crate::collision::{add_collision_rows, CollisionPair};
use crate::qp::{QpBuilder, QpProblem, QpSolution, VarLayout};
use clarabel::solver::SolverStatus;
use common::messages::{CmdMsg, ControlStatus, PlanMsg, Pose};
use common::model::{dist, jacobians_midpoint, rollout_midpoint, wrap_angle, Input};
use common::scenario::{AgentSpec, Arena};
use common::MpcSettings;
use std::collections::VecDeque;
use std::time::Instant;

/// A neighbour's predicted poses, already aligned with our horizon: `poses[t]` is its predicted
/// pose at our step `t` (`T + 1` poses).
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbour {
    pub id: u32,
    pub poses: Vec<Pose>,
}

/// What the controller sees at the start of a cycle.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub tick: u64,
    pub pose: Pose,
    pub neighbours: &'a [Neighbour],
}

/// The result of one cycle.
#[derive(Debug, Clone)]
pub struct StepOutput {
    pub cmd: CmdMsg,
    pub plan: PlanMsg,
    /// The largest constraint violation of the accepted QP solution (0 for fallbacks).
    pub violation: f64,
    pub iterations: u32,
}

/// The QP of one cycle, with what it was built from.
#[derive(Debug, Clone)]
pub struct LocalQp {
    pub qp: QpProblem,
    /// Neighbours whose collision rows are in the QP.
    pub active: Vec<u32>,
    /// The point the cost and the terminal box pull towards (goal, or a detour waypoint).
    pub target: [f64; 2],
}

#[derive(Debug, Clone)]
struct PreviousPlan {
    tick: u64,
    inputs: Vec<Input>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Detour {
    point: [f64; 2],
    until_tick: u64,
}

/// One robot's controller state between cycles.
#[derive(Debug, Clone)]
pub struct Controller {
    id: u32,
    settings: MpcSettings,
    dt: f64,
    arena: Arena,
    robot_radius: f64,
    route: Vec<[f64; 2]>,
    /// Heading to face at the last waypoint (operators' `{x, y, theta}`).
    final_heading: Option<f64>,
    /// The robot has been within the goal tolerance of its last waypoint since the route was
    /// set: from then on it turns to `final_heading`. (Weighting the heading any earlier parks a
    /// unicycle sideways, short of its goal: measured 6 cm.)
    at_final_goal: bool,
    /// Standing still within the heading de-weight radius but outside the goal tolerance, with
    /// nobody near: turn to face the goal (see `monitor_deadlock`).
    aligning: bool,
    waypoint: usize,
    previous: Option<PreviousPlan>,
    cycle: u64,
    /// Distance to the current waypoint over the last `stall_window` ticks.
    progress: VecDeque<f64>,
    detour: Option<Detour>,
    /// Neighbours active in the last `stall_window` cycles (deadlocks need company).
    recently_constrained: usize,
    fallbacks: u64,
    detours: u64,
    keep_last_qp: bool,
    last_qp: Option<(LocalQp, Option<QpSolution>)>,
}

impl Controller {
    pub fn new(
        spec: &AgentSpec,
        settings: MpcSettings,
        dt: f64,
        arena: Arena,
        robot_radius: f64,
    ) -> Self {
        Controller {
            id: spec.id,
            settings,
            dt,
            arena,
            robot_radius,
            route: spec.route.clone(),
            final_heading: None,
            at_final_goal: false,
            aligning: false,
            waypoint: 0,
            previous: None,
            cycle: 0,
            progress: VecDeque::new(),
            detour: None,
            recently_constrained: 0,
            fallbacks: 0,
            detours: 0,
            keep_last_qp: false,
            last_qp: None,
        }
    }

    pub fn id(&self) -> u32 {
        self.id
    }
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }
    /// The next cycle's number (cycles count from 0).
    pub fn cycle(&self) -> u64 {
        self.cycle
    }
    pub fn fallbacks(&self) -> u64 {
        self.fallbacks
    }
    /// How many times the deadlock monitor sent the robot on a detour.
    pub fn detours(&self) -> u64 {
        self.detours
    }
    pub fn current_goal(&self) -> Option<[f64; 2]> {
        self.route.get(self.waypoint).copied()
    }
    /// Keep the last cycle's QP and solution (for `fleet qp-export` and tests).
    pub fn keep_last_qp(&mut self, keep: bool) {
        self.keep_last_qp = keep;
    }
    pub fn last_qp(&self) -> Option<&(LocalQp, Option<QpSolution>)> {
        self.last_qp.as_ref()
    }

    /// `(waypoints reached, route length)`: the waypoints before the current one are passed; the
    /// current one counts once the robot is within `goal_tolerance` of it.
    pub fn route_progress(&self, pose: &Pose) -> (usize, usize) {
        let here = self
            .current_goal()
            .is_some_and(|g| dist(pose, &g) <= self.settings.goal_tolerance);
        (self.waypoint + usize::from(here), self.route.len())
    }

    /// Replaces the route (operators' goals); the plan continues from where the robot is. With
    /// a `heading`, the robot turns to face it at the last waypoint.
    pub fn set_route(&mut self, route: Vec<[f64; 2]>, heading: Option<f64>) {
        self.route = route;
        self.final_heading = heading;
        self.at_final_goal = false;
        self.aligning = false;
        self.waypoint = 0;
        self.progress.clear();
        self.detour = None;
    }

    /// One control cycle.
    pub fn step(&mut self, obs: &Observation) -> StepOutput {
        let started = Instant::now();
        let t_len = self.settings.horizon;
        if obs.pose.iter().any(|v| !v.is_finite()) {
            // Nothing sensible can be planned from a broken state: stop.
            return self.finish(
                obs,
                vec![[0.0, 0.0]; t_len],
                ControlStatus::FallbackBrake,
                vec![],
                started,
                0.0,
                0,
            );
        }
        let Some(goal) = self.advance_route(obs.pose) else {
            return self.finish(
                obs,
                vec![[0.0, 0.0]; t_len],
                ControlStatus::Idle,
                vec![],
                started,
                0.0,
                0,
            );
        };
        if self.waypoint + 1 == self.route.len()
            && dist(&obs.pose, &goal) <= self.settings.goal_tolerance
        {
            self.at_final_goal = true;
        }
        let target = self.monitor_deadlock(obs, goal);

        let nominal_inputs = self.nominal_inputs(obs.tick);
        let local = self.build_qp_from(obs, target, &nominal_inputs);
        let mut solution = local.qp.solve();
        let mut accepted = solution
            .as_ref()
            .and_then(|sol| self.accept(&local.qp, sol));
        if accepted.is_none() {
            // One retry with Clarabel's iterative refinement before falling back.
            solution = local.qp.solve_refined();
            accepted = solution
                .as_ref()
                .and_then(|sol| self.accept(&local.qp, sol));
        }
        let active = local.active.clone();
        self.recently_constrained = if active.is_empty() {
            self.recently_constrained.saturating_sub(1)
        } else {
            self.settings.stall_window
        };
        let iterations = solution.as_ref().map_or(0, |s| s.iterations);
        if self.keep_last_qp {
            self.last_qp = Some((local.clone(), solution.clone()));
        }
        match accepted {
            Some((inputs, violation)) => self.finish(
                obs,
                inputs,
                ControlStatus::Solved,
                active,
                started,
                violation,
                iterations,
            ),
            None => {
                self.fallbacks += 1;
                let (inputs, status) = self.fallback_inputs(obs);
                self.finish(obs, inputs, status, active, started, 0.0, iterations)
            }
        }
    }

    /// The QP this controller would solve for `obs` right now (no state change).
    pub fn build_qp(&self, obs: &Observation) -> Option<LocalQp> {
        let goal = self.current_goal()?;
        let target = self.detour.map_or(goal, |d| d.point);
        Some(self.build_qp_from(obs, target, &self.nominal_inputs(obs.tick)))
    }

    fn advance_route(&mut self, pose: Pose) -> Option<[f64; 2]> {
        while self.waypoint + 1 < self.route.len()
            && dist(&pose, &self.route[self.waypoint]) <= self.settings.goal_tolerance.max(0.1)
        {
            // Intermediate waypoints are passed, not parked on: a looser tolerance keeps the pace.
            self.waypoint += 1;
            self.progress.clear();
            self.detour = None;
        }
        self.current_goal()
    }

    /// Deadlock detection and resolution. A robot that is constrained by a neighbour and has not
    /// gained `stall_progress` towards its waypoint within `stall_window` ticks detours: its target
    /// becomes a point `detour_offset` to the right of its goal direction for `detour_ticks`.
    /// Everyone turning right is what breaks the symmetry (as does the rotated normal).
    fn monitor_deadlock(&mut self, obs: &Observation, goal: [f64; 2]) -> [f64; 2] {
        let s = &self.settings;
        if let Some(d) = self.detour {
            if obs.tick >= d.until_tick || dist(&obs.pose, &d.point) < 0.1 {
                self.detour = None;
                self.progress.clear();
            } else {
                return d.point;
            }
        }
        let d_goal = dist(&obs.pose, &goal);
        self.progress.push_back(d_goal);
        while self.progress.len() > s.stall_window + 1 {
            self.progress.pop_front();
        }
        let no_progress = self.progress.len() > s.stall_window
            && self.progress.front().unwrap() - d_goal < s.stall_progress;
        // Parked beside the goal, alone: at v = 0 the linearised model cannot see that turning
        // would help (a heading change moves nothing), and near the goal the heading is not
        // weighted, so the robot would stay a few centimetres off for good. Turn it to face the
        // goal, then it drives there.
        if d_goal <= s.goal_tolerance || d_goal >= s.heading_deweight_radius {
            self.aligning = false;
        } else if no_progress && self.recently_constrained == 0 {
            self.aligning = true;
        }
        let stalled =
            no_progress && d_goal > 2.0 * s.goal_tolerance && self.recently_constrained > 0;
        if !stalled {
            return goal;
        }
        let point = self.detour_point(obs, goal);
        self.detour = Some(Detour {
            point,
            until_tick: obs.tick + s.detour_ticks as u64,
        });
        self.detours += 1;
        self.progress.clear();
        point
    }

    /// Where to go to get out of a jam: `detour_offset` away, in the first direction (relative to
    /// the goal direction: right, back-right, back, back-left, left, front-right, front-left) whose
    /// end point is inside the arena and clear of every neighbour by `d_min + 0.15`; failing that,
    /// the clearest one. Right first, so that jammed robots circulate the same way.
    fn detour_point(&self, obs: &Observation, goal: [f64; 2]) -> [f64; 2] {
        let s = &self.settings;
        let heading = (goal[1] - obs.pose[1]).atan2(goal[0] - obs.pose[0]);
        let lo = [
            self.arena.min[0] + self.robot_radius,
            self.arena.min[1] + self.robot_radius,
        ];
        let hi = [
            self.arena.max[0] - self.robot_radius,
            self.arena.max[1] - self.robot_radius,
        ];
        let mut best = ([obs.pose[0], obs.pose[1]], f64::NEG_INFINITY);
        for deg in [-90.0f64, -135.0, 180.0, 135.0, 90.0, -45.0, 45.0] {
            let a = heading + deg.to_radians();
            let p = [
                obs.pose[0] + s.detour_offset * a.cos(),
                obs.pose[1] + s.detour_offset * a.sin(),
            ];
            let inside = p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1];
            let clearance = obs
                .neighbours
                .iter()
                .filter_map(|n| n.poses.first())
                .map(|q| dist(&p, q))
                .fold(f64::INFINITY, f64::min);
            if inside && clearance >= s.d_min + 0.15 {
                return p;
            }
            let score = if inside { clearance } else { clearance - 10.0 };
            if score > best.1 {
                best = ([p[0].clamp(lo[0], hi[0]), p[1].clamp(lo[1], hi[1])], score);
            }
        }
        best.0
    }

    /// The previous plan's inputs shifted to `tick` and padded by holding the last one; standing
    /// still before the first plan.
    fn nominal_inputs(&self, tick: u64) -> Vec<Input> {
        let t_len = self.settings.horizon;
        match &self.previous {
            Some(p) => {
                let shift = tick.saturating_sub(p.tick) as usize;
                let last = *p.inputs.last().unwrap_or(&[0.0, 0.0]);
                (0..t_len)
                    .map(|t| *p.inputs.get(t + shift).unwrap_or(&last))
                    .collect()
            }
            None => vec![[0.0, 0.0]; t_len],
        }
    }

    fn build_qp_from(
        &self,
        obs: &Observation,
        target: [f64; 2],
        nominal_inputs: &[Input],
    ) -> LocalQp {
        let s = &self.settings;
        let t_len = s.horizon;
        let dt = self.dt;
        let nominal = rollout_midpoint(&obs.pose, nominal_inputs, dt);

        // Which neighbours need constraints (Algorithm 1, lines 2-3).
        let pairs: Vec<CollisionPair> = obs
            .neighbours
            .iter()
            .filter(|n| {
                n.id != self.id
                    && n.poses.len() == t_len + 1
                    && n.poses.iter().flatten().all(|v| v.is_finite())
            })
            .filter(|n| (1..=t_len).any(|t| dist(&nominal[t], &n.poses[t]) < s.d_activate))
            .map(|n| CollisionPair {
                id: n.id,
                poses: &n.poses,
            })
            .collect();

        let n_x = 3 * (t_len + 1);
        let n_u = 2 * t_len;
        let n_slack = pairs.len() * t_len;
        let n_aux = if s.collision == common::CollisionMode::Paper {
            2 * n_slack
        } else {
            0
        };
        let layout = VarLayout {
            x: 0..n_x,
            u: n_x..n_x + n_u,
            s_terminal: n_x + n_u,
            s_collision: n_x + n_u + 1..n_x + n_u + 1 + n_slack,
            aux: n_x + n_u + 1 + n_slack..n_x + n_u + 1 + n_slack + n_aux,
            n: n_x + n_u + 1 + n_slack + n_aux,
        };
        let xi = |t: usize, k: usize| 3 * t + k;
        let ui = |t: usize, k: usize| n_x + 2 * t + k;
        let mut b = QpBuilder::new(layout.clone());

        // Cost: tracking of the target on every predicted state, heading towards it (wrapped,
        // de-weighted near it — or, near a final goal with a heading, towards that heading),
        // input effort.
        let final_heading = self.final_heading.filter(|_| {
            self.at_final_goal && self.detour.is_none() && self.current_goal() == Some(target)
        });
        // Aligning: face the goal from where the robot is, or face away from it when that is the
        // smaller turn (it then reverses in).
        let align_heading = (self.aligning && self.current_goal() == Some(target)).then(|| {
            let bearing = (target[1] - obs.pose[1]).atan2(target[0] - obs.pose[0]);
            if wrap_angle(bearing - obs.pose[2]).abs() > std::f64::consts::FRAC_PI_2 {
                wrap_angle(bearing + std::f64::consts::PI)
            } else {
                bearing
            }
        });
        for t in 1..=t_len {
            let w = if t == t_len { s.terminal_weight } else { 1.0 };
            let nom = nominal[t];
            let to_goal = [target[0] - nom[0], target[1] - nom[1]];
            let near = to_goal[0].hypot(to_goal[1]) < s.heading_deweight_radius;
            let (heading_w, wanted) = match (near, final_heading.or(align_heading)) {
                (false, _) => (s.q[2], to_goal[1].atan2(to_goal[0])),
                (true, Some(h)) => (s.q[2], h),
                (true, None) => (0.0, to_goal[1].atan2(to_goal[0])),
            };
            let heading_ref = nom[2] + wrap_angle(wanted - nom[2]);
            for (k, (weight, reference)) in [
                (s.q[0], target[0]),
                (s.q[1], target[1]),
                (heading_w, heading_ref),
            ]
            .into_iter()
            .enumerate()
            {
                b.quadratic(xi(t, k), w * weight);
                b.linear(xi(t, k), -2.0 * w * weight * reference);
            }
        }
        for t in 0..t_len {
            b.quadratic(ui(t, 0), s.r[0]);
            b.quadratic(ui(t, 1), s.r[1]);
        }
        b.linear(layout.s_terminal, s.lambda_terminal);

        // Equalities: initial condition, then LTV dynamics with the affine term
        // x_{t+1} = A_t x_t + B_t u_t + c_t,  c_t = f(x̄_t, ū_t) - A_t x̄_t - B_t ū_t.
        for k in 0..3 {
            b.equal(&[(xi(0, k), 1.0)], obs.pose[k]);
        }
        for t in 0..t_len {
            let (xb, ub) = (nominal[t], nominal_inputs[t]);
            let (a, bm) = jacobians_midpoint(&xb, &ub, dt);
            let f = nominal[t + 1];
            for r in 0..3 {
                let c = f[r]
                    - (0..3).map(|j| a[r][j] * xb[j]).sum::<f64>()
                    - (0..2).map(|j| bm[r][j] * ub[j]).sum::<f64>();
                let mut terms = vec![(xi(t + 1, r), 1.0)];
                terms.extend((0..3).map(|j| (xi(t, j), -a[r][j])));
                terms.extend((0..2).map(|j| (ui(t, j), -bm[r][j])));
                b.equal(&terms, c);
            }
        }

        // Inequalities: inputs, heading trust region, arena (never tighter than where the robot already is),
        // terminal guiding box, slacks, collisions.
        for t in 0..t_len {
            b.bounds(ui(t, 0), s.v_min, s.v_max);
            b.bounds(ui(t, 1), -s.omega_max, s.omega_max);
        }
        for t in 1..=t_len {
            b.bounds(
                xi(t, 2),
                nominal[t][2] - s.trust_heading,
                nominal[t][2] + s.trust_heading,
            );
        }
        let r = self.robot_radius;
        for t in 1..=t_len {
            // A wall the robot cannot reach by step t needs no row (most rows, most of the time).
            let reach = s.v_max.max(-s.v_min) * dt * t as f64 + 1e-9;
            for k in 0..2 {
                let lo = (self.arena.min[k] + r).min(obs.pose[k]);
                let hi = (self.arena.max[k] - r).max(obs.pose[k]);
                if obs.pose[k] - reach < lo {
                    b.at_most(&[(xi(t, k), -1.0)], -lo);
                }
                if obs.pose[k] + reach > hi {
                    b.at_most(&[(xi(t, k), 1.0)], hi);
                }
            }
        }
        let (sub, eps) = self.terminal_box(obs.pose, target);
        for k in 0..2 {
            b.at_most(
                &[(xi(t_len, k), 1.0), (layout.s_terminal, -1.0)],
                sub[k] + eps,
            );
            b.at_most(
                &[(xi(t_len, k), -1.0), (layout.s_terminal, -1.0)],
                -(sub[k] - eps),
            );
        }
        b.at_most(&[(layout.s_terminal, -1.0)], 0.0);
        add_collision_rows(&mut b, s, &layout, &nominal, &obs.pose, &pairs);

        LocalQp {
            active: pairs.iter().map(|p| p.id).collect(),
            qp: b.finish(),
            target,
        }
    }

    /// Subgoal `x + alpha (goal - x)`, clamped to what the robot can reach within the horizon,
    /// and the box half-width `eps(k)`, shrinking with the distance to the goal, clamped.
    pub fn terminal_box(&self, pose: Pose, goal: [f64; 2]) -> ([f64; 2], f64) {
        let s = &self.settings;
        let d = dist(&pose, &goal);
        let reach = s.reach_fraction * s.v_max * s.horizon as f64 * self.dt;
        let step = (s.alpha * d).min(reach);
        let sub = if d > 1e-12 {
            [
                pose[0] + step * (goal[0] - pose[0]) / d,
                pose[1] + step * (goal[1] - pose[1]) / d,
            ]
        } else {
            goal
        };
        (sub, (s.eps_gain * d).clamp(s.eps_min, s.eps_max))
    }

    /// Accepts a solution only if Clarabel says solved and our own check agrees.
    fn accept(&self, qp: &QpProblem, sol: &QpSolution) -> Option<(Vec<Input>, f64)> {
        if !matches!(
            sol.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ) {
            return None;
        }
        let violation = qp.max_violation(&sol.z);
        if violation > 1e-5 {
            return None;
        }
        let u = &qp.layout.u;
        let inputs: Vec<Input> = sol.z[u.clone()]
            .chunks(2)
            .map(|c| self.clamp_input([c[0], c[1]]))
            .collect();
        Some((inputs, violation))
    }

    fn clamp_input(&self, u: Input) -> Input {
        let s = &self.settings;
        let v = if u[0].is_finite() {
            u[0].clamp(s.v_min, s.v_max)
        } else {
            0.0f64.clamp(s.v_min, s.v_max)
        };
        let w = if u[1].is_finite() {
            u[1].clamp(-s.omega_max, s.omega_max)
        } else {
            0.0
        };
        [v, w]
    }

    /// Shifted previous plan if there is one, else a braking plan.
    fn fallback_inputs(&self, obs: &Observation) -> (Vec<Input>, ControlStatus) {
        match &self.previous {
            Some(p) if obs.tick.saturating_sub(p.tick) < self.settings.horizon as u64 => {
                let inputs = self
                    .nominal_inputs(obs.tick)
                    .into_iter()
                    .map(|u| self.clamp_input(u))
                    .collect();
                (inputs, ControlStatus::FallbackShifted)
            }
            _ => (
                vec![self.clamp_input([0.0, 0.0]); self.settings.horizon],
                ControlStatus::FallbackBrake,
            ),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn finish(
        &mut self,
        obs: &Observation,
        inputs: Vec<Input>,
        status: ControlStatus,
        active: Vec<u32>,
        started: Instant,
        violation: f64,
        iterations: u32,
    ) -> StepOutput {
        let inputs: Vec<Input> = inputs.into_iter().map(|u| self.clamp_input(u)).collect();
        let pose = if obs.pose.iter().all(|v| v.is_finite()) {
            obs.pose
        } else {
            [0.0, 0.0, 0.0]
        };
        let poses = rollout_midpoint(&pose, &inputs, self.dt);
        let cmd = CmdMsg {
            id: self.id,
            tick: obs.tick,
            v: inputs[0][0],
            omega: inputs[0][1],
        };
        let plan = PlanMsg {
            id: self.id,
            // Cycle k is the plan made at tick k: the key the sequence barrier is queried by.
            cycle: obs.tick,
            tick: obs.tick,
            dt: self.dt,
            poses,
            inputs: inputs.clone(),
            active,
            solve_us: started.elapsed().as_micros() as u64,
            status,
            barrier_wait_us: 0,
            barrier_timeouts: 0,
            fallbacks: self.fallbacks,
            detours: self.detours,
            solve_started_unix_us: 0,
            published_unix_us: 0,
        };
        self.previous = Some(PreviousPlan {
            tick: obs.tick,
            inputs,
        });
        self.cycle += 1;
        StepOutput {
            cmd,
            plan,
            violation,
            iterations,
        }
    }
}
