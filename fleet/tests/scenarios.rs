//! The reference loop on the shipped scenarios and on symmetric swaps invented here: every robot
//! arrives, no pair ever comes closer than d_safe, in both separating modes.

use agent::Steering;
use common::{CollisionMode, Scenario};
use fleet::reference::ReferenceLoop;
use std::path::PathBuf;

fn shipped(name: &str) -> Scenario {
    Scenario::load(&manifest_dir().join("../scenarios").join(name)).unwrap()
}

fn check(mut s: Scenario, mode: CollisionMode) {
    s.controller.collision = mode;
    let mut r = ReferenceLoop::new(&s);
    let sum = r.run();
    let worst = r.world.min_distance();
    println!("{}", sum.table());
    assert!(
        sum.success,
        "{} in {mode} mode did not succeed:\n{}",
        s.name,
        sum.table()
    );
    assert!(
        worst >= s.d_safe,
        "{} {mode}: min distance {worst} < d_safe",
        s.name
    );
    assert_eq!(worst, sum.min_distance);
}

#[test]
fn crossing2_hyperplane() {
    check(shipped("crossing2.toml"), CollisionMode::Hyperplane);
}
#[test]
fn crossing2_manhattan() {
    check(shipped("crossing2.toml"), CollisionMode::Manhattan);
}
#[test]
fn intersection4_hyperplane() {
    check(shipped("intersection4.toml"), CollisionMode::Hyperplane);
}
#[test]
fn intersection4_manhattan() {
    check(shipped("intersection4.toml"), CollisionMode::Manhattan);
}
/// Scenes invented after the roundabout was chosen (docs/benchmarks.md, "The roundabout"): two
/// platoons crossing square to each other (the roundabout's case: 24.7 s, 27.4 s without it) and
/// two swapping head on in lanes 0.3 m apart (26.8 s, seven detours). Manhattan mode does not
/// finish either (see docs/results.md, "The paper's cases"), so only the default mode is held to them.
#[test]
fn platoons_cross8_hyperplane() {
    check(shipped("platoons_cross8.toml"), CollisionMode::Hyperplane);
}
#[test]
fn platoons_swap8_hyperplane() {
    check(shipped("platoons_swap8.toml"), CollisionMode::Hyperplane);
}
#[test]
fn circle8_hyperplane() {
    check(shipped("circle8.toml"), CollisionMode::Hyperplane);
}
#[test]
fn circle8_manhattan() {
    check(shipped("circle8.toml"), CollisionMode::Manhattan);
}

/// Every scene of `scenarios/invented/` (corridor swaps, grids turned and shuffled, tight
/// cyclic shifts, a parked fence, crossing blocks, packing and unpacking, starts facing a wall),
/// written after the controller was tuned (`hold_short_s` was then chosen on them): every robot
/// arrives, and no pair comes closer than d_safe. How fast, beside ORCA: docs/benchmarks.md,
/// "Holding short of the goal, and scenes nobody tuned for".
#[test]
fn every_invented_scene_arrives_without_contact() {
    let dir = manifest_dir().join("../scenarios/invented");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 17,
        "{} scenes in {}",
        files.len(),
        dir.display()
    );
    for f in files {
        check(Scenario::load(&f).unwrap(), CollisionMode::Hyperplane);
    }
}

/// A drawn formation change of each kind, at its smallest and largest size, on a tuning seed of
/// the `formations` suite (`fleet::bench::formation_file`): every robot arrives, and no pair
/// comes closer than d_safe. The suite's figures on fresh seeds: docs/results.md, "Formation changes".
#[test]
fn a_drawn_formation_change_of_each_kind_arrives_without_contact() {
    for (kind, sizes) in fleet::bench::FORMATIONS {
        for n in [sizes[0], sizes[sizes.len() - 1]] {
            let text = fleet::bench::formation_file(kind, n, 1000, 0.25).unwrap();
            let s = Scenario::parse(&text, kind, kind).unwrap();
            check(s, CollisionMode::Hyperplane);
        }
    }
}

/// A 5 × 5 grid 0.4 m apart mirrored left to right, its middle column staying put
/// (`scenarios/invented-fresh/`): before robots held short of goals on longer ways, every robot
/// reached its goal once but 9 of 25 had been pushed off and were giving way to each other when
/// `max_time` (120 s) ran out; now all are home, in about 55 s.
#[test]
fn grid_mirror25_arrives() {
    let s = Scenario::load(&manifest_dir().join("../scenarios/invented-fresh/grid_mirror25.toml"))
        .unwrap();
    check(s, CollisionMode::Hyperplane);
}

