//! `fleet bench`: the controller on hundreds of generated scenes, beside ORCA on the same starts
//! and goals. Every scene runs through the reference loop (deterministic, no network), scenes in
//! parallel across cores.
//!
//! Suites: `paper` (the paper's two cases, shipped in `scenarios/`), `circles` (antipodal swaps,
//! 0.55 m between neighbours on the circle, at least 1.2 m radius), `random` (starts and goals
//! drawn ≥ 0.5 m apart, at about one robot per 0.8 m² and per 0.5 m², `seeds` seeds per size),
//! `formations` (formation changes of robots standing close together, `seeds` seeds per kind and
//! size: a grid shuffled, a ring shifted, a line reversed; [`formation_file`]), `dir` (every
//! `*.toml` of a directory).

use crate::orca::{self, OrcaRun};
use crate::reference::ReferenceLoop;
use anyhow::Context;
use common::model::{dist, route_length};
use common::scenario::{AgentSpec, MAX_GENERATED};
use common::{CollisionMode, MpcSettings, Scenario};
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// One scene of a suite.
#[derive(Debug, Clone)]
pub struct Scene {
    pub suite: String,
    pub scenario: Scenario,
    /// The scenario file it was read from (for a generated scene, the file that generates it):
    /// `fleet bench --write-scenes DIR` writes it, so that one scene can be rerun alone.
    pub source: String,
}

/// What a bench run covers.
#[derive(Debug, Clone)]
pub struct BenchSpec {
    pub suites: Vec<String>,
    pub sizes: Vec<usize>,
    pub circle_sizes: Vec<usize>,
    pub seeds: u64,
    pub seed_base: u64,
    pub dir: Option<PathBuf>,
    pub collision: Option<CollisionMode>,
    /// `key=value` controller settings for every scene (`--set`).
    pub overrides: Vec<String>,
}

/// Our controller's outcome on one scene.
#[derive(Debug, Clone)]
pub struct MpcRun {
    pub success: bool,
    pub arrived: usize,
    pub collisions: usize,
    pub contacts: usize,
    pub min_distance: f64,
    pub makespan_s: f64,
    pub path_ratio: f64,
    pub solve_p50_us: u64,
    pub solve_p99_us: u64,
    pub fallbacks: u64,
    pub filtered: u64,
    pub detours: u64,
    pub wall_s: f64,
}

/// Both controllers on one scene.
#[derive(Debug, Clone)]
pub struct SceneResult {
    pub suite: String,
    pub scene: String,
    pub agents: usize,
    /// Straight-line lower bound on the makespan: the longest route (start, waypoints, goal) at
    /// `v_max`.
    pub bound_s: f64,
    pub mpc: MpcRun,
    pub orca: Option<OrcaRun>,
    /// Our controller with every robot alone in the arena (`--alone`).
    pub alone: Option<AloneRun>,
}

/// Our controller with each robot alone: its start, its route, the same arena and settings,
/// nobody else. What a scene takes beyond its slowest robot alone is what the robots cost each
/// other (turning on the spot and braking to the goal are in both; others can also change a
/// robot's way for the better, so the alone time is a baseline, not a proven bound).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AloneRun {
    /// Robots that reached their goal alone.
    pub arrived: usize,
    /// Robots with a route (an idle robot has nothing to do alone).
    pub agents: usize,
    /// The slowest robot's time alone (`max_time` for one that did not arrive).
    pub makespan_s: f64,
}

fn parse(text: &str, name: &str) -> Scenario {
    Scenario::parse(text, name, name).unwrap_or_else(|e| panic!("generated scene {name}: {e}"))
}

/// A robot count given on the command line: the generators' range, said before anything runs
/// (0 used to panic inside the generator, with a message about the arena).
fn robot_count(flag: &str, n: usize) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=MAX_GENERATED).contains(&n),
        "{flag}: robot counts must be 1 to {MAX_GENERATED}, got {n}"
    );
    Ok(())
}

/// A circle of `n` robots with 0.55 m between neighbours (radius at least 1.2 m).
pub fn circle(n: usize) -> Scenario {
    parse(&circle_file(n), &format!("circle{n}"))
}

/// The scenario file of [`circle`].
pub fn circle_file(n: usize) -> String {
    let r = (0.55 * n as f64 / std::f64::consts::TAU).max(1.2);
    let bound = 2.0 * r / 0.22;
    format!(
        "name = \"circle{n}\"\nmax_time = {:.1}\narena = {{ min = [{m}, {m}], max = [{p}, {p}] }}\n[circle]\nn = {n}\nradius = {r}\n",
        60.0 + 3.0 * bound,
        m = -(r + 1.0),
        p = r + 1.0,
    )
}

/// `n` robots, random starts and goals ≥ 0.5 m apart, in a square of `area_per_robot · n` m².
pub fn random(n: usize, area_per_robot: f64, seed: u64) -> Scenario {
    parse(
        &random_file(n, area_per_robot, seed),
        &random_name(n, area_per_robot, seed),
    )
}

