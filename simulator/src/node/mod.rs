//! The simulator on Zenoh: owns time and the world, serves the scenario, scores the run.
//!
//! Lockstep (default): publish tick k (`sim/tick` with every state, and each `agent/{id}/state`),
//! wait for every alive agent's command for tick k (bounded by `cmd_timeout`), integrate, repeat —
//! deterministic and faster than real time. Real time: the same, but never before the wall-clock
//! beat, and past it at most the clock's stretch, which follows the fleet's cycle
//! ([`crate::clock::Clock`]): a late fleet runs slower
//! than real time instead of driving on stale commands; a robot without its command at the end of
//! the window is held.
//!
//! When the run ends is [`RunEnd`]'s choice; a stop (the [`SimOptions::stop`] flag, set by the
//! binaries on SIGINT/SIGTERM, or a get on `sim/stop`) always ends it with a summary.

mod services;

use crate::clock::{Clock, StretchBounds, Window};
use crate::commands::CommandGate;
use crate::World;
use anyhow::anyhow;
use common::keys::Keys;
use common::messages::{Ended, EventKind, MetricsMsg, PlanMsg, Summary, TickMsg};
use common::metrics::LogHistogram;
use common::tasks::Tasks;
use common::zenoh_args::AliveSet;
use common::{RunEnd, Scenario};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::bytes::Encoding;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Sample, SampleKind};
use zenoh::Session;

#[derive(Debug, Clone)]
pub struct SimOptions {
    pub fleet: String,
    pub realtime: bool,
    pub until: RunEnd,
    /// Set it to end the run (after the current tick) with a final tick and a summary.
    pub stop: Arc<AtomicBool>,
    /// How long to wait for the scenario's agents to come alive before starting without the
    /// missing ones.
    pub startup_timeout: Duration,
    /// Lockstep: the longest wait for one tick's commands, before `chain_allowance` per agent is
    /// added.
    pub cmd_timeout: Duration,
    /// Lockstep: added to `cmd_timeout` per agent of the scenario — the agents' own allowance per
    /// step of the chain (`common::CHAIN_ALLOWANCE` by default), since a tick's last command comes
    /// after everyone's cycle.
    pub chain_allowance: Duration,
    /// An alive agent that missed this many ticks in a row is no longer waited for (its robot
    /// stands still) until it sends a command again: a hung agent slows the fleet only briefly.
    pub max_missed_ticks: u32,
    /// Real time: the least and the most a tick may wait past its beat for a missing command
    /// before the robot is held; between them the clock follows the fleet's cycle (see
    /// [`crate::clock::Clock`]).
    pub stretch: StretchBounds,
    /// Wait (within `startup_timeout`) for this many observers (`alive/observer/*` tokens:
    /// loggers, scripts) before the first tick, so that they miss nothing.
    pub wait_observers: usize,
    /// Keep every tick's poses and return them (for `--trace`, plots, tests). Off by default: a
    /// fleet that runs until it is stopped would grow without bound (24 bytes per robot-tick).
    pub keep_trajectory: bool,
}

impl SimOptions {
    pub fn new(fleet: &str) -> Self {
        SimOptions {
            fleet: fleet.into(),
            realtime: false,
            until: RunEnd::Arrived,
            stop: Arc::new(AtomicBool::new(false)),
            startup_timeout: Duration::from_secs(20),
            cmd_timeout: Duration::from_secs(2),
            chain_allowance: common::CHAIN_ALLOWANCE,
            max_missed_ticks: 3,
            stretch: StretchBounds::default(),
            wait_observers: 0,
            keep_trajectory: false,
        }
    }
}

/// Statistics gathered from the agents' plans.
#[derive(Default)]
struct PlanStats {
    /// Bounded: a fleet that runs until stopped keeps constant memory.
    solve_us: LogHistogram,
    /// Latest running totals per agent.
    totals: BTreeMap<u32, AgentTotals>,
}