/// The densest of `scenarios/dense/` (drawn 2026-12-25, seed 53000, run once, never tuned on):
/// 20 robots in 2.2 × 2.2 m, one per 0.24 m², starts and goals 0.36 m apart — half the room per
/// robot of the densest `fleet bench` suite. Every robot arrives and no pair comes within d_safe
/// (in 27.6 s, 3.0× the bound; ORCA at its footprint touches in every scene of that set:
/// docs/results.md, "Denser than the suites").
#[test]
fn twenty_robots_in_five_square_metres_arrive() {
    let s = Scenario::load(&manifest_dir().join("../scenarios/dense/dense20-side2.2-s53000.toml"))
        .unwrap();
    check(s, CollisionMode::Hyperplane);
}

fn inline(text: &str) -> Scenario {
    Scenario::parse(text, "inline", "inline").unwrap()
}

/// Two robots exactly head-on along the x axis.
#[test]
fn head_on_pair_resolves() {
    let s = inline("name='head_on'\nmax_time=60\narena={min=[-2,-2],max=[2,2]}\n[[agents]]\nstart=[-1.5,0,0]\ngoal=[1.5,0]\n[[agents]]\nstart=[1.5,0,3.141592653589793]\ngoal=[-1.5,0]\n");
    check(s.clone(), CollisionMode::Hyperplane);
    check(s, CollisionMode::Manhattan);
}

/// Four robots on the axes swapping through the centre (a "plus", rotated 45° from the paper's).
#[test]
fn plus_swap_resolves() {
    let s = inline("name='plus4'\nmax_time=90\narena={min=[-2.5,-2.5],max=[2.5,2.5]}\n[circle]\nn=4\nradius=1.6\n");
    check(s.clone(), CollisionMode::Hyperplane);
    check(s, CollisionMode::Manhattan);
}

/// Three robots on a triangle, and six and twelve on circles: odd and larger symmetric swaps.
#[test]
fn triangle_and_larger_circles_resolve() {
    for (n, r) in [(3, 1.5), (6, 1.8), (12, 2.2)] {
        let s = inline(&format!("name='circle{n}'\nmax_time=150\narena={{min=[-3,-3],max=[3,3]}}\n[circle]\nn={n}\nradius={r}\n"));
        check(s, CollisionMode::Hyperplane);
    }
}

/// A robot parked on its goal, right on another robot's straight path, must let it pass.
#[test]
fn parked_robot_lets_another_through() {
    let s = inline("name='parked'\nmax_time=60\narena={min=[-2,-2],max=[2,2]}\n[[agents]]\nstart=[-1.5,0,0]\ngoal=[1.5,0]\n[[agents]]\nstart=[0,0,1.57]\ngoal=[0,0]\n");
    check(s, CollisionMode::Hyperplane);
}

