//! `World`: the robots' true states and everything the summary reports.

use common::messages::{AgentSummary, Ended, SolveStats, StateMsg, Summary};
use common::metrics::LogHistogram;
use common::model::{dist, route_length, step_exact, wrap_angle};
use common::scenario::{must_pass, single_file_axes, Scenario};
use common::MpcSettings;
use std::collections::BTreeSet;

/// Per-robot bookkeeping.
#[derive(Debug, Clone)]
struct Robot {
    id: u32,
    pose: [f64; 3],
    vel: [f64; 2],
    /// `None`: idle (no goal yet, or cancelled) — counts as arrived, there is nothing to do.
    final_goal: Option<[f64; 2]>,
    /// The current route, and the waypoint the robot is on its way to: the waypoints before it
    /// are passed (within `MpcSettings::waypoint_pass_radius`, as the robot's supervisor passes
    /// them), so a route is home only once its last leg is reached, not when the robot happens
    /// to cross its last point earlier (a route back to the start was home at tick 0).
    route: Vec<[f64; 2]>,
    leg: usize,
    straight_line_m: f64,
    path_m: f64,
    min_distance: f64,
    /// Tick at which the robot last entered the goal tolerance (and has stayed since).
    arrived_at: Option<u64>,
    /// Final goals reached so far (each route counts once, however often the robot is pushed
    /// out of the tolerance and back).
    goals_reached: u32,
    /// Whether the current route has been counted in `goals_reached`.
    counted: bool,
}

impl Robot {
    /// Arrival at the current final goal (an idle robot has arrived), on the route's last leg.
    fn update_arrival(&mut self, s: &MpcSettings, tick: u64) {
        while self.leg + 1 < self.route.len()
            && dist(&self.pose, &self.route[self.leg]) <= s.waypoint_pass_radius()
        {
            self.leg += 1;
        }
        let on_last_leg = self.leg + 1 >= self.route.len();
        let inside = self
            .final_goal
            .is_none_or(|g| on_last_leg && dist(&self.pose, &g) <= s.goal_tolerance);
        match (inside, self.arrived_at) {
            (true, None) => self.arrived_at = Some(tick),
            (false, Some(_)) => self.arrived_at = None,
            _ => {}
        }
        if inside && self.final_goal.is_some() && !self.counted {
            self.goals_reached += 1;
            self.counted = true;
        }
    }
}

/// The simulated fleet.
#[derive(Debug, Clone)]
pub struct World {
    scenario: Scenario,
    robots: Vec<Robot>,
    tick: u64,
    min_distance: f64,
    /// The minimum pairwise distance at the latest tick (no series: constant memory).
    tick_min_distance: f64,
    collision_pairs: BTreeSet<(u32, u32)>,
    rejected_commands: u64,
}

impl World {
    pub fn new(scenario: &Scenario) -> Self {
        let robots = scenario
            .agents
            .iter()
            .map(|a| Robot {
                id: a.id,
                pose: [a.start[0], a.start[1], wrap_angle(a.start[2])],
                vel: [0.0, 0.0],
                final_goal: a.route.last().copied(),
                route: a.route.clone(),
                leg: 0,
                straight_line_m: route_length(&a.start, &a.route),
                path_m: 0.0,
                min_distance: f64::INFINITY,
                arrived_at: None,
                goals_reached: 0,
                counted: false,
            })
            .collect();
        let mut w = World {
            scenario: scenario.clone(),
            robots,
            tick: 0,
            min_distance: f64::INFINITY,
            tick_min_distance: f64::INFINITY,
            collision_pairs: BTreeSet::new(),
            rejected_commands: 0,
        };
        w.observe();
        w
    }

    pub fn tick(&self) -> u64 {
        self.tick
    }
    pub fn time(&self) -> f64 {
        self.tick as f64 * self.scenario.dt
    }
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
    pub fn ids(&self) -> Vec<u32> {
        self.robots.iter().map(|r| r.id).collect()
    }
    pub fn pose(&self, id: u32) -> Option<[f64; 3]> {
        self.robots.iter().find(|r| r.id == id).map(|r| r.pose)
    }
    pub fn positions(&self) -> Vec<(u32, [f64; 2])> {
        self.robots
            .iter()
            .map(|r| (r.id, [r.pose[0], r.pose[1]]))
            .collect()
    }
    /// Minimum pairwise distance at the latest tick.
    pub fn tick_min_distance(&self) -> f64 {
        self.tick_min_distance
    }
    /// Minimum pairwise distance over every tick so far.
    pub fn min_distance(&self) -> f64 {
        self.min_distance
    }
    /// Commands that were not finite and were replaced by a stop.
    pub fn rejected_commands(&self) -> u64 {
        self.rejected_commands
    }

