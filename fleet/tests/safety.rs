//! The safety argument of `agent::safety`, tested where it could break: small random scenes run
//! through the reference loop (the paper's sequential order), and after every tick every pair of
//! neighbours' current plans must keep `d_min − 1 mm` at every step, and the robots themselves
//! too. Plus one regression test per failure mode that issue 9 found.

use common::model::dist;
use common::Scenario;
use fleet::reference::ReferenceLoop;
use proptest::prelude::*;

fn scene(n: usize, side: f64, seed: u64) -> Scenario {
    let text = format!(
        "name = \"prop\"\nmax_time = 12\narena = {{ min = [0, 0], max = [{side}, {side}] }}\n[random]\nn = {n}\nseed = {seed}\nmin_separation = 0.35\nmargin = 0.15\n"
    );
    Scenario::parse(&text, "prop", "prop").unwrap()
}

/// Every pair of plans of robots within `neighbour_radius` keeps `d_min − 1 mm` at every step,
/// and no two robots come closer than that. Returns the closest plan distance seen.
fn check_plans_keep_clear(s: &Scenario) -> Result<f64, TestCaseError> {
    let d_min = s.controller.d_min;
    let mut r = ReferenceLoop::new(s);
    let mut closest = f64::INFINITY;
    let by_id = |r: &ReferenceLoop| -> std::collections::BTreeMap<u32, common::PlanMsg> {
        r.plans.values().map(|p| (p.id, p.clone())).collect()
    };
    let mut previous = by_id(&r);
    while !r.world.done() {
        let tick = r.world.tick();
        r.step();
        let plans: Vec<_> = r.plans.values().collect();
        for (a, p) in plans.iter().enumerate() {
            for q in &plans[a + 1..] {
                if dist(&p.poses[0], &q.poses[0]) > s.controller.neighbour_radius {
                    continue;
                }
                // The induction step of the proof: the pair's new plans are at least as far apart
                // at step t as their previous plans were at t + 1 (capped at d_min), to rounding.
                if let (Some(pp), Some(pq)) = (previous.get(&p.id), previous.get(&q.id)) {
                    for t in 0..p.poses.len() {
                        let before = dist(
                            pp.poses.get(t + 1).unwrap_or(pp.poses.last().unwrap()),
                            pq.poses.get(t + 1).unwrap_or(pq.poses.last().unwrap()),
                        );
                        let now = dist(&p.poses[t], &q.poses[t]);
                        prop_assert!(
                            now >= d_min.min(before) - 1e-9,
                            "tick {tick}: {} and {} at step {t}: {now:.6} m, {before:.6} m before",
                            p.id,
                            q.id
                        );
                    }
                }
                for t in 0..p.poses.len() {
                    let d = dist(&p.poses[t], &q.poses[t]);
                    closest = closest.min(d);
                    prop_assert!(
                        d >= d_min - 1e-3,
                        "tick {tick}: plans of {} and {} are {d:.4} m apart at step {t}",
                        p.id,
                        q.id
                    );
                }
            }
        }
        previous = by_id(&r);
        let states = r.world.states();
        for (a, x) in states.iter().enumerate() {
            for y in &states[a + 1..] {
                let d = dist(&x.pose, &y.pose);
                prop_assert!(
                    d >= d_min - 1e-3,
                    "tick {tick}: robots {} and {} {d:.4} m apart",
                    x.id,
                    y.id
                );
            }
        }
    }
    Ok(closest)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]
    /// Dense small scenes (3 to 6 robots on 2 × 2 to 2.6 × 2.6 m), starts and goals 0.35 m apart.
    #[test]
    fn neighbours_plans_never_come_closer_than_d_min(n in 3usize..=6, side in 2.0f64..2.6, seed in 0u64..10_000) {
        let s = scene(n, side, seed);
        check_plans_keep_clear(&s)?;
    }
}

