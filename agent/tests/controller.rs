//! Properties of the local QP and the controller that must hold whatever the scenario.

use agent::{Controller, Neighbour, Observation};
use common::model::{jacobians_midpoint, rollout_exact, rollout_midpoint, step_midpoint, Input};
use common::scenario::{AgentSpec, Arena};
use common::{CollisionMode, ControlStatus, MpcSettings};
use proptest::prelude::*;

const ARENA: Arena = Arena {
    min: [-3.0, -3.0],
    max: [3.0, 3.0],
};

fn controller(start: [f64; 3], goal: [f64; 2], settings: MpcSettings) -> Controller {
    Controller::new(
        &AgentSpec {
            id: 0,
            start,
            route: vec![goal],
        },
        settings,
        0.1,
        ARENA,
        0.105,
    )
}

/// Correction 1: with the affine term, the LTV model about a nominal trajectory reproduces the
/// nonlinear prediction; the paper's `x+ = A x + B u` (no affine term) drifts whenever
/// theta ≠ 0. Measured over the full horizon against the exact unicycle.
#[test]
fn ltv_with_affine_term_tracks_exact_integration() {
    let dt = 0.1;
    let x0 = [0.2, -0.4, 1.2];
    let nominal_u: Vec<Input> = (0..20)
        .map(|t| [0.18, 1.5 * ((t as f64) * 0.3).sin()])
        .collect();
    // The applied inputs differ from the nominal ones (as a new QP solution does).
    let applied: Vec<Input> = nominal_u
        .iter()
        .enumerate()
        .map(|(t, u)| [u[0] + 0.03 * ((t % 3) as f64 - 1.0), u[1] + 0.15])
        .collect();
    let nominal = rollout_midpoint(&x0, &nominal_u, dt);
    let exact = rollout_exact(&x0, &applied, dt);
    let (mut ltv, mut paper) = (x0, x0);
    let (mut worst_ltv, mut worst_paper) = (0.0f64, 0.0f64);
    for t in 0..20 {
        let (a, b) = jacobians_midpoint(&nominal[t], &nominal_u[t], dt);
        let f = step_midpoint(&nominal[t], &nominal_u[t], dt);
        let mut next = [0.0; 3];
        let mut next_paper = [0.0; 3];
        for r in 0..3 {
            let c = f[r]
                - (0..3).map(|j| a[r][j] * nominal[t][j]).sum::<f64>()
                - (0..2).map(|j| b[r][j] * nominal_u[t][j]).sum::<f64>();
            next[r] = (0..3).map(|j| a[r][j] * ltv[j]).sum::<f64>()
                + (0..2).map(|j| b[r][j] * applied[t][j]).sum::<f64>()
                + c;
            // Paper eq. (5)-(6): A(theta) with the -dt v sin(theta) coupling, B(theta), no c.
            let th = paper[2];
            let v = applied[t][0];
            let ap = [
                [1.0, 0.0, -dt * v * th.sin()],
                [0.0, 1.0, dt * v * th.cos()],
                [0.0, 0.0, 1.0],
            ];
            let bp = [[dt * th.cos(), 0.0], [dt * th.sin(), 0.0], [0.0, dt]];
            next_paper[r] = (0..3).map(|j| ap[r][j] * paper[j]).sum::<f64>()
                + (0..2).map(|j| bp[r][j] * applied[t][j]).sum::<f64>();
        }
        ltv = next;
        paper = next_paper;
        worst_ltv = worst_ltv.max((ltv[0] - exact[t + 1][0]).hypot(ltv[1] - exact[t + 1][1]));
        worst_paper =
            worst_paper.max((paper[0] - exact[t + 1][0]).hypot(paper[1] - exact[t + 1][1]));
    }
    println!("LTV worst position error over the horizon: {worst_ltv:.5} m; paper model: {worst_paper:.3} m");
    assert!(worst_ltv < 0.01, "LTV error {worst_ltv}");
    assert!(
        worst_paper > 0.1,
        "the paper's model should drift, got {worst_paper}"
    );
}

