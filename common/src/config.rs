//! The controller's settings: one struct, defaults written once (on [`MpcSettings::default`]),
//! every field overridable from a scenario's `[controller]` table, checked by
//! [`MpcSettings::validate`].

use serde::{Deserialize, Serialize};
use std::fmt;

/// How a neighbour's predicted trajectory becomes a constraint on our own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "net", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum CollisionMode {
    /// The paper's Manhattan form (13)–(14) taken literally: auxiliaries `a_x >= |dx|`,
    /// `a_y >= |dy|`, `a_x + a_y + s >= d_min`. It restricts nothing (docs/controller.md); kept to
    /// reproduce the paper.
    Paper,
    /// One L1 face, chosen by the signs of the predicted offsets:
    /// `sx*dx + sy*dy >= sqrt(2)*d_min - s`.
    Manhattan,
    /// The separating half-plane from linearising `||p_i - p_j|| >= d_min` about the predictions.
    #[default]
    Hyperplane,
}

impl fmt::Display for CollisionMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            CollisionMode::Paper => "paper",
            CollisionMode::Manhattan => "manhattan",
            CollisionMode::Hyperplane => "hyperplane",
        })
    }
}

/// Which interior-point method solves the local QP (both see the same [`MpcSettings`] and the
/// same QP; see `agent::riccati`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "net", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum QpSolver {
    /// The structured method: the QP read as the LQ problem it is, one Riccati recursion per
    /// Newton step (4–5× faster here). A QP it cannot read as stages (mode `paper`), or a solve it
    /// does not finish, goes to Clarabel.
    #[default]
    Riccati,
    /// Clarabel alone (a kept solver updated in place, then a refined cold solve).
    Clarabel,
}

impl fmt::Display for QpSolver {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            QpSolver::Riccati => "riccati",
            QpSolver::Clarabel => "clarabel",
        })
    }
}

/// Which robots an agent treats as neighbours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "net", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum NeighbourMode {
    /// The paper's ring: the predecessor and the successor in the sequence order.
    Ring,
    /// Every robot within `neighbour_radius` (default): in a ring, diagonal partners of the
    /// four-robot intersection never see each other.
    #[default]
    Proximity,
}

impl fmt::Display for NeighbourMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            NeighbourMode::Ring => "ring",
            NeighbourMode::Proximity => "proximity",
        })
    }
}

/// Lockstep: how much longer than its base timeout an agent may wait for each step of the cycle's
/// chain before it (each agent before it in the ring, or each round before its round), and the
/// simulator for each agent's command. In a chain the last agent's legitimate wait is the sum of
/// everyone's cycle before it: 64 agent processes on 2 cores took 1.2 s to pass tick 0 along the
/// ring in one run; in another, with a flat 2 s timeout, agents 20–62 of the ring timed out at
/// tick 0 (133 barrier timeouts and 438 missing plans in all: a run that left the reference). A hung agent still costs its
/// successor one base timeout plus this per step; real time does not scale (the clock's stretch
/// bounds every wait there).
pub const CHAIN_ALLOWANCE: std::time::Duration = std::time::Duration::from_millis(100);

/// Lockstep: the longest an agent waits for its predecessor's plan before [`CHAIN_ALLOWANCE`]s are
/// added. The simulator's clock waits for the agents there, so this only bounds what a hung
/// predecessor costs.
pub const LOCKSTEP_BARRIER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// The longest clock stretch a simulator may be given, and an agent believes a tick announcing
/// (an hour: beyond it a tick of the clock is not real time in any sense).
pub const MAX_STRETCH_LIMIT: std::time::Duration = std::time::Duration::from_secs(3600);

