//! The launcher's library: the in-process reference loop (ground truth), the QP export, and
//! (in later modules) the whole fleet on Zenoh.

pub mod reference;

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
