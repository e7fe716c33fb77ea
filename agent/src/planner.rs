//! Goal planning around robots that stand still: the MPC's cost pulls towards its target in a
//! straight line, and a row of parked robots (arrived at their goals, idle, or stopped in a jam)
//! between the robot and its goal is a local minimum no horizon of 2 s sees past — measured: in
//! random scenes robots pressed against a parked neighbour by a wall, or against two parked
//! neighbours 0.52 m apart, for the rest of the run. The planner gives the MPC a target it can
//! reach in a straight line: the goal itself when the segment to it is clear, else the farthest
//! visible point of a grid A* path around the standing robots (discs of `d_min + clearance`) and
//! inside the arena. Moving robots are left to the MPC's rows; safety never depends on this
//! module (every plan still passes the safety filter).

use crate::controller::Neighbour;
use common::messages::Pose;
use common::model::dist;
use common::scenario::Arena;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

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

/// Robots that stand still over the whole prediction: the obstacles the planner routes around.
pub fn standing(neighbours: &[Neighbour]) -> Vec<[f64; 2]> {
    neighbours
        .iter()
        .filter(|n| is_standing(n))
        .map(|n| [n.poses[0][0], n.poses[0][1]])
        .collect()
}

fn segment_distance(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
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

/// The point to steer for: `goal` if the way there is clear of standing robots, else the
/// farthest point of an A* path around them that is in a straight line from `pose`. `None` when
/// there is no way at all (the goal itself is enclosed): then the caller steers for the goal.
pub fn target(
    pose: &Pose,
    goal: [f64; 2],
    obstacles: &[[f64; 2]],
    arena: &Arena,
    robot_radius: f64,
    d_min: f64,
) -> Option<[f64; 2]> {
    // With room to spare if there is a way like that, else through gaps just wide enough.
    [d_min + CLEARANCE, d_min + 0.01]
        .into_iter()
        .find_map(|radius| plan(pose, goal, obstacles, arena, robot_radius, radius))
}

fn plan(
    pose: &Pose,
    goal: [f64; 2],
    obstacles: &[[f64; 2]],
    arena: &Arena,
    robot_radius: f64,
    radius: f64,
) -> Option<[f64; 2]> {
    let start = [pose[0], pose[1]];
    // Standing robots on the goal itself are a blocked goal, not something to plan around.
    let obstacles: Vec<[f64; 2]> = obstacles
        .iter()
        .copied()
        .filter(|o| dist(o, &goal) >= radius)
        .collect();
    if clear(start, goal, &obstacles, radius) {
        return Some(goal);
    }
    let lo = [
        (arena.min[0] + robot_radius).max(start[0].min(goal[0]) - WINDOW),
        (arena.min[1] + robot_radius).max(start[1].min(goal[1]) - WINDOW),
    ];
    let hi = [
        (arena.max[0] - robot_radius).min(start[0].max(goal[0]) + WINDOW),
        (arena.max[1] - robot_radius).min(start[1].max(goal[1]) + WINDOW),
    ];
    let obstacles: Vec<[f64; 2]> = obstacles
        .into_iter()
        .filter(|o| {
            o[0] > lo[0] - radius
                && o[0] < hi[0] + radius
                && o[1] > lo[1] - radius
                && o[1] < hi[1] + radius
        })
        .collect();
    let nx = (((hi[0] - lo[0]) / CELL).ceil() as usize + 1).max(2);
    let ny = (((hi[1] - lo[1]) / CELL).ceil() as usize + 1).max(2);
    let centre = |c: usize| {
        [
            lo[0] + (c % nx) as f64 * CELL,
            lo[1] + (c / nx) as f64 * CELL,
        ]
    };
    let cell_of = |p: [f64; 2]| {
        let i = (((p[0] - lo[0]) / CELL).round().max(0.0) as usize).min(nx - 1);
        let j = (((p[1] - lo[1]) / CELL).round().max(0.0) as usize).min(ny - 1);
        j * nx + i
    };
    let blocked: Vec<bool> = (0..nx * ny)
        .map(|c| {
            let p = centre(c);
            obstacles.iter().any(|o| dist(&p, o) < radius)
        })
        .collect();
    let (s, g) = (cell_of(start), cell_of(goal));
    let h = |c: usize| dist(&centre(c), &centre(g));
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
        for (di, dj) in [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
        ] {
            let (a, b) = (i + di, j + dj);
            if a < 0 || b < 0 || a >= nx as i64 || b >= ny as i64 {
                continue;
            }
            let next = b as usize * nx + a as usize;
            // Leaving a blocked cell is allowed (the robot may start inside a disc), entering
            // one is not, except the goal's.
            if blocked[next] && next != g {
                continue;
            }
            let step = if di != 0 && dj != 0 {
                std::f64::consts::SQRT_2 * CELL
            } else {
                CELL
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
    // The farthest path point in a straight line from the robot.
    let mut best = centre(path[path.len().min(2) - 1]);
    for &c in path.iter().skip(1) {
        let p = centre(c);
        if clear(start, p, &obstacles, radius) {
            best = p;
        } else {
            break;
        }
    }
    Some(if path.last() == Some(&g) && best == centre(g) {
        goal
    } else {
        best
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const ARENA: Arena = Arena {
        min: [0.0, 0.0],
        max: [2.0, 2.0],
    };

    #[test]
    fn a_clear_way_is_the_goal_itself() {
        let t = target(
            &[0.3, 0.3, 0.0],
            [1.7, 1.7],
            &[[1.7, 0.3]],
            &ARENA,
            0.105,
            0.3,
        );
        assert_eq!(t, Some([1.7, 1.7]));
    }

    #[test]
    fn a_wall_of_parked_robots_is_walked_around() {
        // Two robots 0.52 m apart straight between start and goal: the gap is too narrow.
        let obstacles = [[1.0, 0.75], [1.0, 1.27]];
        let t = target(&[0.4, 1.0, 0.0], [1.6, 1.0], &obstacles, &ARENA, 0.105, 0.3).unwrap();
        assert_ne!(t, [1.6, 1.0]);
        assert!(clear([0.4, 1.0], t, &obstacles, 0.36), "{t:?}");
        // It leads above or below the pair, not through the gap.
        assert!(
            t[1] > 1.27 + 0.2 || t[1] < 0.75 - 0.2 || t[0] < 1.0 - 0.2,
            "{t:?}"
        );
    }
}
