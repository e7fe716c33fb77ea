//! One set of Zenoh flags for every binary, in the style of zenoh's own `examples/src/lib.rs`
//! (`CommonArgs`), converted into a `zenoh::Config` in exactly one place.

use clap::Args;

/// Zenoh session flags, flattened into every binary with `#[command(flatten)]`.
#[derive(Debug, Clone, Default, Args)]
pub struct ZenohArgs {
    /// A configuration file (JSON5); the flags below override it.
    #[arg(short, long, value_name = "FILE")]
    pub config: Option<String>,
    /// Session mode.
    #[arg(short, long, value_parser = ["peer", "client"])]
    pub mode: Option<String>,
    /// Endpoints to connect to, e.g. `tcp/192.168.1.2:7447`.
    #[arg(short = 'e', long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    #[arg(short, long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Disable multicast scouting (discovery then goes only through --connect).
    #[arg(long)]
    pub no_multicast_scouting: bool,
}

impl ZenohArgs {
    /// Loopback-only args for tests and the embedded launcher: no multicast, explicit endpoints.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohArgs {
            config: None,
            mode: Some("peer".into()),
            connect,
            listen,
            no_multicast_scouting: true,
        }
    }

    /// Builds the session configuration: file first, then flag overrides.
    pub fn to_config(&self) -> anyhow::Result<zenoh::Config> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow::anyhow!("zenoh config {path}: {e}"))?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
        };
        if let Some(mode) = &self.mode {
            set(&mut config, "mode", format!("{mode:?}"))?;
        }
        if !self.connect.is_empty() {
            set(
                &mut config,
                "connect/endpoints",
                serde_json::to_string(&self.connect)?,
            )?;
        }
        if !self.listen.is_empty() {
            set(
                &mut config,
                "listen/endpoints",
                serde_json::to_string(&self.listen)?,
            )?;
        }
        if self.no_multicast_scouting {
            set(&mut config, "scouting/multicast/enabled", "false".into())?;
        }
        // Keep timestamps off the critical path: our messages carry their own tick.
        Ok(config)
    }
}

/// A duration flag in seconds, for every binary's clap `value_parser`: a finite number from 0 to
/// a day (`Duration::from_secs_f64` panics on NaN, negative or huge values).
pub fn seconds(text: &str) -> Result<f64, String> {
    let v: f64 = text.parse().map_err(|e| format!("{e}"))?;
    if v.is_finite() && (0.0..=86_400.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{text} is not a number of seconds from 0 to 86400"))
    }
}

/// Opens a session from the flags.
pub async fn open(args: &ZenohArgs) -> anyhow::Result<zenoh::Session> {
    let config = args.to_config()?;
    zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))
}

/// Asks the simulator for the scenario on `sim/scenario`, retrying until it answers or `timeout`.
pub async fn fetch_scenario(
    session: &zenoh::Session,
    keys: &crate::keys::Keys,
    timeout: std::time::Duration,
) -> anyhow::Result<crate::Scenario> {
    use anyhow::Context;
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let replies = session
            .get(keys.sim_scenario())
            .timeout(std::time::Duration::from_secs(1))
            .await
            .map_err(|e| anyhow::anyhow!("get scenario: {e}"))?;
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                let scenario: crate::Scenario =
                    serde_json::from_slice(&sample.payload().to_bytes())
                        .context("the simulator's scenario is not valid JSON")?;
                // Checked as a file would be: whoever answers on sim/scenario is a peer, not us.
                scenario.check(&keys.sim_scenario())?;
                return Ok(scenario);
            }
        }
        if std::time::Instant::now() > deadline {
            anyhow::bail!(
                "no simulator answered on {} within {:?}",
                keys.sim_scenario(),
                timeout
            );
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}

/// The ids holding an `alive/{role}/{id}` liveliness token, kept up to date by a subscriber
/// (with history, so tokens declared before us count). Keep the returned subscriber alive.
pub type AliveSet = std::sync::Arc<std::sync::Mutex<std::collections::BTreeSet<u32>>>;

pub async fn alive_set(
    session: &zenoh::Session,
    keys: &crate::keys::Keys,
    role: &str,
) -> anyhow::Result<(zenoh::pubsub::Subscriber<()>, AliveSet)> {
    let set = AliveSet::default();
    let (set_cb, keys_cb) = (set.clone(), keys.clone());
    let sub = session
        .liveliness()
        .declare_subscriber(keys.alive_role(role))
        .history(true)
        .callback(move |s| {
            if let Some(i) = keys_cb.alive_id_of(s.key_expr().as_str()) {
                let mut a = set_cb.lock().unwrap();
                match s.kind() {
                    zenoh::sample::SampleKind::Put => a.insert(i),
                    zenoh::sample::SampleKind::Delete => a.remove(&i),
                };
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber on {}: {e}", keys.alive_role(role)))?;
    Ok((sub, set))
}

/// Waits (at most `timeout`) until every id in `ids` holds an `alive/{role}/{id}` token; returns
/// the ids still missing. An observer calls this for the agents before it declares its own
/// observer token: in peer mode a peer sees another's token only over a direct link, and that
/// link also carries the observer's subscriptions, so once every agent is seen, no plan can be
/// published where the observer does not hear it (seen without it: an outside subscriber missed
/// robot 0's first plan, published before gossip had linked the two).
pub async fn wait_for_alive(
    session: &zenoh::Session,
    keys: &crate::keys::Keys,
    role: &str,
    ids: &[u32],
    timeout: std::time::Duration,
) -> anyhow::Result<Vec<u32>> {
    let (_sub, alive) = alive_set(session, keys, role).await?;
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let missing: Vec<u32> = {
            let a = alive.lock().unwrap();
            ids.iter().copied().filter(|i| !a.contains(i)).collect()
        };
        if missing.is_empty() || std::time::Instant::now() >= deadline {
            return Ok(missing);
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// Logging for every binary: `RUST_LOG` if set, else warnings, to stderr.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            // zenoh warns "Scouting delay elapsed before start conditions are met" whenever a
            // peer opens with multicast scouting off and nobody listening yet — every normal
            // start of a fleet — and twice per query that times out ("Didn't receive final
            // reply", "ResponseFinal for unknown Request"): a barrier wait or plan fetch that
            // gave up, which the agents count and report themselves (1 million such lines in
            // a minute of an overloaded real-time fleet). Likewise its ERROR "sending on a
            // closed channel" when a reply comes after its query timed out (24 lines in a
            // 4-minute real-time 64-robot run with 2622 barrier timeouts). Hidden unless
            // RUST_LOG asks.
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                "warn,zenoh::net::runtime::orchestrator=error,\
                 zenoh::net::routing::dispatcher::queries=error,zenoh::api::session=error,\
                 zenoh::api::handlers::fifo=off"
                    .into()
            }),
        )
        .with_writer(std::io::stderr)
        .init();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_become_config() {
        let a = ZenohArgs {
            mode: Some("client".into()),
            connect: vec!["tcp/127.0.0.1:7447".into()],
            no_multicast_scouting: true,
            ..Default::default()
        };
        let c = a.to_config().unwrap();
        let s = format!("{c}");
        assert!(s.contains("client"), "{s}");
    }
}
