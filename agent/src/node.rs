//! The agent on Zenoh: one robot's controller taking part in the sequence barrier.
//!
//! Per tick k (docs/design.md, "The sequence barrier"):
//! 1. `sim/tick` delivers every robot's state at tick k;
//! 2. the order is the alive agents (liveliness) sorted by id; unless we are the head we
//!    `get(agent/{pred}/plan?cycle=k)`, which the predecessor's queryable holds until its cycle-k
//!    plan exists (bounded by `barrier_timeout`; a predecessor whose token is gone is skipped);
//! 3. every neighbour's plan is fetched *by cycle* (k before us in the order, k−1 after us), from the
//!    local cache or the neighbour's queryable, exactly as the reference loop would hand it over;
//!    a neighbour without one is predicted from its state;
//! 4. solve, answer the barrier queries waiting for this cycle, put `plan`, put `cmd`.

use crate::{neighbours, Controller, Neighbour, Observation};
use anyhow::anyhow;
use common::goal::{parse_goal, GoalRequest};
use common::keys::{cycle_param, Keys};
use common::messages::{EventKind, PlanMsg, TickMsg};
use common::zenoh_args::fetch_scenario;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::Notify;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, Query};
use zenoh::sample::SampleKind;
use zenoh::Session;

/// How an agent node behaves; the defaults suit lockstep runs.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    pub id: u32,
    pub fleet: String,
    /// Longest wait for the predecessor's plan. In lockstep the simulator's clock waits for us, so
    /// this only guards against a hung predecessor; in real time use a fraction of dt.
    pub barrier_timeout: Duration,
    /// Longest wait for the simulator to serve the scenario at start-up.
    pub startup_timeout: Duration,
}

impl AgentOptions {
    pub fn new(id: u32, fleet: &str) -> Self {
        AgentOptions {
            id,
            fleet: fleet.into(),
            barrier_timeout: Duration::from_secs(2),
            startup_timeout: Duration::from_secs(30),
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
}

/// Plans this agent has published, and barrier queries waiting for a future cycle.
#[derive(Default)]
struct PlanStore {
    plans: BTreeMap<u64, PlanMsg>,
    pending: Vec<(u64, Query)>,
}

impl PlanStore {
    /// The oldest stored plan with `cycle >= wanted` (a skipped cycle is answered by the next).
    fn answer_for(&self, wanted: u64) -> Option<&PlanMsg> {
        self.plans.range(wanted..).next().map(|(_, p)| p)
    }
}

const PLANS_KEPT: usize = 16;

/// Fetches `agent/{id}/plan?cycle={cycle}`: the first plan of that cycle or later, or `None` on
/// timeout or when no such agent answers.
async fn get_plan(
    session: &Session,
    keys: &Keys,
    id: u32,
    cycle: u64,
    timeout: Duration,
) -> Option<PlanMsg> {
    let replies = session
        .get(keys.plan_at_cycle(id, cycle))
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(plan) = serde_json::from_slice::<PlanMsg>(&sample.payload().to_bytes()) {
                if plan.id == id && plan.cycle >= cycle {
                    return Some(plan);
                }
            }
        }
    }
    None
}

