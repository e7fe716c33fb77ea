//! The supervisor: what the controller is trying to reach this cycle. It owns the route
//! (waypoints, the heading to face at the end), watches progress, and resolves jams.
//!
//! Jams. The collision rows keep robots apart but do not make them pass each other: in a
//! symmetric scene every robot can end up pressed against its neighbours' half-planes, each
//! cost pulling it into the others. The rows' turn (everyone leans right) resolves most of them
//! before contact; what is left is resolved by *priority*: robots are totally ordered (a lower id
//! goes first). A robot that made less than `stall_progress` towards its target over its stall
//! window while constrained gives way — it detours to its right for `detour_ticks` — if one of
//! the robots constraining it has priority over it. The robot with the highest priority in a jam
//! never gives way on the first stall, so a jam never becomes a rotation of everyone detouring at
//! once (what identical timers did); it gives way only when it has been stalled for two windows
//! in a row (the robots in its way are not stalled themselves: parked at their goals, or idle).
//! Stall windows grow with the robot's rank, so robots of one jam do not decide in the same tick.
//! Every detour target is only a target: the plan that reaches for it still passes the safety
//! filter, so no detour can cost safety.

use crate::controller::{Neighbour, Observation};
use common::messages::Pose;
use common::model::dist;
use common::scenario::Arena;
use common::MpcSettings;
use std::collections::VecDeque;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Detour {
    point: [f64; 2],
    until_tick: u64,
}

/// Route, progress and jam resolution for one robot.
#[derive(Debug, Clone)]
pub struct Supervisor {
    id: u32,
    route: Vec<[f64; 2]>,
    waypoint: usize,
    /// Heading to face at the last waypoint (operators' `{x, y, theta}`).
    final_heading: Option<f64>,
    /// Within the goal tolerance of the last waypoint since the route was set: from then on the
    /// robot turns to `final_heading`. (Weighting the heading any earlier parks a unicycle
    /// sideways, short of its goal: measured 6 cm.)
    at_final_goal: bool,
    /// Distance to the current waypoint over the last stall window.
    progress: VecDeque<f64>,
    detour: Option<Detour>,
    /// Ids of the neighbours whose rows were in the QP during the last stall window, with the
    /// tick they last were.
    constrained_by: Vec<(u32, u64)>,
    /// Consecutive stall windows without progress.
    stalls: u32,
    detours: u64,
}

impl Supervisor {
    pub fn new(id: u32, route: Vec<[f64; 2]>) -> Self {
        Supervisor {
            id,
            route,
            waypoint: 0,
            final_heading: None,
            at_final_goal: false,
            progress: VecDeque::new(),
            detour: None,
            constrained_by: Vec::new(),
            stalls: 0,
            detours: 0,
        }
    }

    pub fn current_goal(&self) -> Option<[f64; 2]> {
        self.route.get(self.waypoint).copied()
    }

    pub fn detours(&self) -> u64 {
        self.detours
    }

    /// The current detour point, if the robot is on a detour.
    pub fn detour_point(&self) -> Option<[f64; 2]> {
        self.detour.map(|d| d.point)
    }

    /// `(waypoints reached, route length)`: the waypoints before the current one are passed; the
    /// current one counts once the robot is within `tolerance` of it.
    pub fn route_progress(&self, pose: &Pose, tolerance: f64) -> (usize, usize) {
        let here = self
            .current_goal()
            .is_some_and(|g| dist(pose, &g) <= tolerance);
        (self.waypoint + usize::from(here), self.route.len())
    }

    /// Replaces the route; with a `heading`, the robot turns to face it at the last waypoint.
    pub fn set_route(&mut self, route: Vec<[f64; 2]>, heading: Option<f64>) {
        self.route = route;
        self.final_heading = heading;
        self.at_final_goal = false;
        self.waypoint = 0;
        self.progress.clear();
        self.detour = None;
        self.stalls = 0;
    }

