//! The reference loop: every agent's controller run in the paper's sequential order inside one
//! process, no network. It is the ground truth that a distributed run must reproduce exactly: an
//! agent sees, for every neighbour, the cycle-k plan of agents before it in the order and the
//! cycle-(k−1) plan of agents after it, shifted to the current tick.

use agent::{neighbours, Controller, Neighbour, Observation, StepOutput};
use common::messages::{PlanMsg, StateMsg, Summary};
use common::metrics::LogHistogram;
use common::Scenario;
use simulator::World;
use std::collections::BTreeMap;
use std::time::Instant;

/// One in-process run.
pub struct ReferenceLoop {
    pub world: World,
    pub controllers: Vec<Controller>,
    /// Every agent's plans of this cycle and the one before, by (id, cycle).
    pub plans: BTreeMap<(u32, u64), PlanMsg>,
    /// Every robot's pose at every tick, by id order (index = tick).
    pub trajectory: Vec<Vec<[f64; 3]>>,
    solve_us: LogHistogram,
    started: Instant,
}

impl ReferenceLoop {
    pub fn new(scenario: &Scenario) -> Self {
        let world = World::new(scenario);
        let controllers = scenario
            .agents
            .iter()
            .map(|a| {
                Controller::new(
                    a,
                    scenario.controller.clone(),
                    scenario.dt,
                    scenario.arena,
                    scenario.robot_radius,
                )
            })
            .collect();
        let trajectory = vec![world.states().iter().map(|s| s.pose).collect()];
        ReferenceLoop {
            world,
            controllers,
            plans: BTreeMap::new(),
            trajectory,
            solve_us: LogHistogram::default(),
            started: Instant::now(),
        }
    }

    /// What agent `index` (in id order) observes at the current tick, given the plans so far.
    pub fn observation_neighbours(&self, index: usize, states: &[StateMsg]) -> Vec<Neighbour> {
        let ctrl = &self.controllers[index];
        let s = ctrl.settings();
        let order: Vec<u32> = self.controllers.iter().map(|c| c.id()).collect();
        let positions: Vec<(u32, [f64; 2])> = states
            .iter()
            .map(|st| (st.id, [st.pose[0], st.pose[1]]))
            .collect();
        let tick = self.world.tick();
        neighbours::select(
            s.neighbours,
            ctrl.id(),
            &order,
            &positions,
            s.neighbour_radius,
        )
        .into_iter()
        .filter_map(|id| {
            let st = states.iter().find(|st| st.id == id)?;
            let cycle = neighbours::wanted_cycle(ctrl.id(), id, &order, tick);
            Some(neighbours::observe(
                id,
                cycle.and_then(|c| self.plans.get(&(id, c))),
                st,
                tick,
                s.horizon,
                self.world.scenario().dt,
            ))
        })
        .collect()
    }

    /// One tick: every agent solves in id order, then the world integrates.
    pub fn step(&mut self) -> Vec<StepOutput> {
        let states = self.world.states();
        let tick = self.world.tick();
        let mut outputs = Vec::with_capacity(self.controllers.len());
        for i in 0..self.controllers.len() {
            let nbrs = self.observation_neighbours(i, &states);
            let pose = states[i].pose;
            let out = self.controllers[i].step(&Observation {
                tick,
                pose,
                neighbours: &nbrs,
            });
            self.solve_us.record(out.plan.solve_us);
            self.plans
                .insert((out.plan.id, out.plan.cycle), out.plan.clone());
            outputs.push(out);
        }
        // Cycle k − 1's plans are not needed after this tick.
        self.plans.retain(|&(_, c), _| c >= tick);
        let cmds: Vec<(u32, [f64; 2])> = outputs
            .iter()
            .map(|o| (o.cmd.id, [o.cmd.v, o.cmd.omega]))
            .collect();
        self.world.step(&cmds);
        self.trajectory
            .push(self.world.states().iter().map(|s| s.pose).collect());
        outputs
    }

    /// Runs to the end (everyone arrived, or max time).
    pub fn run(&mut self) -> Summary {
        while !self.world.done() {
            self.step();
        }
        self.summary()
    }

    pub fn summary(&self) -> Summary {
        let fallbacks = self.controllers.iter().map(|c| c.fallbacks()).sum();
        let detours = self.controllers.iter().map(|c| c.detours()).sum();
        self.world.summary(
            self.started.elapsed().as_secs_f64(),
            &self.solve_us,
            0,
            fallbacks,
            detours,
        )
    }
}