/// An agent's barrier waits for the clock it serves: `(timeout, allowance per step of the chain
/// before it)`. Lockstep (`max_stretch` `None`): [`LOCKSTEP_BARRIER_TIMEOUT`] and
/// [`CHAIN_ALLOWANCE`]. Real time: three quarters of the clock's stretch and no allowance, so that
/// a ring that is late but working still completes in order (every plan checked against the ones
/// before it) and its last agent can solve before the clock gives up on it — but never more than
/// the lockstep timeout: a tick is anybody's message on an open mesh, and a forged stretch must
/// not make an agent wait longer than a hung predecessor costs it in lockstep.
///
/// The agents read the stretch from every tick (`TickMsg::max_stretch_ms`), not from a flag of
/// their own: with the lockstep waits under a real-time clock (an agent started by hand, as across
/// machines), 32 robots through zenohd never recovered from one agent frozen for 3 s — each agent
/// waited up to 2 s plus 0.1 s per agent before it while the clock held every robot, and 0 of 32
/// arrived in 120 s; with these, 32 of 32 in 33.8 s (docs/design.md, "Real time").
pub fn barrier_timing(
    max_stretch: Option<std::time::Duration>,
) -> (std::time::Duration, std::time::Duration) {
    match max_stretch {
        None => (LOCKSTEP_BARRIER_TIMEOUT, CHAIN_ALLOWANCE),
        Some(stretch) => (
            (stretch.saturating_mul(3) / 4).min(LOCKSTEP_BARRIER_TIMEOUT),
            std::time::Duration::ZERO,
        ),
    }
}

/// In which order the agents of one cycle solve (see `agent::neighbours::SolveOrder`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "net", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// The paper's: one agent after the other, in id order (the sequence barrier's ring).
    #[default]
    Sequential,
    /// Rounds: the neighbourhood graph of the tick's positions coloured greedily in id order;
    /// the robots of one colour solve at the same time (no two of them are neighbours), the
    /// colours one after the other, each seeing the plans of the colours before it.
    Coloured,
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Schedule::Sequential => "sequential",
            Schedule::Coloured => "coloured",
        })
    }
}

/// When a run ends. Every run also ends, with a summary, when it is stopped (SIGINT/SIGTERM to
/// the simulator or `fleet run`, or a get on `sim/stop`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "net", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum RunEnd {
    /// When every robot has reached its final goal, or at the scenario's `max_time` (the
    /// default in lockstep: a scenario is a task with an end).
    #[default]
    Arrived,
    /// At `max_time`, whatever the robots do (a dispatcher keeps them busy until then).
    MaxTime,
    /// Only when stopped (the default in real time: operators drive the fleet).
    Stopped,
}

/// The output flags shared by `fleet reference`, `fleet run` and `simulator`.
#[cfg(feature = "net")]
#[derive(Debug, Clone, Default, clap::Args)]
pub struct OutputArgs {
    /// Write the summary JSON here.
    #[arg(long)]
    pub summary: Option<std::path::PathBuf>,
    /// Write every robot's pose at every tick as CSV (`tick,id,x,y,theta`).
    #[arg(long)]
    pub trace: Option<std::path::PathBuf>,
}

#[cfg(feature = "net")]
impl OutputArgs {
    /// The files these flags name, for [`prepare_outputs`].
    pub fn files(&self) -> [Option<&std::path::Path>; 2] {
        [self.summary.as_deref(), self.trace.as_deref()]
    }
}

/// Creates the directories of the files a command will write, before it runs. In a fresh clone
/// `out/` does not exist yet, and `fleet bench --csv out/bench.csv` used to fail after minutes of
/// scenes, at its last step, with the CSV lost (only the printed table kept).
pub fn prepare_outputs<'a>(
    paths: impl IntoIterator<Item = Option<&'a std::path::Path>>,
) -> anyhow::Result<()> {
    for path in paths.into_iter().flatten() {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| {
                anyhow::anyhow!("creating {} for {}: {e}", dir.display(), path.display())
            })?;
        }
    }
    Ok(())
}

/// The clock flags shared by `fleet run` and `simulator`.
#[cfg(feature = "net")]
#[derive(Debug, Clone, clap::Args)]
pub struct ClockArgs {
    /// Step on the wall clock instead of lockstep; runs until stopped unless --until says
    /// otherwise, so that operators can drive the fleet.
    #[arg(long)]
    pub realtime: bool,
    /// When the run ends [default: arrived; with --realtime: stopped]. Ctrl-C, SIGTERM or a get
    /// on sim/stop always ends it, with a summary.
    #[arg(long, value_enum)]
    pub until: Option<RunEnd>,
    /// Real time: the most a tick may wait past its wall-clock beat for a missing command before
    /// the robot is held (zero input), milliseconds. The clock stretches rather than step a robot
    /// on a stale command; the stretch is in the summary. It follows the fleet's cycle (1.5 x the
    /// longest of the last 50 ticks) between --min-stretch-ms and this; the first tick, with no
    /// cycle measured, may wait this long. Every tick announces it, and the agents wait ¾ of it
    /// for their predecessor's plan.
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    pub max_stretch_ms: u64,
    /// Real time: the least stretch, what a fleet whose cycles fit gets (a dead agent costs it
    /// once), milliseconds; above --max-stretch-ms it is lowered to it (equal: a fixed stretch).
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(..=3_600_000))]
    pub min_stretch_ms: u64,
}

