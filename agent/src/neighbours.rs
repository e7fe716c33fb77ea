//! Who an agent treats as a neighbour. The sequence order is the alive agents sorted by id.

use common::{NeighbourMode, Schedule};
use std::collections::BTreeMap;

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

/// Who solves before whom in one cycle: each alive agent's `(round, id)`, solved in that order.
///
/// * [`Schedule::Sequential`] (the paper's): round 0 for everyone, so the order is the ids'.
/// * [`Schedule::Coloured`]: the neighbourhood graph of this tick's positions ([`select`]),
///   coloured greedily in id order: an agent takes the smallest round that none of its
///   lower-id neighbours took. No two neighbours share a round, so the agents of a round need
///   nothing from each other and solve at the same time; the rounds go in turn, each seeing the
///   plans of the rounds before it. Every agent computes it from the same tick (states and the
///   `alive` order), so all of them, and the reference loop, get the same rounds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SolveOrder {
    schedule: Schedule,
    /// Each alive agent's round.
    round: BTreeMap<u32, u32>,
}

impl SolveOrder {
    pub fn new(
        schedule: Schedule,
        mode: NeighbourMode,
        order: &[u32],
        positions: &[(u32, [f64; 2])],
        radius: f64,
    ) -> Self {
        let mut round = BTreeMap::new();
        let mut ids = order.to_vec();
        ids.sort_unstable();
        ids.dedup();
        for &i in &ids {
            let r = match schedule {
                Schedule::Sequential => 0,
                Schedule::Coloured => {
                    let taken: Vec<u32> = select(mode, i, &ids, positions, radius)
                        .iter()
                        .filter_map(|j| round.get(j).copied())
                        .collect();
                    (0..).find(|r| !taken.contains(r)).unwrap()
                }
            };
            round.insert(i, r);
        }
        SolveOrder { schedule, round }
    }

    /// Whether `j` solves before `me` in this cycle: a lower id (sequential) or an earlier round
    /// (coloured); an agent not alive never does.
    pub fn before(&self, j: u32, me: u32) -> bool {
        match (self.round.get(&j), self.round.get(&me), self.schedule) {
            (Some(_), Some(_), Schedule::Sequential) => j < me,
            (Some(a), Some(b), Schedule::Coloured) => a < b,
            _ => false,
        }
    }

    /// How many steps of the cycle's chain come before `me`: the agents before it (sequential) or
    /// the rounds before its round (coloured). What `me` may legitimately wait for grows with it
    /// (`common::CHAIN_ALLOWANCE`).
    pub fn steps_before(&self, me: u32) -> usize {
        match (self.schedule, self.round.get(&me)) {
            (_, None) => 0,
            (Schedule::Sequential, Some(_)) => self.round.keys().filter(|&&j| j < me).count(),
            (Schedule::Coloured, Some(&r)) => r as usize,
        }
    }

    /// The round of `id` (0 for everyone in the sequential schedule).
    pub fn round(&self, id: u32) -> Option<u32> {
        self.round.get(&id).copied()
    }

    /// How many rounds the cycle has (sequential: one agent after the other, as many as agents).
    pub fn rounds(&self) -> usize {
        match self.schedule {
            Schedule::Sequential => self.round.len(),
            Schedule::Coloured => self
                .round
                .values()
                .map(|r| *r as usize + 1)
                .max()
                .unwrap_or(0),
        }
    }

    /// The agents in solving order: groups that solve one after the other, the agents of a group
    /// at the same time (sequential: groups of one, in id order).
    pub fn groups(&self) -> Vec<Vec<u32>> {
        match self.schedule {
            Schedule::Sequential => self.round.keys().map(|&i| vec![i]).collect(),
            Schedule::Coloured => {
                let mut out = vec![Vec::new(); self.rounds()];
                for (&id, &r) in &self.round {
                    out[r as usize].push(id);
                }
                out
            }
        }
    }
}

/// The cycle of neighbour `j`'s plan that agent `me` uses at tick `k`: a neighbour that solves
/// before us in this cycle ([`SolveOrder::before`]) has solved it already (`Some(k)`); one after
/// us (or not alive) is known by its previous cycle's plan (`k − 1`, none at tick 0). The one rule
/// of sequential DMPC that the reference loop and the Zenoh node both apply, which keeps
/// distributed runs equal to the reference bit for bit.
pub fn wanted_cycle(me: u32, j: u32, order: &SolveOrder, k: u64) -> Option<u64> {
    if order.before(j, me) {
        Some(k)
    } else {
        k.checked_sub(1)
    }
}