    /// The state message of every robot at the current tick.
    pub fn states(&self) -> Vec<StateMsg> {
        self.robots
            .iter()
            .map(|r| StateMsg {
                id: r.id,
                tick: self.tick,
                t: self.time(),
                pose: r.pose,
                vel: r.vel,
            })
            .collect()
    }

    /// Applies `commands` (`[v, omega]` per id; a robot without one stops) for one `dt`,
    /// clamped to the robot's limits, and advances the tick.
    pub fn step(&mut self, commands: &[(u32, [f64; 2])]) {
        let s = &self.scenario.controller;
        let dt = self.scenario.dt;
        for r in &mut self.robots {
            let u = commands
                .iter()
                .find(|(id, _)| *id == r.id)
                .map(|(_, u)| *u)
                .unwrap_or([0.0, 0.0]);
            let u = if u.iter().all(|v| v.is_finite()) {
                [
                    u[0].clamp(s.v_min.min(0.0), s.v_max),
                    u[1].clamp(-s.omega_max, s.omega_max),
                ]
            } else {
                self.rejected_commands += 1;
                [0.0, 0.0]
            };
            let next = step_exact(&r.pose, &u, dt);
            r.path_m += dist(&r.pose, &next);
            r.pose = [next[0], next[1], wrap_angle(next[2])];
            r.vel = u;
        }
        self.tick += 1;
        self.observe();
    }

    /// One pass over the pairs: the tick's minimum distance, each robot's minimum, and the pairs
    /// closer than d_safe.
    fn observe(&mut self) {
        let mut tick_min = f64::INFINITY;
        for i in 0..self.robots.len() {
            for j in i + 1..self.robots.len() {
                let d = dist(&self.robots[i].pose, &self.robots[j].pose);
                tick_min = tick_min.min(d);
                self.robots[i].min_distance = self.robots[i].min_distance.min(d);
                self.robots[j].min_distance = self.robots[j].min_distance.min(d);
                if d < self.scenario.d_safe {
                    self.collision_pairs
                        .insert((self.robots[i].id, self.robots[j].id));
                }
            }
        }
        self.min_distance = self.min_distance.min(tick_min);
        self.tick_min_distance = tick_min;
        let tick = self.tick;
        for r in &mut self.robots {
            r.update_arrival(&self.scenario.controller, tick);
        }
    }

    /// An operator gave robot `id` a new route: arrival is now scored against its last waypoint,
    /// and the straight-line reference grows by the new legs. An empty route (a cancel) makes
    /// the robot idle.
    pub fn set_route(&mut self, id: u32, route: &[[f64; 2]]) {
        if let Some(r) = self.robots.iter_mut().find(|r| r.id == id) {
            r.straight_line_m += route_length(&r.pose, route);
            r.final_goal = route.last().copied();
            r.route = route.to_vec();
            r.leg = 0;
            r.arrived_at = None;
            r.counted = false;
            r.update_arrival(&self.scenario.controller, self.tick);
        }
    }

    /// Distinct pairs that have come closer than d_safe so far.
    pub fn collisions(&self) -> usize {
        self.collision_pairs.len()
    }

    /// Robots currently within the goal tolerance of their final goal.
    pub fn arrived(&self) -> usize {
        self.robots
            .iter()
            .filter(|r| r.arrived_at.is_some())
            .count()
    }

    /// Whether `r` has a goal it has not reached that another robot, standing still, occupies
    /// (within `d_min`), or, in an arena too narrow to pass another robot
    /// (`common::scenario::single_file_axes`), that lies beyond a robot with nowhere to go (idle
    /// or arrived) along the arena: no plan can take it there while that robot stays. The same
    /// rule as the agent's `goal_blocked` event.
    fn blocked(&self, r: &Robot) -> bool {
        let Some(goal) = r.final_goal else {
            return false;
        };
        let d_min = self.scenario.controller.d_min;
        let axes = single_file_axes(&self.scenario.arena, self.scenario.robot_radius, d_min);
        let here = [r.pose[0], r.pose[1]];
        r.arrived_at.is_none()
            && self.robots.iter().filter(|o| o.id != r.id).any(|o| {
                let at = [o.pose[0], o.pose[1]];
                let done = o.final_goal.is_none() || o.arrived_at.is_some();
                (o.vel == [0.0, 0.0] && dist(&o.pose, &goal) < d_min)
                    || (done
                        && axes
                            .iter()
                            .any(|&axis| must_pass(axis, (here, goal), (at, at))))
            })
    }

