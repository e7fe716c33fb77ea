//! `CommandGate`: which input each robot gets at a tick — the one place between the agents'
//! `agent/{id}/cmd` puts and [`crate::World::step`].
//!
//! * Lockstep: a robot gets its command for exactly this tick; without one it stands still. An
//!   alive agent that missed `max_missed` ticks in a row is no longer waited for until it sends
//!   again, so a hung agent slows the fleet only briefly.
//! * Real time: a robot gets its latest command while that command is at most `watchdog_ticks`
//!   old; after that the robot is **held** (zero input), as a TurtleBot base stops when `cmd_vel`
//!   goes quiet. An agent that dies, hangs or loses the network therefore stops its robot within
//!   `watchdog_ticks · dt`, instead of leaving it driving its last arc.
//!
//! A command is taken only from the key of its own id, for a robot of the scenario, for a tick
//! that is not in the future and (real time) not already past the watchdog; everything else is
//! counted as rogue and dropped. Pure: no I/O, unit-tested below.

use common::messages::CmdMsg;
use std::collections::{BTreeMap, BTreeSet};

/// Why a command was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejected {
    /// Not a command (bad JSON, wrong shape).
    Malformed,
    /// An id that is not in the scenario, or that does not match the key it came on.
    WrongId,
    /// For a tick that has not come yet.
    FromTheFuture,
    /// Too old to be applied (lockstep: not this tick's; real time: past the watchdog).
    Stale,
}

#[derive(Debug, Clone)]
pub struct CommandGate {
    ids: BTreeSet<u32>,
    realtime: bool,
    watchdog_ticks: u64,
    /// Real time: each robot's latest command and the tick it was made for.
    latest: BTreeMap<u32, (u64, [f64; 2])>,
    /// The commands for the current tick.
    current: BTreeMap<u32, [f64; 2]>,
    /// Commands dropped, by reason.
    pub rejected: BTreeMap<&'static str, u64>,
    /// Real time: alive robots whose command for a tick did not come in time (robot-ticks).
    pub late: u64,
    /// Real time: robot-ticks held by the watchdog (the latest command too old).
    pub held: u64,
    /// Lockstep: consecutive ticks each alive agent missed, and how many make it no longer waited
    /// for.
    missed: BTreeMap<u32, u32>,
    max_missed: u32,
}