fn random_name(n: usize, area_per_robot: f64, seed: u64) -> String {
    format!("random{n}-a{area_per_robot}-s{seed}")
}

/// The scenario file of [`random`].
pub fn random_file(n: usize, area_per_robot: f64, seed: u64) -> String {
    let side = (area_per_robot * n as f64).sqrt();
    let bound = side * std::f64::consts::SQRT_2 / 0.22;
    format!(
        "name = \"{}\"\nmax_time = {:.1}\narena = {{ min = [0, 0], max = [{side}, {side}] }}\n[random]\nn = {n}\nseed = {seed}\nmin_separation = 0.5\nmargin = 0.2\n",
        random_name(n, area_per_robot, seed),
        60.0 + 3.0 * bound,
    )
}

/// The formation changes of the `formations` suite, with the robot counts drawn for each.
pub const FORMATIONS: [(&str, &[usize]); 3] = [
    ("grid", &[9, 16, 25]),
    ("ring", &[4, 6, 8]),
    ("line", &[4, 6, 8]),
];

/// A formation change of `n` robots standing close together, drawn from `seed` (the same file
/// for the same arguments):
/// * `grid`: a square grid 0.32–0.5 m apart, every robot to a cell drawn at random (a random
///   permutation: its cycles are what the robots have to untangle), headings at random;
/// * `ring`: a ring with 0.3–0.45 m between neighbours, every robot to the start 1 to `n / 2`
///   places on (a cyclic shift; the tightest rings cannot turn as a whole without bulging);
/// * `line`: a line 0.3–0.45 m apart at a random angle, goals in the reverse order 0.5–1.5 m
///   further along it (everyone passes everyone).
///
/// The spacings are for the default `d_min` (0.25 m); for a larger `d_min` every gap is
/// stretched by `d_min / 0.25`, so that the scene stays as tight relative to the robots (for the
/// default, bit for bit the scenes drawn before `d_min` was an argument).
///
/// The arena is the box round starts and goals, 0.8 m wider on every side. These are the kinds
/// of scene in `scenarios/invented*` where the controller was furthest from ORCA; drawn, they
/// can be tuned on some seeds and reported on others, like the random scenes.
pub fn formation_file(kind: &str, n: usize, seed: u64, d_min: f64) -> anyhow::Result<String> {
    let spread = (d_min / MpcSettings::default().d_min).max(1.0);
    let k = FORMATIONS
        .iter()
        .position(|(name, _)| *name == kind)
        .ok_or_else(|| anyhow::anyhow!("unknown formation {kind:?} (grid, ring, line)"))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        seed.wrapping_mul(1_000_003)
            .wrapping_add(100 * k as u64 + n as u64),
    );
    let tau = std::f64::consts::TAU;
    let (starts, goals): (Vec<[f64; 3]>, Vec<[f64; 2]>) = match kind {
        "grid" => {
            let side = (n as f64).sqrt().round() as usize;
            anyhow::ensure!(
                side * side == n,
                "a grid needs a square robot count, not {n}"
            );
            let gap = rng.gen_range(0.32..0.5) * spread;
            let half = 0.5 * gap * (side - 1) as f64;
            let cells: Vec<[f64; 2]> = (0..n)
                .map(|c| {
                    [
                        (c % side) as f64 * gap - half,
                        (c / side) as f64 * gap - half,
                    ]
                })
                .collect();
            // Fisher–Yates by hand rather than `SliceRandom::shuffle` (which draws u32 indices):
            // the scenes the README and docs/results.md report were drawn with this one.
            let mut to: Vec<usize> = (0..n).collect();
            for i in (1..n).rev() {
                to.swap(i, rng.gen_range(0..=i));
            }
            let starts = cells
                .iter()
                .map(|c| [c[0], c[1], rng.gen_range(-0.5 * tau..0.5 * tau)])
                .collect();
            (starts, to.iter().map(|&j| cells[j]).collect())
        }
        "ring" => {
            anyhow::ensure!(n >= 3, "a ring needs at least 3 robots, not {n}");
            let gap = rng.gen_range(0.3..0.45) * spread;
            let radius = gap / (2.0 * (std::f64::consts::PI / n as f64).sin());
            let shift = rng.gen_range(1..=n / 2);
            let phase = rng.gen_range(0.0..tau);
            let at = |i: usize| {
                let a = phase + tau * i as f64 / n as f64;
                [radius * a.cos(), radius * a.sin()]
            };
            let starts = (0..n)
                .map(|i| {
                    let p = at(i);
                    [p[0], p[1], rng.gen_range(-0.5 * tau..0.5 * tau)]
                })
                .collect();
            (starts, (0..n).map(|i| at((i + shift) % n)).collect())
        }
        _ => {
            anyhow::ensure!(n >= 2, "a line needs at least 2 robots, not {n}");
            let gap = rng.gen_range(0.3..0.45) * spread;
            let beyond = rng.gen_range(0.5..1.5);
            let angle = rng.gen_range(0.0..tau);
            let e = [angle.cos(), angle.sin()];
            let along = |x: f64| [x * e[0], x * e[1]];
            let starts = (0..n)
                .map(|i| {
                    let p = along(i as f64 * gap);
                    [p[0], p[1], angle]
                })
                .collect();
            let goals = (0..n)
                .map(|i| along(beyond + (n - 1 - i) as f64 * gap + (n - 1) as f64 * gap))
                .collect();
            (starts, goals)
        }
    };
    let points = || {
        starts
            .iter()
            .map(|s| [s[0], s[1]])
            .chain(goals.iter().copied())
    };
    let lo = points().fold([f64::INFINITY; 2], |m, p| [m[0].min(p[0]), m[1].min(p[1])]);
    let hi = points().fold([f64::NEG_INFINITY; 2], |m, p| {
        [m[0].max(p[0]), m[1].max(p[1])]
    });
    let bound = starts
        .iter()
        .zip(&goals)
        .map(|(s, g)| dist(s, g))
        .fold(0.0, f64::max)
        / 0.22;
    let mut file = format!(
        "name = \"{}\"\nmax_time = {:.1}\narena = {{ min = [{:.3}, {:.3}], max = [{:.3}, {:.3}] }}\n",
        formation_name(kind, n, seed),
        60.0 + 4.0 * bound,
        lo[0] - 0.8,
        lo[1] - 0.8,
        hi[0] + 0.8,
        hi[1] + 0.8,
    );
    for (id, (s, g)) in starts.iter().zip(&goals).enumerate() {
        file += &format!(
            "\n[[agents]]\nid = {id}\nstart = [{:.4}, {:.4}, {:.4}]\ngoal = [{:.4}, {:.4}]\n",
            s[0], s[1], s[2], g[0], g[1]
        );
    }
    Ok(file)
}

