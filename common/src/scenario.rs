//! Scenarios in two layers (as ripgrep does with arguments): the raw [`ScenarioFile`] exactly as
//! TOML spells it, and the validated [`Scenario`] the rest of the code uses. Every error names the
//! file, the field and the problem.
//!
//! ```toml
//! name = "crossing2"
//! dt = 0.1            # s
//! max_time = 60.0     # s
//! d_safe = 0.2        # m, scoring threshold
//! arena = { min = [-2.5, -2.5], max = [2.5, 2.5] }
//! [controller]        # any MpcSettings field
//! collision = "hyperplane"
//! [[agents]]
//! id = 0
//! start = [-1.5, -1.5, 0.785]
//! goal = [1.5, 1.5]            # or: waypoints = [[0, 0], [1.5, 1.5]]; neither: idle
//! [circle]                     # generator: antipodal swap on a circle
//! n = 8
//! radius = 1.8
//! [random]                     # generator: random starts and goals
//! n = 10
//! seed = 7
//! ```

use crate::config::MpcSettings;
use crate::model::wrap_angle;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::Path;

/// TurtleBot3 Burger footprint radius (m).
pub const ROBOT_RADIUS: f64 = 0.105;

/// The most robots a generator (`[circle]`, `[random]`, `fleet bench`) makes in one scene: a bound
/// on what one bad number can ask for.
pub const MAX_GENERATED: usize = 1000;

/// The raw file: everything optional, so that a missing field gets our message, not serde's.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: Option<String>,
    pub dt: Option<f64>,
    pub max_time: Option<f64>,
    pub d_safe: Option<f64>,
    pub arena: Option<ArenaFile>,
    pub controller: Option<toml::Table>,
    #[serde(default)]
    pub agents: Vec<AgentFile>,
    pub circle: Option<CircleGen>,
    pub random: Option<RandomGen>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArenaFile {
    pub min: Option<[f64; 2]>,
    pub max: Option<[f64; 2]>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentFile {
    pub id: Option<u32>,
    pub start: Option<Vec<f64>>,
    pub goal: Option<Vec<f64>>,
    pub waypoints: Option<Vec<Vec<f64>>>,
}

/// `n` robots on a circle of `radius` around `center`, each sent to the antipodal point.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CircleGen {
    pub n: usize,
    pub radius: f64,
    #[serde(default)]
    pub center: [f64; 2],
    /// Angle of robot 0, degrees.
    #[serde(default)]
    pub phase_deg: f64,
}

/// `n` robots with random starts and goals inside the arena (less `margin`), at least
/// `min_separation` apart among starts and among goals. Same seed, same scenario.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomGen {
    pub n: usize,
    pub seed: u64,
    #[serde(default = "default_min_sep")]
    pub min_separation: f64,
    #[serde(default = "default_margin")]
    pub margin: f64,
}

fn default_min_sep() -> f64 {
    0.6
}
fn default_margin() -> f64 {
    0.3
}

/// Axis-aligned arena.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Arena {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Arena {
    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.min[0] && p[0] <= self.max[0] && p[1] >= self.min[1] && p[1] <= self.max[1]
    }
}

/// One robot of a validated scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSpec {
    pub id: u32,
    pub start: [f64; 3],
    /// Waypoints in order; the last is the final goal. Empty: the robot is idle (holds its
    /// start) until an operator sends it a goal.
    pub route: Vec<[f64; 2]>,
}

/// A validated scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    pub name: String,
    pub dt: f64,
    pub max_time: f64,
    pub d_safe: f64,
    pub arena: Arena,
    pub robot_radius: f64,
    pub controller: MpcSettings,
    /// Sorted by id.
    pub agents: Vec<AgentSpec>,
}

