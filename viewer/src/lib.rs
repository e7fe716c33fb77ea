//! The Rerun logger: subscribes to a fleet's keys and logs them to a Rerun recording — an `.rrd`
//! session file, a running Rerun viewer, or both. Only this crate knows Rerun.
//!
//! Entities (timelines `tick` and `sim_time`):
//! * `world/arena` (static): the arena's outline; `world/goals`: every robot's route, logged at
//!   tick 0 and again whenever an operator's goal is accepted or a route cancelled.
//! * `events`: the agents' events (`r3 goal_accepted {...}`) as a text log, warnings for
//!   rejected goals and fallbacks.
//! * `world/robots`: one point per robot (position, footprint radius, label `r{id}`, colour by id);
//!   `world/robots/heading`: arrows along each heading.
//! * `world/plans`: every robot's planned trajectory (one line strip per robot, its colour).
//! * `world/constraints`: a segment from each robot to each neighbour whose collision constraint
//!   is active in its plan.
//! * `metrics/min_distance` with `metrics/d_safe` (the threshold line); `metrics/distance_to_goal`,
//!   `metrics/solve_us`, `metrics/barrier_wait_us`: one series per robot (in id order).
//!
//! A tick's plans are logged together, when the next tick arrives: a handful of log calls per
//! tick instead of a few per robot, which is what keeps 64 robots cheap.
//! * `summary` (static text) at the end of the run.
//!
//! Zenoh callbacks only forward payloads into a channel; one dedicated thread does all the
//! logging, since Rerun's time cursor is per thread.

use anyhow::{anyhow, Context};
use common::keys::Keys;
use common::messages::{EventKind, EventMsg, MetricsMsg, PlanMsg, Summary, TickMsg};
use common::Scenario;
use rerun::RecordingStream;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Duration;
use zenoh::Session;

/// Where the recording goes.
#[derive(Debug, Clone, Default)]
pub struct ViewerOptions {
    pub fleet: String,
    /// Write an `.rrd` file here.
    pub save: Option<PathBuf>,
    /// Stream to a running Rerun viewer at this gRPC URL (`rerun+http://127.0.0.1:9876/proxy`).
    pub connect: Option<String>,
    pub startup_timeout: Duration,
    /// Close the recording on SIGINT/SIGTERM (the `viewer` binary). Off when embedded in
    /// `fleet run`, whose simulator turns a signal into a final tick and summary that the
    /// recording should still get.
    pub stop_on_signal: bool,
}

/// What the logger saw.
#[derive(Debug, Clone, Default)]
pub struct ViewerReport {
    pub ticks: u64,
    pub plans: u64,
    pub events: u64,
    pub malformed: u64,
    pub summary: Option<Summary>,
}

enum Msg {
    Tick(Vec<u8>),
    Plan(Vec<u8>),
    Metrics(Vec<u8>),
    Event(Vec<u8>),
    Summary(Vec<u8>),
    /// The simulator is gone, or the user interrupted us: flush and close the file.
    Stop,
}

/// Builds the recording stream for the requested sinks.
pub fn recording(opts: &ViewerOptions) -> anyhow::Result<RecordingStream> {
    let builder = rerun::RecordingStreamBuilder::new("dmpc_fleet");
    let rec = match (&opts.save, &opts.connect) {
        (Some(path), None) => builder
            .save(path)
            .with_context(|| format!("opening {}", path.display()))?,
        (None, Some(url)) => builder.connect_grpc_opts(url.clone())?,
        (Some(path), Some(url)) => {
            let file = rerun::sink::FileSink::new(path)
                .with_context(|| format!("opening {}", path.display()))?;
            let grpc = rerun::sink::GrpcSink::new(
                url.parse().map_err(|e| anyhow!("--connect {url}: {e}"))?,
            );
            builder.set_sinks((file, grpc))?
        }
        (None, None) => {
            anyhow::bail!("nothing to record to: give --save FILE.rrd and/or --connect")
        }
    };
    // Stable files: no wall-clock column.
    rec.set_log_time_enabled(false);
    Ok(rec)
}

fn color(id: u32) -> rerun::Color {
    const PALETTE: [[u8; 3]; 8] = [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [23, 190, 207],
    ];
    let [r, g, b] = PALETTE[id as usize % PALETTE.len()];
    rerun::Color::from_rgb(r, g, b)
}

