//! `CommandGate`: which input each robot gets at a tick — the one place between the agents'
//! `agent/{id}/cmd` puts and [`crate::World::step`].
//!
//! A robot gets its command for exactly this tick, in both clocks; without one it is **held**
//! (zero input), as a TurtleBot base stops when `cmd_vel` goes quiet. A command made for an earlier
//! tick is never applied: it was planned from a state the robot has left, and its neighbours have
//! planned against the plan it came from, not against that plan shifted in time.
//!
//! * Lockstep: the simulator waits for every alive agent's command ([`CommandGate::complete`]); an
//!   alive agent that missed `max_missed` ticks in a row is no longer waited for until it shows a
//!   sign of life, so a hung agent slows the fleet only briefly.
//! * Real time: the same wait, within the clock's stretch ([`crate::clock::Clock`]); an agent that
//!   misses one stretched deadline is no longer waited for until it shows a sign of life. Its robot
//!   is held from that tick on (`held`, the watchdog): an agent that dies, hangs or loses the
//!   network stops its robot at the next tick instead of leaving it driving its last arc.
//!
//! A sign of life is a command for this tick or one of the last [`SIGN_OF_LIFE_TICKS`] from the
//! agent's own key: a recovering agent is waited for again, and its next command is on time.
//!
//! A command is taken only from the key of its own id, for a robot of the scenario, for a tick
//! that is not in the future; everything else is counted as rogue and dropped. Pure: no I/O,
//! unit-tested below.

use common::messages::CmdMsg;
use std::collections::{BTreeMap, BTreeSet};

/// A command this many ticks old still shows that its agent is alive and working.
pub const SIGN_OF_LIFE_TICKS: u64 = 10;

/// Why a command was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejected {
    /// Not a command (bad JSON, wrong shape).
    Malformed,
    /// An id that is not in the scenario, or that does not match the key it came on.
    WrongId,
    /// For a tick that has not come yet.
    FromTheFuture,
    /// For a tick already stepped.
    Stale,
}

#[derive(Debug, Clone)]
pub struct CommandGate {
    ids: BTreeSet<u32>,
    /// The commands for the current tick.
    current: BTreeMap<u32, [f64; 2]>,
    /// Robots that have had a command (a robot whose agent never started is not "held").
    commanded: BTreeSet<u32>,
    /// Commands dropped, by reason.
    pub rejected: BTreeMap<&'static str, u64>,
    /// Alive robots whose command for a tick did not come in time (robot-ticks): in lockstep
    /// after `cmd_timeout`, in real time after the clock's stretch. In lockstep each one is a
    /// place where the run left the reference.
    pub late: u64,
    /// Robot-ticks in which a robot that had been commanded got no command for the tick and was
    /// held.
    pub held: u64,
    /// Consecutive ticks each alive agent missed, and how many make it no longer waited for.
    missed: BTreeMap<u32, u32>,
    max_missed: u32,
    /// Robots that got no command at the tick stepped last ([`CommandGate::take`]).
    missed_last: BTreeSet<u32>,
    /// A command for the tick stepped last came, from an agent whose robot missed it, since
    /// [`CommandGate::take_just_late`] was last asked: its agent works, but the tick did not wait
    /// long enough for it (the real-time clock lengthens its stretch,
    /// [`crate::clock::Clock::command_for_previous_tick`]). Once per robot: a replay, or a rogue
    /// put for a robot that had its command, says nothing.
    just_late: bool,
}

impl CommandGate {
    /// `max_missed` applies to lockstep; real time stops waiting after one miss (the stretch is
    /// the wait).
    pub fn new(ids: impl IntoIterator<Item = u32>, realtime: bool, max_missed: u32) -> Self {
        CommandGate {
            ids: ids.into_iter().collect(),
            current: BTreeMap::new(),
            commanded: BTreeSet::new(),
            rejected: BTreeMap::new(),
            late: 0,
            held: 0,
            missed: BTreeMap::new(),
            max_missed: if realtime { 1 } else { max_missed.max(1) },
            missed_last: BTreeSet::new(),
            just_late: false,
        }
    }

