//! `fleet run`: the whole system on Zenoh. Embedded (default): simulator and agents as tasks of
//! one process, each with its own Zenoh session, so every message is real Zenoh traffic.
//! `--processes`: the `simulator` and `agent` binaries as child processes.
//!
//! Sessions: by default every agent has its own session (and, with `--processes`, its own
//! process), as robots on separate machines would. [`RunOptions::agents_per_session`] groups
//! consecutive robots onto one session (one `agent --id A,B,..` process each), as one host that
//! runs several robots' controllers would: their messages to each other stay inside zenoh's
//! in-process routing, their messages to the others still cross TCP.
//!
//! Wiring: with no `-e/-l` the simulator listens on a free loopback port and every agent connects
//! to it (multicast off); `-l ENDPOINT` makes the simulator listen there instead (reachable by
//! outside clients); `-e ENDPOINT` (e.g. a zenohd router, with `-m client`) is passed to every role.
//!
//! Stopping: [`RunOptions::stop`] ends the run with a final tick and a summary. With
//! `--processes` the children run in their own process group (a terminal's Ctrl-C reaches only
//! the launcher) and the launcher passes the stop on to the simulator as a SIGINT, so that the
//! agents and the logger end the way they do after a normal run.

use agent::node::{run_agent, AgentOptions};
use anyhow::{anyhow, bail, Context};
use common::messages::Summary;
use common::zenoh_args::{open, ZenohArgs};
use common::{RunEnd, Scenario};
use simulator::clock::StretchBounds;
use simulator::node::{run_simulator, SimOptions};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// What `fleet run` was asked to do.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub fleet: String,
    pub zenoh: ZenohArgs,
    pub realtime: bool,
    pub until: RunEnd,
    /// Set it to end the run (the binary sets it on SIGINT/SIGTERM).
    pub stop: Arc<AtomicBool>,
    /// Agents of the scenario not to start (tests of a robot that never comes up).
    pub skip_agents: Vec<u32>,
    pub startup_timeout: Duration,
    /// Observers to wait for before the first tick (see `SimOptions::wait_observers`).
    pub wait_observers: usize,
    /// Lockstep: longest wait for one tick's commands (plus `chain_allowance` per agent).
    pub cmd_timeout: Duration,
    /// Real time: the least and the most a tick may wait past its beat for a missing command
    /// (see `SimOptions::stretch`).
    pub stretch: StretchBounds,
    /// Record the run to this `.rrd` file (starts the Rerun logger, waited for before tick 0).
    pub record: Option<PathBuf>,
    /// Return every tick's poses (see `SimOptions::keep_trajectory`; off: constant memory).
    pub keep_trajectory: bool,
    /// Lockstep: the agents' barrier timeout and what it grows by per step of the chain before an
    /// agent (`common::barrier_timing`'s for lockstep); the simulator's command wait grows by the
    /// same allowance per agent. Real time: the clock's ([`RunOptions::agent_timing`]).
    pub barrier_timeout: Duration,
    pub chain_allowance: Duration,
    /// Robots whose agents share one Zenoh session (and, with `--processes`, one `agent`
    /// process): 1 (default) gives every agent its own; N or more puts them all on one.
    pub agents_per_session: usize,
}

impl RunOptions {
    pub fn new(fleet: &str, zenoh: ZenohArgs) -> Self {
        RunOptions {
            fleet: fleet.into(),
            zenoh,
            realtime: false,
            until: RunEnd::Arrived,
            stop: Arc::new(AtomicBool::new(false)),
            skip_agents: vec![],
            startup_timeout: Duration::from_secs(20),
            wait_observers: 0,
            cmd_timeout: Duration::from_secs(2),
            stretch: StretchBounds::default(),
            record: None,
            keep_trajectory: false,
            agents_per_session: 1,
            barrier_timeout: common::config::LOCKSTEP_BARRIER_TIMEOUT,
            chain_allowance: common::CHAIN_ALLOWANCE,
        }
    }

    /// Every agent's barrier timeout and chain allowance, embedded or as a process: in lockstep
    /// these options' (so that a test can shrink them); in real time none, and the agents take
    /// theirs from the clock, as one started by hand does (`common::barrier_timing`).
    pub fn agent_timing(&self) -> (Option<Duration>, Option<Duration>) {
        if self.realtime {
            (None, None)
        } else {
            (Some(self.barrier_timeout), Some(self.chain_allowance))
        }
    }

    /// The robots to start, grouped by session: consecutive ids of the scenario,
    /// `agents_per_session` to a group, the skipped ones left out.
    pub fn session_groups(&self, scenario: &Scenario) -> Vec<Vec<u32>> {
        let ids: Vec<u32> = scenario
            .ids()
            .into_iter()
            .filter(|id| !self.skip_agents.contains(id))
            .collect();
        ids.chunks(self.agents_per_session.max(1))
            .map(<[u32]>::to_vec)
            .collect()
    }
}

