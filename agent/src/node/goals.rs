//! Operators' goals for this robot, from any Zenoh client: a `put` on `agent/{id}/goal`, or a
//! `get` with the goal as payload (answered `{ok: true, ...}` or with an error reply saying why).
//! Validated where they arrive (`common::goal::parse_goal`); accepted ones are handed to the
//! control loop, which applies them at the start of its next cycle. A rejected goal also becomes a
//! `goal_rejected` event.

use super::events::Events;
use common::goal::{parse_goal, GoalError, GoalRequest};
use common::keys::Keys;
use common::messages::EventKind;
use common::scenario::Arena;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use zenoh::bytes::Encoding;
use zenoh::Session;

/// How many accepted goals may wait for the next cycle (the control loop takes them all each
/// cycle): a goal beyond that, from an operator sending far faster than the control rate, is
/// refused like a malformed one, with its reason.
pub const GOALS_QUEUED: usize = 64;

/// Declares the goal queryable and subscriber of robot `id` and serves them. Returns the
/// receiver of accepted goals and the two serving tasks (for the caller to abort).
pub async fn serve(
    session: &Session,
    keys: &Keys,
    id: u32,
    arena: Arena,
    margin: f64,
    events: Events,
    tick: Arc<AtomicU64>,
) -> anyhow::Result<(mpsc::Receiver<GoalRequest>, [JoinHandle<()>; 2])> {
    let (tx, rx) = mpsc::channel::<GoalRequest>(GOALS_QUEUED);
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
    let (tx1, ev1, t1) = (tx.clone(), events.clone(), tick.clone());
    let get_task = tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            let payload = q
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            match parse_goal(&payload, &arena, margin).and_then(|g| offer(&tx1, g)) {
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
                    let tick = t1.load(Ordering::Relaxed);
                    ev1.put(
                        tick,
                        EventKind::GoalRejected,
                        serde_json::json!(e.to_string()),
                    )
                    .await;
                }
            }
        }
    });
    let put_task = tokio::spawn(async move {
        while let Ok(sample) = subscriber.recv_async().await {
            match parse_goal(&sample.payload().to_bytes(), &arena, margin)
                .and_then(|g| offer(&tx, g))
            {
                Ok(_) => {}
                Err(e) => {
                    let tick = tick.load(Ordering::Relaxed);
                    events
                        .put(
                            tick,
                            EventKind::GoalRejected,
                            serde_json::json!(e.to_string()),
                        )
                        .await
                }
            }
        }
    });
    Ok((rx, [get_task, put_task]))
}

/// Queues a valid goal for the control loop, or says why it cannot.
fn offer(tx: &mpsc::Sender<GoalRequest>, g: GoalRequest) -> Result<GoalRequest, GoalError> {
    tx.try_send(g.clone()).map(|()| g).map_err(|e| match e {
        mpsc::error::TrySendError::Full(_) => GoalError::Busy(format!(
            "{GOALS_QUEUED} goals already wait for the next control cycle"
        )),
        mpsc::error::TrySendError::Closed(_) => {
            GoalError::Busy("the agent is shutting down".into())
        }
    })
}