/// What a controller is told about neighbour `id` at `tick`: its prediction ([`predict`]) and
/// whether it is on its way somewhere. The one rule both the reference loop and the Zenoh node
/// use, so that they give the controller the same observation. `idle_makes_room` is the fleet's
/// setting: an idle robot then makes room as a parked one does, so it counts as parked.
pub fn observe(
    id: u32,
    plan: Option<&common::PlanMsg>,
    state: &common::StateMsg,
    tick: u64,
    horizon: usize,
    dt: f64,
    idle_makes_room: bool,
) -> crate::Neighbour {
    crate::Neighbour {
        id,
        poses: predict(plan, state, tick, horizon, dt),
        heading_for: plan.filter(|p| p.en_route).map(heading_for),
        goal: plan.filter(|p| p.en_route).and_then(|p| p.goal),
        parked: plan.is_some_and(|p| {
            !p.en_route && (idle_makes_room || p.status != common::ControlStatus::Idle)
        }),
        giving_way: plan.is_some_and(|p| p.en_route && p.giving_way),
        making_room_for: plan.and_then(|p| p.making_room_for),
    }
}

/// Where an en-route neighbour is going: the point its plan says it steers for, or (a plan without
/// one) the end of its plan.
fn heading_for(plan: &common::PlanMsg) -> [f64; 2] {
    plan.heading_for.unwrap_or_else(|| {
        let end = plan.poses.last().copied().unwrap_or_default();
        [end[0], end[1]]
    })
}

/// The neighbours that are *late*: alive (in `order`), their wanted plan (`wanted`: neighbour,
/// cycle) not there (`has(id, cycle)` false), but their plan of the cycle before is. Such a
/// neighbour is working, one cycle behind, and will publish a plan checked against this agent's
/// previous one; if this agent solved now against the neighbour's older plan, the two new plans
/// would never have seen each other and both would be driven. So while any neighbour is late the
/// agent keeps its previous plan ([`crate::Controller::hold`]). A neighbour with neither plan
/// (dead, hung) is not late: it is predicted from what is known ([`predict`]).
///
/// Nor is a neighbour that `skipped` the wanted cycle (its barrier said so: it acts on a later
/// tick `t` and published nothing of that cycle, `node::barrier`). The hold above guards against
/// one plan only, the neighbour's plan of the wanted cycle solved against our previous plan, and
/// a neighbour past that cycle will never publish it. So this agent solves now, against the
/// neighbour's latest plan, predicted as any plan: only while its robot follows it (a robot
/// whose agent skipped a tick was held by the watchdog, and is seen standing). Why each pair
/// stays safe, our tick being `k`:
/// * `t > k`: the clock has already stepped tick `k`, so our plan of `k` is never driven (its
///   command is stale, and the simulator refuses it); at the next tick our robot is seen held,
///   standing. Solving or holding changes only where our next plan starts.
/// * `t = k` (the neighbour is after us in the order and skipped `k − 1`): its plan of `k` wants
///   ours of `k` and waits for it, up to its timeout, so it is solved against ours — each new
///   plan of the pair solved against the other's plan in force, as sequential DMPC keeps it.
/// * `t = k` and that wait runs out before ours is out: ours of `k − 1` makes us late to it, and
///   it holds its previous plan, which ours never saw. The two are driven together for one tick
///   at most: ours was solved against its robot standing where it is, and its held plan leaves
///   that point by at most `v_max · dt` (2.2 cm, inside the margin `d_min − d_safe`); at the
///   next tick each plan is solved against the other's. Without this rule the same case came
///   more often, since our plan came later still (after our whole fetch timeout).
///
/// Holding instead of solving would be safe too, but costs a cycle of progress, and before the
/// barrier said so the asker first waited out its fetch timeout (docs/design.md, "Real time").
/// Not covered, with or without this rule: a neighbour that gives up on our plan and has no plan
/// of ours of the cycle before sees us as a silent agent (predicted from our state) — real
/// time's limit, which the watchdog and the filter's reference bound (`crate::safety`).
pub fn late(
    wanted: &[(u32, Option<u64>)],
    order: &[u32],
    has: impl Fn(u32, u64) -> bool,
    skipped: impl Fn(u32) -> bool,
) -> Vec<u32> {
    wanted
        .iter()
        .filter_map(|&(j, cy)| {
            let cy = cy?;
            let lagging = order.contains(&j)
                && !has(j, cy)
                && !skipped(j)
                && cy.checked_sub(1).is_some_and(|prev| has(j, prev));
            lagging.then_some(j)
        })
        .collect()
}

/// How far (m) a neighbour may be from where its own plan puts it at this tick for the plan to
/// still be its prediction. In lockstep a robot is exactly on its plan (the simulator applies the
/// plan's first input with the same exact integrator); a robot that is not is not following it —
/// held by the simulator's watchdog after its agent died, or late in real time — and its plan says
/// nothing about where it goes.
pub const PLAN_TRUST_M: f64 = 0.05;

