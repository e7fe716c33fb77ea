//! One robot's sequential-DMPC controller.
//!
//! * [`controller`]: the pure per-cycle step (`Controller::step(&Observation) -> StepOutput`);
//! * [`qp`]: the QP as plain data in Clarabel's conic form, solve, residual check, export;
//! * [`collision`]: the on-demand collision rows in the modes `paper`, `manhattan`, `hyperplane`;
//! * [`neighbours`]: who counts as a neighbour (ring or proximity);
//!
//! * [`node`]: the Zenoh glue (sequence barrier, plans by cycle), apart from the maths.

// The QP is written with the maths' indices (x_t, u_t, row r); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

pub mod collision;
pub mod controller;
pub mod neighbours;
pub mod node;
pub mod qp;

pub use controller::{Controller, LocalQp, Neighbour, Observation, StepOutput};