/// The static part: arena, goals, series styles.
fn log_static(rec: &RecordingStream, s: &Scenario) -> anyhow::Result<()> {
    let (a, b) = (s.arena.min, s.arena.max);
    let outline = vec![
        [a[0] as f32, a[1] as f32],
        [b[0] as f32, a[1] as f32],
        [b[0] as f32, b[1] as f32],
        [a[0] as f32, b[1] as f32],
        [a[0] as f32, a[1] as f32],
    ];
    rec.log_static("world/arena", &rerun::LineStrips2D::new([outline]))?;
    rec.log_static(
        "metrics/min_distance",
        &rerun::SeriesLines::new().with_names(["min pairwise distance"]),
    )?;
    rec.log_static(
        "metrics/d_safe",
        &rerun::SeriesLines::new()
            .with_names(["d_safe"])
            .with_colors([rerun::Color::from_rgb(220, 30, 30)]),
    )?;
    Ok(())
}

/// Every robot's route as points (`world/goals`), at the current time.
fn log_goals(rec: &RecordingStream, routes: &BTreeMap<u32, Vec<[f64; 2]>>) -> anyhow::Result<()> {
    let mut goals = Vec::new();
    let mut labels = Vec::new();
    let mut colors = Vec::new();
    for (&id, route) in routes {
        for (k, w) in route.iter().enumerate() {
            goals.push([w[0] as f32, w[1] as f32]);
            labels.push(if route.len() > 1 {
                format!("goal r{id} #{k}")
            } else {
                format!("goal r{id}")
            });
            colors.push(color(id));
        }
    }
    rec.log(
        "world/goals",
        &rerun::Points2D::new(goals)
            .with_labels(labels)
            .with_colors(colors)
            .with_radii([0.04]),
    )?;
    Ok(())
}

/// The plans of one tick, logged together.
#[derive(Default)]
struct PlanBatch {
    tick: u64,
    t: f64,
    plans: BTreeMap<u32, PlanMsg>,
}

