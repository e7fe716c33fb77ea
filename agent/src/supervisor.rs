//! The supervisor: what the controller is trying to reach this cycle. It owns the route
//! (waypoints, the heading to face at the end), watches progress, and resolves jams.
//!
//! Jams. The collision rows keep robots apart but do not make them pass each other: in a
//! symmetric scene every robot can end up pressed against its neighbours' half-planes, each
//! cost pulling it into the others. Keeping right, roundabouts where four or more ways meet
//! (`crate::planner`) and the rows' turn (everyone leans right) resolve most of them before
//! contact; what is left is resolved by *priority*: robots are totally ordered (a lower id
//! goes first). A robot that made less than `stall_progress` towards its target over its stall
//! window while constrained gives way — it detours to its right for `detour_ticks` — if one of
//! the robots constraining it has priority over it (and is not making room for it: that one is
//! leaving the way, not holding it). The robot with the highest priority in a jam
//! never gives way on the first stall, so a jam never becomes a rotation of everyone detouring at
//! once (what identical timers did); it gives way only when it has been stalled for two windows
//! in a row (the robots in its way are not stalled themselves: parked at their goals, or idle).
//! Stall windows grow with the robot's rank, so robots of one jam do not decide in the same tick.
//! Every detour target is only a target: the plan that reaches for it still passes the safety
//! filter, so no detour can cost safety.

use crate::controller::{Neighbour, Observation};
use crate::planner;
use common::messages::Pose;
use common::model::dist;
use common::scenario::Arena;
use common::{CollisionMode, MpcSettings};
use std::collections::VecDeque;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Detour {
    point: [f64; 2],
    started: u64,
    until_tick: u64,
    /// A parked robot giving way: the robot it makes room for. Such a detour lasts until that
    /// robot's way no longer passes the goal (or `until_tick`), not until the point is reached —
    /// back at once, it stood in the same way again (measured: two robots traded places at a
    /// goal three times, 15 s, tuning seed 1000).
    giving_way_to: Option<u32>,
    /// The nearest it has come to `point`, and the tick it last came 2 cm nearer.
    closest: f64,
    closer_at: u64,
}

/// What a robot steers for in a cycle, and why (`fleet reference --steering` writes it per tick:
/// where the time of a run went).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Steering {
    /// No route, or nothing planned yet (standing, or going back to its station after making
    /// room: [`Supervisor::station_to_hold`]).
    Idle,
    /// Straight for the current waypoint.
    Waypoint,
    /// For a point that is not the waypoint: the way round standing robots, or keeping right.
    Around,
    /// Round a roundabout where four or more ways meet (`crate::planner::round_the_meeting_point`).
    Roundabout,
    /// A detour out of a jam.
    OutOfJam,
    /// Parked at its goal, making room for robot `to`.
    GivingWay { to: u32 },
    /// Waiting short of its goal, off the way of robot `to`, until it has passed.
    HoldingShort { to: u32 },
}