/// Runs one agent until the simulator says the run is over (or disappears).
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
    let mut controller = Controller::new(
        spec,
        scenario.controller.clone(),
        scenario.dt,
        scenario.arena,
        scenario.robot_radius,
    );
    let settings = scenario.controller.clone();

    // Barrier queryable: answer at once if the cycle exists, else hold the query.
    let store = Arc::new(Mutex::new(PlanStore::default()));
    let queryable = session
        .declare_queryable(keys.plan(id))
        .await
        .map_err(|e| anyhow!("declare queryable: {e}"))?;
    let plan_key = keys.plan(id);
    let q_store = store.clone();
    let queryable_task = tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
            let wanted = cycle_param(query.parameters().as_str());
            let reply = {
                let mut st = q_store.lock().unwrap();
                let found = match wanted {
                    Some(c) => st.answer_for(c).cloned(),
                    None => st.plans.values().next_back().cloned(),
                };
                match (found, wanted) {
                    (Some(p), _) => Some(p),
                    (None, Some(c)) => {
                        st.pending.push((c, query.clone()));
                        None
                    }
                    (None, None) => None,
                }
            };
            if let Some(p) = reply {
                let _ = query
                    .reply(&plan_key, serde_json::to_vec(&p).unwrap())
                    .encoding(Encoding::APPLICATION_JSON)
                    .await;
            }
        }
    });

    // Membership: alive agents, by liveliness.
    let (_alive_sub, alive) = common::zenoh_args::alive_set(&session, &keys, "agent").await?;
    let sim_alive = Arc::new(Mutex::new(true));
    let sim_gone = Arc::new(Notify::new());
    let (sim_alive_cb, sim_gone_cb) = (sim_alive.clone(), sim_gone.clone());
    let _sim_sub = session
        .liveliness()
        .declare_subscriber(keys.alive("simulator", "*"))
        .callback(move |s| {
            if s.kind() == SampleKind::Delete {
                *sim_alive_cb.lock().unwrap() = false;
                sim_gone_cb.notify_one();
            }
        })
        .await
        .map_err(|e| anyhow!("liveliness subscriber: {e}"))?;

    // Plans from the subscription are cached by (id, cycle); they are used only when the cycle is
    // exactly the one the reference loop would use.
    let cache = Arc::new(Mutex::new(BTreeMap::<(u32, u64), PlanMsg>::new()));
    let cache_cb = cache.clone();
    let horizon = settings.horizon;
    // The tick of the latest cycle (for the plan cache's window, and for events raised outside
    // the cycle, such as rejected goals).
    let current_tick = Arc::new(AtomicU64::new(0));
    let cache_tick = current_tick.clone();
    let scenario_ids = scenario.ids();
    let keys_cb = keys.clone();
    let _plan_sub = session
        .declare_subscriber(keys.plans())
        .callback(move |s| {
            // Only a plan of the right shape (T + 1 finite poses, T inputs), of a robot of the
            // scenario, put on its own key, and of a cycle that could still be used (k − 2 ..= k + 1)
            // is kept: the cache holds at most 4 plans per robot whatever peers send (a stranger's
            // plan of cycle 2^64 − 1 once made every agent panic on `cycle + 1`).
            let now = cache_tick.load(Ordering::SeqCst);
            if let Ok(p) = serde_json::from_slice::<PlanMsg>(&s.payload().to_bytes()) {
                if p.poses.len() == horizon + 1
                    && p.inputs.len() == horizon
                    && p.poses.iter().flatten().all(|v| v.is_finite())
                    && scenario_ids.contains(&p.id)
                    && keys_cb.agent_id_of(s.key_expr().as_str()) == Some(p.id)
                    && p.cycle.saturating_add(2) >= now
                    && p.cycle <= now.saturating_add(1)
                {
                    let mut c = cache_cb.lock().unwrap();
                    c.insert((p.id, p.cycle), p);
                }
            }
        })
        .await
        .map_err(|e| anyhow!("plan subscriber: {e}"))?;
    // Operators' goals: validated where they arrive, applied at the start of the next cycle.
    let (goal_tx, mut goal_rx) = tokio::sync::mpsc::unbounded_channel::<GoalRequest>();
    // Complete: a get's default target (BestMatching) then always reaches this agent, never only
    // the simulator's catch-all for unknown ids (seen: every other get went unanswered).
    let goal_queryable = session
        .declare_queryable(keys.goal(id))
        .complete(true)
        .await
        .map_err(|e| anyhow!("goal queryable: {e}"))?;
    let goal_sub = session
        .declare_subscriber(keys.goal(id))
        .await
        .map_err(|e| anyhow!("goal subscriber: {e}"))?;
    let (arena, margin) = (scenario.arena, scenario.robot_radius);
    let goal_tasks = {
        let (s1, k1, tx1) = (session.clone(), keys.clone(), goal_tx.clone());
        let (t1, t2) = (current_tick.clone(), current_tick.clone());
        let get_task = tokio::spawn(async move {
            while let Ok(q) = goal_queryable.recv_async().await {
                let payload = q
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                match parse_goal(&payload, &arena, margin) {
                    Ok(g) => {
                        let _ = tx1.send(g.clone());
                        let body = serde_json::json!({"ok": true, "id": id, "goal": g});
                        let _ = q
                            .reply(k1.goal(id), body.to_string())
                            .encoding(Encoding::APPLICATION_JSON)
                            .await;
                    }
                    Err(e) => {
                        let body =
                            serde_json::json!({"ok": false, "id": id, "error": e.to_string()});
                        let _ = q
                            .reply_err(body.to_string())
                            .encoding(Encoding::APPLICATION_JSON)
                            .await;
                        put_event(
                            &s1,
                            &k1,
                            id,
                            t1.load(Ordering::Relaxed),
                            EventKind::GoalRejected,
                            serde_json::json!(e.to_string()),
                        )
                        .await;
                    }
                }
            }
        });
        let (s2, k2, tx2) = (session.clone(), keys.clone(), goal_tx);
        let put_task = tokio::spawn(async move {
            while let Ok(sample) = goal_sub.recv_async().await {
                match parse_goal(&sample.payload().to_bytes(), &arena, margin) {
                    Ok(g) => {
                        let _ = tx2.send(g);
                    }
                    Err(e) => {
                        put_event(
                            &s2,
                            &k2,
                            id,
                            t2.load(Ordering::Relaxed),
                            EventKind::GoalRejected,
                            serde_json::json!(e.to_string()),
                        )
                        .await
                    }
                }
            }
        });
        [get_task, put_task]
    };
    let ticks = session
        .declare_subscriber(keys.sim_tick())
        .await
        .map_err(|e| anyhow!("tick subscriber: {e}"))?;
    // Plans and commands are what neighbours, the simulator and every recording rely on: zenoh's
    // default for puts (`Drop` when a link's queue is full) lost one plan in 283 to a slow Python
    // observer on 2 cores. `Block` waits instead; a stalled reader slows the fleet, which the
    // barrier timeouts and the simulator's watchdog already make safe.
    let cmd_pub = session
        .declare_publisher(keys.cmd(id))
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow!("{e}"))?;
    let plan_pub = session
        .declare_publisher(keys.plan(id))
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow!("{e}"))?;
    // Declared last: whoever sees our token can rely on everything above.
    let _token = session
        .liveliness()
        .declare_token(keys.alive("agent", &id.to_string()))
        .await
        .map_err(|e| anyhow!("{e}"))?;
    tracing::info!(id, scenario = %scenario.name, "agent ready");

    let mut report = AgentReport::default();
    let mut last_tick: Option<u64> = None;
    // Waypoints of the current route already reported as reached.
    let mut reached = 0usize;
    // The robot standing on this robot's goal, as last reported.
    let mut blocked_by: Option<u32> = None;
    loop {
        let sample = tokio::select! {
            s = ticks.recv_async() => match s { Ok(s) => s, Err(_) => break },
            _ = sim_gone.notified() => break,
            _ = tokio::time::sleep(Duration::from_secs(30)) => {
                if !*sim_alive.lock().unwrap() { break }
                continue;
            }
        };
        let Ok(tick) = serde_json::from_slice::<TickMsg>(&sample.payload().to_bytes()) else {
            tracing::warn!("ignoring a malformed sim/tick message");
            continue;
        };
        if tick.done {
            // The final state can complete a route the last cycle did not see.
            if let Some(me) = tick.states.iter().find(|s| s.id == id) {
                report_progress(
                    &session,
                    &keys,
                    id,
                    tick.tick,
                    controller.route_progress(&me.pose),
                    &mut reached,
                )
                .await;
            }
            break;
        }
        if last_tick.is_some_and(|t| tick.tick <= t) {
            continue; // a duplicate or stale tick
        }
        last_tick = Some(tick.tick);
        let k = tick.tick;
        current_tick.store(k, Ordering::Relaxed);
        let Some(me) = tick.states.iter().find(|s| s.id == id) else {
            continue;
        };
        while let Ok(g) = goal_rx.try_recv() {
            match g {
                GoalRequest::Route { waypoints, heading } => {
                    controller.set_route(waypoints.clone(), heading);
                    reached = 0;
                    put_event(
                        &session,
                        &keys,
                        id,
                        k,
                        EventKind::GoalAccepted,
                        serde_json::json!({ "waypoints": waypoints, "heading": heading }),
                    )
                    .await;
                }
                GoalRequest::Cancel => {
                    controller.set_route(vec![], None);
                    put_event(
                        &session,
                        &keys,
                        id,
                        k,
                        EventKind::Cancelled,
                        serde_json::Value::Null,
                    )
                    .await;
                }
            }
        }
        let mut order: Vec<u32> = alive.lock().unwrap().iter().copied().collect();
        if !order.contains(&id) {
            order.push(id);
            order.sort_unstable();
        }

        // The sequence barrier.
        let wait_started = Instant::now();
        let pred = order.iter().copied().rfind(|&o| o < id);
        if let Some(p) = pred {
            match get_plan(&session, &keys, p, k, opts.barrier_timeout).await {
                Some(plan) => {
                    cache.lock().unwrap().insert((plan.id, plan.cycle), plan);
                }
                None => {
                    report.barrier_timeouts += 1;
                    // Logged at the 1st, 2nd, 4th, 8th, … timeout: an overloaded fleet times out
                    // every tick, and the count is in every plan and the summary anyway.
                    let n = report.barrier_timeouts;
                    if n.is_power_of_two() {
                        tracing::warn!(id, pred = p, tick = k, timeouts = n, "barrier timeout");
                    }
                }
            }
        }
        let barrier_wait_us = wait_started.elapsed().as_micros() as u64;

        // Neighbours and exactly the plans the reference loop would use.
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
            settings.neighbours,
            id,
            &world_order,
            &positions,
            settings.neighbour_radius,
        );
        let wanted: Vec<(u32, Option<u64>)> = ids
            .iter()
            .map(|&j| {
                let before_us = order.contains(&j) && j < id;
                (j, if before_us { Some(k) } else { k.checked_sub(1) })
            })
            .collect();
        let missing: Vec<(u32, u64)> = {
            let c = cache.lock().unwrap();
            wanted
                .iter()
                .filter_map(|&(j, c_)| {
                    c_.filter(|cy| order.contains(&j) && !c.contains_key(&(j, *cy)))
                        .map(|cy| (j, cy))
                })
                .collect()
        };
        let fetched = futures_join(
            &session,
            &keys,
            &missing,
            opts.barrier_timeout.min(Duration::from_millis(500)),
        )
        .await;
        let (neighbours, late): (Vec<Neighbour>, Vec<u32>) = {
            let mut c = cache.lock().unwrap();
            for p in fetched.into_iter().flatten() {
                c.insert((p.id, p.cycle), p);
            }
            let out = wanted
                .iter()
                .filter_map(|&(j, cy)| {
                    let state = tick.states.iter().find(|s| s.id == j)?;
                    let plan = cy.and_then(|cy| c.get(&(j, cy)));
                    Some(neighbours::observe(
                        j,
                        plan,
                        state,
                        k,
                        settings.horizon,
                        scenario.dt,
                    ))
                })
                .collect();
            // A late neighbour (working, one cycle behind): keep our previous plan, see
            // `neighbours::late`.
            let late = neighbours::late(&wanted, &order, |j, cy| c.contains_key(&(j, cy)));
            // Nothing older than k − 2 is needed again (k − 2 tells a late neighbour from a
            // dead one at the next cycle).
            c.retain(|&(_, cy), _| cy.saturating_add(2) >= k);
            (out, late)
        };

        let solve_started = common::messages::unix_us();
        let obs = Observation {
            tick: k,
            pose: me.pose,
            neighbours: &neighbours,
        };
        let mut out = if late.is_empty() {
            controller.step(&obs)
        } else {
            report.holds += 1;
            tracing::debug!(id, tick = k, ?late, "neighbours late: previous plan kept");
            controller.hold(&obs)
        };
        out.plan.solve_started_unix_us = solve_started;
        out.plan.barrier_wait_us = barrier_wait_us;
        out.plan.barrier_timeouts = report.barrier_timeouts;
        report.cycles += 1;
        report.fallbacks = controller.fallbacks();
        if out.plan.status != common::ControlStatus::Solved
            && out.plan.status != common::ControlStatus::Idle
        {
            put_event(
                &session,
                &keys,
                id,
                k,
                EventKind::Fallback,
                serde_json::json!(out.plan.status),
            )
            .await;
        }
        if controller.blocked_by() != blocked_by {
            // Said once when it starts and once when it ends: never a silent wait.
            let (kind, by) = match controller.blocked_by() {
                Some(j) => (EventKind::GoalBlocked, Some(j)),
                None => (EventKind::GoalUnblocked, blocked_by),
            };
            put_event(
                &session,
                &keys,
                id,
                k,
                kind,
                serde_json::json!({ "by": by }),
            )
            .await;
            blocked_by = controller.blocked_by();
        }
        report_progress(
            &session,
            &keys,
            id,
            k,
            controller.route_progress(&me.pose),
            &mut reached,
        )
        .await;
        // Release the successors waiting on this cycle first (they are the critical path), then
        // publish the plan and the command.
        out.plan.published_unix_us = common::messages::unix_us();
        let plan_json = serde_json::to_vec(&out.plan)?;
        let due: Vec<Query> = {
            let mut st = store.lock().unwrap();
            st.plans.insert(out.plan.cycle, out.plan.clone());
            while st.plans.len() > PLANS_KEPT {
                let first = *st.plans.keys().next().unwrap();
                st.plans.remove(&first);
            }
            let (due, keep): (Vec<_>, Vec<_>) = std::mem::take(&mut st.pending)
                .into_iter()
                .partition(|(c, _)| *c <= out.plan.cycle);
            st.pending = keep;
            due.into_iter().map(|(_, q)| q).collect()
        };
        for q in due {
            let _ = q
                .reply(keys.plan(id), plan_json.clone())
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
        plan_pub
            .put(plan_json)
            .await
            .map_err(|e| anyhow!("put plan: {e}"))?;
        cmd_pub
            .put(serde_json::to_vec(&out.cmd)?)
            .await
            .map_err(|e| anyhow!("put cmd: {e}"))?;
    }
    queryable_task.abort();
    for t in goal_tasks {
        t.abort();
    }
    tracing::info!(
        id,
        cycles = report.cycles,
        barrier_timeouts = report.barrier_timeouts,
        holds = report.holds,
        "agent done"
    );
    Ok(report)
}

