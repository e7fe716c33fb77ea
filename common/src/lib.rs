//! The contract every part of the fleet agrees on: messages, key expressions, scenarios and the
//! controller's settings, the unicycle model, metrics, and Zenoh session setup from CLI flags.
//!
//! Nothing here does I/O except `zenoh_args` (which only builds a `zenoh::Config`),
//! [`scenario::Scenario::load`] (which reads one file) and `shutdown` (signals). Those two, and
//! the clap derives, are the feature `net` (on by default): without it this crate, and the
//! `agent` and `simulator` libraries built on it, have no network stack.

pub mod config;
pub mod goal;
pub mod keys;
pub mod messages;
pub mod metrics;
pub mod model;
pub mod palette;
pub mod scenario;
#[cfg(feature = "net")]
pub mod shutdown;
#[cfg(feature = "net")]
pub mod tasks;
#[cfg(feature = "net")]
pub mod zenoh_args;

pub use config::{
    barrier_timing, CollisionMode, MpcSettings, NeighbourMode, QpSolver, RunEnd, Schedule,
    CHAIN_ALLOWANCE,
};
pub use messages::{CmdMsg, ControlStatus, MetricsMsg, PlanMsg, Pose, StateMsg, Summary, TickMsg};
pub use scenario::Scenario;