impl Steering {
    /// The name in `--steering` files.
    pub fn as_str(self) -> &'static str {
        match self {
            Steering::Idle => "idle",
            Steering::Waypoint => "waypoint",
            Steering::Around => "around",
            Steering::Roundabout => "roundabout",
            Steering::OutOfJam => "out_of_jam",
            Steering::GivingWay { .. } => "giving_way",
            Steering::HoldingShort { .. } => "holding_short",
        }
    }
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
    /// Distance to the current waypoint, and position, over the last stall window.
    progress: VecDeque<(f64, [f64; 2])>,
    detour: Option<Detour>,
    /// Ids of the neighbours the robot's plans were pressed against (within a few cm of `d_min`)
    /// during the last stall window, with the tick they last were.
    constrained_by: Vec<(u32, u64)>,
    /// Consecutive stall windows without progress.
    stalls: u32,
    /// A robot on its way somewhere, and not getting past on its own, that this robot's plans
    /// have been pressed against since the given tick, without a break.
    pressed_by_traveller: Option<(u32, u64)>,
    /// Every robot on its way (arriving or not, getting past or not) that this robot's plans
    /// have been pressed against without a break, each with the tick it began: the net under
    /// `getting_past` and `arriving_since`. Per robot, so that a stream of robots driving past
    /// does not restart the count of one that stays.
    pressed_by_any_traveller: Vec<(u32, u64)>,
    /// Travellers pressing against this robot that are getting past it on their own this cycle
    /// ([`Supervisor::note_getting_past`]).
    getting_past: Vec<u32>,
    /// Robots on their way whose plans end at their waypoints, pressed against since the given
    /// tick without a break ([`Supervisor::note_pressure`]).
    arriving_since: Vec<(u32, u64)>,
    detours: u64,
    /// The waypoint around standing robots the planner chose, held until reached.
    waypoint_around: Option<[f64; 2]>,
    /// The roundabout the robot is on, held until its way clears the disc (`steering` reports
    /// it while the robot is not detouring).
    roundabout: Option<planner::Roundabout>,
    /// The robot this one waits short of its goal for, this cycle ([`hold_short_of_goal`]).
    holding_short_for: Option<u32>,
    /// Without a route: the place the robot holds, as a parked robot holds its goal
    /// ([`Supervisor::station_to_hold`]). Set where it comes to rest; cleared by a new route.
    station: Option<[f64; 2]>,
    /// Travellers pressing against this robot whose way (from where each stands to the point it
    /// steers for) runs through it, this cycle ([`Supervisor::note_ways_through`]).
    ways_through: Vec<u32>,
    /// Giving way with no way out, this cycle ([`Supervisor::boxed_in`]).
    boxed_in: bool,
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
            pressed_by_traveller: None,
            pressed_by_any_traveller: Vec::new(),
            getting_past: Vec::new(),
            arriving_since: Vec::new(),
            detours: 0,
            waypoint_around: None,
            roundabout: None,
            holding_short_for: None,
            station: None,
            ways_through: Vec::new(),
            boxed_in: false,
        }
    }

    pub fn current_goal(&self) -> Option<[f64; 2]> {
        self.route.get(self.waypoint).copied()
    }

    /// Whether the current waypoint is the last of the route.
    pub fn on_final_waypoint(&self) -> bool {
        self.waypoint + 1 == self.route.len()
    }

    pub fn detours(&self) -> u64 {
        self.detours
    }

    /// Why the robot steers for `target` this cycle (`None`: it has no target).
    pub fn steering(&self, target: Option<[f64; 2]>) -> Steering {
        match (self.detour, target) {
            (_, None) => Steering::Idle,
            (
                Some(Detour {
                    giving_way_to: Some(to),
                    ..
                }),
                _,
            ) => Steering::GivingWay { to },
            (Some(_), _) => Steering::OutOfJam,
            (None, Some(_)) if self.route.is_empty() => Steering::Idle,
            (None, Some(t)) if Some(t) == self.current_goal() => Steering::Waypoint,
            (None, Some(_)) => match (self.holding_short_for, &self.roundabout) {
                (Some(to), _) => Steering::HoldingShort { to },
                (None, Some(_)) => Steering::Roundabout,
                (None, None) => Steering::Around,
            },
        }
    }

    /// The current detour point, if the robot is on a detour.
    pub fn detour_point(&self) -> Option<[f64; 2]> {
        self.detour.map(|d| d.point)
    }

    /// Whether the robot is giving way with no way out: the straight way to the point it makes
    /// room at passes within `d_min` of a parked robot ([`no_way_out`]), and it has come no
    /// nearer that point (by 2 cm) for half of `detour_ticks`. Its plan then says it is on its way
    /// and not that it gives way, so the parked robots in its way count it as a traveller, and
    /// make room for it in turn (`crate::controller`: a robot giving way is no traveller, so that
    /// parked robots are not sent off their goals in chains, each for the one before). Without
    /// it, a robot shut in the middle of a packed grid stayed there for good: the robots round it
    /// tried to make room and could not, boxed in by the outer ring, which made room for nobody
    /// that was itself making room (`a_robot_shut_in_a_packed_grid_gets_out`). It moves targets
    /// only; safety never depends on it.
    pub fn boxed_in(&self) -> bool {
        self.boxed_in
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
        self.waypoint_around = None;
        self.roundabout = None;
        self.station = None;
    }

    /// Responsive wait (setting `idle_makes_room`): a robot without a route holds its
    /// *station*, the place where it came to rest (`at_rest`: the plan it runs out ends where it
    /// stands; the station is its look-ahead point there, the point the cost puts on a goal), as
    /// a robot parked at its goal holds its goal: pressed by a robot on its way for long enough
    /// (`pressed_long_enough`), it makes room off that robot's way ([`off_the_way`]) and comes
    /// back. Returns the station while there is something to do about it — pressed that long,
    /// making room, or off the station — and `None` otherwise: then the robot stands with zero
    /// inputs, as an idle robot always did, so an idle robot nobody presses costs no QP and
    /// stands exactly still.
    /// Without it, an idle robot was a wall: one standing in a gangway stopped every robot that
    /// had to pass it, for good (`an_idle_robot_in_a_gangway_makes_room_and_comes_back`).
    pub fn station_to_hold(
        &mut self,
        pose: &Pose,
        at_rest: bool,
        tick: u64,
        s: &MpcSettings,
    ) -> Option<[f64; 2]> {
        // Not in the paper's mode: its plans are sent unfiltered (it is kept to show that its
        // constraint fails), and an idle robot must not start driving on one.
        if !s.idle_makes_room || !self.route.is_empty() || s.collision == CollisionMode::Paper {
            return None;
        }
        if self.station.is_none() && at_rest {
            self.station = Some(crate::formulation::lookahead_point(pose, s.lookahead));
        }
        let station = self.station?;
        let pressed = self.pressed_long_enough(tick, s).is_some();
        let busy = pressed || self.detour.is_some() || dist(pose, &station) > s.goal_tolerance;
        if !busy {
            // Home: the next trip starts with no stall counted from this one.
            self.progress.clear();
            self.stalls = 0;
            self.roundabout = None;
        }
        busy.then_some(station)
    }

    /// Records which of the travellers pressing against this robot have ways that run through
    /// it (the line from each to the point it steers for passes within `d_min`).
    pub fn note_ways_through(&mut self, ids: Vec<u32>) {
        self.ways_through = ids;
    }

    /// Records which of the travellers pressing against this robot are getting past it on their
    /// own (their plans carry them far enough, `crate::controller`): the robot does not make
    /// room for those, unless they press for two whole windows ([`Supervisor::pressed_long_enough`]).
    pub fn note_getting_past(&mut self, ids: Vec<u32>) {
        self.getting_past = ids;
    }

    /// The traveller this robot has been pressed by for long enough to make room for it, if
    /// any: one not getting past on its own, for half a stall window, or for
    /// `give_way_through_ticks` if its way runs through this robot (it has nowhere else to go);
    /// or any robot on its way, arriving or not, for two whole windows (the one pressing
    /// longest). That last is the net under `getting_past` and `arriving_since`, which believe
    /// plans: a robot whose plans say it drives on, or arrives, but which stays (one the
    /// simulator holds, say) is made room for as one that is stuck.
    fn pressed_long_enough(&self, tick: u64, s: &MpcSettings) -> Option<u32> {
        let stuck = self.pressed_by_traveller.and_then(|(id, since)| {
            let wait = if self.ways_through.contains(&id) {
                s.give_way_through_ticks.min(self.window(s) / 2)
            } else {
                self.window(s) / 2
            };
            (tick >= since + wait as u64).then_some(id)
        });
        stuck.or_else(|| {
            let (id, since) = *self
                .pressed_by_any_traveller
                .iter()
                .min_by_key(|(id, since)| (*since, *id))?;
            (tick >= since + 2 * self.window(s) as u64).then_some(id)
        })
    }

    /// Whether the robot has no route and holds a station ([`Supervisor::station_to_hold`]).
    fn holds_station(&self) -> bool {
        self.route.is_empty() && self.station.is_some()
    }

    /// Passes the waypoints the robot has reached (intermediate ones with a looser tolerance, so
    /// that the robot keeps its pace) and returns the current one; `None` when idle.
    pub fn advance_route(&mut self, pose: &Pose, s: &MpcSettings) -> Option<[f64; 2]> {
        while self.waypoint + 1 < self.route.len()
            && dist(pose, &self.route[self.waypoint]) <= s.waypoint_pass_radius()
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

    /// Whether the robot has somewhere to go that it has not reached.
    pub fn en_route(&self, pose: &Pose, tolerance: f64) -> bool {
        match self.current_goal() {
            Some(g) => !(self.on_final_waypoint() && dist(pose, &g) <= tolerance),
            None => false,
        }
    }

    /// Records which neighbours this cycle's plan is pressed against, which of those are on
    /// their way somewhere (`travellers`), and which are on their way with plans that end at
    /// their waypoints (`arriving`).
    ///
    /// An arriving robot is believed for one horizon: its plan was checked against ours, so if
    /// it comes true the robot arrives beside us, and a parked robot that made room for it at
    /// once left its goal for nothing (robots arriving at goals 0.3 m apart, legal down to
    /// `d_min`, pressed each other and both stepped aside, for seconds). If it is still arriving
    /// and pressing after a horizon, its plan has not come true — two parked robots can hold a
    /// goal between them where the rows stop the traveller 7 cm off it for good, a plan that
    /// ends within twice the tolerance and never arrives — and it counts as a traveller from
    /// then on (`a_goal_held_between_two_parked_robots_is_reached`).
    pub fn note_pressure(
        &mut self,
        tick: u64,
        pressing: &[u32],
        travellers: &[u32],
        arriving: &[u32],
        s: &MpcSettings,
    ) {
        count_on(&mut self.arriving_since, arriving, tick);
        let overdue = self
            .arriving_since
            .iter()
            .filter(|(_, since)| tick >= since + s.horizon as u64)
            .map(|(id, _)| *id);
        let travellers: Vec<u32> = travellers.iter().copied().chain(overdue).collect();
        let stuck: Vec<u32> = travellers
            .iter()
            .copied()
            .filter(|id| !self.getting_past.contains(id))
            .collect();
        let on_their_way: Vec<u32> = travellers.iter().chain(arriving).copied().collect();
        count_on(&mut self.pressed_by_any_traveller, &on_their_way, tick);
        self.pressed_by_traveller = match (self.pressed_by_traveller, stuck.first()) {
            (Some((id, since)), _) if stuck.contains(&id) => Some((id, since)),
            (_, Some(&id)) => Some((id, tick)),
            (_, None) => None,
        };
        self.note_constraints(tick, pressing, s);
    }

    fn note_constraints(&mut self, tick: u64, active: &[u32], s: &MpcSettings) {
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
        self.boxed_in = false;
        if let Some(d) = self.detour.as_mut() {
            let to = dist(pose, &d.point);
            if to < d.closest - 0.02 {
                (d.closest, d.closer_at) = (to, tick);
            }
        }
        if let Some(d) = self.detour {
            let over = match d.giving_way_to {
                None => dist(pose, &d.point) < 0.1,
                Some(id) => {
                    let settled = dist(pose, &d.point) < 0.1
                        || tick >= d.started + (s.detour_ticks / 2) as u64;
                    settled && way_is_clear_of(goal, id, obs.neighbours, s)
                }
            };
            if tick >= d.until_tick || over {
                self.detour = None;
                self.progress.clear();
            } else {
                // Boxed in only once it has come no nearer its point for as long as a trip out
                // takes at least: said at once, it sent the parked robots round it off their
                // goals for robots that would have got out (tuning grids, 16 robots: +5.6 %).
                self.boxed_in = d.giving_way_to.is_some()
                    && tick >= d.closer_at + (s.detour_ticks / 2) as u64
                    && no_way_out(pose, d.point, d.giving_way_to, obs.neighbours, s);
                return d.point;
            }
        }
        let window = self.window(s);
        let d_goal = dist(pose, &goal);
        if let Some((point, id)) = self.give_way_point(obs, d_goal, arena, radius, s) {
            self.pressed_by_traveller = None;
            self.pressed_by_any_traveller.clear();
            return self.start_detour(point, tick, s, Some(id));
        }
        let around = self.way_around_standing(pose, goal, obs, arena, radius, s);
        // Holding short is for the final goal, on a clear way to it (else the robot steers round
        // standing robots, and the way it waits on is not its way).
        let hold = (self.on_final_waypoint() && around == goal)
            .then(|| hold_short_of_goal(pose, goal, obs.neighbours, s))
            .flatten();
        self.holding_short_for = hold.map(|(_, id)| id);
        let around = hold.map_or(around, |(point, _)| point);
        let steer = if s.roundabout {
            planner::round_the_meeting_point(
                pose,
                around,
                obs.neighbours,
                s.d_min,
                s.pass_range,
                s.v_max,
                &mut self.roundabout,
            )
        } else {
            around
        };
        let steer = planner::pass_on_the_right(pose, steer, obs.neighbours, s.d_min, s.pass_range);
        if !self.gives_way_in_a_jam(pose, d_goal, window, obs.neighbours, s) {
            return steer;
        }
        if self.holds_station() {
            // On its way back to its station and stuck (a robot has parked on the place, say):
            // the place where it stands becomes its station, rather than a detour round a place
            // it cannot have, and back, for as long as the other stays.
            let here = crate::formulation::lookahead_point(pose, s.lookahead);
            self.station = Some(here);
            return here;
        }
        // Out of the way of the robot that goes first: sideways to the line towards it (in a
        // head-on jam, backing off along that line only leads it on, measured: a pair of
        // robots swapped back and forth 0.5 m for 100 s). Alone in the jam's lead, sideways to the
        // goal direction.
        let first = self
            .constrained_by
            .iter()
            .filter(|(id, _)| *id < self.id)
            .min_by_key(|(id, _)| *id)
            .and_then(|(id, _)| obs.neighbours.iter().find(|n| n.id == *id))
            .map(|n| [n.poses[0][0], n.poses[0][1]]);
        let point = detour_point(
            pose,
            first.unwrap_or(goal),
            obs.neighbours,
            arena,
            radius,
            s,
        );
        self.start_detour(point, tick, s, None)
    }

    /// The way to the goal around robots that stand still: the goal itself when the way is
    /// clear, else the waypoint the planner chose last, while it is not reached and still in
    /// clear sight, else a new plan. Holding on to a waypoint is what makes the robot go one way
    /// round: replanned every cycle, the A* answer flipped between the two ways around a group
    /// of parked robots as the robot moved, and it went back and forth for 100 s (34 m driven,
    /// measured, fresh seed 5004).
    fn way_around_standing(
        &mut self,
        pose: &Pose,
        goal: [f64; 2],
        obs: &Observation,
        arena: &Arena,
        radius: f64,
        s: &MpcSettings,
    ) -> [f64; 2] {
        let mut standing = planner::standing(obs.neighbours);
        if self.holds_station() {
            // Going back to its station the robot is not on its way anywhere, so nobody makes
            // room for it: a way through a parked robot is no way.
            standing = planner::Standing {
                fixed: standing.all(),
                parked: Vec::new(),
            };
        }
        let all = standing.all();
        if let Some(w) = self.waypoint_around {
            // A waypoint beyond a parked robot stays worth driving to: that robot gives way.
            let reached = dist(pose, &w) < 0.1;
            if !reached
                && planner::still_clear(pose, w, &standing.fixed, s.d_min)
                && !planner::still_clear(pose, goal, &all, s.d_min)
            {
                return w;
            }
        }
        let steer = planner::target(pose, goal, &standing, arena, radius, s.d_min).unwrap_or(goal);
        self.waypoint_around = (steer != goal).then_some(steer);
        steer
    }

    /// Starts a detour to `point`: out of a jam for `detour_ticks`, or, giving way to a robot,
    /// for at most twice that (it ends when that robot's way is clear).
    fn start_detour(
        &mut self,
        point: [f64; 2],
        tick: u64,
        s: &MpcSettings,
        giving_way_to: Option<u32>,
    ) -> [f64; 2] {
        let ticks = s.detour_ticks as u64 * if giving_way_to.is_some() { 2 } else { 1 };
        self.waypoint_around = None;
        self.detour = Some(Detour {
            point,
            started: tick,
            until_tick: tick + ticks,
            giving_way_to,
            closest: f64::INFINITY,
            closer_at: tick,
        });
        self.detours += 1;
        point
    }

    /// Parked at its goal (or idle at its station) in the way of a robot that is going somewhere,
    /// pressed long enough (`pressed_long_enough`): the point to give way to ([`off_the_way`] of
    /// that robot), and the robot's id (a parked robot is the one member of a jam that has
    /// nothing to lose by moving).
    fn give_way_point(
        &self,
        obs: &Observation,
        d_goal: f64,
        arena: &Arena,
        radius: f64,
        s: &MpcSettings,
    ) -> Option<([f64; 2], u32)> {
        let parked =
            (self.on_final_waypoint() || self.holds_station()) && d_goal <= 2.0 * s.goal_tolerance;
        if !parked {
            return None;
        }
        let id = self.pressed_long_enough(obs.tick, s)?;
        let traveller = obs.neighbours.iter().find(|n| n.id == id)?;
        Some((
            off_the_way(&obs.pose, traveller, obs.neighbours, arena, radius, s),
            id,
        ))
    }

    /// Records this cycle's progress and decides whether the robot gives way now: stalled over
    /// its window while constrained, and outranked by a robot constraining it (or stalled for a
    /// second window in a row, when nobody outranks it).
    fn gives_way_in_a_jam(
        &mut self,
        pose: &Pose,
        d_goal: f64,
        window: usize,
        neighbours: &[Neighbour],
        s: &MpcSettings,
    ) -> bool {
        self.progress.push_back((d_goal, [pose[0], pose[1]]));
        while self.progress.len() > window + 1 {
            self.progress.pop_front();
        }
        if self.progress.len() <= window {
            return false;
        }
        let (d_then, p_then) = *self.progress.front().unwrap();
        // Progress is getting closer, or going somewhere (the way around a parked robot may lead
        // away from the goal for a while).
        let moving = dist(&p_then, pose) >= 2.0 * s.stall_progress;
        if d_then - d_goal >= s.stall_progress || moving || d_goal <= 2.0 * s.goal_tolerance {
            self.stalls = 0;
            return false;
        }
        self.stalls += 1;
        self.progress.clear();
        if self.constrained_by.is_empty() {
            // Slow but not pressed against anyone (turning towards a goal behind it, say): not a
            // jam, unless it lasts — a robot that stood 2.3 m off its goal for 100 s between
            // parked neighbours 8 cm beyond d_min, its target flipping between two ways around
            // them, was never pressed and so never gave way (measured, fresh seed 5005).
            if self.stalls < UNPRESSED_STALLS {
                return false;
            }
            self.stalls = 0;
            return true;
        }
        // Not by a robot that is making room for us: it is leaving our way, not in it. Deferring
        // to it, a robot shut in a packed grid took detours out of the jam, away from its goal,
        // for the robots round it making room for it, until the run's end
        // (`scenarios/shut-in/shut_in36-k1-s50106`).
        let making_room_for_us = |id: u32| {
            neighbours
                .iter()
                .any(|n| n.id == id && n.making_room_for == Some(self.id))
        };
        let outranked = self
            .constrained_by
            .iter()
            .any(|(id, _)| *id < self.id && !making_room_for_us(*id));
        if !outranked && self.stalls < 2 {
            return false;
        }
        self.stalls = 0;
        true
    }
}