fn formation_name(kind: &str, n: usize, seed: u64) -> String {
    format!("{kind}{n}-s{seed}")
}

/// The scenes of `spec`, in a fixed order.
pub fn scenes(spec: &BenchSpec) -> anyhow::Result<Vec<Scene>> {
    let seeds = spec.seed_base..spec.seed_base.checked_add(spec.seeds).ok_or_else(|| {
        anyhow::anyhow!(
            "--seed-base {} + --seeds {} is past the last seed, {}",
            spec.seed_base,
            spec.seeds,
            u64::MAX
        )
    })?;
    if let Some(dir) = &spec.dir {
        // Given and not run, the user's scenes would be skipped without a word.
        anyhow::ensure!(
            spec.suites.iter().any(|s| s == "dir"),
            "--dir {} is for the suite dir, which --suite {} leaves out (add dir to it)",
            dir.display(),
            spec.suites.join(",")
        );
    }
    let mut out = Vec::new();
    let mut push = |suite: &str, mut scenario: Scenario, source: String| -> anyhow::Result<()> {
        if let Some(c) = spec.collision {
            scenario.controller.collision = c;
        }
        scenario.controller = scenario.controller.with_overrides(&spec.overrides)?;
        // Under the overrides a scene can be one that no controller may run (goals closer than a
        // larger `d_min`): said before anything runs, with the scene's name.
        scenario
            .check(&format!("scene {}", scenario.name))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        out.push(Scene {
            suite: suite.to_string(),
            scenario,
            source,
        });
        Ok(())
    };
    for suite in &spec.suites {
        match suite.as_str() {
            "paper" => {
                for (name, text) in [
                    ("crossing2", include_str!("../../scenarios/crossing2.toml")),
                    (
                        "intersection4",
                        include_str!("../../scenarios/intersection4.toml"),
                    ),
                ] {
                    push("paper", parse(text, name), text.to_string())?;
                }
            }
            "circles" => {
                for &n in &spec.circle_sizes {
                    robot_count("--circles", n)?;
                    push("circles", circle(n), circle_file(n))?;
                }
            }
            "random" => {
                for &n in &spec.sizes {
                    robot_count("--sizes", n)?;
                }
                for (label, area) in [("random-0.8", 0.8), ("random-0.5", 0.5)] {
                    for &n in &spec.sizes {
                        for seed in seeds.clone() {
                            let source = random_file(n, area, seed);
                            push(label, random(n, area, seed), source)?;
                        }
                    }
                }
            }
            "formations" => {
                // Spread out for a larger `d_min` (`--set d_min=...`), else its grids and lines
                // would start and end closer than it.
                let d_min = MpcSettings::default()
                    .with_overrides(&spec.overrides)?
                    .d_min;
                for (kind, sizes) in FORMATIONS {
                    for &n in sizes {
                        for seed in seeds.clone() {
                            let source = formation_file(kind, n, seed, d_min)?;
                            let scenario = parse(&source, &formation_name(kind, n, seed));
                            push(&format!("formation-{kind}"), scenario, source)?;
                        }
                    }
                }
            }
            "dir" => {
                let dir = spec
                    .dir
                    .as_ref()
                    .ok_or_else(|| anyhow::anyhow!("suite dir needs --dir DIR"))?;
                let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                    .with_context(|| format!("--dir {}", dir.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|x| x == "toml"))
                    .collect();
                files.sort();
                anyhow::ensure!(
                    !files.is_empty(),
                    "--dir {}: no scenario files (*.toml) in it",
                    dir.display()
                );
                for f in files {
                    let source = std::fs::read_to_string(&f)?;
                    let stem = f
                        .file_stem()
                        .map_or("scenario".into(), |s| s.to_string_lossy());
                    let s = Scenario::parse(&source, &f.display().to_string(), &stem)
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                    // Idle robots (no goal) stay in the scene: they hold where they stand, making
                    // room when pressed (setting `idle_makes_room`). A scene with nobody
                    // to drive anywhere has no makespan to compare, and is said and left out.
                    if s.agents.iter().any(|a| !a.route.is_empty()) {
                        push("dir", s, source)?;
                    } else {
                        eprintln!(
                            "fleet bench: {}: no robot has a goal, left out",
                            f.display()
                        );
                    }
                }
            }
            other => {
                anyhow::bail!("unknown suite {other:?} (paper, circles, random, formations, dir)")
            }
        }
    }
    Ok(out)
}

