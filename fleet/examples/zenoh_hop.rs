//! What one barrier hop can cost between two Zenoh sessions on this host, before any of our
//! code runs: the one-way time of a plan-sized (2.5 kB) message, as a put to a subscriber and as
//! the reply to a query that was held until the plan existed (the sequence barrier's way), over
//! loopback TCP and over a Unix socket, each with zenoh's default unicast transport and with its
//! `lowlatency` transport — beside two floors measured the same way in the same rounds: plain
//! loopback TCP between two tokio tasks (a reader task that wakes the waiting one, as zenoh's
//! subscriber callback does), and the wake of a parked task through a channel alone.
//!
//! `cargo run -p fleet --example zenoh_hop [-- SAMPLES [IDLE_US]]` (peer sessions in one process,
//! multicast off; the cases interleaved so the machine's noise hits them alike). The fleet's measured hop is in `cargo bench -p fleet --bench barrier`.

use common::metrics::percentile;
use common::zenoh_args::ZenohArgs;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::query::{ConsolidationMode, Query};
use zenoh::Session;

const PLAN_BYTES: usize = 2500;

/// Two sessions, `a` listening and `b` connected, over loopback TCP or a Unix socket, with or
/// without the low-latency transport.
async fn pair(unix: bool, lowlatency: bool) -> anyhow::Result<(Session, Session)> {
    let ep = if unix {
        let path = std::env::temp_dir().join(format!(
            "zenoh_hop-{}-{}.sock",
            std::process::id(),
            fleet::launcher::free_port()?
        ));
        format!("unixsock-stream/{}", path.display())
    } else {
        format!("tcp/127.0.0.1:{}", fleet::launcher::free_port()?)
    };
    let mut sessions = Vec::new();
    for (listen, connect) in [(vec![ep.clone()], vec![]), (vec![], vec![ep.clone()])] {
        let mut config = ZenohArgs::loopback(listen, connect).to_config()?;
        if lowlatency {
            // `lowlatency` requires QoS off (zenoh's DEFAULT_CONFIG.json5).
            for (key, value) in [
                ("transport/unicast/lowlatency", "true"),
                ("transport/unicast/qos/enabled", "false"),
            ] {
                config
                    .insert_json5(key, value)
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
            }
        }
        sessions.push(
            zenoh::open(config)
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?,
        );
    }
    let b = sessions.pop().unwrap();
    Ok((sessions.pop().unwrap(), b))
}

/// One-way microseconds of `samples` puts and `samples` held-query replies, interleaved.
async fn measure(
    a: &Session,
    b: &Session,
    samples: usize,
    idle: Duration,
) -> anyhow::Result<[Vec<u64>; 2]> {
    let err = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let held: Arc<Mutex<Vec<Query>>> = Arc::default();
    let h = held.clone();
    let _queryable = a
        .declare_queryable("hop/query")
        .callback(move |q| h.lock().unwrap().push(q))
        .await
        .map_err(err)?;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let _sub = b
        .declare_subscriber("hop/put")
        .callback(move |_| {
            let _ = tx.send(());
        })
        .await
        .map_err(err)?;
    let publisher = a.declare_publisher("hop/put").await.map_err(err)?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let payload = vec![b'x'; PLAN_BYTES];
    let (mut puts, mut replies) = (Vec::new(), Vec::new());
    while replies.len() < samples {
        // A put, received by a subscriber callback that wakes a task (as the agents' are).
        let t0 = Instant::now();
        publisher.put(payload.clone()).await.map_err(err)?;
        rx.recv().await;
        puts.push(t0.elapsed().as_micros() as u64);
        tokio::time::sleep(idle).await;
        // A query asked before the answer exists, held, then answered.
        let answers = b
            .get("hop/query")
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(1))
            .await
            .map_err(err)?;
        let query = loop {
            if let Some(q) = held.lock().unwrap().pop() {
                break q;
            }
            tokio::time::sleep(Duration::from_micros(200)).await;
        };
        tokio::time::sleep(idle).await;
        let t0 = Instant::now();
        query
            .reply("hop/query", payload.clone())
            .await
            .map_err(err)?;
        let answer = answers
            .recv_async()
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if answer.result().is_ok() {
            replies.push(t0.elapsed().as_micros() as u64);
        }
        drop(query);
        tokio::time::sleep(idle).await;
    }
    Ok([puts, replies])
}