    pub fn all_arrived(&self) -> bool {
        self.robots.iter().all(|r| r.arrived_at.is_some())
    }

    /// The run ends when everyone has arrived or at `max_time`.
    pub fn done(&self) -> bool {
        self.all_arrived() || self.tick >= self.scenario.max_ticks()
    }

    /// The end-of-run summary. `solve_us` holds all solve times seen; the rest is from the world.
    pub fn summary(
        &self,
        wall_s: f64,
        solve_us: &LogHistogram,
        barrier_timeouts: u64,
        fallbacks: u64,
        detours: u64,
    ) -> Summary {
        let dt = self.scenario.dt;
        let per_agent: Vec<AgentSummary> = self
            .robots
            .iter()
            .map(|r| AgentSummary {
                id: r.id,
                arrived: r.arrived_at.is_some(),
                time_s: r.arrived_at.map(|k| k as f64 * dt),
                path_m: r.path_m,
                min_distance: r.min_distance,
                goals_reached: r.goals_reached,
                blocked: self.blocked(r),
            })
            .collect();
        let arrived = per_agent.iter().filter(|a| a.arrived).count();
        let times: Vec<f64> = per_agent.iter().filter_map(|a| a.time_s).collect();
        let straight: f64 = self.robots.iter().map(|r| r.straight_line_m).sum();
        let path: f64 = self.robots.iter().map(|r| r.path_m).sum();
        let collisions = self.collision_pairs.len();
        Summary {
            scenario: self.scenario.name.clone(),
            agents: self.robots.len(),
            mode: self.scenario.controller.collision.to_string(),
            neighbours: self.scenario.controller.neighbours.to_string(),
            success: arrived == self.robots.len() && collisions == 0,
            arrived,
            collisions,
            min_distance: self.min_distance,
            makespan_s: times.iter().cloned().fold(0.0, f64::max),
            sum_time_s: times.iter().fold(0.0, |a, t| a + t), // an empty sum is +0, not -0
            path_length_ratio: if straight > 0.0 { path / straight } else { 1.0 },
            ticks: self.tick,
            wall_s,
            barrier_timeouts,
            fallbacks,
            detours,
            solve_us: SolveStats {
                p50: solve_us.percentile(50.0),
                p99: solve_us.percentile(99.0),
                max: solve_us.max(),
            },
            late_commands: 0,
            watchdog_holds: 0,
            stretched_ticks: 0,
            stretch_s: 0.0,
            peak_stretch_ms: 0,
            rejected_commands: self.rejected_commands,
            rejected_by_agents: 0,
            missing_plans: 0,
            skipped_by_neighbours: 0,
            plans_received: 0,
            ended: if self.all_arrived() {
                Ended::AllArrived
            } else if self.tick >= self.scenario.max_ticks() {
                Ended::MaxTime
            } else {
                Ended::Stopped
            },
            per_agent,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        Scenario::parse(
            "arena = { min = [-2, -2], max = [2, 2] }\nmax_time = 1.0\n[[agents]]\nstart = [0, 0, 0]\ngoal = [1, 0]\n[[agents]]\nstart = [0, 0.5, 0]\ngoal = [0, 0.5]\n",
            "w",
            "w",
        )
        .unwrap()
    }

    #[test]
    fn inputs_are_clamped_and_nan_stops() {
        let mut w = World::new(&scenario());
        w.step(&[(0, [10.0, 0.0]), (1, [f64::NAN, 0.0])]);
        let p = w.pose(0).unwrap();
        assert!((p[0] - 0.022).abs() < 1e-12, "{p:?}");
        assert_eq!(w.pose(1).unwrap(), [0.0, 0.5, 0.0]);
        assert_eq!(w.rejected_commands(), 1);
    }

    /// In a corridor 0.45 m across (0.24 m between two centres side by side, under d_min) a goal
    /// sent at run time beyond a robot parked on its own goal is reported blocked; one short of
    /// it is not, nor the same goal in a corridor wide enough to pass.
    #[test]
    fn a_goal_beyond_a_robot_that_cannot_be_passed_is_blocked() {
        let corridor = |half: f64| {
            let text = format!("arena = {{ min = [-2, {}], max = [2, {half}] }}\nmax_time = 1.0\n[[agents]]\nstart = [-1.5, 0, 0]\ngoal = [-1.2, 0]\n[[agents]]\nstart = [0, 0, 0]\ngoal = [0, 0]\n", -half);
            World::new(&Scenario::parse(&text, "w", "w").unwrap())
        };
        let blocked =
            |w: &World| w.summary(0.0, &LogHistogram::default(), 0, 0, 0).per_agent[0].blocked;
        let mut w = corridor(0.225);
        w.step(&[]);
        assert!(!blocked(&w));
        w.set_route(0, &[[1.5, 0.0]]);
        assert!(blocked(&w));
        w.set_route(0, &[[-0.5, 0.0]]);
        assert!(!blocked(&w));
        let mut wide = corridor(0.3);
        wide.step(&[]);
        wide.set_route(0, &[[1.5, 0.0]]);
        assert!(!blocked(&wide));
    }

    /// A route out to (0.5, 0) and back to the start is not home at the start, where it begins,
    /// nor on the way out; it is once the robot has passed the waypoint (within 10 cm) and come
    /// back (the bench scored such a route home at tick 0, makespan 0).
    #[test]
    fn a_route_is_home_only_on_its_last_leg() {
        let text = "arena = { min = [-2, -2], max = [2, 2] }\nmax_time = 10.0\n[[agents]]\nstart = [0, 0, 0]\nwaypoints = [[0.5, 0], [0, 0]]\n";
        let mut w = World::new(&Scenario::parse(text, "w", "w").unwrap());
        assert_eq!(w.arrived(), 0);
        // Out at 0.2 m/s: 0.4 m in 20 ticks, within the 10 cm that passes the waypoint.
        for _ in 0..20 {
            w.step(&[(0, [0.2, 0.0])]);
            assert_eq!(w.arrived(), 0);
        }
        for _ in 0..20 {
            w.step(&[(0, [-0.2, 0.0])]);
        }
        w.step(&[]);
        let s = w.summary(0.0, &LogHistogram::default(), 0, 0, 0);
        assert_eq!(
            (s.per_agent[0].arrived, s.per_agent[0].goals_reached),
            (true, 1),
            "{s:?}"
        );
    }

    #[test]
    fn new_routes_and_cancels_change_what_arrived_means() {
        let mut w = World::new(&scenario());
        w.step(&[]);
        assert_eq!(
            (
                w.arrived(),
                w.summary(0.0, &LogHistogram::default(), 0, 0, 0).per_agent[1].goals_reached
            ),
            (1, 1)
        );
        // Robot 1 sits on its goal; a new goal 0.1 m ahead is not reached yet.
        w.set_route(1, &[[0.1, 0.5]]);
        assert_eq!(w.arrived(), 0);
        w.step(&[(1, [0.2, 0.0])]);
        w.step(&[(1, [0.0, 0.0])]);
        let s = w.summary(0.0, &LogHistogram::default(), 0, 0, 0);
        assert_eq!(
            (s.per_agent[1].arrived, s.per_agent[1].goals_reached),
            (false, 1)
        );
        for _ in 0..3 {
            w.step(&[(1, [0.2, 0.0])]);
        }
        w.step(&[]);
        let s = w.summary(0.0, &LogHistogram::default(), 0, 0, 0);
        assert_eq!(
            (s.per_agent[1].arrived, s.per_agent[1].goals_reached),
            (true, 2),
            "{s:?}"
        );
        // A cancel makes robot 0 idle: nothing left to do counts as arrived.
        w.set_route(0, &[]);
        assert!(w.all_arrived());
        assert_eq!(
            w.summary(0.0, &LogHistogram::default(), 0, 0, 0).ended,
            Ended::AllArrived
        );
    }

    #[test]
    fn collisions_and_arrival_are_tracked() {
        let mut w = World::new(&scenario());
        for _ in 0..10 {
            w.step(&[(0, [0.0, 0.0])]);
        }
        assert!(w.done());
        let s = w.summary(0.0, &LogHistogram::default(), 0, 0, 0);
        assert_eq!(s.arrived, 1);
        assert!(!s.success);
        assert_eq!(s.collisions, 0);
        assert!((s.min_distance - 0.5).abs() < 1e-12);
    }
}