/// One agent's running totals, as its latest plan carries them.
#[derive(Debug, Clone, Copy, Default)]
struct AgentTotals {
    barrier_timeouts: u64,
    fallbacks: u64,
    detours: u64,
    rejected_inbound: u64,
    missing_plans: u64,
    skipped_by_neighbours: u64,
    plans_received: u64,
}

fn z(e: zenoh::Error) -> anyhow::Error {
    anyhow!("{e}")
}

/// Who is watching: the `alive/observer/*` tokens.
async fn watch_observers(
    session: &Session,
    keys: &Keys,
) -> anyhow::Result<(Subscriber<()>, Arc<Mutex<BTreeSet<String>>>)> {
    let observers = Arc::new(Mutex::new(BTreeSet::<String>::new()));
    let set = observers.clone();
    let sub = session
        .liveliness()
        .declare_subscriber(keys.alive_role("observer"))
        .history(true)
        .callback(move |s| {
            let mut o = set.lock().unwrap();
            match s.kind() {
                SampleKind::Put => o.insert(s.key_expr().to_string()),
                SampleKind::Delete => o.remove(s.key_expr().as_str()),
            };
        })
        .await
        .map_err(z)?;
    Ok((sub, observers))
}

/// Solve times and running totals from the agents' plans, for the summary.
async fn watch_plans(
    session: &Session,
    keys: &Keys,
    scenario: &Scenario,
    tick_now: Arc<AtomicU64>,
) -> anyhow::Result<(Subscriber<()>, Arc<Mutex<PlanStats>>)> {
    let stats = Arc::new(Mutex::new(PlanStats::default()));
    let stats_cb = stats.clone();
    let horizon = scenario.controller.horizon;
    let plan_ids = scenario.ids();
    let sub = session
        .declare_subscriber(keys.plans())
        .callback(move |s| {
            // Only a plan of this tick (or the one before), of a robot of the scenario, with the
            // horizon's shape counts: a stranger's plan of cycle 2^64 - 1 once reset a robot's
            // running totals in the summary.
            if let Ok(p) = serde_json::from_slice::<PlanMsg>(&s.payload().to_bytes()) {
                let now = tick_now.load(Ordering::SeqCst);
                if !plan_ids.contains(&p.id)
                    || p.poses.len() != horizon + 1
                    || p.cycle > now
                    || p.cycle.saturating_add(1) < now
                {
                    return;
                }
                let mut st = stats_cb.lock().unwrap();
                st.solve_us.record(p.solve_us);
                st.totals.insert(
                    p.id,
                    AgentTotals {
                        barrier_timeouts: p.barrier_timeouts,
                        fallbacks: p.fallbacks,
                        detours: p.detours,
                        rejected_inbound: p.rejected_inbound,
                        missing_plans: p.missing_plans,
                        skipped_by_neighbours: p.skipped_by_neighbours,
                        plans_received: p.plans_received,
                    },
                );
            }
        })
        .await
        .map_err(z)?;
    Ok((sub, stats))
}

/// The simulator's publishers: the tick (with every state), the metrics, each robot's state.
/// Ticks, states and the summary must never be dropped (docs/design.md, "Delivery").
struct Outputs {
    tick: Publisher<'static>,
    metrics: Publisher<'static>,
    states: BTreeMap<u32, Publisher<'static>>,
    d_safe: f64,
}

impl Outputs {
    async fn declare(session: &Session, keys: &Keys, scenario: &Scenario) -> anyhow::Result<Self> {
        let publisher = |key: String| {
            session
                .declare_publisher(key)
                .encoding(Encoding::APPLICATION_JSON)
                .congestion_control(CongestionControl::Block)
        };
        let mut states = BTreeMap::new();
        for i in scenario.ids() {
            states.insert(i, publisher(keys.state(i)).await.map_err(z)?);
        }
        Ok(Outputs {
            tick: publisher(keys.sim_tick()).await.map_err(z)?,
            metrics: publisher(keys.sim_metrics()).await.map_err(z)?,
            states,
            d_safe: scenario.d_safe,
        })
    }

