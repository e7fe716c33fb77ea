//! Every message on the wire, as JSON (serde). Field names are docs/design.md's; they are what `z_sub`
//! prints and what a three-line Python script writes.

use serde::{Deserialize, Serialize};

/// `[x, y, theta]`.
pub type Pose = [f64; 3];

/// `dmpc/{fleet}/agent/{id}/state`, put by the simulator once per tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateMsg {
    pub id: u32,
    pub tick: u64,
    /// Simulated time, seconds.
    pub t: f64,
    pub pose: Pose,
    /// The input applied over the previous tick, `[v, omega]`.
    pub vel: [f64; 2],
}

/// `dmpc/{fleet}/agent/{id}/cmd`, put by the agent: the input for `tick`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CmdMsg {
    pub id: u32,
    pub tick: u64,
    pub v: f64,
    pub omega: f64,
}

/// How one control cycle ended. Anything but `Solved` means a fallback plan was sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlStatus {
    /// Clarabel solved the QP and its solution passed our own residual check.
    Solved,
    /// The solve failed; the previous plan, shifted by one step, was used.
    FallbackShifted,
    /// The solve failed and no previous plan was usable: stop.
    FallbackBrake,
    /// The robot holds still on purpose (no goal, or cancelled).
    Idle,
    /// A neighbour that is working but late had not published the plan this cycle must be
    /// checked against: the previous plan, shifted, was kept instead of solving, so that two
    /// plans that never saw each other are never driven at once (see `agent::node`).
    Held,
}

/// `dmpc/{fleet}/agent/{id}/plan`: the predicted trajectory of cycle `cycle`, made at `tick`.
/// `poses[0]` is the state at `tick`; `inputs[t]` drives `poses[t]` to `poses[t+1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanMsg {
    pub id: u32,
    pub cycle: u64,
    pub tick: u64,
    pub dt: f64,
    pub poses: Vec<Pose>,
    pub inputs: Vec<[f64; 2]>,
    /// Neighbours whose collision constraints were switched on.
    pub active: Vec<u32>,
    /// Wall time of the QP build + solve, microseconds (not part of the deterministic result).
    pub solve_us: u64,
    pub status: ControlStatus,
    /// Wall time spent waiting for the predecessor's plan (the sequence barrier), microseconds.
    #[serde(default)]
    pub barrier_wait_us: u64,
    /// This agent's running totals: barrier waits that timed out, fallback plans, detours.
    #[serde(default)]
    pub barrier_timeouts: u64,
    #[serde(default)]
    pub fallbacks: u64,
    #[serde(default)]
    pub detours: u64,
    /// This agent's running total of inbound messages it refused (ticks, plans, goals).
    #[serde(default)]
    pub rejected_inbound: u64,
    /// This agent's running total of neighbours it predicted from their state because the plan
    /// the cycle needed (an alive neighbour's plan of cycle k or k − 1, by the sequence order) was
    /// not there in time. Zero in a lockstep run that equals the reference.
    #[serde(default)]
    pub missing_plans: u64,
    /// This agent's running total of neighbours whose barrier said they had skipped the cycle
    /// wanted of them (real time: an agent acts on the newest tick), known by their latest plan
    /// instead without a wait. Zero in lockstep.
    #[serde(default)]
    pub skipped_by_neighbours: u64,
    /// This agent's running total of neighbours' plans its subscriptions delivered (they follow
    /// its neighbourhood: this grows with its neighbours, not with the fleet).
    #[serde(default)]
    pub plans_received: u64,
    /// The robot has a goal it has not reached yet, or is making room with no way out (parked
    /// robots give way to such robots).
    #[serde(default)]
    pub en_route: bool,
    /// The point it steered for this cycle (its goal, a waypoint round standing robots, a
    /// detour), while `en_route`: a parked robot in its way gives way off the line to it, and
    /// not onto it.
    #[serde(default)]
    pub heading_for: Option<[f64; 2]>,
    /// Its route's current waypoint (its goal, or the next waypoint of a route), while
    /// `en_route`: a parked robot giving way keeps off the line to it as well as off the line to
    /// `heading_for`, which may be a waypoint round standing robots or a detour.
    #[serde(default)]
    pub goal: Option<[f64; 2]>,
    /// It is stepping aside for a robot on its way (a give-way detour, off its goal): en route,
    /// but only back to where it stood, so a parked robot does not give way to it in turn.
    #[serde(default)]
    pub giving_way: bool,
    /// While it gives way (stepping aside, or boxed in while doing so), the robot it makes room
    /// for: that robot does not let it go first in a jam (it is not in that robot's way, it is
    /// leaving it).
    #[serde(default)]
    pub making_room_for: Option<u32>,
    /// Wall clock (µs since the Unix epoch) when the solve started and when the plan was put:
    /// for measuring the barrier hop across processes on one host.
    #[serde(default)]
    pub solve_started_unix_us: u64,
    #[serde(default)]
    pub published_unix_us: u64,
}

