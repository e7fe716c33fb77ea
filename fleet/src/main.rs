//! `fleet`: the launcher. The single place where errors are reported and the exit status decided:
//! 0 = the run succeeded, 3 = it ran but did not succeed, 2 = bad arguments or input.

use anyhow::Context;
use clap::{Parser, Subcommand};
use common::config::prepare_outputs;
use common::{CollisionMode, NeighbourMode, Scenario};
use fleet::reference::ReferenceLoop;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "fleet",
    version,
    about = "Sequential distributed MPC fleet on Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Overrides shared by every command that loads a scenario.
#[derive(clap::Args, Clone)]
struct ScenarioArgs {
    /// Scenario file (TOML).
    scenario: PathBuf,
    /// Collision constraint mode (overrides the scenario).
    #[arg(long, value_enum)]
    collision: Option<CollisionMode>,
    /// Neighbourhood (overrides the scenario).
    #[arg(long, value_enum)]
    neighbours: Option<NeighbourMode>,
    /// Any controller setting, as in the scenario's [controller] table (repeatable):
    /// `--set alpha=0.8 --set q=[10,10,0.5]`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Sequential loop in one process, no network: the ground truth.
    Reference(ReferenceArgs),
    /// The whole system on Zenoh: simulator and agents, embedded (one process, one Zenoh session
    /// per role) or as child processes.
    Run(RunArgs),
    /// The controller on generated scenes beside ORCA (same starts and goals): a table per
    /// suite on stdout, one CSV line per scene, a PNG of success and makespan against N.
    Bench(BenchArgs),
    /// Print the validated scenario as JSON: generators expanded, every controller setting.
    Show(ShowArgs),
    /// Write the QP that agent I solves at cycle K, in standard conic form, as JSON.
    QpExport(QpExportArgs),
}

#[derive(clap::Args)]
struct ReferenceArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    #[command(flatten)]
    output: common::config::OutputArgs,
    /// Write what every robot steered for at every tick, and why, as CSV
    /// (`tick,id,steering,giving_way_to,target_x,target_y`; steering: idle, waypoint, around,
    /// roundabout, out_of_jam, giving_way, holding_short; giving_way_to: the robot it makes room
    /// for, giving way or holding short): with `--trace`, where the time of a run went.
    #[arg(long, value_name = "FILE.csv")]
    steering: Option<PathBuf>,
}

#[derive(clap::Args)]
struct RunArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Start simulator and agents as child processes instead of tasks.
    #[arg(long)]
    processes: bool,
    #[command(flatten)]
    clock: common::config::ClockArgs,
    #[command(flatten)]
    output: common::config::OutputArgs,
    /// Key prefix: dmpc/<fleet>/...
    #[arg(long, default_value = "demo")]
    fleet: String,
    /// Scenario agents not to start (to see the fleet carry on without them).
    #[arg(long, value_name = "ID")]
    skip_agent: Vec<u32>,
    /// Robots whose agents share one Zenoh session (with --processes: one `agent --id A,B,..`
    /// process), as one host serving several robots would; 1 gives each its own.
    #[arg(long, default_value_t = 1, value_name = "K",
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    agents_per_session: usize,
    /// Draw the trajectories and the minimum-distance curve into this PNG.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
    /// Record the run as a Rerun session file (starts the logger; open it with `rerun FILE.rrd`).
    #[arg(long, value_name = "FILE.rrd")]
    record: Option<PathBuf>,
    /// Wait for this many observers (`alive/observer/*` liveliness tokens) before the first tick.
    #[arg(long, default_value_t = 0)]
    wait_observers: usize,
    #[command(flatten)]
    zenoh: common::zenoh_args::ZenohArgs,
}

