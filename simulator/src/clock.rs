//! `Clock`: the window in which the simulator gathers one tick's commands before it steps the
//! world.
//!
//! * Lockstep: from now until every agent it waits for has sent its command for the tick
//!   ([`crate::commands::CommandGate::complete`]), at most `cmd_timeout` — deterministic and
//!   faster than real time.
//! * Real time: never before the wall-clock beat (every `dt`), and past it only while a waited-for
//!   command is missing, at most the *stretch*: **the clock stretches rather than step a robot on
//!   a stale plan**. A fleet whose cycle fits in dt keeps the beat and computes exactly what the
//!   lockstep reference computes; a fleet that is late runs slower than real time (the stretch is
//!   in the summary), never on commands made for an earlier tick. A stretched tick re-anchors the
//!   beat, so the next tick again gets a whole `dt`; a command still missing at
//!   `beat + stretch` (a dead, frozen or cut-off agent) leaves its robot held for the tick
//!   ([`crate::commands::CommandGate`]). See docs/design.md, "Real time".
//!
//! **The stretch follows the fleet's cycle** ([`StretchBounds`]): 1.5 × the longest cycle (a
//! tick's publication to its last command) of the last [`CYCLE_WINDOW`] ticks, never below
//! `min` and never above `max`. Why: a fixed stretch shorter than the ring's cycle (64 agent
//! processes on 2 cores: 0.24–0.39 s of wall time a tick) holds the last robots of the ring every tick, and their
//! agents, waiting ¾ of the stretch for their predecessors, time out in turn — the ring never
//! comes back into step. The factor is what those waits need: an agent waits ¾ of the stretch
//! for its predecessor's plan, which comes at most a cycle after the tick, and ¾ × 1.5 > 1. An
//! agent that is slow but working lengthens it (its command for the tick just stepped comes in
//! the next tick's window, [`Clock::command_for_previous_tick`]), and the fleet runs slower
//! rather than without it. A dead agent is not waited for after its first miss; one that comes
//! back after a freeze is slow while it catches up, and that counts (a 3 s freeze raised the
//! stretch to 0.7–1.05 s for [`CYCLE_WINDOW`] ticks, measured). Only time is at stake: the world
//! does not move while a tick waits.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// How many of the last ticks' cycles the stretch is taken from (5 s at the paper's dt): long
/// enough to span a slow patch, short enough that one slow tick does not slow the run for long.
pub const CYCLE_WINDOW: usize = 50;

/// The stretch is this many times the longest cycle of the window (see the module's doc).
pub const CYCLE_MARGIN: f64 = 1.5;

/// Real time: the least and the most a tick waits past its beat for a missing command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StretchBounds {
    /// What a fleet whose cycles fit gets (`simulator --min-stretch-ms`, 300 ms): a dead agent
    /// costs this once.
    pub min: Duration,
    /// The most, whatever the cycles measured (`simulator --max-stretch-ms`, 2 s: the agents
    /// then wait 1.5 s for a predecessor, and never more than their lockstep 2 s).
    pub max: Duration,
}

impl StretchBounds {
    /// `min` above `max` is lowered to it: `--max-stretch-ms 100` alone is a fixed 100 ms.
    pub fn new(min: Duration, max: Duration) -> Self {
        StretchBounds {
            min: min.min(max),
            max,
        }
    }

    /// One fixed stretch (no adaptation).
    pub fn fixed(stretch: Duration) -> Self {
        Self::new(stretch, stretch)
    }
}

impl Default for StretchBounds {
    fn default() -> Self {
        Self::new(Duration::from_millis(300), Duration::from_millis(2000))
    }
}

#[derive(Debug, Clone)]
pub enum Clock {
    Lockstep {
        cmd_timeout: Duration,
    },
    RealTime {
        dt: Duration,
        bounds: StretchBounds,
        /// The stretch of the tick being gathered.
        stretch: Duration,
        /// The scheduled step time of the tick being gathered.
        beat: Instant,
        /// When the tick being gathered, and the one before, were published.
        opened: Option<Instant>,
        opened_before: Option<Instant>,
        /// The longest cycle seen of each of the last ticks (oldest first; `None`: the tick
        /// ended without all its commands, and none came later); the tick being gathered's in
        /// `cycle`.
        cycles: VecDeque<Option<Duration>>,
        cycle: Option<Duration>,
        /// Ticks stepped after their beat, the wall time they added, and the longest stretch
        /// the measured cycles asked for (the first tick's, with nothing measured, is not).
        stretched_ticks: u64,
        stretched: Duration,
        peak: Duration,
    },
}