/// The QP's own predicted trajectory stays within 1 cm of the exact rollout of its inputs once
/// the nominal is the shifted previous plan (from cycle 10 on; a cold start from standing still,
/// 2.5 rad away from the goal direction, is a poor nominal for a few cycles).
#[test]
fn qp_prediction_matches_exact_rollout() {
    let mut c = controller([-1.0, -1.0, 2.5], [1.5, 1.0], MpcSettings::default());
    c.keep_last_qp(true);
    let mut pose = [-1.0, -1.0, 2.5];
    let mut worst = 0.0f64;
    for tick in 0..40 {
        let out = c.step(&Observation {
            tick,
            pose,
            neighbours: &[],
        });
        assert_eq!(out.plan.status, ControlStatus::Solved);
        {
            let (local, sol) = c.last_qp().unwrap();
            let z = &sol.as_ref().unwrap().z;
            let inputs: Vec<Input> = z[local.qp.layout.u.clone()]
                .chunks(2)
                .map(|u| [u[0], u[1]])
                .collect();
            let exact = rollout_exact(&pose, &inputs, 0.1);
            for (t, e) in exact.iter().enumerate() {
                let p = &z[3 * t..3 * t + 2];
                let err = (p[0] - e[0]).hypot(p[1] - e[1]);
                worst = worst.max(err);
                if tick >= 10 {
                    assert!(
                        err < 0.01,
                        "tick {tick} step {t}: QP prediction off by {err} m"
                    );
                }
            }
        }
        pose = common::model::step_exact(&pose, &[out.cmd.v, out.cmd.omega], 0.1);
    }
    println!("worst QP prediction error over 40 cycles: {worst:.4} m");
}

/// Every accepted solution satisfies its own constraints, and the plan respects the bounds —
/// checked independently of the acceptance test, with neighbours forcing collision rows.
#[test]
fn accepted_solutions_satisfy_their_constraints() {
    for mode in [
        CollisionMode::Hyperplane,
        CollisionMode::Manhattan,
        CollisionMode::Paper,
    ] {
        let s = MpcSettings {
            collision: mode,
            ..Default::default()
        };
        let mut c = controller([-1.0, 0.0, 0.0], [1.0, 0.0], s.clone());
        c.keep_last_qp(true);
        let mut pose = [-1.0, 0.0, 0.0];
        let mut solved = 0;
        for tick in 0..60 {
            // A neighbour parked on the straight path, and one crossing it.
            let parked = Neighbour {
                id: 7,
                poses: vec![[0.0, 0.02, 0.0]; 21],
                ..Default::default()
            };
            let crossing = Neighbour {
                id: 8,
                poses: rollout_midpoint(
                    &[0.4, -1.0 + 0.022 * tick as f64, 1.57],
                    &[[0.22, 0.0]; 20],
                    0.1,
                ),
                ..Default::default()
            };
            let nbrs = [parked, crossing];
            let out = c.step(&Observation {
                tick,
                pose,
                neighbours: &nbrs,
            });
            if out.plan.status == ControlStatus::Solved {
                solved += 1;
                let (local, sol) = c.last_qp().unwrap();
                let z = &sol.as_ref().unwrap().z;
                assert!(
                    local.qp.max_violation(z) < 1e-6,
                    "{mode} tick {tick}: violation {}",
                    local.qp.max_violation(z)
                );
                let sl = &z[local.qp.layout.s_collision.clone()];
                if mode == CollisionMode::Paper {
                    assert!(sl.iter().all(|v| *v >= -1e-7 && *v <= s.s_max + 1e-7));
                } else {
                    // The convex modes' rows are feasible by construction: no collision slack.
                    assert!(sl.is_empty(), "{mode}: {} collision slacks", sl.len());
                }
            }
            for u in &out.plan.inputs {
                assert!(u[0] >= s.v_min && u[0] <= s.v_max && u[1].abs() <= s.omega_max);
            }
            pose = common::model::step_exact(&pose, &[out.cmd.v, out.cmd.omega], 0.1);
        }
        assert!(solved >= 55, "{mode}: only {solved} of 60 cycles solved");
    }
}