/// `dmpc/{fleet}/sim/tick`: the clock of the fleet. Carries every robot's state at `tick`, so
/// that an agent sees one consistent snapshot (and the per-robot `state` keys are for observers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TickMsg {
    pub tick: u64,
    pub t: f64,
    pub states: Vec<StateMsg>,
    /// The run is over: agents stop.
    #[serde(default)]
    pub done: bool,
    /// The agents alive as the simulator saw them when it published this tick (sorted): the
    /// sequence order of the cycle. Every agent takes the same order from the same tick, so a
    /// token that reached some agents and not yet others (at start-up, on a restart) cannot make
    /// two agents solve in different orders. Absent: each agent uses its own liveliness view.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alive: Option<Vec<u32>>,
    /// Real time only: how long past its beat the simulator waits for a missing command of this
    /// tick before it holds the robot, milliseconds (the clock's stretch, which follows the
    /// fleet's cycle between `simulator --min-stretch-ms` and `--max-stretch-ms`); absent in
    /// lockstep. The
    /// agents take their barrier waits from it ([`crate::config::barrier_timing`]), so an agent
    /// started by hand waits as the clock it serves allows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_stretch_ms: Option<u64>,
}

/// What an event says happened; on the wire the snake_case name (`"goal_accepted"`), so that a
/// Python client reads and matches plain strings. An event of any other kind does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A goal or route was taken (detail: `{waypoints, heading}`).
    GoalAccepted,
    /// A put on `goal` was refused (detail: the reason).
    GoalRejected,
    /// A waypoint was reached (detail: `{waypoint}`, its index).
    GoalReached,
    /// The last waypoint of the route was reached.
    RouteFinished,
    /// The route was cancelled: the robot stops and holds where it stops (making room when
    /// pressed, as any idle robot does, unless `idle_makes_room` is off).
    Cancelled,
    /// A cycle ended without a solved plan (detail: the `ControlStatus`).
    Fallback,
    /// The final goal is occupied by a standing robot, or lies beyond a robot with nowhere to go
    /// in an arena too narrow to pass it (detail: `{by}`).
    GoalBlocked,
    /// It no longer is (detail: `{by}`, who was in the way).
    GoalUnblocked,
    /// It left its goal to make room for a robot on its way, and comes back once that robot's
    /// way is clear (detail: `{to}`, the robot it makes room for). Said when each trip starts, so
    /// an operator sees why a robot that had arrived moves again, and robots that keep making
    /// room for each other show up as such.
    GivingWay,
}

impl EventKind {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::GoalAccepted => "goal_accepted",
            EventKind::GoalRejected => "goal_rejected",
            EventKind::GoalReached => "goal_reached",
            EventKind::RouteFinished => "route_finished",
            EventKind::Cancelled => "cancelled",
            EventKind::Fallback => "fallback",
            EventKind::GoalBlocked => "goal_blocked",
            EventKind::GoalUnblocked => "goal_unblocked",
            EventKind::GivingWay => "giving_way",
        }
    }
}

impl std::fmt::Display for EventKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a run ended; on the wire the snake_case name. A summary without the field (written
/// before it existed) reads as `all_arrived`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ended {
    /// Every robot reached its final goal.
    #[default]
    AllArrived,
    /// The scenario's `max_time` came first.
    MaxTime,
    /// Stopped: a signal, or a get on `sim/stop`.
    Stopped,
}

