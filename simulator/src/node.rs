//! The simulator on Zenoh: owns time and the world, serves the scenario, scores the run.
//!
//! Lockstep (default): publish tick k (`sim/tick` with every state, and each `agent/{id}/state`),
//! wait for every alive agent's command for tick k (bounded by `cmd_timeout`), integrate, repeat —
//! deterministic and faster than real time. Real time: step on the wall clock every dt with the
//! latest command of each robot; a late command lands on the next tick, and a tick the clock has
//! already passed is dropped rather than run in a burst.
//!
//! When the run ends is [`RunEnd`]'s choice; a stop (the [`SimOptions::stop`] flag, set by the
//! binaries on SIGINT/SIGTERM, or a get on `sim/stop`) always ends it with a summary.

use crate::clock::Clock;
use crate::commands::CommandGate;
use crate::World;
use anyhow::anyhow;
use common::keys::Keys;
use common::messages::{Ended, EventKind, MetricsMsg, PlanMsg, Summary, TickMsg};
use common::{RunEnd, Scenario};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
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
    /// Lockstep: the longest wait for one tick's commands.
    pub cmd_timeout: Duration,
    /// An alive agent that missed this many ticks in a row is no longer waited for (its robot
    /// stands still) until it sends a command again: a hung agent slows the fleet only briefly.
    pub max_missed_ticks: u32,
    /// Real time: a robot whose latest command is more than this many ticks old is held (zero
    /// input) until its agent sends again — a dead or cut-off agent stops its robot (see
    /// [`crate::commands::CommandGate`]).
    pub watchdog_ticks: u64,
    /// Wait (within `startup_timeout`) for this many observers (`alive/observer/*` tokens:
    /// loggers, scripts) before the first tick, so that they miss nothing.
    pub wait_observers: usize,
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
            max_missed_ticks: 3,
            watchdog_ticks: 3,
            wait_observers: 0,
        }
    }
}

/// Statistics gathered from the agents' plans.
#[derive(Default)]
struct PlanStats {
    solve_us: Vec<u64>,
    /// Latest running totals per agent: (barrier_timeouts, fallbacks, detours).
    totals: BTreeMap<u32, (u64, u64, u64)>,
}