#[cfg(feature = "net")]
impl ClockArgs {
    /// Real time: the least and the most stretch (`--min-stretch-ms`, `--max-stretch-ms`; the
    /// simulator's `StretchBounds::new` lowers the least to the most where it is above it).
    pub fn stretch_bounds(&self) -> (std::time::Duration, std::time::Duration) {
        (
            std::time::Duration::from_millis(self.min_stretch_ms),
            std::time::Duration::from_millis(self.max_stretch_ms),
        )
    }

    /// `--until`, or what a run does when nobody says: lockstep runs end, real-time runs wait
    /// for operators.
    pub fn until(&self) -> RunEnd {
        self.until.unwrap_or(if self.realtime {
            RunEnd::Stopped
        } else {
            RunEnd::Arrived
        })
    }
}

impl fmt::Display for RunEnd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RunEnd::Arrived => "arrived",
            RunEnd::MaxTime => "max-time",
            RunEnd::Stopped => "stopped",
        })
    }
}

/// Every parameter of one robot's local QP. Units: metres, seconds, radians.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MpcSettings {
    /// Prediction horizon (steps).
    pub horizon: usize,
    /// Speed bounds (TurtleBot3 Burger: |v| <= 0.22 m/s). Reversing is allowed: without it a
    /// robot that stops 8 cm past its goal, facing away, parks there for good (the turn costs
    /// more than the remaining error), measured on two parallel lane swaps.
    pub v_min: f64,
    pub v_max: f64,
    /// Turn-rate bound (TurtleBot3 Burger: 2.84 rad/s).
    pub omega_max: f64,
    /// State weights `[qx, qy, qtheta]` on every predicted state.
    pub q: [f64; 3],
    /// Multiplier of `q` on the last predicted state.
    pub terminal_weight: f64,
    /// Input weights `[rv, romega]`. The turn rate is bounded by `omega_max` already; its weight
    /// decides how readily a robot turns, which matters only among others: alone, a robot was at
    /// its straight-line bound with 0.5 and with 0.05 (median 0.999× over 40 random scenes). 0.2,
    /// not 0.5 (until 2026-12-25, never tuned): with the curvature term
    /// (`agent::formulation::add_turning_curvature`) the turn rate reverses 0.12 times per
    /// robot-second of driving at 0.2 (0.08 at 0.5, 1.85 at 0.5 without it), and 0.2 was 1.7 % faster over the 575 scenes of the tuning sets, every
    /// one finished (0.05: 1.4 % faster, one packed grid unfinished); docs/benchmarks.md, "The
    /// curvature of turning".
    pub r: [f64; 2],
    /// Within this distance of the target the heading reference is the axis through it (the
    /// bearing or its opposite, the nearer), fading out between the goal tolerance and half of
    /// it; beyond it, the bearing. (The name is kept from when the weight was zero here.)
    pub heading_deweight_radius: f64,
    /// The position cost and the terminal box act on a point this far ahead of the axle
    /// (metres, `< goal_tolerance`). A unicycle at rest linearised about `v = 0` cannot move
    /// sideways, and a cost on the axle alone cannot see that turning would help; the look-ahead
    /// point moves sideways with `ω` (by `lookahead·ω`), so the linearised model stays
    /// controllable at rest and the robot turns towards a goal beside it. It parks with the
    /// look-ahead point on the goal, the axle `lookahead` away, inside the tolerance.
    pub lookahead: f64,
    /// Terminal guiding box: subgoal at `x + alpha (goal - x)`.
    pub alpha: f64,
    /// Box half-width `eps = clamp(eps_gain * distance_to_goal, eps_min, eps_max)`.
    pub eps_gain: f64,
    pub eps_min: f64,
    pub eps_max: f64,
    /// The subgoal is clamped to `reach_fraction * v_max * T * dt` from the robot.
    pub reach_fraction: f64,
    /// Penalty on the terminal box's slack: the box guides, it must never make the QP infeasible.
    pub lambda_terminal: f64,
    /// Separation between robot centres that every sent plan keeps from every neighbour's plan
    /// (the scoring threshold `d_safe` is smaller). Default 0.25 m: two TurtleBot3 footprints
    /// (0.21 m) plus 4 cm; 0.3 m cost dense scenes half again their makespan, because parked
    /// robots 0.5 m apart then wall off the gap between them (docs/design.md, "Spacing").
    pub d_min: f64,
    /// Linearisation margin: the QP's rows ask `d_min + d_margin`, so that the exact rollout of its
    /// solution (a few mm off the QP's positions) still keeps `d_min` and passes the safety filter
    /// as it is. The filter itself checks `d_min`.
    pub d_margin: f64,
    /// Trust region of the linearisation: `|theta_t - nominal theta_t| <= trust_heading` (rad).
    /// Without it the QP uses the `-v dt sin(theta) dtheta` coupling as a lever and plans
    /// physically impossible trajectories (measured: 0.7 m off the unicycle within 2 s); the
    /// nominal itself always satisfies it, so it never makes the QP infeasible.
    pub trust_heading: f64,
    /// Collision slack of mode `paper` only (the paper's eq. (14)): penalty and upper bound. The
    /// convex modes have no collision slack: their rows are feasible by construction.
    pub lambda_s: f64,
    pub s_max: f64,
    /// Penalty on the paper's Manhattan auxiliaries (mode `paper` only).
    pub lambda_a: f64,
    pub collision: CollisionMode,
    pub neighbours: NeighbourMode,
    /// Who solves before whom in a cycle: the paper's sequence, or coloured rounds.
    pub schedule: Schedule,
    /// Which interior-point method solves the local QP.
    pub solver: QpSolver,
    /// Proximity neighbourhood radius.
    pub neighbour_radius: f64,
    /// Symmetry breaking: constraint normals are turned counter-clockwise by up to this angle
    /// (degrees), so that robots pass each other on their right; the turn fades to zero as the
    /// nominal distance approaches `d_min` (see `agent::collision::yield_angle`).
    pub yield_angle_deg: f64,
    /// Keep right: an oncoming robot closer than this (m) is passed on the right, the way to the
    /// target turned onto the right tangent of its disc (see `agent::planner::pass_on_the_right`).
    /// It must start before the collision rows do, which is when two horizons meet (`d_min +
    /// 2 v_max T dt` = 1.18 m head on): from there both robots brake, and at 1.2 m the paper's
    /// four-way intersection met as a braking cluster in the centre, whose way out depended on
    /// 1e-8 differences between solvers (19.5–29.9 s). At 1.6 m (about a second of steering
    /// before the rows engage) it runs as a roundabout in 19.6–19.7 s with either solver; at 2.0 m the
    /// dense random scenes detour too often (tuning seeds 1000–1009, docs/controller.md "How jams
    /// are resolved").
    pub pass_range: f64,
    /// A roundabout where the ways of three or more robots meet within `pass_range`: the way to
    /// the target turns onto the right tangent of a disc round the meeting point, so that they
    /// circle it instead of driving into a wedge lock at its centre (see
    /// `agent::planner::round_the_meeting_point`).
    pub roundabout: bool,
    /// Goal planning that lets the robot with further to go through: a robot whose goal lies on
    /// the way of a moving robot that has further to go than it, and that passes the goal within
    /// this many seconds at `v_max`, waits short of its goal, off that way, until it has passed
    /// (0: never; see `agent::supervisor`, `hold_short_of_goal`). Without it the robot parks on
    /// the other's way, is pressed, and has to give way and come back (a median 3.5 s).
    pub hold_short_s: f64,
    /// Responsive wait: a robot without a task (none in its scenario, or cancelled) holds the
    /// place where it came to rest, its *station*, as a robot parked at its goal holds its goal:
    /// pressed by a robot on its way, it makes room off that robot's way and comes back (see
    /// `agent::supervisor`, `Supervisor::station_to_hold`). Off (`false`): an idle robot never
    /// moves, and is a wall for the others (a goal beside it is `blocked`). Until 2026-12-24 it
    /// was always off: a robot idle in a gangway stopped every robot that had to pass it.
    pub idle_makes_room: bool,
    /// How many ticks a parked (or idle) robot is pressed by a traveller whose way runs through
    /// it — the line from the traveller to the point it steers for passes within `d_min` — before
    /// it makes room; for a traveller passing beside it, half a stall window (1.5–2.2 s), as for
    /// every traveller before 2026-12-24. Such a traveller has nowhere else to go, and every tick
    /// of waiting is a tick both stand: with 5 instead of half a window, formation changes on the
    /// tuning seeds took 6.7 % less summed time (grids 15–16 %), random scenes 0.3 % (0 and 10:
    /// 3.7 and 3.9 % on formations; docs/benchmarks.md, "Making room at once"). At most half a
    /// stall window (a larger value is that); not in a single-file arena, where it is half a
    /// window for everybody.
    pub give_way_through_ticks: usize,
    /// Where the cycle's plan barely moves (under 10 cm over the horizon), also linearise the QP
    /// about turn-then-drive guesses (towards the target, ±45°, ±90° off it) and send the
    /// certified plan whose exact rollout costs least: about a plan at rest the QP cannot see
    /// that turning first and then driving gets the robot past a neighbour it is pressed against
    /// (see `agent::controller`, `Controller::try_turning_first`).
    pub turn_first: bool,
    /// The price of turning first is up to five more QPs in each cycle that tries it. A robot
    /// whose try found nothing better than its own plan skips the next 1, 2, 4, … cycles (at most
    /// this many) before it tries again; one whose try won tries again the next cycle. It keeps
    /// a knot that no turn undoes from costing its ring six QPs a cycle for as long as it lasts
    /// (the 64-robot circle's reference loop: 67 s instead of 106 s; docs/benchmarks.md, "What
    /// backing off did"). 0: try every cycle.
    pub turn_first_backoff: u32,
    /// Deadlock resolution: a robot that gained less than `stall_progress` metres towards its goal
    /// over its stall window while constrained by a robot of higher priority detours to its right
    /// for `detour_ticks` (see `agent::supervisor`). The window is `stall_window` ticks plus a
    /// few more per priority rank, so that the robots of a symmetric jam do not all move at once.
    pub stall_window: usize,
    pub stall_progress: f64,
    /// How long a detour out of a jam lasts; a parked robot giving way stays away at least half
    /// that and at most twice. 20 ticks, not 30: in dense formations most of the makespan was
    /// robots away from their goals giving way (out a median 2.8 s, back 2.1 s, in 25-robot
    /// grids); with 20, formation changes on fresh seeds were 3.1 % faster and random scenes
    /// 0.6 % (docs/benchmarks.md, "Shorter detours").
    pub detour_ticks: usize,
    /// Lateral offset of the detour waypoint.
    pub detour_offset: f64,
    /// A robot within this distance of its goal has arrived.
    pub goal_tolerance: f64,
    /// Clarabel's iteration cap per solve (a solve that hits it is a failed solve: the nominal is
    /// sent).
    pub max_iter: u32,
}

