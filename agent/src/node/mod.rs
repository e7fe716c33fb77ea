//! The agent on Zenoh: one robot's controller taking part in the sequence barrier.
//!
//! Per tick k (docs/design.md, "The sequence barrier"):
//! 1. `sim/tick` delivers every robot's state at tick k;
//! 2. the order is the alive agents (liveliness) sorted by id; unless we are the head we
//!    `get(agent/{pred}/plan?cycle=k)`, which the predecessor's queryable holds until its cycle-k
//!    plan exists (bounded by `barrier_timeout`; a predecessor whose token is gone is skipped);
//! 3. every neighbour's plan is fetched *by cycle* ([`neighbours::wanted_cycle`]: k before us in
//!    the order, k−1 after us), from the local cache or the neighbour's queryable, exactly as the
//!    reference loop hands it over; a neighbour without one is predicted from its state;
//! 4. solve, answer the barrier queries waiting for this cycle, put `plan`, put `cmd`.
//!
//! Parts: [`barrier`] (this agent's plans by cycle, and fetching others'), [`cache`] (neighbours'
//! published plans), [`goals`] (operators' goals), [`events`]; this file wires them to the
//! controller, one method per step of the cycle.

mod barrier;
mod cache;
mod events;
mod goals;
mod ticks;

use crate::{neighbours, Controller, Neighbour, Observation, Steering, StepOutput};
use anyhow::anyhow;
use barrier::{Barrier, Fetched};
use cache::{PlanCache, PlanSubscriptions};
use common::goal::GoalRequest;
use common::keys::Keys;
use common::messages::{EventKind, Pose, TickMsg};
use common::tasks::Tasks;
use common::zenoh_args::{fetch_scenario, AliveSet};
use common::{ControlStatus, Schedule};
use events::Events;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::Notify;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// How an agent node behaves; the defaults suit lockstep runs.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    pub id: u32,
    pub fleet: String,
    /// Longest wait for the predecessor's plan; `None` (the default): as the simulator's clock
    /// allows, read from each tick ([`common::barrier_timing`]: 2 s in lockstep, where the clock
    /// waits for us and this only guards against a hung predecessor; ¾ of the clock's stretch in
    /// real time).
    pub barrier_timeout: Option<Duration>,
    /// Added to `barrier_timeout` for each step of the cycle's chain before this agent; `None`:
    /// from the clock (`common::CHAIN_ALLOWANCE` in lockstep, zero in real time).
    pub chain_allowance: Option<Duration>,
    /// Longest wait for the simulator to serve the scenario at start-up.
    pub startup_timeout: Duration,
    /// How long the simulator's liveliness token may be gone before the agent gives up and exits.
    /// A token also vanishes when only this agent's own link drops (a reset, a router restart, a
    /// TLS link closing): zenoh reconnects and the token comes back. Exiting at once there left
    /// the robot held for the rest of the run (one link reset under load: the agent gone for
    /// good); a simulator that is really gone costs the agents this long before they exit.
    pub simulator_grace: Duration,
}

impl AgentOptions {
    pub fn new(id: u32, fleet: &str) -> Self {
        AgentOptions {
            id,
            fleet: fleet.into(),
            barrier_timeout: None,
            chain_allowance: None,
            startup_timeout: Duration::from_secs(30),
            simulator_grace: Duration::from_secs(5),
        }
    }
}

/// What an agent did, for its exit report.
#[derive(Debug, Clone, Default)]
pub struct AgentReport {
    pub cycles: u64,
    pub barrier_timeouts: u64,
    /// Cycles in which a late neighbour made the agent keep its previous plan.
    pub holds: u64,
    pub fallbacks: u64,
    /// Inbound messages refused (ticks out of range or broken, plans no cycle can use, goals
    /// that are not valid).
    pub rejected_inbound: u64,
    /// Alive neighbours predicted from their state because the plan the cycle needed had not
    /// come (late ones excepted: those make the agent hold; and skipped ones).
    pub missing_plans: u64,
    /// Neighbours whose barrier said they had skipped the cycle wanted of them (real time: they
    /// act on the newest tick), summed over cycles: known by their latest plan instead, without
    /// a wait (`neighbours::late`).
    pub skipped_by_neighbours: u64,
    /// Times the simulator's liveliness token went away (and maybe came back: see
    /// [`AgentOptions::simulator_grace`]).
    pub simulator_losses: u64,
}

