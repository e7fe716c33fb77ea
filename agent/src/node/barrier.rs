//! The sequence barrier over Zenoh (docs/design.md, "The sequence barrier"): this agent's plans
//! served by cycle on its queryable `agent/{id}/plan?cycle=k`, a query for a cycle not solved yet
//! held until it is (or until the agent moves past it: it skipped it, real time), and the fetch
//! of another agent's plan of a given cycle.

use common::keys::{cycle_param, Keys};
use common::messages::PlanMsg;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::task::JoinHandle;
use zenoh::bytes::Encoding;
use zenoh::query::{ConsolidationMode, Query};
use zenoh::Session;

/// Plans kept for late queries (a successor asking for an older cycle still gets the one after).
const PLANS_KEPT: usize = 16;
/// Barrier queries held at most. Only a predecessor's successors (one per cycle) should ever wait
/// here; beyond the bound, the query for the farthest cycle is dropped (its asker's timeout ends
/// it), so a flood of queries for cycles nobody will reach cannot grow the agent or push out the
/// successor's query.
const PENDING_KEPT: usize = 64;
/// A query for a cycle further than this beyond our latest plan is not held (no such cycle is
/// coming soon; the asker's timeout ends it).
const PENDING_AHEAD: u64 = 100;

/// Plans this agent has published, the barrier queries waiting for a cycle not published yet
/// (`Q`: a zenoh [`Query`]; plain values in the unit tests), and the tick it is acting on.
struct PlanStore<Q> {
    plans: BTreeMap<u64, PlanMsg>,
    pending: Vec<(u64, Q)>,
    /// The tick of the cycle in progress (or last finished). Ticks acted on only increase, and a
    /// cycle publishes only its own tick's plan, so no plan of an earlier cycle that is not in
    /// `plans` will ever be published.
    acting_on: Option<u64>,
}

impl<Q> Default for PlanStore<Q> {
    fn default() -> Self {
        PlanStore {
            plans: BTreeMap::new(),
            pending: Vec::new(),
            acting_on: None,
        }
    }
}

impl<Q> PlanStore<Q> {
    /// The answer to a query for cycle `wanted`, if there is one now: the oldest stored plan with
    /// `cycle >= wanted` (a skipped cycle is answered by the next), or — when this agent acts on
    /// a later tick and has published nothing of `wanted` or later — its latest plan: it skipped
    /// `wanted` (real time: it acts on the newest tick) and will never publish it, so holding the
    /// query would only make the asker wait out its timeout (docs/design.md, "Real time").
    fn answer_for(&self, wanted: u64) -> Option<&PlanMsg> {
        if let Some((_, p)) = self.plans.range(wanted..).next() {
            return Some(p);
        }
        if self.acting_on.is_some_and(|t| t > wanted) {
            return self.plans.values().next_back();
        }
        None
    }

    /// A query for `wanted` (`None`: the latest plan): the plan to answer with now, or the query
    /// held ([`PlanStore::hold`]) until a plan or a later tick answers it.
    fn ask(&mut self, wanted: Option<u64>, query: Q) -> Option<(PlanMsg, Q)> {
        let found = match wanted {
            Some(c) => self.answer_for(c).cloned(),
            None => self.plans.values().next_back().cloned(),
        };
        match (found, wanted) {
            (Some(p), _) => Some((p, query)),
            (None, Some(c)) => {
                let latest = self.plans.keys().next_back().copied();
                Self::hold(&mut self.pending, latest, c, query);
                None
            }
            (None, None) => None,
        }
    }

