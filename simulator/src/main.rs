//! `simulator --scenario FILE`: the world and the clock of a fleet on the Zenoh mesh.
//! Exit status: 0 = the run succeeded, 3 = it did not, 2 = bad input.

use clap::Parser;
use common::zenoh_args::{open, ZenohArgs};
use common::Scenario;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "simulator",
    version,
    about = "Kinematic world of the DMPC fleet on Zenoh"
)]
struct Args {
    /// Scenario file (TOML).
    #[arg(long)]
    scenario: PathBuf,
    /// Key prefix: dmpc/<fleet>/...
    #[arg(long, default_value = "demo")]
    fleet: String,
    #[command(flatten)]
    clock: common::config::ClockArgs,
    #[command(flatten)]
    output: common::config::OutputArgs,
    /// Longest wait for the scenario's agents at start-up, seconds (0 to a day).
    #[arg(long, default_value_t = 20.0, value_parser = common::zenoh_args::seconds)]
    startup_timeout_s: f64,
    /// Wait for this many observers (loggers, scripts holding an `alive/observer/*` token)
    /// before the first tick.
    #[arg(long, default_value_t = 0)]
    wait_observers: usize,
    /// Lockstep: longest wait for one tick's commands, milliseconds, plus --chain-allowance-ms per
    /// agent of the scenario: the last command comes after everyone's cycle.
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    cmd_timeout_ms: u64,
    /// Lockstep: added to --cmd-timeout-ms per agent, milliseconds; give it the agents' own
    /// --chain-allowance-ms.
    #[arg(long, default_value_t = common::CHAIN_ALLOWANCE.as_millis() as u64, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    chain_allowance_ms: u64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> ExitCode {
    common::zenoh_args::init_logging();
    let args = Args::parse();
    let scenario = match Scenario::load(&args.scenario) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("simulator: {e}");
            return ExitCode::from(2);
        }
    };
    if let Err(e) = common::config::prepare_outputs(args.output.files()) {
        eprintln!("simulator: {e:#}");
        return ExitCode::from(2);
    }
    let mut opts = simulator::node::SimOptions::new(&args.fleet);
    opts.realtime = args.clock.realtime;
    opts.until = args.clock.until();
    common::shutdown::stop_on_signal(opts.stop.clone());
    opts.wait_observers = args.wait_observers;
    opts.keep_trajectory = args.output.trace.is_some();
    opts.cmd_timeout = Duration::from_millis(args.cmd_timeout_ms);
    opts.chain_allowance = Duration::from_millis(args.chain_allowance_ms);
    let (least, most) = args.clock.stretch_bounds();
    opts.stretch = simulator::clock::StretchBounds::new(least, most);
    opts.startup_timeout = Duration::from_secs_f64(args.startup_timeout_s.max(0.0));
    let result = async {
        let session = open(&args.zenoh).await?;
        let ids = scenario.ids();
        let (summary, trajectory) = simulator::node::run_simulator(session, scenario, opts).await?;
        if let Some(p) = &args.output.trace {
            std::fs::write(p, simulator::trace_csv(&ids, &trajectory))?;
        }
        if let Some(p) = &args.output.summary {
            std::fs::write(p, serde_json::to_string_pretty(&summary)?)?;
        }
        anyhow::Ok(summary)
    }
    .await;
    match result {
        Ok(s) => {
            print!("{}", s.table());
            if s.success {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(3)
            }
        }
        Err(e) => {
            eprintln!("simulator: {e:#}");
            ExitCode::from(2)
        }
    }
}
