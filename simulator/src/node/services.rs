//! What the simulator answers besides ticks: the scenario (`sim/scenario`), goals for robots that
//! do not exist (`agent/*/goal`, an error reply naming the ids), and `sim/stop`.

use common::goal::names_several;
use common::keys::Keys;
use common::Scenario;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use tokio::task::JoinHandle;
use zenoh::bytes::Encoding;
use zenoh::Session;

fn z(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

/// Serves the scenario on `sim/scenario` (agents and observers fetch it at start-up).
pub async fn scenario(
    session: &Session,
    keys: &Keys,
    scenario: &Scenario,
) -> anyhow::Result<JoinHandle<()>> {
    let body = serde_json::to_vec(scenario)?;
    let queryable = session
        .declare_queryable(keys.sim_scenario())
        .await
        .map_err(z)?;
    let key = keys.sim_scenario();
    Ok(tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            let _ = q
                .reply(&key, body.clone())
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    }))
}

/// Answers goals for robots that are not in the scenario with an error reply (the agents answer
/// their own; this queryable is not `complete`, so a get for a real agent reaches that agent).
/// A get on a key with wildcards is left to the agents it reaches.
pub async fn unknown_goals(
    session: &Session,
    keys: &Keys,
    ids: BTreeSet<u32>,
) -> anyhow::Result<JoinHandle<()>> {
    let queryable = session
        .declare_queryable(keys.goals())
        .complete(false)
        .await
        .map_err(z)?;
    let keys = keys.clone();
    Ok(tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            // A get on a key with wildcards (`agent/*/goal`) is for every robot it matches, and
            // each alive one answers for itself; only a key naming one unknown robot is ours.
            if names_several(q.key_expr().as_str()) {
                continue;
            }
            match keys.agent_id_of(q.key_expr().as_str()) {
                Some(i) if ids.contains(&i) => {} // the agent answers
                other => {
                    let what = other
                        .map_or_else(|| format!("{:?}", q.key_expr().as_str()), |i| i.to_string());
                    let body = serde_json::json!({"ok": false, "error": format!("unknown agent id {what} (ids {ids:?})")});
                    let _ = q
                        .reply_err(body.to_string())
                        .encoding(Encoding::APPLICATION_JSON)
                        .await;
                }
            }
        }
    }))
}

/// A get on `sim/stop` sets `stop` (the run ends after the current tick, with a summary) and is
/// answered `{ok: true, tick}`.
pub async fn stop(
    session: &Session,
    keys: &Keys,
    stop: Arc<AtomicBool>,
    tick: Arc<AtomicU64>,
) -> anyhow::Result<JoinHandle<()>> {
    let queryable = session
        .declare_queryable(keys.sim_stop())
        .await
        .map_err(z)?;
    let key = keys.sim_stop();
    Ok(tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            stop.store(true, Ordering::SeqCst);
            let body = serde_json::json!({"ok": true, "tick": tick.load(Ordering::SeqCst)});
            let _ = q
                .reply(&key, body.to_string())
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    }))
}