/// Puts an event on `agent/{id}/event` (best effort: an event that cannot be sent is logged).
async fn put_event(
    session: &Session,
    keys: &Keys,
    id: u32,
    tick: u64,
    kind: EventKind,
    detail: serde_json::Value,
) {
    let ev = common::messages::EventMsg {
        id,
        tick,
        kind,
        detail,
    };
    if let Err(e) = session
        .put(keys.event(id), serde_json::to_vec(&ev).unwrap_or_default())
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
    {
        tracing::warn!(id, "event {kind}: {e}");
    }
}

/// Events for the waypoints reached since the last report (`reached` counts them).
async fn report_progress(
    session: &Session,
    keys: &Keys,
    id: u32,
    tick: u64,
    (done, len): (usize, usize),
    reached: &mut usize,
) {
    while *reached < done {
        put_event(
            session,
            keys,
            id,
            tick,
            EventKind::GoalReached,
            serde_json::json!({ "waypoint": *reached }),
        )
        .await;
        *reached += 1;
        if *reached == len {
            put_event(
                session,
                keys,
                id,
                tick,
                EventKind::RouteFinished,
                serde_json::Value::Null,
            )
            .await;
        }
    }
}

/// Fetches several plans concurrently.
async fn futures_join(
    session: &Session,
    keys: &Keys,
    wanted: &[(u32, u64)],
    timeout: Duration,
) -> Vec<Option<PlanMsg>> {
    let mut set = tokio::task::JoinSet::new();
    for (i, &(j, cy)) in wanted.iter().enumerate() {
        let (s, k) = (session.clone(), keys.clone());
        set.spawn(async move { (i, get_plan(&s, &k, j, cy, timeout).await) });
    }
    let mut out = vec![None; wanted.len()];
    while let Some(Ok((i, p))) = set.join_next().await {
        out[i] = p;
    }
    out
}