/// docs/design.md's argument, checked on the QP itself: in mode `paper`, a trajectory that drives
/// straight through a parked neighbour is feasible (a_x = max(|dx|, d_min), a_y = |dy|, s = 0),
/// while the hyperplane and Manhattan modes exclude it.
#[test]
fn paper_constraint_leaves_positions_unrestricted() {
    let parked = Neighbour {
        id: 1,
        poses: vec![[0.0, 0.0, 0.0]; 21],
        ..Default::default()
    };
    for mode in [
        CollisionMode::Paper,
        CollisionMode::Hyperplane,
        CollisionMode::Manhattan,
    ] {
        let s = MpcSettings {
            collision: mode,
            ..Default::default()
        };
        let c = controller([-0.2, 0.0, 0.0], [1.0, 0.0], s.clone());
        let start = [-0.2, 0.0, 0.0];
        let local = c
            .build_qp(&Observation {
                tick: 0,
                pose: start,
                neighbours: std::slice::from_ref(&parked),
            })
            .unwrap();
        let qp = &local.qp;
        assert_eq!(local.active, vec![1]);
        // Straight through the neighbour at full speed: x_t from the midpoint model, which with
        // the zero nominal is exactly what the LTV rows encode for omega = 0.
        let u: Vec<Input> = vec![[s.v_max, 0.0]; 20];
        let xs = rollout_midpoint(&start, &u, 0.1);
        let mut z = vec![0.0; qp.n];
        for (t, x) in xs.iter().enumerate() {
            z[3 * t..3 * t + 3].copy_from_slice(x);
        }
        for (t, ut) in u.iter().enumerate() {
            z[qp.layout.u.start + 2 * t..qp.layout.u.start + 2 * t + 2].copy_from_slice(ut);
        }
        // The terminal box slack absorbs the guiding box; collision slacks stay at zero.
        z[qp.layout.s_terminal] = 1.0;
        for (k, t) in (1..=20).enumerate() {
            let (dx, dy) = (xs[t][0], xs[t][1]);
            if mode == CollisionMode::Paper {
                z[qp.layout.aux.start + 2 * k] = dx.abs().max(s.d_min);
                z[qp.layout.aux.start + 2 * k + 1] = dy.abs();
            }
        }
        let closest = xs
            .iter()
            .map(|x| x[0].hypot(x[1]))
            .fold(f64::INFINITY, f64::min);
        assert!(
            closest < 0.02,
            "the test trajectory must pass through the neighbour"
        );
        let v = qp.max_violation(&z);
        match mode {
            CollisionMode::Paper => assert!(v < 1e-9, "paper mode should admit it, violation {v}"),
            _ => assert!(
                v > 0.1,
                "{mode} must exclude driving through a neighbour, violation {v}"
            ),
        }
    }
}

fn finite_pose() -> impl Strategy<Value = [f64; 3]> {
    (-2.9f64..2.9, -2.9f64..2.9, -10.0f64..10.0).prop_map(|(x, y, t)| [x, y, t])
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Random states, goals and neighbour plans (also coincident with us) never yield NaN or an
    /// out-of-bound command, in any mode.
    #[test]
    fn commands_are_always_finite_and_bounded(
        pose in finite_pose(),
        goal in (-2.9f64..2.9, -2.9f64..2.9),
        others in proptest::collection::vec((finite_pose(), -0.3f64..0.3, -3.0f64..3.0), 0..4),
        mode in prop_oneof![Just(CollisionMode::Hyperplane), Just(CollisionMode::Manhattan), Just(CollisionMode::Paper)],
        on_top in any::<bool>(),
        ticks in 1u64..4,
    ) {
        let s = MpcSettings { collision: mode, ..Default::default() };
        let mut c = controller(pose, [goal.0, goal.1], s.clone());
        let mut nbrs: Vec<Neighbour> = others.iter().enumerate().map(|(i, (p, v, w))| Neighbour {
            id: i as u32 + 1,
            poses: rollout_midpoint(p, &vec![[*v, *w]; 20], 0.1),
            ..Default::default()
        }).collect();
        if on_top {
            nbrs.push(Neighbour { id: 9, poses: vec![pose; 21], ..Default::default() });
        }
        let mut x = pose;
        for tick in 0..ticks {
            let out = c.step(&Observation { tick, pose: x, neighbours: &nbrs });
            prop_assert!(out.cmd.v.is_finite() && out.cmd.omega.is_finite());
            prop_assert!(out.cmd.v >= s.v_min && out.cmd.v <= s.v_max);
            prop_assert!(out.cmd.omega.abs() <= s.omega_max);
            prop_assert!(out.plan.poses.iter().flatten().all(|v| v.is_finite()));
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
        }
    }
}