    /// Passes the waypoints the robot has reached (intermediate ones with a looser tolerance, so
    /// that the robot keeps its pace) and returns the current one; `None` when idle.
    pub fn advance_route(&mut self, pose: &Pose, s: &MpcSettings) -> Option<[f64; 2]> {
        while self.waypoint + 1 < self.route.len()
            && dist(pose, &self.route[self.waypoint]) <= s.goal_tolerance.max(0.1)
        {
            self.waypoint += 1;
            self.progress.clear();
            self.detour = None;
            self.stalls = 0;
        }
        let goal = self.current_goal()?;
        if self.waypoint + 1 == self.route.len() && dist(pose, &goal) <= s.goal_tolerance {
            self.at_final_goal = true;
        }
        Some(goal)
    }

    /// The heading to face now, if any: the operator's final heading once at the final goal and
    /// not detouring.
    pub fn facing(&self, target: [f64; 2]) -> Option<f64> {
        self.final_heading.filter(|_| {
            self.at_final_goal && self.detour.is_none() && self.current_goal() == Some(target)
        })
    }

    /// Records which neighbours constrained this cycle's QP.
    pub fn note_constraints(&mut self, tick: u64, active: &[u32], s: &MpcSettings) {
        let window = self.window(s) as u64;
        self.constrained_by
            .retain(|(id, at)| tick.saturating_sub(*at) <= window && !active.contains(id));
        self.constrained_by
            .extend(active.iter().map(|&id| (id, tick)));
    }

    /// This robot's stall window: `stall_window`, plus two ticks per rank (id modulo 8).
    fn window(&self, s: &MpcSettings) -> usize {
        s.stall_window + 2 * (self.id % 8) as usize
    }

    /// The point to steer for this cycle: the goal, or a detour point when stalled.
    pub fn target(
        &mut self,
        obs: &Observation,
        goal: [f64; 2],
        arena: &Arena,
        radius: f64,
        s: &MpcSettings,
    ) -> [f64; 2] {
        let (tick, pose) = (obs.tick, &obs.pose);
        if let Some(d) = self.detour {
            if tick >= d.until_tick || dist(pose, &d.point) < 0.1 {
                self.detour = None;
                self.progress.clear();
            } else {
                return d.point;
            }
        }
        let window = self.window(s);
        let d_goal = dist(pose, &goal);
        self.progress.push_back(d_goal);
        while self.progress.len() > window + 1 {
            self.progress.pop_front();
        }
        if self.progress.len() <= window {
            return goal;
        }
        let gained = self.progress.front().unwrap() - d_goal;
        if gained >= s.stall_progress || d_goal <= 2.0 * s.goal_tolerance {
            self.stalls = 0;
            return goal;
        }
        if self.constrained_by.is_empty() {
            // Slow but alone (turning towards a goal behind it, say): not a jam.
            return goal;
        }
        self.stalls += 1;
        self.progress.clear();
        let outranked = self.constrained_by.iter().any(|(id, _)| *id < self.id);
        if !outranked && self.stalls < 2 {
            return goal;
        }
        self.stalls = 0;
        let point = detour_point(pose, goal, obs.neighbours, arena, radius, s);
        self.detour = Some(Detour {
            point,
            until_tick: tick + s.detour_ticks as u64,
        });
        self.detours += 1;
        point
    }
}

/// Where to go to get out of a jam: `detour_offset` away, in the first direction (relative to the
/// goal direction: right, back-right, back, back-left, left, front-right, front-left) whose end
/// point is inside the arena and clear of every neighbour by `d_min + 0.15`; failing that, the
/// clearest one. Right first, so that jammed robots circulate the same way as the rows' turn.
fn detour_point(
    pose: &Pose,
    goal: [f64; 2],
    neighbours: &[Neighbour],
    arena: &Arena,
    radius: f64,
    s: &MpcSettings,
) -> [f64; 2] {
    let heading = (goal[1] - pose[1]).atan2(goal[0] - pose[0]);
    let lo = [arena.min[0] + radius, arena.min[1] + radius];
    let hi = [arena.max[0] - radius, arena.max[1] - radius];
    let mut best = ([pose[0], pose[1]], f64::NEG_INFINITY);
    for deg in [-90.0f64, -135.0, 180.0, 135.0, 90.0, -45.0, 45.0] {
        let a = heading + deg.to_radians();
        let p = [
            pose[0] + s.detour_offset * a.cos(),
            pose[1] + s.detour_offset * a.sin(),
        ];
        let inside = p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1];
        let clearance = neighbours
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