/// What is wrong with a scenario, and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}: {field}: {problem}")]
pub struct ScenarioError {
    pub file: String,
    pub field: String,
    pub problem: String,
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError {
            file: file.clone(),
            field: "(file)".into(),
            problem: format!("cannot read: {e}"),
        })?;
        let default_name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "scenario".into());
        Scenario::parse(&text, &file, &default_name)
    }

    /// Parses and validates scenario text; `file` is only used in messages.
    pub fn parse(text: &str, file: &str, default_name: &str) -> Result<Scenario, ScenarioError> {
        let raw: ScenarioFile = toml::from_str(text).map_err(|e| {
            let msg = e.message().to_string();
            // toml names the unknown or mistyped key in its message; keep its span as a line.
            let line = e
                .span()
                .map(|s| {
                    format!(
                        "line {}",
                        text[..s.start.min(text.len())].lines().count().max(1)
                    )
                })
                .unwrap_or_else(|| "(syntax)".into());
            ScenarioError {
                file: file.into(),
                field: line,
                problem: msg,
            }
        })?;
        raw.validate(file, default_name)
    }

    /// Checks an already built scenario that arrived from elsewhere (`sim/scenario`, from a
    /// peer) as a file is checked: times, arena, the controller's settings (`horizon = 0` would
    /// panic the controller), robots and their placement. `from` is only used in messages.
    pub fn check(&self, from: &str) -> Result<(), ScenarioError> {
        let e = Errors { file: from };
        let raw = ScenarioFile {
            dt: Some(self.dt),
            max_time: Some(self.max_time),
            d_safe: Some(self.d_safe),
            arena: Some(ArenaFile {
                min: Some(self.arena.min),
                max: Some(self.arena.max),
            }),
            ..ScenarioFile::default()
        };
        let (dt, _, d_safe) = raw.timing(&e)?;
        let arena = raw.checked_arena(&e)?;
        self.controller
            .validate_with_dt(dt)
            .map_err(|x| e.at(&format!("controller.{}", x.field), x.problem))?;
        check_margin(&self.controller, dt, d_safe, &e)?;
        if !self.robot_radius.is_finite() || self.robot_radius <= 0.0 {
            return Err(e.at("robot_radius", "must be a finite number > 0"));
        }
        let placed: Vec<(String, AgentSpec)> = self
            .agents
            .iter()
            .map(|a| (format!("agents[id {}]", a.id), a.clone()))
            .collect();
        if let Some((place, _)) = placed.iter().find(|(_, a)| {
            a.start.iter().any(|v| !v.is_finite())
                || a.route.iter().flatten().any(|v| !v.is_finite())
        }) {
            return Err(e.at(place, "coordinates must be finite"));
        }
        check_placement(
            &placed,
            &arena,
            d_safe,
            self.controller.d_min,
            self.robot_radius,
            &e,
        )
    }

    pub fn agent(&self, id: u32) -> Option<&AgentSpec> {
        self.agents.iter().find(|a| a.id == id)
    }

    pub fn ids(&self) -> Vec<u32> {
        self.agents.iter().map(|a| a.id).collect()
    }

    /// Number of ticks the run may last.
    pub fn max_ticks(&self) -> u64 {
        (self.max_time / self.dt).round() as u64
    }
}

impl ScenarioFile {
    /// The high layer: checks every field and builds the [`Scenario`].
    pub fn validate(self, file: &str, default_name: &str) -> Result<Scenario, ScenarioError> {
        let e = Errors { file };
        let (dt, max_time, d_safe) = self.timing(&e)?;
        let arena = self.checked_arena(&e)?;
        let controller = self.checked_controller(&e, dt)?;
        let mut agents = self.listed_agents(&e)?;
        // u64: a listed id of u32::MAX leaves no id for generated robots, an error, not a wrap.
        let mut next_id = agents
            .iter()
            .map(|(_, a)| u64::from(a.id) + 1)
            .max()
            .unwrap_or(0);
        if let Some(c) = &self.circle {
            let circle = circle_agents(c, &mut next_id, &e)?;
            agents.extend(circle);
        }
        if let Some(r) = &self.random {
            let random = random_agents(r, &arena, &agents, &mut next_id, &e)?;
            agents.extend(random);
        }
        check_margin(&controller, dt, d_safe, &e)?;
        check_placement(&agents, &arena, d_safe, controller.d_min, ROBOT_RADIUS, &e)?;
        let mut agents: Vec<AgentSpec> = agents.into_iter().map(|(_, a)| a).collect();
        agents.sort_by_key(|a| a.id);
        Ok(Scenario {
            name: self.name.unwrap_or_else(|| default_name.to_string()),
            dt,
            max_time,
            d_safe,
            arena,
            robot_radius: ROBOT_RADIUS,
            controller,
            agents,
        })
    }