    /// Every robot's `agent/{id}/state`, then `sim/tick` (`done`: the run is over). Real time:
    /// `stretch` is the clock's for this tick, announced (agents take their waits from it).
    async fn tick(
        &self,
        world: &World,
        done: bool,
        alive: &AliveSet,
        stretch: Option<Duration>,
    ) -> anyhow::Result<()> {
        let states = world.states();
        for st in &states {
            self.states[&st.id]
                .put(serde_json::to_vec(st)?)
                .await
                .map_err(z)?;
        }
        let msg = TickMsg {
            tick: world.tick(),
            t: world.time(),
            states,
            done,
            alive: Some(alive.lock().unwrap().iter().copied().collect()),
            max_stretch_ms: stretch.map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX)),
        };
        self.tick.put(serde_json::to_vec(&msg)?).await.map_err(z)
    }

    /// `sim/metrics`: cheap accessors, not a whole summary, every tick.
    async fn metrics(&self, world: &World) -> anyhow::Result<()> {
        let m = MetricsMsg {
            tick: world.tick(),
            t: world.time(),
            min_distance: world.tick_min_distance(),
            collisions: world.collisions(),
            arrived: world.arrived(),
            d_safe: self.d_safe,
        };
        self.metrics.put(serde_json::to_vec(&m)?).await.map_err(z)
    }
}

