//! The `fleet` binary as a user runs it: exit statuses, messages, the summary and QP export files.

use std::path::PathBuf;
use std::process::Command;

fn fleet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fleet"))
}

fn scenario(name: &str) -> PathBuf {
    manifest_dir().join("../scenarios").join(name)
}

/// The command exited with `code` (else: its stderr).
fn exits_with(r: &std::process::Output, code: i32) {
    assert_eq!(
        r.status.code(),
        Some(code),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
}

fn tmp(name: &str) -> PathBuf {
    fleet_tests::scratch_dir("fleet-cli").join(name)
}

#[test]
fn reference_writes_summary_and_exits_zero() {
    let out = tmp("crossing2.json");
    let r = fleet()
        .arg("reference")
        .arg(scenario("crossing2.toml"))
        .arg("--summary")
        .arg(&out)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(stdout.contains("success true"), "{stdout}");
    let s: common::messages::Summary =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!(s.success && s.agents == 2 && s.collisions == 0);
}

/// Output files may name directories that do not exist yet (`out/` in a fresh clone): they are
/// made before the run, so that a run is not lost at its last step.
#[test]
fn outputs_into_directories_that_do_not_exist_yet_are_written() {
    let dir = tmp("not-yet").join(format!("{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (summary, csv) = (dir.join("a/s.json"), dir.join("b/c/bench.csv"));
    let r = fleet()
        .arg("reference")
        .arg(scenario("crossing2.toml"))
        .arg("--summary")
        .arg(&summary)
        .output()
        .unwrap();
    exits_with(&r, 0);
    assert!(summary.is_file());
    let r = fleet()
        .args([
            "bench",
            "--suite",
            "formations",
            "--seeds",
            "1",
            "--no-orca",
        ])
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 1 + 9, "{text}");
}

/// A bench scene written with `--write-scenes` runs alone, with the bench's `--set`, to the same
/// outcome as in the bench.
#[test]
fn a_bench_scene_reruns_alone() {
    let dir = tmp("scenes");
    let csv = tmp("bench.csv");
    let r = fleet()
        .args(["bench", "--suite", "random", "--sizes", "8", "--seeds", "1"])
        .args(["--seed-base", "7", "--no-orca", "--set", "pass_range=1.5"])
        .arg("--csv")
        .arg(&csv)
        .arg("--write-scenes")
        .arg(&dir)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let file = dir.join("random8-a0.5-s7.toml");
    let text = std::fs::read_to_string(&file).unwrap();
    assert!(
        text.starts_with("# fleet bench, suite random-0.5"),
        "{text}"
    );
    assert!(text.contains("--set pass_range=1.5"), "{text}");
    let summary = tmp("scene.json");
    let r = fleet()
        .arg("reference")
        .arg(&file)
        .args(["--set", "pass_range=1.5", "--summary"])
        .arg(&summary)
        .output()
        .unwrap();
    let s: common::messages::Summary =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let line = std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .find(|l| l.contains("random8-a0.5-s7"))
        .unwrap()
        .to_string();
    let makespan: f64 = line.split(',').nth(9).unwrap().parse().unwrap();
    let success = line.split(',').nth(4) == Some("true");
    exits_with(&r, if success { 0 } else { 3 });
    assert_eq!(s.success, success);
    assert_eq!(s.agents, 8);
    assert!(
        (s.makespan_s - makespan).abs() < 1e-9,
        "{} vs {line}",
        s.makespan_s
    );
}

/// `--suite dir` runs a scene with idle robots among the travellers (they were left out without
/// a word), scores the idle ones as home wherever they stand, for ORCA too, and says which file
/// it leaves out because nobody in it has anywhere to go. `--dir` alone is that suite alone.
#[test]
fn bench_dir_keeps_idle_robots_and_says_what_it_leaves_out() {
    let dir = tmp("dir-suite");
    std::fs::create_dir_all(&dir).unwrap();
    let head = "dt = 0.1\nmax_time = 40\narena = { min = [-2.0, -1.0], max = [2.0, 1.0] }\n";
    let idle =
        |id: u32, x: f64, y: f64| format!("[[agents]]\nid = {id}\nstart = [{x}, {y}, 0.0]\n");
    std::fs::write(
        dir.join("past_two_parked.toml"),
        format!(
            "name = \"past_two_parked\"\n{head}{}{}[[agents]]\nid = 2\nstart = [-1.5, 0.0, 0.0]\ngoal = [1.5, 0.0]\n",
            idle(0, 0.0, 0.4),
            idle(1, 0.0, -0.4)
        ),
    )
    .unwrap();
    std::fs::write(
        dir.join("nobody_drives.toml"),
        format!("name = \"nobody_drives\"\n{head}{}", idle(0, 0.0, 0.0)),
    )
    .unwrap();
    let csv = tmp("dir-suite.csv");
    let r = fleet()
        .args(["bench", "--dir"])
        .arg(&dir)
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(
        stderr.contains("nobody_drives.toml: no robot has a goal, left out"),
        "{stderr}"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "{text}");
    let header: Vec<&str> = lines[0].split(',').collect();
    let row: Vec<&str> = lines[1].split(',').collect();
    let col = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!(col("scene"), "past_two_parked");
    assert_eq!(
        (col("agents"), col("success"), col("arrived")),
        ("3", "true", "3")
    );
    assert_eq!(col("orca_arrived"), "3", "{text}");
    let bound: f64 = col("bound_s").parse().unwrap();
    assert!((bound - 3.0 / 0.22).abs() < 0.01, "{text}");
}

/// ORCA's discs have no walls unless `--orca-walls` gives them the arena's: the CSV says how far
/// they went outside it (`orca_outside_m`), in the hand-made hallway where they went furthest.
#[test]
fn bench_says_how_far_orca_left_the_arena_and_orca_walls_keep_it_in() {
    let dir = tmp("hallway-suite");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        scenario("invented-3/hallway_swap6.toml"),
        dir.join("hallway_swap6.toml"),
    )
    .unwrap();
    let outside = |walls: bool| -> f64 {
        let csv = tmp(&format!("hallway-walls-{walls}.csv"));
        let mut cmd = fleet();
        cmd.args(["bench", "--dir"])
            .arg(&dir)
            .arg("--csv")
            .arg(&csv);
        if walls {
            cmd.arg("--orca-walls");
        }
        exits_with(&cmd.output().unwrap(), 0);
        let text = std::fs::read_to_string(&csv).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let header: Vec<&str> = lines[0].split(',').collect();
        let row: Vec<&str> = lines[1].split(',').collect();
        let col = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
        assert_eq!(col("orca_arrived"), "6", "{text}");
        col("orca_outside_m").parse().unwrap()
    };
    let (open, walled) = (outside(false), outside(true));
    assert!(open > 0.03, "{open}");
    assert_eq!(walled, 0.0);
}

/// `--alone` adds a row of every robot alone per suite, and its columns to the CSV.
#[test]
fn bench_alone_adds_a_row_and_csv_columns() {
    let csv = tmp("alone.csv");
    let r = fleet()
        .args(["bench", "--suite", "paper", "--no-orca", "--alone", "--csv"])
        .arg(&csv)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(stdout.contains("| paper | — | 2 | dmpc |"), "{stdout}");
    assert!(
        stdout.contains("| paper | — | 2 | alone | 100 % | 100 % | 100.0 % |"),
        "{stdout}"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        assert_eq!(fields.len(), header.len(), "{line}");
        assert_eq!(fields[column("alone_arrived")], fields[column("agents")]);
        let alone: f64 = fields[column("alone_makespan_s")].parse().unwrap();
        let together: f64 = fields[column("makespan_s")].parse().unwrap();
        assert!(alone > 0.0 && alone <= together, "{line}");
    }
}

/// A crowded scene (8 robots in 2 × 2 m, tuning seed 1008) in which a parked robot gives way.
fn crowded_scene(name: &str) -> PathBuf {
    let scene = tmp(&format!("{name}.toml"));
    std::fs::write(
        &scene,
        format!(
            "name = \"{name}\"\nmax_time = 98.6\narena = {{ min = [0, 0], max = [2, 2] }}\n\
             [random]\nn = 8\nseed = 1008\nmin_separation = 0.5\nmargin = 0.2\n"
        ),
    )
    .unwrap();
    scene
}

/// Every label `fleet reference --steering` writes (`agent::Steering::as_str`), one list for the
/// tests of the file and of `scripts/where_time_goes.py` (two lists drifted once: a new label
/// was missing from one).
const STEERING_LABELS: [&str; 7] = [
    "idle",
    "waypoint",
    "around",
    "roundabout",
    "out_of_jam",
    "giving_way",
    "holding_short",
];

/// `fleet reference --steering` says, per robot and tick, what the robot steered for and why;
/// in this crowded scene (8 robots in 2 × 2 m, a tuning seed) a parked robot gives way.
#[test]
fn reference_writes_what_every_robot_steered_for() {
    let scene = crowded_scene("crowded8");
    let (steering, trace) = (tmp("steering.csv"), tmp("steering-trace.csv"));
    let r = fleet()
        .arg("reference")
        .arg(&scene)
        .arg("--steering")
        .arg(&steering)
        .arg("--trace")
        .arg(&trace)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let text = std::fs::read_to_string(&steering).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("tick,id,steering,giving_way_to,target_x,target_y")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // One line per robot per planned tick; the trace has one pose more per robot (the last).
    let poses = std::fs::read_to_string(&trace).unwrap().lines().count() - 1;
    assert_eq!(rows.len(), poses - 8);
    for row in &rows {
        assert_eq!(row.len(), 6, "{row:?}");
        assert!(STEERING_LABELS.contains(&row[2]), "{row:?}");
        let makes_room = row[2] == "giving_way" || row[2] == "holding_short";
        assert_eq!(row[3].is_empty(), !makes_room, "{row:?}");
        assert_eq!(row[4].is_empty(), row[2] == "idle", "{row:?}");
    }
    assert!(rows[..8].iter().all(|r| r[0] == "0" && r[2] != "idle"));
    let giving_way: Vec<&Vec<&str>> = rows.iter().filter(|r| r[2] == "giving_way").collect();
    assert!(!giving_way.is_empty(), "nobody gave way");
    for r in giving_way {
        let to: u32 = r[3].parse().unwrap();
        assert!(to < 8 && r[1] != r[3], "{r:?}");
    }
}

/// Runs `fleet reference SCENE` with the given output flags (`("--trace", path)`, …) and checks
/// that it exits 0.
fn reference_writing(scene: &std::path::Path, outputs: &[(&str, &std::path::Path)]) {
    let mut cmd = fleet();
    cmd.arg("reference").arg(scene);
    for (flag, path) in outputs {
        cmd.arg(flag).arg(path);
    }
    exits_with(&cmd.output().unwrap(), 0);
}

/// Runs `scripts/NAME SCENE` with this build's `fleet`; its stdout, once it has exited 0.
fn run_script(name: &str, scene: &std::path::Path) -> String {
    let r = Command::new("python3")
        .arg(manifest_dir().join("../scripts").join(name))
        .arg(scene)
        .env("FLEET", env!("CARGO_BIN_EXE_fleet"))
        .output()
        .unwrap();
    exits_with(&r, 0);
    String::from_utf8_lossy(&r.stdout).into_owned()
}

/// `scripts/turning.py` reads the turn rate back from `--trace`: its driving time and its count
/// of turn-rate reversals are the ones computed here from the same trace (|v| > 0.1 m/s; both
/// turn rates above 0.3 rad/s, of opposite signs).
#[test]
fn turning_counts_the_reversals_of_the_turn_rate_in_the_trace() {
    let scene = crowded_scene("turning8");
    let trace = tmp("turning8-trace.csv");
    reference_writing(&scene, &[("--trace", &trace)]);
    let mut poses: std::collections::BTreeMap<(u32, u64), [f64; 3]> = Default::default();
    for line in std::fs::read_to_string(&trace).unwrap().lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let v = |i: usize| f[i].parse::<f64>().unwrap();
        poses.insert(
            (f[1].parse().unwrap(), f[0].parse().unwrap()),
            [v(2), v(3), v(4)],
        );
    }
    let dt = 0.1;
    let (mut driving, mut reversals) = (0usize, 0usize);
    for (&(id, t), a) in &poses {
        let (Some(b), Some(c)) = (poses.get(&(id, t + 1)), poses.get(&(id, t + 2))) else {
            continue;
        };
        if (b[0] - a[0]).hypot(b[1] - a[1]) / dt <= 0.1 {
            continue;
        }
        let turn = |p: &[f64; 3], q: &[f64; 3]| (q[2] - p[2]).sin().atan2((q[2] - p[2]).cos()) / dt;
        let (w1, w2) = (turn(a, b), turn(b, c));
        driving += 1;
        if w1.abs() > 0.3 && w2.abs() > 0.3 && w1 * w2 < 0.0 {
            reversals += 1;
        }
    }
    assert!(driving > 100, "the robots hardly drove: {driving} ticks");
    let out = run_script("turning.py", &scene);
    let want = format!("{:.1} robot-s driving", driving as f64 * dt);
    assert!(out.contains(&want), "wanted {want:?} in {out}");
    let want = format!(
        "reversals {:.3} / s",
        reversals as f64 / (driving as f64 * dt)
    );
    assert!(out.contains(&want), "wanted {want:?} in {out}");
}