impl Default for MpcSettings {
    fn default() -> Self {
        MpcSettings {
            horizon: 20,
            v_min: -0.22,
            v_max: 0.22,
            omega_max: 2.84,
            q: [10.0, 10.0, 0.5],
            terminal_weight: 5.0,
            r: [1.0, 0.2],
            heading_deweight_radius: 0.5,
            lookahead: 0.03,
            alpha: 0.5,
            eps_gain: 0.2,
            eps_min: 0.03,
            eps_max: 0.3,
            reach_fraction: 0.9,
            lambda_terminal: 1e3,
            trust_heading: 0.2,
            d_min: 0.25,
            d_margin: 0.01,
            lambda_s: 1e4,
            s_max: 0.5,
            lambda_a: 1.0,
            collision: CollisionMode::Hyperplane,
            neighbours: NeighbourMode::Proximity,
            schedule: Schedule::Sequential,
            solver: QpSolver::Riccati,
            neighbour_radius: 2.5,
            yield_angle_deg: 45.0,
            pass_range: 1.6,
            roundabout: true,
            hold_short_s: 2.0,
            idle_makes_room: true,
            give_way_through_ticks: 5,
            turn_first: true,
            turn_first_backoff: 8,
            stall_window: 30,
            stall_progress: 0.05,
            detour_ticks: 20,
            detour_offset: 0.6,
            goal_tolerance: 0.05,
            max_iter: 100,
        }
    }
}