/// Broken inputs: a NaN state brakes; a neighbour plan with NaN or of the wrong length is ignored.
#[test]
fn broken_inputs_never_give_unsafe_commands() {
    let start = [0.4, -0.2, 0.0];
    let mut c = controller(start, [1.0, 0.0], MpcSettings::default());
    let out = c.step(&Observation {
        tick: 0,
        pose: [f64::NAN, 0.0, 0.0],
        neighbours: &[],
    });
    assert_eq!(out.plan.status, ControlStatus::FallbackBrake);
    assert_eq!((out.cmd.v, out.cmd.omega), (0.0, 0.0));
    // The stop plan stands where the robot was last seen (here: its start), not at the origin,
    // so that neighbours keep avoiding it.
    assert!(out.plan.poses.iter().all(|p| *p == start));
    let seen = [0.5, -0.1, 0.3];
    c.step(&Observation {
        tick: 1,
        pose: seen,
        neighbours: &[],
    });
    let out = c.step(&Observation {
        tick: 2,
        pose: [0.0, f64::INFINITY, 0.0],
        neighbours: &[],
    });
    assert_eq!((out.cmd.v, out.cmd.omega), (0.0, 0.0));
    assert!(out.plan.poses.iter().all(|p| *p == seen));
    let bad = [
        Neighbour {
            id: 1,
            poses: vec![[f64::NAN, 0.0, 0.0]; 21],
            ..Default::default()
        },
        Neighbour {
            id: 2,
            poses: vec![[0.1, 0.0, 0.0]; 3],
            ..Default::default()
        },
    ];
    let out = c.step(&Observation {
        tick: 3,
        pose: [0.0, 0.0, 0.0],
        neighbours: &bad,
    });
    assert_eq!(out.plan.status, ControlStatus::Solved);
    assert!(out.plan.active.is_empty());
}

/// `{x, y, theta}`: the robot drives to the goal and then turns in place to face `theta`,
/// staying within the goal tolerance; without a heading it keeps whatever heading it arrived with.
#[test]
fn a_goal_heading_is_faced_on_arrival() {
    let run = |heading: Option<f64>| {
        let mut c = controller([-1.0, 0.0, 0.0], [0.0, 0.0], MpcSettings::default());
        c.set_route(vec![[0.0, 0.0]], heading);
        let mut x = [-1.0, 0.0, 0.0];
        for tick in 0..150 {
            let out = c.step(&Observation {
                tick,
                pose: x,
                neighbours: &[],
            });
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
        }
        x
    };
    let turn = std::f64::consts::FRAC_PI_2;
    let faced = run(Some(turn));
    assert!(faced[0].hypot(faced[1]) <= 0.05, "left the goal: {faced:?}");
    assert!(
        common::model::wrap_angle(faced[2] - turn).abs() < 0.05,
        "heading {:.3}, wanted {turn:.3}",
        faced[2]
    );
    let free = run(None);
    assert!(free[0].hypot(free[1]) <= 0.05, "{free:?}");
    assert!(free[2].abs() < 0.3, "turned without being asked: {free:?}");
}