/// The whole run: returns the summary (also put on `sim/summary`). Also the world's trajectory.
pub async fn run_simulator(
    session: Session,
    scenario: Scenario,
    opts: SimOptions,
) -> anyhow::Result<(Summary, Vec<Vec<[f64; 3]>>)> {
    let keys = Keys::new(&opts.fleet);
    let z = |e: zenoh::Error| anyhow!("{e}");
    let scenario_json = serde_json::to_vec(&scenario)?;
    let queryable = session
        .declare_queryable(keys.sim_scenario())
        .await
        .map_err(z)?;
    let scenario_key = keys.sim_scenario();
    let serve = tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            let _ = q
                .reply(&scenario_key, scenario_json.clone())
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    });

    let ids: BTreeSet<u32> = scenario.ids().into_iter().collect();
    // Goals for robots that do not exist get an error reply here (agents answer their own).
    let goal_queryable = session
        .declare_queryable(keys.goals())
        .complete(false)
        .await
        .map_err(z)?;
    let (known, keys_g) = (ids.clone(), keys.clone());
    let unknown_goals = tokio::spawn(async move {
        while let Ok(q) = goal_queryable.recv_async().await {
            match keys_g.agent_id_of(q.key_expr().as_str()) {
                Some(i) if known.contains(&i) => {} // the agent answers
                other => {
                    let what = other
                        .map_or_else(|| format!("{:?}", q.key_expr().as_str()), |i| i.to_string());
                    let body = serde_json::json!({"ok": false, "error": format!("unknown agent id {what} (ids {known:?})")});
                    let _ = q
                        .reply_err(body.to_string())
                        .encoding(Encoding::APPLICATION_JSON)
                        .await;
                }
            }
        }
    });
    let stop_queryable = session
        .declare_queryable(keys.sim_stop())
        .await
        .map_err(z)?;
    let (stop_flag, stop_key) = (opts.stop.clone(), keys.sim_stop());
    let tick_now = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let tick_seen = tick_now.clone();
    let stopper = tokio::spawn(async move {
        while let Ok(q) = stop_queryable.recv_async().await {
            stop_flag.store(true, Ordering::SeqCst);
            let body = serde_json::json!({"ok": true, "tick": tick_seen.load(Ordering::SeqCst)});
            let _ = q
                .reply(&stop_key, body.to_string())
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    });
    let (_alive_sub, alive) = common::zenoh_args::alive_set(&session, &keys, "agent").await?;
    let observers = Arc::new(Mutex::new(BTreeSet::<String>::new()));
    let observers_cb = observers.clone();
    let _observer_sub = session
        .liveliness()
        .declare_subscriber(keys.alive_role("observer"))
        .history(true)
        .callback(move |s| {
            let mut o = observers_cb.lock().unwrap();
            match s.kind() {
                SampleKind::Put => o.insert(s.key_expr().to_string()),
                SampleKind::Delete => o.remove(s.key_expr().as_str()),
            };
        })
        .await
        .map_err(z)?;
    let stats = Arc::new(Mutex::new(PlanStats::default()));
    let stats_cb = stats.clone();
    let plan_tick = tick_now.clone();
    let horizon = scenario.controller.horizon;
    let plan_ids = scenario.ids();
    let _plan_sub = session
        .declare_subscriber(keys.plans())
        .callback(move |s| {
            // Only a plan of this tick (or the one before), of a robot of the scenario, with the
            // horizon's shape counts: a stranger's plan of cycle 2^64 - 1 once reset a robot's
            // running totals in the summary.
            if let Ok(p) = serde_json::from_slice::<PlanMsg>(&s.payload().to_bytes()) {
                let now = plan_tick.load(Ordering::SeqCst);
                if !plan_ids.contains(&p.id)
                    || p.poses.len() != horizon + 1
                    || p.cycle > now
                    || p.cycle.saturating_add(1) < now
                {
                    return;
                }
                let mut st = stats_cb.lock().unwrap();
                st.solve_us.push(p.solve_us);
                st.totals
                    .insert(p.id, (p.barrier_timeouts, p.fallbacks, p.detours));
            }
        })
        .await
        .map_err(z)?;
    let cmds = session.declare_subscriber(keys.cmds()).await.map_err(z)?;
    // Accepted goals change what "arrived" means for that robot.
    let events = session.declare_subscriber(keys.events()).await.map_err(z)?;
    // Ticks, states and the summary must never be dropped (see the agent's plan publisher).
    let tick_pub = session
        .declare_publisher(keys.sim_tick())
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(z)?;
    let metrics_pub = session
        .declare_publisher(keys.sim_metrics())
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(z)?;
    let mut state_pubs = BTreeMap::new();
    for &i in &ids {
        state_pubs.insert(
            i,
            session
                .declare_publisher(keys.state(i))
                .encoding(Encoding::APPLICATION_JSON)
                .congestion_control(CongestionControl::Block)
                .await
                .map_err(z)?,
        );
    }
    let _token = session
        .liveliness()
        .declare_token(keys.alive("simulator", "0"))
        .await
        .map_err(z)?;

    // Start when every agent of the scenario is alive, or after the start-up timeout.
    let deadline = Instant::now() + opts.startup_timeout;
    loop {
        let n = alive.lock().unwrap().intersection(&ids).count();
        let watching = observers.lock().unwrap().len();
        let stopped = opts.stop.load(Ordering::SeqCst);
        if (n == ids.len() && watching >= opts.wait_observers)
            || Instant::now() > deadline
            || stopped
        {
            tracing::info!(alive = n, expected = ids.len(), "simulator starting");
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let started = Instant::now();
    let mut world = World::new(&scenario);
    let mut trajectory = vec![world.states().iter().map(|s| s.pose).collect::<Vec<_>>()];
    let mut gate = CommandGate::new(
        ids.iter().copied(),
        opts.realtime,
        opts.watchdog_ticks,
        opts.max_missed_ticks,
    );
    let mut clock = Clock::new(
        opts.realtime,
        Duration::from_secs_f64(scenario.dt),
        opts.cmd_timeout,
        Instant::now(),
    );
    // Cheap accessors, not a whole summary, every tick.
    let metrics = |world: &World| MetricsMsg {
        tick: world.tick(),
        t: world.time(),
        min_distance: *world.min_distance_series().last().unwrap_or(&f64::INFINITY),
        collisions: world.collisions(),
        arrived: world.arrived(),
        d_safe: scenario.d_safe,
    };
    metrics_pub
        .put(serde_json::to_vec(&metrics(&world))?)
        .await
        .map_err(z)?;
    let finished = |world: &World| match opts.until {
        RunEnd::Arrived => world.done(),
        RunEnd::MaxTime => world.tick() >= scenario.max_ticks(),
        RunEnd::Stopped => false,
    };
    while !finished(&world) && !opts.stop.load(Ordering::SeqCst) {
        let k = world.tick();
        tick_now.store(k, Ordering::SeqCst);
        let states = world.states();
        for st in &states {
            state_pubs[&st.id]
                .put(serde_json::to_vec(st)?)
                .await
                .map_err(z)?;
        }
        tick_pub
            .put(serde_json::to_vec(&TickMsg {
                tick: k,
                t: world.time(),
                states,
                done: false,
            })?)
            .await
            .map_err(z)?;

        // Gather commands: all alive agents' for tick k (lockstep), or whatever came in by the
        // next wall-clock tick (real time).
        let (wait_until, dropped) = clock.deadline(Instant::now());
        if dropped {
            tracing::warn!(tick = k, "real time: behind the wall clock, ticks dropped");
        }
        loop {
            if gate.complete(&alive.lock().unwrap()) {
                break;
            }
            let remaining = wait_until.saturating_duration_since(Instant::now());
            if remaining.is_zero() {
                break;
            }
            match tokio::time::timeout(remaining, cmds.recv_async()).await {
                Ok(Ok(sample)) => {
                    let key_id = keys.agent_id_of(sample.key_expr().as_str());
                    // Rejections are counted by reason and reported once, at the end.
                    let _ = gate.offer(key_id, &sample.payload().to_bytes(), k);
                }
                Ok(Err(_)) => break,
                Err(_) => break,
            }
        }
        while let Ok(Some(sample)) = events.try_recv() {
            if let Ok(ev) =
                serde_json::from_slice::<common::messages::EventMsg>(&sample.payload().to_bytes())
            {
                // Only an event whose key matches its id counts (a rogue put for another
                // robot does not re-score it).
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
        let alive_now = alive.lock().unwrap().clone();
        let applied = gate.take(k, &alive_now);
        world.step(&applied);
        trajectory.push(world.states().iter().map(|s| s.pose).collect());
        metrics_pub
            .put(serde_json::to_vec(&metrics(&world))?)
            .await
            .map_err(z)?;
    }
    if gate.rejected_total() > 0 {
        tracing::warn!(rejected = ?gate.rejected, "ignored commands (malformed, wrong id, wrong tick)");
    }
    for st in world.states() {
        state_pubs[&st.id]
            .put(serde_json::to_vec(&st)?)
            .await
            .map_err(z)?;
    }
    // Let the last plans arrive, then tell the agents to stop.
    tokio::time::sleep(Duration::from_millis(50)).await;
    let done = TickMsg {
        tick: world.tick(),
        t: world.time(),
        states: world.states(),
        done: true,
    };
    tick_pub.put(serde_json::to_vec(&done)?).await.map_err(z)?;
    let summary = {
        let st = stats.lock().unwrap();
        let (bt, fb, de) = st
            .totals
            .values()
            .fold((0, 0, 0), |a, t| (a.0 + t.0, a.1 + t.1, a.2 + t.2));
        let mut s = world.summary(started.elapsed().as_secs_f64(), &st.solve_us, bt, fb, de);
        if opts.until != RunEnd::Arrived {
            // A run without an end of its own succeeds when nobody came too close.
            s.success = s.collisions == 0;
        }
        s.late_commands = gate.late;
        s.watchdog_holds = gate.held;
        s.rejected_commands += gate.rejected_total();
        if !finished(&world) {
            s.ended = Ended::Stopped;
        } else if opts.until == RunEnd::MaxTime {
            s.ended = Ended::MaxTime;
        }
        s
    };
    session
        .put(keys.sim_summary(), serde_json::to_vec(&summary)?)
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(z)?;
    // Dropping the session right after a put can discard what is still queued (seen: the last
    // tick and the summary never reached the logger); linger briefly so they go out.
    tokio::time::sleep(Duration::from_millis(250)).await;
    serve.abort();
    unknown_goals.abort();
    stopper.abort();
    Ok((summary, trajectory))
}
