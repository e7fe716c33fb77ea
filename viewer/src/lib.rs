//! The Rerun logger: subscribes to a fleet's keys and logs them to a Rerun recording — an `.rrd`
//! session file, a running Rerun viewer, or both. Only this crate knows Rerun.
//!
//! Entities (timelines `tick` and `sim_time`):
//! * `world/arena` (static): the arena's outline; `world/goals`: every robot's route as points in
//!   its colour (`world/routes`: a line through a multi-point route's waypoints), logged at tick 0
//!   and again whenever an operator's goal is accepted or a route cancelled.
//! * `events`: the agents' events (`r3 goal_accepted {...}`) as a text log, warnings for
//!   rejected goals and fallbacks.
//! * `world/robots`: one point per robot (position, footprint radius, label `r{id}`, colour by id);
//!   `world/robots/heading`: arrows along each heading; `world/trails/{k}`: each robot's path so
//!   far, cut into pieces of 20 ticks (see [`Trails`]).
//! * `world/plans`: every robot's planned trajectory (one line strip per robot, its colour).
//! * `world/constraints`: a segment from each robot to each neighbour whose collision constraint
//!   is active in its plan.
//! * `metrics/min_distance` with `metrics/d_safe` (the threshold line); `metrics/distance_to_goal`,
//!   `metrics/solve_us`, `metrics/barrier_wait_us`: one series per robot, named `r{id}`.
//! * `metrics/clock_stretch_ms` (real time only): how long past its beat each tick may wait for a
//!   missing command — the clock's stretch, which follows the fleet's cycle (docs/design.md, "Real
//!   time"): where it rises, the fleet's cycles outgrew the least stretch and the run slowed.
//! * `summary` (static text) at the end of the run.
//!
//! The recording carries a blueprint ([`blueprint`]): it opens with the world large and the
//! plots beside it, not as Rerun's even grid of every entity.
//!
//! Zenoh callbacks only forward payloads into a channel; one dedicated thread ([`Logger`], one
//! method per message) does all the logging, since Rerun's time cursor is per thread.

use anyhow::{anyhow, Context};
use common::keys::Keys;
use common::messages::{EventKind, EventMsg, MetricsMsg, PlanMsg, StateMsg, Summary, TickMsg};
use common::Scenario;
use rerun::RecordingStream;
use std::collections::{BTreeMap, BTreeSet};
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
    /// An agent's liveliness token came (`alive`) or went.
    Agent {
        id: u32,
        alive: bool,
    },
    /// The simulator is gone: flush and close the file.
    Stop,
    /// The user interrupted us (SIGINT/SIGTERM to the `viewer` binary): close the file at once,
    /// also while waiting for the agents' last events.
    Interrupt,
}

/// How long the recording waits after the summary for the agents' last events: a route that
/// the final tick completes is said by its agent as it sees that tick, after the simulator has
/// put the summary (seen: the last robot's `goal_reached` and `route_finished` missing from
/// every recording). It closes sooner once every agent it saw has gone.
const AFTER_SUMMARY: Duration = Duration::from_secs(2);
/// And how long after the last agent's token has gone.
const AFTER_LAST_AGENT: Duration = Duration::from_millis(500);

/// Builds the recording stream for the requested sinks.
pub fn recording(opts: &ViewerOptions) -> anyhow::Result<RecordingStream> {
    let builder = rerun::RecordingStreamBuilder::new("dmpc_fleet").with_blueprint(blueprint());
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
    let [r, g, b] = common::palette::robot_rgb(id);
    rerun::Color::from_rgb(r, g, b)
}