/// `scripts/where_time_goes.py` reads `--trace` and `--steering` of the scenes it is given and
/// accounts for the last robot's time: the parts add up to its arrival; and counts every robot's
/// give-way trips, as many as the steering file shows robots setting off to give way.
#[test]
fn where_time_goes_accounts_for_the_last_robots_time() {
    let scene = crowded_scene("where8");
    let (summary, steering) = (tmp("where8.json"), tmp("where8-steering.csv"));
    reference_writing(
        &scene,
        &[("--summary", &summary), ("--steering", &steering)],
    );
    let s: common::messages::Summary =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let out = run_script("where_time_goes.py", &scene);
    let seconds = |name: &str| -> f64 {
        out.lines()
            .find(|l| l.split_whitespace().next() == Some(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .map_or(0.0, |v| v.parse().unwrap())
    };
    let parts: f64 = STEERING_LABELS
        .iter()
        .chain(&[
            "after_home_giving_way",
            "after_home_returning",
            "after_home_waiting",
            "after_home_nudged",
        ])
        .map(|k| seconds(k))
        .sum();
    assert!(
        (parts - s.makespan_s).abs() < 0.05,
        "{parts} vs {}: {out}",
        s.makespan_s
    );
    assert!(seconds("over_line") > 0.0, "{out}");
    assert!(out.contains("after_home (all)"), "{out}");

    // Trips: a robot sets off when its steering turns to giving_way (from anything else).
    let mut last: std::collections::HashMap<String, String> = Default::default();
    let (mut trips, mut robots) = (0, std::collections::HashSet::new());
    for line in std::fs::read_to_string(&steering).unwrap().lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let before = last.insert(f[1].to_string(), f[2].to_string());
        if f[2] == "giving_way" && before.as_deref() != Some("giving_way") {
            trips += 1;
            robots.insert(f[1].to_string());
        }
    }
    assert!(trips > 0, "nobody gave way: {out}");
    assert_eq!(seconds("trips"), trips as f64, "{out}");
    assert_eq!(seconds("robots_giving_way"), robots.len() as f64, "{out}");
    assert!(seconds("out_total_s") >= seconds("out_median_s"), "{out}");
}

/// `scripts/follow_robot.py` follows, by default, the robot that arrives last (the summary's
/// latest arrival), every fifth tick of the trace, with its three nearest neighbours, none of
/// them closer than the run's closest pair.
#[test]
fn follow_robot_prints_the_last_robot_every_fifth_tick() {
    let scene = crowded_scene("follow8");
    let summary = tmp("follow8.json");
    reference_writing(&scene, &[("--summary", &summary)]);
    let s: common::messages::Summary =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let last = s
        .per_agent
        .iter()
        .max_by(|a, b| a.time_s.unwrap().total_cmp(&b.time_s.unwrap()))
        .unwrap();
    let out = run_script("follow_robot.py", &scene);
    let mut lines = out.lines();
    let head = lines.next().unwrap();
    assert!(
        head.contains(&format!("arrives at {:.1} s", last.time_s.unwrap())),
        "{head}"
    );
    let rows: Vec<&str> = lines.skip(1).collect();
    assert_eq!(rows.len() as u64, (s.ticks + 1).div_ceil(5), "{out}");
    for row in rows {
        let near: Vec<f64> = row
            .split_whitespace()
            .filter_map(|w| w.split_once(':'))
            .map(|(_, d)| d.parse().unwrap())
            .collect();
        assert_eq!(near.len(), 3, "{row}");
        assert!(near.iter().all(|&d| d >= s.min_distance - 0.005), "{row}");
    }
}

#[test]
fn paper_mode_failure_exits_three() {
    let r = fleet()
        .args(["reference"])
        .arg(scenario("crossing2.toml"))
        .args(["--collision", "paper"])
        .output()
        .unwrap();
    // The paper's constraint lets robots pass within centimetres (1 cm in crossing2): a
    // collision, so exit 3. (In intersection4 the roundabout now steers them apart in any mode.)
    assert_eq!(
        r.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&r.stdout)
    );
}

