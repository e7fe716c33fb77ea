//! Neighbours' plans as they are published, kept by (robot, cycle) for the cycles that can still
//! be used. A plan from the cache is used only when its cycle is exactly the one the reference
//! loop would use ([`crate::neighbours::wanted_cycle`]).
//!
//! **The neighbourhood is in the key expressions** ([`PlanSubscriptions`]): an agent subscribes to
//! `agent/{j}/plan` of exactly the robots it has as neighbours (kept a few cycles after one
//! leaves), declared and undeclared as the neighbourhood changes, so the plans it receives grow
//! with its neighbours, not with the fleet. A plan the subscription has not brought (a new
//! neighbour, the first cycle) is fetched by cycle from its robot's queryable, as before.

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
        && p.heading_for.iter().flatten().all(|v| v.is_finite())
        && p.goal.iter().flatten().all(|v| v.is_finite())
        && ids.contains(&p.id)
        && key_id == Some(p.id)
        && p.cycle.saturating_add(2) >= now
        && p.cycle <= now.saturating_add(1)
}

/// The cache, filled by the plan subscriptions ([`PlanSubscriptions`]) and by fetched plans.
#[derive(Clone)]
pub struct PlanCache {
    plans: Arc<Mutex<BTreeMap<(u32, u64), PlanMsg>>>,
    /// Plans on the key that decode badly or are not [`admissible`].
    rejected: Arc<AtomicU64>,
    /// Plans the subscriptions delivered (admitted or not).
    received: Arc<AtomicU64>,
    horizon: usize,
    ids: Arc<Vec<u32>>,
    /// The current cycle (read when a plan arrives).
    tick: Arc<AtomicU64>,
}

impl PlanCache {
    pub fn new(horizon: usize, ids: Vec<u32>, tick: Arc<AtomicU64>) -> Self {
        PlanCache {
            plans: Arc::default(),
            rejected: Arc::default(),
            received: Arc::default(),
            horizon,
            ids: Arc::new(ids),
            tick,
        }
    }

    /// Admits one delivered sample (on `key`, with `bytes`) if it is [`admissible`].
    fn offer(&self, key_id: Option<u32>, bytes: &[u8]) {
        self.received.fetch_add(1, Ordering::Relaxed);
        match serde_json::from_slice::<PlanMsg>(bytes) {
            Ok(p)
                if admissible(
                    &p,
                    key_id,
                    self.horizon,
                    &self.ids,
                    self.tick.load(Ordering::SeqCst),
                ) =>
            {
                self.lock().insert((p.id, p.cycle), p);
            }
            _ => {
                self.rejected.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Plans the subscriptions delivered so far.
    pub fn received(&self) -> u64 {
        self.received.load(Ordering::Relaxed)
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

/// How many cycles a subscription outlives the neighbourhood it was declared for (a robot at the
/// edge of the radius must not cost a declaration every other cycle).
pub const KEEP_CYCLES: u64 = 10;

/// One subscriber per neighbour's plan key, following the neighbourhood.
#[derive(Default)]
pub struct PlanSubscriptions {
    subs: BTreeMap<u32, (zenoh::pubsub::Subscriber<()>, u64)>,
}

impl PlanSubscriptions {
    /// Makes the subscriptions those of `neighbours` at cycle `k`: declares `agent/{j}/plan` for
    /// a new one, keeps the others, undeclares one not a neighbour for [`KEEP_CYCLES`] cycles.
    pub async fn follow(
        &mut self,
        session: &Session,
        keys: &Keys,
        cache: &PlanCache,
        neighbours: &[u32],
        k: u64,
    ) -> anyhow::Result<()> {
        for &j in neighbours {
            if let Some(entry) = self.subs.get_mut(&j) {
                entry.1 = k;
                continue;
            }
            let (cache, key_id) = (cache.clone(), Some(j));
            let sub = session
                .declare_subscriber(keys.plan(j))
                .callback(move |s| cache.offer(key_id, &s.payload().to_bytes()))
                .await
                .map_err(|e| anyhow::anyhow!("plan subscriber: {e}"))?;
            self.subs.insert(j, (sub, k));
        }
        self.subs
            .retain(|_, (_, last)| last.saturating_add(KEEP_CYCLES) >= k);
        Ok(())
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
        let mut q = p.clone();
        q.heading_for = Some([f64::INFINITY, 0.0]);
        assert!(
            !admissible(&q, Some(1), 20, &[0, 1], 10),
            "a waypoint at infinity"
        );
        let mut q = p.clone();
        q.goal = Some([0.0, f64::NAN]);
        assert!(!admissible(&q, Some(1), 20, &[0, 1], 10), "a NaN goal");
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