    /// Offers one received payload at tick `now`; `key_id` is the id parsed out of its key.
    pub fn offer(&mut self, key_id: Option<u32>, payload: &[u8], now: u64) -> Result<(), Rejected> {
        let result = self.check(key_id, payload, now);
        if let Err(why) = result {
            *self.rejected.entry(why.label()).or_insert(0) += 1;
        }
        result
    }

    fn check(&mut self, key_id: Option<u32>, payload: &[u8], now: u64) -> Result<(), Rejected> {
        let c: CmdMsg = serde_json::from_slice(payload).map_err(|_| Rejected::Malformed)?;
        if !self.ids.contains(&c.id) || key_id != Some(c.id) {
            return Err(Rejected::WrongId);
        }
        if c.tick > now {
            return Err(Rejected::FromTheFuture);
        }
        if now - c.tick <= SIGN_OF_LIFE_TICKS {
            self.missed.remove(&c.id);
        }
        if c.tick < now {
            if c.tick + 1 == now && self.missed_last.remove(&c.id) {
                self.just_late = true;
            }
            return Err(Rejected::Stale);
        }
        self.current.insert(c.id, [c.v, c.omega]);
        Ok(())
    }

    /// Whether every alive agent still waited for has its command for the current tick (then the
    /// tick can be stepped: at once in lockstep, at its beat in real time).
    pub fn complete(&self, alive: &BTreeSet<u32>) -> bool {
        self.ids
            .iter()
            .filter(|i| alive.contains(i))
            .filter(|i| self.missed.get(i).copied().unwrap_or(0) < self.max_missed)
            .all(|i| self.current.contains_key(i))
    }

    /// The inputs to apply at tick `now` (a robot left out is held: zero input). `alive`: the
    /// agents that are up (a missing command of a dead agent is not "late").
    pub fn take(&mut self, now: u64, alive: &BTreeSet<u32>) -> Vec<(u32, [f64; 2])> {
        let current = std::mem::take(&mut self.current);
        self.missed_last.clear();
        for &i in &self.ids {
            if current.contains_key(&i) {
                self.missed.remove(&i);
                self.commanded.insert(i);
                continue;
            }
            self.missed_last.insert(i);
            if self.commanded.contains(&i) {
                self.held += 1;
            }
            if !alive.contains(&i) {
                continue;
            }
            self.late += 1;
            let m = self.missed.entry(i).or_insert(0);
            *m = m.saturating_add(1);
            if *m == self.max_missed {
                tracing::warn!(
                    id = i,
                    tick = now,
                    "agent misses its commands; its robot is held and it is no longer waited for \
                     until it sends again"
                );
            }
        }
        current.into_iter().collect()
    }

    /// Whether a command for the tick before `now` came since the last ask (it is still rejected
    /// as stale: it was planned from a state the robot has left).
    pub fn take_just_late(&mut self) -> bool {
        std::mem::take(&mut self.just_late)
    }

    /// Commands dropped, all reasons together.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }
}