/// Without the filter the same check must fail somewhere: the paper's own constraint mode, on a
/// head-on swap, drives the robots through each other (so the check above can fail). Keeping
/// right is off: it steers the two round each other whatever the rows do (since the turning
/// curvature, 2026-12-25, far enough to pass this check in paper mode), which would hide what the
/// constraint does not do.
#[test]
fn the_check_catches_the_papers_constraint() {
    let mut s = Scenario::parse("name='head_on'\nmax_time=20\narena={min=[-2,-2],max=[2,2]}\n[[agents]]\nstart=[-1.2,0,0]\ngoal=[1.2,0]\n[[agents]]\nstart=[1.2,0,3.141592653589793]\ngoal=[-1.2,0]\n", "x", "x").unwrap();
    s.controller.collision = common::CollisionMode::Paper;
    s.controller.pass_range = 0.0;
    assert!(check_plans_keep_clear(&s).is_err());
}

/// A robot parked 7 cm beside its goal, facing across it, with a neighbour standing 0.6 m away
/// (issue 9: such robots stood still 5–8 cm off for the rest of the run).
#[test]
fn a_robot_beside_its_goal_arrives_with_a_neighbour_near() {
    let s = Scenario::parse("name='parked'\nmax_time=30\narena={min=[-2,-2],max=[2,2]}\n[[agents]]\nstart=[0,0,1.5707963]\ngoal=[0.07,0]\n[[agents]]\nstart=[0.6,0.1,0]\ngoal=[0.6,0.1]\n", "x", "x").unwrap();
    let sum = ReferenceLoop::new(&s).run();
    assert!(sum.success, "{}", sum.table());
}

/// A robot at rest 8–20 cm beside its goal, facing across it, alone: about `v = 0` the position
/// rows cannot see "turn, then drive", and the previous controller crept there (11.3, 12.6 and
/// 12.2 s for 8, 12 and 20 cm, measured); with the heading pulled onto the axis through the goal
/// it turns and drives (2.6–3.1 s).
#[test]
fn a_robot_beside_its_goal_turns_and_drives_onto_it_in_seconds() {
    for offset in [0.08, 0.12, 0.2] {
        let s = Scenario::parse(&format!("name='beside'\nmax_time=30\narena={{min=[-2,-2],max=[2,2]}}\n[[agents]]\nstart=[0,0,1.5707963]\ngoal=[{offset},0]\n"), "x", "x").unwrap();
        let sum = ReferenceLoop::new(&s).run();
        assert!(sum.success, "{}", sum.table());
        assert!(sum.makespan_s <= 5.0, "{offset} m beside: {}", sum.table());
    }
}

/// A robot at rest a few cm outside its goal's tolerance, the goal 45–135° off its heading, alone:
/// what a robot that passed its goal with a little to spare sees. With the heading pull fading
/// out between twice the tolerance and the tolerance it hovered there (2.2–3.2 s, measured; on
/// dense random scenes 3–5 s for the last robot of 4 scenes in 10); pulled onto the axis through
/// the goal down to the tolerance, it turns and steps in (0.7–1.6 s).
#[test]
fn a_robot_a_few_cm_off_its_goal_turns_onto_it_at_once() {
    for (offset, bearing) in [
        (0.055, 1.57),
        (0.065, 0.8),
        (0.065, 1.57),
        (0.08, 0.8),
        (0.08, 2.4),
        (0.08, -2.4),
    ] {
        let (x, y) = (offset * f64::cos(bearing), offset * f64::sin(bearing));
        let s = Scenario::parse(&format!("name='near'\nmax_time=30\narena={{min=[-2,-2],max=[2,2]}}\n[[agents]]\nstart=[0,0,0]\ngoal=[{x},{y}]\n"), "x", "x").unwrap();
        let sum = ReferenceLoop::new(&s).run();
        assert!(sum.success, "{}", sum.table());
        assert!(
            sum.makespan_s <= 1.8,
            "{offset} m off at {bearing} rad: {}",
            sum.table()
        );
    }
}

