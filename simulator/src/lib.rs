//! The kinematic world: integrates every robot's unicycle exactly, clamps inputs to the limits,
//! tracks the metrics, decides success and builds the summary.
//!
//! [`World::step`] is pure (`commands -> states`); the Zenoh node that owns time (lockstep or real
//! time) drives it over the network, and the reference loop drives it in-process.

pub mod clock;
pub mod commands;
#[cfg(feature = "net")]
pub mod node;
pub mod world;

pub use world::World;

/// Poses as CSV, `tick,id,x,y,theta`, one line per robot per tick.
pub fn trace_csv(ids: &[u32], trajectory: &[Vec<[f64; 3]>]) -> String {
    let mut out = String::from("tick,id,x,y,theta\n");
    for (tick, poses) in trajectory.iter().enumerate() {
        for (id, p) in ids.iter().zip(poses) {
            out.push_str(&format!("{tick},{id},{},{},{}\n", p[0], p[1], p[2]));
        }
    }
    out
}
