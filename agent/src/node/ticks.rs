//! Which `sim/tick` messages an agent acts on. The tick is the agent's clock: one forged tick
//! number of 2⁶⁴ − 1 would make every real tick after it look stale and stop the agent for
//! good, a forged `done` would end it, NaN states would reach the controller. So a tick is
//! checked for range as well as shape before anything uses it:
//! * it decodes, its time and every state are finite, every state is a robot of the scenario,
//!   its number is at most [`MAX_TICK`], its time is the simulator's `tick · dt`, and the clock
//!   stretch it announces (real time) is one a simulator may have;
//! * its number is after the last one acted on (else stale) and at most [`TICK_WINDOW`] ahead.
//!   A bigger jump is believed only once a second tick follows it within the window (an agent
//!   that was paused for longer than the window, or a restarted one, resynchronises after one
//!   tick; a single forged message never moves the clock);
//! * if ticks keep arriving below the last one acted on ([`RESYNC_AFTER`] distinct numbers within
//!   a window), the last one was the forgery (say, the first tick a freshly started agent saw)
//!   and the clock follows them. A forgery the gate acts on therefore costs at most
//!   `RESYNC_AFTER − 1` real ticks.
//!
//! * `done` is believed only after a tick was acted on, and like any tick within the window.
//!
//! What a check cannot tell apart is a forged tick with the right number: on an open mesh anyone
//! may publish on `sim/tick`; the shipped access-control configuration (docs/operations.md, "With
//! identities and access control") lets only the simulator do so.

use common::messages::TickMsg;
use std::collections::{BTreeMap, BTreeSet};

/// How far ahead of the last tick acted on a tick may be without a second one to confirm it.
pub const TICK_WINDOW: u64 = 100;
/// Distinct ticks below the last one acted on after which the clock follows them.
pub const RESYNC_AFTER: usize = 3;
/// No real clock gets here (2⁵³ ticks: 28 million years at 10 Hz, and beyond it `t` cannot hold
/// the tick exactly); everything an agent adds to a tick stays far from overflowing.
pub const MAX_TICK: u64 = 1 << 53;

/// Why a tick was not acted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickRejection {
    Malformed,
    NotFinite,
    /// Beyond [`MAX_TICK`], its time is not `tick · dt` (the simulator's clock), or it announces
    /// a clock stretch over `common::config::MAX_STRETCH_LIMIT`.
    OutOfRange,
    UnknownRobot,
    Stale,
    TooFarAhead,
    /// `done` before any tick was acted on: nothing has started that could end.
    DoneBeforeStart,
}

impl TickRejection {
    pub fn label(self) -> &'static str {
        match self {
            TickRejection::Malformed => "malformed",
            TickRejection::NotFinite => "not_finite",
            TickRejection::OutOfRange => "out_of_range",
            TickRejection::UnknownRobot => "unknown_robot",
            TickRejection::Stale => "stale",
            TickRejection::TooFarAhead => "too_far_ahead",
            TickRejection::DoneBeforeStart => "done_before_start",
        }
    }
}

/// The agent's tick clock and the counts of what it refused.
#[derive(Debug, Clone)]
pub struct TickGate {
    ids: Vec<u32>,
    dt: f64,
    last: Option<u64>,
    /// A tick far ahead, waiting for a successor to confirm it.
    candidate: Option<u64>,
    /// Distinct ticks seen below `last` since the last one acted on (the latest few).
    behind: BTreeSet<u64>,
    pub rejected: BTreeMap<&'static str, u64>,
}

impl TickGate {
    pub fn new(ids: Vec<u32>, dt: f64) -> Self {
        TickGate {
            ids,
            dt,
            last: None,
            candidate: None,
            behind: BTreeSet::new(),
            rejected: BTreeMap::new(),
        }
    }