/// Writes every scene's scenario file to `dir/<scene>.toml`, headed by the bench's overrides (a
/// scene runs alone as `fleet reference FILE` plus those flags).
pub fn write_scenes(dir: &Path, scenes: &[Scene], spec: &BenchSpec) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut flags: String = spec
        .overrides
        .iter()
        .map(|o| format!(" --set {o}"))
        .collect();
    if let Some(c) = spec.collision {
        flags.push_str(&format!(" --collision {c}"));
    }
    for scene in scenes {
        let header = format!(
            "# fleet bench, suite {}: rerun alone with `fleet reference THIS_FILE{flags}`\n",
            scene.suite
        );
        let path = dir.join(format!(
            "{}.toml",
            scene.scenario.name.replace(['/', '\\'], "_")
        ));
        std::fs::write(&path, header + &scene.source)?;
    }
    Ok(())
}

/// The straight-line lower bound on a scenario's makespan: the longest route, driven straight
/// from the start through each waypoint to the goal at `v_max` (for a plain goal, the line to it).
pub fn straight_line_bound(s: &Scenario) -> f64 {
    s.agents
        .iter()
        .map(|a| route_length(&a.start, &a.route))
        .fold(0.0, f64::max)
        / s.controller.v_max
}

/// Our controller on one scene, through the reference loop.
pub fn run_mpc(scenario: &Scenario) -> MpcRun {
    let started = Instant::now();
    let mut r = ReferenceLoop::new(scenario);
    let summary = r.run();
    let contact = 2.0 * scenario.robot_radius;
    let mut touched = std::collections::BTreeSet::new();
    for poses in &r.trajectory {
        for i in 0..poses.len() {
            for j in i + 1..poses.len() {
                if dist(&poses[i], &poses[j]) < contact {
                    touched.insert((i, j));
                }
            }
        }
    }
    MpcRun {
        success: summary.success,
        arrived: summary.arrived,
        collisions: summary.collisions,
        contacts: touched.len(),
        min_distance: summary.min_distance,
        makespan_s: if summary.arrived == summary.agents {
            summary.makespan_s
        } else {
            summary.ticks as f64 * scenario.dt
        },
        path_ratio: summary.path_length_ratio,
        solve_p50_us: summary.solve_us.p50,
        solve_p99_us: summary.solve_us.p99,
        fallbacks: summary.fallbacks,
        filtered: r.controllers.iter().map(|c| c.filtered()).sum(),
        detours: summary.detours,
        wall_s: started.elapsed().as_secs_f64(),
    }
}

/// Every robot of `scenario` alone, through the reference loop (one single-robot run each).
pub fn run_alone(scenario: &Scenario) -> AloneRun {
    let mut run = AloneRun {
        arrived: 0,
        agents: 0,
        makespan_s: 0.0,
    };
    for agent in scenario.agents.iter().filter(|a| !a.route.is_empty()) {
        let mut one = scenario.clone();
        one.name = format!("{} (robot {} alone)", scenario.name, agent.id);
        one.agents = vec![AgentSpec {
            id: 0,
            ..agent.clone()
        }];
        let summary = ReferenceLoop::new(&one).run();
        let arrived = summary.arrived == 1;
        run.agents += 1;
        run.arrived += usize::from(arrived);
        let time = if arrived {
            summary.makespan_s
        } else {
            summary.ticks as f64 * one.dt
        };
        run.makespan_s = run.makespan_s.max(time);
    }
    run
}

