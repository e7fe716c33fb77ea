//! Goal planning around robots that stand still: the MPC's cost pulls towards its target in a
//! straight line, and a row of standing robots (arrived at their goals, idle, or stopped in a jam)
//! between the robot and its goal is a local minimum no horizon of 2 s sees past — measured: in
//! random scenes robots pressed against a parked neighbour by a wall, or against two parked
//! neighbours 0.52 m apart, for the rest of the run. The planner gives the MPC a target it can
//! reach in a straight line: the goal itself when the segment to it is clear, else the farthest
//! visible point of a grid A* path around the standing robots (discs of `d_min + clearance`) and
//! inside the arena. Moving robots are left to the MPC's rows; safety never depends on this
//! module (every plan still passes the safety filter).

use crate::controller::Neighbour;
use common::messages::Pose;
use common::model::{dist, wrap_angle};
use common::scenario::Arena;
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::FRAC_PI_2;

/// Grid cell size (m).
const CELL: f64 = 0.08;
/// The grid covers the box around the robot and its goal, widened by this much (m), within the
/// arena: a way around parked robots rarely needs more, and it keeps a 64-robot arena cheap.
const WINDOW: f64 = 1.5;
/// Extra clearance around a standing robot beyond `d_min` (m): the path's corners then lie
/// outside the collision rows' boundary, so the MPC can reach them.
const CLEARANCE: f64 = 0.06;
/// A neighbour whose prediction moves less than this over the horizon stands still (m).
const STILL: f64 = 0.01;

/// Whether a neighbour stands still over its whole prediction.
pub fn is_standing(n: &Neighbour) -> bool {
    n.poses.len() >= 2
        && n.poses.iter().flatten().all(|v| v.is_finite())
        && n.poses.iter().all(|p| dist(&n.poses[0], p) < STILL)
}

/// Robots that stand still over the whole prediction: the obstacles the planner routes around,
/// or through.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Standing {
    /// Robots that will not move for us (stuck on their way, idle where idle robots never move,
    /// or without a plan we know).
    pub fixed: Vec<[f64; 2]>,
    /// Robots parked at their goals, or idle where idle robots make room (setting
    /// `idle_makes_room`): each gives way to a robot on its way that presses against it
    /// (`crate::supervisor`), so the planner leads through one as over open floor
    /// ([`THROUGH_PARKED`]).
    pub parked: Vec<[f64; 2]>,
}

impl Standing {
    /// Every standing robot.
    pub fn all(&self) -> Vec<[f64; 2]> {
        self.fixed.iter().chain(&self.parked).copied().collect()
    }

    /// The standing robots at positions `keep` accepts, each kind kept apart.
    fn retain(&self, keep: impl Fn(&[f64; 2]) -> bool) -> Standing {
        let pick = |v: &[[f64; 2]]| v.iter().copied().filter(|o| keep(o)).collect();
        Standing {
            fixed: pick(&self.fixed),
            parked: pick(&self.parked),
        }
    }
}

/// The standing robots among `neighbours`.
pub fn standing(neighbours: &[Neighbour]) -> Standing {
    let mut out = Standing::default();
    for n in neighbours.iter().filter(|n| is_standing(n)) {
        let at = [n.poses[0][0], n.poses[0][1]];
        if n.parked {
            out.parked.push(at);
        } else {
            out.fixed.push(at);
        }
    }
    out
}