/// The floors under any transport, measured like a put: `samples` one-way times of a 2.5 kB
/// write on plain loopback TCP read by another task that then wakes the waiting one, and of a
/// wake through channels alone: a parked task woken, and its answer waking the waiting one (two
/// wakes, a round trip).
async fn floors(samples: usize, idle: Duration) -> anyhow::Result<[Vec<u64>; 2]> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let mut client = tokio::net::TcpStream::connect(listener.local_addr()?).await?;
    client.set_nodelay(true)?;
    let (mut server, _) = listener.accept().await?;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let reader = tokio::spawn(async move {
        let mut buf = vec![0u8; PLAN_BYTES];
        while server.read_exact(&mut buf).await.is_ok() {
            if tx.send(()).is_err() {
                break;
            }
        }
    });
    let (ping, mut pinged) = tokio::sync::mpsc::unbounded_channel::<()>();
    let (pong_tx, mut pong) = tokio::sync::mpsc::unbounded_channel::<()>();
    let echo = tokio::spawn(async move {
        while pinged.recv().await.is_some() {
            if pong_tx.send(()).is_err() {
                break;
            }
        }
    });
    let payload = vec![b'x'; PLAN_BYTES];
    let (mut tcp, mut wake) = (Vec::new(), Vec::new());
    for _ in 0..samples {
        let t0 = Instant::now();
        client.write_all(&payload).await?;
        rx.recv().await;
        tcp.push(t0.elapsed().as_micros() as u64);
        tokio::time::sleep(idle).await;
        let t0 = Instant::now();
        ping.send(())?;
        pong.recv().await;
        wake.push(t0.elapsed().as_micros() as u64);
        tokio::time::sleep(idle).await;
    }
    reader.abort();
    echo.abort();
    Ok([tcp, wake])
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let arg = |i: usize, default: u64| -> anyhow::Result<u64> {
        Ok(std::env::args()
            .nth(i)
            .map(|s| s.parse())
            .transpose()?
            .unwrap_or(default))
    };
    let samples = arg(1, 1000)? as usize;
    // Idle before each message: in a fleet the receiver has waited for its turn (its threads
    // parked), which costs a wake-up that back-to-back ping-pong (0) does not pay.
    let idle = Duration::from_micros(arg(2, 2000)?);
    let cases = [
        ("tcp", pair(false, false).await?),
        ("tcp lowlatency", pair(false, true).await?),
        ("unixsock", pair(true, false).await?),
        ("unix lowlatency", pair(true, true).await?),
    ];
    let mut all: Vec<[Vec<u64>; 2]> = vec![Default::default(); cases.len()];
    let mut floor: [Vec<u64>; 2] = Default::default();
    // Interleaved in rounds of 100, so a noisy moment hits every transport alike.
    for _ in 0..samples.div_ceil(100) {
        for (i, (_, (a, b))) in cases.iter().enumerate() {
            let [p, r] = measure(a, b, 100, idle).await?;
            all[i][0].extend(p);
            all[i][1].extend(r);
        }
        let [t, w] = floors(100, idle).await?;
        floor[0].extend(t);
        floor[1].extend(w);
    }
    println!(
        "one-way, {PLAN_BYTES} B, two peer sessions in one process, {samples} samples each, {} us idle before each",
        idle.as_micros()
    );
    println!(
        "{:>16} {:>22} {:>9} {:>9}",
        "transport", "message", "p50", "p99"
    );
    let base = percentile(&all[0][0], 50.0) as f64;
    let mut rows: Vec<(&str, &str, &Vec<u64>)> = Vec::new();
    for (t, (name, _)) in cases.iter().enumerate() {
        rows.push((name, "put -> subscriber", &all[t][0]));
        rows.push((name, "held query's reply", &all[t][1]));
    }
    rows.push(("plain tcp", "write -> reader task", &floor[0]));
    rows.push(("no transport", "two wakes (ping-pong)", &floor[1]));
    for (name, what, v) in rows {
        let p50 = percentile(v, 50.0);
        println!(
            "{name:>16} {what:>22} {:>6} us {:>6} us  ({:.2}x the tcp put)",
            p50,
            percentile(v, 99.0),
            p50 as f64 / base
        );
    }
    Ok(())
}
