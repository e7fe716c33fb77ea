//! The ORCA baseline of `fleet bench`: the RVO2 algorithm (the `dodgy_2d` crate), on exactly the
//! scenario's starts and goals. **Holonomic discs**, not unicycles: radius = the scenario's robot
//! radius (or the bench's `--orca-radius`, e.g. `d_min / 2` to keep our spacing), speed ≤ `v_max`,
//! no heading, and no arena walls unless asked for (`--orca-walls`: the arena's boundary as an
//! RVO2 obstacle that keeps the discs in, as our robots are kept in). Without the walls a disc
//! may pass outside the arena where our robots may not; [`OrcaRun::outside_m`] says how far.
//! Scored like our runs (d_safe pairs, contacts, arrival within the goal tolerance, makespan), so
//! the two columns compare.
//!
//! Each disc follows its route (waypoints passed within `MpcSettings::waypoint_pass_radius`, as
//! our robots pass them). Each tick every disc computes its velocity from everyone's current position and velocity
//! (neighbours within 2.5 m, time horizon 2 s), then all move. The preferred velocity points at
//! the goal at `v_max` (slower in the last step) and is nudged by 0.01 m/s to its left, as is
//! usual with RVO2: without it, symmetric swaps stall (velocity obstacles cancel exactly).

use common::model::{dist, route_length};
use common::scenario::Arena;
use common::{MpcSettings, Scenario};
use dodgy_2d::{Agent, AvoidanceOptions, Obstacle, Vec2};
use std::borrow::Cow;
use std::collections::BTreeSet;

/// The outcome of one ORCA run, in the bench's terms.
#[derive(Debug, Clone)]
pub struct OrcaRun {
    pub arrived: usize,
    pub agents: usize,
    /// Distinct pairs that came closer than d_safe.
    pub collisions: usize,
    /// Distinct pairs that came closer than two footprint radii (physical contact).
    pub contacts: usize,
    pub min_distance: f64,
    /// Time the last robot arrived (the run's length if some never did).
    pub makespan_s: f64,
    /// Driven path over the straight route (start through every waypoint), summed over robots.
    pub path_ratio: f64,
    /// How far past the arena's walls a disc's edge went, at most (0: every disc stayed inside,
    /// as our robots must).
    pub outside_m: f64,
}