/// How the ORCA baseline runs: its discs' radius, and whether the arena's walls keep them in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrcaOptions {
    pub radius: OrcaRadius,
    /// The arena's boundary as an obstacle (`--orca-walls`); without it ORCA's discs may leave
    /// the arena, which our robots may not (the CSV's `orca_outside_m` says how far they did).
    pub walls: bool,
}

/// The disc radius of the ORCA baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OrcaRadius {
    /// The scene's robot footprint (0.105 m): ORCA as RVO2 is usually run, touching at contact.
    Footprint,
    /// A given radius, e.g. `d_min / 2` = 0.125 m for ORCA at the spacing our controller keeps.
    Metres(f64),
}

/// The threads [`run_all`] runs `scenes` scenes on when asked for `jobs`: at least one, at most
/// one per scene (more would only wait, and `--jobs 1000000` spawned a million).
pub fn threads_for(jobs: usize, scenes: usize) -> usize {
    jobs.clamp(1, scenes.max(1))
}

/// Runs every scene on `jobs` threads (largest first, so the long ones do not come last),
/// reporting progress on stderr. Results come back in the scenes' order. `orca`: run the ORCA
/// baseline too, with discs of the scene's footprint radius (`Footprint`) or of a given one;
/// `alone`: run every robot alone too.
pub fn run_all(
    scenes: &[Scene],
    jobs: usize,
    orca: Option<OrcaOptions>,
    alone: bool,
) -> Vec<SceneResult> {
    let mut order: Vec<usize> = (0..scenes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(scenes[i].scenario.agents.len()));
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<SceneResult>>> = Mutex::new(vec![None; scenes.len()]);
    let started = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..threads_for(jobs, scenes.len()) {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::SeqCst);
                let Some(&i) = order.get(k) else { break };
                let scene = &scenes[i];
                let mpc = run_mpc(&scene.scenario);
                let orca = orca.map(|o| {
                    let radius = match o.radius {
                        OrcaRadius::Footprint => scene.scenario.robot_radius,
                        OrcaRadius::Metres(m) => m,
                    };
                    orca::run(&scene.scenario, radius, o.walls)
                });
                let alone = alone.then(|| run_alone(&scene.scenario));
                let result = SceneResult {
                    suite: scene.suite.clone(),
                    scene: scene.scenario.name.clone(),
                    agents: scene.scenario.agents.len(),
                    bound_s: straight_line_bound(&scene.scenario),
                    mpc,
                    orca,
                    alone,
                };
                let finished = done.fetch_add(1, Ordering::SeqCst) + 1;
                eprintln!(
                    "[{finished:>4}/{}] {:>6.0} s  {:<24} {}",
                    scenes.len(),
                    started.elapsed().as_secs_f64(),
                    result.scene,
                    if result.mpc.success { "ok" } else { "FAILED" }
                );
                results.lock().unwrap()[i] = Some(result);
            });
        }
    });
    results
        .into_inner()
        .unwrap()
        .into_iter()
        .map(|r| r.expect("every scene ran"))
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One row of the per-suite table, for one controller.
#[derive(Debug, Clone)]
pub struct SuiteRow {
    pub suite: String,
    pub agents: usize,
    pub scenes: usize,
    pub controller: &'static str,
    pub success_pct: f64,
    pub contact_free_pct: f64,
    pub arrived_pct: f64,
    pub median_ratio: f64,
    pub worst_ratio: f64,
    pub min_distance: f64,
}

/// What a suite row needs of one controller's run of one scene.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    success: bool,
    contacts: usize,
    arrived: usize,
    agents: usize,
    makespan_s: f64,
    bound_s: f64,
    min_distance: f64,
}

impl SceneResult {
    fn mpc_outcome(&self) -> Outcome {
        Outcome {
            success: self.mpc.success,
            contacts: self.mpc.contacts,
            arrived: self.mpc.arrived,
            agents: self.agents,
            makespan_s: self.mpc.makespan_s,
            bound_s: self.bound_s,
            min_distance: self.mpc.min_distance,
        }
    }

    fn orca_outcome(&self) -> Option<Outcome> {
        self.orca.as_ref().map(|o| Outcome {
            success: o.arrived == o.agents && o.collisions == 0,
            contacts: o.contacts,
            arrived: o.arrived,
            agents: o.agents,
            makespan_s: o.makespan_s,
            bound_s: self.bound_s,
            min_distance: o.min_distance,
        })
    }

