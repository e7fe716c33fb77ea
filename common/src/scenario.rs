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
        let err = |field: &str, problem: String| ScenarioError {
            file: file.into(),
            field: field.into(),
            problem,
        };
        let positive = |field: &str, v: Option<f64>, default: f64| -> Result<f64, ScenarioError> {
            let v = v.unwrap_or(default);
            if !v.is_finite() || v <= 0.0 {
                return Err(err(field, format!("must be a finite number > 0, got {v}")));
            }
            Ok(v)
        };
        let dt = positive("dt", self.dt, 0.1)?;
        let max_time = positive("max_time", self.max_time, 60.0)?;
        let d_safe = positive("d_safe", self.d_safe, 0.2)?;
        if max_time / dt > 1e7 {
            return Err(err("max_time", "more than 10^7 ticks".into()));
        }
        let arena_raw = self.arena.ok_or_else(|| {
            err(
                "arena",
                "missing (need arena = { min = [x, y], max = [x, y] })".into(),
            )
        })?;
        let amin = arena_raw
            .min
            .ok_or_else(|| err("arena.min", "missing".into()))?;
        let amax = arena_raw
            .max
            .ok_or_else(|| err("arena.max", "missing".into()))?;
        if amin.iter().chain(amax.iter()).any(|v| !v.is_finite()) {
            return Err(err("arena", "coordinates must be finite".into()));
        }
        if amin[0] >= amax[0] || amin[1] >= amax[1] {
            return Err(err(
                "arena",
                format!("min {amin:?} must be below max {amax:?}"),
            ));
        }
        let arena = Arena {
            min: amin,
            max: amax,
        };

        let mut controller = MpcSettings::default();
        if let Some(table) = self.controller {
            // Overlay the scenario's table on the defaults, field by field.
            let mut base = toml::Table::try_from(&controller).expect("settings serialise");
            for (k, v) in table {
                if !base.contains_key(&k) {
                    return Err(err(&format!("controller.{k}"), "unknown setting".into()));
                }
                base.insert(k, v);
            }
            controller = toml::Value::Table(base)
                .try_into()
                .map_err(|e: toml::de::Error| err("controller", e.message().to_string()))?;
        }
        controller
            .validate_with_dt(dt)
            .map_err(|e| err(&format!("controller.{}", e.field), e.problem))?;

        let mut agents = Vec::new();
        for (i, a) in self.agents.iter().enumerate() {
            let f = |name: &str| format!("agents[{i}].{name}");
            let id = a.id.unwrap_or(i as u32);
            let start = a
                .start
                .as_ref()
                .ok_or_else(|| err(&f("start"), "missing (need [x, y, theta])".into()))?;
            let start = point3(start).ok_or_else(|| {
                err(
                    &f("start"),
                    format!("need three finite numbers [x, y, theta], got {start:?}"),
                )
            })?;
            let route = match (&a.goal, &a.waypoints) {
                (Some(_), Some(_)) => {
                    return Err(err(
                        &f("goal"),
                        "give either goal or waypoints, not both".into(),
                    ))
                }
                // No goal: the robot holds its start until an operator sends one.
                (None, None) => vec![],
                (Some(g), None) => vec![point2(g).ok_or_else(|| {
                    err(
                        &f("goal"),
                        format!("need two finite numbers [x, y], got {g:?}"),
                    )
                })?],
                (None, Some(w)) => {
                    if w.is_empty() {
                        return Err(err(&f("waypoints"), "empty route".into()));
                    }
                    w.iter()
                        .enumerate()
                        .map(|(k, p)| {
                            point2(p).ok_or_else(|| {
                                err(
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
        let mut next_id = agents.iter().map(|(_, a)| a.id + 1).max().unwrap_or(0);
        if let Some(c) = &self.circle {
            if c.n == 0
                || c.n > 1000
                || !c.radius.is_finite()
                || c.radius <= 0.0
                || !c.phase_deg.is_finite()
                || c.center.iter().any(|v| !v.is_finite())
            {
                return Err(err(
                    "circle",
                    "need 1 <= n <= 1000, a finite radius > 0 and finite center/phase".into(),
                ));
            }
            for k in 0..c.n {
                let a =
                    c.phase_deg.to_radians() + 2.0 * std::f64::consts::PI * k as f64 / c.n as f64;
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
                        id: next_id,
                        start,
                        route: vec![goal],
                    },
                ));
                next_id += 1;
            }
        }
        if let Some(r) = &self.random {
            if r.n == 0
                || r.n > 1000
                || !r.min_separation.is_finite()
                || r.min_separation < 0.0
                || !r.margin.is_finite()
            {
                return Err(err(
                    "random",
                    "need 1 <= n <= 1000 and finite min_separation >= 0, margin".into(),
                ));
            }
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(r.seed);
            let lo = [arena.min[0] + r.margin, arena.min[1] + r.margin];
            let hi = [arena.max[0] - r.margin, arena.max[1] - r.margin];
            if lo[0] >= hi[0] || lo[1] >= hi[1] {
                return Err(err("random.margin", "leaves no room in the arena".into()));
            }
            let mut draw = |taken: &mut Vec<[f64; 2]>| -> Option<[f64; 2]> {
                for _ in 0..10_000 {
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
            // Keep clear of the robots already placed (explicit agents, circle).
            let mut starts: Vec<[f64; 2]> = agents
                .iter()
                .map(|(_, a)| [a.start[0], a.start[1]])
                .collect();
            let mut goals: Vec<[f64; 2]> = agents
                .iter()
                .filter_map(|(_, a)| a.route.last().copied())
                .collect();
            for k in 0..r.n {
                let s = draw(&mut starts).ok_or_else(|| {
                    err(
                        "random.n",
                        "cannot place that many robots at min_separation".into(),
                    )
                })?;
                let g = draw(&mut goals).ok_or_else(|| {
                    err(
                        "random.n",
                        "cannot place that many goals at min_separation".into(),
                    )
                })?;
                let heading = (g[1] - s[1]).atan2(g[0] - s[0]);
                agents.push((
                    format!("random[{k}]"),
                    AgentSpec {
                        id: next_id,
                        start: [s[0], s[1], heading],
                        route: vec![g],
                    },
                ));
                next_id += 1;
            }
        }
        if agents.is_empty() {
            return Err(err(
                "agents",
                "no robots: give [[agents]], [circle] or [random]".into(),
            ));
        }
        let mut seen = BTreeSet::new();
        for (place, a) in &agents {
            let place = place.trim_end_matches('.');
            if !seen.insert(a.id) {
                return Err(err(
                    &format!("{place}.id"),
                    format!("duplicate id {}", a.id),
                ));
            }
            if !arena.contains([a.start[0], a.start[1]]) {
                return Err(err(
                    &format!("{place}.start"),
                    format!(
                        "({}, {}) is outside the arena {:?}..{:?}",
                        a.start[0], a.start[1], arena.min, arena.max
                    ),
                ));
            }
            for (k, w) in a.route.iter().enumerate() {
                if !arena.contains(*w) {
                    return Err(err(
                        &format!("{place}.goal"),
                        format!("waypoint {k} ({}, {}) is outside the arena", w[0], w[1]),
                    ));
                }
            }
        }
        for (i, (pa, a)) in agents.iter().enumerate() {
            for (pb, b) in agents.iter().skip(i + 1) {
                let d = (a.start[0] - b.start[0]).hypot(a.start[1] - b.start[1]);
                if d < d_safe {
                    return Err(err(
                        &format!("{}.start", pb.trim_end_matches('.')),
                        format!(
                            "{d:.3} m from {} (closer than d_safe)",
                            pa.trim_end_matches('.')
                        ),
                    ));
                }
                if let (Some(ga), Some(gb)) = (a.route.last(), b.route.last()) {
                    let d = (ga[0] - gb[0]).hypot(ga[1] - gb[1]);
                    if d < controller.d_min {
                        return Err(err(
                            &format!("{}.goal", pb.trim_end_matches('.')),
                            format!(
                                "{d:.3} m from the goal of {}: closer than d_min ({}), so both robots can never be at their goals",
                                pa.trim_end_matches('.'),
                                controller.d_min
                            ),
                        ));
                    }
                }
            }
        }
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
}