/// Runs ORCA on `scenario` until every disc is home or `max_time`, with discs of `radius` (the
/// scoring — d_safe, contact at two footprint radii — is the scenario's whatever the radius),
/// inside the arena's walls if `walls`.
pub fn run(scenario: &Scenario, radius: f64, walls: bool) -> OrcaRun {
    let s = &scenario.controller;
    let dt = scenario.dt;
    let n = scenario.agents.len();
    // Each disc follows its route as our robots do: an intermediate waypoint is passed within
    // `waypoint_pass_radius`, and arrival is scored at the last one.
    // An idle robot holds its start, and counts as home wherever it is pushed, as the world
    // scores it.
    let idle: Vec<bool> = scenario.agents.iter().map(|a| a.route.is_empty()).collect();
    let routes: Vec<Vec<[f64; 2]>> = scenario
        .agents
        .iter()
        .map(|a| match a.route.is_empty() {
            true => vec![[a.start[0], a.start[1]]],
            false => a.route.clone(),
        })
        .collect();
    let mut leg = vec![0usize; n];
    let mut pos: Vec<[f64; 2]> = scenario
        .agents
        .iter()
        .map(|a| [a.start[0], a.start[1]])
        .collect();
    let mut vel = vec![[0.0f64; 2]; n];
    let mut path = vec![0.0; n];
    let straight: f64 = (0..n).map(|i| route_length(&pos[i], &routes[i])).sum();
    let mut arrived_at: Vec<Option<f64>> = vec![None; n];
    let mut closeness = Closeness::default();
    let mut outside_m = 0.0f64;
    let boundary = walls.then(|| arena_walls(&scenario.arena));
    let max_ticks = scenario.max_ticks();
    let mut tick = 0;
    while tick < max_ticks {
        for i in 0..n {
            while leg[i] + 1 < routes[i].len()
                && dist(&pos[i], &routes[i][leg[i]]) <= s.waypoint_pass_radius()
            {
                leg[i] += 1;
            }
        }
        let targets: Vec<[f64; 2]> = (0..n).map(|i| routes[i][leg[i]]).collect();
        vel = avoiding_velocities(&pos, &vel, &targets, radius, boundary.as_ref(), s, dt);
        for i in 0..n {
            let mut p = [pos[i][0] + vel[i][0] * dt, pos[i][1] + vel[i][1] * dt];
            if walls {
                // RVO2's obstacle lines give way where they conflict with the discs' (measured:
                // 5 cm through a hallway's wall in `scenarios/invented-3/hallway_swap6`), so
                // the walls also stop a disc, as a real wall would.
                p = inside_the_walls(&scenario.arena, p, radius);
                vel[i] = [(p[0] - pos[i][0]) / dt, (p[1] - pos[i][1]) / dt];
            }
            path[i] += dist(&pos[i], &p);
            pos[i] = p;
            outside_m = outside_m.max(past_the_walls(&scenario.arena, p, radius));
        }
        tick += 1;
        closeness.record(&pos, scenario.d_safe, 2.0 * scenario.robot_radius);
        let t = tick as f64 * dt;
        let mut all = true;
        for i in 0..n {
            let home = idle[i]
                || (leg[i] + 1 == routes[i].len()
                    && dist(&pos[i], &routes[i][leg[i]]) <= s.goal_tolerance);
            match (home, arrived_at[i]) {
                (true, None) => arrived_at[i] = Some(t),
                (false, Some(_)) => arrived_at[i] = None,
                _ => {}
            }
            all &= home;
        }
        if all {
            break;
        }
    }
    let arrived = arrived_at.iter().filter(|a| a.is_some()).count();
    let end = tick as f64 * dt;
    let makespan_s = if arrived == n {
        arrived_at.iter().flatten().cloned().fold(0.0, f64::max)
    } else {
        end
    };
    OrcaRun {
        arrived,
        agents: n,
        collisions: closeness.collisions.len(),
        contacts: closeness.contacts.len(),
        min_distance: closeness.min_distance,
        makespan_s,
        path_ratio: if straight > 0.0 {
            path.iter().sum::<f64>() / straight
        } else {
            1.0
        },
        outside_m,
    }
}

/// The arena's boundary as one RVO2 obstacle, its corners clockwise: dodgy_2d (as RVO2) keeps
/// agents out of the left side of each edge, so a clockwise loop keeps them inside it.
fn arena_walls(arena: &Arena) -> Obstacle {
    let [x0, y0] = arena.min.map(|v| v as f32);
    let [x1, y1] = arena.max.map(|v| v as f32);
    Obstacle::Closed {
        vertices: vec![
            Vec2::new(x0, y0),
            Vec2::new(x0, y1),
            Vec2::new(x1, y1),
            Vec2::new(x1, y0),
        ],
    }
}

/// `p` moved into the arena shrunk by `radius` (where a disc touching a wall has its centre).
fn inside_the_walls(arena: &Arena, p: [f64; 2], radius: f64) -> [f64; 2] {
    std::array::from_fn(|k| {
        let (lo, hi) = (arena.min[k] + radius, arena.max[k] - radius);
        if lo <= hi {
            p[k].clamp(lo, hi)
        } else {
            p[k]
        }
    })
}

/// How far a disc of `radius` at `p` reaches past the arena's walls (0 inside).
fn past_the_walls(arena: &Arena, p: [f64; 2], radius: f64) -> f64 {
    (0..2)
        .map(|k| (arena.min[k] - (p[k] - radius)).max(p[k] + radius - arena.max[k]))
        .fold(0.0, f64::max)
}

/// Pairs closer than `d_safe` and than contact, and the closest distance, over a run.
struct Closeness {
    collisions: BTreeSet<(usize, usize)>,
    contacts: BTreeSet<(usize, usize)>,
    min_distance: f64,
}

impl Default for Closeness {
    fn default() -> Self {
        Closeness {
            collisions: BTreeSet::new(),
            contacts: BTreeSet::new(),
            min_distance: f64::INFINITY,
        }
    }
}

impl Closeness {
    fn record(&mut self, pos: &[[f64; 2]], d_safe: f64, contact: f64) {
        for i in 0..pos.len() {
            for j in i + 1..pos.len() {
                let d = dist(&pos[i], &pos[j]);
                self.min_distance = self.min_distance.min(d);
                if d < d_safe {
                    self.collisions.insert((i, j));
                }
                if d < contact {
                    self.contacts.insert((i, j));
                }
            }
        }
    }
}