/// The logging thread: owns the recording stream and the time cursor.
fn log_loop(rec: RecordingStream, scenario: Scenario, rx: mpsc::Receiver<Msg>) -> ViewerReport {
    let mut report = ViewerReport::default();
    let mut positions: BTreeMap<u32, [f64; 2]> = BTreeMap::new();
    let ids = scenario.ids();
    let mut routes: BTreeMap<u32, Vec<[f64; 2]>> = scenario
        .agents
        .iter()
        .map(|a| (a.id, a.route.clone()))
        .collect();
    let set_time = |tick: u64, t: f64| {
        rec.set_time_sequence("tick", tick as i64);
        rec.set_duration_secs("sim_time", t);
    };
    set_time(0, 0.0);
    if let Err(e) = log_goals(&rec, &routes) {
        tracing::warn!("viewer: goals: {e:#}");
    }
    let mut batch = PlanBatch::default();
    let flush =
        |batch: &mut PlanBatch, positions: &BTreeMap<u32, [f64; 2]>| -> anyhow::Result<()> {
            if batch.plans.is_empty() {
                return Ok(());
            }
            set_time(batch.tick, batch.t);
            let (mut strips, mut colors, mut segments, mut seg_colors) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for p in batch.plans.values() {
                strips.push(
                    p.poses
                        .iter()
                        .map(|q| [q[0] as f32, q[1] as f32])
                        .collect::<Vec<_>>(),
                );
                colors.push(color(p.id));
                for j in &p.active {
                    if let (Some(a), Some(b)) = (positions.get(&p.id), positions.get(j)) {
                        segments.push(vec![[a[0] as f32, a[1] as f32], [b[0] as f32, b[1] as f32]]);
                        seg_colors.push(color(p.id));
                    }
                }
            }
            rec.log(
                "world/plans",
                &rerun::LineStrips2D::new(strips).with_colors(colors),
            )?;
            rec.log(
                "world/constraints",
                &rerun::LineStrips2D::new(segments).with_colors(seg_colors),
            )?;
            let per_robot = |f: &dyn Fn(&PlanMsg) -> f64| {
                ids.iter()
                    .map(|i| batch.plans.get(i).map_or(f64::NAN, f))
                    .collect::<Vec<f64>>()
            };
            rec.log(
                "metrics/solve_us",
                &rerun::Scalars::new(per_robot(&|p| p.solve_us as f64)),
            )?;
            rec.log(
                "metrics/barrier_wait_us",
                &rerun::Scalars::new(per_robot(&|p| p.barrier_wait_us as f64)),
            )?;
            batch.plans.clear();
            Ok(())
        };
    while let Ok(msg) = rx.recv() {
        let result: anyhow::Result<bool> = (|| {
            match msg {
                Msg::Tick(b) => {
                    let tick: TickMsg = serde_json::from_slice(&b)?;
                    tracing::debug!(tick = tick.tick, done = tick.done, "tick");
                    if tick.tick > batch.tick {
                        flush(&mut batch, &positions)?;
                    }
                    set_time(tick.tick, tick.t);
                    let pts: Vec<[f32; 2]> = tick
                        .states
                        .iter()
                        .map(|s| [s.pose[0] as f32, s.pose[1] as f32])
                        .collect();
                    let dirs: Vec<[f32; 2]> = tick
                        .states
                        .iter()
                        .map(|s| [0.15 * s.pose[2].cos() as f32, 0.15 * s.pose[2].sin() as f32])
                        .collect();
                    let labels: Vec<String> =
                        tick.states.iter().map(|s| format!("r{}", s.id)).collect();
                    let colors: Vec<rerun::Color> =
                        tick.states.iter().map(|s| color(s.id)).collect();
                    rec.log(
                        "world/robots",
                        &rerun::Points2D::new(pts.clone())
                            .with_radii([scenario.robot_radius as f32])
                            .with_labels(labels)
                            .with_colors(colors.clone()),
                    )?;
                    rec.log(
                        "world/robots/heading",
                        &rerun::Arrows2D::from_vectors(dirs)
                            .with_origins(pts)
                            .with_colors(colors),
                    )?;
                    for s in &tick.states {
                        positions.insert(s.id, [s.pose[0], s.pose[1]]);
                    }
                    let to_goal: Vec<f64> = ids
                        .iter()
                        .map(
                            |i| match (positions.get(i), routes.get(i).and_then(|r| r.last())) {
                                (Some(p), Some(g)) => (p[0] - g[0]).hypot(p[1] - g[1]),
                                _ => f64::NAN,
                            },
                        )
                        .collect();
                    rec.log("metrics/distance_to_goal", &rerun::Scalars::new(to_goal))?;
                    if !tick.done {
                        report.ticks += 1;
                    }
                }
                Msg::Plan(b) => {
                    let p: PlanMsg = serde_json::from_slice(&b)?;
                    if p.tick != batch.tick {
                        flush(&mut batch, &positions)?;
                        batch.tick = p.tick;
                        batch.t = p.tick as f64 * p.dt;
                    }
                    batch.plans.insert(p.id, p);
                    report.plans += 1;
                }
                Msg::Metrics(b) => {
                    let m: MetricsMsg = serde_json::from_slice(&b)?;
                    set_time(m.tick, m.t);
                    rec.log(
                        "metrics/min_distance",
                        &rerun::Scalars::single(m.min_distance),
                    )?;
                    rec.log("metrics/d_safe", &rerun::Scalars::single(m.d_safe))?;
                }
                Msg::Event(b) => {
                    let ev: EventMsg = serde_json::from_slice(&b)?;
                    if !ids.contains(&ev.id) {
                        anyhow::bail!("event from unknown robot {}", ev.id);
                    }
                    set_time(ev.tick, ev.tick as f64 * scenario.dt);
                    // Several events can share a tick; a timeline of their own keeps each one a
                    // row of its own when the recording is read back as a table.
                    report.events += 1;
                    rec.set_time_sequence("event", report.events as i64);
                    let level = match ev.kind {
                        EventKind::GoalRejected | EventKind::Fallback => rerun::TextLogLevel::WARN,
                        _ => rerun::TextLogLevel::INFO,
                    };
                    rec.log(
                        "events",
                        &rerun::TextLog::new(format!("r{} {} {}", ev.id, ev.kind, ev.detail))
                            .with_level(level),
                    )?;
                    rec.disable_timeline("event");
                    let new_route = match ev.kind {
                        EventKind::GoalAccepted => {
                            Some(serde_json::from_value(ev.detail["waypoints"].clone())?)
                        }
                        EventKind::Cancelled => Some(vec![]),
                        _ => None,
                    };
                    if let Some(r) = new_route {
                        routes.insert(ev.id, r);
                        log_goals(&rec, &routes)?;
                    }
                }
                Msg::Stop => return Ok(true),
                Msg::Summary(b) => {
                    let s: Summary = serde_json::from_slice(&b)?;
                    tracing::debug!(ticks = s.ticks, "summary");
                    rec.log_static("summary", &rerun::TextDocument::new(s.table()))?;
                    report.summary = Some(s);
                    return Ok(true);
                }
            }
            Ok(false)
        })();
        match result {
            Ok(true) => break,
            Ok(false) => {}
            Err(e) => {
                report.malformed += 1;
                tracing::warn!("viewer: skipped a message: {e:#}");
            }
        }
    }
    if let Err(e) = flush(&mut batch, &positions) {
        tracing::warn!("viewer: last plans: {e:#}");
    }
    if let Err(e) = rec.flush_blocking() {
        tracing::warn!("viewer: flush: {e}");
    }
    drop(rec); // writes the file's footer
    report
}