    /// `dt`, `max_time`, `d_safe`: finite and positive (defaults 0.1 s, 60 s, 0.2 m).
    fn timing(&self, e: &Errors) -> Result<(f64, f64, f64), ScenarioError> {
        let positive = |field: &str, v: Option<f64>, default: f64| {
            let v = v.unwrap_or(default);
            if !v.is_finite() || v <= 0.0 {
                return Err(e.at(field, format!("must be a finite number > 0, got {v}")));
            }
            Ok(v)
        };
        let dt = positive("dt", self.dt, 0.1)?;
        let max_time = positive("max_time", self.max_time, 60.0)?;
        let d_safe = positive("d_safe", self.d_safe, 0.2)?;
        if max_time / dt > 1e7 {
            return Err(e.at("max_time", "more than 10^7 ticks"));
        }
        Ok((dt, max_time, d_safe))
    }

    /// The arena: present, finite, `min` below `max`.
    fn checked_arena(&self, e: &Errors) -> Result<Arena, ScenarioError> {
        let raw = self.arena.as_ref().ok_or_else(|| {
            e.at(
                "arena",
                "missing (need arena = { min = [x, y], max = [x, y] })",
            )
        })?;
        let min = raw.min.ok_or_else(|| e.at("arena.min", "missing"))?;
        let max = raw.max.ok_or_else(|| e.at("arena.max", "missing"))?;
        if min.iter().chain(max.iter()).any(|v| !v.is_finite()) {
            return Err(e.at("arena", "coordinates must be finite"));
        }
        if min[0] >= max[0] || min[1] >= max[1] {
            return Err(e.at("arena", format!("min {min:?} must be below max {max:?}")));
        }
        Ok(Arena { min, max })
    }

    /// The defaults with the scenario's `[controller]` table laid over them, field by field
    /// (an unknown key is an error), validated.
    fn checked_controller(&self, e: &Errors, dt: f64) -> Result<MpcSettings, ScenarioError> {
        let mut controller = MpcSettings::default();
        if let Some(table) = &self.controller {
            let mut base = toml::Table::try_from(&controller).expect("settings serialise");
            for (k, v) in table {
                if !base.contains_key(k) {
                    return Err(e.at(&format!("controller.{k}"), "unknown setting"));
                }
                base.insert(k.clone(), v.clone());
            }
            controller = toml::Value::Table(base)
                .try_into()
                .map_err(|x: toml::de::Error| e.at("controller", x.message()))?;
        }
        controller
            .validate_with_dt(dt)
            .map_err(|x| e.at(&format!("controller.{}", x.field), x.problem))?;
        Ok(controller)
    }

    /// The `[[agents]]` as written, each with the place it was declared (for messages).
    fn listed_agents(&self, e: &Errors) -> Result<Vec<(String, AgentSpec)>, ScenarioError> {
        let mut agents = Vec::new();
        for (i, a) in self.agents.iter().enumerate() {
            let f = |name: &str| format!("agents[{i}].{name}");
            let id = a.id.unwrap_or(i as u32);
            let start = a
                .start
                .as_ref()
                .ok_or_else(|| e.at(&f("start"), "missing (need [x, y, theta])"))?;
            let start = point3(start).ok_or_else(|| {
                e.at(
                    &f("start"),
                    format!("need three finite numbers [x, y, theta], got {start:?}"),
                )
            })?;
            let route = match (&a.goal, &a.waypoints) {
                (Some(_), Some(_)) => {
                    return Err(e.at(&f("goal"), "give either goal or waypoints, not both"))
                }
                // No goal: the robot holds its start until an operator sends one.
                (None, None) => vec![],
                (Some(g), None) => vec![point2(g).ok_or_else(|| {
                    e.at(
                        &f("goal"),
                        format!("need two finite numbers [x, y], got {g:?}"),
                    )
                })?],
                (None, Some(w)) => {
                    if w.is_empty() {
                        return Err(e.at(&f("waypoints"), "empty route"));
                    }
                    w.iter()
                        .enumerate()
                        .map(|(k, p)| {
                            point2(p).ok_or_else(|| {
                                e.at(
                                    &format!("agents[{i}].waypoints[{k}]"),
                                    format!("need two finite numbers [x, y], got {p:?}"),
                                )
                            })
                        })
                        .collect::<Result<Vec<_>, _>>()?
                }
            };
            agents.push((f(""), AgentSpec { id, start, route }));
        }
        Ok(agents)
    }
}

/// Builds errors that name the scenario's file.
struct Errors<'a> {
    file: &'a str,
}