/// One ORCA step for every disc: the preferred velocity (straight to its waypoint at up to
/// `v_max`, slowing to land on it, nudged 1 cm/s to the left to break exact symmetry) made
/// collision-free against the discs within 2.5 m, as RVO2 does.
fn avoiding_velocities(
    pos: &[[f64; 2]],
    vel: &[[f64; 2]],
    goals: &[[f64; 2]],
    radius: f64,
    walls: Option<&Obstacle>,
    s: &MpcSettings,
    dt: f64,
) -> Vec<[f64; 2]> {
    let obstacles: Vec<Cow<Obstacle>> = walls.into_iter().map(Cow::Borrowed).collect();
    let options = AvoidanceOptions {
        obstacle_margin: 0.0,
        time_horizon: 2.0,
        obstacle_time_horizon: 2.0,
    };
    let agents: Vec<Agent> = pos
        .iter()
        .zip(vel)
        .map(|(p, v)| Agent {
            position: Vec2::new(p[0] as f32, p[1] as f32),
            velocity: Vec2::new(v[0] as f32, v[1] as f32),
            radius: radius as f32,
            avoidance_responsibility: 1.0,
        })
        .collect();
    (0..pos.len())
        .map(|i| {
            let to_goal = [goals[i][0] - pos[i][0], goals[i][1] - pos[i][1]];
            let d = to_goal[0].hypot(to_goal[1]);
            let speed = s.v_max.min(d / dt);
            let mut pref = if d > 1e-9 {
                [to_goal[0] / d * speed, to_goal[1] / d * speed]
            } else {
                [0.0, 0.0]
            };
            if d > s.goal_tolerance {
                pref[0] += -0.01 * to_goal[1] / d;
                pref[1] += 0.01 * to_goal[0] / d;
            }
            let neighbours: Vec<Cow<Agent>> = (0..pos.len())
                .filter(|&j| j != i && dist(&pos[i], &pos[j]) < 2.5)
                .map(|j| Cow::Borrowed(&agents[j]))
                .collect();
            let v = agents[i].compute_avoiding_velocity(
                &neighbours,
                &obstacles,
                Vec2::new(pref[0] as f32, pref[1] as f32),
                s.v_max as f32,
                dt as f32,
                &options,
            );
            [v.x as f64, v.y as f64]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two discs swapping head on: ORCA keeps them about two radii apart, so the radius is what
    /// sets the spacing the baseline keeps (`--orca-radius`).
    #[test]
    fn the_disc_radius_sets_the_spacing_orca_keeps() {
        let scenario = Scenario::parse(
            r#"
            name = "swap"
            arena = { min = [-2.0, -2.0], max = [2.0, 2.0] }
            [[agents]]
            id = 0
            start = [-1.0, 0.0, 0.0]
            goal = [1.0, 0.0]
            [[agents]]
            id = 1
            start = [1.0, 0.0, 3.14159]
            goal = [-1.0, 0.0]
            "#,
            "swap.toml",
            "swap",
        )
        .unwrap();
        let footprint = run(&scenario, scenario.robot_radius, false);
        let wider = run(&scenario, 0.125, false);
        for r in [&footprint, &wider] {
            assert_eq!(r.arrived, 2, "{r:?}");
        }
        assert!(footprint.min_distance < 0.24, "{footprint:?}");
        assert!(wider.min_distance > 0.245, "{wider:?}");
        assert!(wider.min_distance > footprint.min_distance + 0.03);
    }

    /// Six discs swapping ends in a 1 m hallway, three rows each way (the hand-made scene where
    /// ORCA went furthest outside the arena): without walls they leave it, with `walls` they
    /// stay inside and still arrive.
    #[test]
    fn the_walls_keep_orca_in_the_arena() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../scenarios/invented-3/hallway_swap6.toml");
        let scenario = Scenario::load(&path).unwrap();
        let open = run(&scenario, scenario.robot_radius, false);
        let walled = run(&scenario, scenario.robot_radius, true);
        assert!(open.outside_m > 0.03, "{open:?}");
        assert!(walled.outside_m < 1e-9, "{walled:?}");
        assert_eq!(
            (open.arrived, walled.arrived),
            (6, 6),
            "{open:?}\n{walled:?}"
        );
    }
}