/// A tick's cycle was at least `c`: the longest seen of it.
fn lengthen(cycle: &mut Option<Duration>, c: Duration) {
    *cycle = Some(cycle.map_or(c, |old| old.max(c)));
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

    /// A real-time clock whose first beat is one `dt` after `now`. Its first tick waits up to
    /// `bounds.max`: no cycle has been measured yet.
    pub fn real_time(dt: Duration, bounds: StretchBounds, now: Instant) -> Self {
        Clock::RealTime {
            dt,
            bounds,
            stretch: bounds.max,
            beat: now,
            opened: None,
            opened_before: None,
            cycles: VecDeque::with_capacity(CYCLE_WINDOW),
            cycle: None,
            stretched_ticks: 0,
            stretched: Duration::ZERO,
            peak: Duration::ZERO,
        }
    }

    pub fn is_realtime(&self) -> bool {
        matches!(self, Clock::RealTime { .. })
    }

    /// Real time: how long past its beat the tick being gathered waits (announced in the tick,
    /// so that the agents take their waits from it; call it after [`Clock::window`]). `None` in
    /// lockstep.
    pub fn stretch_now(&self) -> Option<Duration> {
        match self {
            Clock::Lockstep { .. } => None,
            Clock::RealTime { stretch, .. } => Some(*stretch),
        }
    }

    /// The window of the tick that is published at `now` (real time: with the stretch taken
    /// from the cycles measured, [`Clock::stretch_now`] until the next window).
    pub fn window(&mut self, now: Instant) -> Window {
        match self {
            Clock::Lockstep { cmd_timeout } => Window {
                earliest: now,
                latest: now + *cmd_timeout,
            },
            Clock::RealTime {
                dt,
                bounds,
                stretch,
                beat,
                opened,
                opened_before,
                cycles,
                peak,
                ..
            } => {
                *stretch = match cycles.iter().flatten().max() {
                    // Nothing measured (the first tick, or a window of ticks that all ended
                    // short of their commands): the most.
                    None => bounds.max,
                    Some(c) => {
                        let s = c.mul_f64(CYCLE_MARGIN).clamp(bounds.min, bounds.max);
                        *peak = (*peak).max(s);
                        s
                    }
                };
                *beat += *dt;
                // A stall of the simulator itself (a suspended process): start the beat again
                // from now instead of running the missed ticks in a burst.
                if *beat < now {
                    *beat = now + *dt;
                }
                *opened_before = *opened;
                *opened = Some(now);
                Window {
                    earliest: *beat,
                    latest: *beat + *stretch,
                }
            }
        }
    }

    /// Every command waited for of the tick being gathered had come at `at`: its cycle.
    pub fn commands_complete(&mut self, at: Instant) {
        if let Clock::RealTime {
            opened: Some(o),
            cycle,
            ..
        } = self
        {
            lengthen(cycle, at.saturating_duration_since(*o));
        }
    }

    /// A command for the tick stepped last came at `at`, too late for it: that tick's cycle was
    /// at least this long (a working agent the stretch was too short for).
    pub fn command_for_previous_tick(&mut self, at: Instant) {
        if let Clock::RealTime {
            opened_before,
            cycles,
            ..
        } = self
        {
            if let (Some(o), Some(last)) = (*opened_before, cycles.back_mut()) {
                lengthen(last, at.saturating_duration_since(o));
            }
        }
    }

    /// The tick was stepped at `at`: past its beat, the beat moves there (the next tick gets a
    /// whole `dt` again) and the stretch is counted; its cycle joins the window.
    pub fn stepped(&mut self, at: Instant) {
        if let Clock::RealTime {
            dt,
            beat,
            cycles,
            cycle,
            stretched_ticks,
            stretched,
            ..
        } = self
        {
            // A step within a tenth of dt (at most a millisecond) of its beat is on time: the
            // gather loop wakes a little after the instant it waits for.
            if at > *beat + (*dt / 10).min(Duration::from_millis(1)) {
                *stretched_ticks += 1;
                *stretched += at - *beat;
                *beat = at;
            }
            if cycles.len() == CYCLE_WINDOW {
                cycles.pop_front();
            }
            cycles.push_back(cycle.take());
        }
    }

    /// Real time: ticks stepped after their beat and the wall time they added (zero in lockstep).
    pub fn stretch(&self) -> (u64, Duration) {
        match self {
            Clock::Lockstep { .. } => (0, Duration::ZERO),
            Clock::RealTime {
                stretched_ticks,
                stretched,
                ..
            } => (*stretched_ticks, *stretched),
        }
    }

    /// Real time: the longest stretch the measured cycles gave a tick (zero in lockstep, and
    /// before any cycle was measured).
    pub fn peak_stretch(&self) -> Duration {
        match self {
            Clock::Lockstep { .. } => Duration::ZERO,
            Clock::RealTime { peak, .. } => *peak,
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
        let mut c = Clock::real_time(dt, StretchBounds::fixed(stretch), t0);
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

    /// One real-time tick: opened at `t`, its commands complete `cycle` later (`None`: never),
    /// stepped at its window's end or at the beat, whichever comes after. Returns the stretch
    /// it was given and when it was stepped.
    fn tick(c: &mut Clock, t: Instant, cycle: Option<Duration>) -> (Duration, Instant) {
        let w = c.window(t);
        let stretch = c.stretch_now().unwrap();
        assert_eq!(w.latest - w.earliest, stretch);
        let at = match cycle {
            Some(d) => {
                c.commands_complete(t + d);
                (t + d).max(w.earliest)
            }
            None => w.latest,
        };
        c.stepped(at);
        (stretch, at)
    }

    #[test]
    fn the_stretch_follows_the_fleets_cycle_within_its_bounds() {
        let ms = Duration::from_millis;
        let dt = ms(100);
        let t0 = Instant::now();
        let mut c = Clock::real_time(dt, StretchBounds::new(ms(300), ms(2000)), t0);
        // Nothing measured yet: the first tick may wait the most.
        let (s, mut t) = tick(&mut c, t0, Some(ms(40)));
        assert_eq!(s, ms(2000));
        assert_eq!(c.peak_stretch(), Duration::ZERO);
        // A fleet whose cycle fits: the least.
        for _ in 0..5 {
            let (s, at) = tick(&mut c, t, Some(ms(60)));
            assert_eq!(s, ms(300));
            t = at;
        }
        // A slow patch: 1.5 x the longest cycle, from the next tick on.
        let (s, at) = tick(&mut c, t, Some(ms(400)));
        assert_eq!(s, ms(300));
        let (s, at) = tick(&mut c, at, Some(ms(100)));
        assert_eq!(s, ms(600));
        // A tick stepped short of a command that comes in the next tick's window: the cycle was
        // at least that long.
        let short_opened = at;
        let (_, stepped) = tick(&mut c, short_opened, None);
        let w = c.window(stepped);
        let late = stepped + ms(100);
        c.command_for_previous_tick(late);
        c.commands_complete(stepped + ms(20));
        c.stepped(w.earliest);
        let (s, at) = tick(&mut c, w.earliest, Some(ms(20)));
        assert_eq!(s, (late - short_opened).mul_f64(1.5));
        assert!(s > ms(600) && s < ms(2000), "{s:?}");
        // Never more than the most.
        let (_, at) = tick(&mut c, at, Some(ms(5000)));
        let (s, mut t) = tick(&mut c, at, Some(ms(20)));
        assert_eq!(s, ms(2000));
        assert_eq!(c.peak_stretch(), ms(2000));
        // The slow tick stays in the window for CYCLE_WINDOW ticks, then the least again.
        for _ in 1..CYCLE_WINDOW {
            let (s, at) = tick(&mut c, t, Some(ms(20)));
            assert_eq!(s, ms(2000));
            t = at;
        }
        assert_eq!(tick(&mut c, t, Some(ms(20))).0, ms(300));
    }

    #[test]
    fn a_fixed_stretch_never_moves() {
        let ms = Duration::from_millis;
        let t0 = Instant::now();
        let mut c = Clock::real_time(ms(100), StretchBounds::fixed(ms(150)), t0);
        let mut t = t0;
        for cycle in [None, Some(ms(1)), Some(ms(900)), None, Some(ms(10))] {
            let (s, at) = tick(&mut c, t, cycle);
            assert_eq!(s, ms(150));
            t = at;
        }
        // A least above the most is lowered to it.
        assert_eq!(
            StretchBounds::new(ms(300), ms(100)),
            StretchBounds::fixed(ms(100))
        );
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