/// Logs one run: from the scenario (served by the simulator) to the summary.
pub async fn run_viewer(session: Session, opts: ViewerOptions) -> anyhow::Result<ViewerReport> {
    let keys = Keys::new(&opts.fleet);
    let scenario =
        common::zenoh_args::fetch_scenario(&session, &keys, opts.startup_timeout).await?;
    let ids = scenario.ids();
    let rec = recording(&opts)?;
    log_static(&rec, &scenario)?;
    let (tx, rx) = mpsc::channel::<Msg>();
    let logger = std::thread::Builder::new()
        .name("rerun-logger".into())
        .spawn(move || log_loop(rec, scenario, rx))?;
    let z = |e: zenoh::Error| anyhow!("{e}");
    let forward = |make: fn(Vec<u8>) -> Msg| {
        let tx = tx.clone();
        move |s: zenoh::sample::Sample| {
            let _ = tx.send(make(s.payload().to_bytes().into_owned()));
        }
    };
    let _ticks = session
        .declare_subscriber(keys.sim_tick())
        .callback(forward(Msg::Tick))
        .await
        .map_err(z)?;
    let _plans = session
        .declare_subscriber(keys.plans())
        .callback(forward(Msg::Plan))
        .await
        .map_err(z)?;
    let _metrics = session
        .declare_subscriber(keys.sim_metrics())
        .callback(forward(Msg::Metrics))
        .await
        .map_err(z)?;
    let _events = session
        .declare_subscriber(keys.events())
        .callback(forward(Msg::Event))
        .await
        .map_err(z)?;
    let _summary = session
        .declare_subscriber(keys.sim_summary())
        .callback(forward(Msg::Summary))
        .await
        .map_err(z)?;
    let stop = tx.clone();
    let _sim_gone = session
        .liveliness()
        .declare_subscriber(keys.alive("simulator", "*"))
        .callback(move |s| {
            if s.kind() == zenoh::sample::SampleKind::Delete {
                let _ = stop.send(Msg::Stop);
            }
        })
        .await
        .map_err(z)?;
    if opts.stop_on_signal {
        let mut signals = common::shutdown::Signals::new()?;
        let interrupt = tx.clone();
        tokio::spawn(async move {
            signals.next().await;
            let _ = interrupt.send(Msg::Stop);
        });
    }
    drop(tx);
    // Linked to every agent before we say we are here (see `wait_for_alive`); an agent that
    // never starts costs at most a few seconds, then we log without it.
    let missing = common::zenoh_args::wait_for_alive(
        &session,
        &keys,
        "agent",
        &ids,
        opts.startup_timeout.min(Duration::from_secs(5)),
    )
    .await?;
    if !missing.is_empty() {
        tracing::warn!(
            ?missing,
            "viewer: these agents are not up; logging without them"
        );
    }
    // Declared last: a simulator waiting for observers starts only when we are subscribed.
    let _token = session
        .liveliness()
        .declare_token(keys.alive("observer", &format!("viewer-{}", std::process::id())))
        .await
        .map_err(z)?;
    let report = tokio::task::spawn_blocking(move || logger.join())
        .await?
        .map_err(|_| anyhow!("the logger thread panicked"))?;
    Ok(report)
}