    /// Alone nobody comes near: no contacts, no closest pair.
    fn alone_outcome(&self) -> Option<Outcome> {
        self.alone.map(|a| Outcome {
            success: a.arrived == a.agents,
            contacts: 0,
            arrived: a.arrived,
            agents: a.agents,
            makespan_s: a.makespan_s,
            bound_s: self.bound_s,
            min_distance: f64::INFINITY,
        })
    }
}

/// One controller's row over the scenes of a group.
fn row(suite: &str, agents: usize, controller: &'static str, runs: &[Outcome]) -> SuiteRow {
    let scenes = runs.len();
    let pct = |k: usize| 100.0 * k as f64 / scenes.max(1) as f64;
    let mut ratios: Vec<f64> = runs
        .iter()
        .filter(|o| o.arrived == o.agents)
        .map(|o| o.makespan_s / o.bound_s)
        .collect();
    let worst = ratios.iter().cloned().fold(f64::NAN, f64::max);
    let robots: usize = runs.iter().map(|o| o.agents).sum();
    SuiteRow {
        suite: suite.to_string(),
        agents,
        scenes,
        controller,
        success_pct: pct(runs.iter().filter(|o| o.success).count()),
        contact_free_pct: pct(runs.iter().filter(|o| o.contacts == 0).count()),
        arrived_pct: 100.0 * runs.iter().map(|o| o.arrived).sum::<usize>() as f64
            / robots.max(1) as f64,
        median_ratio: median(&mut ratios),
        worst_ratio: worst,
        min_distance: runs
            .iter()
            .map(|o| o.min_distance)
            .fold(f64::INFINITY, f64::min),
    }
}

/// Per (suite, size, controller): success %, contact-free %, median and worst makespan / bound
/// (over the scenes where everyone arrived). Sizes are told apart for the random and circle
/// suites; ORCA's row is there when every scene of the group has an ORCA run, and the row of
/// every robot alone (`alone`) when every scene has that.
pub fn suite_rows(results: &[SceneResult]) -> Vec<SuiteRow> {
    let mut keys: Vec<(String, usize)> = Vec::new();
    for r in results {
        let sized = r.suite.starts_with("random")
            || r.suite.starts_with("formation")
            || r.suite == "circles";
        let key = (r.suite.clone(), if sized { r.agents } else { 0 });
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    let mut rows = Vec::new();
    for (suite, n) in keys {
        let group: Vec<&SceneResult> = results
            .iter()
            .filter(|r| r.suite == suite && (n == 0 || r.agents == n))
            .collect();
        let mpc: Vec<Outcome> = group.iter().map(|r| r.mpc_outcome()).collect();
        rows.push(row(&suite, n, "dmpc", &mpc));
        let orca: Vec<Outcome> = group.iter().filter_map(|r| r.orca_outcome()).collect();
        if orca.len() == group.len() {
            rows.push(row(&suite, n, "orca", &orca));
        }
        let alone: Vec<Outcome> = group.iter().filter_map(|r| r.alone_outcome()).collect();
        if !alone.is_empty() && alone.len() == group.len() {
            rows.push(row(&suite, n, "alone", &alone));
        }
    }
    rows
}

/// The per-suite table as Markdown (what docs/results.md shows).
pub fn table(rows: &[SuiteRow]) -> String {
    let mut out = String::from(
        "| suite | N | scenes | controller | success | contact-free | arrived | makespan/bound median | worst | min distance (m) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let n = if r.agents == 0 {
            "—".to_string()
        } else {
            r.agents.to_string()
        };
        let f = |v: f64| {
            if v.is_nan() {
                "—".to_string()
            } else {
                format!("{v:.2}×")
            }
        };
        let closest = if r.min_distance.is_finite() {
            format!("{:.3}", r.min_distance)
        } else {
            "—".to_string()
        };
        out += &format!(
            "| {} | {} | {} | {} | {:.0} % | {:.0} % | {:.1} % | {} | {} | {} |\n",
            r.suite,
            n,
            r.scenes,
            r.controller,
            r.success_pct,
            r.contact_free_pct,
            r.arrived_pct,
            f(r.median_ratio),
            f(r.worst_ratio),
            closest
        );
    }
    out
}

