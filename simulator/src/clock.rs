//! `Clock`: the window in which the simulator gathers one tick's commands before it steps the
//! world.
//!
//! * Lockstep: from now until every agent it waits for has sent its command for the tick
//!   ([`crate::commands::CommandGate::complete`]), at most `cmd_timeout` — deterministic and
//!   faster than real time.
//! * Real time: never before the wall-clock beat (every `dt`), and past it only while a waited-for
//!   command is missing, at most `max_stretch`: **the clock stretches rather than step a robot on
//!   a stale plan**. A fleet whose cycle fits in dt keeps the beat and computes exactly what the
//!   lockstep reference computes; a fleet that is late runs slower than real time (the stretch is
//!   in the summary), never on commands made for an earlier tick. A stretched tick re-anchors the
//!   beat, so the next tick again gets a whole `dt`; a command still missing at
//!   `beat + max_stretch` (a dead, frozen or cut-off agent) leaves its robot held for the tick
//!   ([`crate::commands::CommandGate`]). See docs/design.md, "Real time".

use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub enum Clock {
    Lockstep {
        cmd_timeout: Duration,
    },
    RealTime {
        dt: Duration,
        max_stretch: Duration,
        /// The scheduled step time of the tick being gathered.
        beat: Instant,
        /// Ticks stepped after their beat, and the wall time they added.
        stretched_ticks: u64,
        stretch: Duration,
    },
}

/// When one tick's commands are gathered: not before `earliest`, not after `latest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub earliest: Instant,
    pub latest: Instant,
}

impl Clock {
    pub fn lockstep(cmd_timeout: Duration) -> Self {
        Clock::Lockstep { cmd_timeout }
    }

    /// A real-time clock whose first beat is one `dt` after `now`.
    pub fn real_time(dt: Duration, max_stretch: Duration, now: Instant) -> Self {
        Clock::RealTime {
            dt,
            max_stretch,
            beat: now,
            stretched_ticks: 0,
            stretch: Duration::ZERO,
        }
    }

    pub fn is_realtime(&self) -> bool {
        matches!(self, Clock::RealTime { .. })
    }

    /// The window of the tick that is published at `now`.
    pub fn window(&mut self, now: Instant) -> Window {
        match self {
            Clock::Lockstep { cmd_timeout } => Window {
                earliest: now,
                latest: now + *cmd_timeout,
            },
            Clock::RealTime {
                dt,
                max_stretch,
                beat,
                ..
            } => {
                *beat += *dt;
                // A stall of the simulator itself (a suspended process): start the beat again
                // from now instead of running the missed ticks in a burst.
                if *beat < now {
                    *beat = now + *dt;
                }
                Window {
                    earliest: *beat,
                    latest: *beat + *max_stretch,
                }
            }
        }
    }

    /// The tick was stepped at `at`: past its beat, the beat moves there (the next tick gets a
    /// whole `dt` again) and the stretch is counted.
    pub fn stepped(&mut self, at: Instant) {
        if let Clock::RealTime {
            dt,
            beat,
            stretched_ticks,
            stretch,
            ..
        } = self
        {
            // A step within a tenth of dt (at most a millisecond) of its beat is on time: the
            // gather loop wakes a little after the instant it waits for.
            if at > *beat + (*dt / 10).min(Duration::from_millis(1)) {
                *stretched_ticks += 1;
                *stretch += at - *beat;
                *beat = at;
            }
        }
    }

    /// Real time: ticks stepped after their beat and the wall time they added (zero in lockstep).
    pub fn stretch(&self) -> (u64, Duration) {
        match self {
            Clock::Lockstep { .. } => (0, Duration::ZERO),
            Clock::RealTime {
                stretched_ticks,
                stretch,
                ..
            } => (*stretched_ticks, *stretch),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_time_keeps_the_beat_and_stretches_when_late() {
        let t0 = Instant::now();
        let dt = Duration::from_millis(100);
        let stretch = Duration::from_millis(300);
        let mut c = Clock::real_time(dt, stretch, t0);
        let w = c.window(t0);
        assert_eq!((w.earliest, w.latest), (t0 + dt, t0 + dt + stretch));
        // Stepped on its beat: the next window is one dt later, whatever the processing took.
        c.stepped(t0 + dt);
        let w = c.window(t0 + Duration::from_millis(130));
        assert_eq!(w.earliest, t0 + 2 * dt);
        // Stepped 60 ms late (a command was missing): counted, and the beat moves there.
        let late = t0 + 2 * dt + Duration::from_millis(60);
        c.stepped(late);
        assert_eq!(c.stretch(), (1, Duration::from_millis(60)));
        assert_eq!(c.window(late).earliest, late + dt);
        // A stall of a second: the beat starts again from now.
        let stalled = late + Duration::from_secs(1);
        assert_eq!(c.window(stalled).earliest, stalled + dt);
    }

    #[test]
    fn lockstep_gathers_from_now_until_the_timeout() {
        let t0 = Instant::now();
        let mut l = Clock::lockstep(Duration::from_secs(2));
        let w = l.window(t0);
        assert_eq!((w.earliest, w.latest), (t0, t0 + Duration::from_secs(2)));
        l.stepped(t0 + Duration::from_secs(1));
        assert_eq!(l.stretch(), (0, Duration::ZERO));
        assert!(!l.is_realtime());
    }
}
