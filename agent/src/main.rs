//! `agent --id N`: one robot's controller on the Zenoh mesh. Everything else (scenario,
//! parameters, start and goal) comes from the simulator.

use clap::Parser;
use common::zenoh_args::{open, ZenohArgs};
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "agent",
    version,
    about = "One robot's sequential-DMPC controller on Zenoh"
)]
struct Args {
    /// The robot's id in the scenario.
    #[arg(long)]
    id: u32,
    /// Key prefix: dmpc/<fleet>/...
    #[arg(long, default_value = "demo")]
    fleet: String,
    /// Longest wait for the predecessor's plan, milliseconds.
    #[arg(long, default_value_t = 2000)]
    barrier_timeout_ms: u64,
    /// Longest wait for the simulator at start-up, seconds.
    #[arg(long, default_value_t = 30)]
    startup_timeout_s: u64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> ExitCode {
    common::zenoh_args::init_logging();
    let args = Args::parse();
    let mut opts = agent::node::AgentOptions::new(args.id, &args.fleet);
    opts.barrier_timeout = Duration::from_millis(args.barrier_timeout_ms);
    opts.startup_timeout = Duration::from_secs(args.startup_timeout_s);
    let result = async {
        let session = open(&args.zenoh).await?;
        agent::node::run_agent(session, opts).await
    }
    .await;
    match result {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("agent {}: {e:#}", args.id);
            ExitCode::from(2)
        }
    }
}
