//! Neighbours' plans as they are published, kept by (robot, cycle) for the cycles that can still
//! be used. A plan from the cache is used only when its cycle is exactly the one the reference
//! loop would use ([`crate::neighbours::wanted_cycle`]).

use common::keys::Keys;
use common::messages::PlanMsg;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use zenoh::Session;

/// Whether a plan put on `key` may enter the cache at tick `now`: the right shape (T + 1 finite
/// poses, T inputs), a robot of the scenario, put on its own key, and a cycle that could still be
/// used (k − 2 ..= k + 1). So the cache holds at most 4 plans per robot whatever peers send (a
/// stranger's plan of cycle 2^64 − 1 once made every agent panic on `cycle + 1`).
pub fn admissible(p: &PlanMsg, key_id: Option<u32>, horizon: usize, ids: &[u32], now: u64) -> bool {
    p.poses.len() == horizon + 1
        && p.inputs.len() == horizon
        && p.poses.iter().flatten().all(|v| v.is_finite())
        && ids.contains(&p.id)
        && key_id == Some(p.id)
        && p.cycle.saturating_add(2) >= now
        && p.cycle <= now.saturating_add(1)
}

/// The cache, filled by a subscription on every robot's plan key.
#[derive(Clone, Default)]
pub struct PlanCache {
    plans: Arc<Mutex<BTreeMap<(u32, u64), PlanMsg>>>,
    /// Plans on the key that decode badly or are not [`admissible`].
    rejected: Arc<AtomicU64>,
}

impl PlanCache {
    /// Subscribes to `agent/*/plan`; `tick` is the current cycle (read when a plan arrives).
    /// Keep the returned subscriber alive.
    pub async fn subscribe(
        session: &Session,
        keys: &Keys,
        horizon: usize,
        ids: Vec<u32>,
        tick: Arc<AtomicU64>,
    ) -> anyhow::Result<(Self, zenoh::pubsub::Subscriber<()>)> {
        let cache = PlanCache::default();
        let (plans, keys_cb) = (cache.plans.clone(), keys.clone());
        let rejected = cache.rejected.clone();
        let sub = session
            .declare_subscriber(keys.plans())
            .callback(move |s| {
                let key_id = keys_cb.agent_id_of(s.key_expr().as_str());
                match serde_json::from_slice::<PlanMsg>(&s.payload().to_bytes()) {
                    Ok(p) if admissible(&p, key_id, horizon, &ids, tick.load(Ordering::SeqCst)) => {
                        plans.lock().unwrap().insert((p.id, p.cycle), p);
                    }
                    _ => {
                        rejected.fetch_add(1, Ordering::Relaxed);
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("plan subscriber: {e}"))?;
        Ok((cache, sub))
    }

    pub fn lock(&self) -> MutexGuard<'_, BTreeMap<(u32, u64), PlanMsg>> {
        self.plans.lock().unwrap()
    }

    /// Plans refused so far.
    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }

    pub fn insert(&self, p: PlanMsg) {
        self.lock().insert((p.id, p.cycle), p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn plan(id: u32, cycle: u64, horizon: usize) -> String {
        let poses = vec!["[0.5,0.5,0.0]"; horizon + 1].join(",");
        let inputs = vec!["[0.1,0.0]"; horizon].join(",");
        format!(
            r#"{{"id":{id},"cycle":{cycle},"tick":{cycle},"dt":0.1,"poses":[{poses}],"inputs":[{inputs}],"active":[],"solve_us":0,"status":"solved"}}"#
        )
    }

    #[test]
    fn a_plan_of_our_scene_on_its_own_key_and_cycle_is_admitted() {
        let p: PlanMsg = serde_json::from_str(&plan(1, 10, 20)).unwrap();
        assert!(admissible(&p, Some(1), 20, &[0, 1], 10));
        assert!(
            !admissible(&p, Some(2), 20, &[0, 1], 10),
            "someone else's key"
        );
        assert!(
            !admissible(&p, Some(1), 20, &[0, 2], 10),
            "not of the scenario"
        );
        assert!(!admissible(&p, Some(1), 10, &[0, 1], 10), "wrong horizon");
        assert!(!admissible(&p, Some(1), 20, &[0, 1], 13), "too old");
        assert!(!admissible(&p, Some(1), 20, &[0, 1], 8), "too far ahead");
    }

    proptest! {
        /// Arbitrary bytes on a plan key: decoding and the check never panic.
        #[test]
        fn arbitrary_bytes_never_panic(junk in proptest::collection::vec(any::<u8>(), 0..400), now in any::<u64>()) {
            if let Ok(p) = serde_json::from_slice::<PlanMsg>(&junk) {
                let _ = admissible(&p, Some(p.id), 20, &[0, 1], now);
            }
        }

        /// Hostile well-typed plans (any id, cycle, horizon, at any current cycle): whatever is
        /// admitted is a plan the cache may hold — of the scenario, of its key, of the horizon,
        /// within `now − 2 ..= now + 1` — so at most 4 per robot.
        #[test]
        fn admitted_plans_are_in_range(id in 0u32..4, key in 0u32..4, cycle in any::<u64>(), now in any::<u64>(), horizon in 0usize..30) {
            let p: PlanMsg = serde_json::from_str(&plan(id, cycle, horizon)).unwrap();
            if admissible(&p, Some(key), 20, &[0, 1], now) {
                prop_assert!(id == key && id < 2 && horizon == 20);
                prop_assert!(cycle.saturating_add(2) >= now && cycle <= now.saturating_add(1));
            }
        }
    }
}
