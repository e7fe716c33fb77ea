//! Operators' goals for this robot, from any Zenoh client: a `put` on `agent/{id}/goal`, or a
//! `get` with the goal as payload (answered `{ok: true, ...}` or with an error reply saying why).
//! Validated where they arrive (`common::goal::parse_goal_on`: a goal on a key with wildcards,
//! which reaches several robots, is refused; a cancel on one is a fleet-wide stop); accepted ones
//! are handed to the
//! control loop, which applies them at the start of its next cycle. A rejected goal also becomes a
//! `goal_rejected` event.
//!
//! A flood costs the control loop nothing. Each goal is a whole route, so only the latest one
//! accepted before a cycle matters: it replaces the one waiting ([`PendingGoal`]), and the cycle
//! applies one goal and puts one event, however many came (the event says how many it
//! superseded). Rejections become events at most [`REJECTION_EVENTS_PER_S`] a second, the next
//! one saying how many were not reported one by one. Measured before (yard4, real time, a Python
//! client putting ~1300 goals a second): up to 64 goals queued per robot and each an event put in
//! the control loop's cycle, the clock stretched by 18–22 s, 124–164 barrier timeouts, 293–319
//! late commands, and goals past 64 refused.

use super::events::Events;
use common::goal::{parse_goal_on, GoalError, GoalRequest};
use common::keys::Keys;
use common::messages::EventKind;
use common::scenario::Arena;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;
use zenoh::bytes::Encoding;
use zenoh::Session;

/// Rejected goals reported as events per second at most; the rest are counted and said in the
/// next event that is sent (`... (and N more rejected goals not reported one by one)`).
pub const REJECTION_EVENTS_PER_S: u32 = 10;

/// The goal waiting for the control loop's next cycle: the latest accepted, and how many accepted
/// goals it replaced before any cycle applied them.
#[derive(Debug, Default)]
pub struct PendingGoal {
    latest: Option<GoalRequest>,
    superseded: u64,
}

/// Where the goal intake leaves goals for the control loop, and what it refused.
#[derive(Clone, Default)]
pub struct GoalIntake {
    pending: Arc<Mutex<PendingGoal>>,
    rejected: Arc<AtomicU64>,
}

impl GoalIntake {
    /// The goal to apply this cycle, if one came, and how many goals it superseded.
    pub fn take(&self) -> Option<(GoalRequest, u64)> {
        let mut p = self.pending.lock().unwrap();
        let superseded = std::mem::take(&mut p.superseded);
        p.latest.take().map(|g| (g, superseded))
    }

    /// Goals refused since the start (malformed, out of the arena, ...), puts and gets.
    pub fn rejected(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed)
    }

    /// Leaves a valid goal for the next cycle, replacing one waiting; returns it (for the reply).
    fn offer(&self, g: GoalRequest) -> GoalRequest {
        let mut p = self.pending.lock().unwrap();
        if p.latest.replace(g.clone()).is_some() {
            p.superseded += 1;
        }
        g
    }
}

/// Rejections turned into events at a bounded rate.
struct RejectionEvents {
    events: Events,
    tick: Arc<AtomicU64>,
    rejected: Arc<AtomicU64>,
    limiter: Mutex<RateLimit>,
}

impl RejectionEvents {
    async fn report(&self, error: &GoalError) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
        let unreported = self.limiter.lock().unwrap().admit(Instant::now());
        let Some(unreported) = unreported else {
            return;
        };
        let mut text = error.to_string();
        if unreported > 0 {
            text.push_str(&format!(
                " (and {unreported} more rejected goals not reported one by one)"
            ));
        }
        let tick = self.tick.load(Ordering::Relaxed);
        self.events
            .put(tick, EventKind::GoalRejected, serde_json::json!(text))
            .await;
    }
}

/// At most `per_second` admissions in any window of one second from its first admission.
#[derive(Debug)]
struct RateLimit {
    per_second: u32,
    window_start: Option<Instant>,
    admitted: u32,
    held_back: u64,
}

impl RateLimit {
    fn new(per_second: u32) -> Self {
        RateLimit {
            per_second,
            window_start: None,
            admitted: 0,
            held_back: 0,
        }
    }