#[derive(clap::Args)]
struct BenchArgs {
    /// Suites to run, comma-separated: paper, circles, random, formations, dir [default:
    /// paper,circles,random; with --dir, dir alone].
    #[arg(long, value_delimiter = ',')]
    suite: Option<Vec<String>>,
    /// Robot counts of the random suites.
    #[arg(long, value_delimiter = ',', default_value = "8,16,32,64")]
    sizes: Vec<usize>,
    /// Robot counts of the circle suite.
    #[arg(long, value_delimiter = ',', default_value = "4,8,16,32,64")]
    circles: Vec<usize>,
    /// Seeds per (density, size) of the random suites, and per (kind, size) of the formations
    /// (at most 10000: the scenes are drawn before any runs).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(0..=10_000))]
    seeds: u64,
    /// First seed (seeds are seed-base .. seed-base + seeds): tune on some, report on others.
    #[arg(long, default_value_t = 1000)]
    seed_base: u64,
    /// Directory of scenario files for the suite `dir`.
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Collision constraint mode (overrides every scene).
    #[arg(long, value_enum)]
    collision: Option<CollisionMode>,
    /// Any controller setting, for every scene (repeatable): `--set alpha=0.8`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Scenes run at once [default: the machine's cores].
    #[arg(long)]
    jobs: Option<usize>,
    /// Skip the ORCA baseline.
    #[arg(long)]
    no_orca: bool,
    /// Disc radius of the ORCA baseline [default: the robots' footprint, 0.105 m]; 0.125 (half
    /// of d_min) makes ORCA keep the spacing our controller keeps.
    #[arg(long, value_name = "M", value_parser = orca_radius)]
    orca_radius: Option<f64>,
    /// Keep ORCA's discs inside the arena by its walls (an RVO2 obstacle round it), as our robots
    /// are kept; without it they may pass outside (the CSV's `orca_outside_m` says how far).
    #[arg(long)]
    orca_walls: bool,
    /// Also run every robot of every scene alone (its start and route, nobody else): a row
    /// `alone` per suite, the makespan the robots would have without each other.
    #[arg(long)]
    alone: bool,
    /// Write one line per scene here.
    #[arg(long, value_name = "FILE.csv")]
    csv: Option<PathBuf>,
    /// Draw success % and makespan / bound against N here.
    #[arg(long, value_name = "FILE.png")]
    png: Option<PathBuf>,
    /// Write every scene's scenario file here (DIR/<scene>.toml), to rerun one alone with
    /// `fleet reference` (`--trace`) or record it with `fleet run --record`.
    #[arg(long, value_name = "DIR")]
    write_scenes: Option<PathBuf>,
}

#[derive(clap::Args)]
struct ShowArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
}

#[derive(clap::Args)]
struct QpExportArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    #[arg(long)]
    agent: u32,
    #[arg(long)]
    cycle: u64,
    #[arg(long)]
    out: PathBuf,
}

/// Bad input: reported, exit status 2.
#[derive(Debug)]
struct BadInput(String);
impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for BadInput {}

/// `--orca-radius`: a finite radius in (0, 1] m.
fn orca_radius(text: &str) -> Result<f64, String> {
    let r: f64 = text.parse().map_err(|e| format!("{e}"))?;
    if r.is_finite() && r > 0.0 && r <= 1.0 {
        Ok(r)
    } else {
        Err(format!("must be in (0, 1] m, got {text}"))
    }
}

fn load(args: &ScenarioArgs) -> anyhow::Result<Scenario> {
    let mut s = Scenario::load(&args.scenario).map_err(|e| BadInput(e.to_string()))?;
    if let Some(c) = args.collision {
        s.controller.collision = c;
    }
    if let Some(n) = args.neighbours {
        s.controller.neighbours = n;
    }
    s.controller = s
        .controller
        .with_overrides(&args.set)
        .map_err(|e| BadInput(format!("--set: {e}")))?;
    // The overrides can make settings that the file's validation never saw (a proximity
    // neighbourhood with a ring's small radius, say, or a `d_min` larger than the gap between
    // two goals): the whole scenario is checked again with them.
    s.check(&args.scenario.display().to_string())
        .map_err(|e| BadInput(format!("with the overrides: {e}")))?;
    Ok(s)
}