impl std::fmt::Display for Ended {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Ended::AllArrived => "all_arrived",
            Ended::MaxTime => "max_time",
            Ended::Stopped => "stopped",
        })
    }
}

/// `dmpc/{fleet}/agent/{id}/event`: what happened to an agent's goals and plans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventMsg {
    pub id: u32,
    pub tick: u64,
    pub kind: EventKind,
    /// The accepted route, the reason of a rejection, the reached waypoint, the fallback status.
    pub detail: serde_json::Value,
}

/// `dmpc/{fleet}/sim/metrics`, once per tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsMsg {
    pub tick: u64,
    pub t: f64,
    pub min_distance: f64,
    /// Distinct pairs that came closer than d_safe so far.
    pub collisions: usize,
    pub arrived: usize,
    pub d_safe: f64,
}

impl PlanMsg {
    /// The plan's poses as seen from `tick` (>= `self.tick`), `len` poses long: dropped from the
    /// front by the age of the plan and padded by holding the last pose (plans end at rest), so that a plan made at
    /// an older tick lines up with the consumer's own horizon.
    pub fn shifted_poses(&self, tick: u64, len: usize) -> Vec<Pose> {
        let shift = tick.saturating_sub(self.tick) as usize;
        let mut out: Vec<Pose> = self.poses.iter().skip(shift).take(len).copied().collect();
        if out.is_empty() {
            out.push(*self.poses.last().expect("a plan has at least one pose"));
        }
        // Every plan ends at rest: beyond its horizon the robot stays where the plan ends (its
        // controller pads its own shifted plan with zero inputs the same way).
        let last = *out.last().unwrap();
        out.resize(len, last);
        out
    }
}

/// Per-agent line of the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSummary {
    pub id: u32,
    pub arrived: bool,
    /// Time of (last) arrival at the final goal, seconds; `null` if it never arrived.
    pub time_s: Option<f64>,
    pub path_m: f64,
    pub min_distance: f64,
    /// Final goals reached: 1 for a scenario's own goal, one more for every operator's goal or
    /// route it finished.
    #[serde(default)]
    pub goals_reached: u32,
    /// Not arrived, and its goal is within `d_min` of a robot standing still, or, in an arena too
    /// narrow to pass another robot, beyond a robot with nowhere to go: it cannot get there while
    /// that robot stays (reported, never a silent wait).
    #[serde(default)]
    pub blocked: bool,
}

/// Percentiles of the QP solve time, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct SolveStats {
    pub p50: u64,
    pub p99: u64,
    pub max: u64,
}

