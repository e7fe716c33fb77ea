//! `agent --id N`: one robot's controller on the Zenoh mesh. Everything else (scenario,
//! parameters, start and goal) comes from the simulator. `agent --id 0,1,2` runs several robots'
//! controllers on one session, as one host that serves several robots would: each is the same
//! `run_agent` with its own keys, barrier and token; only the session is shared.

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
    /// The robot's id in the scenario; several (`--id 0,1,2` or repeated) share one session.
    #[arg(long, value_delimiter = ',', required = true, num_args = 1..)]
    id: Vec<u32>,
    /// Key prefix: dmpc/<fleet>/...
    #[arg(long, default_value = "demo")]
    fleet: String,
    /// Longest wait for the predecessor's plan, milliseconds (at most an hour) [default: as the
    /// simulator's clock allows: 2000 in lockstep, ¾ of the stretch each tick announces in real
    /// time, at most 2000].
    #[arg(long, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    barrier_timeout_ms: Option<u64>,
    /// Added to the barrier timeout for each agent (or round) before this one in the cycle's
    /// chain, milliseconds: in lockstep the last agent's wait is everyone's cycle before it
    /// [default: 100 in lockstep, 0 in real time].
    #[arg(long, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    chain_allowance_ms: Option<u64>,
    /// Longest wait for the simulator at start-up, seconds.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(..=86_400))]
    startup_timeout_s: u64,
    /// How long the simulator's liveliness token may be gone before the agent exits, seconds: a
    /// token also vanishes while only this agent's link is down, and comes back with it.
    #[arg(long, default_value_t = 5.0, value_parser = common::zenoh_args::seconds)]
    simulator_grace_s: f64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> ExitCode {
    common::zenoh_args::init_logging();
    let args = Args::parse();
    let mut ids = args.id;
    ids.sort_unstable();
    ids.dedup();
    let session = match open(&args.zenoh).await {
        Ok(s) => s,
        Err(e) => {
            eprintln!("agent: {e:#}");
            return ExitCode::from(2);
        }
    };
    let mut agents = tokio::task::JoinSet::new();
    for &id in &ids {
        let mut opts = agent::node::AgentOptions::new(id, &args.fleet);
        opts.barrier_timeout = args.barrier_timeout_ms.map(Duration::from_millis);
        opts.chain_allowance = args.chain_allowance_ms.map(Duration::from_millis);
        opts.startup_timeout = Duration::from_secs(args.startup_timeout_s);
        opts.simulator_grace = Duration::from_secs_f64(args.simulator_grace_s);
        let session = session.clone();
        agents.spawn(async move { (id, agent::node::run_agent(session, opts).await) });
    }
    // Every robot's controller runs to its end; one that fails does not stop the others (their
    // robots would be held by the simulator's watchdog for nothing).
    let mut failed = false;
    while let Some(joined) = agents.join_next().await {
        match joined {
            Ok((_, Ok(_))) => {}
            Ok((id, Err(e))) => {
                eprintln!("agent {id}: {e:#}");
                failed = true;
            }
            Err(e) => {
                eprintln!("agent: {e}");
                failed = true;
            }
        }
    }
    if failed {
        ExitCode::from(2)
    } else {
        ExitCode::SUCCESS
    }
}
