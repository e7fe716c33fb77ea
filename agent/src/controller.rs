//! One robot's sequential-DMPC controller: `Controller::step(&Observation) -> StepOutput`.
//!
//! Pure: no I/O, no clock except the solve-time measurement that is reported, never used.
//! The reference loop and the Zenoh node drive the same `step`, so they compute the same plans.
//!
//! Per cycle (Algorithm 1 of the paper, corrected as `docs/design.md` says):
//! 1. the [`Supervisor`] advances the route and picks the target (goal, or a detour out of a jam);
//! 2. nominal = own previous plan shifted to this tick, padded at rest, rolled out exactly from the
//!    measured state;
//! 3. the local QP ([`crate::formulation`]) proposes inputs;
//! 4. the safety filter ([`crate::safety`]) sends the largest step from the nominal towards the
//!    proposal whose exact rollout keeps every neighbour as far as the nominal does (capped at
//!    `d_min`); a failed solve sends the nominal itself, which runs out at rest.

use crate::formulation::{self, LocalQp, Problem};
use crate::qp::{QpProblem, QpSolution, SolverCache};
use crate::riccati::StagedQp;
use crate::safety::{certify, safe_reference, Certified, ClearanceBounds};
use crate::supervisor::{Steering, Supervisor};
use clarabel::solver::SolverStatus;
use common::messages::{CmdMsg, ControlStatus, PlanMsg, Pose};
use common::model::{rollout_exact, Input};
use common::scenario::{AgentSpec, Arena};
use common::{CollisionMode, MpcSettings, QpSolver};
use std::time::Instant;

/// A neighbour's predicted poses, already aligned with our horizon: `poses[t]` is its predicted
/// pose at our step `t` (`T + 1` poses). `Default` (no poses, parked, idle, not giving way) is
/// for tests and benches that set only what they are about; [`crate::neighbours::observe`], the
/// one place that builds neighbours from plans, spells every field.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Neighbour {
    pub id: u32,
    pub poses: Vec<Pose>,
    /// Where it is going, when it has a goal it has not reached (its plan says so): the point it
    /// steered for in its last cycle. A robot parked at its own goal gives way to such a
    /// neighbour when it is in its way, off the line to that point (see `crate::supervisor`).
    /// `None`: parked or idle.
    pub heading_for: Option<[f64; 2]>,
    /// Its route's current waypoint, while it has one it has not reached (its plan says so; a
    /// plan of an older agent may not): the way a parked robot gives way off, beside the line to
    /// `heading_for`.
    pub goal: Option<[f64; 2]>,
    /// It stands at its goal and gives way to a robot on its way that presses against it (its
    /// plan says so: at its goal, or idle where idle robots make room, setting
    /// `idle_makes_room`), so a way through it is a way (`crate::planner`).
    pub parked: bool,
    /// It steps aside for a robot on its way (its plan says so): parked robots do not give way
    /// to it in turn.
    pub giving_way: bool,
    /// While it gives way, the robot it makes room for (its plan says so).
    pub making_room_for: Option<u32>,
}

impl Neighbour {
    /// Whether it has somewhere to go that it has not reached.
    pub fn en_route(&self) -> bool {
        self.heading_for.is_some()
    }

    /// How far its plan carries it over the horizon (m): from its first predicted pose to its
    /// last.
    pub fn travel(&self) -> f64 {
        match (self.poses.first(), self.poses.last()) {
            (Some(a), Some(b)) => common::model::dist(a, b),
            _ => 0.0,
        }
    }

