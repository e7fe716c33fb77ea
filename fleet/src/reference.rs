//! The reference loop: every agent's controller run in the cycle's solve order (the paper's
//! sequence, or coloured rounds: [`agent::neighbours::SolveOrder`]) inside one process, no
//! network. It is the ground truth that a distributed run must reproduce exactly: an agent sees,
//! for every neighbour, the cycle-k plan of agents that solve before it and the cycle-(k−1) plan
//! of the others, shifted to the current tick. The agents of one round solve on two threads.

use agent::neighbours::SolveOrder;
use agent::{neighbours, Controller, Neighbour, Observation, Steering, StepOutput};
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
    /// What every robot steered for at every tick, and why, by id order (index = tick).
    pub steering: Vec<Vec<(Steering, Option<[f64; 2]>)>>,
    /// Robots the world holds (zero input) whatever their agents command, as the simulator's
    /// watchdog holds a robot whose commands stopped coming while its agent still plans (a lost
    /// link): for fault tests. Empty in every normal run.
    pub held: std::collections::BTreeSet<u32>,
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
            steering: Vec::new(),
            held: Default::default(),
            solve_us: LogHistogram::default(),
            started: Instant::now(),
        }
    }

    /// The solve order of the current tick (every agent is alive here).
    pub fn solve_order(&self, states: &[StateMsg]) -> SolveOrder {
        let s = &self.world.scenario().controller;
        let order: Vec<u32> = self.controllers.iter().map(|c| c.id()).collect();
        SolveOrder::new(
            s.schedule,
            s.neighbours,
            &order,
            &positions(states),
            s.neighbour_radius,
        )
    }

    /// What agent `index` (in id order) observes at the current tick, given the plans so far.
    pub fn observation_neighbours(
        &self,
        index: usize,
        states: &[StateMsg],
        solve_order: &SolveOrder,
    ) -> Vec<Neighbour> {
        let ctrl = &self.controllers[index];
        let s = ctrl.settings();
        let order: Vec<u32> = self.controllers.iter().map(|c| c.id()).collect();
        let positions = positions(states);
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
            let cycle = neighbours::wanted_cycle(ctrl.id(), id, solve_order, tick);
            Some(neighbours::observe(
                id,
                cycle.and_then(|c| self.plans.get(&(id, c))),
                st,
                tick,
                s.horizon,
                self.world.scenario().dt,
                s.idle_makes_room,
            ))
        })
        .collect()
    }

    /// One tick: the agents solve group by group in the solve order (a coloured round's agents
    /// on two threads: they need nothing from each other), then the world integrates. Returns
    /// the outputs in id order.
    pub fn step(&mut self) -> Vec<StepOutput> {
        let states = self.world.states();
        let tick = self.world.tick();
        let solve_order = self.solve_order(&states);
        let index: BTreeMap<u32, usize> = self
            .controllers
            .iter()
            .enumerate()
            .map(|(i, c)| (c.id(), i))
            .collect();
        let mut outputs: Vec<Option<StepOutput>> = vec![None; self.controllers.len()];
        for group in solve_order.groups() {
            let members: Vec<usize> = group.iter().map(|id| index[id]).collect();
            let observed: Vec<(usize, Vec<Neighbour>)> = members
                .iter()
                .map(|&i| (i, self.observation_neighbours(i, &states, &solve_order)))
                .collect();
            let solved = solve_group(&mut self.controllers, observed, &states, tick);
            for (i, out) in solved {
                self.solve_us.record(out.plan.solve_us);
                self.plans
                    .insert((out.plan.id, out.plan.cycle), out.plan.clone());
                outputs[i] = Some(out);
            }
        }
        let outputs: Vec<StepOutput> = outputs.into_iter().flatten().collect();
        // Cycle k − 1's plans are not needed after this tick.
        self.plans.retain(|&(_, c), _| c >= tick);
        let cmds: Vec<(u32, [f64; 2])> = outputs
            .iter()
            .map(|o| match self.held.contains(&o.cmd.id) {
                true => (o.cmd.id, [0.0, 0.0]),
                false => (o.cmd.id, [o.cmd.v, o.cmd.omega]),
            })
            .collect();
        self.steering
            .push(self.controllers.iter().map(|c| c.steering()).collect());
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

    /// [`Self::steering`] as CSV, one line per robot per tick:
    /// `tick,id,steering,giving_way_to,target_x,target_y` (`steering` as in
    /// [`Steering::as_str`]; the last three empty where they do not apply).
    pub fn steering_csv(&self) -> String {
        let mut out = String::from("tick,id,steering,giving_way_to,target_x,target_y\n");
        let ids: Vec<u32> = self.controllers.iter().map(|c| c.id()).collect();
        for (tick, row) in self.steering.iter().enumerate() {
            for (id, (steering, target)) in ids.iter().zip(row) {
                let to = match steering {
                    Steering::GivingWay { to } | Steering::HoldingShort { to } => to.to_string(),
                    _ => String::new(),
                };
                let (x, y) = target.map_or((String::new(), String::new()), |t| {
                    (t[0].to_string(), t[1].to_string())
                });
                out += &format!("{tick},{id},{},{to},{x},{y}\n", steering.as_str());
            }
        }
        out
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

fn positions(states: &[StateMsg]) -> Vec<(u32, [f64; 2])> {
    states
        .iter()
        .map(|st| (st.id, [st.pose[0], st.pose[1]]))
        .collect()
}

/// Steps the controllers `observed` names (by index, with what each observes): alone on this
/// thread for a group of one, split over two threads otherwise. Each controller's step depends on
/// its own state and observation only, so the split changes no bit.
fn solve_group(
    controllers: &mut [Controller],
    observed: Vec<(usize, Vec<Neighbour>)>,
    states: &[StateMsg],
    tick: u64,
) -> Vec<(usize, StepOutput)> {
    let step = |c: &mut Controller, i: usize, nbrs: &[Neighbour]| {
        c.step(&Observation {
            tick,
            pose: states[i].pose,
            neighbours: nbrs,
        })
    };
    let mut work: Vec<(usize, &mut Controller, Vec<Neighbour>)> = Vec::new();
    let mut wanted: BTreeMap<usize, Vec<Neighbour>> = observed.into_iter().collect();
    for (i, c) in controllers.iter_mut().enumerate() {
        if let Some(nbrs) = wanted.remove(&i) {
            work.push((i, c, nbrs));
        }
    }
    if work.len() < 2 {
        return work
            .into_iter()
            .map(|(i, c, nbrs)| (i, step(c, i, &nbrs)))
            .collect();
    }
    let half = work.len() / 2;
    let second = work.split_off(half);
    std::thread::scope(|scope| {
        let other = scope.spawn(|| {
            second
                .into_iter()
                .map(|(i, c, nbrs)| (i, step(c, i, &nbrs)))
                .collect::<Vec<_>>()
        });
        let mut out: Vec<(usize, StepOutput)> = work
            .into_iter()
            .map(|(i, c, nbrs)| (i, step(c, i, &nbrs)))
            .collect();
        out.extend(other.join().expect("a solver thread panicked"));
        out
    })
}