/// A wall of idle robots 0.5 m apart across the arena (nobody passes between two of them, nor
/// between its ends and the arena's edge), its one gap held by an idle robot too: robot 0 must
/// go through. Idle robots make room as robots parked at their goals do (setting
/// `idle_makes_room`, "responsive wait"): robot 0 arrives, no pair comes closer than `d_min`, and
/// once it has passed every idle robot is back where it stood. With the setting off (as it
/// always was until 2026-12-24) the wall never opens: robot 0 stands at it until `max_time`,
/// and every idle robot stands exactly still.
#[test]
fn an_idle_robot_in_a_gangway_makes_room_and_comes_back() {
    let wall = inline(
        "name='idle_wall'\nmax_time=40\narena={min=[-2.0,-1.8],max=[2.0,1.8]}\n\
         [[agents]]\nstart=[-1.0,0.0,0.0]\ngoal=[1.0,0.0]\n\
         [[agents]]\nstart=[0.0,0.0,1.5708]\n[[agents]]\nstart=[0.0,0.5,1.5708]\n\
         [[agents]]\nstart=[0.0,-0.5,1.5708]\n[[agents]]\nstart=[0.0,1.0,1.5708]\n\
         [[agents]]\nstart=[0.0,-1.0,1.5708]\n[[agents]]\nstart=[0.0,1.5,1.5708]\n\
         [[agents]]\nstart=[0.0,-1.5,1.5708]\n",
    );
    let closest = |r: &ReferenceLoop| {
        r.trajectory
            .iter()
            .flat_map(|poses| {
                (0..poses.len()).flat_map(move |i| {
                    (i + 1..poses.len()).map(move |j| common::model::dist(&poses[i], &poses[j]))
                })
            })
            .fold(f64::INFINITY, f64::min)
    };

    let mut r = ReferenceLoop::new(&wall);
    let sum = r.run();
    println!("{}", sum.table());
    assert!(sum.success, "{}", sum.table());
    // Run on for 10 s after the arrival: the idle robots go back to where they stood.
    for _ in 0..100 {
        r.step();
    }
    let last = r.trajectory.last().unwrap();
    for (a, pose) in wall.agents.iter().zip(last).skip(1) {
        let off = common::model::dist(&a.start, pose);
        assert!(
            off < 0.1,
            "idle robot {} ended {off:.3} m from where it stood",
            a.id
        );
    }
    assert!(common::model::dist(&last[0], &[1.0, 0.0]) <= wall.controller.goal_tolerance);
    let min = closest(&r);
    assert!(
        min >= wall.controller.d_min - 1e-3,
        "closest pair {min:.3} m"
    );
    let moved = (1..wall.agents.len())
        .filter(|&i| {
            r.trajectory
                .iter()
                .any(|p| common::model::dist(&p[i], &wall.agents[i].start) > 0.1)
        })
        .count();
    assert!(moved >= 1, "nobody made room");

    let mut walls = wall.clone();
    walls.controller.idle_makes_room = false;
    let mut r = ReferenceLoop::new(&walls);
    let sum = r.run();
    assert!(!sum.success && !sum.per_agent[0].arrived, "{}", sum.table());
    let drift = r
        .trajectory
        .iter()
        .flat_map(|poses| poses[1..].iter().zip(&walls.agents[1..]))
        .map(|(p, a)| common::model::dist(p, &a.start) + (p[2] - a.start[2]).abs())
        .fold(0.0, f64::max);
    assert!(drift < 1e-12, "an idle robot moved: {drift:e}");
}

/// A traveller whose way runs through a parked robot — robot 1, parked in the one gap of a wall
/// of robots 0.45 m apart that never move (idle, with `idle_makes_room` off), so that nobody
/// passes beside it — is made room for after `give_way_through_ticks` (5) once it is stuck
/// there, not half a stall window (15 for robot 1) as for a traveller passing beside: robot 1
/// steps aside sooner (tick 37, not 48) and robot 0 is home sooner (9.6 s, not 10.4 s). With
/// the wall 0.5 m apart robot 0 squeezed past robot 1 at `d_min`, and robot 1 never moved: it
/// makes room only for a traveller that is not getting past on its own. Until then it stepped
/// aside at tick 17, while robot 0 was still 0.6 m off, and robot 0 was home at 10.3 s: the way
/// off robot 0's line that robot 1 found, boxed in by the wall, led along it, ahead of robot 0,
/// which then had to go round it (docs/benchmarks.md, "Making room at once").
#[test]
fn a_parked_robot_in_the_travellers_way_makes_room_at_once() {
    let wall = inline(
        "name='gap'\nmax_time=40\narena={min=[-2.0,-1.8],max=[2.0,1.8]}\n\
         [[agents]]\nstart=[-1.0,0.0,0.0]\ngoal=[1.0,0.0]\n\
         [[agents]]\nstart=[0.0,0.0,1.5708]\ngoal=[0.0,0.0]\n\
         [[agents]]\nstart=[0.0,0.45,1.5708]\n[[agents]]\nstart=[0.0,-0.45,1.5708]\n\
         [[agents]]\nstart=[0.0,0.9,1.5708]\n[[agents]]\nstart=[0.0,-0.9,1.5708]\n\
         [[agents]]\nstart=[0.0,1.35,1.5708]\n[[agents]]\nstart=[0.0,-1.35,1.5708]\n\
         [controller]\nidle_makes_room = false\n",
    );
    let run = |ticks: usize| {
        let mut s = wall.clone();
        s.controller.give_way_through_ticks = ticks;
        let (makespan, steering) = steering_of_robot_1(&s);
        let gave_way = steering
            .iter()
            .position(|st| *st == Steering::GivingWay { to: 0 })
            .expect("robot 1 never made room");
        (gave_way, makespan)
    };
    let (soon, home_soon) = run(5);
    let (late, home_late) = run(100);
    assert!(
        soon + 8 <= late && home_soon < home_late,
        "made room at tick {soon}, {late} with half a window (home at {home_soon} s, {home_late} s)"
    );
}