/// Keeps, for each of `ids`, the tick since which it has been in the list without a break:
/// those no longer in it are dropped, new ones start now.
fn count_on(since: &mut Vec<(u32, u64)>, ids: &[u32], tick: u64) {
    since.retain(|(id, _)| ids.contains(id));
    for &id in ids {
        if !since.iter().any(|(a, _)| *a == id) {
            since.push((id, tick));
        }
    }
}

/// Where to go to get out of a jam: `detour_offset` away, in the first direction of [`DETOUR`]
/// (relative to the direction towards `towards`) whose end point is inside the arena and clear of
/// every neighbour by `d_min + 0.15`; failing that, the clearest one. Right first, so that jammed
/// robots circulate the same way as the rows' turn.
fn detour_point(
    pose: &Pose,
    towards: [f64; 2],
    neighbours: &[Neighbour],
    arena: &Arena,
    radius: f64,
    s: &MpcSettings,
) -> [f64; 2] {
    let heading = (towards[1] - pose[1]).atan2(towards[0] - pose[0]);
    clear_point(pose, heading, &DETOUR, neighbours, &[], arena, radius, s)
}

/// Whether the straight way from `pose` to `point` passes within `d_min` of a parked neighbour
/// (not `traveller`, the robot we make room for): a robot giving way there cannot get out unless
/// that neighbour moves ([`Supervisor::boxed_in`]).
fn no_way_out(
    pose: &Pose,
    point: [f64; 2],
    traveller: Option<u32>,
    neighbours: &[Neighbour],
    s: &MpcSettings,
) -> bool {
    let from = [pose[0], pose[1]];
    neighbours
        .iter()
        .filter(|n| n.parked && Some(n.id) != traveller)
        .filter_map(|n| n.poses.first())
        .any(|q| planner::segment_distance(from, point, [q[0], q[1]]) < s.d_min)
}