impl CommandGate {
    pub fn new(
        ids: impl IntoIterator<Item = u32>,
        realtime: bool,
        watchdog_ticks: u64,
        max_missed: u32,
    ) -> Self {
        CommandGate {
            ids: ids.into_iter().collect(),
            realtime,
            watchdog_ticks,
            latest: BTreeMap::new(),
            current: BTreeMap::new(),
            rejected: BTreeMap::new(),
            late: 0,
            held: 0,
            missed: BTreeMap::new(),
            max_missed,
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
        let u = [c.v, c.omega];
        if self.realtime {
            if now - c.tick > self.watchdog_ticks {
                return Err(Rejected::Stale);
            }
            let newer = self.latest.get(&c.id).is_none_or(|(t, _)| c.tick >= *t);
            if newer {
                self.latest.insert(c.id, (c.tick, u));
            }
            if c.tick == now {
                self.current.insert(c.id, u);
            }
            Ok(())
        } else if c.tick == now {
            self.current.insert(c.id, u);
            Ok(())
        } else {
            Err(Rejected::Stale)
        }
    }

    /// Lockstep: whether every alive agent still waited for has its command for the current tick
    /// (then the tick can be stepped at once). Real time never completes early: it keeps the beat.
    pub fn complete(&self, alive: &BTreeSet<u32>) -> bool {
        !self.realtime
            && self
                .ids
                .iter()
                .filter(|i| alive.contains(i))
                .filter(|i| self.missed.get(i).copied().unwrap_or(0) < self.max_missed)
                .all(|i| self.current.contains_key(i))
    }

    /// The inputs to apply at tick `now` (a robot left out stands still), and the start of the
    /// next tick. `alive`: the agents that are up (a late command of a dead agent is not "late").
    pub fn take(&mut self, now: u64, alive: &BTreeSet<u32>) -> Vec<(u32, [f64; 2])> {
        let current = std::mem::take(&mut self.current);
        if !self.realtime {
            for &i in &self.ids {
                if current.contains_key(&i) {
                    self.missed.remove(&i);
                } else if alive.contains(&i) {
                    let m = self.missed.entry(i).or_insert(0);
                    *m += 1;
                    if *m == self.max_missed {
                        tracing::warn!(
                            id = i,
                            tick = now,
                            "agent misses its commands; no longer waited for"
                        );
                    }
                }
            }
            return current.into_iter().collect();
        }
        self.late += self
            .ids
            .iter()
            .filter(|i| alive.contains(i) && !current.contains_key(i))
            .count() as u64;
        let mut out = Vec::new();
        for &id in &self.ids {
            match self.latest.get(&id) {
                Some((tick, u)) if now.saturating_sub(*tick) <= self.watchdog_ticks => {
                    out.push((id, *u))
                }
                Some(_) => self.held += 1,
                None => {}
            }
        }
        out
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
    fn real_time_holds_a_robot_whose_commands_stop() {
        let alive: BTreeSet<u32> = [0, 1].into();
        let mut g = CommandGate::new([0, 1], true, 3, 3);
        for k in 0..10u64 {
            // Robot 0's agent dies after tick 2; robot 1's keeps sending.
            if k <= 2 {
                g.offer(Some(0), &cmd(0, k, 0.2), k).unwrap();
            }
            g.offer(Some(1), &cmd(1, k, 0.1), k).unwrap();
            let applied = g.take(k, &alive);
            let v0 = applied.iter().find(|(i, _)| *i == 0).map(|(_, u)| u[0]);
            // Ticks 3..=5: the last command repeats (late); from tick 6 on the robot is held.
            assert_eq!(v0, if k <= 5 { Some(0.2) } else { None }, "tick {k}");
            assert!(applied.contains(&(1, [0.1, 0.0])));
        }
        assert_eq!((g.late, g.held), (7, 4));
    }

    #[test]
    fn lockstep_takes_only_this_ticks_command() {
        let alive: BTreeSet<u32> = [0].into();
        let mut g = CommandGate::new([0], false, 3, 3);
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
        let mut g = CommandGate::new([0, 1, 2], false, 3, 2);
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
        // It sends again: waited for again.
        g.offer(Some(1), &cmd(1, 3, 0.1), 3).unwrap();
        g.take(3, &alive);
        g.offer(Some(0), &cmd(0, 4, 0.1), 4).unwrap();
        assert!(!g.complete(&alive));
    }

    #[test]
    fn rogue_commands_are_counted_by_reason() {
        let mut g = CommandGate::new([0, 1], true, 3, 3);
        assert_eq!(g.offer(Some(0), b"{", 5), Err(Rejected::Malformed));
        assert_eq!(g.offer(Some(1), &cmd(0, 5, 0.2), 5), Err(Rejected::WrongId));
        assert_eq!(g.offer(Some(7), &cmd(7, 5, 0.2), 5), Err(Rejected::WrongId));
        assert_eq!(
            g.offer(Some(0), &cmd(0, u64::MAX, 0.2), 5),
            Err(Rejected::FromTheFuture)
        );
        assert_eq!(g.offer(Some(0), &cmd(0, 1, 0.2), 5), Err(Rejected::Stale));
        assert_eq!(g.rejected_total(), 5);
        assert!(g.take(5, &[0, 1].into()).is_empty());
        // An older command arriving after a newer one does not replace it.
        g.offer(Some(0), &cmd(0, 6, 0.2), 6).unwrap();
        g.offer(Some(0), &cmd(0, 5, -0.2), 6).unwrap();
        assert_eq!(g.take(6, &[0].into()), vec![(0, [0.2, 0.0])]);
    }
}