/// A free loopback TCP port (bound, read, released).
pub fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// The session flags of the simulator and of the agents, from the user's flags.
pub fn wiring(user: &ZenohArgs) -> anyhow::Result<(ZenohArgs, ZenohArgs)> {
    if !user.connect.is_empty() || user.config.is_some() {
        return Ok((user.clone(), user.clone()));
    }
    let listen = if user.listen.is_empty() {
        vec![format!("tcp/127.0.0.1:{}", free_port()?)]
    } else {
        user.listen.clone()
    };
    let sim = ZenohArgs {
        listen: listen.clone(),
        no_multicast_scouting: true,
        mode: user.mode.clone().or(Some("peer".into())),
        ..user.clone()
    };
    let connect = listen
        .iter()
        .map(|l| l.replace("0.0.0.0", "127.0.0.1"))
        .collect();
    let agents = ZenohArgs {
        listen: vec![],
        connect,
        no_multicast_scouting: true,
        mode: user.mode.clone().or(Some("peer".into())),
        ..user.clone()
    };
    Ok((sim, agents))
}

/// Runs the fleet in this process; returns the summary and the world's trajectory (empty unless
/// `opts.keep_trajectory`).
pub async fn run_embedded(
    scenario: &Scenario,
    opts: &RunOptions,
) -> anyhow::Result<(Summary, Vec<Vec<[f64; 3]>>)> {
    let (sim_args, agent_args) = wiring(&opts.zenoh)?;
    let sim_session = open(&sim_args).await?;
    let mut sim_opts = SimOptions::new(&opts.fleet);
    sim_opts.realtime = opts.realtime;
    sim_opts.until = opts.until;
    sim_opts.stop = opts.stop.clone();
    sim_opts.startup_timeout = opts.startup_timeout;
    sim_opts.wait_observers = opts.wait_observers + usize::from(opts.record.is_some());
    sim_opts.cmd_timeout = opts.cmd_timeout;
    sim_opts.chain_allowance = opts.chain_allowance;
    sim_opts.stretch = opts.stretch;
    sim_opts.keep_trajectory = opts.keep_trajectory;
    let sim = tokio::spawn(run_simulator(sim_session, scenario.clone(), sim_opts));
    let logger = match &opts.record {
        Some(path) => {
            let session = open(&agent_args).await?;
            let v = viewer::ViewerOptions {
                fleet: opts.fleet.clone(),
                save: Some(path.clone()),
                connect: None,
                startup_timeout: Duration::from_secs(30),
                stop_on_signal: false,
            };
            Some(tokio::spawn(viewer::run_viewer(session, v)))
        }
        None => None,
    };
    let mut agents = tokio::task::JoinSet::new();
    for group in opts.session_groups(scenario) {
        let session = open(&agent_args).await?;
        for id in group {
            let mut a = AgentOptions::new(id, &opts.fleet);
            (a.barrier_timeout, a.chain_allowance) = opts.agent_timing();
            let session = session.clone();
            agents.spawn(async move {
                run_agent(session, a)
                    .await
                    .with_context(|| format!("agent {id}"))
            });
        }
    }
    let result = sim.await.map_err(|e| anyhow!("simulator task: {e}"))??;
    // Agents stop on the final tick; give them a moment, then leave.
    let _ = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(r) = agents.join_next().await {
            if let Ok(Err(e)) = r {
                tracing::warn!("{e:#}");
            }
        }
    })
    .await;
    agents.abort_all();
    if let Some(l) = logger {
        // The logger closes the file after the summary and the agents' last events.
        match tokio::time::timeout(Duration::from_secs(30), l).await {
            Ok(Ok(Ok(_))) => {}
            Ok(Ok(Err(e))) => bail!("recording: {e:#}"),
            Ok(Err(e)) => bail!("recording task: {e}"),
            Err(_) => bail!("recording: the logger did not finish within 30 s"),
        }
    }
    Ok(result)
}

/// A workspace binary next to the running executable (or one directory up, for test and bench
/// executables, which cargo puts in `deps/`).
pub fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow!("no parent directory of {}", exe.display()))?;
    let candidates = [Some(dir.join(name)), dir.parent().map(|d| d.join(name))];
    candidates
        .into_iter()
        .flatten()
        .find(|p| p.exists())
        .ok_or_else(|| {
            anyhow!(
                "{} not found next to {} (build the workspace: cargo test --workspace --no-run)",
                name,
                exe.display()
            )
        })
}

/// Children in their own process group: a terminal's Ctrl-C reaches only the launcher, which
/// stops them in order.
fn own_process_group(c: &mut tokio::process::Command) {
    #[cfg(unix)]
    c.process_group(0);
}

/// SIGINT to a child: for the simulator, "stop the run".
fn interrupt(child: &tokio::process::Child) {
    #[cfg(unix)]
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) with a pid we spawned and have not reaped; it touches no memory.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGINT);
        }
    }
}