    /// Whether its plan ends at its waypoint: its last predicted pose within `2 × goal_tolerance`
    /// of it, the zone in which the supervisor counts a robot as parked. A parked robot pressed
    /// by such a robot believes the plan for one horizon before it makes room
    /// ([`crate::supervisor::Supervisor::note_pressure`]): the plan was checked against ours by
    /// the collision rows, so if it comes true the robot arrives beside us, not through us.
    pub fn arriving(&self, goal_tolerance: f64) -> bool {
        match (self.goal, self.poses.last()) {
            (Some(g), Some(end)) => common::model::dist(end, &g) <= 2.0 * goal_tolerance,
            _ => false,
        }
    }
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
    /// The fraction of the QP's proposal the safety filter let through (1 = all of it, 0 = the
    /// nominal was sent; also 0 when there was no proposal).
    pub alpha: f64,
}

#[derive(Debug, Clone)]
struct PreviousPlan {
    tick: u64,
    inputs: Vec<Input>,
}

/// [`Controller::try_turning_first`]: a plan that moves the robot less than this (m) over the
/// horizon is also tried linearised about turning first, towards these headings (degrees from
/// the target's bearing), then driving at this fraction of `v_max`.
const TURN_FIRST_BELOW_M: f64 = 0.1;
const TURN_FIRST_HEADINGS_DEG: [f64; 5] = [0.0, -45.0, 45.0, -90.0, 90.0];
const TURN_FIRST_SPEED: f64 = 0.5;

/// A traveller pressing against a parked robot is getting past it on its own — the parked robot
/// does not make room for it, for two stall windows at most — while its plan carries it at least
/// this fraction of the way a plan at `v_max` would (0.15 m and 0.25 m over the default 2 s),
/// start to end: past a robot beside its way, and through one in its way, which it has to get
/// through and slows for as it comes up. Arriving robots, and everybody in a single-file arena
/// (where no way counts as through), take the first.
/// Measured against making room whatever the traveller did (docs/benchmarks.md, "Making room
/// only for a robot that is stuck"): with 0.05 m through, formation changes took 4 % longer;
/// with 0.15 m through, one 16-robot grid of 720 shut a robot in for good (boxed-in parked
/// robots round it, a trap that other timings open).
const GETTING_PAST_BESIDE: f64 = 0.34;
const GETTING_PAST_THROUGH: f64 = 0.57;

