//! Who an agent treats as a neighbour. The sequence order is the alive agents sorted by id.

use common::NeighbourMode;

/// Neighbours of `id` given the sequence `order` (sorted ids) and everyone's current position.
/// Ring: predecessor and successor (wrapping). Proximity: everyone within `radius`.
pub fn select(
    mode: NeighbourMode,
    id: u32,
    order: &[u32],
    positions: &[(u32, [f64; 2])],
    radius: f64,
) -> Vec<u32> {
    match mode {
        NeighbourMode::Ring => {
            let Some(i) = order.iter().position(|&o| o == id) else {
                return vec![];
            };
            let n = order.len();
            let mut out = Vec::new();
            for j in [(i + n - 1) % n, (i + 1) % n] {
                if order[j] != id && !out.contains(&order[j]) {
                    out.push(order[j]);
                }
            }
            out
        }
        NeighbourMode::Proximity => {
            let Some(me) = positions.iter().find(|(o, _)| *o == id).map(|(_, p)| *p) else {
                return vec![];
            };
            positions
                .iter()
                .filter(|(o, p)| *o != id && (p[0] - me[0]).hypot(p[1] - me[1]) <= radius)
                .map(|(o, _)| *o)
                .collect()
        }
    }
}

/// What a controller is told about neighbour `id` at `tick`: its prediction ([`predict`]) and
/// whether it is on its way somewhere. The one rule both the reference loop and the Zenoh node
/// use, so that they give the controller the same observation.
pub fn observe(
    id: u32,
    plan: Option<&common::PlanMsg>,
    state: &common::StateMsg,
    tick: u64,
    horizon: usize,
    dt: f64,
) -> crate::Neighbour {
    crate::Neighbour {
        id,
        poses: predict(plan, state, tick, horizon, dt),
        en_route: plan.is_some_and(|p| p.en_route),
    }
}

/// A neighbour's predicted poses at our steps `0..=horizon` of `tick`: its plan shifted to `tick`
/// when it has one, else a constant-velocity prediction from its latest state (a robot without a
/// plan, never started or crashed, is still in the world and still avoided).
pub fn predict(
    plan: Option<&common::PlanMsg>,
    state: &common::StateMsg,
    tick: u64,
    horizon: usize,
    dt: f64,
) -> Vec<common::Pose> {
    match plan {
        Some(p) if p.tick <= tick && !p.poses.is_empty() && (tick - p.tick) as usize <= horizon => {
            p.shifted_poses(tick, horizon + 1)
        }
        _ => {
            let inputs = vec![state.vel; horizon];
            common::model::rollout_midpoint(&state.pose, &inputs, dt)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_and_proximity() {
        let order = [0, 1, 2, 3];
        assert_eq!(select(NeighbourMode::Ring, 0, &order, &[], 1.0), vec![3, 1]);
        assert_eq!(select(NeighbourMode::Ring, 0, &[0, 1], &[], 1.0), vec![1]);
        let pos = [(0, [0.0, 0.0]), (1, [0.5, 0.0]), (2, [3.0, 0.0])];
        assert_eq!(
            select(NeighbourMode::Proximity, 0, &order, &pos, 1.0),
            vec![1]
        );
    }
}