#[test]
fn bad_scenarios_exit_two_naming_file_and_field() {
    let cases = [
        ("missing.toml", "arena = { min = [-2, -2], max = [2, 2] }\n[[agents]]\ngoal = [1, 0]\n", "agents[0].start"),
        ("nan.toml", "arena = { min = [-2, -2], max = [2, 2] }\n[[agents]]\nstart = [0, nan, 0]\ngoal = [1, 0]\n", "agents[0].start"),
        ("outside.toml", "arena = { min = [-2, -2], max = [2, 2] }\n[[agents]]\nstart = [5, 0, 0]\ngoal = [1, 0]\n", "outside the arena"),
        ("dup.toml", "arena = { min = [-2, -2], max = [2, 2] }\n[[agents]]\nid = 1\nstart = [0, 0, 0]\ngoal = [1, 0]\n[[agents]]\nid = 1\nstart = [1, 1, 0]\ngoal = [0, 0]\n", "duplicate id 1"),
        ("syntax.toml", "arena = { min = [-2, -2], max = [2, 2 }\n", "syntax.toml"),
    ];
    for (name, text, expect) in cases {
        let p = tmp(name);
        std::fs::write(&p, text).unwrap();
        let r = fleet().arg("reference").arg(&p).output().unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{name}: {err}");
        assert!(
            err.contains(name) && err.contains(expect),
            "{name}: message {err:?} should name the file and {expect:?}"
        );
    }
    // Overrides that make a good file one no controller may run are refused like a bad file:
    // goals 0.3 m apart under `d_min` 0.35, a speed whose one-tick surprise exceeds the margin.
    let p = tmp("close_goals.toml");
    std::fs::write(&p, "arena = { min = [-2, -2], max = [2, 2] }\n[[agents]]\nstart = [-1, 0, 0]\ngoal = [1, 0]\n[[agents]]\nstart = [-1, 1, 0]\ngoal = [1, 0.3]\n").unwrap();
    for (set, expect) in [
        (vec!["--set", "d_min=0.35"], "closer than d_min (0.35)"),
        (vec!["--set", "v_max=0.3"], "2 v dt = 0.060 m"),
    ] {
        let r = fleet()
            .arg("reference")
            .arg(&p)
            .args(&set)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{set:?}: {err}");
        assert!(
            err.contains("close_goals.toml") && err.contains(expect),
            "{set:?}: {err}"
        );
    }
    let r = fleet()
        .arg("reference")
        .arg("/nonexistent/x.toml")
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2));
    let r = fleet().arg("frobnicate").output().unwrap();
    assert_eq!(r.status.code(), Some(2));
}