/// How far beyond `d_min` a parked robot that gives way keeps from the traveller's way.
const GIVE_WAY_CLEARANCE: f64 = 0.1;

/// Whether the robot `id` (one we gave way to) no longer needs our goal's place: gone from the
/// neighbourhood, arrived, or its way (the lines from it to the point it steers for and to its
/// goal, and its plan) keeps clear of `goal`.
fn way_is_clear_of(goal: [f64; 2], id: u32, neighbours: &[Neighbour], s: &MpcSettings) -> bool {
    let Some(n) = neighbours.iter().find(|n| n.id == id) else {
        return true;
    };
    let Some(to) = n.heading_for else {
        return true;
    };
    let room = s.d_min + GIVE_WAY_CLEARANCE;
    let from = [n.poses[0][0], n.poses[0][1]];
    planner::segment_distance(from, to, goal) >= room
        && n.goal
            .is_none_or(|g| planner::segment_distance(from, g, goal) >= room)
        && n.poses.iter().all(|q| dist(q, &goal) >= room)
}

/// Where a parked robot gives way to `traveller`: sideways off the traveller's way (the lines
/// from it to the point it steers for, `heading_for`, and to its goal; to the first alone where
/// no candidate clears both), on the side the robot is already on, as little as clears it by
/// [`GIVE_WAY_CLEARANCE`] — not straight away from it, which, when the robot stands ahead of the
/// traveller, is along its way and often onto its goal (measured: the robot that gave way parked
/// on the traveller's goal and the two traded places for 15 s, tuning seed 1000). Candidates
/// 0.3–0.6 m away, turned up to 60° backwards or forwards from square to the way, inside the
/// arena, clear of every neighbour and at least `d_min` from the traveller's goal; none such: away
/// from the traveller, as before, keeping off the traveller's goal as off a neighbour
/// ([`clear_point`]: the clearest turn it finds).
fn off_the_way(
    pose: &Pose,
    traveller: &Neighbour,
    neighbours: &[Neighbour],
    arena: &Arena,
    radius: f64,
    s: &MpcSettings,
) -> [f64; 2] {
    let from = [traveller.poses[0][0], traveller.poses[0][1]];
    let away = (pose[1] - from[1]).atan2(pose[0] - from[0]);
    let to = traveller.heading_for.unwrap_or(from);
    let len = dist(&from, &to);
    if len > 1e-6 {
        let e = [(to[0] - from[0]) / len, (to[1] - from[1]) / len];
        let rel = [pose[0] - from[0], pose[1] - from[1]];
        // Left of the way (or on it: the traveller keeps right, so it passes us on our left).
        let left = e[0] * rel[1] - e[1] * rel[0] >= 0.0;
        // The normal to the way on our side: e turned a quarter left, or right.
        let square = if left {
            e[0].atan2(-e[1])
        } else {
            (-e[0]).atan2(e[1])
        };
        // Angles from square to the way: positive turns backwards (against the traveller's way).
        let back = if left { 1.0 } else { -1.0 };
        let lo = [arena.min[0] + radius, arena.min[1] + radius];
        let hi = [arena.max[0] - radius, arena.max[1] - radius];
        let room = s.d_min + GIVE_WAY_CLEARANCE;
        // Off the line to its goal as well, where its plan says which: the point it steers for
        // may be a waypoint round standing robots or a detour, and a point off that line only
        // was, measured, on the line to its goal 0.15 m from it (probe seed 23004, 16 robots,
        // goals 0.4 m apart): the traveller then pressed against us there, standing on our goal,
        // and the two waited for each other 6 s, twice. So: the nearest point off both lines, else
        // (none such, or a plan that does not say its goal) the nearest off the first, as before.
        let mut off_both: Option<([f64; 2], f64)> = None;
        let mut off_first: Option<([f64; 2], f64)> = None;
        for (rank, deg) in [0.0, 30.0, -30.0, 60.0, -60.0].iter().enumerate() {
            let a = square + back * f64::to_radians(*deg);
            for offset in [0.3, 0.45, 0.6] {
                let p = [pose[0] + offset * a.cos(), pose[1] + offset * a.sin()];
                let inside = p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1];
                let clear_of_others = neighbours
                    .iter()
                    .filter(|n| n.id != traveller.id)
                    .all(|n| dist(&p, &n.poses[0]) >= room);
                let off_first_line =
                    planner::segment_distance(from, to, p) >= room && dist(&p, &from) >= room;
                // Never where the traveller could not arrive with us there, within `d_min` of its
                // goal (measured: random16-a0.8-s27013, robot 7 by the arena's edge made room
                // for robot 12, whose way ran along the edge, to a point 0.19 m from 12's goal,
                // twice: 12 arrived 10 s late). Not `room`: where goals are packed 0.35 m apart
                // that left no point but straight away, and longer trips (row_to_corner9
                // 26.9 → 43.0 s).
                let off_its_goal = traveller.goal.is_none_or(|g| dist(&p, &g) >= s.d_min);
                if !(inside && clear_of_others && off_first_line && off_its_goal) {
                    continue;
                }
                let cost = offset + 0.15 * rank as f64;
                let off_goal_line = traveller
                    .goal
                    .is_none_or(|g| planner::segment_distance(from, g, p) >= room);
                for (best, ok) in [(&mut off_both, off_goal_line), (&mut off_first, true)] {
                    if ok && best.is_none_or(|b| cost < b.1) {
                        *best = Some((p, cost));
                    }
                }
            }
        }
        if let Some((p, _)) = off_both.or(off_first) {
            return p;
        }
    }
    // Never onto the place the traveller is going: straight away from it, when we stand between
    // it and its goal, is onto that goal (measured: grid25-s40055, robot 9 made room for 24 on
    // 24's goal eight times, and the two traded places until the run's end).
    let goal: Vec<[f64; 2]> = traveller.goal.into_iter().collect();
    clear_point(pose, away, &GIVE_WAY, neighbours, &goal, arena, radius, s)
}

