//! A scenario is also a message: an agent fetches it from whoever answers on `sim/scenario` and
//! checks it as a file is checked (`Scenario::check`). Whatever a peer sends, decoding and
//! checking never panic, and a scenario that passes can be controlled: a controller built from it
//! steps without a panic and commands finite inputs within the robot's limits.

use agent::{Controller, Observation};
use common::Scenario;
use proptest::prelude::*;

const VALID: &str = r#"
name = "hostile"
dt = 0.1
max_time = 30.0
d_safe = 0.2
arena = { min = [-2.0, -2.0], max = [2.0, 2.0] }

[[agents]]
id = 0
start = [-1.0, -1.0, 0.5]
goal = [1.0, 1.0]

[[agents]]
id = 1
start = [1.0, -1.0, 2.0]
goal = [-1.0, 1.0]
"#;

fn valid() -> Scenario {
    Scenario::parse(VALID, "hostile.toml", "hostile").unwrap()
}

/// Numbers a hostile peer would try: zero, negative, tiny, huge, non-finite, and sensible ones.
fn number() -> impl Strategy<Value = f64> {
    prop_oneof![
        Just(0.0),
        Just(-1.0),
        Just(1e-300),
        Just(1e300),
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        0.001f64..10.0,
        any::<f64>(),
    ]
}

/// A step of every robot of `s` (each with nobody around): no panic, finite commands within the
/// limits.
fn steps_sanely(s: &Scenario) {
    for a in &s.agents {
        let mut c = Controller::new(a, s.controller.clone(), s.dt, s.arena, s.robot_radius);
        let out = c.step(&Observation {
            tick: 0,
            pose: a.start,
            neighbours: &[],
        });
        let st = &s.controller;
        assert!(out.cmd.v.is_finite() && out.cmd.omega.is_finite());
        assert!(out.cmd.v >= st.v_min - 1e-12 && out.cmd.v <= st.v_max + 1e-12);
        assert!(out.cmd.omega.abs() <= st.omega_max + 1e-12);
        assert_eq!(out.plan.poses.len(), st.horizon + 1);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// Arbitrary bytes as the scenario's JSON: refused or checked, never a panic.
    #[test]
    fn arbitrary_bytes_as_a_scenario_never_panic(
        bytes in proptest::collection::vec(any::<u8>(), 0..256),
    ) {
        if let Ok(s) = serde_json::from_slice::<Scenario>(&bytes) {
            if s.check("sim/scenario").is_ok() {
                steps_sanely(&s);
            }
        }
    }

    /// A well-typed scenario with hostile values in one or two fields at a time (so that many
    /// pass the check and are then controlled): what `check` lets through is controllable.
    #[test]
    fn hostile_values_are_refused_or_controllable(
        edits in proptest::collection::vec((0usize..13, number()), 1..3),
        horizon in prop_oneof![Just(0usize), Just(1), Just(201), Just(1_000_000), 1usize..40],
    ) {
        let mut s = valid();
        for (field, v) in &edits {
            let v = *v;
            match field {
                0 => s.dt = v,
                1 => s.max_time = v,
                2 => s.robot_radius = v,
                3 => s.arena.min[0] = -v,
                4 => s.arena.max[1] = v,
                5 => s.controller.horizon = horizon,
                6 => s.controller.v_max = v,
                7 => s.controller.v_min = -v,
                8 => s.controller.omega_max = v,
                9 => s.controller.d_min = v,
                10 => s.controller.lookahead = v,
                11 => s.agents[0].start[0] = v,
                _ => s.agents[1].route[0][1] = v,
            }
        }
        // Through JSON, as it comes off the wire (non-finite numbers become null and fail to
        // decode, which is a refusal too).
        let wire = serde_json::to_vec(&s).unwrap();
        if let Ok(back) = serde_json::from_slice::<Scenario>(&wire) {
            if back.check("sim/scenario").is_ok() {
                steps_sanely(&back);
            }
        }
        // And as built, in case a peer's decoder admits what JSON cannot carry.
        if s.check("sim/scenario").is_ok() {
            steps_sanely(&s);
        }
    }
}

/// The valid base scenario itself passes and steps (so the property above is not vacuous).
#[test]
fn the_base_scenario_is_accepted_and_steps() {
    let s = valid();
    s.check("sim/scenario").unwrap();
    steps_sanely(&s);
    let mut broken = valid();
    broken.controller.horizon = 0;
    assert!(broken.check("sim/scenario").is_err());
}