/// A setting that cannot work, named by field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("controller.{field}: {problem}")]
pub struct SettingsError {
    pub field: &'static str,
    pub problem: String,
}

impl MpcSettings {
    /// How close a robot must come to a waypoint that is not its route's last to pass it: the
    /// goal tolerance, but at least 10 cm, so that the robot keeps its pace through the route
    /// (the agent's supervisor and the bench's ORCA baseline both pass waypoints by it).
    pub fn waypoint_pass_radius(&self) -> f64 {
        self.goal_tolerance.max(0.1)
    }

    /// Checks every field; the first problem found is returned.
    ///
    /// Long, on purpose: one range check per setting, each with its own message.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let err = |field: &'static str, problem: String| Err(SettingsError { field, problem });
        let finite: [(&'static str, f64); 26] = [
            ("v_min", self.v_min),
            ("v_max", self.v_max),
            ("omega_max", self.omega_max),
            ("q", self.q.iter().sum()),
            ("terminal_weight", self.terminal_weight),
            ("r", self.r.iter().sum()),
            ("heading_deweight_radius", self.heading_deweight_radius),
            ("alpha", self.alpha),
            ("eps_gain", self.eps_gain),
            ("eps_min", self.eps_min),
            ("eps_max", self.eps_max),
            ("reach_fraction", self.reach_fraction),
            ("lambda_terminal", self.lambda_terminal),
            ("d_min", self.d_min),
            ("trust_heading", self.trust_heading),
            ("d_margin", self.d_margin),
            ("lookahead", self.lookahead),
            ("lambda_s", self.lambda_s),
            ("s_max", self.s_max),
            ("lambda_a", self.lambda_a),
            ("neighbour_radius", self.neighbour_radius),
            ("yield_angle_deg", self.yield_angle_deg),
            ("pass_range", self.pass_range),
            ("hold_short_s", self.hold_short_s),
            ("stall_progress", self.stall_progress),
            ("detour_offset", self.detour_offset),
        ];
        for (field, v) in finite {
            if !v.is_finite() {
                return err(field, format!("must be a finite number, got {v}"));
            }
        }
        if !self.goal_tolerance.is_finite() || self.goal_tolerance <= 0.0 {
            return err("goal_tolerance", "must be > 0".into());
        }
        if !(1..=200).contains(&self.horizon) {
            return err(
                "horizon",
                format!("must be in 1..=200, got {}", self.horizon),
            );
        }
        if self.v_max <= 0.0 || self.v_min > self.v_max {
            return err(
                "v_max",
                format!(
                    "need v_min <= v_max and v_max > 0, got [{}, {}]",
                    self.v_min, self.v_max
                ),
            );
        }
        if self.omega_max <= 0.0 {
            return err("omega_max", "must be > 0".into());
        }
        if self.q.iter().chain(self.r.iter()).any(|w| *w < 0.0) || self.r.iter().any(|w| *w <= 0.0)
        {
            return err(
                "r",
                "weights must be >= 0 and r > 0 (R positive definite)".into(),
            );
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return err("alpha", format!("must be in [0, 1], got {}", self.alpha));
        }
        if self.eps_min <= 0.0 || self.eps_min > self.eps_max {
            return err("eps_min", "need 0 < eps_min <= eps_max".into());
        }
        if self.d_min <= 0.0 {
            return err("d_min", "must be > 0".into());
        }
        if self.d_margin < 0.0 {
            return err("d_margin", "must be >= 0".into());
        }
        if self.lookahead < 0.0 || self.lookahead >= self.goal_tolerance {
            return err(
                "lookahead",
                format!(
                    "need 0 <= lookahead < goal_tolerance ({}), got {}",
                    self.goal_tolerance, self.lookahead
                ),
            );
        }
        if self.lambda_s <= 0.0 || self.s_max < 0.0 || self.lambda_terminal <= 0.0 {
            return err("lambda_s", "penalties must be > 0 and s_max >= 0".into());
        }
        if self.trust_heading <= 0.0 {
            return err("trust_heading", "must be > 0".into());
        }
        if self.max_iter == 0 {
            return err("max_iter", "must be >= 1".into());
        }
        if self.stall_window == 0 {
            return err("stall_window", "must be >= 1".into());
        }
        if self.hold_short_s < 0.0 {
            return err(
                "hold_short_s",
                format!("must be >= 0 (0: never), got {}", self.hold_short_s),
            );
        }
        if self.pass_range < 0.0 {
            return err(
                "pass_range",
                "must be >= 0 (0: never pass on the right)".into(),
            );
        }
        Ok(())
    }