/// Two failure modes of fresh seeds (issue 9, `fleet bench --seed-base 5000`), 32 robots at one
/// per 0.8 m²: in seed 5004 a robot went back and forth for 100 s between the two ways around a
/// group of parked robots (the planner's answer flipped as it moved; it now holds a waypoint
/// until reached), in seed 5005 one stood 2.3 m off its goal, never pressed against anyone, so
/// it never gave way (it now detours after three stalled windows). Both arrive now.
#[test]
fn random32_scenes_that_livelocked_arrive() {
    for seed in [5004, 5005] {
        let s = fleet::bench::random(32, 0.8, seed);
        let sum = ReferenceLoop::new(&s).run();
        assert!(sum.success, "seed {seed}: {}", sum.table());
    }
}

/// The 32-robot antipodal circle (0.55 m between neighbours): issue 9 measured a pair at 0.178 m.
#[test]
fn a_32_robot_circle_keeps_d_safe_and_arrives() {
    let s = fleet::bench::circle(32);
    let mut r = ReferenceLoop::new(&s);
    let sum = r.run();
    assert_eq!(sum.collisions, 0, "{}", sum.table());
    assert!(
        sum.min_distance >= s.controller.d_min - 1e-3,
        "{}",
        sum.table()
    );
    assert!(sum.success, "{}", sum.table());
}

/// A robot whose solves keep failing runs its last solved plan out (it ends at rest) and stops:
/// it never drives an arc nobody checked.
#[test]
fn a_solve_that_keeps_failing_ends_in_a_stop() {
    let s = Scenario::parse("name='fail'\nmax_time=30\narena={min=[-3,-3],max=[3,3]}\n[[agents]]\nstart=[-2,0,0]\ngoal=[2,0]\n", "x", "x").unwrap();
    let mut r = ReferenceLoop::new(&s);
    for _ in 0..20 {
        r.step();
    }
    assert!(
        r.world.states()[0].vel[0] > 0.1,
        "moving before the failure"
    );
    r.controllers[0].settings_mut().max_iter = 1;
    let before = r.world.states()[0].pose;
    let horizon = s.controller.horizon;
    for _ in 0..horizon + 5 {
        let out = r.step();
        assert_ne!(out[0].plan.status, common::ControlStatus::Solved);
    }
    let states = r.world.states();
    assert_eq!(states[0].vel, [0.0, 0.0], "stopped once the plan ran out");
    let driven = dist(&before, &states[0].pose);
    assert!(
        driven <= s.controller.v_max * horizon as f64 * s.dt + 1e-9,
        "{driven}"
    );
    assert!(r.controllers[0].fallbacks() >= horizon as u64);
}

/// A neighbour held where its plan said it would drive on (its commands lost, as under a link
/// reset, while its agent still plans and publishes): the robot following it must not drive its
/// shifted plan into it. Before `agent::safety::safe_reference` the shifted plan was both what
/// the filter measured against and the fallback, so it always passed (a real-time run with
/// links reset: 0.083 m, the follower's QP out of room). Here the follower's solves are made to
/// fail: once it sees the neighbour stand it comes no closer than `min(d_min, the gap then)`.
#[test]
fn a_robot_behind_a_held_neighbour_does_not_drive_into_it() {
    // The set-up needs a follower right behind its leader: with `turn_first` the follower,
    // pressed against the leader at the start, turns off the line and overtakes instead.
    let s = Scenario::parse("name='held'\nmax_time=30\narena={min=[-3,-3],max=[3,3]}\n[controller]\nturn_first=false\n[[agents]]\nstart=[-2.3,0,0]\ngoal=[2,0]\n[[agents]]\nstart=[-2.0,0,0]\ngoal=[2.6,0]\n", "x", "x").unwrap();
    let mut r = ReferenceLoop::new(&s);
    for _ in 0..30 {
        r.step();
    }
    let gap = |r: &ReferenceLoop| {
        let st = r.world.states();
        dist(&st[0].pose, &st[1].pose)
    };
    assert!(
        r.world.states()[0].vel[0] > 0.15 && gap(&r) < 0.4,
        "following closely at speed before the hold: {:.3} m",
        gap(&r)
    );
    r.held.insert(1);
    // And the follower's solves fail from now on (as when the surprise leaves its QP no room):
    // what it drives is its fallback.
    r.controllers[0].settings_mut().max_iter = 1;
    r.step();
    let floor = s.controller.d_min.min(gap(&r));
    let mut closest = gap(&r);
    for _ in 0..60 {
        r.step();
        let g = gap(&r);
        assert!(
            g >= floor - 1e-9,
            "closer to a standing robot than min(d_min, the gap after the surprise): {g:.4} m"
        );
        closest = closest.min(g);
    }
    assert!(closest >= 0.2, "closest {closest:.4} m");
}