    /// This agent starts acting on `tick`: the held queries for cycles before it will never get
    /// a plan of their own, and are answered now with the latest plan ([`PlanStore::answer_for`]).
    fn begin_cycle(&mut self, tick: u64) -> Option<(PlanMsg, Vec<Q>)> {
        // The node acts only on ticks after the last (`AgentNode::cycle`); a tick that went back
        // would make "skipped" untrue, so the store keeps the furthest.
        let acting_on = self.acting_on.map_or(tick, |t| t.max(tick));
        self.acting_on = Some(acting_on);
        let latest = self.plans.values().next_back().cloned()?; // none yet: the first answers
        let (skipped, keep): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending)
            .into_iter()
            .partition(|(c, _)| *c < acting_on);
        self.pending = keep;
        let skipped: Vec<Q> = skipped.into_iter().map(|(_, q)| q).collect();
        (!skipped.is_empty()).then_some((latest, skipped))
    }

    /// Stores this cycle's plan; returns the held queries it answers (its cycle or earlier).
    fn publish(&mut self, plan: &PlanMsg) -> Vec<Q> {
        self.plans.insert(plan.cycle, plan.clone());
        while self.plans.len() > PLANS_KEPT {
            self.plans.pop_first();
        }
        let (due, keep): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending)
            .into_iter()
            .partition(|(c, _)| *c <= plan.cycle);
        self.pending = keep;
        due.into_iter().map(|(_, q)| q).collect()
    }

    /// Holds a query for a cycle not published yet, within [`PENDING_AHEAD`] of the latest plan
    /// and [`PENDING_KEPT`] queries (the farthest cycle goes first). A query not held is dropped,
    /// which ends it without a reply.
    fn hold(pending: &mut Vec<(u64, Q)>, latest: Option<u64>, cycle: u64, query: Q) {
        if latest.is_some_and(|l| cycle > l.saturating_add(PENDING_AHEAD)) {
            return;
        }
        pending.push((cycle, query));
        if pending.len() > PENDING_KEPT {
            let farthest = (0..pending.len()).max_by_key(|&i| pending[i].0).unwrap();
            pending.swap_remove(farthest);
        }
    }
}

/// This agent's side of the barrier: its queryable and the plans it answers with.
pub struct Barrier {
    store: Arc<Mutex<PlanStore<Query>>>,
    key: String,
}

impl Barrier {
    /// Declares `agent/{id}/plan` and serves it: a query for a cycle that exists (or that this
    /// agent skipped) is answered at once, one for a later cycle is held until
    /// [`Barrier::release`] of that cycle or [`Barrier::begin_cycle`] of a later one. Returns the
    /// serving task, for the caller to abort.
    pub async fn serve(
        session: &Session,
        keys: &Keys,
        id: u32,
    ) -> anyhow::Result<(Self, JoinHandle<()>)> {
        let store = Arc::new(Mutex::new(PlanStore::default()));
        let queryable = session
            .declare_queryable(keys.plan(id))
            .await
            .map_err(|e| anyhow::anyhow!("declare queryable: {e}"))?;
        let (key, q_store) = (keys.plan(id), store.clone());
        let task = tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                let wanted = cycle_param(query.parameters().as_str());
                let now = q_store.lock().unwrap().ask(wanted, query);
                if let Some((p, query)) = now {
                    reply(&query, &key, &serde_json::to_vec(&p).unwrap()).await;
                }
            }
        });
        let barrier = Barrier {
            store,
            key: keys.plan(id),
        };
        Ok((barrier, task))
    }

    /// This agent starts acting on `tick`: held queries for the cycles it skipped get its latest
    /// plan now ([`PlanStore::begin_cycle`]).
    pub async fn begin_cycle(&self, tick: u64) {
        let skipped = self.store.lock().unwrap().begin_cycle(tick);
        if let Some((latest, queries)) = skipped {
            let json = serde_json::to_vec(&latest).unwrap();
            for q in queries {
                reply(&q, &self.key, &json).await;
            }
        }
    }

    /// Stores this cycle's plan and releases the queries waiting for it (or an earlier cycle):
    /// the successors are the critical path, so this comes before the plan's publication.
    pub async fn release(&self, plan: &PlanMsg, plan_json: &[u8]) {
        let due = self.store.lock().unwrap().publish(plan);
        for q in due {
            reply(&q, &self.key, plan_json).await;
        }
    }
}