fn write_summary(
    path: &Option<PathBuf>,
    summary: &common::messages::Summary,
) -> anyhow::Result<()> {
    if let Some(p) = path {
        std::fs::write(p, serde_json::to_string_pretty(summary)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Runs the command; `Ok(false)`: it ran, and did not succeed (exit status 3).
fn run(cli: Cli) -> anyhow::Result<bool> {
    match cli.command {
        Command::Reference(args) => reference(args),
        Command::Run(args) => run_fleet(args),
        Command::Bench(args) => bench(args),
        Command::Show(args) => {
            println!("{}", serde_json::to_string_pretty(&load(&args.scenario)?)?);
            Ok(true)
        }
        Command::QpExport(args) => qp_export(args),
    }
}

/// `fleet reference`: the sequential loop, no network.
fn reference(args: ReferenceArgs) -> anyhow::Result<bool> {
    let s = load(&args.scenario)?;
    prepare_outputs(
        args.output
            .files()
            .into_iter()
            .chain([args.steering.as_deref()]),
    )?;
    let mut reference = ReferenceLoop::new(&s);
    let result = reference.run();
    print!("{}", result.table());
    write_summary(&args.output.summary, &result)?;
    if let Some(path) = args.output.trace {
        std::fs::write(&path, fleet::trace_csv(&s.ids(), &reference.trajectory))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = args.steering {
        std::fs::write(&path, reference.steering_csv())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(result.success)
}

/// `fleet run`: the whole system on Zenoh, embedded or as child processes.
fn run_fleet(args: RunArgs) -> anyhow::Result<bool> {
    let s = load(&args.scenario)?;
    prepare_outputs(
        args.output
            .files()
            .into_iter()
            .chain([args.plot.as_deref(), args.record.as_deref()]),
    )?;
    let overridden = args.scenario.collision.is_some()
        || args.scenario.neighbours.is_some()
        || !args.scenario.set.is_empty();
    if args.processes && overridden {
        return Err(BadInput("--collision/--neighbours/--set with --processes: put them in the scenario's [controller] table".into()).into());
    }
    let mut opts = fleet::launcher::RunOptions::new(&args.fleet, args.zenoh);
    opts.realtime = args.clock.realtime;
    opts.until = args.clock.until();
    let (least, most) = args.clock.stretch_bounds();
    opts.stretch = simulator::clock::StretchBounds::new(least, most);
    opts.skip_agents = args.skip_agent;
    opts.agents_per_session = args.agents_per_session;
    opts.wait_observers = args.wait_observers;
    opts.record = args.record;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let (trace, plot) = (args.output.trace, args.plot);
    opts.keep_trajectory = trace.is_some() || plot.is_some();
    let result = rt.block_on(async {
        common::shutdown::stop_on_signal(opts.stop.clone());
        if !args.processes {
            let (summary, trajectory) = fleet::launcher::run_embedded(&s, &opts).await?;
            if let Some(path) = &trace {
                std::fs::write(path, fleet::trace_csv(&s.ids(), &trajectory))
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            if let Some(png) = &plot {
                fleet::plot::plot_run(png, &s, &trajectory)?;
            }
            return anyhow::Ok(summary);
        }
        // The simulator process writes the trace; a plot is drawn from it.
        let tmp_trace =
            std::env::temp_dir().join(format!("fleet-trace-{}.csv", std::process::id()));
        let trace_path = trace.or_else(|| plot.as_ref().map(|_| tmp_trace.clone()));
        let summary = fleet::launcher::run_processes(
            &args.scenario.scenario,
            &s,
            &opts,
            trace_path.as_deref(),
        )
        .await?;
        if let (Some(png), Some(t)) = (&plot, &trace_path) {
            let trajectory = fleet::plot::trajectory_from_csv(&std::fs::read_to_string(t)?)?;
            fleet::plot::plot_run(png, &s, &trajectory)?;
        }
        let _ = std::fs::remove_file(&tmp_trace);
        Ok(summary)
    })?;
    print!("{}", result.table());
    write_summary(&args.output.summary, &result)?;
    Ok(result.success)
}

/// `fleet bench`: generated scenes beside ORCA, a table per suite.
fn bench(args: BenchArgs) -> anyhow::Result<bool> {
    // `--dir DIR` alone is the user's own scenes: run those, not the generated suites beside.
    let suites = args.suite.unwrap_or_else(|| {
        let default: &[&str] = if args.dir.is_some() {
            &["dir"]
        } else {
            &["paper", "circles", "random"]
        };
        default.iter().map(|s| s.to_string()).collect()
    });
    let spec = fleet::bench::BenchSpec {
        suites,
        sizes: args.sizes,
        circle_sizes: args.circles,
        seeds: args.seeds,
        seed_base: args.seed_base,
        dir: args.dir,
        collision: args.collision,
        overrides: args.set,
    };
    let scenes = fleet::bench::scenes(&spec).map_err(|e| BadInput(format!("{e:#}")))?;
    prepare_outputs([args.csv.as_deref(), args.png.as_deref()])?;
    if let Some(dir) = &args.write_scenes {
        fleet::bench::write_scenes(dir, &scenes, &spec)
            .with_context(|| format!("writing scenes to {}", dir.display()))?;
    }
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    eprintln!(
        "fleet bench: {} scenes on {} threads",
        scenes.len(),
        fleet::bench::threads_for(jobs, scenes.len())
    );
    let orca = (!args.no_orca).then(|| fleet::bench::OrcaOptions {
        radius: args.orca_radius.map_or(
            fleet::bench::OrcaRadius::Footprint,
            fleet::bench::OrcaRadius::Metres,
        ),
        walls: args.orca_walls,
    });
    let results = fleet::bench::run_all(&scenes, jobs, orca, args.alone);
    let rows = fleet::bench::suite_rows(&results);
    print!("{}", fleet::bench::table(&rows));
    if let Some(path) = &args.csv {
        fleet::bench::write_csv(path, &results)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.png {
        fleet::plot::plot_bench(path, &rows)?;
    }
    Ok(true)
}

/// `fleet qp-export`: the QP agent I solves at cycle K, as JSON.
fn qp_export(args: QpExportArgs) -> anyhow::Result<bool> {
    let (agent, cycle) = (args.agent, args.cycle);
    let s = load(&args.scenario)?;
    prepare_outputs([Some(args.out.as_path())])?;
    let index = s.agents.iter().position(|a| a.id == agent).ok_or_else(|| {
        BadInput(format!(
            "--agent {agent}: no such agent in {} (ids {:?})",
            args.scenario.scenario.display(),
            s.ids()
        ))
    })?;
    let mut r = ReferenceLoop::new(&s);
    r.controllers[index].keep_last_qp(true);
    while r.controllers[index].cycle() <= cycle {
        if r.world.done() {
            return Err(BadInput(format!(
                "--cycle {cycle}: the run ends after {} cycles",
                r.controllers[index].cycle()
            ))
            .into());
        }
        r.step();
    }
    let (local, sol) = r.controllers[index].last_qp().expect("kept");
    let mut json = local.qp.export_json(sol.as_ref());
    json["agent"] = agent.into();
    json["cycle"] = cycle.into();
    json["active_neighbours"] = serde_json::to_value(&local.active)?;
    std::fs::write(&args.out, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "agent {agent} cycle {cycle}: {} variables, {} rows ({} equalities), objective {}",
        local.qp.n,
        local.qp.m(),
        local.qp.n_eq,
        sol.as_ref()
            .map_or("none".into(), |s| format!("{:.9}", s.objective))
    );
    Ok(true)
}

fn main() -> ExitCode {
    common::zenoh_args::init_logging();
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    match run(cli) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(3),
        Err(e) => {
            eprintln!("fleet: {e:#}");
            ExitCode::from(2)
        }
    }
}