/// The distance from `c` to the segment `a → b`.
pub fn segment_distance(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 < 1e-12 {
        0.0
    } else {
        (((c[0] - a[0]) * ab[0] + (c[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
    };
    dist(&[a[0] + t * ab[0], a[1] + t * ab[1]], &c)
}

/// Whether the segment `a → b` keeps `radius` from every obstacle. An obstacle the start is
/// already closer to than `radius` only forbids coming closer still.
fn clear(a: [f64; 2], b: [f64; 2], obstacles: &[[f64; 2]], radius: f64) -> bool {
    obstacles.iter().all(|o| {
        let r = radius.min(dist(&a, o) - 1e-3);
        segment_distance(a, b, *o) >= r
    })
}

#[derive(Copy, Clone, PartialEq)]
struct Open {
    f: f64,
    cell: usize,
}
impl Eq for Open {}
impl Ord for Open {
    fn cmp(&self, o: &Self) -> Ordering {
        o.f.total_cmp(&self.f).then(o.cell.cmp(&self.cell))
    }
}
impl PartialOrd for Open {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Clearance beyond `d_min` of the tangent an oncoming robot is passed along (m).
const PASS_CLEARANCE: f64 = 0.05;
/// The most the way to the target is turned to pass (radians).
const MAX_PASS_TURN: f64 = std::f64::consts::FRAC_PI_3;

/// Keep right: the direction to `steer` turned clockwise, just enough to pass every *oncoming*
/// robot ahead within `range` (one that is not moving our way) along the right tangent of its disc
/// of `d_min + PASS_CLEARANCE`, at most [`MAX_PASS_TURN`] (60°). Two robots that meet head on both
/// turn right and pass; four that meet at a crossing circulate counter-clockwise, like a
/// roundabout. Without it, each cost pulls its robot straight into the other's half-plane, the
/// rows' turn fades to nothing as the robots close in (it must, to keep the shifted plan feasible,
/// see `crate::collision::yield_angle`), and a symmetric jam waits for the stall timers (measured:
/// the paper's four-robot intersection stood 8 s in the centre). Keeping right only breaks the
/// tie of a meeting that leans to neither side: one that already leans to the other (each robot
/// would pass the other on its right, by more than [`LEAN_MARGIN`]) is passed on that side,
/// turning counter-clockwise onto the left tangent ([`meeting_leans_left`]); a robot making room
/// for somebody is always passed on the right. Either way the rule picks the same side for
/// both robots of every pair, so it never turns one into the other; robots moving our way
/// (followers, leaders) and crossing traffic are left to the rows. It moves a target only, so
/// safety never depends on it. By a wall on the right the target may lie beyond the wall, on
/// purpose: it pulls the robot against the wall, and in a corridor each robot needs only that
/// half of the lane (keeping it inside was tried and cost corridors, docs/controller.md).
pub fn pass_on_the_right(
    pose: &Pose,
    steer: [f64; 2],
    neighbours: &[Neighbour],
    d_min: f64,
    range: f64,
) -> [f64; 2] {
    let p = [pose[0], pose[1]];
    let to = [steer[0] - p[0], steer[1] - p[1]];
    let len = to[0].hypot(to[1]);
    let rho = d_min + PASS_CLEARANCE;
    if len < rho {
        return steer;
    }
    let straight = to[1].atan2(to[0]);
    let e0 = [straight.cos(), straight.sin()];
    let mut heading = straight;
    // A turn can bring another robot into the way: a few passes settle it.
    for _ in 0..3 {
        let e = [heading.cos(), heading.sin()];
        let mut turned = false;
        for n in neighbours.iter().filter(|n| oncoming(n, p, e, rho)) {
            let c = [n.poses[0][0] - p[0], n.poses[0][1] - p[1]];
            let dc = c[0].hypot(c[1]);
            let ahead = c[0] * e[0] + c[1] * e[1];
            let lateral = e[0] * c[1] - e[1] * c[0];
            if dc > range || dc > len + rho || ahead <= 0.0 || lateral.abs() >= rho {
                continue;
            }
            let half_width = if dc > rho {
                (rho / dc).asin()
            } else {
                FRAC_PI_2
            };
            // A robot making room sidesteps off a way on purpose and comes back: that is no way
            // of its own to lean by. Read as one, it turned a robot leaving a packed grid back
            // and forth among the robots making room for it for 250 s (5 × 5 grid 0.3 m apart,
            // test `a_robot_shut_in_a_packed_grid_gets_out`; 23.4 s with it kept right).
            if n.making_room_for.is_none() && meeting_leans_left(n, c, e0) {
                let left = c[1].atan2(c[0]) + half_width;
                if wrap_angle(left - heading) > 1e-9 {
                    heading = straight + wrap_angle(left - straight).clamp(0.0, MAX_PASS_TURN);
                    turned = true;
                }
            } else {
                let right = c[1].atan2(c[0]) - half_width;
                if wrap_angle(heading - right) > 1e-9 {
                    heading = straight - wrap_angle(straight - right).clamp(0.0, MAX_PASS_TURN);
                    turned = true;
                }
            }
        }
        if !turned {
            break;
        }
    }
    if heading == straight {
        return steer;
    }
    [p[0] + len * heading.cos(), p[1] + len * heading.sin()]
}

/// A meeting leans to one side by at least this much (m of miss distance) before the robots pass
/// on that side rather than keep right.
const LEAN_MARGIN: f64 = 0.05;

/// Whether the meeting with `n` (at `c` from us; we head along `e`) already leans to the side
/// where each robot keeps the other on its right: the signed distance by which the two would
/// miss each other, both going at one speed along their ways (`n`'s from its prediction), is
/// clockwise by more than [`LEAN_MARGIN`]. The sign is the pair's, not one robot's: swapping the
/// two negates both the offset and the relative motion, so both robots read the same side, and
/// neither turns into the other. Keeping right whatever the lean sent a robot that had the other
/// 0.18 m to its right, and moving further right, across the other's way: a 60° turn held for
/// 3 s that ran into a third robot's goal (tuning seed 1008, 8 robots per 0.5 m²).
fn meeting_leans_left(n: &Neighbour, c: [f64; 2], e: [f64; 2]) -> bool {
    let (first, last) = (n.poses[0], n.poses[n.poses.len() - 1]);
    let motion = [last[0] - first[0], last[1] - first[1]];
    let travel = motion[0].hypot(motion[1]);
    let w = [motion[0] / travel - e[0], motion[1] / travel - e[1]];
    let closing = w[0].hypot(w[1]);
    closing > 1e-9 && (c[0] * w[1] - c[1] * w[0]) / closing < -LEAN_MARGIN
}

/// Whether a neighbour's prediction does not carry it our way (direction `e`): standing in a jam,
/// coming towards us, or crossing. A robot driving ahead of us in our direction needs no passing.
fn oncoming(n: &Neighbour, p: [f64; 2], e: [f64; 2], rho: f64) -> bool {
    if n.poses.len() < 2 || is_standing(n) || !n.poses.iter().flatten().all(|v| v.is_finite()) {
        return false;
    }
    let (first, last) = (n.poses[0], n.poses[n.poses.len() - 1]);
    let motion = [last[0] - first[0], last[1] - first[1]];
    let travel = motion[0].hypot(motion[1]);
    if travel < 0.05 || motion[0] * e[0] + motion[1] * e[1] > -0.5 * travel {
        return false;
    }
    // Its way, prolonged, runs into us: a head-on meeting, not a robot going past.
    let to_us = [p[0] - first[0], p[1] - first[1]];
    let lateral = (motion[0] * to_us[1] - motion[1] * to_us[0]) / travel;
    lateral.abs() < rho
}

/// Two ways meet at their crossing when both robots would reach it within this many seconds of
/// each other at full speed.
const MEETING_WINDOW_S: f64 = 1.5;
/// Crossings of our way this close to each other are one meeting point (m).
const MEETING_CLUSTER: f64 = 0.4;
/// A roundabout needs this many other ways crossing ours near one point: four robots meeting.
/// With two (three robots), the dense random scenes of the tuning seeds got no faster and the
/// circles less so (docs/benchmarks.md, "The roundabout").
const MEETING_OTHERS: usize = 3;
/// Room between robots on a roundabout beyond `d_min` (m).
const ROUNDABOUT_SPACING: f64 = 0.05;

/// A roundabout where four or more ways meet: when the ways of at least three other robots on
/// their way somewhere (from where they stand to their goals) cross ours near one point ahead,
/// within `range`, at about the time we would get there, the way to the target turns clockwise
/// onto the right tangent of a disc round that point, wide enough for all of them to circle it
/// `d_min` apart. Everyone of the meeting turns the same way, so they circle it counter-clockwise
/// and each leaves when its goal comes out from behind the disc. Without it the robots of a
/// circle drive straight for its centre; their rows with their neighbours on the ring are tight
/// at the horizon's end from radius 0.77 m on (eight robots), and round a ring no robot can turn
/// further than its right-hand neighbour's last plan showed: a wedge lock that only stall
/// windows undo (docs/benchmarks.md). The turn has to come before the rows tighten, so it is
/// decided on the ways, not on the plans. It moves a target only, so safety never depends on it.
///
/// A roundabout, once entered (`held`), is kept until the way to the target clears its disc;
/// only then is a new one looked for. Why (the argument, and the test
/// `a_symmetric_circle_that_follows_its_targets_keeps_apart_and_arrives` that can break it): in
/// a symmetric circle of N robots every robot finds the same disc round the centre, radius
/// `R = (k + 1)(d_min + 5 cm) / 2π` and at least `d_min + 5 cm`, for the k ways that cross ours
/// there (N − 2 for even N, whose antipode's way runs along ours; N − 1 for odd N), and the
/// same turn, so robots that follow their targets stay rotated copies of each other. Along the
/// right tangent and then round the disc, none comes nearer the centre than `R`, so neighbours keep
/// `2 R sin(π/N)` ≥ `d_min` for N ≥ 5 (0.256 m at 8); each leaves when its goal is in sight past
/// the disc, after at most half a turn, so every robot arrives. Looked for afresh every cycle,
/// the meeting moved: as the robots turned, their ways no longer crossed at one point, the disc
/// shrank or vanished, and the followers cut across the centre, 0.18 m apart with five robots.
/// What the argument leaves out: the QP tracks the target only approximately and the
/// sequential solve order breaks the symmetry; in closed loop the rows keep the spacing, and
/// the benchmark measures the rest. It needs the meeting seen before the ring tightens,
/// `range` ≥ `d_min / (2 sin(π/N))`: up to 40 robots at `pass_range` 1.6 m.
pub fn round_the_meeting_point(
    pose: &Pose,
    steer: [f64; 2],
    neighbours: &[Neighbour],
    d_min: f64,
    range: f64,
    v_max: f64,
    held: &mut Option<Roundabout>,
) -> [f64; 2] {
    if held.is_none() {
        *held = meeting_point(pose, steer, neighbours, d_min, range, v_max);
    }
    match held.and_then(|r| r.way_round(pose, steer)) {
        Some(way) => way,
        None => {
            *held = None;
            steer
        }
    }
}

/// A disc round a meeting point that robots circle counter-clockwise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Roundabout {
    pub centre: [f64; 2],
    pub radius: f64,
}

impl Roundabout {
    /// The way to `steer` round the disc, on its right tangent (along the disc when on it);
    /// `None` once the way to `steer` clears the disc, the disc is behind or beyond it, or
    /// `steer` is on the disc (ours to reach).
    pub fn way_round(&self, pose: &Pose, steer: [f64; 2]) -> Option<[f64; 2]> {
        let (m, radius) = (self.centre, self.radius);
        let p = [pose[0], pose[1]];
        let to = [steer[0] - p[0], steer[1] - p[1]];
        let len = to[0].hypot(to[1]);
        let c = [m[0] - p[0], m[1] - p[1]];
        let dc = c[0].hypot(c[1]);
        if len < 1e-9 {
            return None;
        }
        let e = [to[0] / len, to[1] / len];
        let ahead = c[0] * e[0] + c[1] * e[1];
        let lateral = e[0] * c[1] - e[1] * c[0];
        if dist(&steer, &m) < radius || ahead <= 0.0 || lateral.abs() >= radius || dc > len + radius
        {
            return None;
        }
        let half_width = if dc > radius {
            (radius / dc).asin()
        } else {
            FRAC_PI_2
        };
        let straight = to[1].atan2(to[0]);
        let right = c[1].atan2(c[0]) - half_width;
        let turn = wrap_angle(straight - right).clamp(0.0, FRAC_PI_2);
        let heading = straight - turn;
        Some([p[0] + len * heading.cos(), p[1] + len * heading.sin()])
    }
}

/// Where four or more ways meet ahead of us, the roundabout round it (see
/// [`round_the_meeting_point`]).
fn meeting_point(
    pose: &Pose,
    steer: [f64; 2],
    neighbours: &[Neighbour],
    d_min: f64,
    range: f64,
    v_max: f64,
) -> Option<Roundabout> {
    let p = [pose[0], pose[1]];
    let to = [steer[0] - p[0], steer[1] - p[1]];
    let len = to[0].hypot(to[1]);
    let rho = d_min + PASS_CLEARANCE;
    if len < rho {
        return None;
    }
    let mut crossings: Vec<[f64; 2]> = neighbours
        .iter()
        .filter(|n| n.en_route() && !is_standing(n))
        .filter(|n| n.poses.iter().flatten().all(|v| v.is_finite()))
        .filter_map(|n| {
            let q = [n.poses[0][0], n.poses[0][1]];
            let g = n.goal?;
            let (s, t) = segment_crossing(p, steer, q, g)?;
            let (ours, theirs) = (s * len, t * dist(&q, &g));
            (ours < range && (ours - theirs).abs() < v_max * MEETING_WINDOW_S)
                .then(|| [p[0] + s * to[0], p[1] + s * to[1]])
        })
        .collect();
    crossings.sort_by(|a, b| dist(&p, a).total_cmp(&dist(&p, b)));
    // The nearest crossing that enough others' ways cross near. (A way head on to ours runs
    // along it and crosses nowhere: keep-right passes that robot.)
    crossings.iter().find_map(|c| {
        let near: Vec<&[f64; 2]> = crossings
            .iter()
            .filter(|o| dist(c, *o) < MEETING_CLUSTER)
            .collect();
        (near.len() >= MEETING_OTHERS).then(|| {
            let k = near.len() as f64;
            let centre = [
                near.iter().map(|o| o[0]).sum::<f64>() / k,
                near.iter().map(|o| o[1]).sum::<f64>() / k,
            ];
            let radius =
                ((k + 1.0) * (d_min + ROUNDABOUT_SPACING) / std::f64::consts::TAU).max(rho);
            Roundabout { centre, radius }
        })
    })
}

/// Where the segments `a → b` and `c → d` cross, as the fractions along each, if they do.
fn segment_crossing(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> Option<(f64, f64)> {
    let r = [b[0] - a[0], b[1] - a[1]];
    let q = [d[0] - c[0], d[1] - c[1]];
    let den = r[0] * q[1] - r[1] * q[0];
    if den.abs() < 1e-9 {
        return None;
    }
    let ac = [c[0] - a[0], c[1] - a[1]];
    let s = (ac[0] * q[1] - ac[1] * q[0]) / den;
    let t = (ac[0] * r[1] - ac[1] * r[0]) / den;
    ((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&t)).then_some((s, t))
}

/// Whether the straight way from `pose` to `point` keeps `d_min + 1 cm` from every standing
/// robot (the planner's narrowest clearance): a waypoint it chose is still worth driving to.
pub fn still_clear(pose: &Pose, point: [f64; 2], obstacles: &[[f64; 2]], d_min: f64) -> bool {
    clear([pose[0], pose[1]], point, obstacles, d_min + 0.01)
}

/// What a way through a parked robot costs, per metre inside its disc, in metres of the way
/// around: 1, no more than open floor, so the planner never leads round a parked robot, only
/// round robots that will not move. Going through costs the traveller half a second
/// (`give_way_through_ticks`: the parked robot makes room that soon for a way that runs through
/// it) and the parked robot a trip out and back, which the traveller does not wait for; the way
/// round, the traveller's own metres, and round a group of parked robots it led along an arena
/// edge for 8 m (tuning seed 1007, 16 robots, one per 0.5 m²). Measured (docs/benchmarks.md,
/// "The price of a way through a parked robot"): of 6, 3, 2, 1.5 and 1, the summed makespans
/// were lower at 1 than at 3 on every tuning set and higher at 6 (falling steadily with the price
/// on two of the four); at 1 on fresh seeds 47000 (which chose 1 over 1.5)
/// by 2.4 % (random) and 2.3 % (formations), and on 48000, drawn after, by 1.1 % and 3.0 %. It
/// was 3 since the wait was half a stall window.
const THROUGH_PARKED: f64 = 1.0;

/// The point to steer for: `goal` if the way there is clear of standing robots, else the
/// farthest point of an A* path around them (or through a parked one, see [`THROUGH_PARKED`])
/// that is in a straight line from `pose`, seen past the parked robots the path goes through:
/// the robot drives up to such a robot, presses against it and it gives way. `None` when there
/// is no way at all (the goal itself is enclosed): then the caller steers for the goal.
pub fn target(
    pose: &Pose,
    goal: [f64; 2],
    standing: &Standing,
    arena: &Arena,
    robot_radius: f64,
    d_min: f64,
) -> Option<[f64; 2]> {
    // With room to spare if there is a way like that, else through gaps just wide enough.
    [d_min + CLEARANCE, d_min + 0.01]
        .into_iter()
        .find_map(|radius| plan(pose, goal, standing, arena, robot_radius, radius))
}

fn plan(
    pose: &Pose,
    goal: [f64; 2],
    standing: &Standing,
    arena: &Arena,
    robot_radius: f64,
    radius: f64,
) -> Option<[f64; 2]> {
    let start = [pose[0], pose[1]];
    // Standing robots on the goal itself are a blocked goal, not something to plan around.
    let standing = standing.retain(|o| dist(o, &goal) >= radius);
    if clear(start, goal, &standing.all(), radius) {
        return Some(goal);
    }
    let grid = Grid::new(start, goal, &standing, arena, robot_radius, radius);
    let (s, g) = (grid.cell_of(start), grid.cell_of(goal));
    let path = grid.shortest_path(s, g)?;
    // What the robot must see past: every standing robot but the parked ones the path crosses.
    let in_sight: Vec<[f64; 2]> = grid
        .standing
        .fixed
        .iter()
        .chain(grid.standing.parked.iter().filter(|o| {
            !path
                .iter()
                .skip(1)
                .any(|&c| dist(&grid.centre(c), *o) < radius)
        }))
        .copied()
        .collect();
    // The farthest path point in a straight line from the robot.
    let mut best = grid.centre(path[path.len().min(2) - 1]);
    for &c in path.iter().skip(1) {
        let p = grid.centre(c);
        if clear(start, p, &in_sight, radius) {
            best = p;
        } else {
            break;
        }
    }
    Some(if path.last() == Some(&g) && best == grid.centre(g) {
        goal
    } else {
        best
    })
}

/// The planning grid: `CELL` cells over the box around start and goal widened by `WINDOW`,
/// within the arena shrunk by the robot's radius; a cell is blocked when its centre is inside a
/// fixed obstacle's disc, marked (priced by `THROUGH_PARKED`) inside a parked one's.
struct Grid {
    lo: [f64; 2],
    nx: usize,
    ny: usize,
    cells: Vec<Cell>,
    /// The standing robots that reach into the grid.
    standing: Standing,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Cell {
    Free,
    Parked,
    Blocked,
}

impl Grid {
    fn new(
        start: [f64; 2],
        goal: [f64; 2],
        standing: &Standing,
        arena: &Arena,
        robot_radius: f64,
        radius: f64,
    ) -> Self {
        let lo = [
            (arena.min[0] + robot_radius).max(start[0].min(goal[0]) - WINDOW),
            (arena.min[1] + robot_radius).max(start[1].min(goal[1]) - WINDOW),
        ];
        let hi = [
            (arena.max[0] - robot_radius).min(start[0].max(goal[0]) + WINDOW),
            (arena.max[1] - robot_radius).min(start[1].max(goal[1]) + WINDOW),
        ];
        // The obstacles that reach into the grid.
        let standing = standing.retain(|o| {
            o[0] > lo[0] - radius
                && o[0] < hi[0] + radius
                && o[1] > lo[1] - radius
                && o[1] < hi[1] + radius
        });
        // Floor, not ceil: a cell centre beyond `hi` is a waypoint the arena rows never let the
        // robot reach (one pressed against the wall for 9 s, held on such a waypoint: tuning
        // seed 1007, 16 robots).
        let nx = (((hi[0] - lo[0]) / CELL).floor() as usize + 1).max(2);
        let ny = (((hi[1] - lo[1]) / CELL).floor() as usize + 1).max(2);
        let mut grid = Grid {
            lo,
            nx,
            ny,
            cells: Vec::new(),
            standing,
        };
        grid.cells = (0..nx * ny)
            .map(|c| {
                let p = grid.centre(c);
                if grid.standing.fixed.iter().any(|o| dist(&p, o) < radius) {
                    Cell::Blocked
                } else if grid.standing.parked.iter().any(|o| dist(&p, o) < radius) {
                    Cell::Parked
                } else {
                    Cell::Free
                }
            })
            .collect();
        grid
    }

    fn centre(&self, c: usize) -> [f64; 2] {
        [
            self.lo[0] + (c % self.nx) as f64 * CELL,
            self.lo[1] + (c / self.nx) as f64 * CELL,
        ]
    }

    fn cell_of(&self, p: [f64; 2]) -> usize {
        let i = (((p[0] - self.lo[0]) / CELL).round().max(0.0) as usize).min(self.nx - 1);
        let j = (((p[1] - self.lo[1]) / CELL).round().max(0.0) as usize).min(self.ny - 1);
        j * self.nx + i
    }

    /// A* over the 8-connected grid from cell `s` to cell `g`: the cells of the path, `s` first.
    /// Leaving a blocked cell is allowed (the robot may start inside a disc), entering one is
    /// not, except the goal's; a parked robot's cell costs [`THROUGH_PARKED`] times its length.
    fn shortest_path(&self, s: usize, g: usize) -> Option<Vec<usize>> {
        let (nx, ny) = (self.nx, self.ny);
        let h = |c: usize| dist(&self.centre(c), &self.centre(g));
        let mut cost = vec![f64::INFINITY; nx * ny];
        let mut parent = vec![usize::MAX; nx * ny];
        let mut open = BinaryHeap::new();
        cost[s] = 0.0;
        open.push(Open { f: h(s), cell: s });
        while let Some(Open { cell, .. }) = open.pop() {
            if cell == g {
                break;
            }
            let (i, j) = ((cell % nx) as i64, (cell / nx) as i64);
            for (di, dj) in NEIGHBOUR_CELLS {
                let (a, b) = (i + di, j + dj);
                if a < 0 || b < 0 || a >= nx as i64 || b >= ny as i64 {
                    continue;
                }
                let next = b as usize * nx + a as usize;
                if self.cells[next] == Cell::Blocked && next != g {
                    continue;
                }
                let length = if di != 0 && dj != 0 {
                    std::f64::consts::SQRT_2 * CELL
                } else {
                    CELL
                };
                let step = if self.cells[next] == Cell::Parked && next != g {
                    THROUGH_PARKED * length
                } else {
                    length
                };
                let c = cost[cell] + step;
                if c < cost[next] {
                    cost[next] = c;
                    parent[next] = cell;
                    open.push(Open {
                        f: c + h(next),
                        cell: next,
                    });
                }
            }
        }
        if !cost[g].is_finite() {
            return None;
        }
        let mut path = vec![g];
        while let Some(&c) = path.last() {
            if c == s {
                break;
            }
            path.push(parent[c]);
        }
        path.reverse();
        Some(path)
    }
}

const NEIGHBOUR_CELLS: [(i64, i64); 8] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
];

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const ARENA: Arena = Arena {
        min: [0.0, 0.0],
        max: [2.0, 2.0],
    };

    fn fixed(at: &[[f64; 2]]) -> Standing {
        Standing {
            fixed: at.to_vec(),
            parked: vec![],
        }
    }

    #[test]
    fn a_clear_way_is_the_goal_itself() {
        let t = target(
            &[0.3, 0.3, 0.0],
            [1.7, 1.7],
            &fixed(&[[1.7, 0.3]]),
            &ARENA,
            0.105,
            0.3,
        );
        assert_eq!(t, Some([1.7, 1.7]));
    }

    /// Every cell of the grid, so every waypoint, is inside the arena shrunk by the robot.
    #[test]
    fn the_grid_stays_inside_the_arena() {
        let arena = Arena {
            min: [0.0, 0.0],
            max: [2.83, 2.83],
        };
        for (start, goal) in [([0.9, 2.1], [1.6, 0.2]), ([0.2, 0.2], [2.7, 2.7])] {
            let g = Grid::new(start, goal, &Standing::default(), &arena, 0.105, 0.31);
            for c in 0..g.nx * g.ny {
                let p = g.centre(c);
                assert!(
                    (0.105 - 1e-9..=2.725 + 1e-9).contains(&p[0])
                        && (0.105 - 1e-9..=2.725 + 1e-9).contains(&p[1]),
                    "{p:?}"
                );
            }
        }
    }

    /// Two robots 0.52 m apart straight between start and goal (the gap too narrow to pass
    /// without pressing both): robots that will not move are walked around; parked at their
    /// goals, they are driven through (each makes room when pressed), straight for the goal.
    #[test]
    fn a_pair_of_fixed_robots_is_walked_around_a_parked_pair_driven_through() {
        let obstacles = [[1.0, 0.75], [1.0, 1.27]];
        let (pose, goal) = ([0.4, 1.0, 0.0], [1.6, 1.0]);
        let t = target(&pose, goal, &fixed(&obstacles), &ARENA, 0.105, 0.3).unwrap();
        assert_ne!(t, goal);
        assert!(clear([0.4, 1.0], t, &obstacles, 0.36), "{t:?}");
        // It leads above or below the pair, not through the gap.
        assert!(
            t[1] > 1.27 + 0.2 || t[1] < 0.75 - 0.2 || t[0] < 1.0 - 0.2,
            "{t:?}"
        );
        let parked = Standing {
            fixed: vec![],
            parked: obstacles.to_vec(),
        };
        let t = target(&pose, goal, &parked, &ARENA, 0.105, 0.3).unwrap();
        assert_eq!(t, goal, "through the parked pair, straight for the goal");
    }

    /// A wall of parked robots across the arena, with no gap: the way leads through one of them
    /// (which gives way when pressed), to the goal beyond it. Stuck robots or robots we know
    /// nothing about are a wall.
    #[test]
    fn a_way_through_a_parked_robot_when_there_is_no_way_round() {
        let wall: Vec<[f64; 2]> = (0..5).map(|k| [1.0, 0.1 + 0.45 * k as f64]).collect();
        let parked = Standing {
            fixed: vec![],
            parked: wall.clone(),
        };
        let (pose, goal) = ([0.4, 1.0, 0.0], [1.6, 1.0]);
        let t = target(&pose, goal, &parked, &ARENA, 0.105, 0.3).unwrap();
        assert_eq!(t, goal, "through the wall, straight for the goal");
        assert_eq!(target(&pose, goal, &fixed(&wall), &ARENA, 0.105, 0.3), None);
    }

    /// A neighbour driving from `from` towards `to` over a 2 s horizon (21 poses).
    fn driving(id: u32, from: [f64; 2], to: [f64; 2]) -> Neighbour {
        let h = (to[1] - from[1]).atan2(to[0] - from[0]);
        let poses = (0..=20)
            .map(|t| {
                let f = t as f64 / 20.0;
                [
                    from[0] + f * (to[0] - from[0]),
                    from[1] + f * (to[1] - from[1]),
                    h,
                ]
            })
            .collect();
        Neighbour {
            id,
            poses,
            heading_for: Some(to),
            ..Default::default()
        }
    }

    /// The signed turn (radians, counter-clockwise positive) from the way to `goal` to the way
    /// to `steer`, seen from `p`.
    fn turn(p: [f64; 2], goal: [f64; 2], steer: [f64; 2]) -> f64 {
        let a = (goal[1] - p[1]).atan2(goal[0] - p[0]);
        wrap_angle((steer[1] - p[1]).atan2(steer[0] - p[0]) - a)
    }

    /// Robot a (at `.0`, heading for `.1` along +x) and robot b (heading along −x) meeting, each
    /// seeing the other drive to `.2` over its horizon: where each steers to pass.
    fn meet(
        a: ([f64; 2], [f64; 2], [f64; 2]),
        b: ([f64; 2], [f64; 2], [f64; 2]),
    ) -> ([f64; 2], [f64; 2]) {
        let sa = pass_on_the_right(
            &[a.0[0], a.0[1], 0.0],
            a.1,
            &[driving(1, b.0, b.2)],
            0.3,
            1.2,
        );
        let sb = pass_on_the_right(
            &[b.0[0], b.0[1], PI],
            b.1,
            &[driving(0, a.0, a.2)],
            0.3,
            1.2,
        );
        (sa, sb)
    }

    #[test]
    fn two_robots_head_on_both_turn_right_and_so_pass() {
        let (a, b) = ([0.0, 0.0], [0.8, 0.02]);
        let a_goal = [2.0, 0.0];
        let b_goal = [-1.2, 0.0];
        let (sa, sb) = meet((a, a_goal, [0.4, 0.0]), (b, b_goal, [0.4, 0.02]));
        let (ta, tb) = (turn(a, a_goal, sa), turn(b, b_goal, sb));
        assert!(ta < -0.3 && tb < -0.3, "both right: {ta} {tb}");
        assert!(ta >= -MAX_PASS_TURN - 1e-9 && tb >= -MAX_PASS_TURN - 1e-9);
        // The new way clears the other robot's disc.
        assert!(segment_distance(a, sa, b) >= 0.35 - 1e-6 || dist(&a, &b) < 0.35);
        // The distance to the target is kept: only the direction changes.
        assert!((dist(&a, &sa) - dist(&a, &a_goal)).abs() < 1e-9);
    }

    #[test]
    fn two_robots_whose_meeting_leans_left_both_turn_left_and_so_pass() {
        // b drives 0.2 m to a's right: keeping right, each would have to cross the other's way.
        let (a, b) = ([0.0, 0.0], [0.8, -0.2]);
        let a_goal = [2.0, 0.0];
        let b_goal = [-1.2, -0.2];
        let (sa, sb) = meet((a, a_goal, [0.4, 0.0]), (b, b_goal, [0.4, -0.2]));
        let (ta, tb) = (turn(a, a_goal, sa), turn(b, b_goal, sb));
        assert!(ta > 0.0 && tb > 0.0, "both left: {ta} {tb}");
        // Only as far as the other's disc needs, which is less than keeping right would.
        assert!(ta < 0.25 && tb < 0.25, "{ta} {tb}");
        assert!(segment_distance(a, sa, b) >= 0.35 - 1e-6);
        assert!(segment_distance(b, sb, a) >= 0.35 - 1e-6);
    }

    #[test]
    fn a_robot_making_room_is_passed_on_the_right_whatever_the_lean() {
        let (a, b) = ([0.0, 0.0], [0.8, -0.2]);
        let a_goal = [2.0, 0.0];
        let making_room = Neighbour {
            making_room_for: Some(7),
            ..driving(1, b, [0.4, -0.2])
        };
        let sa = pass_on_the_right(&[a[0], a[1], 0.0], a_goal, &[making_room], 0.3, 1.2);
        assert!(turn(a, a_goal, sa) < -0.3, "right: {}", turn(a, a_goal, sa));
    }

    #[test]
    fn followers_crossers_and_parked_robots_are_not_passed() {
        let p = [0.0, 0.0, 0.0];
        let goal = [2.0, 0.0];
        let ahead_same_way = driving(1, [0.6, 0.0], [1.0, 0.0]);
        let crossing = driving(2, [0.8, -0.6], [0.8, -0.2]);
        let parked = driving(3, [0.7, 0.0], [0.7, 0.0]);
        let beside_its_way = driving(4, [1.0, 0.5], [0.4, 0.5]);
        for n in [ahead_same_way, crossing, parked, beside_its_way] {
            assert_eq!(
                pass_on_the_right(&p, goal, std::slice::from_ref(&n), 0.3, 1.2),
                goal,
                "{n:?}"
            );
        }
    }

    #[test]
    fn an_oncoming_robot_beyond_the_target_or_out_of_range_is_not_passed() {
        let p = [0.0, 0.0, 0.0];
        let far = driving(1, [1.6, 0.0], [1.2, 0.0]);
        assert_eq!(
            pass_on_the_right(&p, [2.0, 0.0], &[far], 0.3, 1.2),
            [2.0, 0.0]
        );
        let behind_target = driving(1, [0.9, 0.0], [0.5, 0.0]);
        assert_eq!(
            pass_on_the_right(&p, [0.4, 0.0], &[behind_target], 0.3, 1.2),
            [0.4, 0.0]
        );
    }

    /// A robot on its way from `from` to `goal`, predicted to drive 0.44 m of it over its horizon.
    fn heading_to(id: u32, from: [f64; 2], goal: [f64; 2]) -> Neighbour {
        let d = dist(&from, &goal);
        let f = 0.44 / d;
        let mut n = driving(
            id,
            from,
            [
                from[0] + f * (goal[0] - from[0]),
                from[1] + f * (goal[1] - from[1]),
            ],
        );
        n.goal = Some(goal);
        n
    }

    /// `n` robots on a circle of radius `r`, each bound for the antipode.
    fn circle(n: usize, r: f64) -> Vec<([f64; 2], [f64; 2])> {
        (0..n)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                ([r * a.cos(), r * a.sin()], [-r * a.cos(), -r * a.sin()])
            })
            .collect()
    }

    #[test]
    fn robots_whose_ways_meet_at_a_point_all_turn_right_onto_one_roundabout() {
        let robots = circle(8, 1.2);
        let turns: Vec<f64> = (0..robots.len())
            .map(|i| {
                let (p, goal) = robots[i];
                let others: Vec<Neighbour> = (0..robots.len())
                    .filter(|&j| j != i)
                    .map(|j| heading_to(j as u32, robots[j].0, robots[j].1))
                    .collect();
                let pose = [p[0], p[1], (goal[1] - p[1]).atan2(goal[0] - p[0])];
                let steer =
                    round_the_meeting_point(&pose, goal, &others, 0.25, 1.6, 0.22, &mut None);
                assert!(
                    (dist(&p, &steer) - dist(&p, &goal)).abs() < 1e-9,
                    "only the direction"
                );
                // Along the right tangent of a disc round the centre that seven robots circle
                // `d_min` + 5 cm apart: six ways cross ours there, the antipode's runs along it
                // (keep-right passes that one).
                let radius = 7.0 * 0.30 / std::f64::consts::TAU;
                assert!((segment_distance(p, steer, [0.0, 0.0]) - radius).abs() < 1e-6);
                turn(p, goal, steer)
            })
            .collect();
        // Every robot turns right, by the same angle: they circle it counter-clockwise.
        assert!(
            turns.iter().all(|t| (t - turns[0]).abs() < 1e-9),
            "{turns:?}"
        );
        assert!(turns[0] < -0.25 && turns[0] > -FRAC_PI_2, "{turns:?}");
    }

    #[test]
    fn fewer_ways_or_ways_met_at_different_times_are_no_roundabout() {
        let pose = [-1.0, 0.0, 0.0];
        let goal = [1.0, 0.0];
        let from_below = heading_to(1, [0.0, -1.0], [0.0, 1.0]);
        let from_above = heading_to(2, [0.0, 1.0], [0.0, -1.0]);
        let diagonal = heading_to(3, [0.7, -0.7], [-0.7, 0.7]);
        let three = [from_below.clone(), from_above.clone(), diagonal.clone()];
        // Three ways crossing ours at the centre: four robots meet, a roundabout.
        let steer = round_the_meeting_point(&pose, goal, &three, 0.25, 1.6, 0.22, &mut None);
        assert!(turn([-1.0, 0.0], goal, steer) < -0.2, "{steer:?}");
        // Two: left to the rows and keep-right.
        let two = [from_below.clone(), from_above.clone()];
        assert_eq!(
            round_the_meeting_point(&pose, goal, &two, 0.25, 1.6, 0.22, &mut None),
            goal
        );
        // One of the three gets there 1 m later than we do: it has not met us.
        let late = heading_to(2, [0.0, 2.0], [0.0, -1.0]);
        let with_late = [from_below.clone(), late, diagonal.clone()];
        assert_eq!(
            round_the_meeting_point(&pose, goal, &with_late, 0.25, 1.6, 0.22, &mut None),
            goal
        );
        // A meeting beyond `range`, or behind our target, is not ours yet.
        assert_eq!(
            round_the_meeting_point(&pose, goal, &three, 0.25, 0.8, 0.22, &mut None),
            goal
        );
        assert_eq!(
            round_the_meeting_point(&pose, [-0.5, 0.0], &three, 0.25, 1.6, 0.22, &mut None),
            [-0.5, 0.0]
        );
        // Parked robots have no way.
        let mut parked = from_above.clone();
        parked.heading_for = None;
        let with_parked = [from_below, parked, diagonal];
        assert_eq!(
            round_the_meeting_point(&pose, goal, &with_parked, 0.25, 1.6, 0.22, &mut None),
            goal
        );
    }

    #[test]
    fn a_goal_at_the_meeting_point_is_driven_straight_to() {
        let pose = [-1.0, 0.0, 0.0];
        let goal = [0.05, 0.0];
        let three = [
            heading_to(1, [0.0, -1.0], [0.0, 1.0]),
            heading_to(2, [0.0, 1.0], [0.0, -1.0]),
            heading_to(3, [0.7, -0.7], [-0.7, 0.7]),
        ];
        assert_eq!(
            round_the_meeting_point(&pose, goal, &three, 0.25, 1.6, 0.22, &mut None),
            goal
        );
    }

    /// The argument of [`round_the_meeting_point`] for a symmetric circle: robots that drive
    /// straight for their targets (the roundabout, then keep-right, as the supervisor composes
    /// them) at a common speed, each holding its roundabout, never come nearer each other than
    /// `d_min` and are all home within `(2 r + π R) / v`. (Four robots meet no roundabout: two
    /// ways cross ours, one runs along it.)
    #[test]
    fn a_symmetric_circle_that_follows_its_targets_keeps_apart_and_arrives() {
        let (v, dt, d_min, range) = (0.22, 0.1, 0.25, 1.6);
        for n in [5, 6, 7, 8, 12, 16, 24, 32] {
            let r = (0.55 * n as f64 / std::f64::consts::TAU).max(1.2);
            let robots = circle(n, r);
            let goals: Vec<[f64; 2]> = robots.iter().map(|x| x.1).collect();
            let mut at: Vec<[f64; 2]> = robots.iter().map(|x| x.0).collect();
            let mut velocity: Vec<[f64; 2]> = vec![[0.0, 0.0]; n];
            let mut held: Vec<Option<Roundabout>> = vec![None; n];
            let radius = ((n - 1) as f64 * (d_min + 0.05) / std::f64::consts::TAU).max(0.30);
            let limit = (2.0 * r + PI * radius) / v + 1.0;
            let (mut closest, mut t) = (f64::INFINITY, 0.0);
            while (0..n).any(|i| dist(&at[i], &goals[i]) > 1e-9) {
                assert!(t <= limit, "{n} robots: not home after {t:.1} s");
                let seen = |j: usize| {
                    let home = dist(&at[j], &goals[j]) < 1e-9;
                    let poses = (0..=20)
                        .map(|k| {
                            let f = k as f64 * dt;
                            let h = velocity[j][1].atan2(velocity[j][0]);
                            [
                                at[j][0] + f * velocity[j][0],
                                at[j][1] + f * velocity[j][1],
                                h,
                            ]
                        })
                        .collect();
                    Neighbour {
                        id: j as u32,
                        poses,
                        heading_for: (!home).then_some(goals[j]),
                        goal: (!home).then_some(goals[j]),
                        parked: home,
                        ..Default::default()
                    }
                };
                let next: Vec<[f64; 2]> = (0..n)
                    .map(|i| {
                        let others: Vec<Neighbour> = (0..n).filter(|&j| j != i).map(seen).collect();
                        let (p, g) = (at[i], goals[i]);
                        let pose = [p[0], p[1], (g[1] - p[1]).atan2(g[0] - p[0])];
                        let steer = round_the_meeting_point(
                            &pose,
                            g,
                            &others,
                            d_min,
                            range,
                            v,
                            &mut held[i],
                        );
                        let steer = pass_on_the_right(&pose, steer, &others, d_min, range);
                        let (d, step) = (dist(&p, &steer), v * dt);
                        if steer == g && d <= step {
                            g
                        } else {
                            [
                                p[0] + step * (steer[0] - p[0]) / d,
                                p[1] + step * (steer[1] - p[1]) / d,
                            ]
                        }
                    })
                    .collect();
                for i in 0..n {
                    velocity[i] = [(next[i][0] - at[i][0]) / dt, (next[i][1] - at[i][1]) / dt];
                }
                at = next;
                for i in 0..n {
                    for j in i + 1..n {
                        closest = closest.min(dist(&at[i], &at[j]));
                    }
                }
                t += dt;
            }
            println!(
                "{n} robots: home in {t:.1} s (bound {:.1} s), closest {closest:.3} m",
                2.0 * r / v
            );
            assert!(closest >= d_min, "{n} robots: {closest} m apart");
        }
    }
}