/// Bad `fleet bench` arguments exit 2 with the flag and the reason, before any scene runs: a
/// robot count of 0 used to panic inside the generator (a message about the arena), a missing
/// `--dir` said only "No such file or directory", a seed base near the last seed panicked on
/// the overflow, and a billion seeds would have been drawn into memory before any ran; `--dir`
/// beside suites without `dir` was ignored, and the generated scenes ran instead of the user's.
#[test]
fn bad_bench_arguments_exit_two_naming_the_flag() {
    let empty = tmp("empty-dir");
    std::fs::create_dir_all(&empty).unwrap();
    let cases: [(Vec<&str>, &str); 9] = [
        (
            vec!["--suite", "random", "--dir", empty.to_str().unwrap()],
            "leaves out",
        ),
        (vec!["--suite", "random", "--sizes", "8,0"], "--sizes"),
        (vec!["--suite", "circles", "--circles", "1001"], "--circles"),
        (
            vec!["--suite", "dir", "--dir", "/nonexistent/scenes"],
            "/nonexistent/scenes",
        ),
        (
            vec!["--suite", "dir", "--dir", empty.to_str().unwrap()],
            "no scenario files",
        ),
        (vec!["--suite", "dir"], "--dir"),
        (
            vec!["--suite", "random", "--seeds", "1000000000"],
            "--seeds",
        ),
        (
            vec!["--suite", "random", "--seed-base", "18446744073709551615"],
            "--seed-base",
        ),
        // Scenes drawn 0.5 m apart, run with a d_min of 0.6 m: refused before anything runs.
        (
            vec![
                "--suite",
                "random",
                "--sizes",
                "8",
                "--seeds",
                "1",
                "--set",
                "d_min=0.6",
                "--set",
                "neighbour_radius=3",
            ],
            "closer than d_min (0.6)",
        ),
    ];
    for (args, expect) in cases {
        let r = fleet()
            .arg("bench")
            .args(&args)
            .arg("--no-orca")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(expect) && !err.contains("panicked"),
            "{args:?}: message {err:?} should say {expect:?}"
        );
    }
}