/// Goal planning that lets the robot with further to go through (setting `hold_short_s`): if the
/// way of a moving robot `n` (the straight line from its predicted pose to the waypoint its plan
/// names) passes within `d_min` +
/// [`GIVE_WAY_CLEARANCE`] of our goal, `n` has further to go than we have, gets there within
/// `hold_short_s` at `v_max`, and we would be there before it has passed, we steer for the point
/// of our way to the goal nearest the goal that keeps that room from every such way, and wait
/// there until the way is clear. Returns that point and the robot we wait for (the one due
/// soonest). `None`: nobody to wait for, or we already stand within that room of such a way (then
/// the rows and the jam rules sort it out, as before).
///
/// Why: a robot that reaches its goal first and parks on a longer way is pressed there, gives
/// way and comes back, a median 3.5 s each time; in a crowd most of the makespan was such trips
/// (docs/benchmarks.md, "Where the makespan goes in crowded arenas"). Waiting for the robot with
/// further to go is the priority rule of the linear-safe-corridor planners. It cannot deadlock
/// robots on each other: "further to go" is a strict order (ties wait for nobody), so the robot
/// with the furthest to go waits for nobody, and the one waited for must be moving (a standing
/// robot is waited for by nobody). As each robot sees it, with predictions trusted to 5 cm, two
/// robots within that of each other can both wait, until one stands at its hold point, which
/// releases the other. No bound on how long a wait lasts (docs/design.md, "Goal planning"). It
/// moves a target only; safety never depends on it.
fn hold_short_of_goal(
    pose: &Pose,
    goal: [f64; 2],
    neighbours: &[Neighbour],
    s: &MpcSettings,
) -> Option<([f64; 2], u32)> {
    if s.hold_short_s <= 0.0 {
        return None;
    }
    let p = [pose[0], pose[1]];
    let d_goal = dist(&p, &goal);
    let room = s.d_min + GIVE_WAY_CLEARANCE;
    // (its way's ends, its id, how soon it passes our goal)
    let ways: Vec<([f64; 2], [f64; 2], u32, f64)> = neighbours
        .iter()
        .filter(|n| n.en_route() && !planner::is_standing(n))
        .filter_map(|n| {
            let q = [n.poses.first()?[0], n.poses.first()?[1]];
            let g = n.goal?;
            let len = dist(&q, &g);
            let finite = q.iter().chain(&g).all(|v| v.is_finite());
            if !finite || len <= d_goal || dist(&g, &goal) < room {
                return None;
            }
            if planner::segment_distance(q, g, goal) >= room {
                return None;
            }
            let along = ((goal[0] - q[0]) * (g[0] - q[0]) + (goal[1] - q[1]) * (g[1] - q[1])) / len;
            let arrives = along.max(0.0) / s.v_max;
            let passed = (along + room) / s.v_max;
            (arrives <= s.hold_short_s && d_goal / s.v_max < passed)
                .then_some((q, g, n.id, arrives))
        })
        .collect();
    let first = ways.iter().min_by(|a, b| a.3.total_cmp(&b.3))?;
    let clear = |x: [f64; 2]| {
        ways.iter()
            .all(|(q, g, ..)| planner::segment_distance(*q, *g, x) >= room)
    };
    (0..HOLD_STEPS).rev().find_map(|k| {
        let f = k as f64 / HOLD_STEPS as f64;
        let x = [p[0] + f * (goal[0] - p[0]), p[1] + f * (goal[1] - p[1])];
        clear(x).then_some((x, first.2))
    })
}

/// The points of the way to the goal [`hold_short_of_goal`] tries, nearest the goal first.
const HOLD_STEPS: usize = 20;

/// Stall windows in a row after which a robot that nobody presses against detours anyway.
const UNPRESSED_STALLS: u32 = 3;

/// Directions (degrees from the direction it is blocked in) a stalled robot tries: right first,
/// then left, then sideways and back, straight back last.
const DETOUR: [f64; 7] = [-90.0, 90.0, -60.0, 60.0, -120.0, 120.0, 180.0];
/// Directions (degrees from straight away from the robot in the way) a parked robot tries.
const GIVE_WAY: [f64; 7] = [0.0, -45.0, 45.0, -90.0, 90.0, -135.0, 135.0];