    /// These settings with `key=value` overrides (the command line's `--set`), each value read as
    /// TOML (`0.5`, `[10, 10, 0.5]`, `"ring"`; a bare word is taken as a string). The result is
    /// validated like a scenario's `[controller]` table.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<MpcSettings, SettingsError> {
        let bad = |problem: String| SettingsError {
            field: "set",
            problem,
        };
        let mut table = toml::Table::try_from(self).expect("settings serialise");
        for item in overrides {
            let (key, raw) = item
                .split_once('=')
                .ok_or_else(|| bad(format!("{item:?}: expected KEY=VALUE")))?;
            let key = key.trim().trim_start_matches("controller.");
            let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
            if !table.contains_key(key) {
                return Err(bad(format!("{key:?}: no such controller setting")));
            }
            table.insert(key.to_string(), value);
        }
        let out: MpcSettings = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| bad(e.message().to_string()))?;
        out.validate()?;
        Ok(out)
    }

    /// The farthest a robot can move within one horizon (m).
    pub fn horizon_reach(&self, dt: f64) -> f64 {
        self.v_max.max(-self.v_min) * self.horizon as f64 * dt
    }

    /// The checks that need the scenario's `dt`: in the proximity neighbourhood, robots farther
    /// apart than `neighbour_radius` are not checked against each other, which is safe only if
    /// they cannot meet within a horizon (`neighbour_radius >= d_min + 2 v T dt`).
    pub fn validate_with_dt(&self, dt: f64) -> Result<(), SettingsError> {
        self.validate()?;
        let need = self.d_min + 2.0 * self.horizon_reach(dt);
        if self.neighbours == NeighbourMode::Proximity && self.neighbour_radius < need {
            return Err(SettingsError {
                field: "neighbour_radius",
                problem: format!(
                    "must be >= d_min + 2 v_max T dt = {need:.3} m (robots farther apart are never checked against each other), got {}",
                    self.neighbour_radius
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lockstep waits without a stretch; ¾ of it and no allowance in real time; never more than
    /// the lockstep timeout, whatever a tick announces.
    #[test]
    fn barrier_waits_follow_the_clock_and_stay_bounded() {
        use std::time::Duration;
        assert_eq!(
            barrier_timing(None),
            (LOCKSTEP_BARRIER_TIMEOUT, CHAIN_ALLOWANCE)
        );
        let ms = Duration::from_millis;
        assert_eq!(barrier_timing(Some(ms(300))), (ms(225), Duration::ZERO));
        assert_eq!(barrier_timing(Some(ms(0))), (ms(0), Duration::ZERO));
        for huge in [MAX_STRETCH_LIMIT, Duration::MAX] {
            assert_eq!(
                barrier_timing(Some(huge)),
                (LOCKSTEP_BARRIER_TIMEOUT, Duration::ZERO)
            );
        }
    }

    #[test]
    fn defaults_are_valid() {
        MpcSettings::default().validate().unwrap();
    }

    #[test]
    fn overrides_are_typed_and_checked() {
        let base = MpcSettings::default();
        let s = base
            .with_overrides(&[
                "alpha=0.8".into(),
                "collision=manhattan".into(),
                "q=[1,2,0.5]".into(),
            ])
            .unwrap();
        assert_eq!(
            (s.alpha, s.collision, s.q),
            (0.8, CollisionMode::Manhattan, [1.0, 2.0, 0.5])
        );
        assert_eq!(
            base.with_overrides(&["nope=1".into()]).unwrap_err().field,
            "set"
        );
        assert_eq!(
            base.with_overrides(&["alpha".into()]).unwrap_err().field,
            "set"
        );
        assert_eq!(
            base.with_overrides(&["alpha=2".into()]).unwrap_err().field,
            "alpha"
        );
        assert_eq!(
            base.with_overrides(&["horizon=x".into()])
                .unwrap_err()
                .field,
            "set"
        );
    }

    #[test]
    fn nan_is_named() {
        let s = MpcSettings {
            d_min: f64::NAN,
            ..Default::default()
        };
        assert_eq!(s.validate().unwrap_err().field, "d_min");
    }
}