/// How the recording opens: the world large on the left (robots, headings, paths so far, plans,
/// active constraints, goals); on the right the minimum distance with its d_safe line in one plot
/// (as in the paper's figure), the distance to goal per robot, solve times, and the events as a
/// log. Without it the viewer lays every entity out as an even grid, the world one tile of nine.
pub fn blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::components::PanelState;
    use rerun::blueprint::{
        Blueprint, BlueprintPanel, Horizontal, SelectionPanel, Spatial2DView, TextLogView,
        TimePanel, TimeSeriesView, Vertical,
    };
    let plots = Vertical::new([
        TimeSeriesView::new("minimum distance and d_safe")
            .with_contents(["/metrics/min_distance", "/metrics/d_safe"])
            .into(),
        TimeSeriesView::new("distance to goal")
            .with_origin("/metrics/distance_to_goal")
            .into(),
        TimeSeriesView::new("solve time (µs)")
            .with_origin("/metrics/solve_us")
            .into(),
        TextLogView::new("events").with_origin("/events").into(),
    ])
    .with_row_shares([1.0, 1.0, 0.7, 1.0]);
    Blueprint::new(
        Horizontal::new([
            Spatial2DView::new("fleet").with_origin("/world").into(),
            plots.into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_auto_views(false)
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
    .with_time_panel(TimePanel::new().with_timeline("tick"))
}

/// Ticks per `world/trails/{k}` entity (see [`Trails`]).
const TRAIL_CHUNK: u64 = 20;

/// Every robot's path so far. The viewer shows each entity's latest value, so the path is cut
/// into one entity per `TRAIL_CHUNK` ticks, each logged again as its chunk grows: at any time in
/// the viewer the chunks together draw the whole path, while a tick logs only its chunk's points
/// (the whole path every tick would make the file grow with the square of the run's length).
#[derive(Default)]
struct Trails {
    chunk: u64,
    points: BTreeMap<u32, Vec<[f32; 2]>>,
}

impl Trails {
    fn log(&mut self, rec: &RecordingStream, tick: u64, states: &[StateMsg]) -> anyhow::Result<()> {
        let chunk = tick / TRAIL_CHUNK;
        if chunk != self.chunk {
            // The new chunk starts where the last one ended, so that the pieces join.
            self.chunk = chunk;
            for p in self.points.values_mut() {
                let last = p.last().copied();
                p.clear();
                p.extend(last);
            }
        }
        for s in states {
            self.points
                .entry(s.id)
                .or_default()
                .push([s.pose[0] as f32, s.pose[1] as f32]);
        }
        rec.log(
            format!("world/trails/{chunk}"),
            &rerun::LineStrips2D::new(self.points.values().cloned())
                .with_colors(self.points.keys().map(|&id| color(id)))
                .with_radii([0.008]),
        )?;
        Ok(())
    }
}

/// The plans of one tick, logged together.
#[derive(Default)]
struct PlanBatch {
    t: f64,
    plans: BTreeMap<u32, PlanMsg>,
    /// Logged once already: a plan that joins it now is late, and the batch is logged again.
    logged: bool,
}

/// A tick's plans are logged once the simulator's clock is this many ticks past it. Plans come
/// from every agent and the tick from the simulator, on links of their own, so a robot's plan
/// for tick k can arrive after the simulator's tick k + 1 (measured: 12 of 196 ticks of the
/// four-robot intersection). Logged then, at k + 1, a tick's batch was split in two rows, and
/// what a viewer shows at a time is the latest row: one plan of four.
const PLAN_DELAY_TICKS: u64 = 2;
/// How far from the simulator's clock a plan's tick may be: behind, a batch logged already that a
/// late plan joins (logged again, whole); ahead, plans that came before the tick did (measured:
/// three ticks ahead, the simulator's ticks queued behind the agents' plans). Further off it is
/// not a plan of this run's present (or a forged one): skipped, counted as malformed. It bounds
/// what a flood of forged plans can make the logger hold: batches outside this window round the
/// clock are forgotten (logged first, if they were not), and before the first tick at most
/// `2 * PLAN_KEEP_TICKS + 1` ticks' plans are held.
const PLAN_KEEP_TICKS: u64 = 16;

/// The logging thread's state: the recording, and what a message needs from earlier ones. One
/// method per message kind.
struct Logger {
    rec: RecordingStream,
    scenario: Scenario,
    ids: Vec<u32>,
    /// Latest position per robot (the constraint segments start and end there).
    positions: BTreeMap<u32, [f64; 2]>,
    /// Every robot's current route (operators' goals replace them).
    routes: BTreeMap<u32, Vec<[f64; 2]>>,
    trails: Trails,
    /// Plans by tick: those not logged yet, and the last logged ones (`PLAN_KEEP_TICKS`).
    plans: BTreeMap<u64, PlanBatch>,
    /// The simulator's clock, as far as plans go: the last tick received that follows the one
    /// before within `PLAN_KEEP_TICKS` (`None` before the first: a logger may join a running
    /// fleet). A tick further off is believed only when the next tick follows it (a restarted
    /// simulator's); one forged tick alone moves nothing.
    clock: Option<u64>,
    /// A tick far from the clock, not believed yet ([`Logger::advance_clock`]).
    jump: Option<u64>,
    /// Rows of plans logged (a tick's batch logged again counts again).
    plan_rows: u64,
    report: ViewerReport,
    /// Agents whose liveliness tokens are up.
    agents_up: BTreeSet<u32>,
}

impl Logger {
    /// Logs the static part (arena, series names and colours); no time needed, so this may run
    /// on any thread.
    fn new(rec: RecordingStream, scenario: Scenario) -> anyhow::Result<Self> {
        let routes = scenario
            .agents
            .iter()
            .map(|a| (a.id, a.route.clone()))
            .collect();
        let logger = Logger {
            rec,
            ids: scenario.ids(),
            scenario,
            positions: BTreeMap::new(),
            routes,
            trails: Trails::default(),
            plans: BTreeMap::new(),
            clock: None,
            jump: None,
            plan_rows: 0,
            report: ViewerReport::default(),
            agents_up: BTreeSet::new(),
        };
        logger.log_static()?;
        Ok(logger)
    }

    fn set_time(&self, tick: u64, t: f64) {
        self.rec.set_time_sequence("tick", tick as i64);
        self.rec.set_duration_secs("sim_time", t);
    }

    /// Handles one message; `true` when the recording is complete.
    fn handle(&mut self, msg: Msg) -> anyhow::Result<bool> {
        match msg {
            Msg::Tick(b) => self.on_tick(serde_json::from_slice(&b)?)?,
            Msg::Plan(b) => self.on_plan(serde_json::from_slice(&b)?)?,
            Msg::Metrics(b) => self.on_metrics(serde_json::from_slice(&b)?)?,
            Msg::Event(b) => self.on_event(serde_json::from_slice(&b)?)?,
            Msg::Summary(b) => {
                self.on_summary(serde_json::from_slice(&b)?)?;
                return Ok(true);
            }
            Msg::Agent { id, alive } => {
                if alive {
                    self.agents_up.insert(id);
                } else {
                    self.agents_up.remove(&id);
                }
            }
            Msg::Stop | Msg::Interrupt => return Ok(true),
        }
        Ok(false)
    }

    /// The arena, and names and colours of the series: one per robot, named `r{id}`.
    fn log_static(&self) -> anyhow::Result<()> {
        let (a, b) = (self.scenario.arena.min, self.scenario.arena.max);
        let outline = vec![
            [a[0] as f32, a[1] as f32],
            [b[0] as f32, a[1] as f32],
            [b[0] as f32, b[1] as f32],
            [a[0] as f32, b[1] as f32],
            [a[0] as f32, a[1] as f32],
        ];
        let rec = &self.rec;
        rec.log_static(
            "world/arena",
            &rerun::LineStrips2D::new([outline])
                .with_colors([rerun::Color::from_rgb(128, 128, 128)]),
        )?;
        rec.log_static(
            "metrics/min_distance",
            &rerun::SeriesLines::new().with_names(["min pairwise distance"]),
        )?;
        rec.log_static(
            "metrics/clock_stretch_ms",
            &rerun::SeriesLines::new().with_names(["clock stretch (ms)"]),
        )?;
        rec.log_static(
            "metrics/d_safe",
            &rerun::SeriesLines::new()
                .with_names(["d_safe"])
                .with_colors([rerun::Color::from_rgb(220, 30, 30)]),
        )?;
        let names: Vec<String> = self.ids.iter().map(|i| format!("r{i}")).collect();
        let colors: Vec<rerun::Color> = self.ids.iter().map(|&i| color(i)).collect();
        for series in [
            "metrics/distance_to_goal",
            "metrics/solve_us",
            "metrics/barrier_wait_us",
        ] {
            rec.log_static(
                series,
                &rerun::SeriesLines::new()
                    .with_names(names.clone())
                    .with_colors(colors.clone()),
            )?;
        }
        Ok(())
    }

    /// Every robot's route (`world/goals`, in its colour, no labels: a goal label sat on top of
    /// its robot's once it arrived), with a line through the waypoints of multi-point routes.
    fn log_goals(&self) -> anyhow::Result<()> {
        let (mut goals, mut colors) = (Vec::new(), Vec::new());
        let (mut lines, mut line_colors) = (Vec::new(), Vec::new());
        for (&id, route) in &self.routes {
            goals.extend(route.iter().map(|w| [w[0] as f32, w[1] as f32]));
            colors.extend(route.iter().map(|_| color(id)));
            if route.len() > 1 {
                lines.push(
                    route
                        .iter()
                        .map(|w| [w[0] as f32, w[1] as f32])
                        .collect::<Vec<_>>(),
                );
                line_colors.push(color(id));
            }
        }
        self.rec.log(
            "world/goals",
            &rerun::Points2D::new(goals)
                .with_colors(colors)
                .with_radii([0.04]),
        )?;
        self.rec.log(
            "world/routes",
            &rerun::LineStrips2D::new(lines)
                .with_colors(line_colors)
                .with_radii([0.004]),
        )?;
        Ok(())
    }

    fn on_tick(&mut self, tick: TickMsg) -> anyhow::Result<()> {
        tracing::debug!(tick = tick.tick, done = tick.done, "tick");
        self.advance_clock(tick.tick)?;
        self.set_time(tick.tick, tick.t);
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
        let labels: Vec<String> = tick.states.iter().map(|s| format!("r{}", s.id)).collect();
        let colors: Vec<rerun::Color> = tick.states.iter().map(|s| color(s.id)).collect();
        self.rec.log(
            "world/robots",
            &rerun::Points2D::new(pts.clone())
                .with_radii([self.scenario.robot_radius as f32])
                .with_labels(labels)
                .with_colors(colors.clone()),
        )?;
        self.rec.log(
            "world/robots/heading",
            &rerun::Arrows2D::from_vectors(dirs)
                .with_origins(pts)
                .with_colors(colors),
        )?;
        self.trails.log(&self.rec, tick.tick, &tick.states)?;
        if let Some(ms) = tick.max_stretch_ms {
            self.rec.log(
                "metrics/clock_stretch_ms",
                &rerun::Scalars::single(ms as f64),
            )?;
        }
        for s in &tick.states {
            self.positions.insert(s.id, [s.pose[0], s.pose[1]]);
        }
        let to_goal: Vec<f64> = self
            .ids
            .iter()
            .map(|i| {
                match (
                    self.positions.get(i),
                    self.routes.get(i).and_then(|r| r.last()),
                ) {
                    (Some(p), Some(g)) => (p[0] - g[0]).hypot(p[1] - g[1]),
                    _ => f64::NAN,
                }
            })
            .collect();
        self.rec
            .log("metrics/distance_to_goal", &rerun::Scalars::new(to_goal))?;
        if !tick.done {
            self.report.ticks += 1;
        }
        Ok(())
    }

    /// Moves the plans' clock to `tick` if it is believed (see `clock`), logs the batches now
    /// `PLAN_DELAY_TICKS` behind it, and forgets those outside the window round it (after a
    /// believed jump, every batch before it is logged first).
    fn advance_clock(&mut self, tick: u64) -> anyhow::Result<()> {
        let near = self
            .clock
            .is_none_or(|c| tick.abs_diff(c) <= PLAN_KEEP_TICKS);
        let confirmed = self.jump.is_some_and(|j| j.checked_add(1) == Some(tick));
        if !near && !confirmed {
            self.jump = Some(tick);
            return Ok(());
        }
        if !near {
            self.flush_plans(u64::MAX)?;
        }
        self.jump = None;
        self.clock = Some(tick);
        if let Some(through) = tick.checked_sub(PLAN_DELAY_TICKS) {
            self.flush_plans(through)?;
        }
        let beyond = tick.saturating_add(PLAN_KEEP_TICKS).saturating_add(1);
        self.plans.split_off(&beyond);
        Ok(())
    }

    fn on_plan(&mut self, p: PlanMsg) -> anyhow::Result<()> {
        if !self.ids.contains(&p.id) {
            anyhow::bail!("plan from unknown robot {}", p.id);
        }
        match self.clock {
            Some(c) if p.tick.abs_diff(c) > PLAN_KEEP_TICKS => anyhow::bail!(
                "robot {}'s plan for tick {}: the clock is at {c}",
                p.id,
                p.tick
            ),
            None if !self.plans.contains_key(&p.tick)
                && self.plans.len() as u64 > 2 * PLAN_KEEP_TICKS =>
            {
                anyhow::bail!(
                    "robot {}'s plan for tick {}: no tick yet, and plans of {} ticks held",
                    p.id,
                    p.tick,
                    self.plans.len()
                )
            }
            _ => {}
        }
        let tick = p.tick;
        let batch = self.plans.entry(tick).or_default();
        batch.t = tick as f64 * p.dt;
        batch.plans.insert(p.id, p);
        let late = batch.logged;
        self.report.plans += 1;
        if late {
            // Late: its tick is logged already. Logged again, whole, it is the latest row there.
            self.log_plans(tick)?;
        }
        Ok(())
    }

    /// Logs the batches of every tick up to `through` not logged yet, and forgets those too old
    /// to be joined by a late plan.
    fn flush_plans(&mut self, through: u64) -> anyhow::Result<()> {
        let due: Vec<u64> = self
            .plans
            .range(..=through)
            .filter(|(_, b)| !b.logged)
            .map(|(k, _)| *k)
            .collect();
        for tick in due {
            self.log_plans(tick)?;
            if let Some(b) = self.plans.get_mut(&tick) {
                b.logged = true;
            }
        }
        let keep_from = through.saturating_sub(PLAN_KEEP_TICKS);
        self.plans = self.plans.split_off(&keep_from);
        Ok(())
    }

    /// Logs the plans of one tick: a handful of log calls per tick instead of a few per robot,
    /// which is what keeps 64 robots cheap. The constraint segments join the robots where their
    /// plans start (where each stood at that tick; a neighbour without a plan there, where it
    /// was last seen).
    fn log_plans(&mut self, tick: u64) -> anyhow::Result<()> {
        let Some(batch) = self.plans.get(&tick) else {
            return Ok(());
        };
        if batch.plans.is_empty() {
            return Ok(());
        }
        self.set_time(tick, batch.t);
        let at = |id: &u32| {
            batch
                .plans
                .get(id)
                .and_then(|p| p.poses.first())
                .map(|q| [q[0], q[1]])
                .or_else(|| self.positions.get(id).copied())
        };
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
                if let (Some(a), Some(b)) = (at(&p.id), at(j)) {
                    segments.push(vec![[a[0] as f32, a[1] as f32], [b[0] as f32, b[1] as f32]]);
                    seg_colors.push(color(p.id));
                }
            }
        }
        self.rec.log(
            "world/plans",
            &rerun::LineStrips2D::new(strips).with_colors(colors),
        )?;
        self.rec.log(
            "world/constraints",
            &rerun::LineStrips2D::new(segments).with_colors(seg_colors),
        )?;
        let per_robot = |f: &dyn Fn(&PlanMsg) -> f64| {
            self.ids
                .iter()
                .map(|i| batch.plans.get(i).map_or(f64::NAN, f))
                .collect::<Vec<f64>>()
        };
        self.rec.log(
            "metrics/solve_us",
            &rerun::Scalars::new(per_robot(&|p| p.solve_us as f64)),
        )?;
        self.rec.log(
            "metrics/barrier_wait_us",
            &rerun::Scalars::new(per_robot(&|p| p.barrier_wait_us as f64)),
        )?;
        self.plan_rows += 1;
        Ok(())
    }

    fn on_metrics(&mut self, m: MetricsMsg) -> anyhow::Result<()> {
        self.set_time(m.tick, m.t);
        self.rec.log(
            "metrics/min_distance",
            &rerun::Scalars::single(m.min_distance),
        )?;
        self.rec
            .log("metrics/d_safe", &rerun::Scalars::single(m.d_safe))?;
        Ok(())
    }

    fn on_event(&mut self, ev: EventMsg) -> anyhow::Result<()> {
        if !self.ids.contains(&ev.id) {
            anyhow::bail!("event from unknown robot {}", ev.id);
        }
        self.set_time(ev.tick, ev.tick as f64 * self.scenario.dt);
        // Several events can share a tick; a timeline of their own keeps each one a row of its
        // own when the recording is read back as a table.
        self.report.events += 1;
        self.rec
            .set_time_sequence("event", self.report.events as i64);
        let level = match ev.kind {
            EventKind::GoalRejected | EventKind::Fallback => rerun::TextLogLevel::WARN,
            _ => rerun::TextLogLevel::INFO,
        };
        self.rec.log(
            "events",
            &rerun::TextLog::new(format!("r{} {} {}", ev.id, ev.kind, ev.detail)).with_level(level),
        )?;
        self.rec.disable_timeline("event");
        let new_route = match ev.kind {
            EventKind::GoalAccepted => {
                Some(serde_json::from_value(ev.detail["waypoints"].clone())?)
            }
            EventKind::Cancelled => Some(vec![]),
            _ => None,
        };
        if let Some(r) = new_route {
            self.routes.insert(ev.id, r);
            self.log_goals()?;
        }
        Ok(())
    }

    fn on_summary(&mut self, s: Summary) -> anyhow::Result<()> {
        tracing::debug!(ticks = s.ticks, "summary");
        self.rec
            .log_static("summary", &rerun::TextDocument::new(s.table()))?;
        self.report.summary = Some(s);
        Ok(())
    }

    /// Logs the last plans, flushes, and closes the file (its footer is written on drop).
    fn finish(mut self) -> ViewerReport {
        if let Err(e) = self.flush_plans(u64::MAX) {
            tracing::warn!("viewer: last plans: {e:#}");
        }
        if let Err(e) = self.rec.flush_blocking() {
            tracing::warn!("viewer: flush: {e}");
        }
        self.report
    }
}