/// Starts when every agent of the scenario is alive and `wait_observers` observers watch, or
/// after the start-up timeout, or on a stop.
async fn wait_for_start(
    ids: &BTreeSet<u32>,
    alive: &AliveSet,
    observers: &Mutex<BTreeSet<String>>,
    opts: &SimOptions,
) {
    let deadline = Instant::now() + opts.startup_timeout;
    loop {
        let n = alive.lock().unwrap().intersection(ids).count();
        let watching = observers.lock().unwrap().len();
        let stopped = opts.stop.load(Ordering::SeqCst);
        if (n == ids.len() && watching >= opts.wait_observers)
            || Instant::now() > deadline
            || stopped
        {
            tracing::info!(alive = n, expected = ids.len(), "simulator starting");
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Offers tick `k`'s commands to the gate within the clock's window: until it has all it waits
/// for, but not before `window.earliest` (real time keeps the beat), and not after
/// `window.latest`. Tells the clock when the tick's commands were complete and when a command
/// for the tick before came too late for it (what its stretch follows). Returns when it stopped
/// gathering.
async fn gather_commands(
    gate: &mut CommandGate,
    clock: &mut Clock,
    cmds: &Subscriber<FifoChannelHandler<Sample>>,
    alive: &AliveSet,
    keys: &Keys,
    k: u64,
    window: Window,
) -> Instant {
    let mut timed = false;
    loop {
        let now = Instant::now();
        let complete = gate.complete(&alive.lock().unwrap());
        if (complete && now >= window.earliest) || now >= window.latest {
            return now;
        }
        // Complete early (real time): sleep until the beat, still taking what comes in.
        let wake = if complete {
            window.earliest
        } else {
            window.latest
        };
        match tokio::time::timeout(wake - now, cmds.recv_async()).await {
            Ok(Ok(sample)) => {
                let key_id = keys.agent_id_of(sample.key_expr().as_str());
                // Rejections are counted by reason and reported once, at the end.
                let taken = gate.offer(key_id, &sample.payload().to_bytes(), k).is_ok();
                // The tick's cycle ends with the command that completes it — not with an agent
                // leaving the alive set, which also completes it.
                if taken && !timed && gate.complete(&alive.lock().unwrap()) {
                    clock.commands_complete(Instant::now());
                    timed = true;
                }
                if gate.take_just_late() {
                    clock.command_for_previous_tick(Instant::now());
                }
            }
            Ok(Err(_)) => return Instant::now(),
            Err(_) => {}
        }
    }
}

/// Real time: says in the log when the clock's stretch has doubled or halved since tick 1 or
/// since it last said it (an operator sees a fleet that has become slower than its least
/// stretch, and why its run is slower than real time). Returns the stretch last said.
fn say_stretch(now: Option<Duration>, said: Option<Duration>, tick: u64) -> Option<Duration> {
    // The first tick, with no cycle measured, may wait the most: not worth saying.
    let Some(stretch) = now.filter(|_| tick > 0) else {
        return said;
    };
    let changed = said.is_none_or(|s| stretch >= s * 2 || stretch * 2 <= s);
    if !changed {
        return said;
    }
    if said.is_some() {
        tracing::info!(
            tick,
            stretch_ms = stretch.as_millis() as u64,
            "the clock's stretch follows the fleet's cycle (1.5 x the longest of the last ticks)"
        );
    }
    Some(stretch)
}

/// Accepted goals and cancels change what "arrived" means for that robot. Only an event whose
/// key matches its id counts (a rogue put for another robot does not re-score it).
fn apply_events(
    events: &Subscriber<FifoChannelHandler<Sample>>,
    world: &mut World,
    keys: &Keys,
    ids: &BTreeSet<u32>,
) {
    while let Ok(Some(sample)) = events.try_recv() {
        let Ok(ev) =
            serde_json::from_slice::<common::messages::EventMsg>(&sample.payload().to_bytes())
        else {
            continue;
        };
        let own_key = keys.agent_id_of(sample.key_expr().as_str()) == Some(ev.id);
        if !own_key || !ids.contains(&ev.id) {
            continue;
        }
        match ev.kind {
            EventKind::GoalAccepted => {
                if let Ok(route) =
                    serde_json::from_value::<Vec<[f64; 2]>>(ev.detail["waypoints"].clone())
                {
                    world.set_route(ev.id, &route);
                }
            }
            EventKind::Cancelled => world.set_route(ev.id, &[]),
            _ => {}
        }
    }
}

/// Whether the run is over by its own rule (a stop is checked apart).
fn finished(world: &World, until: RunEnd, max_ticks: u64) -> bool {
    match until {
        RunEnd::Arrived => world.done(),
        RunEnd::MaxTime => world.tick() >= max_ticks,
        RunEnd::Stopped => false,
    }
}

/// The run's summary: the world's score, the agents' totals, the gate's counts, the ending.
fn summarize(
    world: &World,
    stats: &PlanStats,
    gate: &CommandGate,
    clock: &Clock,
    opts: &SimOptions,
    max_ticks: u64,
    wall_s: f64,
) -> Summary {
    let sum = |f: fn(&AgentTotals) -> u64| stats.totals.values().map(f).sum::<u64>();
    let mut s = world.summary(
        wall_s,
        &stats.solve_us,
        sum(|t| t.barrier_timeouts),
        sum(|t| t.fallbacks),
        sum(|t| t.detours),
    );
    s.rejected_by_agents = sum(|t| t.rejected_inbound);
    s.missing_plans = sum(|t| t.missing_plans);
    s.skipped_by_neighbours = sum(|t| t.skipped_by_neighbours);
    s.plans_received = sum(|t| t.plans_received);
    if opts.until != RunEnd::Arrived {
        // A run without an end of its own succeeds when nobody came too close.
        s.success = s.collisions == 0;
    }
    s.late_commands = gate.late;
    s.watchdog_holds = gate.held;
    let (stretched, stretch) = clock.stretch();
    s.stretched_ticks = stretched;
    s.stretch_s = stretch.as_secs_f64();
    s.peak_stretch_ms = u64::try_from(clock.peak_stretch().as_millis()).unwrap_or(u64::MAX);
    s.rejected_commands += gate.rejected_total();
    if !finished(world, opts.until, max_ticks) {
        s.ended = Ended::Stopped;
    } else if opts.until == RunEnd::MaxTime {
        s.ended = Ended::MaxTime;
    }
    s
}

/// The whole run: returns the summary (also put on `sim/summary`), and the world's trajectory
/// when `opts.keep_trajectory` (else empty).
///
/// Long, on purpose: the declarations in the order the contract needs (the liveliness token
/// last), then the tick loop, whose steps are the functions above.
pub async fn run_simulator(
    session: Session,
    scenario: Scenario,
    opts: SimOptions,
) -> anyhow::Result<(Summary, Vec<Vec<[f64; 3]>>)> {
    let keys = Keys::new(&opts.fleet);
    let ids: BTreeSet<u32> = scenario.ids().into_iter().collect();
    let tick_now = Arc::new(AtomicU64::new(0));
    // Aborted when this function returns, however it returns.
    let mut tasks = Tasks::new();
    tasks.push(services::scenario(&session, &keys, &scenario).await?);
    tasks.push(services::unknown_goals(&session, &keys, ids.clone()).await?);
    tasks.push(services::stop(&session, &keys, opts.stop.clone(), tick_now.clone()).await?);
    let (_alive_sub, alive) = common::zenoh_args::alive_set(&session, &keys, "agent").await?;
    let (_observer_sub, observers) = watch_observers(&session, &keys).await?;
    let (_plan_sub, stats) = watch_plans(&session, &keys, &scenario, tick_now.clone()).await?;
    let cmds = session.declare_subscriber(keys.cmds()).await.map_err(z)?;
    let events = session.declare_subscriber(keys.events()).await.map_err(z)?;
    let outputs = Outputs::declare(&session, &keys, &scenario).await?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive("simulator", "0"))
        .await
        .map_err(z)?;
    wait_for_start(&ids, &alive, &observers, &opts).await;

    let started = Instant::now();
    let max_ticks = scenario.max_ticks();
    let mut world = World::new(&scenario);
    let keep = opts.keep_trajectory;
    let mut trajectory = Vec::new();
    if keep {
        trajectory.push(world.states().iter().map(|s| s.pose).collect::<Vec<_>>());
    }
    let mut gate = CommandGate::new(ids.iter().copied(), opts.realtime, opts.max_missed_ticks);
    let mut clock = if opts.realtime {
        let dt = Duration::from_secs_f64(scenario.dt);
        Clock::real_time(dt, opts.stretch, Instant::now())
    } else {
        // The last command of a tick comes after everyone's cycle in the chain: the wait grows
        // with the fleet as the agents' barrier waits do.
        let n = u32::try_from(ids.len()).unwrap_or(u32::MAX);
        Clock::lockstep(
            opts.cmd_timeout
                .saturating_add(opts.chain_allowance.saturating_mul(n)),
        )
    };
    outputs.metrics(&world).await?;
    let mut said_stretch = None;
    while !finished(&world, opts.until, max_ticks) && !opts.stop.load(Ordering::SeqCst) {
        let k = world.tick();
        tick_now.store(k, Ordering::SeqCst);
        // All waited-for agents' commands for tick k, within the clock's window.
        let window = clock.window(Instant::now());
        said_stretch = say_stretch(clock.stretch_now(), said_stretch, k);
        outputs
            .tick(&world, false, &alive, clock.stretch_now())
            .await?;
        let stepped = gather_commands(&mut gate, &mut clock, &cmds, &alive, &keys, k, window).await;
        clock.stepped(stepped);
        apply_events(&events, &mut world, &keys, &ids);
        let alive_now = alive.lock().unwrap().clone();
        world.step(&gate.take(k, &alive_now));
        if keep {
            trajectory.push(world.states().iter().map(|s| s.pose).collect());
        }
        outputs.metrics(&world).await?;
    }
    if gate.rejected_total() > 0 {
        tracing::warn!(rejected = ?gate.rejected, "ignored commands (malformed, wrong id, wrong tick)");
    }
    // Let the last plans arrive, then tell the agents to stop.
    tokio::time::sleep(Duration::from_millis(50)).await;
    outputs
        .tick(&world, true, &alive, clock.stretch_now())
        .await?;
    let wall_s = started.elapsed().as_secs_f64();
    let summary = summarize(
        &world,
        &stats.lock().unwrap(),
        &gate,
        &clock,
        &opts,
        max_ticks,
        wall_s,
    );
    session
        .put(keys.sim_summary(), serde_json::to_vec(&summary)?)
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(z)?;
    // Dropping the session right after a put can discard what is still queued (seen: the last
    // tick and the summary never reached the logger); linger briefly so they go out.
    tokio::time::sleep(Duration::from_millis(250)).await;
    Ok((summary, trajectory))
}