/// One robot's controller state between cycles.
#[derive(Debug, Clone)]
pub struct Controller {
    id: u32,
    settings: MpcSettings,
    dt: f64,
    arena: Arena,
    robot_radius: f64,
    supervisor: Supervisor,
    previous: Option<PreviousPlan>,
    cycle: u64,
    fallbacks: u64,
    /// Cycles in which the safety filter cut the QP's proposal (`alpha < 1`).
    filtered: u64,
    /// A neighbour standing still within `d_min` of the final goal (the goal cannot be reached
    /// while it stays).
    blocked_by: Option<u32>,
    /// The point the supervisor steered for this cycle (`None` when idle or braking): published
    /// as the plan's `heading_for`, the line a parked neighbour gives way off.
    steering_for: Option<[f64; 2]>,
    keep_last_qp: bool,
    last_qp: Option<(LocalQp, Option<QpSolution>)>,
    /// Clarabel solvers kept across cycles (updated in place when the pattern allows).
    solvers: SolverCache,
    /// Riccati answers the acceptance check refused (Clarabel solved those QPs instead).
    riccati_declined: u64,
    /// The spec's start pose.
    start: Pose,
    /// The last finite measured pose: where a broken (non-finite) measurement's stop plan is
    /// published, so that neighbours keep avoiding the robot where it was last seen.
    last_pose: Option<Pose>,
    /// [`Self::try_turning_first`]: cycles to skip before the next try, and how many the next
    /// try that finds nothing better skips (`turn_first_backoff`).
    turn_first_wait: u32,
    turn_first_backoff: u32,
    /// QPs solved linearised about a turn-then-drive guess.
    guess_solves: u64,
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
            supervisor: Supervisor::new(spec.id, spec.route.clone()),
            previous: None,
            cycle: 0,
            fallbacks: 0,
            filtered: 0,
            blocked_by: None,
            steering_for: None,
            keep_last_qp: false,
            last_qp: None,
            solvers: SolverCache::default(),
            riccati_declined: 0,
            last_pose: None,
            start: spec.start,
            turn_first_wait: 0,
            turn_first_backoff: 0,
            guess_solves: 0,
        }
    }

    pub fn id(&self) -> u32 {
        self.id
    }
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }
    /// Changes settings between cycles (tools and tests; a fleet's settings come from its
    /// scenario).
    pub fn settings_mut(&mut self) -> &mut MpcSettings {
        &mut self.settings
    }
    /// The next cycle's number (cycles count from 0).
    pub fn cycle(&self) -> u64 {
        self.cycle
    }
    pub fn fallbacks(&self) -> u64 {
        self.fallbacks
    }
    /// Cycles in which the safety filter sent less than the QP proposed.
    pub fn filtered(&self) -> u64 {
        self.filtered
    }
    /// The robot standing on this robot's final goal (within `d_min`), if any, as of the last
    /// cycle: the goal cannot be reached while it stays there.
    pub fn blocked_by(&self) -> Option<u32> {
        self.blocked_by
    }
    /// How many times the supervisor sent the robot on a detour.
    pub fn detours(&self) -> u64 {
        self.supervisor.detours()
    }

    /// What the last step steered for, and why.
    pub fn steering(&self) -> (Steering, Option<[f64; 2]>) {
        (
            self.supervisor.steering(self.steering_for),
            self.steering_for,
        )
    }
    pub fn current_goal(&self) -> Option<[f64; 2]> {
        self.supervisor.current_goal()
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
        self.supervisor
            .route_progress(pose, self.settings.goal_tolerance)
    }

    /// Replaces the route (operators' goals); the plan continues from where the robot is. With
    /// a `heading`, the robot turns to face it at the last waypoint.
    pub fn set_route(&mut self, route: Vec<[f64; 2]>, heading: Option<f64>) {
        // The old goal's block ends with it (the node says `goal_unblocked` now, not when the
        // robot next plans for a goal).
        self.blocked_by = None;
        self.supervisor.set_route(route, heading);
    }

    /// One control cycle.
    pub fn step(&mut self, obs: &Observation) -> StepOutput {
        let started = Instant::now();
        self.steering_for = None;
        let t_len = self.settings.horizon;
        if obs.pose.iter().any(|v| !v.is_finite()) {
            return self.brake_on_broken_state(obs, started);
        }
        self.last_pose = Some(obs.pose);
        let nominal_inputs = self.nominal_inputs(obs.tick);
        let nominal = rollout_exact(&obs.pose, &nominal_inputs, self.dt);
        let (reference_inputs, reference) =
            self.reference(&obs.pose, &nominal_inputs, &nominal, obs);
        let bounds = ClearanceBounds::new(
            &reference,
            obs.neighbours,
            self.settings.d_min,
            &self.arena,
            self.robot_radius,
        );
        let route_goal = self.supervisor.advance_route(&obs.pose, &self.settings);
        let at_rest = nominal_inputs.iter().all(|u| *u == [0.0, 0.0]);
        let Some(goal) = route_goal.or_else(|| {
            self.supervisor
                .station_to_hold(&obs.pose, at_rest, obs.tick, &self.settings)
        }) else {
            // Idle: stop here if that is safe, else run the previous plan out (it ends at rest).
            let out = certify(
                &obs.pose,
                &reference_inputs,
                &vec![[0.0, 0.0]; t_len],
                &bounds,
                self.dt,
            );
            return self.finish(obs, out, ControlStatus::Idle, vec![], started, 0.0, 0);
        };
        self.blocked_by = self.goal_blocked_by(obs, goal);
        let target =
            self.supervisor
                .target(obs, goal, &self.arena, self.robot_radius, &self.settings);
        self.steering_for = Some(target);
        let local = formulation::build(&self.problem(obs, target, &nominal_inputs, &nominal));
        let (solution, accepted) = self.solve(&local.qp);
        let (accepted, certified) = self.try_turning_first(
            obs,
            target,
            &nominal_inputs,
            &nominal,
            &reference_inputs,
            &bounds,
            accepted,
        );
        let iterations = solution.as_ref().map_or(0, |s| s.iterations);
        if self.keep_last_qp {
            self.last_qp = Some((local.clone(), solution));
        }
        let active = local.active;
        let Some((proposal, violation)) = accepted else {
            return self.fall_back_to_reference(
                obs,
                reference_inputs,
                reference,
                active,
                started,
                iterations,
            );
        };
        let out = if self.settings.collision == CollisionMode::Paper {
            // The paper's constraint, reproduced as it is: no filter (it is expected to fail).
            let poses = rollout_exact(&obs.pose, &proposal, self.dt);
            Certified {
                inputs: proposal,
                poses,
                alpha: 1.0,
            }
        } else {
            certified.unwrap_or_else(|| {
                certify(&obs.pose, &reference_inputs, &proposal, &bounds, self.dt)
            })
        };
        if out.alpha < 1.0 {
            self.filtered += 1;
        }
        self.finish(
            obs,
            out,
            ControlStatus::Solved,
            active,
            started,
            violation,
            iterations,
        )
    }

    /// Linearised about a plan at rest, the QP sees only the line the robot faces (the heading
    /// may move `trust_heading` off the nominal's, and turning changes no predicted position):
    /// a robot pressed head-on against a neighbour cannot see that turning and then driving past
    /// it gets it closer. When the robot's plan barely moves, the same QP is also linearised
    /// about turn-then-drive guesses towards the target and ±45°, ±90° off it; each proposal is
    /// certified by the safety filter, and the one whose exact rollout costs least is sent
    /// (the cycle's own proposal among them; `last_qp` keeps the cycle's own QP). Returns the
    /// chosen proposal and, when candidates were tried, its certified plan.
    #[allow(clippy::too_many_arguments)]
    fn try_turning_first(
        &mut self,
        obs: &Observation,
        target: [f64; 2],
        nominal_inputs: &[Input],
        nominal: &[Pose],
        reference_inputs: &[Input],
        bounds: &ClearanceBounds,
        accepted: Option<(Vec<Input>, f64)>,
    ) -> (Option<(Vec<Input>, f64)>, Option<Certified>) {
        let s = &self.settings;
        // Mode `paper` runs without the safety filter that every candidate must pass.
        if !s.turn_first || s.collision == CollisionMode::Paper {
            return (accepted, None);
        }
        let planned = accepted.as_ref().map_or(nominal_inputs, |a| &a.0[..]);
        let travel: f64 = planned.iter().map(|u| u[0].abs() * self.dt).sum();
        if travel > TURN_FIRST_BELOW_M
            || common::model::dist(&obs.pose, &target) < 2.0 * s.goal_tolerance
        {
            (self.turn_first_wait, self.turn_first_backoff) = (0, 0);
            return (accepted, None);
        }
        if self.turn_first_wait > 0 {
            self.turn_first_wait -= 1;
            return (accepted, None);
        }
        let max_backoff = s.turn_first_backoff;
        let bearing = (target[1] - obs.pose[1]).atan2(target[0] - obs.pose[0]);
        let qps: Vec<QpProblem> = {
            let problem = self.problem(obs, target, nominal_inputs, nominal);
            TURN_FIRST_HEADINGS_DEG
                .iter()
                .map(|deg| {
                    let guess_inputs = formulation::turn_then_drive(
                        &obs.pose,
                        bearing + deg.to_radians(),
                        TURN_FIRST_SPEED * s.v_max,
                        s,
                        self.dt,
                    );
                    let guess = rollout_exact(&obs.pose, &guess_inputs, self.dt);
                    formulation::build(&Problem {
                        guess: Some((&guess_inputs, &guess)),
                        ..problem
                    })
                    .qp
                })
                .collect()
        };
        self.guess_solves += qps.len() as u64;
        let proposals: Vec<(Vec<Input>, f64)> =
            qps.iter().filter_map(|qp| self.solve_quickly(qp)).collect();
        let problem = self.problem(obs, target, nominal_inputs, nominal);
        let score = |inputs: &[Input]| {
            let out = certify(&obs.pose, reference_inputs, inputs, bounds, self.dt);
            (
                formulation::rollout_cost(&problem, &out.poses, &out.inputs),
                out,
            )
        };
        let mut best: Option<(f64, Certified, (Vec<Input>, f64))> = None;
        let own = accepted.is_some();
        let mut guess_won = false;
        for (i, a) in accepted.into_iter().chain(proposals).enumerate() {
            let (cost, out) = score(&a.0);
            if best.as_ref().is_none_or(|b| cost < b.0 - 1e-9) {
                best = Some((cost, out, a));
                guess_won = i > 0 || !own;
            }
        }
        // Back off while the tries find nothing: 1, 2, 4, … cycles, at most `max_backoff`.
        // `max_backoff = 0` means a try every cycle: the wait is then always 0.
        self.turn_first_backoff = if guess_won {
            0
        } else {
            (2 * self.turn_first_backoff).max(1).min(max_backoff)
        };
        self.turn_first_wait = self.turn_first_backoff;
        match best {
            Some((_, out, a)) => (Some(a), Some(out)),
            None => (None, None),
        }
    }

    /// Nothing sensible can be planned from a broken state: stop, and tell the neighbours the
    /// robot stands where it was last seen (its spec's start before any measurement).
    fn brake_on_broken_state(&mut self, obs: &Observation, started: Instant) -> StepOutput {
        let stop = vec![[0.0, 0.0]; self.settings.horizon];
        let poses = rollout_exact(&self.last_seen(), &stop, self.dt);
        let out = Certified {
            inputs: stop,
            poses,
            alpha: 0.0,
        };
        self.finish(
            obs,
            out,
            ControlStatus::FallbackBrake,
            vec![],
            started,
            0.0,
            0,
        )
    }

    /// No acceptable solve: send the safe reference — the shifted previous plan, which every
    /// neighbour was checked against and which runs out at rest, or standing still where a
    /// neighbour left its plan (`safety::safe_reference`).
    fn fall_back_to_reference(
        &mut self,
        obs: &Observation,
        nominal_inputs: Vec<Input>,
        nominal: Vec<Pose>,
        active: Vec<u32>,
        started: Instant,
        iterations: u32,
    ) -> StepOutput {
        self.fallbacks += 1;
        let status = if nominal_inputs.iter().all(|u| *u == [0.0, 0.0]) {
            ControlStatus::FallbackBrake
        } else {
            ControlStatus::FallbackShifted
        };
        let out = Certified {
            inputs: nominal_inputs,
            poses: nominal,
            alpha: 0.0,
        };
        self.finish(obs, out, status, active, started, 0.0, iterations)
    }

    /// Keeps the previous plan, shifted to this tick (it runs out at rest), instead of solving:
    /// what an agent sends when a neighbour's plan that this cycle must be checked against is
    /// late. The kept plan is the one every neighbour has already been checked against, so it
    /// cannot conflict with a plan that neighbour publishes late (see `crate::node`).
    pub fn hold(&mut self, obs: &Observation) -> StepOutput {
        let started = Instant::now();
        let nominal_inputs = self.nominal_inputs(obs.tick);
        let pose = if obs.pose.iter().all(|v| v.is_finite()) {
            obs.pose
        } else {
            self.last_seen()
        };
        let nominal = rollout_exact(&pose, &nominal_inputs, self.dt);
        let (nominal_inputs, poses) = self.reference(&pose, &nominal_inputs, &nominal, obs);
        self.fallbacks += 1;
        let out = Certified {
            inputs: nominal_inputs,
            poses,
            alpha: 0.0,
        };
        self.finish(obs, out, ControlStatus::Held, vec![], started, 0.0, 0)
    }

    /// What the filter measures against and falls back to: the shifted plan (`nominal`), or
    /// standing still where a neighbour that left its plan makes it unsafe
    /// (`safety::safe_reference`).
    fn reference(
        &self,
        pose: &Pose,
        nominal_inputs: &[Input],
        nominal: &[Pose],
        obs: &Observation,
    ) -> (Vec<Input>, Vec<Pose>) {
        safe_reference(
            pose,
            nominal_inputs,
            nominal,
            obs.neighbours,
            self.settings.d_min,
            self.dt,
        )
    }

    /// The last finite measured pose, or the spec's start before any.
    fn last_seen(&self) -> Pose {
        self.last_pose.unwrap_or(self.start)
    }

    /// A neighbour that stands still (its prediction moves less than 1 cm over the horizon) within
    /// `d_min` of the final goal while this robot is not there; or, in an arena too narrow to pass
    /// another robot (`common::scenario::single_file_axes`), a neighbour with nowhere to go (idle
    /// or arrived) that stands between this robot and its final goal along the arena: no plan
    /// can take it past. (A neighbour on its way is left out: its message names its current
    /// waypoint, not where it will end, so passing it may not be needed.)
    fn goal_blocked_by(&self, obs: &Observation, goal: [f64; 2]) -> Option<u32> {
        let s = &self.settings;
        if !self.supervisor.on_final_waypoint()
            || common::model::dist(&obs.pose, &goal) <= s.goal_tolerance
        {
            return None;
        }
        let usable = || {
            obs.neighbours
                .iter()
                .filter(|n| crate::safety::usable(n, s.horizon))
        };
        let on_goal = usable().find(|n| {
            let (first, last) = (&n.poses[0], &n.poses[s.horizon]);
            common::model::dist(first, last) < 0.01 && common::model::dist(first, &goal) < s.d_min
        });
        let here = [obs.pose[0], obs.pose[1]];
        let axes = common::scenario::single_file_axes(&self.arena, self.robot_radius, s.d_min);
        let in_the_way = || {
            usable().find(|n| {
                let at = [n.poses[0][0], n.poses[0][1]];
                !n.en_route()
                    && axes
                        .iter()
                        .any(|&axis| common::scenario::must_pass(axis, (here, goal), (at, at)))
            })
        };
        on_goal.or_else(in_the_way).map(|n| n.id)
    }

    /// The QP this controller would solve for `obs` right now (no state change).
    pub fn build_qp(&self, obs: &Observation) -> Option<LocalQp> {
        let goal = self.current_goal()?;
        let target = self.supervisor.detour_point().unwrap_or(goal);
        let nominal_inputs = self.nominal_inputs(obs.tick);
        let nominal = rollout_exact(&obs.pose, &nominal_inputs, self.dt);
        Some(formulation::build(&self.problem(
            obs,
            target,
            &nominal_inputs,
            &nominal,
        )))
    }

    fn problem<'a>(
        &'a self,
        obs: &Observation<'a>,
        target: [f64; 2],
        nominal_inputs: &'a [Input],
        nominal: &'a [Pose],
    ) -> Problem<'a> {
        Problem {
            id: self.id,
            settings: &self.settings,
            dt: self.dt,
            arena: &self.arena,
            robot_radius: self.robot_radius,
            pose: obs.pose,
            neighbours: obs.neighbours,
            nominal_inputs,
            nominal,
            guess: None,
            target,
            facing: self.supervisor.facing(target),
        }
    }

    /// `(reused, set up)`: solves that updated a kept Clarabel solver in place, and solves that
    /// set one up ([`SolverCache`]).
    /// Riccati answers that were not accepted, so that Clarabel solved the QP instead.
    pub fn riccati_declined(&self) -> u64 {
        self.riccati_declined
    }

    /// QPs solved linearised about a turn-then-drive guess (the cost of turning first,
    /// [`Self::try_turning_first`]).
    pub fn guess_solves(&self) -> u64 {
        self.guess_solves
    }

    pub fn solver_reuse(&self) -> (u64, u64) {
        (self.solvers.reused, self.solvers.set_up)
    }

    /// The structured Riccati method (setting `solver = riccati`, when the QP is in stage form),
    /// then, if its answer is not accepted, Clarabel (a kept solver, updated in place, when the
    /// pattern allows), then once more from scratch with iterative refinement. Each answer goes
    /// through the same acceptance check; the safety filter after it does not depend on which
    /// solver answered.
    fn solve(&mut self, qp: &QpProblem) -> (Option<QpSolution>, Option<(Vec<Input>, f64)>) {
        let max_iter = self.settings.max_iter;
        if self.settings.solver == QpSolver::Riccati {
            if let Some(staged) = StagedQp::from_qp(qp) {
                let solution = staged.solve(max_iter.min(StagedQp::ITERATION_CAP));
                if let Some(accepted) = self.accept(qp, &solution) {
                    return (Some(solution), Some(accepted));
                }
                self.riccati_declined += 1;
            }
        }
        let mut solution = self.solvers.solve(qp, max_iter);
        let mut accepted = solution.as_ref().and_then(|sol| self.accept(qp, sol));
        if accepted.is_none() {
            solution = qp.solve_with(true, max_iter);
            accepted = solution.as_ref().and_then(|sol| self.accept(qp, sol));
        }
        (solution, accepted)
    }

    /// One solve, no second try: the structured method (or, with `solver = clarabel`, a kept
    /// Clarabel solver), for QPs that are only worth a try (a candidate of
    /// [`Self::try_turning_first`]) — Clarabel's retries there put a step's p99 at 10 ms.
    fn solve_quickly(&mut self, qp: &QpProblem) -> Option<(Vec<Input>, f64)> {
        let max_iter = self.settings.max_iter;
        if self.settings.solver == QpSolver::Riccati {
            let staged = StagedQp::from_qp(qp)?;
            let solution = staged.solve(max_iter.min(StagedQp::ITERATION_CAP));
            return self.accept(qp, &solution);
        }
        let solution = self.solvers.solve(qp, max_iter)?;
        self.accept(qp, &solution)
    }

    /// The previous plan's inputs shifted to `tick` and padded with zeros (every plan ends at
    /// rest, which is how neighbours extend it too); standing still before the first plan.
    fn nominal_inputs(&self, tick: u64) -> Vec<Input> {
        let t_len = self.settings.horizon;
        match &self.previous {
            Some(p) => {
                let shift = tick.saturating_sub(p.tick) as usize;
                (0..t_len)
                    .map(|t| *p.inputs.get(t + shift).unwrap_or(&[0.0, 0.0]))
                    .collect()
            }
            None => vec![[0.0, 0.0]; t_len],
        }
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

    #[allow(clippy::too_many_arguments)]
    fn finish(
        &mut self,
        obs: &Observation,
        out: Certified,
        status: ControlStatus,
        active: Vec<u32>,
        started: Instant,
        violation: f64,
        iterations: u32,
    ) -> StepOutput {
        let Certified {
            inputs,
            poses,
            alpha,
        } = out;
        // Neighbours this plan is pressed against (within 5 cm of d_min at some step): the
        // company a jam needs. Rows that are present but slack do not count.
        let pressing: Vec<u32> = obs
            .neighbours
            .iter()
            .filter(|n| crate::safety::usable(n, poses.len() - 1))
            .filter(|n| {
                (1..poses.len()).any(|t| {
                    common::model::dist(&poses[t], &n.poses[t]) < self.settings.d_min + 0.05
                })
            })
            .map(|n| n.id)
            .collect();
        // Of those, the ones on their way somewhere — not a robot stepping aside itself, which
        // is going back to where it stood (making room for it sent chains of parked robots off
        // their goals in dense grids, each for the one before), unless it is boxed in: then its
        // plan does not say it steps aside (`Supervisor::boxed_in`) — split by whether their
        // plans end at their waypoints.
        let (arriving, travellers): (Vec<&Neighbour>, Vec<&Neighbour>) = obs
            .neighbours
            .iter()
            .filter(|n| pressing.contains(&n.id) && n.en_route() && !n.giving_way)
            .partition(|n| n.arriving(self.settings.goal_tolerance));
        let ids = |ns: Vec<&Neighbour>| ns.iter().map(|n| n.id).collect::<Vec<u32>>();
        // Travellers whose way runs through us (we make room for them sooner). Not in an arena
        // too narrow to pass (single file): there making room only moves us along the arena,
        // ahead of the traveller, and at once it hid the block of a goal beyond us (test
        // `a_goal_beyond_a_robot_that_cannot_be_passed_is_reported_blocked`): as before, half a
        // window.
        let here = [obs.pose[0], obs.pose[1]];
        let single_file = !common::scenario::single_file_axes(
            &self.arena,
            self.robot_radius,
            self.settings.d_min,
        )
        .is_empty();
        let through: Vec<u32> = travellers
            .iter()
            .filter(|_| !single_file)
            .filter(|n| {
                n.heading_for.is_some_and(|to| {
                    let from = [n.poses[0][0], n.poses[0][1]];
                    crate::planner::segment_distance(from, to, here) < self.settings.d_min
                })
            })
            .map(|n| n.id)
            .collect();
        // Of those, the ones getting past on their own: making room for a robot that would have
        // driven past anyway is a trip out and back for nothing, and most trips were such
        // (tuning seeds: 2,543 detours in 167 random scenes, 860 without them).
        let full_travel = self.settings.v_max * self.dt * (poses.len() - 1) as f64;
        let getting_past: Vec<u32> = travellers
            .iter()
            .chain(&arriving)
            .filter(|n| {
                let fraction = if through.contains(&n.id) {
                    GETTING_PAST_THROUGH
                } else {
                    GETTING_PAST_BESIDE
                };
                n.travel() >= fraction * full_travel
            })
            .map(|n| n.id)
            .collect();
        self.supervisor.note_getting_past(getting_past);
        self.supervisor.note_ways_through(through);
        self.supervisor.note_pressure(
            obs.tick,
            &pressing,
            &ids(travellers),
            &ids(arriving),
            &self.settings,
        );
        let cmd = CmdMsg {
            id: self.id,
            tick: obs.tick,
            v: inputs[0][0],
            omega: inputs[0][1],
        };
        // Boxed in while making room, a robot is on its way (to the point it makes room at) even
        // within the tolerance of its goal, where it may stand stuck for good: said as parked,
        // nobody would make room for it (`Supervisor::boxed_in`).
        let en_route = self
            .supervisor
            .en_route(&obs.pose, self.settings.goal_tolerance)
            || self.supervisor.boxed_in();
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
            detours: self.supervisor.detours(),
            rejected_inbound: 0,
            missing_plans: 0,
            skipped_by_neighbours: 0,
            plans_received: 0,
            en_route,
            heading_for: self.steering_for.filter(|_| en_route),
            goal: self.supervisor.current_goal().filter(|_| en_route),
            // A robot giving way with no way out says it is on its way, so that the parked
            // robots boxing it in make room for it (`Supervisor::boxed_in`).
            giving_way: en_route
                && matches!(self.steering().0, Steering::GivingWay { .. })
                && !self.supervisor.boxed_in(),
            // Said while boxed in too, unlike `giving_way`: left out then, the robot it makes
            // room for deferred to it again, and `shut_in36-k1-s50106`'s livelock came back
            // (docs/benchmarks.md, "The three slower scenes, looked into").
            making_room_for: match self.steering().0 {
                Steering::GivingWay { to } => Some(to),
                _ => None,
            },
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
            alpha,
        }
    }
}