/// Answers one barrier query with a plan (a lost reply is the asker's timeout).
async fn reply(query: &Query, key: &str, plan_json: &[u8]) {
    let _ = query
        .reply(key, plan_json.to_vec())
        .encoding(Encoding::APPLICATION_JSON)
        .await;
}

/// What an agent's queryable answered for a cycle.
#[derive(Debug, Clone)]
pub enum Fetched {
    /// Its plan of the cycle asked.
    Plan(PlanMsg),
    /// It has moved past the cycle asked without publishing a plan of it, so it never will: its
    /// latest plan instead (of an earlier cycle), or the first one after the cycle asked when
    /// that is already out. Such an agent is not *late* (`neighbours::late`).
    Skipped(PlanMsg),
}

impl Fetched {
    pub fn into_plan(self) -> PlanMsg {
        match self {
            Fetched::Plan(p) | Fetched::Skipped(p) => p,
        }
    }
}

/// Fetches `agent/{id}/plan?cycle={cycle}`: its plan of that cycle, or word that it skipped the
/// cycle ([`Fetched::Skipped`]), or `None` when neither came within `timeout`.
///
/// With `again`, a get that ends *early* without the plan is asked again until the deadline
/// (after 1 ms, doubling to at most 20 ms between tries): zenoh ends a query with an empty final
/// reply at once when its route has no queryable yet, and it does so in cases where the queryable
/// does exist — through zenohd over TLS (barrier timeouts in lockstep, docs/operations.md "With identities"),
/// and right after a reconnection (eclipse-zenoh/zenoh#2767: "Query immediately returns zero
/// replies after queryable reconnect", 1.10.0). An asked agent that really has no queryable then
/// costs the whole `timeout` once; the callers ask without `again` (one get, an empty answer is
/// final) for agents already found silent, so that such an agent — alive by its liveliness token,
/// never answering — does not cost every cycle a wait.
pub async fn get_plan(
    session: &Session,
    keys: &Keys,
    id: u32,
    cycle: u64,
    timeout: Duration,
    again: bool,
) -> Option<Fetched> {
    if !again {
        return get_plan_once(session, keys, id, cycle, timeout).await;
    }
    let deadline = tokio::time::Instant::now() + timeout;
    let mut pause = Duration::from_millis(1);
    loop {
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        if left.is_zero() {
            return None;
        }
        if let Some(answer) = get_plan_once(session, keys, id, cycle, left).await {
            return Some(answer);
        }
        tokio::time::sleep(
            pause.min(deadline.saturating_duration_since(tokio::time::Instant::now())),
        )
        .await;
        pause = (pause * 2).min(Duration::from_millis(20));
    }
}

/// One get of `agent/{id}/plan?cycle={cycle}`. The plan of that cycle is taken as soon as it
/// comes; another of the agent's plans (its queryable's word that it skipped the cycle) only once
/// the get has ended, so that while the agent's queryable holds the query a stranger's stand-in
/// does not end the wait. (A get that zenoh ends early, with no route to the agent's queryable,
/// returns a stranger's stand-in at once; a stranger's plan of exactly the cycle asked was always
/// taken at once. Access control, docs/operations.md, keeps strangers off these keys.)
async fn get_plan_once(
    session: &Session,
    keys: &Keys,
    id: u32,
    cycle: u64,
    timeout: Duration,
) -> Option<Fetched> {
    let replies = session
        .get(keys.plan_at_cycle(id, cycle))
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .ok()?;
    let mut stand_in = None;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(plan) = serde_json::from_slice::<PlanMsg>(&sample.payload().to_bytes()) {
                if plan.id == id && plan.cycle == cycle {
                    return Some(Fetched::Plan(plan));
                }
                if plan.id == id && stand_in.is_none() {
                    stand_in = Some(Fetched::Skipped(plan));
                }
            }
        }
    }
    stand_in
}

