//! `Clock`: when the simulator stops gathering one tick's commands and steps the world.
//!
//! * Lockstep: when every agent it waits for has sent its command for the tick
//!   ([`crate::commands::CommandGate::complete`]), or after `cmd_timeout` — deterministic and
//!   faster than real time.
//! * Real time: at the next wall-clock tick, every `dt`. A clock that fell more than a tick behind
//!   (a stall, a suspended process) drops the ticks it missed instead of running them in a burst
//!   the agents cannot follow.

use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub enum Clock {
    Lockstep { cmd_timeout: Duration },
    RealTime { dt: Duration, next: Instant },
}

impl Clock {
    pub fn new(realtime: bool, dt: Duration, cmd_timeout: Duration, now: Instant) -> Self {
        if realtime {
            Clock::RealTime { dt, next: now }
        } else {
            Clock::Lockstep { cmd_timeout }
        }
    }

    pub fn is_realtime(&self) -> bool {
        matches!(self, Clock::RealTime { .. })
    }

    /// The latest moment to step the world for the tick that starts `now`, and whether ticks were
    /// dropped to get there.
    pub fn deadline(&mut self, now: Instant) -> (Instant, bool) {
        match self {
            Clock::Lockstep { cmd_timeout } => (now + *cmd_timeout, false),
            Clock::RealTime { dt, next } => {
                *next += *dt;
                if *next + *dt < now {
                    *next = now + *dt;
                    (*next, true)
                } else {
                    (*next, false)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_time_keeps_the_beat_and_drops_what_it_missed() {
        let t0 = Instant::now();
        let dt = Duration::from_millis(100);
        let mut c = Clock::new(true, dt, Duration::from_secs(2), t0);
        assert_eq!(c.deadline(t0), (t0 + dt, false));
        // A tick that took 30 ms does not shift the beat.
        assert_eq!(
            c.deadline(t0 + Duration::from_millis(130)),
            (t0 + 2 * dt, false)
        );
        // Stalled for a second: restart one dt from now, ticks dropped.
        let late = t0 + Duration::from_secs(1);
        assert_eq!(c.deadline(late), (late + dt, true));
        let mut l = Clock::new(false, dt, Duration::from_secs(2), t0);
        assert_eq!(l.deadline(t0), (t0 + Duration::from_secs(2), false));
        assert!(!l.is_realtime() && c.is_realtime());
    }
}