/// The end-of-run summary (`sim/summary`, `--summary PATH`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub scenario: String,
    pub agents: usize,
    pub mode: String,
    pub neighbours: String,
    pub success: bool,
    pub arrived: usize,
    /// Number of distinct pairs that came closer than `d_safe` at some tick.
    pub collisions: usize,
    pub min_distance: f64,
    pub makespan_s: f64,
    pub sum_time_s: f64,
    pub path_length_ratio: f64,
    pub ticks: u64,
    pub wall_s: f64,
    pub barrier_timeouts: u64,
    pub fallbacks: u64,
    /// Deadlock resolutions: how often a stalled robot was sent on a detour.
    #[serde(default)]
    pub detours: u64,
    pub solve_us: SolveStats,
    /// Alive agents' commands that had not come when their tick was stepped (lockstep: after
    /// `cmd_timeout` — the run has left the reference; real time: after the clock's stretch),
    /// summed over robots and ticks; the robot was held for that tick.
    #[serde(default)]
    pub late_commands: u64,
    /// Robot-ticks in which the simulator held a robot (zero input) because its command for the
    /// tick did not come (a late, dead, hung or cut-off agent).
    #[serde(default)]
    pub watchdog_holds: u64,
    /// Real time: ticks the clock stepped after their wall-clock beat because a command was
    /// missing (the clock stretches rather than step a robot on a stale command).
    #[serde(default)]
    pub stretched_ticks: u64,
    /// Real time: the wall time those ticks added, seconds.
    #[serde(default)]
    pub stretch_s: f64,
    /// Real time: the longest the fleet's measured cycles let a tick wait past its beat,
    /// milliseconds (the clock's stretch follows the cycle between `--min-stretch-ms` and
    /// `--max-stretch-ms`; the first tick, with no cycle measured yet, may wait the most and is
    /// not counted here). 0 in lockstep.
    #[serde(default)]
    pub peak_stretch_ms: u64,
    /// Commands the simulator dropped: malformed, an id not of the scenario or not of its key, a
    /// tick in the future or too old, or a non-finite input.
    #[serde(default)]
    pub rejected_commands: u64,
    /// Inbound messages the agents refused (sim/tick out of range or broken, plans no cycle can
    /// use, goals that are not valid), summed over agents (each agent's latest running total).
    #[serde(default)]
    pub rejected_by_agents: u64,
    /// Neighbour predictions made from a state because the plan the cycle needed had not come
    /// (summed over agents): in lockstep, each one is a place where a run may leave the reference.
    #[serde(default)]
    pub missing_plans: u64,
    /// Neighbours known by their latest plan because they had skipped the cycle wanted of them
    /// (summed over agents; real time only, `neighbours::late`).
    #[serde(default)]
    pub skipped_by_neighbours: u64,
    /// Neighbours' plans the agents' subscriptions delivered, summed over agents.
    #[serde(default)]
    pub plans_received: u64,
    /// Why the run ended (`all_arrived`, `max_time` or `stopped` on the wire).
    #[serde(default)]
    pub ended: Ended,
    pub per_agent: Vec<AgentSummary>,
}

impl Summary {
    /// The summary without the fields that depend on the wall clock, for comparing runs.
    pub fn deterministic_part(&self) -> Summary {
        Summary {
            wall_s: 0.0,
            solve_us: SolveStats::default(),
            barrier_timeouts: 0,
            late_commands: 0,
            watchdog_holds: 0,
            stretched_ticks: 0,
            stretch_s: 0.0,
            peak_stretch_ms: 0,
            rejected_commands: 0,
            rejected_by_agents: 0,
            missing_plans: 0,
            skipped_by_neighbours: 0,
            plans_received: 0,
            ..self.clone()
        }
    }

    /// A human-readable table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "scenario {}  agents {}  mode {}  neighbours {}",
            self.scenario, self.agents, self.mode, self.neighbours
        );
        if self.ended == Ended::AllArrived {
            let _ = writeln!(
                s,
                "success {}  arrived {}/{}  collisions {}  min_distance {:.3} m  makespan {:.1} s  sum_time {:.1} s  path_ratio {:.3}",
                self.success, self.arrived, self.agents, self.collisions, self.min_distance,
                self.makespan_s, self.sum_time_s, self.path_length_ratio
            );
        } else {
            // A run that ended at max time or when stopped (operators, a dispatcher): what the
            // robots finished, not an arrival makespan that may not apply.
            let goals: u32 = self.per_agent.iter().map(|a| a.goals_reached).sum();
            let _ = writeln!(
                s,
                "success {}  goals_finished {goals}  at_goal_now {}/{}  collisions {}  min_distance {:.3} m  path_ratio {:.3}",
                self.success, self.arrived, self.agents, self.collisions, self.min_distance,
                self.path_length_ratio
            );
        }
        let _ = writeln!(
            s,
            "ticks {}  ended {}  wall {:.2} s  barrier_timeouts {}  late_commands {}  fallbacks {}  detours {}  solve p50 {} us  p99 {} us  max {} us",
            self.ticks, self.ended, self.wall_s, self.barrier_timeouts, self.late_commands, self.fallbacks, self.detours,
            self.solve_us.p50, self.solve_us.p99, self.solve_us.max
        );
        if self.watchdog_holds > 0
            || self.rejected_commands > 0
            || self.rejected_by_agents > 0
            || self.missing_plans > 0
            || self.skipped_by_neighbours > 0
        {
            let _ = writeln!(
                s,
                "watchdog_holds {}  rejected_commands {}  rejected_by_agents {}  missing_plans {}  skipped_by_neighbours {}",
                self.watchdog_holds,
                self.rejected_commands,
                self.rejected_by_agents,
                self.missing_plans,
                self.skipped_by_neighbours
            );
        }
        if self.stretched_ticks > 0 {
            let _ = writeln!(
                s,
                "real time stretched: {} ticks, {:.2} s added; a tick allowed up to {} ms",
                self.stretched_ticks, self.stretch_s, self.peak_stretch_ms
            );
        }
        // As wide as the widest id (any u32 is a legal id), at least 4.
        let w = self
            .per_agent
            .iter()
            .map(|a| a.id.to_string().len())
            .max()
            .unwrap_or(0)
            .max(4);
        let _ = writeln!(
            s,
            "{:>w$} {:>8} {:>9} {:>8} {:>9} {:>6}",
            "id", "arrived", "time_s", "path_m", "min_dist", "goals"
        );
        for a in &self.per_agent {
            let t = a
                .time_s
                .map(|t| format!("{t:.1}"))
                .unwrap_or_else(|| "-".into());
            let _ = writeln!(
                s,
                "{:>w$} {:>8} {:>9} {:>8.2} {:>9.3} {:>6}{}",
                a.id,
                a.arrived,
                t,
                a.path_m,
                a.min_distance,
                a.goals_reached,
                if a.blocked {
                    "  blocked: its goal is occupied, or beyond a robot it cannot pass"
                } else {
                    ""
                }
            );
        }
        s
    }
}