/// The logging thread: owns the recording stream and its time cursor (which is per thread).
/// Messages waiting for the logging thread, at most (about 4 s of a 64-robot fleet at 10 Hz).
pub const VIEWER_QUEUE: usize = 4096;

fn log_loop(mut logger: Logger, rx: mpsc::Receiver<Msg>) -> ViewerReport {
    logger.set_time(0, 0.0);
    if let Err(e) = logger.log_goals() {
        tracing::warn!("viewer: goals: {e:#}");
    }
    let handle = |logger: &mut Logger, msg| match logger.handle(msg) {
        Ok(done) => done,
        Err(e) => {
            logger.report.malformed += 1;
            tracing::warn!("viewer: skipped a message: {e:#}");
            false
        }
    };
    while let Ok(msg) = rx.recv() {
        if handle(&mut logger, msg) {
            break;
        }
    }
    // The agents' last events come after the summary: take them until every agent is gone, and
    // a little longer (not after an interrupt of ours, which should close the file at once).
    let mut until = std::time::Instant::now() + AFTER_SUMMARY;
    let mut gone = false;
    while logger.report.summary.is_some() {
        if !gone && logger.agents_up.is_empty() {
            // A token's end is a declaration, which zenoh may deliver before the data put just
            // ahead of it (measured: under load the last robot's events came after its token had
            // gone).
            gone = true;
            until = until.min(std::time::Instant::now() + AFTER_LAST_AGENT);
        }
        let Some(left) = until.checked_duration_since(std::time::Instant::now()) else {
            break;
        };
        match rx.recv_timeout(left) {
            // The last tick's plans too: a plan can come after the summary.
            Ok(msg @ (Msg::Event(_) | Msg::Agent { .. } | Msg::Plan(_))) => {
                handle(&mut logger, msg);
            }
            Ok(Msg::Interrupt) => break,
            // The simulator's token goes 0.25 s after its summary: no reason to stop.
            Ok(_) => {}
            Err(_) => break,
        }
    }
    logger.finish()
}