/// The exported QP is complete: rebuilt from the JSON alone and solved by Clarabel again, it gives
/// the objective recorded in the file, and its recorded solution satisfies `A z + s = b, s ∈ K`.
#[test]
fn qp_export_is_self_contained() {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SupportedConeT};
    let out = tmp("qp.json");
    let r = fleet()
        .args(["qp-export"])
        .arg(scenario("intersection4.toml"))
        .args(["--agent", "2", "--cycle", "60", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    exits_with(&r, 0);
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let mat = |v: &serde_json::Value| {
        let u = |k: &str| {
            v[k].as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect::<Vec<_>>()
        };
        CscMatrix::new(
            v["m"].as_u64().unwrap() as usize,
            v["n"].as_u64().unwrap() as usize,
            u("colptr"),
            u("rowval"),
            v["nzval"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect(),
        )
    };
    let f = |k: &str| {
        j[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect::<Vec<f64>>()
    };
    let (p, a, q, b) = (mat(&j["P"]), mat(&j["A"]), f("q"), f("b"));
    let cones: Vec<SupportedConeT<f64>> = j["cones"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let d = c["dim"].as_u64().unwrap() as usize;
            match c["type"].as_str().unwrap() {
                "zero" => SupportedConeT::ZeroConeT(d),
                "nonnegative" => SupportedConeT::NonnegativeConeT(d),
                t => panic!("unexpected cone {t}"),
            }
        })
        .collect();
    assert!(
        !j["active_neighbours"].as_array().unwrap().is_empty(),
        "cycle 60 of the intersection should have active neighbours"
    );
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .build()
        .unwrap();
    let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings).unwrap();
    solver.solve();
    let recorded = j["objective"].as_f64().unwrap();
    assert!(
        (solver.solution.obj_val - recorded).abs() <= 1e-6 * recorded.abs().max(1.0),
        "{} vs {recorded}",
        solver.solution.obj_val
    );
    // The recorded solution is feasible for the exported data.
    let z = f("solution");
    let n_eq = match cones[0] {
        SupportedConeT::ZeroConeT(d) => d,
        _ => 0,
    };
    let mut az = vec![0.0; b.len()];
    for (col, zc) in z.iter().enumerate().take(a.n) {
        for k in a.colptr[col]..a.colptr[col + 1] {
            az[a.rowval[k]] += a.nzval[k] * zc;
        }
    }
    for (r, (lhs, rhs)) in az.iter().zip(&b).enumerate() {
        let slack = rhs - lhs;
        if r < n_eq {
            assert!(slack.abs() < 1e-6, "equality row {r}: {slack}");
        } else {
            assert!(slack > -1e-6, "inequality row {r}: {slack}");
        }
    }
    let r = fleet()
        .args(["qp-export"])
        .arg(scenario("intersection4.toml"))
        .args(["--agent", "9", "--cycle", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("--agent 9"));
}

/// This crate's directory, read when the test runs (see `fleet_tests::repo` for why not `env!`).
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}