impl Rejected {
    pub fn label(self) -> &'static str {
        match self {
            Rejected::Malformed => "malformed",
            Rejected::WrongId => "wrong_id",
            Rejected::FromTheFuture => "future_tick",
            Rejected::Stale => "stale",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(id: u32, tick: u64, v: f64) -> Vec<u8> {
        serde_json::to_vec(&CmdMsg {
            id,
            tick,
            v,
            omega: 0.0,
        })
        .unwrap()
    }

    #[test]
    fn real_time_holds_a_robot_at_once_and_waits_for_it_again_when_it_recovers() {
        let alive: BTreeSet<u32> = [0, 1].into();
        let mut g = CommandGate::new([0, 1], true, 3);
        for k in 0..10u64 {
            // Robot 0's agent freezes after tick 2 and comes back at tick 8, one tick behind.
            match k {
                0..=2 => g.offer(Some(0), &cmd(0, k, 0.2), k).unwrap(),
                8 => assert_eq!(g.offer(Some(0), &cmd(0, 7, 0.2), k), Err(Rejected::Stale)),
                9 => g.offer(Some(0), &cmd(0, 9, 0.2), k).unwrap(),
                _ => {}
            }
            g.offer(Some(1), &cmd(1, k, 0.1), k).unwrap();
            // Waited for until its first miss; then not, until a sign of life (tick 8).
            let waits_for_0 = !g.complete(&alive) || g.current.contains_key(&0);
            assert_eq!(waits_for_0, k <= 3 || k >= 8, "tick {k}");
            let applied = g.take(k, &alive);
            let v0 = applied.iter().find(|(i, _)| *i == 0).map(|(_, u)| u[0]);
            // Never a repeated command: held at once (ticks 3..=8).
            assert_eq!(
                v0,
                if k <= 2 || k == 9 { Some(0.2) } else { None },
                "tick {k}"
            );
            assert!(applied.contains(&(1, [0.1, 0.0])));
        }
        assert_eq!((g.late, g.held), (6, 6));
    }

    #[test]
    fn lockstep_takes_only_this_ticks_command() {
        let alive: BTreeSet<u32> = [0].into();
        let mut g = CommandGate::new([0], false, 3);
        assert_eq!(g.offer(Some(0), &cmd(0, 4, 0.2), 5), Err(Rejected::Stale));
        assert!(!g.complete(&alive));
        g.offer(Some(0), &cmd(0, 5, 0.2), 5).unwrap();
        assert!(g.complete(&alive));
        assert_eq!(g.take(5, &alive), vec![(0, [0.2, 0.0])]);
        assert!(g.take(6, &alive).is_empty());
    }

    /// A hung agent is waited for `max_missed` ticks, then not until it sends again; a dead one
    /// (not alive) is not waited for at all.
    #[test]
    fn lockstep_stops_waiting_for_a_hung_agent() {
        let alive: BTreeSet<u32> = [0, 1].into();
        let mut g = CommandGate::new([0, 1, 2], false, 2);
        for k in 0..2 {
            g.offer(Some(0), &cmd(0, k, 0.1), k).unwrap();
            assert!(!g.complete(&alive), "tick {k}: agent 1 is still waited for");
            g.take(k, &alive);
        }
        g.offer(Some(0), &cmd(0, 2, 0.1), 2).unwrap();
        assert!(
            g.complete(&alive),
            "agent 1 missed 2 ticks: no longer waited for"
        );
        g.take(2, &alive);
        // Two of its ticks were stepped without it: counted, so the run says it left the
        // reference (it never had a command, so it was not "held").
        assert_eq!((g.late, g.held), (3, 0));
        // It sends again: waited for again.
        g.offer(Some(1), &cmd(1, 3, 0.1), 3).unwrap();
        g.take(3, &alive);
        g.offer(Some(0), &cmd(0, 4, 0.1), 4).unwrap();
        assert!(!g.complete(&alive));
    }

    #[test]
    fn rogue_commands_are_counted_by_reason() {
        let mut g = CommandGate::new([0, 1], true, 3);
        assert_eq!(g.offer(Some(0), b"{", 5), Err(Rejected::Malformed));
        assert_eq!(g.offer(Some(1), &cmd(0, 5, 0.2), 5), Err(Rejected::WrongId));
        assert_eq!(g.offer(Some(7), &cmd(7, 5, 0.2), 5), Err(Rejected::WrongId));
        assert_eq!(
            g.offer(Some(0), &cmd(0, u64::MAX, 0.2), 5),
            Err(Rejected::FromTheFuture)
        );
        assert_eq!(g.offer(Some(0), &cmd(0, 1, 0.2), 5), Err(Rejected::Stale));
        assert_eq!(g.rejected_total(), 5);
        assert!(!g.take_just_late());
        assert!(g.take(5, &[0, 1].into()).is_empty());
        // An older command arriving after a newer one does not replace it.
        g.offer(Some(0), &cmd(0, 6, 0.2), 6).unwrap();
        assert_eq!(g.offer(Some(0), &cmd(0, 5, -0.2), 6), Err(Rejected::Stale));
        assert_eq!(g.take(6, &[0].into()), vec![(0, [0.2, 0.0])]);
    }

    /// What tells the real-time clock that its stretch was too short for a working agent.
    #[test]
    fn a_command_just_too_late_is_said_once_per_robot_that_missed_its_tick() {
        let alive: BTreeSet<u32> = [0, 1].into();
        let mut g = CommandGate::new([0, 1], true, 3);
        g.offer(Some(0), &cmd(0, 5, 0.2), 5).unwrap();
        g.take(5, &alive); // robot 1 missed tick 5
                           // Robot 0 had its command: a replay of it, on its key or another's, says nothing.
        assert_eq!(g.offer(Some(0), &cmd(0, 5, 0.2), 6), Err(Rejected::Stale));
        assert_eq!(g.offer(Some(1), &cmd(0, 5, 0.2), 6), Err(Rejected::WrongId));
        assert!(!g.take_just_late());
        // Robot 1's command for tick 5 comes at 6: once, and not again for a second copy.
        assert_eq!(g.offer(Some(1), &cmd(1, 5, 0.1), 6), Err(Rejected::Stale));
        assert!(g.take_just_late());
        assert_eq!(g.offer(Some(1), &cmd(1, 5, 0.1), 6), Err(Rejected::Stale));
        assert!(!g.take_just_late());
        // Older than the tick just stepped: a frozen agent coming back, not a short stretch.
        g.take(6, &alive);
        assert_eq!(g.offer(Some(1), &cmd(1, 4, 0.1), 7), Err(Rejected::Stale));
        assert!(!g.take_just_late());
    }

    mod hostile {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            /// Arbitrary bytes on any robot's key: never a panic, every one counted, none applied.
            #[test]
            fn arbitrary_bytes_are_refused_and_counted(
                payloads in proptest::collection::vec(
                    (proptest::option::of(0u32..6), proptest::collection::vec(any::<u8>(), 0..64)),
                    0..40,
                ),
                realtime in any::<bool>(),
            ) {
                let mut g = CommandGate::new([0, 1, 2], realtime, 3);
                let mut refused = 0;
                for (key, bytes) in &payloads {
                    if g.offer(*key, bytes, 7).is_err() {
                        refused += 1;
                    }
                }
                prop_assert_eq!(g.rejected_total(), refused);
            }

            /// Well-typed commands with hostile values: only a command of its own key, of a robot
            /// of the scenario, for this tick, is applied; whatever the numbers, the gate does not
            /// panic (the world clamps and replaces non-finite inputs).
            #[test]
            fn only_own_key_current_tick_commands_are_applied(
                cmds in proptest::collection::vec(
                    (
                        proptest::option::of(0u32..5),
                        0u32..5,
                        prop_oneof![Just(u64::MAX), Just(0u64), 0u64..20],
                        any::<f64>(),
                        any::<f64>(),
                    ),
                    0..40,
                ),
                realtime in any::<bool>(),
            ) {
                let now = 10;
                let ids = [0u32, 1, 2];
                let mut g = CommandGate::new(ids, realtime, 3);
                let mut expected = BTreeMap::new();
                for (key, id, tick, v, omega) in &cmds {
                    let json = serde_json::json!({"id": id, "tick": tick, "v": v, "omega": omega});
                    let bytes = serde_json::to_vec(&json).unwrap();
                    let taken = g.offer(*key, &bytes, now).is_ok();
                    let ok = *key == Some(*id) && ids.contains(id) && *tick == now;
                    // JSON has no NaN or infinity: serde_json writes them as null, which does not
                    // decode as a number.
                    let representable = v.is_finite() && omega.is_finite();
                    prop_assert_eq!(taken, ok && representable);
                    if taken {
                        expected.insert(*id, [*v, *omega]);
                    }
                }
                let applied: BTreeMap<u32, [f64; 2]> =
                    g.take(now, &ids.into_iter().collect()).into_iter().collect();
                prop_assert_eq!(applied, expected);
            }
        }
    }
}