    /// The tick to act on, or why not (also counted in `rejected`).
    pub fn admit(&mut self, bytes: &[u8]) -> Result<TickMsg, TickRejection> {
        let verdict = self.check(bytes);
        if let Err(why) = verdict {
            *self.rejected.entry(why.label()).or_insert(0) += 1;
        }
        verdict
    }

    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }

    fn check(&mut self, bytes: &[u8]) -> Result<TickMsg, TickRejection> {
        let tick: TickMsg = serde_json::from_slice(bytes).map_err(|_| TickRejection::Malformed)?;
        let finite = tick.t.is_finite()
            && tick
                .states
                .iter()
                .all(|s| s.t.is_finite() && s.pose.iter().chain(&s.vel).all(|v| v.is_finite()));
        if !finite {
            return Err(TickRejection::NotFinite);
        }
        let stretch_limit = common::config::MAX_STRETCH_LIMIT.as_millis();
        if tick.tick > MAX_TICK
            || (tick.t - tick.tick as f64 * self.dt).abs() > 0.5 * self.dt
            || tick
                .max_stretch_ms
                .is_some_and(|ms| u128::from(ms) > stretch_limit)
        {
            return Err(TickRejection::OutOfRange);
        }
        let alive_known = tick
            .alive
            .as_ref()
            .is_none_or(|a| a.len() <= self.ids.len() && a.iter().all(|i| self.ids.contains(i)));
        if !alive_known || tick.states.iter().any(|s| !self.ids.contains(&s.id)) {
            return Err(TickRejection::UnknownRobot);
        }
        if tick.done && self.last.is_none() {
            return Err(TickRejection::DoneBeforeStart);
        }
        let k = tick.tick;
        match self.last {
            Some(last) if k <= last => {
                let earlier = self.behind.range(k.saturating_sub(TICK_WINDOW)..k).count();
                self.behind.insert(k);
                while self.behind.len() > 2 * RESYNC_AFTER {
                    self.behind.pop_first();
                }
                if earlier + 1 < RESYNC_AFTER {
                    return Err(TickRejection::Stale);
                }
            }
            Some(last) if k > last.saturating_add(TICK_WINDOW) => {
                let confirmed = self
                    .candidate
                    .is_some_and(|c| k > c && k <= c.saturating_add(TICK_WINDOW));
                if !confirmed {
                    self.candidate = Some(k);
                    return Err(TickRejection::TooFarAhead);
                }
            }
            _ => {}
        }
        self.last = Some(k);
        self.candidate = None;
        self.behind.clear();
        Ok(tick)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn tick(k: u64) -> Vec<u8> {
        format!(
            r#"{{"tick":{k},"t":{t},"states":[{{"id":0,"tick":{k},"t":{t},"pose":[0,0,0],"vel":[0,0]}}]}}"#,
            t = k as f64 * 0.1
        )
        .into_bytes()
    }

    #[test]
    fn a_running_clock_is_followed_and_a_forged_jump_is_not() {
        let mut g = TickGate::new(vec![0, 1], 0.1);
        for k in 0..5 {
            assert_eq!(g.admit(&tick(k)).unwrap().tick, k);
        }
        assert_eq!(
            g.admit(&tick(u64::MAX)).unwrap_err(),
            TickRejection::OutOfRange
        );
        assert_eq!(
            g.admit(&tick(1000)).unwrap_err(),
            TickRejection::TooFarAhead
        );
        let wrong_time = br#"{"tick":5,"t":99.0,"states":[]}"#;
        assert_eq!(g.admit(wrong_time).unwrap_err(), TickRejection::OutOfRange);
        // A clock stretch no simulator may have (it would set every agent's barrier wait).
        let endless = br#"{"tick":5,"t":0.5,"states":[],"max_stretch_ms":3600001}"#;
        assert_eq!(g.admit(endless).unwrap_err(), TickRejection::OutOfRange);
        assert_eq!(g.admit(&tick(5)).unwrap().tick, 5);
        assert_eq!(g.admit(&tick(5)).unwrap_err(), TickRejection::Stale);
        // Skipped ticks (real time) are fine within the window.
        assert_eq!(g.admit(&tick(40)).unwrap().tick, 40);
        assert_eq!(g.rejected_total(), 5);
    }

    #[test]
    fn a_long_pause_resynchronises_after_one_confirming_tick() {
        let mut g = TickGate::new(vec![0], 0.1);
        g.admit(&tick(10)).unwrap();
        assert!(g.admit(&tick(500)).is_err());
        assert_eq!(g.admit(&tick(501)).unwrap().tick, 501);
    }

    #[test]
    fn a_forged_first_tick_is_left_behind_by_the_real_clock() {
        let mut g = TickGate::new(vec![0], 0.1);
        g.admit(&tick(MAX_TICK - 7)).unwrap();
        assert!(g.admit(&tick(3)).is_err());
        assert!(g.admit(&tick(4)).is_err());
        assert_eq!(g.admit(&tick(5)).unwrap().tick, 5);
        assert_eq!(g.admit(&tick(6)).unwrap().tick, 6);
    }

    #[test]
    fn broken_states_and_strangers_are_refused() {
        let mut g = TickGate::new(vec![0], 0.1);
        let nan =
            br#"{"tick":1,"t":0.1,"states":[{"id":0,"tick":1,"t":0.1,"pose":[NaN,0,0],"vel":[0,0]}]}"#;
        assert_eq!(g.admit(nan).unwrap_err(), TickRejection::Malformed); // JSON has no NaN
        let big =
            br#"{"tick":1,"t":0.1,"states":[{"id":0,"tick":1,"t":0.1,"pose":[1e999,0,0],"vel":[0,0]}]}"#;
        assert!(g.admit(big).is_err());
        let stranger =
            br#"{"tick":1,"t":0.1,"states":[{"id":9,"tick":1,"t":0.1,"pose":[0,0,0],"vel":[0,0]}]}"#;
        assert_eq!(g.admit(stranger).unwrap_err(), TickRejection::UnknownRobot);
        assert_eq!(g.admit(b"").unwrap_err(), TickRejection::Malformed);
        assert_eq!(g.admit(b"null").unwrap_err(), TickRejection::Malformed);
        let early_done = br#"{"tick":0,"t":0,"states":[],"done":true}"#;
        assert_eq!(
            g.admit(early_done).unwrap_err(),
            TickRejection::DoneBeforeStart
        );
    }

    proptest! {
        /// Arbitrary bytes never panic the gate, and whatever it admits is finite, of the
        /// scenario, and later than anything admitted before (unless `RESYNC_AFTER` in a row).
        #[test]
        fn arbitrary_bytes_never_panic(junk in proptest::collection::vec(any::<u8>(), 0..200)) {
            let mut g = TickGate::new(vec![0], 0.1);
            g.admit(&tick(3)).unwrap();
            if let Ok(t) = g.admit(&junk) {
                prop_assert!(t.tick > 3 && t.tick <= 3 + TICK_WINDOW);
                prop_assert!(t.states.iter().all(|s| s.id == 0));
            }
        }

        /// Bursts of well-typed forged tick numbers (anywhere, or close to the real clock)
        /// between the real ticks: a burst the gate refuses costs nothing, and one it acts on
        /// (a number within the window, which no check can tell from the real one) costs at most
        /// `RESYNC_AFTER − 1` real ticks before the gate follows the real clock again.
        #[test]
        fn forged_ticks_cost_at_most_a_few_real_ones(
            bursts in proptest::collection::vec(
                proptest::collection::vec(prop_oneof![any::<u64>(), 0u64..80], 0..3), 60)
        ) {
            let mut g = TickGate::new(vec![0], 0.1);
            let (mut refused, mut got_in) = (0usize, 0usize);
            for (k, burst) in bursts.iter().enumerate() {
                for &f in burst {
                    if g.admit(&tick(f)).is_ok() {
                        got_in += 1;
                    }
                }
                if g.admit(&tick(k as u64)).is_err() {
                    refused += 1;
                }
            }
            prop_assert!(refused <= (RESYNC_AFTER - 1) * got_in, "{refused} real ticks refused, {got_in} forgeries acted on");
        }
    }
}