/// Linearised in the heading, a turn moves the robot sideways at no loss of progress, so a
/// target beyond the horizon's reach reads as a lateral error that the QP over-corrects up to
/// the heading trust region, and the next cycle turns back as far: measured before the
/// curvature term (`agent::formulation::add_turning_curvature`), one robot alone alternated
/// `ω = ±0.5 rad/s` every tick for 7 s on its way to a goal 3 m off. Driving to far goals from
/// several headings, the turn rate may change sign (above 0.3 rad/s both ways) at most twice, and
/// the robot arrives.
#[test]
fn a_robot_driving_to_a_far_goal_turns_smoothly() {
    for (start, goal) in [
        ([0.0, 0.0, 1.5], [2.5, 1.0]),
        ([-2.0, -2.0, 0.0], [2.0, 1.0]),
        ([1.0, -2.0, 3.0], [-2.0, 2.5]),
        ([2.0, 2.0, -2.0], [-2.5, -1.0]),
    ] {
        let mut c = controller(start, goal, MpcSettings::default());
        let mut x = start;
        let mut omegas = Vec::new();
        for tick in 0..400 {
            let out = c.step(&Observation {
                tick,
                pose: x,
                neighbours: &[],
            });
            if out.cmd.v.abs() > 0.1 {
                omegas.push(out.cmd.omega);
            }
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
        }
        let turning: Vec<f64> = omegas.into_iter().filter(|w| w.abs() > 0.3).collect();
        let sign_changes = turning.windows(2).filter(|w| w[0] * w[1] < 0.0).count();
        let off = (x[0] - goal[0]).hypot(x[1] - goal[1]);
        assert!(
            off <= 0.05,
            "from {start:?} to {goal:?}: ended {off:.3} m off"
        );
        assert!(
            sign_changes <= 2,
            "from {start:?} to {goal:?}: the turn rate changed sign {sign_changes} times"
        );
    }
}

/// A robot standing still a few centimetres beside its goal, facing across it, cannot reach it
/// through an LTV model of its axle (at v = 0 a heading change moves nothing in the
/// linearisation): seen in the dispatcher runs, robots parked 5-7 cm off their goals for minutes.
/// The cost on the look-ahead point sees that turning moves it (by `lookahead·ω`), so the robot
/// turns, drives and arrives, by the same mechanism whether or not anybody is near.
#[test]
fn a_robot_parked_beside_its_goal_still_arrives() {
    for (start, goal) in [
        ([0.0, 0.0, std::f64::consts::FRAC_PI_2], [0.07, 0.0]),
        ([1.53, -1.62, -0.66], [1.57, -1.56]), // the dispatcher's case
        ([0.0, 0.0, 0.0], [0.0, -0.3]),
    ] {
        let mut c = controller(start, goal, MpcSettings::default());
        let mut x = start;
        let mut arrived = None;
        for tick in 0..300 {
            let out = c.step(&Observation {
                tick,
                pose: x,
                neighbours: &[],
            });
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
            if arrived.is_none() && (x[0] - goal[0]).hypot(x[1] - goal[1]) <= 0.05 {
                arrived = Some(tick);
            }
        }
        let off = (x[0] - goal[0]).hypot(x[1] - goal[1]);
        assert!(
            arrived.is_some() && off <= 0.05,
            "from {start:?} to {goal:?}: ended {off:.3} m off at {x:?}"
        );
    }
}

/// Linearised about a plan at rest, the QP sees only the line the robot faces: pressed head-on
/// against a neighbour that creeps across its way, a robot whose target lies straight beyond it
/// cannot see that turning and then driving past gets it closer, and waits (in dense scenes, for
/// seconds, in knots of three or four). `turn_first` also linearises the QP about turning first
/// and then driving, and sends the certified plan whose exact rollout costs least: the robot
/// turns off the line and drives past, never closer to the neighbour than `d_min`.
#[test]
fn a_robot_pressed_head_on_turns_off_the_line_and_drives_past() {
    let run = |turn_first: bool| {
        let settings = MpcSettings {
            turn_first,
            ..MpcSettings::default()
        };
        let d_min = settings.d_min;
        let goal = [1.5, 0.0];
        let mut c = controller([0.0, 0.0, 0.0], goal, settings);
        let mut x = [0.0, 0.0, 0.0];
        let mut closest = f64::INFINITY;
        // The neighbour creeps north across the way at 1 cm/s, 0.27 m ahead (on its way
        // somewhere, so neither standing nor oncoming).
        let creep = |tick: u64| [0.27, 0.01 * 0.1 * tick as f64, std::f64::consts::FRAC_PI_2];
        for tick in 0..40 {
            let poses: Vec<[f64; 3]> = (0..=20).map(|t| creep(tick + t)).collect();
            let n = [Neighbour {
                id: 1,
                poses,
                heading_for: Some([0.27, 3.0]),
                ..Default::default()
            }];
            let out = c.step(&Observation {
                tick,
                pose: x,
                neighbours: &n,
            });
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
            let q = creep(tick + 1);
            closest = closest.min((x[0] - q[0]).hypot(x[1] - q[1]));
        }
        (
            (x[0] - goal[0]).hypot(x[1] - goal[1]),
            closest,
            d_min,
            c.guess_solves(),
        )
    };
    let (waited, closest_waiting, d_min, no_guesses) = run(false);
    let (passed, closest_passing, _, guesses) = run(true);
    println!("after 4 s: {waited:.3} m to go without turn_first (closest {closest_waiting:.3} m), {passed:.3} m with it (closest {closest_passing:.3} m, {guesses} guess QPs)");
    assert!(closest_waiting >= d_min - 1e-6 && closest_passing >= d_min - 1e-6);
    assert!(passed < waited - 0.3, "{passed} against {waited}");
    assert_eq!(no_guesses, 0);
}