/// A parked robot beside a traveller's way (its centre 0.27 m off the line — its goal is its
/// look-ahead point, 3 cm ahead — beyond `d_min`, within the 5 cm in which a plan counts as
/// pressed) stays parked while the traveller drives past. Its plan
/// presses against the robot for about 3 s as it passes, longer than half a stall window, and
/// the parked robot used to make room for it anyway: a trip out and back for a robot that was
/// never in the way.
#[test]
fn a_parked_robot_beside_a_travellers_way_stays_while_it_drives_past() {
    let s = inline(
        "name='beside'\nmax_time=40\narena={min=[-2.0,-1.5],max=[2.0,1.5]}\n\
         [[agents]]\nstart=[-1.2,0.0,0.0]\ngoal=[1.2,0.0]\n\
         [[agents]]\nstart=[0.0,0.27,1.5708]\ngoal=[0.0,0.30]\n",
    );
    let (_, steering) = steering_of_robot_1(&s);
    let trips = steering
        .iter()
        .filter(|st| matches!(st, Steering::GivingWay { .. }))
        .count();
    assert_eq!(trips, 0, "the parked robot made room for {trips} ticks");
}

/// Runs `s`, which must succeed: its makespan, and what robot 1 steered for, tick by tick.
fn steering_of_robot_1(s: &Scenario) -> (f64, Vec<Steering>) {
    let mut r = ReferenceLoop::new(s);
    let sum = r.run();
    assert!(sum.success, "{}", sum.table());
    (
        sum.makespan_s,
        r.steering.iter().map(|row| row[1].0).collect(),
    )
}

/// A goal held between two parked robots (their goals 0.252 m from it, legal): the rows stop
/// the traveller 7 cm off its goal, between one and two goal tolerances, where its plan ends
/// for good and it is never stalled. Believed as "arriving beside us" for ever, that plan left
/// it there until `max_time` (found by a second reader of the change that made parked robots
/// believe arriving plans); believed for one horizon, one of the two makes room and it is home
/// in 7.5 s.
#[test]
fn a_goal_held_between_two_parked_robots_is_reached() {
    let s = inline("name='held_goal'\nmax_time=40\narena={min=[-1.5,-1.5],max=[1.5,1.5]}\n[[agents]]\nstart=[0,1,-1.5707963]\ngoal=[0,0]\n[[agents]]\nstart=[-0.25,0,1.5707963]\ngoal=[-0.25,0.03]\n[[agents]]\nstart=[0.25,0,1.5707963]\ngoal=[0.25,0.03]\n");
    check(s, CollisionMode::Hyperplane);
}

/// Two pairs swapping along parallel lanes 0.4 m apart (closer than d_min + margins).
#[test]
fn parallel_lane_swaps_resolve() {
    let s = inline("name='lanes'\nmax_time=90\narena={min=[-2.5,-2],max=[2.5,2]}\n[[agents]]\nstart=[-1.8,0.2,0]\ngoal=[1.8,0.2]\n[[agents]]\nstart=[1.8,0.2,3.14159]\ngoal=[-1.8,0.2]\n[[agents]]\nstart=[-1.8,-0.2,0]\ngoal=[1.8,-0.2]\n[[agents]]\nstart=[1.8,-0.2,3.14159]\ngoal=[-1.8,-0.2]\n");
    check(s, CollisionMode::Hyperplane);
}

/// Random starts and goals (seeded).
#[test]
fn random_ten_resolve() {
    let s = inline("name='random10'\nmax_time=120\narena={min=[-2.5,-2.5],max=[2.5,2.5]}\n[random]\nn=10\nseed=11\n");
    check(s, CollisionMode::Hyperplane);
}

/// A parked robot that gives way must not give way onto the traveller's goal: in this scene (8
/// robots, one per 0.5 m², the bench's tuning seed 1000) robots 3 and 6 traded places at 6's goal
/// three times when giving way meant straight away from the traveller (last arrival 30.1 s with
/// d_min = 0.3 m, 18.8 s with 0.25 m); off its way, 10.2 s and 9.6 s.
#[test]
fn giving_way_does_not_trade_places() {
    succeeds_within(fleet::bench::random(8, 0.5, 1000), 15.0);
}