fn zenoh_flags(a: &ZenohArgs) -> Vec<String> {
    let mut v = Vec::new();
    if let Some(c) = &a.config {
        v.extend(["-c".into(), c.clone()]);
    }
    if let Some(m) = &a.mode {
        v.extend(["-m".into(), m.clone()]);
    }
    for e in &a.connect {
        v.extend(["-e".into(), e.clone()]);
    }
    for l in &a.listen {
        v.extend(["-l".into(), l.clone()]);
    }
    if a.no_multicast_scouting {
        v.push("--no-multicast-scouting".into());
    }
    v
}

/// Runs the fleet as child processes (`simulator`, one `agent` per session group, by default one
/// per robot).
///
/// Long, on purpose: each child's command line written out in full, so that what a user would
/// type to start a role by hand is readable here.
pub async fn run_processes(
    scenario_path: &Path,
    scenario: &Scenario,
    opts: &RunOptions,
    trace: Option<&Path>,
) -> anyhow::Result<Summary> {
    let (sim_args, agent_args) = wiring(&opts.zenoh)?;
    let summary_path = std::env::temp_dir().join(format!(
        "fleet-run-{}-{}.json",
        std::process::id(),
        free_port()?
    ));
    let mut sim = tokio::process::Command::new(sibling_binary("simulator")?);
    sim.arg("--scenario")
        .arg(scenario_path)
        .args(["--fleet", &opts.fleet])
        .arg("--summary")
        .arg(&summary_path);
    sim.args([
        "--startup-timeout-s",
        &opts.startup_timeout.as_secs_f64().to_string(),
    ]);
    sim.args([
        "--wait-observers",
        &(opts.wait_observers + usize::from(opts.record.is_some())).to_string(),
    ]);
    sim.args([
        "--cmd-timeout-ms",
        &opts.cmd_timeout.as_millis().to_string(),
    ]);
    sim.args([
        "--chain-allowance-ms",
        &opts.chain_allowance.as_millis().to_string(),
    ]);
    if let Some(t) = trace {
        sim.arg("--trace").arg(t);
    }
    if opts.realtime {
        sim.arg("--realtime");
        sim.args([
            "--min-stretch-ms",
            &opts.stretch.min.as_millis().to_string(),
            "--max-stretch-ms",
            &opts.stretch.max.as_millis().to_string(),
        ]);
    }
    sim.args(["--until", &opts.until.to_string()]);
    sim.args(zenoh_flags(&sim_args))
        .stdout(Stdio::null())
        .kill_on_drop(true);
    own_process_group(&mut sim);
    let mut sim = sim.spawn().context("starting simulator")?;
    let mut agents = Vec::new();
    for group in opts.session_groups(scenario) {
        let ids: Vec<String> = group.iter().map(u32::to_string).collect();
        let mut a = tokio::process::Command::new(sibling_binary("agent")?);
        a.args(["--id", &ids.join(","), "--fleet", &opts.fleet]);
        let (barrier, chain) = opts.agent_timing();
        if let Some(b) = barrier {
            a.args(["--barrier-timeout-ms", &b.as_millis().to_string()]);
        }
        if let Some(c) = chain {
            a.args(["--chain-allowance-ms", &c.as_millis().to_string()]);
        }
        a.args(zenoh_flags(&agent_args)).kill_on_drop(true);
        own_process_group(&mut a);
        agents.push(
            a.spawn()
                .with_context(|| format!("starting the agent of {}", ids.join(",")))?,
        );
    }
    let logger = match &opts.record {
        Some(path) => {
            let mut v = tokio::process::Command::new(sibling_binary("viewer")?);
            v.arg("--save")
                .arg(path)
                .args(["--fleet", &opts.fleet])
                .args(zenoh_flags(&agent_args))
                .kill_on_drop(true);
            own_process_group(&mut v);
            Some(v.spawn().context("starting viewer")?)
        }
        None => None,
    };
    let status = loop {
        if opts.stop.load(Ordering::SeqCst) {
            interrupt(&sim);
            break sim.wait().await?;
        }
        if let Ok(s) = tokio::time::timeout(Duration::from_millis(50), sim.wait()).await {
            break s?;
        }
    };
    if let Some(mut v) = logger {
        match tokio::time::timeout(Duration::from_secs(30), v.wait()).await {
            Ok(Ok(s)) if s.success() => {}
            Ok(Ok(s)) => bail!("viewer exited with {s}"),
            _ => bail!("the viewer did not finish within 30 s"),
        }
    }
    for mut a in agents {
        if tokio::time::timeout(Duration::from_secs(5), a.wait())
            .await
            .is_err()
        {
            let _ = a.kill().await;
        }
    }
    if !matches!(status.code(), Some(0) | Some(3)) {
        bail!("simulator exited with {status}");
    }
    let text = std::fs::read_to_string(&summary_path)
        .with_context(|| format!("reading {}", summary_path.display()))?;
    let _ = std::fs::remove_file(&summary_path);
    Ok(serde_json::from_str(&text)?)
}