    /// `Some(held back since the last admission)` when this one may go, `None` when it is held
    /// back (and counted).
    fn admit(&mut self, now: Instant) -> Option<u64> {
        let fresh = self
            .window_start
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1));
        if fresh {
            self.window_start = Some(now);
            self.admitted = 0;
        }
        if self.admitted >= self.per_second {
            self.held_back += 1;
            return None;
        }
        self.admitted += 1;
        Some(std::mem::take(&mut self.held_back))
    }
}

/// Declares the goal queryable and subscriber of robot `id` and serves them. Returns where
/// accepted goals wait for the control loop, and the two serving tasks (for the caller to abort).
pub async fn serve(
    session: &Session,
    keys: &Keys,
    id: u32,
    arena: Arena,
    margin: f64,
    events: Events,
    tick: Arc<AtomicU64>,
) -> anyhow::Result<(GoalIntake, [JoinHandle<()>; 2])> {
    let intake = GoalIntake::default();
    let rejections = Arc::new(RejectionEvents {
        events,
        tick,
        rejected: intake.rejected.clone(),
        limiter: Mutex::new(RateLimit::new(REJECTION_EVENTS_PER_S)),
    });
    // Complete: a get's default target (BestMatching) then always reaches this agent, never only
    // the simulator's catch-all for unknown ids (seen: every other get went unanswered).
    let queryable = session
        .declare_queryable(keys.goal(id))
        .complete(true)
        .await
        .map_err(|e| anyhow::anyhow!("goal queryable: {e}"))?;
    let subscriber = session
        .declare_subscriber(keys.goal(id))
        .await
        .map_err(|e| anyhow::anyhow!("goal subscriber: {e}"))?;
    let reply_key = keys.goal(id);
    let own_key = reply_key.clone();
    let (in1, rej1) = (intake.clone(), rejections.clone());
    let get_task = tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            let payload = q
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            let key = q.key_expr().as_str();
            match parse_goal_on(key, &reply_key, &payload, &arena, margin).map(|g| in1.offer(g)) {
                Ok(g) => {
                    let body = serde_json::json!({"ok": true, "id": id, "goal": g});
                    let _ = q
                        .reply(&reply_key, body.to_string())
                        .encoding(Encoding::APPLICATION_JSON)
                        .await;
                }
                Err(e) => {
                    let body = serde_json::json!({"ok": false, "id": id, "error": e.to_string()});
                    let _ = q
                        .reply_err(body.to_string())
                        .encoding(Encoding::APPLICATION_JSON)
                        .await;
                    rej1.report(&e).await;
                }
            }
        }
    });
    let in2 = intake.clone();
    let put_task = tokio::spawn(async move {
        while let Ok(sample) = subscriber.recv_async().await {
            let key = sample.key_expr().as_str();
            let payload = sample.payload().to_bytes();
            if let Err(e) =
                parse_goal_on(key, &own_key, &payload, &arena, margin).map(|g| in2.offer(g))
            {
                rejections.report(&e).await;
            }
        }
    });
    Ok((intake, [get_task, put_task]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn goal(x: f64) -> GoalRequest {
        GoalRequest::Route {
            waypoints: vec![[x, 0.0]],
            heading: None,
        }
    }

    #[test]
    fn the_latest_goal_wins_and_says_how_many_it_superseded() {
        let intake = GoalIntake::default();
        assert!(intake.take().is_none());
        for i in 0..1000 {
            intake.offer(goal(i as f64 / 1000.0));
        }
        assert_eq!(intake.take(), Some((goal(0.999), 999)));
        assert!(intake.take().is_none(), "one goal per flood, applied once");
        intake.offer(GoalRequest::Cancel);
        assert_eq!(intake.take(), Some((GoalRequest::Cancel, 0)));
    }

    #[test]
    fn rejection_events_are_bounded_per_second_and_count_the_rest() {
        let mut limit = RateLimit::new(3);
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let admitted: Vec<Option<u64>> = (0..10).map(|i| limit.admit(at(i))).collect();
        assert_eq!(&admitted[..3], &[Some(0), Some(0), Some(0)]);
        assert!(admitted[3..].iter().all(Option::is_none));
        // A new window: the first event says how many were held back.
        assert_eq!(limit.admit(at(1000)), Some(7));
        assert_eq!(limit.admit(at(1001)), Some(0));
    }
}