/// How far the input a robot last drove (`StateMsg::vel`) may be from its plan's for the plan to
/// still count: the simulator applies exactly the plan's input, so anything more is a robot held
/// (or driven by something else) in the last tick.
pub const PLAN_INPUT_TRUST: f64 = 1e-6;

/// Whether the robot in `state` drove `plan`'s input over the tick before `tick` (a plan made at
/// `tick` itself says nothing about that tick; past its end a plan is at rest).
fn drove_plan_input(plan: &common::PlanMsg, state: &common::StateMsg, tick: u64) -> bool {
    if tick <= plan.tick {
        return true;
    }
    let index = (tick - plan.tick - 1) as usize;
    let u = plan.inputs.get(index).copied().unwrap_or([0.0, 0.0]);
    (u[0] - state.vel[0]).abs() <= PLAN_INPUT_TRUST
        && (u[1] - state.vel[1]).abs() <= PLAN_INPUT_TRUST
}

/// A neighbour's predicted poses at our steps `0..=horizon` of `tick`: its plan shifted to `tick`
/// when it has one that it is following (within [`PLAN_TRUST_M`] of its measured state, and it
/// drove the plan's input over the last tick), else a constant-velocity prediction from its
/// latest state (a robot without a plan, never started, crashed or held, is still in the world and
/// still avoided; a held robot is seen standing the tick after it was held).
pub fn predict(
    plan: Option<&common::PlanMsg>,
    state: &common::StateMsg,
    tick: u64,
    horizon: usize,
    dt: f64,
) -> Vec<common::Pose> {
    let followed = plan
        .filter(|p| p.tick <= tick && !p.poses.is_empty() && (tick - p.tick) as usize <= horizon)
        .filter(|p| drove_plan_input(p, state, tick))
        .map(|p| p.shifted_poses(tick, horizon + 1))
        .filter(|poses| common::model::dist(&poses[0], &state.pose) <= PLAN_TRUST_M);
    followed.unwrap_or_else(|| {
        let inputs = vec![state.vel; horizon];
        common::model::rollout_midpoint(&state.pose, &inputs, dt)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Late (working, one cycle behind) is told apart from dead (nothing recent) and from on time.
    #[test]
    fn late_is_not_dead() {
        let cache = [(1u32, 9u64), (1, 10), (2, 9), (4, 8)];
        let has = |j: u32, cy: u64| cache.contains(&(j, cy));
        let order = [0, 1, 2, 3, 4];
        // 1 has cycle 10 (on time); 2 has 9 but not 10 (late); 3 has nothing (dead); 4 has only
        // 8 (silent for two cycles: dead); 5 is not alive; a neighbour without a wanted cycle is
        // never late.
        let wanted = [
            (1, Some(10)),
            (2, Some(10)),
            (3, Some(10)),
            (4, Some(10)),
            (5, Some(10)),
            (2, None),
        ];
        let none_skipped = |_: u32| false;
        assert_eq!(late(&wanted, &order, has, none_skipped), vec![2]);
        assert_eq!(
            late(&[(1, Some(0))], &order, |_, _| false, none_skipped),
            Vec::<u32>::new()
        );
        // 2 said it skipped cycle 10 (it acts on a later tick): it will never publish 10, so it
        // is not late.
        assert_eq!(late(&wanted, &order, has, |j| j == 2), Vec::<u32>::new());
    }

    /// A plan its robot follows is its prediction; one it has left (a held robot) is not.
    #[test]
    fn a_plan_counts_only_while_its_robot_follows_it() {
        let inputs = vec![[0.2, 0.0]; 5];
        let poses = common::model::rollout_exact(&[0.0, 0.0, 0.0], &inputs, 0.1);
        let plan = common::PlanMsg {
            id: 1,
            cycle: 10,
            tick: 10,
            dt: 0.1,
            poses: poses.clone(),
            inputs,
            active: vec![],
            solve_us: 0,
            status: common::ControlStatus::Solved,
            barrier_wait_us: 0,
            barrier_timeouts: 0,
            fallbacks: 0,
            detours: 0,
            rejected_inbound: 0,
            missing_plans: 0,
            skipped_by_neighbours: 0,
            plans_received: 0,
            en_route: true,
            heading_for: Some([0.0, 0.0]),
            goal: None,
            giving_way: false,
            making_room_for: None,
            solve_started_unix_us: 0,
            published_unix_us: 0,
        };
        let mut state = common::StateMsg {
            id: 1,
            tick: 12,
            t: 1.2,
            pose: poses[2],
            vel: [0.2, 0.0],
        };
        assert_eq!(predict(Some(&plan), &state, 12, 4, 0.1)[0], poses[2]);
        // Held over the last tick: 2 cm off its plan only, but it did not drive the plan's input,
        // so it is seen where it stands at once.
        state.pose = poses[1];
        state.vel = [0.0, 0.0];
        let held_once = predict(Some(&plan), &state, 12, 4, 0.1);
        assert!(held_once.iter().all(|p| *p == poses[1]), "{held_once:?}");
        state.vel = [0.2, 0.0];
        // Held since tick 10: still at the plan's first pose, standing.
        state.pose = poses[0];
        state.vel = [0.0, 0.0];
        let held = predict(Some(&plan), &state, 13, 4, 0.1);
        assert!(held.iter().all(|p| *p == poses[0]), "{held:?}");
    }

    fn circle(n: usize, spacing: f64) -> Vec<(u32, [f64; 2])> {
        let r = spacing * n as f64 / std::f64::consts::TAU;
        (0..n)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                (i as u32, [r * a.cos(), r * a.sin()])
            })
            .collect()
    }

    /// Sequential: the paper's rule, lower ids first; a robot that is not alive never first.
    #[test]
    fn the_sequential_order_is_the_ids() {
        let pos = circle(5, 0.55);
        let order = [0, 1, 3, 4];
        let s = SolveOrder::new(
            Schedule::Sequential,
            NeighbourMode::Proximity,
            &order,
            &pos,
            2.5,
        );
        assert!(s.before(1, 3) && !s.before(3, 1) && !s.before(2, 3) && !s.before(3, 3));
        assert_eq!(wanted_cycle(3, 1, &s, 9), Some(9));
        assert_eq!(wanted_cycle(3, 4, &s, 9), Some(8));
        assert_eq!(wanted_cycle(3, 2, &s, 9), Some(8));
        assert_eq!(wanted_cycle(3, 4, &s, 0), None);
        assert_eq!(s.rounds(), 4);
        assert_eq!(s.groups(), vec![vec![0], vec![1], vec![3], vec![4]]);
        // The chain before each agent: the alive agents before it (2 is not alive).
        let steps: Vec<usize> = [0, 1, 2, 3, 4].iter().map(|&i| s.steps_before(i)).collect();
        assert_eq!(steps, vec![0, 1, 0, 2, 3]);
    }

    /// Coloured: a 64-robot circle (0.55 m spacing, radius 2.5 m) needs far fewer rounds than
    /// robots, and neighbours never share one.
    #[test]
    fn coloured_rounds_of_a_circle() {
        let pos = circle(64, 0.55);
        let order: Vec<u32> = (0..64).collect();
        let s = SolveOrder::new(
            Schedule::Coloured,
            NeighbourMode::Proximity,
            &order,
            &pos,
            2.5,
        );
        assert!(s.rounds() <= 12, "{} rounds", s.rounds());
        // Coloured, the chain before an agent is the rounds before its round.
        for &i in &order {
            assert_eq!(s.steps_before(i), s.round(i).unwrap() as usize);
        }
        for &i in &order {
            for j in select(NeighbourMode::Proximity, i, &order, &pos, 2.5) {
                assert_ne!(s.round(i), s.round(j), "{i} and {j}");
                assert!(!s.before(i, i));
                assert!(s.before(i, j) != s.before(j, i));
            }
        }
    }

    proptest::proptest! {
        /// Whatever the positions and who is alive: no two neighbours share a round, the order is
        /// total and strict, and a robot's round is the smallest its lower-id neighbours left.
        #[test]
        fn neighbours_never_share_a_round(
            pts in proptest::collection::vec((-4.0f64..4.0, -4.0f64..4.0, proptest::bool::weighted(0.9)), 1..40),
            radius in 0.3f64..3.0,
        ) {
            let pos: Vec<(u32, [f64; 2])> =
                pts.iter().enumerate().map(|(i, p)| (i as u32, [p.0, p.1])).collect();
            let order: Vec<u32> =
                pts.iter().enumerate().filter(|(_, p)| p.2).map(|(i, _)| i as u32).collect();
            let s = SolveOrder::new(Schedule::Coloured, NeighbourMode::Proximity, &order, &pos, radius);
            for &i in &order {
                let nbrs = select(NeighbourMode::Proximity, i, &order, &pos, radius);
                for &j in &nbrs {
                    if order.contains(&j) {
                        proptest::prop_assert_ne!(s.round(i), s.round(j));
                    }
                }
                let r = s.round(i).unwrap();
                for lower in 0..r {
                    proptest::prop_assert!(nbrs.iter().any(|&j| j < i && s.round(j) == Some(lower)));
                }
            }
            let flat: Vec<u32> = s.groups().concat();
            proptest::prop_assert_eq!(flat.len(), order.len());
        }
    }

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