/// The price of turning first: a robot boxed in by four parked neighbours, where no turn gets it
/// anywhere, tries the guesses (five QPs) at once, then backs off — 1, 2, 4, 8, 8, … cycles
/// between tries (`turn_first_backoff`) — instead of solving six QPs every cycle while the
/// knot lasts. It never comes closer than `d_min` to any of them either way.
#[test]
fn a_boxed_in_robot_backs_off_from_turning_first() {
    let run = |backoff: u32| {
        let settings = MpcSettings {
            turn_first_backoff: backoff,
            ..MpcSettings::default()
        };
        let d_min = settings.d_min;
        let mut c = controller([0.0, 0.0, 0.0], [1.5, 0.0], settings);
        let box_at = [[0.27, 0.0], [0.0, 0.27], [-0.27, 0.0], [0.0, -0.27]];
        let n: Vec<Neighbour> = box_at
            .iter()
            .enumerate()
            .map(|(k, p)| Neighbour {
                id: k as u32 + 1,
                poses: vec![[p[0], p[1], 0.0]; 21],
                parked: true,
                ..Default::default()
            })
            .collect();
        let mut x = [0.0, 0.0, 0.0];
        let mut closest = f64::INFINITY;
        for tick in 0..60 {
            let out = c.step(&Observation {
                tick,
                pose: x,
                neighbours: &n,
            });
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
            for p in &box_at {
                closest = closest.min((x[0] - p[0]).hypot(x[1] - p[1]));
            }
        }
        assert!(closest >= d_min - 1e-6, "{closest}");
        c.guess_solves()
    };
    let every_cycle = run(0);
    let backing_off = run(8);
    println!(
        "60 cycles boxed in: {every_cycle} guess QPs trying every cycle, {backing_off} backing off"
    );
    assert!(every_cycle >= 5 * 50, "{every_cycle}");
    // Tries at cycles 0, 2, 5, 10, 19, 28, 37, 46, 55: nine tries of five guesses.
    assert!(backing_off <= 5 * 9, "{backing_off}");
}

/// Every plan says where its robot is going while it is on its way — the point it steers for
/// and its route's current waypoint, which a parked neighbour gives way off — and says neither
/// once it stands at its last waypoint (a parked robot is nobody's way).
#[test]
fn a_plan_carries_the_current_waypoint_while_en_route_and_none_once_parked() {
    let (a, b) = ([0.6, 0.0], [0.6, 0.6]);
    let mut c = controller([0.0, 0.0, 0.0], b, MpcSettings::default());
    c.set_route(vec![a, b], None);
    let mut pose = [0.0, 0.0, 0.0];
    let mut seen = Vec::new();
    for tick in 0..300 {
        let out = c.step(&Observation {
            tick,
            pose,
            neighbours: &[],
        });
        if out.plan.en_route {
            assert!(out.plan.heading_for.is_some());
            let goal = out.plan.goal.expect("en route without its waypoint");
            assert!(goal == a || goal == b, "{goal:?}");
            if seen.last() != Some(&goal) {
                seen.push(goal);
            }
        } else {
            assert_eq!((out.plan.goal, out.plan.heading_for), (None, None));
        }
        pose = common::model::step_exact(&pose, &[out.cmd.v, out.cmd.omega], 0.1);
    }
    assert_eq!(seen, vec![a, b], "the waypoints in turn");
    let (reached, len) = c.route_progress(&pose);
    assert_eq!(
        (reached, len),
        (2, 2),
        "stands at its last waypoint: {pose:?}"
    );
}

