//! The kinematic world: integrates every robot's unicycle exactly, clamps inputs to the limits,
//! tracks the metrics, decides success and builds the summary.
//!
//! [`World::step`] is pure (`commands -> states`); the Zenoh node that owns time (lockstep or real
//! time) drives it over the network, and the reference loop drives it in-process.

pub mod world;

pub use world::World;
