//! The agent's events on `agent/{id}/event`: goals accepted, rejected and reached, routes
//! finished, fallbacks, blocked goals. Best effort: an event that cannot be sent is logged, never
//! an error that stops the robot's control.

use common::keys::Keys;
use common::messages::{EventKind, EventMsg};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Session;

/// Where one agent's events go.
#[derive(Clone)]
pub struct Events {
    session: Session,
    keys: Keys,
    id: u32,
}

impl Events {
    pub fn new(session: &Session, keys: &Keys, id: u32) -> Self {
        Events {
            session: session.clone(),
            keys: keys.clone(),
            id,
        }
    }

    pub async fn put(&self, tick: u64, kind: EventKind, detail: serde_json::Value) {
        let ev = EventMsg {
            id: self.id,
            tick,
            kind,
            detail,
        };
        if let Err(e) = self
            .session
            .put(
                self.keys.event(self.id),
                serde_json::to_vec(&ev).unwrap_or_default(),
            )
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(CongestionControl::Block)
            .await
        {
            tracing::warn!(id = self.id, "event {kind}: {e}");
        }
    }

    /// `goal_reached` for each waypoint reached since the last report (`reached` counts them),
    /// and `route_finished` after the last one.
    pub async fn progress(&self, tick: u64, (done, len): (usize, usize), reached: &mut usize) {
        while *reached < done {
            self.put(
                tick,
                EventKind::GoalReached,
                serde_json::json!({ "waypoint": *reached }),
            )
            .await;
            *reached += 1;
            if *reached == len {
                self.put(tick, EventKind::RouteFinished, serde_json::Value::Null)
                    .await;
            }
        }
    }
}