/// A meeting that leans to one side is passed on that side (`planner::meeting_leans_left`). In
/// the bench's 8-robot scene of tuning seed 1008 at one robot per 0.5 m², robot 5 met robot 3
/// coming across its way 0.18 m to its right; keeping right regardless, it turned 60° across
/// 3's way for 3 s, into robot 6's goal, and 6 had to make room: last robot home at 10.7 s.
/// Passing on the side the meeting leans to: 6.6 s (bound 6.45 s).
#[test]
fn an_oncoming_robot_is_passed_on_the_side_the_meeting_leans_to() {
    succeeds_within(fleet::bench::random(8, 0.5, 1008), 8.0);
}

/// The reference loop on `s` succeeds, the last robot home within `makespan_s`.
fn succeeds_within(s: Scenario, makespan_s: f64) {
    let sum = ReferenceLoop::new(&s).run();
    println!("{}", sum.table());
    assert!(sum.success, "{}", sum.table());
    assert!(
        sum.makespan_s <= makespan_s,
        "makespan {} s",
        sum.makespan_s
    );
}

/// A grid of `side` × `side` robots `gap` apart, each parked at its own cell but robot `leaver`,
/// which drives to `goal` outside the grid.
fn packed_grid_with_one_leaving(side: usize, gap: f64, leaver: usize, goal: [f64; 2]) -> Scenario {
    let far = (side - 1) as f64 * gap + 0.8;
    let mut text =
        format!("name='leave{side}'\nmax_time=90\narena={{min=[-1,-1],max=[{far},{far}]}}\n");
    for c in 0..side * side {
        let at = [(c % side) as f64 * gap, (c / side) as f64 * gap];
        let to = if c == leaver { goal } else { at };
        text += &format!(
            "[[agents]]\nid={c}\nstart=[{},{},0]\ngoal=[{},{}]\n",
            at[0], at[1], to[0], to[1]
        );
    }
    inline(&text)
}

/// A robot shut in a packed grid gets out. In a 5 × 5 (or 6 × 6) grid 0.3 m apart the middle
/// robot leaves for a point beyond a corner: the robots round it must make room, and they are
/// boxed in by the outer ring, which made room for nobody that was making room itself. Before
/// robots giving way with no way out said they were on their way (`Supervisor::boxed_in`), 2 of
/// 25 (1 of 36) were not home at 90 s, and the middle one never got out; now 52.2 and 17.6 s
/// (chaotic: the same scenes with positions rounded to 0.1 mm take 43.7 and 17.6 s).
#[test]
fn a_robot_shut_in_a_packed_grid_gets_out() {
    for (side, leaver) in [(5, 12), (6, 14)] {
        let s = packed_grid_with_one_leaving(side, 0.3, leaver, [-0.6, -0.6]);
        let mut r = ReferenceLoop::new(&s);
        let sum = r.run();
        println!("{}", sum.table());
        assert!(sum.success, "{}", sum.table());
        assert!(sum.makespan_s <= 75.0, "makespan {} s", sum.makespan_s);
        assert!(r.world.min_distance() >= s.d_safe);
    }
}

/// A way through a parked robot when the way round is long: in this scene (16 robots, one per
/// 0.5 m², tuning seed 1007) robot 1 was led round a group of parked robots along the arena's
/// edge, 8 m, and held against the wall on a waypoint beyond it (last arrival 46.6 s; 24.1 s with
/// the grid kept inside the arena); through a parked robot, which gives way, 14.1 s.
#[test]
fn a_traveller_goes_through_a_parked_robot_rather_than_far_round() {
    succeeds_within(fleet::bench::random(16, 0.5, 1007), 20.0);
}

/// Robots of a circle drive for its centre. Without a roundabout they met there as a ring whose
/// rows with their neighbours are tight at the horizon's end, and round a ring no robot could turn
/// further than its right-hand neighbour's last plan showed (the wedge lock, docs/benchmarks.md):
/// the bench's 8-robot circle took 22.2 s, 2.04× its straight-line bound of 10.9 s, until stall
/// windows broke the ring. Where four or more ways meet the robots now circle the meeting point:
/// 11.6 s (1.06×).
#[test]
fn an_eight_robot_circle_circulates_instead_of_locking() {
    let circle = fleet::bench::circle(8);
    let bound = 2.4 / circle.controller.v_max;
    let run = |roundabout: bool| {
        let mut s = circle.clone();
        s.controller.roundabout = roundabout;
        let mut r = ReferenceLoop::new(&s);
        let sum = r.run();
        println!("roundabout {roundabout}: {}", sum.table());
        assert!(sum.success, "{}", sum.table());
        // `--steering` says so: every robot steered round the roundabout for a while.
        let rounding = |id: usize| {
            r.steering
                .iter()
                .filter(|tick| tick.get(id).is_some_and(|s| s.0 == Steering::Roundabout))
                .count()
        };
        assert!((0..8).all(|id| (rounding(id) > 0) == roundabout));
        sum.makespan_s
    };
    let (with, without) = (run(true), run(false));
    assert!(with <= 1.3 * bound, "{with} s against a bound of {bound} s");
    assert!(without > with + 3.0, "without {without} s, with {with} s");
}

