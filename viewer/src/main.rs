//! `viewer --save FILE.rrd` / `viewer --rerun [URL]`: logs a fleet to Rerun until the run's
//! summary and the agents' last events have arrived (or the simulator disappears, or
//! SIGINT/SIGTERM), then closes the file.

use clap::Parser;
use common::zenoh_args::{open, ZenohArgs};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(name = "viewer", version, about = "Rerun logger of the DMPC fleet")]
struct Args {
    /// Write the recording to this .rrd file.
    #[arg(long)]
    save: Option<PathBuf>,
    /// Stream to a running Rerun viewer (default URL: rerun+http://127.0.0.1:9876/proxy).
    /// (`-e/--connect` is the Zenoh endpoint, as for every binary of the fleet.)
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "rerun+http://127.0.0.1:9876/proxy")]
    rerun: Option<String>,
    /// Key prefix: dmpc/<fleet>/...
    #[arg(long, default_value = "demo")]
    fleet: String,
    /// Longest wait for the simulator at start-up, seconds.
    #[arg(long, default_value_t = 60)]
    startup_timeout_s: u64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> ExitCode {
    common::zenoh_args::init_logging();
    let args = Args::parse();
    if args.save.is_none() && args.rerun.is_none() {
        eprintln!("viewer: give --save FILE.rrd and/or --rerun [URL]");
        return ExitCode::from(2);
    }
    if let Err(e) = common::config::prepare_outputs([args.save.as_deref()]) {
        eprintln!("viewer: {e:#}");
        return ExitCode::from(2);
    }
    let opts = viewer::ViewerOptions {
        fleet: args.fleet.clone(),
        save: args.save.clone(),
        connect: args.rerun.clone(),
        startup_timeout: Duration::from_secs(args.startup_timeout_s),
        stop_on_signal: true,
    };
    let result = async {
        let session = open(&args.zenoh).await?;
        viewer::run_viewer(session, opts).await
    }
    .await;
    match result {
        Ok(r) => {
            eprintln!(
                "viewer: logged {} ticks, {} plans ({} malformed messages skipped), peak RSS {} kB",
                r.ticks,
                r.plans,
                r.malformed,
                peak_rss_kb().unwrap_or(0)
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("viewer: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// The process's peak resident set size (VmHWM), kB, where /proc has it.
fn peak_rss_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}