/// Logs one run: from the scenario (served by the simulator) to the summary.
///
/// Long, on purpose: one subscription per message kind, each forwarding into the logging
/// thread, in the order that makes the observer token last (everything is in place when the
/// simulator starts for it); the logging itself is [`Logger`].
pub async fn run_viewer(session: Session, opts: ViewerOptions) -> anyhow::Result<ViewerReport> {
    let keys = Keys::new(&opts.fleet);
    let scenario =
        common::zenoh_args::fetch_scenario(&session, &keys, opts.startup_timeout).await?;
    let ids = scenario.ids();
    let logger = Logger::new(recording(&opts)?, scenario)?;
    // Bounded: when the file sink falls behind, the subscribers' callbacks wait, zenoh's `Block`
    // publishers wait on them, and the fleet slows — nothing is dropped and the logger's memory
    // stays flat (docs/design.md, "Delivery").
    let (tx, rx) = mpsc::sync_channel::<Msg>(VIEWER_QUEUE);
    let logger = std::thread::Builder::new()
        .name("rerun-logger".into())
        .spawn(move || log_loop(logger, rx))?;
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
    let agents = tx.clone();
    let agent_keys = keys.clone();
    let _agents = session
        .liveliness()
        .declare_subscriber(keys.alive_role("agent"))
        .history(true)
        .callback(move |s| {
            if let Some(id) = agent_keys.alive_id_of(s.key_expr().as_str()) {
                let alive = s.kind() == zenoh::sample::SampleKind::Put;
                let _ = agents.send(Msg::Agent { id, alive });
            }
        })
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
            let _ = interrupt.send(Msg::Interrupt);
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

#[cfg(test)]
mod tests {
    use super::*;

    const SCENE: &str = "arena = { min = [-2, -2], max = [2, 2] }\n[[agents]]\nid = 0\nstart = [-1, 0, 0]\ngoal = [1, 0]\n[[agents]]\nid = 1\nstart = [1, 1, 3.14]\ngoal = [-1, 1]\n";

    fn logger() -> Logger {
        let (rec, _storage) = rerun::RecordingStreamBuilder::new("viewer-test")
            .memory()
            .unwrap();
        Logger::new(rec, Scenario::parse(SCENE, "t.toml", "t").unwrap()).unwrap()
    }

    fn plan(id: u32, tick: u64) -> PlanMsg {
        let poses = vec![[0.0, 0.0, 0.0]; 21];
        serde_json::from_value(serde_json::json!({
            "id": id, "cycle": tick, "tick": tick, "dt": 0.1, "poses": poses,
            "inputs": vec![[0.0, 0.0]; 20], "active": [1 - id.min(1)], "solve_us": 5,
            "status": "solved",
        }))
        .unwrap()
    }

    fn tick(k: u64) -> TickMsg {
        serde_json::from_value(serde_json::json!({"tick": k, "t": k as f64 * 0.1, "states": []}))
            .unwrap()
    }

    /// A tick's plans are logged together once the clock is `PLAN_DELAY_TICKS` past it; one that
    /// comes later still joins its tick (logged again, whole); plans of robots not in the run, or
    /// of ticks far from the clock (forged), are refused and never held.
    #[test]
    fn plans_are_logged_by_tick_late_ones_join_and_strangers_are_refused() {
        let mut l = logger();
        l.on_plan(plan(0, 0)).unwrap();
        l.on_tick(tick(0)).unwrap();
        l.on_tick(tick(1)).unwrap();
        assert_eq!(l.plan_rows, 0, "tick 0 waits for tick {PLAN_DELAY_TICKS}");
        l.on_tick(tick(2)).unwrap();
        assert!(l.plans[&0].logged);
        assert_eq!(l.plan_rows, 1);
        // Robot 1's plan for tick 0 comes after the tick was logged: it joins, and tick 0 is
        // logged again with both plans; and so 16 ticks late.
        l.on_plan(plan(1, 0)).unwrap();
        assert_eq!((l.plans[&0].plans.len(), l.plan_rows), (2, 2));
        l.on_plan(plan(0, 3)).unwrap();
        for k in 3..=(3 + PLAN_KEEP_TICKS) {
            l.on_tick(tick(k)).unwrap();
        }
        l.on_plan(plan(1, 3)).unwrap();
        assert_eq!((l.plans[&3].plans.len(), l.plan_rows), (2, 4));
        assert_eq!(l.report.plans, 4);
        // Strangers and plans far from the clock.
        let c = 3 + PLAN_KEEP_TICKS;
        assert_eq!(l.clock, Some(c));
        assert!(l
            .on_plan(plan(7, c))
            .unwrap_err()
            .to_string()
            .contains("unknown robot"));
        assert!(l.on_plan(plan(0, c + PLAN_KEEP_TICKS + 1)).is_err());
        assert!(l.on_plan(plan(0, u64::MAX)).is_err());
        assert!(l.on_plan(plan(0, c - PLAN_KEEP_TICKS - 1)).is_err());
        assert_eq!(l.report.plans, 4);
    }

    /// One forged tick far ahead moves nothing: the plans of the real ticks around
    /// it are logged whole. Two ticks in a row far off are a new clock (a restarted simulator),
    /// and what was held before is logged first.
    #[test]
    fn one_forged_tick_moves_no_plan_and_a_new_clock_is_believed_on_the_next_tick() {
        let mut l = logger();
        for k in 0..=10 {
            l.on_plan(plan(0, k)).unwrap();
            l.on_plan(plan(1, k)).unwrap();
            l.on_tick(tick(k)).unwrap();
            for forged in [u64::MAX, 1_000_000 + k, 10 + k + PLAN_KEEP_TICKS + 1] {
                l.on_tick(tick(forged)).unwrap();
            }
        }
        assert_eq!(l.clock, Some(10));
        // Every logged tick was logged once, whole: no batch was cut short.
        assert_eq!(l.plan_rows, 9);
        assert!(l.plans.values().all(|b| b.plans.len() == 2));
        // A restart: ticks from 5000 on. The first is not believed, the second is.
        l.on_plan(plan(0, 5000)).unwrap_err();
        l.on_tick(tick(5000)).unwrap();
        assert_eq!(l.clock, Some(10));
        l.on_tick(tick(5001)).unwrap();
        assert_eq!(l.clock, Some(5001));
        assert_eq!(l.plan_rows, 11, "ticks 9 and 10 logged before the jump");
        assert!(l.plans.is_empty());
        l.on_plan(plan(0, 5001)).unwrap();
    }

    /// Before the first tick (a logger that joins a running fleet) plans are held, of at most
    /// `2 * PLAN_KEEP_TICKS + 1` ticks.
    #[test]
    fn before_the_first_tick_plans_are_held_within_a_bound() {
        let mut l = logger();
        for k in 0..=(2 * PLAN_KEEP_TICKS) {
            l.on_plan(plan(0, 7000 + k)).unwrap();
        }
        assert!(l.on_plan(plan(0, 1)).is_err());
        l.on_plan(plan(1, 7000)).unwrap();
        l.on_tick(tick(7000 + 2 * PLAN_KEEP_TICKS)).unwrap();
        assert_eq!(l.clock, Some(7000 + 2 * PLAN_KEEP_TICKS));
    }
}