/// Whether the simulator is still there (its liveliness token), and a wake-up when it goes or
/// comes back.
struct SimulatorWatch {
    alive: Arc<AtomicBool>,
    changed: Arc<Notify>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl SimulatorWatch {
    async fn new(session: &Session, keys: &Keys) -> anyhow::Result<Self> {
        let (alive, changed) = (Arc::new(AtomicBool::new(true)), Arc::new(Notify::new()));
        let (alive_cb, changed_cb) = (alive.clone(), changed.clone());
        let sub = session
            .liveliness()
            .declare_subscriber(keys.alive("simulator", "*"))
            .callback(move |s| {
                alive_cb.store(s.kind() == SampleKind::Put, Ordering::SeqCst);
                changed_cb.notify_one();
            })
            .await
            .map_err(|e| anyhow!("liveliness subscriber: {e}"))?;
        Ok(SimulatorWatch {
            alive,
            changed,
            _sub: sub,
        })
    }
}

/// One agent's state between cycles, and the handles a cycle works with.
struct AgentNode {
    session: Session,
    keys: Keys,
    id: u32,
    opts: AgentOptions,
    controller: Controller,
    /// Robots of the scenario, and the QP's horizon and time step (for admitting plans).
    ids: Vec<u32>,
    horizon: usize,
    dt: f64,
    barrier: Barrier,
    cache: PlanCache,
    /// Subscriptions on the plan keys of this agent's neighbours.
    plan_subs: PlanSubscriptions,
    events: Events,
    goals: goals::GoalIntake,
    alive: AliveSet,
    /// The latest cycle's tick, shared with the plan cache and the goal intake.
    current_tick: Arc<AtomicU64>,
    cmd_pub: Publisher<'static>,
    plan_pub: Publisher<'static>,
    report: AgentReport,
    last_tick: Option<u64>,
    /// Waypoints of the current route already reported as reached.
    reached: usize,
    /// The robot standing on this robot's goal, as last reported.
    blocked_by: Option<u32>,
    /// The robot this one made room for in the last cycle, if it was giving way.
    giving_way_to: Option<u32>,
    /// The predecessor whose barrier wait timed out, and the cycle it did: waited for briefly
    /// until it publishes again.
    silent_predecessor: Option<(u32, u64)>,
    /// Neighbours whose wanted plan of a cycle did not come, and that cycle: waited for briefly
    /// until they publish again.
    silent: std::collections::BTreeMap<u32, u64>,
}

/// How long a token of our id may linger before the agent takes it for another agent serving the
/// robot: zenoh's default lease, after which a session that died without closing its links (a
/// host gone) is dropped.
const PREDECESSOR_LINGER: Duration = Duration::from_secs(10);

/// Refuses to serve a robot that another agent already serves: two controllers for one robot
/// would each send it commands and publish plans for it, and a neighbour planning against one
/// while the robot follows the other is outside every safety argument. Seen before this check: a
/// second `agent --id 0` joined a running fleet and ran to its end.
///
/// Served means: its liveliness token is visible (through a router: always; peer to peer: only
/// over the links this session has by then, which was not enough under load), or a running
/// world's `sim/tick` — the simulator links to every agent — lists it alive (a tick is waited for
/// [`FIRST_TICK_WAIT`]; a lockstep world that has not started publishes none, and there nobody
/// can be serving the robot yet). A robot still served after [`PREDECESSOR_LINGER`] is refused:
/// a token that goes by then was a dead predecessor's (an agent restarted after its host died).
/// Two agents started for one id at the same instant are not caught.
async fn refuse_if_served(session: &Session, keys: &Keys, id: u32) -> anyhow::Result<()> {
    let key = keys.alive("agent", &id.to_string());
    let ticks = session
        .declare_subscriber(keys.sim_tick())
        .await
        .map_err(|e| anyhow!("tick subscriber: {e}"))?;
    let (started, mut warned) = (Instant::now(), false);
    loop {
        let replies = session
            .liveliness()
            .get(&key)
            .timeout(Duration::from_secs(1))
            .await
            .map_err(|e| anyhow!("liveliness get {key}: {e}"))?;
        let mut served = false;
        while let Ok(reply) = replies.recv_async().await {
            served |= reply.result().is_ok();
        }
        if !served {
            served = latest_tick_lists(&ticks, id, FIRST_TICK_WAIT).await;
        }
        if !served {
            return Ok(());
        }
        if started.elapsed() >= PREDECESSOR_LINGER {
            anyhow::bail!(
                "robot {id} is already served by another agent on this mesh (its token {key}, \
                 and the simulator's ticks, said so for {} s): stop that agent first, or start \
                 this one with another --id",
                PREDECESSOR_LINGER.as_secs()
            );
        }
        if !std::mem::replace(&mut warned, true) {
            tracing::warn!(
                id,
                "robot {id} is served by another agent: waiting up to {} s for it to go (a \
                 predecessor whose host died) before giving up",
                PREDECESSOR_LINGER.as_secs()
            );
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

/// How long [`refuse_if_served`] waits for a tick of a running world.
const FIRST_TICK_WAIT: Duration = Duration::from_millis(500);

/// Whether the newest `sim/tick` that comes within `wait` (after those already queued) lists
/// `id` among the agents alive.
async fn latest_tick_lists(
    ticks: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    id: u32,
    wait: Duration,
) -> bool {
    let mut newest: Option<TickMsg> = None;
    while let Ok(Some(s)) = ticks.try_recv() {
        newest = serde_json::from_slice(&s.payload().to_bytes())
            .ok()
            .or(newest);
    }
    if newest.is_none() {
        if let Ok(Ok(s)) = tokio::time::timeout(wait, ticks.recv_async()).await {
            newest = serde_json::from_slice(&s.payload().to_bytes()).ok();
        }
    }
    newest
        .and_then(|t| t.alive)
        .is_some_and(|alive| alive.contains(&id))
}

/// Runs one agent until the simulator says the run is over (or disappears).
///
/// Long, on purpose: a flat sequence of declarations whose order is the contract (the barrier
/// and the subscriptions before the liveliness token, so that whoever sees the token can rely on
/// them), then the tick loop; the cycle itself is [`AgentNode::cycle`].
pub async fn run_agent(session: Session, opts: AgentOptions) -> anyhow::Result<AgentReport> {
    let keys = Keys::new(&opts.fleet);
    let id = opts.id;
    let scenario = fetch_scenario(&session, &keys, opts.startup_timeout).await?;
    let spec = scenario.agent(id).ok_or_else(|| {
        anyhow!(
            "--id {id}: not an agent of scenario {} (ids {:?})",
            scenario.name,
            scenario.ids()
        )
    })?;
    let controller = Controller::new(
        spec,
        scenario.controller.clone(),
        scenario.dt,
        scenario.arena,
        scenario.robot_radius,
    );
    refuse_if_served(&session, &keys, id).await?;
    let (barrier, barrier_task) = Barrier::serve(&session, &keys, id).await?;
    // Aborted when this function returns, however it returns.
    let mut tasks = Tasks::new();
    tasks.push(barrier_task);
    let (_alive_sub, alive) = common::zenoh_args::alive_set(&session, &keys, "agent").await?;
    let simulator = SimulatorWatch::new(&session, &keys).await?;
    let current_tick = Arc::new(AtomicU64::new(0));
    let horizon = scenario.controller.horizon;
    let cache = PlanCache::new(horizon, scenario.ids(), current_tick.clone());
    let events = Events::new(&session, &keys, id);
    let (goal_intake, goal_tasks) = goals::serve(
        &session,
        &keys,
        id,
        scenario.arena,
        scenario.robot_radius,
        events.clone(),
        current_tick.clone(),
    )
    .await?;
    tasks.extend(goal_tasks);
    let ticks = session
        .declare_subscriber(keys.sim_tick())
        .await
        .map_err(|e| anyhow!("tick subscriber: {e}"))?;
    // Plans and commands are what neighbours, the simulator and every recording rely on: zenoh's
    // default for puts (`Drop` when a link's queue is full) would lose them under load. `Block`
    // waits instead; a stalled reader slows the fleet, which the barrier timeouts and the
    // simulator's watchdog already make safe (docs/design.md, "Delivery").
    let publisher = |key: String| {
        session
            .declare_publisher(key)
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(CongestionControl::Block)
    };
    let cmd_pub = publisher(keys.cmd(id)).await.map_err(|e| anyhow!("{e}"))?;
    let plan_pub = publisher(keys.plan(id)).await.map_err(|e| anyhow!("{e}"))?;
    // Declared last: whoever sees our token can rely on everything above.
    let _token = session
        .liveliness()
        .declare_token(keys.alive("agent", &id.to_string()))
        .await
        .map_err(|e| anyhow!("{e}"))?;
    tracing::info!(id, scenario = %scenario.name, "agent ready");

    let mut node = AgentNode {
        session: session.clone(),
        keys,
        id,
        opts,
        controller,
        ids: scenario.ids(),
        horizon,
        dt: scenario.dt,
        barrier,
        cache,
        plan_subs: PlanSubscriptions::default(),
        events,
        goals: goal_intake,
        alive,
        current_tick,
        cmd_pub,
        plan_pub,
        report: AgentReport::default(),
        last_tick: None,
        reached: 0,
        blocked_by: None,
        giving_way_to: None,
        silent_predecessor: None,
        silent: Default::default(),
    };
    let mut tick_gate = ticks::TickGate::new(scenario.ids(), scenario.dt);
    // Since when the simulator's token has been gone (`None` while it is there).
    let mut simulator_gone_since: Option<tokio::time::Instant> = None;
    let grace = node.opts.simulator_grace;
    loop {
        let give_up = simulator_gone_since.map(|t| t + grace);
        let sample = tokio::select! {
            s = ticks.recv_async() => match s { Ok(s) => s, Err(_) => break },
            _ = simulator.changed.notified() => {
                let alive = simulator.alive.load(Ordering::SeqCst);
                match (alive, simulator_gone_since) {
                    (false, None) => {
                        tracing::warn!(id, grace_s = grace.as_secs_f64(),
                            "the simulator's token is gone; waiting for it to come back");
                        node.report.simulator_losses += 1;
                        simulator_gone_since = Some(tokio::time::Instant::now());
                    }
                    (true, Some(since)) => {
                        tracing::info!(id, after_s = since.elapsed().as_secs_f64(),
                            "the simulator's token is back");
                        simulator_gone_since = None;
                    }
                    _ => {}
                }
                continue;
            }
            _ = async {
                match give_up {
                    Some(t) => tokio::time::sleep_until(t).await,
                    None => std::future::pending().await,
                }
            } => {
                if simulator.alive.load(Ordering::SeqCst) {
                    simulator_gone_since = None;
                    continue;
                }
                tracing::warn!(id, "the simulator is gone; the agent stops");
                break;
            }
        };
        // Ticks that queued while this agent was busy (frozen, not waited for, catching up): act
        // on the newest only. A plan for a tick the world has left would be stale on arrival.
        let mut newest = None;
        let mut next = Some(sample);
        while let Some(sample) = next {
            match tick_gate.admit(&sample.payload().to_bytes()) {
                Ok(tick) => newest = Some(tick),
                Err(why) => {
                    // Counted always, said once per kind: a flood of junk must not flood the log.
                    if tick_gate.rejected[why.label()] == 1 {
                        tracing::warn!(
                            id,
                            reason = why.label(),
                            "ignoring a sim/tick message (counted; said once per reason)"
                        );
                    }
                }
            }
            if newest.as_ref().is_some_and(|t: &TickMsg| t.done) {
                break;
            }
            next = ticks.try_recv().ok().flatten();
        }
        let Some(tick) = newest else { continue };
        node.report.rejected_inbound =
            tick_gate.rejected_total() + node.cache.rejected() + node.goals.rejected();
        if tick.done {
            node.last_progress(&tick).await;
            // Linger briefly before the token and the session go: what was just put may still be
            // queued (the simulator does the same after its summary), and observers take the
            // token's end for "its events are all out" (docs/design.md, "Recordings").
            tokio::time::sleep(LAST_EVENTS_LINGER).await;
            break;
        }
        node.cycle(&tick).await?;
    }
    let report = node.report;
    tracing::info!(
        id,
        cycles = report.cycles,
        barrier_timeouts = report.barrier_timeouts,
        holds = report.holds,
        missing_plans = report.missing_plans,
        skipped_by_neighbours = report.skipped_by_neighbours,
        simulator_losses = report.simulator_losses,
        rejected_ticks = ?tick_gate.rejected,
        rejected_plans = node.cache.rejected(),
        "agent done"
    );
    Ok(report)
}

impl AgentNode {
    /// One cycle: goals, barrier, neighbours, solve (or hold), events, publish.
    async fn cycle(&mut self, tick: &TickMsg) -> anyhow::Result<()> {
        let k = tick.tick;
        if self.last_tick.is_some_and(|t| k <= t) {
            return Ok(()); // a duplicate or stale tick
        }
        self.last_tick = Some(k);
        self.current_tick.store(k, Ordering::Relaxed);
        // Queries held for a cycle this agent skipped (it acts on the newest tick) get its latest
        // plan now: it will never publish theirs.
        self.barrier.begin_cycle(k).await;
        let Some(me) = tick.states.iter().find(|s| s.id == self.id) else {
            return Ok(());
        };
        self.apply_goals(k).await;
        let order = self.order(tick.alive.as_deref());
        let solve_order = self.solve_order(tick, &order);
        // Sequential: the ring's barrier, on the predecessor. Coloured rounds: no predecessor;
        // the fetch of the earlier rounds' plans below is the barrier.
        let sequential = self.controller.settings().schedule == Schedule::Sequential;
        // What this agent may wait for grows with the chain before it (docs/design.md, "The
        // sequence barrier").
        let steps_before = u32::try_from(solve_order.steps_before(self.id)).unwrap_or(u32::MAX);
        let (base, allowance) = self.barrier_timing(tick);
        let wait = base.saturating_add(allowance.saturating_mul(steps_before));
        let mut barrier_wait_us = if sequential {
            self.wait_for_predecessor(&order, k, base, wait).await
        } else {
            0
        };
        let fetching = Instant::now();
        let (neighbours, late) = self
            .observe_neighbours(tick, &order, &solve_order, wait)
            .await;
        if !sequential {
            barrier_wait_us = fetching.elapsed().as_micros() as u64;
        }
        let solve_started = common::messages::unix_us();
        let obs = Observation {
            tick: k,
            pose: me.pose,
            neighbours: &neighbours,
        };
        let mut out = if late.is_empty() {
            self.controller.step(&obs)
        } else {
            self.report.holds += 1;
            tracing::debug!(
                id = self.id,
                tick = k,
                ?late,
                "neighbours late: previous plan kept"
            );
            self.controller.hold(&obs)
        };
        out.plan.solve_started_unix_us = solve_started;
        out.plan.barrier_wait_us = barrier_wait_us;
        out.plan.barrier_timeouts = self.report.barrier_timeouts;
        out.plan.rejected_inbound = self.report.rejected_inbound;
        out.plan.missing_plans = self.report.missing_plans;
        out.plan.skipped_by_neighbours = self.report.skipped_by_neighbours;
        out.plan.plans_received = self.cache.received();
        self.report.cycles += 1;
        self.report.fallbacks = self.controller.fallbacks();
        self.cycle_events(k, &out, &me.pose).await;
        self.publish(out).await
    }

    /// The latest operator's goal that arrived since the last cycle (each replaces the whole
    /// route, so the ones it superseded are only counted, in its event's `superseded`).
    async fn apply_goals(&mut self, k: u64) {
        let Some((g, superseded)) = self.goals.take() else {
            return;
        };
        match g {
            GoalRequest::Route { waypoints, heading } => {
                self.controller.set_route(waypoints.clone(), heading);
                self.reached = 0;
                let mut detail = serde_json::json!({ "waypoints": waypoints, "heading": heading });
                if superseded > 0 {
                    detail["superseded"] = superseded.into();
                }
                self.events.put(k, EventKind::GoalAccepted, detail).await;
            }
            GoalRequest::Cancel => {
                self.controller.set_route(vec![], None);
                let detail = if superseded > 0 {
                    serde_json::json!({ "superseded": superseded })
                } else {
                    serde_json::Value::Null
                };
                self.events.put(k, EventKind::Cancelled, detail).await;
            }
        }
    }

    /// The sequence order: the alive agents, sorted by id, with us in it — as the tick says
    /// (the same for every agent), else as this agent's liveliness view says.
    fn order(&self, from_tick: Option<&[u32]>) -> Vec<u32> {
        let mut order: Vec<u32> = match from_tick {
            Some(alive) => alive.to_vec(),
            None => self.alive.lock().unwrap().iter().copied().collect(),
        };
        if !order.contains(&self.id) {
            order.push(self.id);
        }
        order.sort_unstable();
        order.dedup();
        order
    }

    /// This cycle's solve order, from the tick's states and order (the same at every agent).
    fn solve_order(&self, tick: &TickMsg, order: &[u32]) -> neighbours::SolveOrder {
        let s = self.controller.settings();
        let positions: Vec<(u32, [f64; 2])> = tick
            .states
            .iter()
            .map(|s| (s.id, [s.pose[0], s.pose[1]]))
            .collect();
        neighbours::SolveOrder::new(
            s.schedule,
            s.neighbours,
            order,
            &positions,
            s.neighbour_radius,
        )
    }

    /// The barrier timeout and chain allowance of this tick: this agent's own, where it was given
    /// them, else what the simulator's clock allows (the tick says whether it runs in real time).
    fn barrier_timing(&self, tick: &TickMsg) -> (Duration, Duration) {
        let (base, allowance) =
            common::barrier_timing(tick.max_stretch_ms.map(Duration::from_millis));
        (
            self.opts.barrier_timeout.unwrap_or(base),
            self.opts.chain_allowance.unwrap_or(allowance),
        )
    }

    /// The sequence barrier: waits (at most `wait`, or briefly — a tenth of `base` — for a
    /// predecessor that went silent) for the predecessor's plan of cycle `k`; returns the
    /// microseconds waited.
    async fn wait_for_predecessor(
        &mut self,
        order: &[u32],
        k: u64,
        base: Duration,
        wait: Duration,
    ) -> u64 {
        let started = Instant::now();
        let Some(p) = order.iter().copied().rfind(|&o| o < self.id) else {
            return 0;
        };
        // A predecessor we timed out on, and which has published nothing since, is waited for
        // briefly: a frozen or cut-off agent must not cost the rest of the ring a whole timeout
        // every cycle (in real time that would push every successor past the clock's stretch).
        if let Some((silent, since)) = self.silent_predecessor {
            let spoke = self
                .cache
                .lock()
                .keys()
                .any(|&(j, cy)| j == silent && cy >= since);
            if silent != p || spoke {
                self.silent_predecessor = None;
            }
        }
        let timeout = if self.silent_predecessor.is_some() {
            brief(base)
        } else {
            wait
        };
        let again = self.silent_predecessor.is_none();
        match barrier::get_plan(&self.session, &self.keys, p, k, timeout, again).await {
            Some(answer) => {
                // Its plan of k, or word that it skipped k: either way nothing more will come
                // of k, and `observe_neighbours` asks it again for what to make of it.
                self.silent_predecessor = None;
                self.admit(answer.into_plan())
            }
            None => {
                if self.silent_predecessor.is_none() {
                    self.silent_predecessor = Some((p, k));
                }
                self.report.barrier_timeouts += 1;
                // Logged at the 1st, 2nd, 4th, 8th, … timeout: an overloaded fleet times out
                // every tick, and the count is in every plan and the summary anyway.
                let n = self.report.barrier_timeouts;
                if n.is_power_of_two() {
                    tracing::warn!(
                        id = self.id,
                        pred = p,
                        tick = k,
                        timeouts = n,
                        "barrier timeout"
                    );
                }
            }
        }
        started.elapsed().as_micros() as u64
    }

    /// Caches a plan fetched from its robot's queryable, if the cache would take it published.
    fn admit(&self, plan: common::PlanMsg) {
        let now = self.current_tick.load(Ordering::SeqCst);
        if cache::admissible(&plan, Some(plan.id), self.horizon, &self.ids, now) {
            self.cache.insert(plan);
        }
    }

    /// The neighbours as the controller sees them, with exactly the plans the reference loop
    /// would use (fetched when the subscription has not brought them), and the late ones.
    async fn observe_neighbours(
        &mut self,
        tick: &TickMsg,
        order: &[u32],
        solve_order: &neighbours::SolveOrder,
        wait: Duration,
    ) -> (Vec<Neighbour>, Vec<u32>) {
        let (k, s) = (tick.tick, self.controller.settings());
        let positions: Vec<(u32, [f64; 2])> = tick
            .states
            .iter()
            .map(|s| (s.id, [s.pose[0], s.pose[1]]))
            .collect();
        let world_order: Vec<u32> = tick
            .states
            .iter()
            .map(|s| s.id)
            .filter(|i| order.contains(i))
            .collect();
        let ids = neighbours::select(
            s.neighbours,
            self.id,
            &world_order,
            &positions,
            s.neighbour_radius,
        );
        if let Err(e) = self
            .plan_subs
            .follow(&self.session, &self.keys, &self.cache, &ids, k)
            .await
        {
            tracing::warn!(id = self.id, "{e:#}");
        }
        let wanted: Vec<(u32, Option<u64>)> = ids
            .iter()
            .map(|&j| (j, neighbours::wanted_cycle(self.id, j, solve_order, k)))
            .collect();
        let missing: Vec<(u32, u64)> = {
            let c = self.cache.lock();
            wanted
                .iter()
                .filter_map(|&(j, cy)| cy.map(|cy| (j, cy)))
                .filter(|(j, cy)| order.contains(j) && !c.contains_key(&(*j, *cy)))
                .collect()
        };
        let sequential = s.schedule == Schedule::Sequential;
        // Sequential: the barrier already waited for the ring; this only fetches what the
        // subscription has not brought yet. Coloured: this is the barrier.
        let full = if sequential {
            wait.min(Duration::from_millis(500))
        } else {
            wait
        };
        let asks = self.asks(&missing, full);
        let fetched = barrier::get_plans(&self.session, &self.keys, &asks).await;
        let mut timed_out = false;
        // Neighbours that skipped the cycle wanted of them, and the cycle of the latest plan
        // their barrier answered with instead (`neighbours::late`).
        let mut skipped: std::collections::BTreeMap<u32, u64> = Default::default();
        for (p, &(j, cy)) in fetched.into_iter().zip(&missing) {
            match p {
                Some(answer) => {
                    self.silent.remove(&j);
                    if let Fetched::Skipped(p) = &answer {
                        skipped.insert(j, p.cycle);
                    }
                    self.admit(answer.into_plan())
                }
                None => {
                    timed_out |= cy == k;
                    self.silent.entry(j).or_insert(cy);
                }
            }
        }
        if timed_out && !sequential {
            self.report.barrier_timeouts += 1;
        }
        let idle_makes_room = self.controller.settings().idle_makes_room;
        let mut c = self.cache.lock();
        let observed = wanted
            .iter()
            .filter_map(|&(j, cy)| {
                let state = tick.states.iter().find(|s| s.id == j)?;
                let plan = cy
                    .and_then(|cy| c.get(&(j, cy)))
                    .or_else(|| skipped.get(&j).and_then(|&instead| c.get(&(j, instead))));
                Some(neighbours::observe(
                    j,
                    plan,
                    state,
                    k,
                    self.horizon,
                    self.dt,
                    idle_makes_room,
                ))
            })
            .collect();
        // A late neighbour (working, one cycle behind): keep our previous plan, see
        // `neighbours::late`.
        let late = neighbours::late(
            &wanted,
            order,
            |j, cy| c.contains_key(&(j, cy)),
            |j| skipped.contains_key(&j),
        );
        self.report.skipped_by_neighbours += skipped.len() as u64;
        self.report.missing_plans += wanted
            .iter()
            .filter(|&&(j, cy)| {
                cy.is_some_and(|cy| order.contains(&j) && !c.contains_key(&(j, cy)))
                    && !late.contains(&j)
                    && !skipped.contains_key(&j)
            })
            .count() as u64;
        // Nothing older than k − 2 is needed again (k − 2 tells a late neighbour from a dead one
        // at the next cycle).
        c.retain(|&(_, cy), _| cy.saturating_add(2) >= k);
        (observed, late)
    }

    /// The fetches of the plans that are `missing`: `(neighbour, cycle, ask again on an early
    /// empty answer, timeout)`. A neighbour whose plan of an earlier cycle did not come and which
    /// has published nothing since is asked once, for a tenth of `full`: a frozen or cut-off agent
    /// must not cost the others a whole wait every cycle. The wait is per neighbour, not one for
    /// all: with one shared timeout, a robot whose fetch also asked for plans still on their way
    /// (its earlier neighbours', in the same cycle) waited the whole `full` on the silent one
    /// every cycle — in real time 0.2 s a tick, 2.0 s of clock stretch over a 3 s SIGSTOP.
    fn asks(&mut self, missing: &[(u32, u64)], full: Duration) -> Vec<(u32, u64, bool, Duration)> {
        let cache = self.cache.lock();
        self.silent
            .retain(|&j, since| !cache.keys().any(|&(i, cy)| i == j && cy >= *since));
        missing
            .iter()
            .map(|&(j, cy)| {
                if self.silent.contains_key(&j) {
                    (j, cy, false, brief(full))
                } else {
                    (j, cy, true, full)
                }
            })
            .collect()
    }

    /// A fallback, a goal that became blocked or free, a trip to make room begun, waypoints
    /// reached.
    async fn cycle_events(&mut self, k: u64, out: &StepOutput, pose: &Pose) {
        if out.plan.status != ControlStatus::Solved && out.plan.status != ControlStatus::Idle {
            let detail = serde_json::json!(out.plan.status);
            self.events.put(k, EventKind::Fallback, detail).await;
        }
        let blocked_by = self.controller.blocked_by();
        if blocked_by != self.blocked_by {
            // Said once when it starts and once when it ends: never a silent wait.
            let (kind, by) = match blocked_by {
                Some(j) => (EventKind::GoalBlocked, Some(j)),
                None => (EventKind::GoalUnblocked, self.blocked_by),
            };
            self.events
                .put(k, kind, serde_json::json!({ "by": by }))
                .await;
            self.blocked_by = blocked_by;
        }
        let giving_way_to = match self.controller.steering().0 {
            Steering::GivingWay { to } => Some(to),
            _ => None,
        };
        if giving_way_to.is_some() && giving_way_to != self.giving_way_to {
            let detail = serde_json::json!({ "to": giving_way_to });
            self.events.put(k, EventKind::GivingWay, detail).await;
        }
        self.giving_way_to = giving_way_to;
        let progress = self.controller.route_progress(pose);
        self.events.progress(k, progress, &mut self.reached).await;
    }

    /// Releases the successors waiting on this cycle first (they are the critical path), then
    /// publishes the plan and the command.
    async fn publish(&mut self, mut out: StepOutput) -> anyhow::Result<()> {
        out.plan.published_unix_us = common::messages::unix_us();
        let plan_json = serde_json::to_vec(&out.plan)?;
        self.barrier.release(&out.plan, &plan_json).await;
        self.plan_pub
            .put(plan_json)
            .await
            .map_err(|e| anyhow!("put plan: {e}"))?;
        self.cmd_pub
            .put(serde_json::to_vec(&out.cmd)?)
            .await
            .map_err(|e| anyhow!("put cmd: {e}"))?;
        Ok(())
    }

    /// The final state can complete a route the last cycle did not see.
    async fn last_progress(&mut self, tick: &TickMsg) {
        if let Some(me) = tick.states.iter().find(|s| s.id == self.id) {
            let progress = self.controller.route_progress(&me.pose);
            self.events
                .progress(tick.tick, progress, &mut self.reached)
                .await;
        }
    }
}

/// How long an agent stays after its last events, before its token and session go.
const LAST_EVENTS_LINGER: Duration = Duration::from_millis(200);

/// How long an agent already found silent is waited for: a tenth of the whole wait, at least
/// 10 ms (it may have come back; a whole wait every cycle would stretch a real-time clock).
fn brief(full: Duration) -> Duration {
    (full / 10).max(Duration::from_millis(10))
}