/// Fetches several plans (neighbour, cycle, ask again on an early empty answer, timeout)
/// concurrently, each within its own timeout; `None` where nothing came in time.
pub async fn get_plans(
    session: &Session,
    keys: &Keys,
    wanted: &[(u32, u64, bool, Duration)],
) -> Vec<Option<Fetched>> {
    let mut set = tokio::task::JoinSet::new();
    for (i, &(j, cy, again, timeout)) in wanted.iter().enumerate() {
        let (s, k) = (session.clone(), keys.clone());
        set.spawn(async move { (i, get_plan(&s, &k, j, cy, timeout, again).await) });
    }
    let mut out = vec![None; wanted.len()];
    while let Some(Ok((i, p))) = set.join_next().await {
        out[i] = p;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(id: u32, cycle: u64) -> PlanMsg {
        serde_json::from_value(serde_json::json!({
            "id": id, "cycle": cycle, "tick": cycle, "dt": 0.1,
            "poses": [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]], "inputs": [[0.1, 0.0]],
            "active": [], "solve_us": 0, "status": "solved"
        }))
        .unwrap()
    }

    /// In lockstep an agent acts on every tick, so it is never past a cycle it has not published:
    /// every query is answered with the plan of exactly its cycle, as before stand-ins existed.
    #[test]
    fn an_agent_that_acts_on_every_tick_answers_every_cycle_with_its_own_plan() {
        let mut store: PlanStore<u64> = PlanStore::default();
        let mut answered = Vec::new();
        for t in 0..40u64 {
            // A successor's query for this cycle that came before the agent began it (the usual
            // order in real time), and one that came after.
            assert!(
                store.ask(Some(t), t).is_none(),
                "cycle {t} is not solved yet"
            );
            assert!(
                store.begin_cycle(t).is_none(),
                "cycle {t} is in progress, not skipped"
            );
            assert!(
                store.ask(Some(t), t).is_none(),
                "cycle {t} is not solved yet"
            );
            // And a query for the cycle before (a neighbour after this agent in the order).
            if let Some(before) = t.checked_sub(1) {
                let (p, q) = store.ask(Some(before), before).expect("published");
                answered.push((q, p.cycle));
            }
            for q in store.publish(&plan(1, t)) {
                answered.push((q, t));
            }
        }
        assert_eq!(answered.len(), 2 * 40 + 39);
        for (asked, got) in answered {
            assert_eq!(asked, got, "asked for {asked}, answered with {got}");
        }
    }

    /// Real time: an agent that moves on to tick 7 from 5 never publishes 6. A query for 6 held
    /// while it was at 5 is answered when it starts 7, one asked later at once, both with its
    /// latest plan (5); a query for 7, its cycle in progress, still waits for 7.
    #[test]
    fn a_cycle_the_agent_skipped_is_answered_with_its_latest_plan() {
        let mut store: PlanStore<&str> = PlanStore::default();
        assert!(store.begin_cycle(5).is_none());
        assert!(store.publish(&plan(1, 5)).is_empty());
        assert!(store.ask(Some(6), "held for 6").is_none());
        assert!(store.ask(Some(7), "held for 7").is_none());
        let (latest, skipped) = store.begin_cycle(7).expect("6 was skipped");
        assert_eq!((latest.cycle, skipped), (5, vec!["held for 6"]));
        let (p, _) = store.ask(Some(6), "later for 6").expect("answered at once");
        assert_eq!(p.cycle, 5);
        assert!(store.ask(Some(7), "for 7").is_none());
        assert_eq!(store.publish(&plan(1, 7)), vec!["held for 7", "for 7"]);
        // Once 7 is out, 6 is answered by the next plan, as before.
        assert_eq!(store.ask(Some(6), "after 7").unwrap().0.cycle, 7);
        // An agent that has published nothing yet cannot answer: its first plan will.
        let mut fresh: PlanStore<&str> = PlanStore::default();
        assert!(fresh.ask(Some(2), "before any plan").is_none());
        assert!(fresh.begin_cycle(4).is_none());
        assert_eq!(fresh.publish(&plan(1, 4)), vec!["before any plan"]);
    }

    /// What a fetch answered: `("plan" | "skipped", its cycle)`.
    fn answered(f: Option<Fetched>) -> Option<(&'static str, u64)> {
        f.map(|f| match f {
            Fetched::Plan(p) => ("plan", p.cycle),
            Fetched::Skipped(p) => ("skipped", p.cycle),
        })
    }

    /// The same over a real zenoh session: the asker's `get_plan` tells a skipped cycle
    /// ([`Fetched::Skipped`]) from the plan of the cycle asked, and is not kept waiting for it.
    #[tokio::test(flavor = "multi_thread")]
    async fn over_zenoh_a_skipped_cycle_ends_the_wait_with_word_of_it() {
        let args = common::zenoh_args::ZenohArgs::loopback(vec!["tcp/127.0.0.1:0".into()], vec![]);
        let session = common::zenoh_args::open(&args).await.unwrap();
        let keys = Keys::new("unit-barrier-skipped");
        let (barrier, task) = Barrier::serve(&session, &keys, 3).await.unwrap();
        barrier.begin_cycle(5).await;
        let p5 = plan(3, 5);
        barrier
            .release(&p5, &serde_json::to_vec(&p5).unwrap())
            .await;
        let wait = Duration::from_secs(20);
        let ask = |cycle: u64| {
            let (s, k) = (session.clone(), keys.clone());
            tokio::spawn(async move { get_plan(&s, &k, 3, cycle, wait, true).await })
        };
        let held = ask(6);
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            !held.is_finished(),
            "6 is not skipped while the agent is at 5"
        );
        barrier.begin_cycle(7).await;
        assert_eq!(answered(held.await.unwrap()), Some(("skipped", 5)));
        assert_eq!(answered(ask(6).await.unwrap()), Some(("skipped", 5)));
        let in_progress = ask(7);
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(!in_progress.is_finished(), "7 is in progress: held");
        let p7 = plan(3, 7);
        barrier
            .release(&p7, &serde_json::to_vec(&p7).unwrap())
            .await;
        assert_eq!(answered(in_progress.await.unwrap()), Some(("plan", 7)));
        // 6 once 7 is out: answered by the next plan, which is word of the skip too.
        assert_eq!(answered(ask(6).await.unwrap()), Some(("skipped", 7)));
        // A stranger's queryable on the same key answers at once with an old plan while the
        // agent holds the query for 8: the stranger's stand-in does not end the wait, the
        // agent's plan of 8 is the answer.
        let rogue = session.declare_queryable(keys.plan(3)).await.unwrap();
        let rogue_task = tokio::spawn(async move {
            while let Ok(q) = rogue.recv_async().await {
                reply(
                    &q,
                    &Keys::new("unit-barrier-skipped").plan(3),
                    &serde_json::to_vec(&plan(3, 2)).unwrap(),
                )
                .await;
            }
        });
        let awaited = ask(8);
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(!awaited.is_finished(), "8 is held by the agent");
        barrier.begin_cycle(8).await;
        let p8 = plan(3, 8);
        barrier
            .release(&p8, &serde_json::to_vec(&p8).unwrap())
            .await;
        assert_eq!(answered(awaited.await.unwrap()), Some(("plan", 8)));
        rogue_task.abort();
        task.abort();
    }

    #[test]
    fn held_queries_stay_bounded_and_keep_the_nearest_cycles() {
        let mut pending: Vec<(u64, u32)> = Vec::new();
        // A flood for cycles nobody reaches, then the successor's query for the next cycle.
        for i in 0..1000u32 {
            PlanStore::hold(&mut pending, Some(10), 10 + u64::from(i % 100), i);
        }
        PlanStore::hold(&mut pending, Some(10), 11, 9999);
        assert_eq!(pending.len(), PENDING_KEPT);
        assert!(pending.iter().any(|(c, q)| *c == 11 && *q == 9999));
        // Too far ahead of the latest plan: not held at all.
        PlanStore::hold(&mut pending, Some(10), u64::MAX, 7);
        assert!(!pending.iter().any(|(_, q)| *q == 7));
    }
}
