//! The sequence barrier over Zenoh (docs/design.md, "The sequence barrier"): this agent's plans
//! served by cycle on its queryable `agent/{id}/plan?cycle=k`, a query for a cycle not solved yet
//! held until it is, and the fetch of another agent's plan of a given cycle.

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

    /// Holds a query for a cycle not published yet, within [`PENDING_AHEAD`] of the latest plan
    /// and [`PENDING_KEPT`] queries (the farthest cycle goes first). A query not held is dropped,
    /// which ends it without a reply.
    fn hold<Q>(pending: &mut Vec<(u64, Q)>, latest: Option<u64>, cycle: u64, query: Q) {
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
    store: Arc<Mutex<PlanStore>>,
    key: String,
}

impl Barrier {
    /// Declares `agent/{id}/plan` and serves it: a query for a cycle that exists is answered at
    /// once, one for a later cycle is held until [`Barrier::publish`] of that cycle. Returns the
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
                let reply = {
                    let mut st = q_store.lock().unwrap();
                    let found = match wanted {
                        Some(c) => st.answer_for(c).cloned(),
                        None => st.plans.values().next_back().cloned(),
                    };
                    if let (None, Some(c)) = (&found, wanted) {
                        let latest = st.plans.keys().next_back().copied();
                        PlanStore::hold(&mut st.pending, latest, c, query.clone());
                    }
                    found
                };
                if let Some(p) = reply {
                    let _ = query
                        .reply(&key, serde_json::to_vec(&p).unwrap())
                        .encoding(Encoding::APPLICATION_JSON)
                        .await;
                }
            }
        });
        let barrier = Barrier {
            store,
            key: keys.plan(id),
        };
        Ok((barrier, task))
    }

    /// Stores this cycle's plan and releases the queries waiting for it (or an earlier cycle):
    /// the successors are the critical path, so this comes before the plan's publication.
    pub async fn release(&self, plan: &PlanMsg, plan_json: &[u8]) {
        let due: Vec<Query> = {
            let mut st = self.store.lock().unwrap();
            st.plans.insert(plan.cycle, plan.clone());
            while st.plans.len() > PLANS_KEPT {
                st.plans.pop_first();
            }
            let (due, keep): (Vec<_>, Vec<_>) = std::mem::take(&mut st.pending)
                .into_iter()
                .partition(|(c, _)| *c <= plan.cycle);
            st.pending = keep;
            due.into_iter().map(|(_, q)| q).collect()
        };
        for q in due {
            let _ = q
                .reply(&self.key, plan_json.to_vec())
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    }
}

/// Fetches `agent/{id}/plan?cycle={cycle}`: the first plan of that cycle or later, or `None` when
/// none came within `timeout`.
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
) -> Option<PlanMsg> {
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
        if let Some(plan) = get_plan_once(session, keys, id, cycle, left).await {
            return Some(plan);
        }
        tokio::time::sleep(
            pause.min(deadline.saturating_duration_since(tokio::time::Instant::now())),
        )
        .await;
        pause = (pause * 2).min(Duration::from_millis(20));
    }
}

/// One get of `agent/{id}/plan?cycle={cycle}`.
async fn get_plan_once(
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

/// Fetches several plans (neighbour, cycle, ask again on an early empty answer, timeout)
/// concurrently, each within its own timeout; `None` where none came in time.
pub async fn get_plans(
    session: &Session,
    keys: &Keys,
    wanted: &[(u32, u64, bool, Duration)],
) -> Vec<Option<PlanMsg>> {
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