/// A robot parked at its goal makes room for a traveller pressed against it whose way leads
/// through it; for a robot whose plan ends at its own goal beside it (goals 0.26 m apart are
/// legal) only once that plan has failed to come true for a whole horizon (here it never does:
/// the neighbour's plan is held fixed), and then after half a window if it stands 3.5 cm short of
/// its goal; if its plan drives 0.22 m in, it reads as getting past on its own, and only the net under
/// plans that do not come true makes room for it, after two stall windows; and never for a robot
/// that is itself stepping aside for somebody (it is en route only back to where it stood).
/// Making room at once for the last two made chains and pairs of parked robots leave their goals
/// for each other in dense formations.
#[test]
fn a_parked_robot_makes_room_at_once_only_for_a_traveller_whose_way_leads_through_it() {
    let gives_way = |goal: [f64; 2], poses: Vec<[f64; 3]>, giving_way: bool| {
        let settings = MpcSettings::default();
        let horizon = settings.horizon;
        let mut c = controller([0.0, 0.0, 0.0], [0.0, 0.0], settings);
        assert_eq!(poses.len(), horizon + 1);
        let n = [Neighbour {
            id: 1,
            poses,
            heading_for: Some(goal),
            goal: Some(goal),
            giving_way,
            ..Default::default()
        }];
        let mut x = [0.0, 0.0, 0.0];
        for tick in 0..120 {
            let out = c.step(&Observation {
                tick,
                pose: x,
                neighbours: &n,
            });
            if matches!(c.steering().0, agent::Steering::GivingWay { to: 1 }) {
                return Some(tick);
            }
            x = common::model::step_exact(&x, &[out.cmd.v, out.cmd.omega], 0.1);
        }
        None
    };
    let t = MpcSettings::default().horizon + 1;
    // Stopped 0.26 m off us (we back off to about 0.29 m, still pressed), on its way to a goal
    // beyond us.
    let blocked = vec![[0.26, 0.0, std::f64::consts::PI]; t];
    // Driving in to its goal 0.26 m off ours, and there by the end of its plan.
    let arriving: Vec<[f64; 3]> = (0..t)
        .map(|k| [0.48 - 0.022 * (k.min(10) as f64), 0.0, std::f64::consts::PI])
        .collect();
    // Standing 3.5 cm short of its goal 0.3 m off ours, its plan ending there.
    let held_off = vec![[0.265, 0.0, std::f64::consts::PI]; t];
    let through = gives_way([-0.8, 0.0], blocked.clone(), false);
    let beside = gives_way([0.26, 0.0], arriving, false);
    let standing_beside = gives_way([0.3, 0.0], held_off, false);
    let stepping_aside = gives_way([-0.8, 0.0], blocked, true);
    println!(
        "gives way: through {through:?}, beside {beside:?}, standing beside \
         {standing_beside:?}, stepping aside {stepping_aside:?}"
    );
    let settings = MpcSettings::default();
    let (horizon, window) = (settings.horizon as u64, settings.stall_window as u64);
    let through = through.expect("a traveller whose way leads through us");
    let beside = beside.expect("a robot whose plan to arrive beside us never comes true");
    let standing_beside =
        standing_beside.expect("a robot standing beside us, short of its goal, for good");
    assert!(
        standing_beside >= through + horizon,
        "believed for a horizon: {standing_beside} against {through}"
    );
    assert!(
        beside >= through + 2 * window - settings.give_way_through_ticks as u64
            && beside > standing_beside,
        "a plan that drives in is believed for two windows: {beside} against {through}"
    );
    assert_eq!(stepping_aside, None, "a robot stepping aside itself");
}