/// Microseconds since the Unix epoch.
pub fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Events are typed in Rust and plain strings on the wire (what the Python clients match).
    #[test]
    fn event_kinds_are_their_wire_names() {
        use EventKind::*;
        for k in [
            GoalAccepted,
            GoalRejected,
            GoalReached,
            RouteFinished,
            Cancelled,
            Fallback,
            GoalBlocked,
            GoalUnblocked,
            GivingWay,
        ] {
            assert_eq!(serde_json::to_value(k).unwrap(), k.as_str());
        }
        let ev = r#"{"id": 1, "tick": 2, "kind": "goal_reached", "detail": {"waypoint": 0}}"#;
        assert_eq!(
            serde_json::from_str::<EventMsg>(ev).unwrap().kind,
            GoalReached
        );
        let rogue = r#"{"id": 1, "tick": 2, "kind": "self_destruct", "detail": null}"#;
        assert!(serde_json::from_str::<EventMsg>(rogue).is_err());
        for e in [Ended::AllArrived, Ended::MaxTime, Ended::Stopped] {
            assert_eq!(serde_json::to_value(e).unwrap(), e.to_string());
        }
    }

    #[test]
    fn plan_shift_drops_and_pads() {
        let plan = PlanMsg {
            id: 1,
            cycle: 3,
            tick: 3,
            dt: 0.1,
            poses: vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]],
            inputs: vec![[1.0, 0.0], [1.0, 0.0]],
            active: vec![],
            solve_us: 0,
            status: ControlStatus::Solved,
            barrier_wait_us: 0,
            barrier_timeouts: 0,
            fallbacks: 0,
            detours: 0,
            rejected_inbound: 0,
            missing_plans: 0,
            skipped_by_neighbours: 0,
            plans_received: 0,
            en_route: false,
            heading_for: None,
            goal: None,
            giving_way: false,
            making_room_for: None,
            solve_started_unix_us: 0,
            published_unix_us: 0,
        };
        // Shifted by one tick; beyond its end the plan is at rest (its last pose, not its last
        // input driven on: that would be an arc nobody checked).
        let s = plan.shifted_poses(4, 3);
        assert_eq!(s, vec![plan.poses[1], plan.poses[2], plan.poses[2]]);
        let s = plan.shifted_poses(10, 2);
        assert_eq!(s, vec![plan.poses[2], plan.poses[2]]);
    }

    #[test]
    fn floats_roundtrip_bit_exact() {
        let x = 0.1f64 + 0.2 + 1e-17 * 3.0;
        let y: f64 = serde_json::from_str(&serde_json::to_string(&x).unwrap()).unwrap();
        assert_eq!(x.to_bits(), y.to_bits());
    }
}