/// The first point `detour_offset` away from `pose`, in direction `heading + deg` for `deg` in
/// `directions`, that is inside the arena and clear of every neighbour and of every point of
/// `keep_off` by `d_min + 0.15`; failing that, the clearest one inside the arena.
#[allow(clippy::too_many_arguments)]
fn clear_point(
    pose: &Pose,
    heading: f64,
    directions: &[f64],
    neighbours: &[Neighbour],
    keep_off: &[[f64; 2]],
    arena: &Arena,
    radius: f64,
    s: &MpcSettings,
) -> [f64; 2] {
    let lo = [arena.min[0] + radius, arena.min[1] + radius];
    let hi = [arena.max[0] - radius, arena.max[1] - radius];
    let mut best = ([pose[0], pose[1]], f64::NEG_INFINITY);
    for deg in directions {
        let a = heading + deg.to_radians();
        let p = [
            pose[0] + s.detour_offset * a.cos(),
            pose[1] + s.detour_offset * a.sin(),
        ];
        let inside = p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1];
        let clearance = neighbours
            .iter()
            .filter_map(|n| n.poses.first().map(|q| [q[0], q[1]]))
            .chain(keep_off.iter().copied())
            .map(|q| dist(&p, &q))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 × 4 m arena round the origin.
    fn arena_4m() -> Arena {
        Arena {
            min: [-2.0, -2.0],
            max: [2.0, 2.0],
        }
    }

    fn standing(id: u32, at: [f64; 2]) -> Neighbour {
        Neighbour {
            id,
            poses: vec![[at[0], at[1], 0.0]; 21],
            ..Default::default()
        }
    }

    /// A robot driving from `from` straight for `goal` at full speed (its prediction).
    fn travelling(id: u32, from: [f64; 2], goal: [f64; 2]) -> Neighbour {
        let len = dist(&from, &goal);
        let e = [(goal[0] - from[0]) / len, (goal[1] - from[1]) / len];
        let poses = (0..21)
            .map(|k| {
                let d = (0.022 * k as f64).min(len);
                [from[0] + e[0] * d, from[1] + e[1] * d, e[1].atan2(e[0])]
            })
            .collect();
        Neighbour {
            id,
            poses,
            heading_for: Some(goal),
            goal: Some(goal),
            ..Default::default()
        }
    }

    /// Our goal (0, 0) lies on the way of robot 5, driving along the x axis from -0.4 to 2: it
    /// has further to go, passes our goal in 1.8 s, and we, 0.6 m off, would be there first. We
    /// wait on our way to the goal, as near it as keeps `d_min` + 10 cm from robot 5's way, and
    /// say for whom. Not when it has less to go than we have, is further off than `hold_short_s`,
    /// stands still, has passed, or when the rule is off; and never once we stand in its way.
    #[test]
    fn a_robot_waits_short_of_its_goal_for_one_with_further_to_go() {
        use std::f64::consts::FRAC_PI_2;
        let s = MpcSettings::default();
        let goal = [0.0, 0.0];
        let pose = [0.0, 0.6, -FRAC_PI_2];
        let room = s.d_min + GIVE_WAY_CLEARANCE;
        let five = travelling(5, [-0.4, 0.0], [2.0, 0.0]);
        let (point, id) = hold_short_of_goal(&pose, goal, std::slice::from_ref(&five), &s).unwrap();
        assert_eq!(id, 5);
        assert!(
            point[0].abs() < 1e-9 && point[1] >= room - 1e-9,
            "{point:?}"
        );
        assert!(
            point[1] < room + 0.6 / HOLD_STEPS as f64 + 1e-9,
            "{point:?}"
        );
        // Robot 5 with less to go than we have (0.58 m), 0.8 m out (3.6 s), past our goal or
        // standing: nobody to wait for.
        let short = travelling(5, [-0.2, 0.0], [0.38, 0.0]);
        let far = travelling(5, [-0.8, 0.0], [2.0, 0.0]);
        let passed = travelling(5, [0.5, 0.0], [2.0, 0.0]);
        let still = Neighbour {
            poses: vec![[-0.4, 0.0, 0.0]; 21],
            ..five.clone()
        };
        for n in [short, far, passed, still] {
            assert_eq!(
                hold_short_of_goal(&pose, goal, std::slice::from_ref(&n), &s),
                None,
                "{n:?}"
            );
        }
        let off = MpcSettings {
            hold_short_s: 0.0,
            ..s.clone()
        };
        assert_eq!(
            hold_short_of_goal(&pose, goal, std::slice::from_ref(&five), &off),
            None
        );
        // Already within the room of its way: the rows sort it out.
        let near = [0.0, 0.2, -FRAC_PI_2];
        assert_eq!(
            hold_short_of_goal(&near, goal, std::slice::from_ref(&five), &s),
            None
        );
        // Two robots would wait for each other only if each had further to go than the other.
        let us_as_neighbour = travelling(9, [0.0, 0.6], goal);
        let five_pose = [-0.4, 0.0, 0.0];
        assert_eq!(
            hold_short_of_goal(&five_pose, [2.0, 0.0], &[us_as_neighbour], &s),
            None
        );
    }

    /// Robot 21, stalled against robot 20 standing in its way, defers to it (lower id: it goes
    /// first) and detours out of the jam after one stall window; not when robot 20's plan says
    /// it is making room for robot 21 (it is leaving the way): then only after a second window,
    /// as a robot that nobody outranks.
    #[test]
    fn a_robot_does_not_defer_in_a_jam_to_a_robot_making_room_for_it() {
        let s = MpcSettings::default();
        let arena = arena_4m();
        let pose = [0.0, 0.0, 0.0];
        let window = Supervisor::new(21, vec![]).window(&s) as u64;
        for (making_room, detour_at) in [(None, window), (Some(21), 2 * window + 1)] {
            let twenty = Neighbour {
                making_room_for: making_room,
                ..standing(20, [0.27, 0.0])
            };
            let neighbours = [twenty];
            let mut sup = Supervisor::new(21, vec![[1.5, 0.0]]);
            let mut detoured = None;
            for tick in 0..3 * window {
                sup.note_pressure(tick, &[20], &[], &[], &s);
                let obs = Observation {
                    tick,
                    pose,
                    neighbours: &neighbours,
                };
                sup.target(&obs, [1.5, 0.0], &arena, 0.105, &s);
                if sup.detour.is_some_and(|d| d.giving_way_to.is_none()) {
                    detoured = Some(tick);
                    break;
                }
            }
            assert_eq!(
                detoured,
                Some(detour_at),
                "making room for: {making_room:?}"
            );
        }
    }

    /// Robot 3, parked at its goal (0, 0), makes room for robot 1, whose way runs through it.
    /// Ringed by parked robots 0.3 m off (a packed grid), and held where it stands, it is boxed
    /// in once it has come no nearer the point it makes room at for 1 s (`detour_ticks / 2`), not
    /// before; in the open it never is.
    #[test]
    fn a_robot_making_room_says_it_is_boxed_in_once_it_cannot_get_out() {
        let s = MpcSettings::default();
        let arena = arena_4m();
        let pose = [0.0, 0.0, 0.0];
        let traveller = travelling(1, [-0.28, 0.0], [1.5, 0.0]);
        let ring: Vec<Neighbour> = [[0.0, 0.3], [0.0, -0.3], [0.3, 0.3], [0.3, -0.3], [0.3, 0.0]]
            .iter()
            .enumerate()
            .map(|(k, at)| Neighbour {
                parked: true,
                ..standing(10 + k as u32, *at)
            })
            .collect();
        for (boxed, others) in [(true, ring), (false, vec![])] {
            let neighbours: Vec<Neighbour> =
                std::iter::once(traveller.clone()).chain(others).collect();
            let mut sup = Supervisor::new(3, vec![[0.0, 0.0]]);
            let (mut started, mut boxed_at) = (None, None);
            for tick in 0..60 {
                sup.note_ways_through(vec![1]);
                sup.note_pressure(tick, &[1], &[1], &[], &s);
                let obs = Observation {
                    tick,
                    pose,
                    neighbours: &neighbours,
                };
                sup.target(&obs, [0.0, 0.0], &arena, 0.105, &s);
                if started.is_none() && sup.detour.is_some_and(|d| d.giving_way_to == Some(1)) {
                    started = Some(tick);
                }
                if boxed_at.is_none() && sup.boxed_in() {
                    boxed_at = Some(tick);
                }
            }
            let started = started.expect("made room");
            if boxed {
                // It first looks how near it is in the cycle after it sets out.
                assert_eq!(boxed_at, Some(started + 1 + (s.detour_ticks / 2) as u64));
            } else {
                assert_eq!(boxed_at, None);
            }
        }
    }

    /// A robot making room at (0.6, 0) from (0, 0) has no way out past two parked robots 0.3 m
    /// apart across its way (each 0.15 m off it, under `d_min`); it has one where they stand 0.6 m
    /// apart, past robots that are not parked (they make room for nobody, so saying it is on its
    /// way changes nothing), and past the robot it makes room for.
    #[test]
    fn a_robot_making_room_is_boxed_in_only_by_parked_robots_across_its_way() {
        let s = MpcSettings::default();
        let (pose, point) = ([0.0, 0.0, 0.0], [0.6, 0.0]);
        let parked = |id, at| Neighbour {
            parked: true,
            ..standing(id, at)
        };
        let gate = [parked(1, [0.3, 0.15]), parked(2, [0.3, -0.15])];
        assert!(no_way_out(&pose, point, Some(9), &gate, &s));
        let wide = [parked(1, [0.3, 0.3]), parked(2, [0.3, -0.3])];
        assert!(!no_way_out(&pose, point, Some(9), &wide, &s));
        let not_parked = [standing(1, [0.3, 0.15]), standing(2, [0.3, -0.15])];
        assert!(!no_way_out(&pose, point, Some(9), &not_parked, &s));
        assert!(!no_way_out(&pose, point, Some(1), &gate[..1], &s));
        // Beyond the point it makes room at, or behind it: not in its way.
        let aside = [parked(1, [0.9, 0.0]), parked(2, [-0.3, 0.0])];
        assert!(!no_way_out(&pose, point, Some(9), &aside, &s));
    }

    /// The scene that traded places for 15 s (tuning seed 1000, 8 robots, one per 0.5 m²): a
    /// robot parked at its goal beside and ahead of a traveller whose goal lies beyond it, by the
    /// arena's edge. Straight away from the traveller is out of the arena and, turned, along the
    /// traveller's way; the point chosen must be off that way and off its goal.
    #[test]
    fn a_parked_robot_gives_way_off_the_travellers_way() {
        let s = MpcSettings::default();
        let arena = Arena {
            min: [0.0, 0.0],
            max: [2.0, 2.0],
        };
        let pose = [1.14, 1.61, 1.6];
        let goal_of_traveller = [1.70, 1.49];
        let traveller = Neighbour {
            id: 6,
            poses: vec![[1.05, 1.31, 0.2]; 21],
            heading_for: Some(goal_of_traveller),
            ..Default::default()
        };
        let others = [traveller.clone(), standing(4, [0.49, 1.60])];
        let p = off_the_way(&pose, &traveller, &others, &arena, 0.105, &s);
        let room = s.d_min + GIVE_WAY_CLEARANCE;
        assert!(
            planner::segment_distance([1.05, 1.31], goal_of_traveller, p) >= room - 1e-9,
            "{p:?} is in the traveller's way"
        );
        assert!(
            dist(&p, &others[1].poses[0]) >= room - 1e-9,
            "{p:?} onto robot 4"
        );
        assert!((0.105..=1.895).contains(&p[0]) && (0.105..=1.895).contains(&p[1]));
        assert!(dist(&pose, &p) <= 0.6 + 1e-9);
    }

    /// Boxed in, with no point off the traveller's way clear of the others (robots 0.5 m either
    /// side, two more behind): the fallback, straight away from the traveller, was onto its goal
    /// 0.5 m beyond us (0.1 m from it; grid25-s40055, where robot 9 made room for robot 24 on 24's
    /// goal eight times and the two traded places to the end of the run). The point chosen keeps
    /// off that goal as off any neighbour.
    #[test]
    fn a_robot_boxed_in_never_makes_room_onto_the_travellers_goal() {
        let s = MpcSettings::default();
        let arena = arena_4m();
        let pose = [0.0, 0.0, 0.0];
        let goal_of_traveller = [0.5, 0.0];
        let traveller = travelling(24, [-0.3, 0.0], goal_of_traveller);
        let others = [
            traveller.clone(),
            standing(1, [0.0, 0.5]),
            standing(2, [0.0, -0.5]),
            standing(3, [-0.6, 0.35]),
            standing(4, [-0.6, -0.35]),
        ];
        let p = off_the_way(&pose, &traveller, &others, &arena, 0.105, &s);
        let keep = s.d_min + 0.15;
        assert!(
            dist(&p, &goal_of_traveller) >= keep - 1e-9,
            "{p:?} is on the traveller's goal"
        );
        for n in &others {
            assert!(dist(&p, &n.poses[0]) >= keep - 1e-9, "{p:?} onto {}", n.id);
        }
    }

    /// Never onto the traveller's goal: robot 7 (here at its goal by the arena's left edge) is
    /// pressed by robot 12, which steers for a point beyond that edge to pass it on the right,
    /// while its goal lies 0.5 m below robot 7. No point clears both lines inside the arena, and
    /// the nearest off the first, below us along the edge, was 0.19 m from robot 12's goal
    /// (measured, `random16-a0.8-s27013`: robot 12 arrived 10 s late). What we take keeps
    /// `d_min` from that goal, so robot 12 can arrive with us standing there: here no point
    /// square off the way is left, and the robot goes away from the traveller ([`clear_point`]).
    #[test]
    fn a_parked_robot_never_makes_room_onto_the_travellers_goal() {
        let s = MpcSettings::default();
        let arena = Arena {
            min: [0.0, 0.0],
            max: [3.58, 3.58],
        };
        let pose = [0.19, 2.09, 1.6];
        let (from, to, goal_of_traveller) = ([0.46, 2.24], [-0.20, 2.12], [0.21, 1.61]);
        let traveller = Neighbour {
            id: 12,
            poses: vec![[from[0], from[1], -2.9]; 21],
            heading_for: Some(to),
            goal: Some(goal_of_traveller),
            ..Default::default()
        };
        let others = [traveller.clone(), standing(13, [0.69, 1.96])];
        let p = off_the_way(&pose, &traveller, &others, &arena, 0.105, &s);
        assert!(
            dist(&p, &goal_of_traveller) >= s.d_min - 1e-9,
            "{p:?} is {:.2} m from the traveller's goal",
            dist(&p, &goal_of_traveller)
        );
        let inner = |q: [f64; 2]| {
            (0.105..=3.58 - 0.105).contains(&q[0]) && (0.105..=3.58 - 0.105).contains(&q[1])
        };
        assert!(inner(p), "{p:?} is outside the arena");
        let room = s.d_min + GIVE_WAY_CLEARANCE;
        assert!(
            dist(&p, &from) >= room,
            "{p:?} is not away from the traveller"
        );
    }

    /// The knot of probe seed 23004 (16 robots, one per 0.4 m², goals 0.4 m apart), tick 99:
    /// robot 2 parked at its goal, robot 11 pressing against it on its way to a goal 0.42 m
    /// beyond, but steering this cycle for a waypoint round a standing robot. Off the line to
    /// that waypoint only, robot 2 gave way to (2.25, 0.98): on the line to robot 11's goal,
    /// 0.15 m from it; robot 11 then stood on robot 2's goal pressing against it, 6 s, twice.
    #[test]
    fn a_parked_robot_gives_way_off_the_line_to_the_travellers_goal_too() {
        let s = MpcSettings::default();
        let arena = Arena {
            min: [0.0, 0.0],
            max: [2.53, 2.53],
        };
        let pose = [1.99, 0.83, -0.7];
        let (from, to, goal_of_traveller) = ([1.76, 0.66], [1.89, 0.51], [2.33, 1.11]);
        let mut traveller = Neighbour {
            id: 11,
            poses: vec![[from[0], from[1], 0.6]; 21],
            heading_for: Some(to),
            goal: Some(goal_of_traveller),
            ..Default::default()
        };
        let others = [
            traveller.clone(),
            standing(9, [1.88, 0.40]),
            standing(14, [1.87, 1.27]),
        ];
        let room = s.d_min + GIVE_WAY_CLEARANCE;
        let p = off_the_way(&pose, &traveller, &others, &arena, 0.105, &s);
        for end in [to, goal_of_traveller] {
            assert!(
                planner::segment_distance(from, end, p) >= room - 1e-9,
                "{p:?} is on the way to {end:?}"
            );
        }
        assert!(dist(&pose, &p) <= 0.6 + 1e-9);
        // What its plan did not say (an older agent's plan), it cannot keep off.
        traveller.goal = None;
        let blind = off_the_way(&pose, &traveller, &others, &arena, 0.105, &s);
        assert!(planner::segment_distance(from, goal_of_traveller, blind) < room);
        // And it does not come back while the line to the traveller's goal passes its own.
        let mine = [2.02, 0.82];
        traveller.goal = Some(goal_of_traveller);
        traveller.poses = vec![[1.6, 0.5, -1.2]; 21];
        traveller.heading_for = Some([1.7, 0.2]);
        assert!(!way_is_clear_of(
            mine,
            11,
            std::slice::from_ref(&traveller),
            &s
        ));
        traveller.goal = None;
        assert!(way_is_clear_of(
            mine,
            11,
            std::slice::from_ref(&traveller),
            &s
        ));
    }

    proptest::proptest! {
        /// In open space, a parked robot anywhere near a traveller's way gets a point off that
        /// way: at least `d_min + GIVE_WAY_CLEARANCE` from the line to the traveller's waypoint
        /// and from the traveller, on the side the robot already stands (it never crosses the
        /// traveller's way to give way), at most 0.6 m from where it stands.
        #[test]
        fn giving_way_in_open_space_leaves_the_way_on_its_own_side(
            from in (-1.0f64..1.0, -1.0f64..1.0),
            heading in -3.2f64..3.2,
            reach in 0.4f64..2.5,
            along in -0.3f64..1.2,
            lateral in -0.34f64..0.34,
        ) {
            let s = MpcSettings::default();
            let arena = Arena { min: [-6.0, -6.0], max: [6.0, 6.0] };
            let from = [from.0, from.1];
            let e = [heading.cos(), heading.sin()];
            let to = [from[0] + reach * e[0], from[1] + reach * e[1]];
            let t = along * reach;
            let pose = [from[0] + t * e[0] - lateral * e[1], from[1] + t * e[1] + lateral * e[0], 0.0];
            proptest::prop_assume!(dist(&pose, &from) > 0.2);
            let traveller = Neighbour {
                id: 1,
                poses: vec![[from[0], from[1], heading]; 21],
                heading_for: Some(to),
                ..Default::default()
            };
            let p = off_the_way(&pose, &traveller, std::slice::from_ref(&traveller), &arena, 0.105, &s);
            let room = s.d_min + GIVE_WAY_CLEARANCE;
            proptest::prop_assert!(planner::segment_distance(from, to, p) >= room - 1e-9, "{p:?}");
            proptest::prop_assert!(dist(&p, &from) >= room - 1e-9);
            proptest::prop_assert!(dist(&p, &pose) <= 0.6 + 1e-9);
            let side = |q: [f64; 2]| e[0] * (q[1] - from[1]) - e[1] * (q[0] - from[0]);
            let mine = side([pose[0], pose[1]]);
            proptest::prop_assert!(mine * side(p) > 0.0 || (mine == 0.0 && side(p) > 0.0), "crossed: {pose:?} -> {p:?}");
        }
    }

    /// Once the traveller's way keeps clear of the goal, the robot that gave way may go back; not
    /// before.
    #[test]
    fn giving_way_lasts_until_the_travellers_way_is_clear() {
        let s = MpcSettings::default();
        let goal = [1.0, 1.0];
        let mut traveller = Neighbour {
            id: 3,
            poses: vec![[0.4, 1.0, 0.0]; 21],
            heading_for: Some([1.8, 1.1]),
            ..Default::default()
        };
        assert!(!way_is_clear_of(
            goal,
            3,
            std::slice::from_ref(&traveller),
            &s
        ));
        traveller.poses = vec![[1.6, 1.1, 0.0]; 21];
        assert!(way_is_clear_of(
            goal,
            3,
            std::slice::from_ref(&traveller),
            &s
        ));
        traveller.heading_for = None;
        traveller.poses = vec![[1.4, 1.0, 0.0]; 21];
        assert!(
            way_is_clear_of(goal, 3, std::slice::from_ref(&traveller), &s),
            "arrived"
        );
        assert!(way_is_clear_of(goal, 9, &[], &s), "gone");
    }

    /// Responsive wait: an idle robot (no route) holds the place where it came to rest. Nobody
    /// pressing, there is nothing to do (the controller sends zero inputs); pressed by a
    /// traveller for half a window, it steers off that traveller's way and says so; away from its
    /// station, back to it. A new route ends it; with `idle_makes_room` off there is no station.
    #[test]
    fn an_idle_robot_holds_its_station_and_makes_room_when_pressed() {
        let s = MpcSettings::default();
        let arena = arena_4m();
        let pose = [0.0, 0.0, 0.0];
        let mut sup = Supervisor::new(3, vec![]);
        // Still running a plan out: no station yet. At rest: its look-ahead point, and nothing
        // to do.
        assert_eq!(sup.station_to_hold(&pose, false, 0, &s), None);
        assert_eq!(sup.station_to_hold(&pose, true, 1, &s), None);
        let station = crate::formulation::lookahead_point(&pose, s.lookahead);
        // Robot 1 drives along the x axis through us and presses from tick 2 on.
        let traveller = travelling(1, [-0.27, 0.0], [2.0, 0.0]);
        let pressed_at = 2 + (sup.window(&s) / 2) as u64;
        for tick in 2..pressed_at {
            sup.note_pressure(tick, &[1], &[1], &[], &s);
            assert_eq!(sup.station_to_hold(&pose, true, tick, &s), None, "{tick}");
        }
        sup.note_pressure(pressed_at, &[1], &[1], &[], &s);
        assert_eq!(
            sup.station_to_hold(&pose, true, pressed_at, &s),
            Some(station)
        );
        let neighbours = [traveller];
        let obs = |tick, pose, neighbours| Observation {
            tick,
            pose,
            neighbours,
        };
        let point = sup.target(
            &obs(pressed_at, pose, &neighbours),
            station,
            &arena,
            0.105,
            &s,
        );
        assert_eq!(sup.steering(Some(point)), Steering::GivingWay { to: 1 });
        let room = s.d_min + GIVE_WAY_CLEARANCE;
        assert!(
            planner::segment_distance([-0.27, 0.0], [2.0, 0.0], point) >= room - 1e-9,
            "{point:?} is in the traveller's way"
        );
        // Out there once the trip is over (at most twice `detour_ticks`; the traveller has gone
        // by): back to the station.
        let out = [point[0], point[1], 1.0];
        let over = pressed_at + 2 * s.detour_ticks as u64;
        assert_eq!(sup.station_to_hold(&out, true, over, &s), Some(station));
        let back = sup.target(&obs(over, out, &[]), station, &arena, 0.105, &s);
        assert_eq!(back, station);
        assert_eq!(sup.steering(Some(back)), Steering::Idle);
        // Home again: nothing to do. A new route ends the station.
        sup.note_pressure(over + 1, &[], &[], &[], &s);
        assert_eq!(sup.station_to_hold(&pose, true, over + 1, &s), None);
        sup.set_route(vec![[1.0, 1.0]], None);
        assert_eq!(sup.station_to_hold(&pose, true, over + 2, &s), None);
        // Off: no station, pressed or not.
        let walls = MpcSettings {
            idle_makes_room: false,
            ..s.clone()
        };
        let mut sup = Supervisor::new(3, vec![]);
        for tick in 0..=pressed_at {
            sup.note_pressure(tick, &[1], &[1], &[], &walls);
            assert_eq!(sup.station_to_hold(&pose, true, tick, &walls), None);
        }
    }

    /// A parked robot pressed by a traveller whose way runs through it makes room after
    /// `give_way_through_ticks`; pressed by one whose way passes beside it, after half a window.
    #[test]
    fn a_parked_robot_makes_room_sooner_for_a_traveller_whose_way_runs_through_it() {
        let s = MpcSettings::default();
        let half = |sup: &Supervisor| (sup.window(&s) / 2) as u64;
        for (through, ids) in [(true, vec![1]), (false, vec![])] {
            let mut sup = Supervisor::new(3, vec![[0.0, 0.0]]);
            let mut made_room_at = None;
            for tick in 0..100 {
                sup.note_ways_through(ids.clone());
                sup.note_pressure(tick, &[1], &[1], &[], &s);
                if sup.pressed_long_enough(tick, &s).is_some() {
                    made_room_at = Some(tick);
                    break;
                }
            }
            let expected = if through {
                s.give_way_through_ticks as u64
            } else {
                half(&sup)
            };
            assert_eq!(made_room_at, Some(expected), "through: {through}");
        }
        assert!((s.give_way_through_ticks as u64) < half(&Supervisor::new(0, vec![])));
    }

    /// An idle robot kept from its station (a robot has parked on the place) takes where it
    /// is stuck as its new station once it has stalled there, instead of pressing on or
    /// detouring round a place it cannot have; then it has nothing more to do.
    #[test]
    fn an_idle_robot_kept_from_its_station_takes_a_new_one() {
        let s = MpcSettings::default();
        let arena = arena_4m();
        let mut sup = Supervisor::new(9, vec![]);
        assert_eq!(sup.station_to_hold(&[0.0, 0.0, 0.0], true, 0, &s), None);
        let station = crate::formulation::lookahead_point(&[0.0, 0.0, 0.0], s.lookahead);
        // Back from making room, 0.4 m off, with robot 5 parked 0.15 m from the station.
        let out = [0.4, 0.0, std::f64::consts::PI];
        let mut five = standing(5, [0.15, 0.0]);
        five.parked = true;
        let neighbours = [five];
        let obs = |tick| Observation {
            tick,
            pose: out,
            neighbours: &neighbours,
        };
        let mut tick = 1;
        let renewed = loop {
            assert_eq!(sup.station_to_hold(&out, true, tick, &s), Some(station));
            sup.note_pressure(tick, &[5], &[], &[], &s);
            let target = sup.target(&obs(tick), station, &arena, 0.105, &s);
            if target != station && sup.station != Some(station) {
                break target;
            }
            tick += 1;
            assert!(tick < 200, "never took a new station");
        };
        assert_eq!(
            renewed,
            crate::formulation::lookahead_point(&out, s.lookahead)
        );
        assert!(tick as usize <= sup.window(&s) + 2, "after {tick} ticks");
        assert_eq!(sup.station_to_hold(&out, true, tick + 1, &s), None);
    }

    /// What `--steering` reports follows the supervisor's state: no target, the waypoint, some
    /// other point, a detour out of a jam, giving way to a robot.
    #[test]
    fn steering_says_why_the_robot_steers_where_it_does() {
        let s = MpcSettings::default();
        let goal = [1.0, 1.0];
        let mut sup = Supervisor::new(2, vec![goal]);
        assert_eq!(sup.steering(None), Steering::Idle);
        assert_eq!(sup.steering(Some(goal)), Steering::Waypoint);
        assert_eq!(sup.steering(Some([1.2, 0.8])), Steering::Around);
        sup.roundabout = Some(planner::Roundabout {
            centre: [1.0, 0.5],
            radius: 0.3,
        });
        assert_eq!(sup.steering(Some([1.2, 0.8])), Steering::Roundabout);
        assert_eq!(sup.steering(Some(goal)), Steering::Waypoint);
        sup.holding_short_for = Some(3);
        assert_eq!(
            sup.steering(Some([1.0, 0.7])),
            Steering::HoldingShort { to: 3 }
        );
        assert_eq!(Steering::HoldingShort { to: 3 }.as_str(), "holding_short");
        sup.holding_short_for = None;
        let p = sup.start_detour([0.5, 0.5], 10, &s, None);
        assert_eq!(sup.steering(Some(p)), Steering::OutOfJam);
        let p = sup.start_detour([0.6, 0.5], 11, &s, Some(7));
        assert_eq!(sup.steering(Some(p)), Steering::GivingWay { to: 7 });
        assert_eq!(Steering::GivingWay { to: 7 }.as_str(), "giving_way");
        assert_eq!(sup.detours(), 2);
    }
}