/// In a corridor 0.45 m across no robot can pass another (0.24 m between two centres side by
/// side, under d_min). A goal sent at run time beyond a robot parked on its goal (which a
/// scenario file could not ask for: it is refused when loaded) is reported, not waited for in
/// silence: the controller names the robot in the way, the summary marks it `blocked`, and the
/// robots keep d_min. A goal short of that robot, sent next, is reached.
#[test]
fn a_goal_beyond_a_robot_that_cannot_be_passed_is_reported_blocked() {
    let s = Scenario::parse("name='corridor'\nmax_time=12\narena={min=[-2,-0.225],max=[2,0.225]}\n[[agents]]\nstart=[-1.5,0,0]\ngoal=[-1.2,0]\n[[agents]]\nstart=[0,0,0]\ngoal=[0,0]\n", "x", "x").unwrap();
    let mut r = ReferenceLoop::new(&s);
    for _ in 0..20 {
        r.step();
    }
    assert_eq!(r.controllers[0].blocked_by(), None);
    // What an agent does with an operator's goal: its controller and the world take the route.
    r.controllers[0].set_route(vec![[1.5, 0.0]], None);
    r.world.set_route(0, &[[1.5, 0.0]]);
    for _ in 0..40 {
        r.step();
    }
    assert_eq!(r.controllers[0].blocked_by(), Some(1));
    let sum = r.summary();
    assert!(
        sum.per_agent[0].blocked && !sum.per_agent[1].blocked,
        "{}",
        sum.table()
    );
    r.controllers[0].set_route(vec![[-0.5, 0.0]], None);
    r.world.set_route(0, &[[-0.5, 0.0]]);
    let sum = r.run();
    assert!(sum.success, "{}", sum.table());
    assert_eq!(r.controllers[0].blocked_by(), None);
    assert!(
        sum.min_distance >= s.controller.d_min - 1e-3,
        "{}",
        sum.table()
    );
}

/// A goal another robot occupies cannot be reached: the run says so (`blocked`), for that robot
/// only, and the controller names the robot in the way. The robot in the way is idle, with idle
/// robots that never move (`idle_makes_room = false`); where they make room (the default), the
/// same goal is reached and nobody is blocked.
#[test]
fn an_occupied_goal_is_reported_blocked() {
    // Robot 1 is idle (no goal) and stands 0.2 m from robot 0's goal.
    let scene = "name='occupied'\nmax_time=15\narena={min=[-2,-2],max=[2,2]}\n[[agents]]\nstart=[-1,0,0]\ngoal=[1,0]\n[[agents]]\nstart=[1.2,0,0]\n";
    let s = Scenario::parse(scene, "x", "x").unwrap();
    let sum = ReferenceLoop::new(&s).run();
    assert!(
        sum.success && !sum.per_agent.iter().any(|a| a.blocked),
        "{}",
        sum.table()
    );
    assert!(
        sum.min_distance >= s.controller.d_min - 1e-3,
        "{}",
        sum.table()
    );

    let walls = format!("{scene}[controller]\nidle_makes_room = false\n");
    let s = Scenario::parse(&walls, "x", "x").unwrap();
    let mut r = ReferenceLoop::new(&s);
    let sum = r.run();
    assert!(!sum.success);
    assert!(
        sum.per_agent[0].blocked && !sum.per_agent[1].blocked,
        "{}",
        sum.table()
    );
    assert_eq!(r.controllers[0].blocked_by(), Some(1));
    assert!(sum.table().contains("blocked"));
    assert!(
        sum.min_distance >= s.controller.d_min - 1e-3,
        "{}",
        sum.table()
    );
}