/// One CSV line per scene: our controller, then ORCA's and the alone run's columns (empty where
/// not run).
pub fn write_csv(path: &Path, results: &[SceneResult]) -> std::io::Result<()> {
    let mut out = String::from("suite,scene,agents,bound_s,success,arrived,collisions,contacts,min_distance,makespan_s,makespan_ratio,path_ratio,solve_p50_us,solve_p99_us,fallbacks,filtered,detours,wall_s,orca_arrived,orca_collisions,orca_contacts,orca_min_distance,orca_makespan_s,orca_makespan_ratio,orca_path_ratio,orca_outside_m,alone_arrived,alone_makespan_s,alone_makespan_ratio\n");
    for r in results {
        let m = &r.mpc;
        out += &format!(
            "{},{},{},{:.2},{},{},{},{},{:.4},{:.1},{:.3},{:.3},{},{},{},{},{},{:.1}",
            r.suite,
            r.scene,
            r.agents,
            r.bound_s,
            m.success,
            m.arrived,
            m.collisions,
            m.contacts,
            m.min_distance,
            m.makespan_s,
            m.makespan_s / r.bound_s,
            m.path_ratio,
            m.solve_p50_us,
            m.solve_p99_us,
            m.fallbacks,
            m.filtered,
            m.detours,
            m.wall_s
        );
        match &r.orca {
            Some(o) => {
                out += &format!(
                    ",{},{},{},{:.4},{:.1},{:.3},{:.3},{:.3}",
                    o.arrived,
                    o.collisions,
                    o.contacts,
                    o.min_distance,
                    o.makespan_s,
                    o.makespan_s / r.bound_s,
                    o.path_ratio,
                    o.outside_m
                )
            }
            None => out += ",,,,,,,,",
        }
        match &r.alone {
            Some(a) => {
                out += &format!(
                    ",{},{:.1},{:.3}\n",
                    a.arrived,
                    a.makespan_s,
                    a.makespan_s / r.bound_s
                )
            }
            None => out += ",,,\n",
        }
    }
    std::fs::write(path, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(suite: &str, agents: usize, success: bool, makespan_s: f64) -> SceneResult {
        SceneResult {
            suite: suite.into(),
            scene: "s".into(),
            agents,
            bound_s: 10.0,
            mpc: MpcRun {
                success,
                arrived: if success { agents } else { agents - 1 },
                collisions: 0,
                contacts: 0,
                min_distance: 0.31,
                makespan_s,
                path_ratio: 1.0,
                solve_p50_us: 0,
                solve_p99_us: 0,
                fallbacks: 0,
                filtered: 0,
                detours: 0,
                wall_s: 0.0,
            },
            orca: Some(OrcaRun {
                arrived: agents,
                agents,
                collisions: 0,
                contacts: 1,
                min_distance: 0.205,
                makespan_s: 10.0,
                path_ratio: 1.0,
                outside_m: 0.0,
            }),
            alone: None,
        }
    }

    /// Every formation is a valid scenario, the same for the same seed and another for another
    /// seed, and a change of formation: the goals are the start positions (grid and ring) or as
    /// many points in a line, never all where the robots stand.
    #[test]
    fn formations_are_valid_seeded_changes_of_formation() {
        for (kind, sizes) in FORMATIONS {
            for &n in sizes {
                let text = formation_file(kind, n, 7, 0.25).unwrap();
                assert_eq!(text, formation_file(kind, n, 7, 0.25).unwrap());
                assert_ne!(text, formation_file(kind, n, 8, 0.25).unwrap(), "{kind}{n}");
                let s = parse(&text, kind);
                assert_eq!(s.agents.len(), n);
                let starts: Vec<[f64; 2]> =
                    s.agents.iter().map(|a| [a.start[0], a.start[1]]).collect();
                let goals: Vec<[f64; 2]> = s.agents.iter().map(|a| a.route[0]).collect();
                let at_a_start = |g: &[f64; 2]| starts.iter().any(|p| dist(p, g) < 1e-3);
                match kind {
                    "line" => assert!(goals.iter().all(|g| !at_a_start(g))),
                    _ => assert!(goals.iter().all(at_a_start), "{kind}{n}: {goals:?}"),
                }
                assert!(
                    starts.iter().zip(&goals).any(|(p, g)| dist(p, g) > 0.1),
                    "{kind}{n} moves nobody"
                );
                assert!(straight_line_bound(&s) > 0.0);
            }
        }
        assert!(formation_file("star", 4, 1, 0.25).is_err());
        assert!(formation_file("grid", 10, 1, 0.25).is_err());
    }

    /// For a larger `d_min` the formations spread out so that the scene can be run with it (at
    /// 0.25 m spacing they start and end as close as 0.3 m, which `d_min` = 0.35 refuses); a
    /// smaller one leaves them as they are.
    #[test]
    fn formations_spread_out_for_a_larger_d_min() {
        for (kind, sizes) in FORMATIONS {
            for &n in sizes {
                for seed in 0..10 {
                    let mut s = parse(&formation_file(kind, n, seed, 0.35).unwrap(), kind);
                    s.controller.d_min = 0.35;
                    assert_eq!(s.check(kind), Ok(()), "{kind}{n}-s{seed}");
                    assert_eq!(
                        formation_file(kind, n, seed, 0.2).unwrap(),
                        formation_file(kind, n, seed, 0.25).unwrap()
                    );
                }
            }
        }
        let refused = (0..10).any(|seed| {
            let mut s = parse(&formation_file("line", 8, seed, 0.25).unwrap(), "line");
            s.controller.d_min = 0.35;
            s.check("line").is_err()
        });
        assert!(refused, "the unspread lines should not all suit d_min 0.35");
    }

    #[test]
    fn suite_rows_count_what_their_scenes_say() {
        let results = [
            result("random-0.8", 8, true, 12.0),
            result("random-0.8", 8, false, 40.0),
            result("random-0.8", 8, true, 16.0),
            result("random-0.8", 16, true, 20.0),
        ];
        let rows = suite_rows(&results);
        assert_eq!(rows.len(), 4, "{rows:?}");
        let r8 = &rows[0];
        assert_eq!((r8.agents, r8.scenes, r8.controller), (8, 3, "dmpc"));
        assert!((r8.success_pct - 200.0 / 3.0).abs() < 1e-9);
        assert!((r8.arrived_pct - 100.0 * 23.0 / 24.0).abs() < 1e-9);
        // Makespan ratios only where everyone arrived: 1.2 and 1.6.
        assert!((r8.median_ratio - 1.4).abs() < 1e-9 && (r8.worst_ratio - 1.6).abs() < 1e-9);
        let o8 = &rows[1];
        assert_eq!(o8.controller, "orca");
        assert_eq!((o8.success_pct, o8.contact_free_pct), (100.0, 0.0));
        assert_eq!(rows[2].agents, 16);
        assert!(table(&rows).contains("| random-0.8 | 8 | 3 | dmpc | 67 % |"));
    }

    /// Alone, each robot of the 16-robot circle drives its diameter at about `v_max` (the floor
    /// is the straight-line bound plus turning and braking); together they wait for each
    /// other, so the scene takes longer than its slowest robot alone. (Not the 8-robot circle:
    /// round its roundabout it is home 0.7 s after its slowest robot alone.)
    #[test]
    fn every_robot_alone_drives_straight_and_the_circle_takes_longer_together() {
        let scene = circle(16);
        let bound = straight_line_bound(&scene);
        let alone = run_alone(&scene);
        assert_eq!((alone.arrived, alone.agents), (16, 16), "{alone:?}");
        assert!(
            alone.makespan_s >= bound - 0.5 && alone.makespan_s <= 1.1 * bound,
            "alone {alone:?} against the bound {bound:.2} s"
        );
        let together = run_mpc(&scene);
        assert!(together.success, "{together:?}");
        assert!(
            together.makespan_s > alone.makespan_s + 1.0,
            "together {:.1} s, alone {:.1} s",
            together.makespan_s,
            alone.makespan_s
        );
        let result = SceneResult {
            suite: "circles".into(),
            scene: scene.name.clone(),
            agents: 16,
            bound_s: bound,
            mpc: together,
            orca: None,
            alone: Some(alone),
        };
        let rows = suite_rows(&[result]);
        assert_eq!(rows.len(), 2, "{rows:?}");
        assert_eq!((rows[1].controller, rows[1].success_pct), ("alone", 100.0));
        assert!(table(&rows).contains("| circles | 16 | 1 | alone | 100 % | 100 % | 100.0 % |"));
        assert!(table(&rows).lines().last().unwrap().ends_with("| — |"));
    }

    /// A route that comes back to its start: the bound is the route (1.6 m there and back at
    /// 0.22 m/s), not the 0 m from start to goal it was, and both controllers drive out to the
    /// waypoint before they are home (ORCA went straight to the last one, arriving at once).
    #[test]
    fn a_route_is_bounded_and_driven_waypoint_by_waypoint() {
        let scene = Scenario::parse(
            r#"
            name = "out_and_back"
            arena = { min = [-2.0, -2.0], max = [2.0, 2.0] }
            [[agents]]
            id = 0
            start = [-0.8, 0.0, 0.0]
            waypoints = [[0.0, 0.0], [-0.8, 0.0]]
            [[agents]]
            id = 1
            start = [1.0, 0.5, 0.0]
            goal = [1.0, -0.5]
            "#,
            "out_and_back.toml",
            "out_and_back",
        )
        .unwrap();
        let bound = straight_line_bound(&scene);
        assert!((bound - 1.6 / 0.22).abs() < 1e-9, "{bound}");
        let pass = scene.controller.waypoint_pass_radius();
        // Passing the waypoint within its radius saves at most twice the radius of the route,
        // and arriving within the tolerance the tolerance.
        let least = (1.6 - 2.0 * pass - scene.controller.goal_tolerance) / scene.controller.v_max;
        let ours = run_mpc(&scene);
        assert!(ours.success, "{ours:?}");
        assert!(ours.makespan_s >= least, "{ours:?} against {least:.2} s");
        let orca = orca::run(&scene, scene.robot_radius, false);
        assert_eq!(orca.arrived, 2, "{orca:?}");
        assert!(orca.makespan_s >= least, "{orca:?} against {least:.2} s");
        assert!(
            orca.makespan_s <= 1.2 * bound,
            "{orca:?} against {bound:.2} s"
        );
    }
}
