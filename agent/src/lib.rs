//! One robot's sequential-DMPC controller.
//!
//! * [`controller`]: the pure per-cycle step (`Controller::step(&Observation) -> StepOutput`);
//! * [`supervisor`]: route, progress, jam resolution by priority (what to steer for);
//! * [`planner`]: the way to the goal around robots that stand still;
//! * [`formulation`]: the local QP part by part (cost, dynamics, bounds, terminal box);
//! * [`collision`]: the on-demand collision rows in the modes `paper`, `manhattan`, `hyperplane`;
//! * [`safety`]: the filter every plan passes, and the argument why the fleet keeps `d_min`;
//! * [`qp`]: the QP as plain data in Clarabel's conic form, solve, residual check, export;
//! * [`riccati`]: the same QP solved as an LQ problem, a Riccati recursion per Newton step;
//! * [`neighbours`]: who counts as a neighbour (ring or proximity);
//!
//! * [`node`]: the Zenoh glue (sequence barrier, plans by cycle), apart from the maths.

// The QP is written with the maths' indices (x_t, u_t, row r); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

pub mod collision;
pub mod controller;
pub mod formulation;
pub mod neighbours;
#[cfg(feature = "net")]
pub mod node;
pub mod planner;
pub mod qp;
pub mod riccati;
pub mod safety;
pub mod supervisor;

pub use controller::{Controller, Neighbour, Observation, StepOutput};
pub use formulation::LocalQp;
pub use supervisor::Steering;