impl Errors<'_> {
    fn at(&self, field: &str, problem: impl Into<String>) -> ScenarioError {
        ScenarioError {
            file: self.file.into(),
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// The next free id for a generated robot (one above every id before it), or an error where the
/// ids would run past `u32::MAX`.
fn take_id(next_id: &mut u64, field: &str, e: &Errors) -> Result<u32, ScenarioError> {
    let id = u32::try_from(*next_id).map_err(|_| {
        e.at(
            field,
            format!(
                "no id left for a generated robot: ids run past {}",
                u32::MAX
            ),
        )
    })?;
    *next_id += 1;
    Ok(id)
}

/// `[circle]`: `n` robots evenly on a circle, each going to the antipodal point.
fn circle_agents(
    c: &CircleGen,
    next_id: &mut u64,
    e: &Errors,
) -> Result<Vec<(String, AgentSpec)>, ScenarioError> {
    if c.n == 0
        || c.n > MAX_GENERATED
        || !c.radius.is_finite()
        || c.radius <= 0.0
        || !c.phase_deg.is_finite()
        || c.center.iter().any(|v| !v.is_finite())
    {
        return Err(e.at(
            "circle",
            format!("need 1 <= n <= {MAX_GENERATED}, a finite radius > 0 and finite center/phase"),
        ));
    }
    let mut agents = Vec::with_capacity(c.n);
    for k in 0..c.n {
        let a = c.phase_deg.to_radians() + 2.0 * std::f64::consts::PI * k as f64 / c.n as f64;
        let (s, co) = a.sin_cos();
        let start = [
            c.center[0] + c.radius * co,
            c.center[1] + c.radius * s,
            wrap_angle(a + std::f64::consts::PI),
        ];
        let goal = [c.center[0] - c.radius * co, c.center[1] - c.radius * s];
        agents.push((
            format!("circle[{k}]"),
            AgentSpec {
                id: take_id(next_id, "circle", e)?,
                start,
                route: vec![goal],
            },
        ));
    }
    Ok(agents)
}

/// Random points a `[random]` generator tries for each start or goal before it gives up.
const DRAW_TRIES: usize = 10_000;

/// `[random]`: `n` starts and `n` goals drawn (seeded) inside the arena's margin, each at least
/// `min_separation` from the starts (goals) already placed, `placed` included.
fn random_agents(
    r: &RandomGen,
    arena: &Arena,
    placed: &[(String, AgentSpec)],
    next_id: &mut u64,
    e: &Errors,
) -> Result<Vec<(String, AgentSpec)>, ScenarioError> {
    if r.n == 0
        || r.n > MAX_GENERATED
        || !r.min_separation.is_finite()
        || r.min_separation < 0.0
        || !r.margin.is_finite()
    {
        return Err(e.at(
            "random",
            format!("need 1 <= n <= {MAX_GENERATED} and finite min_separation >= 0, margin"),
        ));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(r.seed);
    let lo = [arena.min[0] + r.margin, arena.min[1] + r.margin];
    let hi = [arena.max[0] - r.margin, arena.max[1] - r.margin];
    if lo[0] >= hi[0] || lo[1] >= hi[1] {
        return Err(e.at("random.margin", "leaves no room in the arena"));
    }
    let mut draw = |taken: &mut Vec<[f64; 2]>| -> Option<[f64; 2]> {
        for _ in 0..DRAW_TRIES {
            let p = [rng.gen_range(lo[0]..hi[0]), rng.gen_range(lo[1]..hi[1])];
            if taken
                .iter()
                .all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) >= r.min_separation)
            {
                taken.push(p);
                return Some(p);
            }
        }
        None
    };
    let mut starts: Vec<[f64; 2]> = placed
        .iter()
        .map(|(_, a)| [a.start[0], a.start[1]])
        .collect();
    let mut goals: Vec<[f64; 2]> = placed
        .iter()
        .filter_map(|(_, a)| a.route.last().copied())
        .collect();
    // Said with the numbers the user can change, and how far placement got.
    let full = |what: &str, k: usize| {
        e.at(
            "random.n",
            format!(
                "cannot place {} {what} {} m apart in the {:.2} x {:.2} m inside the margin \
                 (placed {k} after {DRAW_TRIES} tries for the next): lower n or \
                 min_separation, or widen the arena",
                r.n,
                r.min_separation,
                hi[0] - lo[0],
                hi[1] - lo[1]
            ),
        )
    };
    let mut agents = Vec::with_capacity(r.n);
    for k in 0..r.n {
        let s = draw(&mut starts).ok_or_else(|| full("robots", k))?;
        let g = draw(&mut goals).ok_or_else(|| full("goals", k))?;
        let heading = (g[1] - s[1]).atan2(g[0] - s[0]);
        agents.push((
            format!("random[{k}]"),
            AgentSpec {
                id: take_id(next_id, "random", e)?,
                start: [s[0], s[1], heading],
                route: vec![g],
            },
        ));
    }
    Ok(agents)
}

/// `d_safe` at least `2 v dt` below `d_min` (`v` the larger speed bound): the safety filter keeps
/// every pair `d_min` apart while each robot follows its plan, and a neighbour held for one tick
/// where its plan moved (a frozen agent, a late plan) can close at most `2 v dt` before the next
/// cycle sees it (`agent::safety`), so only then is `d_safe` kept through such a fault. At the
/// defaults 0.25 − 0.2 = 5 cm against 4.4 cm; `--set v_max=0.3` alone would leave 5 cm against
/// 6 cm, a configuration the argument does not cover, refused rather than run.
fn check_margin(
    controller: &MpcSettings,
    dt: f64,
    d_safe: f64,
    e: &Errors,
) -> Result<(), ScenarioError> {
    let surprise = 2.0 * controller.v_max.max(-controller.v_min) * dt;
    if d_safe > controller.d_min - surprise + 1e-12 {
        return Err(e.at(
            "d_safe",
            format!(
                "d_min - d_safe = {:.3} m is less than 2 v dt = {surprise:.3} m: a neighbour held \
                 for one tick where its plan moved closes up to that much before anyone re-plans, \
                 so d_safe ({d_safe} m) could not be kept; give d_safe <= {:.3}, a larger d_min \
                 ({} m now), or a lower speed bound or dt",
                controller.d_min - d_safe,
                controller.d_min - surprise,
                controller.d_min
            ),
        ));
    }
    Ok(())
}

/// Robots at all, unique ids, starts and waypoints inside the arena, starts at least `d_safe`
/// apart, final goals at least `d_min` apart (else both robots can never be at their goals), and
/// no swap in an arena too narrow to pass ([`check_single_file`], with footprints of
/// `robot_radius`).
fn check_placement(
    agents: &[(String, AgentSpec)],
    arena: &Arena,
    d_safe: f64,
    d_min: f64,
    robot_radius: f64,
    e: &Errors,
) -> Result<(), ScenarioError> {
    if agents.is_empty() {
        return Err(e.at("agents", "no robots: give [[agents]], [circle] or [random]"));
    }
    let mut seen = BTreeSet::new();
    for (place, a) in agents {
        let place = place.trim_end_matches('.');
        if !seen.insert(a.id) {
            return Err(e.at(&format!("{place}.id"), format!("duplicate id {}", a.id)));
        }
        if !arena.contains([a.start[0], a.start[1]]) {
            return Err(e.at(
                &format!("{place}.start"),
                format!(
                    "({}, {}) is outside the arena {:?}..{:?}",
                    a.start[0], a.start[1], arena.min, arena.max
                ),
            ));
        }
        for (k, w) in a.route.iter().enumerate() {
            if !arena.contains(*w) {
                return Err(e.at(
                    &format!("{place}.goal"),
                    format!("waypoint {k} ({}, {}) is outside the arena", w[0], w[1]),
                ));
            }
        }
    }
    for (i, (pa, a)) in agents.iter().enumerate() {
        let pa = pa.trim_end_matches('.');
        for (pb, b) in agents.iter().skip(i + 1) {
            let pb = pb.trim_end_matches('.');
            let d = (a.start[0] - b.start[0]).hypot(a.start[1] - b.start[1]);
            if d < d_safe {
                return Err(e.at(
                    &format!("{pb}.start"),
                    format!("{d:.3} m from {pa} (closer than d_safe)"),
                ));
            }
            if let (Some(ga), Some(gb)) = (a.route.last(), b.route.last()) {
                let d = (ga[0] - gb[0]).hypot(ga[1] - gb[1]);
                if d < d_min {
                    return Err(e.at(
                        &format!("{pb}.goal"),
                        format!(
                            "{d:.3} m from the goal of {pa}: closer than d_min ({d_min}), so both robots can never be at their goals"
                        ),
                    ));
                }
            }
        }
    }
    check_single_file(agents, arena, d_min, robot_radius, e)
}

/// The axes (0: x, 1: y) along which `arena` is single file: too narrow across for two robots of
/// `robot_radius` side by side with `d_min` between their centres, so that no robot can pass
/// another along it.
pub fn single_file_axes(arena: &Arena, robot_radius: f64, d_min: f64) -> Vec<usize> {
    (0..2)
        .filter(|&axis| arena.max[1 - axis] - arena.min[1 - axis] - 2.0 * robot_radius < d_min)
        .collect()
}

/// Whether a robot going from `a.0` to `a.1` and one going from `b.0` to `b.1` end in the other
/// order along `axis` than they start: in a single-file arena ([`single_file_axes`]) one would
/// have to pass the other.
pub fn must_pass(axis: usize, a: ([f64; 2], [f64; 2]), b: ([f64; 2], [f64; 2])) -> bool {
    (a.0[axis] - b.0[axis]) * (a.1[axis] - b.1[axis]) < 0.0
}

/// In an arena too narrow for two robots side by side (less than `d_min` between their centres
/// across it, with the footprint kept inside), no robot can pass another: their order along it is
/// fixed. Robots whose goals (a robot without a route stays where it starts) are in the other
/// order than their starts would have to swap places, which no controller can do; without this
/// check they press against each other until `max_time` (measured: two robots swapping in a
/// 0.45 m corridor). The order of the final goals is what is checked, so a scenario refused here
/// is infeasible whatever the waypoints before.
fn check_single_file(
    agents: &[(String, AgentSpec)],
    arena: &Arena,
    d_min: f64,
    robot_radius: f64,
    e: &Errors,
) -> Result<(), ScenarioError> {
    for axis in single_file_axes(arena, robot_radius, d_min) {
        let width = arena.max[1 - axis] - arena.min[1 - axis];
        let room = width - 2.0 * robot_radius;
        let end = |a: &AgentSpec| a.route.last().copied().unwrap_or([a.start[0], a.start[1]]);
        let start = |a: &AgentSpec| [a.start[0], a.start[1]];
        for (i, (pa, a)) in agents.iter().enumerate() {
            let pa = pa.trim_end_matches('.');
            for (pb, b) in agents.iter().skip(i + 1) {
                let pb = pb.trim_end_matches('.');
                if must_pass(axis, (start(a), end(a)), (start(b), end(b))) {
                    return Err(e.at(
                        &format!("{pb}.goal"),
                        format!(
                            "{pb} and {pa} would have to pass each other, and the arena is {width:.3} m across: {room:.3} m between two robots' centres side by side (footprint radius {robot_radius} m), less than d_min ({d_min}), so no robot can pass another and their order along the arena cannot change"
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

fn point2(v: &[f64]) -> Option<[f64; 2]> {
    (v.len() == 2 && v.iter().all(|x| x.is_finite())).then(|| [v[0], v[1]])
}

fn point3(v: &[f64]) -> Option<[f64; 3]> {
    (v.len() == 3 && v.iter().all(|x| x.is_finite())).then(|| [v[0], v[1], v[2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "t"
arena = { min = [-2, -2], max = [2, 2] }
[[agents]]
id = 0
start = [-1, 0, 0]
goal = [1, 0]
[[agents]]
id = 1
start = [1, 0, 3.14]
waypoints = [[0, 1], [-1, 0]]
"#;

    fn bad(text: &str) -> ScenarioError {
        Scenario::parse(text, "bad.toml", "bad").unwrap_err()
    }

    /// A scenario that arrives as JSON from a peer is checked as a file is: each broken field
    /// is refused by name, and the good one passes.
    #[test]
    fn a_scenario_from_a_peer_is_checked_like_a_file() {
        let good = Scenario::parse(GOOD, "t.toml", "t").unwrap();
        assert_eq!(good.check("sim/scenario"), Ok(()));
        let mut zero_horizon = good.clone();
        zero_horizon.controller.horizon = 0;
        let mut nan_dt = good.clone();
        nan_dt.dt = f64::NAN;
        let mut same_start = good.clone();
        same_start.agents[1].start = same_start.agents[0].start;
        let mut outside = good.clone();
        outside.agents[0].route = vec![[9.0, 0.0]];
        let mut nan_goal = good.clone();
        nan_goal.agents[1].route = vec![[f64::NAN, 0.0]];
        for (bad, field) in [
            (zero_horizon, "controller.horizon"),
            (nan_dt, "dt"),
            (same_start, "agents[id 1].start"),
            (outside, "agents[id 0].goal"),
            (nan_goal, "agents[id 1]"),
        ] {
            let e = bad.check("sim/scenario").unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }

    #[test]
    fn parses_good() {
        let s = Scenario::parse(GOOD, "t.toml", "t").unwrap();
        assert_eq!(s.agents.len(), 2);
        assert_eq!(s.agents[1].route.len(), 2);
        assert_eq!(s.dt, 0.1);
    }

    #[test]
    fn missing_field_is_named() {
        let e = bad(&GOOD.replace("start = [-1, 0, 0]\n", ""));
        assert_eq!(
            (e.file.as_str(), e.field.as_str()),
            ("bad.toml", "agents[0].start")
        );
        assert!(e.to_string().contains("missing"), "{e}");
    }

    #[test]
    fn goals_closer_than_d_min_are_refused() {
        let text = "arena = { min = [-3, -3], max = [3, 3] }\n[[agents]]\nstart = [0, 0, 0]\ngoal = [1, 1]\n[[agents]]\nstart = [1, 0, 0]\ngoal = [1.2, 1]\n";
        let e = bad(text);
        assert_eq!(e.field, "agents[1].goal", "{e}");
        assert!(e.problem.contains("d_min"), "{e}");
    }

    /// The fault margin: `d_min − d_safe` must cover `2 v dt`. Faster robots (0.3 m/s: 6 cm)
    /// are refused at the default spacing, by file and when checked again after overrides, and
    /// pass once `d_safe` leaves the room; a finer `dt` leaves it too.
    #[test]
    fn a_speed_whose_one_tick_surprise_exceeds_the_margin_is_refused() {
        let fast = format!("{GOOD}[controller]\nv_max = 0.3\nv_min = -0.3\n");
        let e = bad(&fast);
        assert_eq!(e.field, "d_safe", "{e}");
        assert!(
            e.problem.contains("0.060") && e.problem.contains("0.190"),
            "{e}"
        );
        Scenario::parse(&format!("d_safe = 0.19\n{fast}"), "t", "t").unwrap();
        Scenario::parse(&format!("dt = 0.05\n{fast}"), "t", "t").unwrap();
        let mut good = Scenario::parse(GOOD, "t.toml", "t").unwrap();
        good.controller.v_max = 0.3;
        assert_eq!(good.check("sim/scenario").unwrap_err().field, "d_safe");
        good.d_safe = 0.19;
        assert_eq!(good.check("sim/scenario"), Ok(()));
    }

    /// Two robots swapping ends of a corridor: refused where it is too narrow for them to pass
    /// (0.45 m: 0.24 m between centres side by side, under d_min 0.25), accepted where it is not
    /// (0.5 m) and where they keep their order (one following the other). The corridor runs along
    /// y as well as x; a robot without a goal counts where it stands.
    #[test]
    fn a_swap_in_a_corridor_too_narrow_to_pass_is_refused() {
        let corridor = |across: f64, goals: [f64; 2]| {
            format!(
                "arena = {{ min = [-2, {lo}], max = [2, {hi}] }}\n[[agents]]\nstart = [-1.5, 0, 0]\ngoal = [{}, 0]\n[[agents]]\nstart = [-1, 0, 0]\ngoal = [{}, 0]\n",
                goals[0],
                goals[1],
                lo = -across / 2.0,
                hi = across / 2.0
            )
        };
        let e = bad(&corridor(0.45, [1.5, -1.5]));
        assert_eq!(e.field, "agents[1].goal", "{e}");
        assert!(e.problem.contains("pass each other"), "{e}");
        assert!(e.problem.contains("0.240 m between"), "{e}");
        Scenario::parse(&corridor(0.5, [1.5, -1.5]), "t", "t").unwrap();
        Scenario::parse(&corridor(0.45, [1.0, 1.5]), "t", "t").unwrap();
        // A scenario from a peer is checked with its own footprint: 0.45 m across leaves
        // 0.29 m between centres for robots of radius 0.08 m, room to pass.
        let mut peer = Scenario::parse(&corridor(0.45, [1.0, 1.5]), "t", "t").unwrap();
        peer.agents[0].route = vec![[1.5, 0.0]];
        peer.agents[1].route = vec![[-1.5, 0.0]];
        let e = peer.check("sim/scenario").unwrap_err();
        assert!(e.problem.contains("pass each other"), "{e}");
        peer.robot_radius = 0.08;
        assert_eq!(peer.check("sim/scenario"), Ok(()));
        // Along y: the same corridor turned a quarter.
        let turned = "arena = { min = [-0.2, -2], max = [0.2, 2] }\n[[agents]]\nstart = [0, -1.5, 0]\ngoal = [0, 1.5]\n[[agents]]\nstart = [0, 0, 0]\n";
        assert!(bad(turned).problem.contains("pass each other"));
    }

    #[test]
    fn an_agent_without_goal_is_idle() {
        let s = Scenario::parse(&GOOD.replace("goal = [1, 0]\n", ""), "t", "t").unwrap();
        assert!(s.agents[0].route.is_empty());
        assert_eq!(s.agents[1].route.len(), 2);
    }

    #[test]
    fn nan_is_rejected() {
        let e = bad(&GOOD.replace("goal = [1, 0]", "goal = [nan, 0]"));
        assert_eq!(e.field, "agents[0].goal");
        let e = bad(&format!("dt = nan\n{GOOD}"));
        assert_eq!(e.field, "dt");
    }

    #[test]
    fn outside_arena_is_rejected() {
        let e = bad(&GOOD.replace("start = [-1, 0, 0]", "start = [-3, 0, 0]"));
        assert_eq!(e.field, "agents[0].start");
        assert!(e.problem.contains("outside the arena"));
    }

    #[test]
    fn duplicate_ids_are_rejected() {
        let e = bad(&GOOD.replace("id = 1", "id = 0"));
        assert_eq!(e.field, "agents[1].id");
        assert!(e.problem.contains("duplicate"));
    }

    #[test]
    fn unknown_controller_setting_is_named() {
        let e = bad(&format!("{GOOD}\n[controller]\nhorizn = 3\n"));
        assert_eq!(e.field, "controller.horizn");
    }

    #[test]
    fn controller_override_applies() {
        let s = Scenario::parse(
            &format!("{GOOD}\n[controller]\nhorizon = 12\ncollision = \"manhattan\"\n"),
            "t",
            "t",
        )
        .unwrap();
        assert_eq!(s.controller.horizon, 12);
        assert_eq!(s.controller.collision, crate::CollisionMode::Manhattan);
    }

    #[test]
    fn generators_are_deterministic() {
        let text = "arena = { min = [-3, -3], max = [3, 3] }\n[circle]\nn = 8\nradius = 1.8\n[random]\nn = 5\nseed = 3\n";
        let a = Scenario::parse(text, "g", "g").unwrap();
        let b = Scenario::parse(text, "g", "g").unwrap();
        assert_eq!(a, b);
        assert_eq!(a.agents.len(), 13);
        let g = a.agents[0].route[0];
        assert!((g[0] + 1.8).abs() < 1e-12 && g[1].abs() < 1e-12);
    }

    /// The largest id is a legal id; generated robots take ids above the listed ones, so after
    /// it there is none left: an error that says so, not an overflow (a panic, before).
    #[test]
    fn the_largest_id_leaves_none_for_generated_robots() {
        let listed = "arena = { min = [-3, -3], max = [3, 3] }\n[[agents]]\nid = 4294967295\nstart = [0, 0, 0]\ngoal = [1, 1]\n";
        let s = Scenario::parse(listed, "t.toml", "t").unwrap();
        assert_eq!(s.ids(), vec![u32::MAX]);
        let e = bad(&format!("{listed}[circle]\nn = 4\nradius = 1.8\n"));
        assert_eq!(e.field, "circle", "{e}");
        assert!(e.problem.contains("no id left"), "{e}");
        let e = bad(&format!("{listed}[random]\nn = 2\nseed = 1\n"));
        assert_eq!(e.field, "random", "{e}");
        let below = listed.replace("4294967295", "4294967294");
        let s = Scenario::parse(&format!("{below}[random]\nn = 1\nseed = 1\n"), "t", "t").unwrap();
        assert_eq!(s.ids(), vec![u32::MAX - 1, u32::MAX]);
    }

    /// More random robots than fit at `min_separation`: refused on `random.n`, with the numbers
    /// to change and how far placement got, not a hang.
    #[test]
    fn a_random_scene_too_dense_to_draw_says_what_to_change() {
        let e = bad("arena = { min = [0, 0], max = [1.4, 1.4] }\n[random]\nn = 12\nseed = 53000\nmin_separation = 0.45\nmargin = 0.2\n");
        assert_eq!(e.field, "random.n", "{e}");
        assert!(
            e.problem.starts_with("cannot place 12 ")
                && e.problem
                    .contains(" 0.45 m apart in the 1.00 x 1.00 m inside the margin")
                && e.problem.contains("lower n or min_separation"),
            "{e}"
        );
        let placed: usize = e
            .problem
            .split("(placed ")
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!((1..12).contains(&placed), "{e}");
    }
}