/// Robot 1's goal lies on robot 0's way, and it would get there just as robot 0 passes (robot 0
/// drives 3 m along the x axis through it; robot 1 comes 1.5 m down the y axis). With
/// `hold_short_s` it waits short of its goal for robot 0, off its way, and never gives way;
/// without, it arrives on robot 0's way first. It used to be pressed there and give way; since
/// a parked robot makes room only for a traveller that is not getting past on its own, robot 0
/// drives round it and it never moves.
#[test]
fn a_robot_due_on_a_longer_way_waits_short_of_its_goal_instead_of_giving_way() {
    let s = inline("name='wait2'\nmax_time=60\narena={min=[-2,-1],max=[2,2]}\n[[agents]]\nstart=[-1.5,0,0]\ngoal=[1.5,0]\n[[agents]]\nstart=[0,1.5,-1.5707963]\ngoal=[0,0]\n");
    let run = |hold_short_s: f64| {
        let mut s = s.clone();
        s.controller.hold_short_s = hold_short_s;
        let mut r = ReferenceLoop::new(&s);
        let sum = r.run();
        println!("hold_short_s {hold_short_s}: {}", sum.table());
        assert!(sum.success, "{}", sum.table());
        assert!(
            sum.min_distance >= s.controller.d_min - 1e-3,
            "{}",
            sum.table()
        );
        let ticks = |what: Steering| r.steering.iter().filter(|t| t[1].0 == what).count();
        (
            ticks(Steering::HoldingShort { to: 0 }),
            ticks(Steering::GivingWay { to: 0 }),
        )
    };
    let (held, gave_way) = run(2.0);
    assert!(
        held > 0 && gave_way == 0,
        "held {held} ticks, gave way {gave_way}"
    );
    let (held, gave_way) = run(0.0);
    assert!(
        held == 0 && gave_way == 0,
        "held {held} ticks, gave way {gave_way}"
    );
}

/// The reference loop is deterministic: two runs, identical summaries and trajectories (bitwise).
#[test]
fn reference_loop_is_deterministic() {
    let s = shipped("intersection4.toml");
    let mut a = ReferenceLoop::new(&s);
    let mut b = ReferenceLoop::new(&s);
    let (sa, sb) = (a.run(), b.run());
    assert_eq!(sa.deterministic_part(), sb.deterministic_part());
    assert_eq!(a.trajectory.len(), b.trajectory.len());
    for (x, y) in a
        .trajectory
        .iter()
        .flatten()
        .zip(b.trajectory.iter().flatten())
    {
        assert_eq!(x.map(f64::to_bits), y.map(f64::to_bits));
    }
}

/// Mode `paper` runs to the end, and does what docs/design.md's argument predicts: its constraint
/// restricts nothing, so robots that cross drive (almost) through each other — closer than d_safe.
/// (Checked here so that a change that silently made `paper` separate would be noticed.) The
/// roundabout and keeping right are off: they steer the robots round each other, which keeps
/// them apart in any mode (intersection4 in paper mode: 0.227 m with both; 0.210 m with keeping
/// right alone since the turning curvature, 2026-12-25), and would hide what the constraint does
/// not do.
#[test]
fn paper_mode_runs_and_fails_to_separate() {
    for name in ["crossing2.toml", "intersection4.toml"] {
        let mut s = shipped(name);
        s.controller.collision = CollisionMode::Paper;
        s.controller.roundabout = false;
        s.controller.pass_range = 0.0;
        let sum = ReferenceLoop::new(&s).run();
        println!("{}", sum.table());
        assert_eq!(
            sum.arrived, sum.agents,
            "{name}: paper mode still drives everyone to the goal"
        );
        assert!(
            sum.collisions > 0 && sum.min_distance < s.d_safe,
            "{name}: {}",
            sum.table()
        );
    }
}

/// This crate's directory, read when the test runs (see `fleet_tests::repo` for why not `env!`).
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}
