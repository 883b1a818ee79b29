//! Tests of the `sim` module (they need `libmujoco` at run time).

use super::env::{GRIP_Z_MIN, LIFT_HEIGHT, LINE_X_OPTIONS, SUCCESS_THRESHOLD, lane_y, lift_target};
use super::scene::{CUBE_HALF, TABLE_Z, WORKSPACE_HALF};
use super::*;
use crate::rng::Rng;

fn env_for(model: &mujoco_rs::prelude::MjModel, task: TaskSpec) -> FetchEnv<'_> {
    FetchEnv::new(model, task).expect("env")
}

#[test]
fn layout_and_dimensions() {
    for n in [2, 4] {
        let model = load_model(n).unwrap();
        assert_eq!(model.nq() as usize, 5 + 7 * n);
        assert_eq!(model.nv() as usize, 5 + 6 * n);
        assert_eq!(model.nmocap(), 0, "no mocap body: the grip is dynamic");
        let mut env = env_for(&model, TaskSpec::push().with_cubes(n));
        let (obs, goal) = env.reset(&mut Rng::seed_from_u64(1), InitMode::Uniform);
        assert_eq!(obs.len(), 10 + 12 * n);
        assert_eq!(obs_dim(n), obs.len());
        assert_eq!(goal.len(), 3 * n);
        assert_eq!(env.achieved_goal().len(), 3 * n);
        // Cube positions in the observation match qpos and the achieved goal.
        let ag = env.achieved_goal();
        for i in 0..n {
            for k in 0..3 {
                assert_eq!(obs[10 + 12 * i + k], ag[3 * i + k]);
                assert_eq!(obs[10 + 12 * i + k] as f64, env.data().qpos()[5 + 7 * i + k] as f32 as f64);
            }
        }
    }
}

#[test]
fn quat_to_euler_conventions() {
    let e = quat_to_euler([1.0, 0.0, 0.0, 0.0]);
    assert!(e.iter().all(|v| v.abs() < 1e-12));
    let a: f64 = 0.3;
    let (c, s) = ((a / 2.0).cos(), (a / 2.0).sin());
    let ex = quat_to_euler([c, s, 0.0, 0.0]);
    let ey = quat_to_euler([c, 0.0, s, 0.0]);
    let ez = quat_to_euler([c, 0.0, 0.0, s]);
    assert!((ex[0] - a).abs() < 1e-12 && ex[1].abs() < 1e-12 && ex[2].abs() < 1e-12);
    assert!((ey[1] - a).abs() < 1e-12 && ey[0].abs() < 1e-12 && ey[2].abs() < 1e-12);
    assert!((ez[2] - a).abs() < 1e-12 && ez[0].abs() < 1e-12 && ez[1].abs() < 1e-12);
}

#[test]
fn reset_sampling_respects_constraints() {
    let model = load_model(4).unwrap();
    let mut env = env_for(&model, TaskSpec::picklift());
    let mut targets = [0usize; 4];
    let mut mixed_x = 0;
    for ep in 0..50 {
        for init in [InitMode::Line, InitMode::Independent, InitMode::Uniform] {
            let mut rng = Rng::for_episode(3, ep);
            let (_, goal) = env.reset(&mut rng, init);
            let ag = env.achieved_goal();
            let xs: Vec<f32> = (0..4).map(|i| ag[3 * i]).collect();
            let target = lift_target(&goal);
            targets[target] += 1;
            for i in 0..4 {
                let p = &ag[3 * i..3 * i + 3];
                assert!(p[0].abs() <= WORKSPACE_HALF as f32 + 1e-6);
                assert!(p[1].abs() <= WORKSPACE_HALF as f32 + 1e-6);
                assert!((p[2] - (TABLE_Z + CUBE_HALF) as f32).abs() < 1e-6);
                for j in 0..i {
                    let q = &ag[3 * j..3 * j + 3];
                    let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                    assert!(d >= 0.07 - 1e-6, "cubes {i},{j} too close: {d}");
                }
                if i != target {
                    // Non-target goals are the initial positions.
                    assert_eq!(&goal[3 * i..3 * i + 3], p);
                }
                if init != InitMode::Uniform {
                    // Line and Independent: cube i in its lane, at one of the line's x positions.
                    assert_eq!(p[1], lane_y(i, 4) as f32, "cube {i} in its lane");
                    assert!(LINE_X_OPTIONS.iter().any(|&x| x as f32 == p[0]), "x {} is a line position", p[0]);
                }
            }
            let lift = goal[3 * target + 2] - (TABLE_Z + CUBE_HALF) as f32;
            assert!((lift - LIFT_HEIGHT as f32).abs() < 1e-6, "lift height {lift}: the reference's 0.2 m above rest");
            if init == InitMode::Line {
                assert!(xs.iter().all(|&x| x == xs[0]), "line shares x");
            }
            if init == InitMode::Independent && xs.iter().any(|&x| x != xs[0]) {
                mixed_x += 1;
            }
        }
    }
    assert!(targets.iter().all(|&n| n > 15), "every cube is a target sometimes: {targets:?}");
    assert!(mixed_x > 40, "independent x positions differ in most episodes: {mixed_x}/50");
}

#[test]
fn push_goals_are_reachable_and_unsolved_at_start() {
    let model = load_model(2).unwrap();
    let mut env = env_for(&model, TaskSpec::push());
    for ep in 0..100 {
        let (_, goal) = env.reset(&mut Rng::for_episode(5, ep), InitMode::Uniform);
        assert!(!env.is_success());
        assert_eq!(env.reward(), -1.0);
        for i in 0..2 {
            assert!((goal[3 * i + 2] - (TABLE_Z + CUBE_HALF) as f32).abs() < 1e-6);
        }
    }
}

#[test]
fn episodes_are_determined_by_seed() {
    let model = load_model(2).unwrap();
    let mut env = env_for(&model, TaskSpec::push());
    let record = |env: &mut FetchEnv<'_>, policy: &mut dyn Policy, idx: u64| {
        let mut out = Vec::new();
        run_episode(env, policy, InitMode::Uniform, 77, idx, |t| out.extend_from_slice(&t.next_obs));
        out
    };
    let a = record(&mut env, &mut RandomPolicy, 3);
    let _ = record(&mut env, &mut RandomPolicy, 4); // interleave another episode
    let b = record(&mut env, &mut RandomPolicy, 3);
    assert_eq!(a, b);
    // A fresh environment (as on another thread) reproduces it too.
    let mut env2 = env_for(&model, TaskSpec::push());
    assert_eq!(a, record(&mut env2, &mut RandomPolicy, 3));
    let mut noisy = PushExpert::with_noise(0.2);
    let c = record(&mut env, &mut noisy, 9);
    let d = record(&mut env2, &mut noisy, 9);
    assert_eq!(c, d);
    assert_ne!(a, record(&mut env, &mut RandomPolicy, 5));
}

/// Restoring a state and applying the same action reproduces the next observation, for many
/// states visited by random and expert rollouts in both tasks.
#[test]
fn restore_and_replay_reproduces_next_obs() {
    for (task, init) in [(TaskSpec::push(), InitMode::Uniform), (TaskSpec::picklift(), InitMode::Line)] {
        let model = load_model(task.n_cubes).unwrap();
        let mut env = env_for(&model, task);
        let mut replay = env_for(&model, task);
        let mut policies: [Box<dyn Policy>; 2] = match task.kind {
            TaskKind::Push => [Box::new(RandomPolicy), Box::new(PushExpert::default())],
            TaskKind::PickLift => [Box::new(RandomPolicy), Box::new(PickLiftExpert::default())],
        };
        let mut max_err = 0.0f32;
        let mut checked = 0;
        for (pi, policy) in policies.iter_mut().enumerate() {
            for ep in 0..6u64 {
                let mut rng = Rng::for_episode(11 + pi as u64, ep);
                let (mut obs, goal) = env.reset(&mut rng, init);
                // The replay env is in an unrelated state before every restore.
                replay.reset(&mut Rng::for_episode(999, ep), init);
                policy.reset();
                for t in 0..task.max_steps {
                    let a = policy.act(&obs, &goal, &mut rng);
                    let state = env.state();
                    obs = env.step(a);
                    if t % 3 == 0 {
                        replay.restore(&state);
                        let o2 = replay.step(a);
                        for (x, y) in obs.iter().zip(&o2) {
                            max_err = max_err.max((x - y).abs());
                        }
                        assert_eq!(env.state(), replay.state(), "state after replayed step");
                        checked += 1;
                        // Keep the replay env diverged for the next check.
                        replay.step([0.3, -0.2, 0.1, 0.5]);
                    }
                }
            }
        }
        assert!(checked > 200);
        assert!(max_err <= 1e-6, "{}: max replay error {max_err}", task.name());
    }
}

#[test]
fn action_clipping_and_grip_bounds() {
    let model = load_model(2).unwrap();
    let mut env = env_for(&model, TaskSpec::push());
    let (obs0, _) = env.reset(&mut Rng::seed_from_u64(2), InitMode::Uniform);
    let obs = env.step([10.0, 0.0, 0.0, 0.0]);
    let moved = obs[0] - obs0[0];
    // The setpoint moves 5 cm (the clipped action); the grip follows it with a lag.
    assert!((0.03..=0.05).contains(&moved), "clipped to 5 cm of setpoint: moved {moved}");
    assert!(obs[5] > 1.0 && obs[6].abs() < 1e-6, "grip velocity {:?}", &obs[5..8]);
    // A zero action holds the setpoint where the grip is: the force-limited actuators brake it
    // within a step and it settles in the next.
    let obs = env.step([0.0, 0.0, 0.0, 0.0]);
    assert!(obs[5..8].iter().all(|v| v.abs() < 0.15), "a zero action brakes the grip: {:?}", &obs[5..8]);
    let obs = env.step([0.0, 0.0, 0.0, 0.0]);
    assert!(obs[5..8].iter().all(|v| v.abs() < 0.02), "and stops it: {:?}", &obs[5..8]);
    for _ in 0..30 {
        env.step([0.0, 0.0, -1.0, 1.0]);
    }
    let obs = env.step([0.0, 0.0, -1.0, 1.0]);
    assert!((obs[2] as f64 - GRIP_Z_MIN).abs() < 1e-4, "grip clamped above table: {}", obs[2]);
    assert!(obs[5..8].iter().all(|v| v.abs() < 1e-3), "at rest: {:?}", &obs[5..8]);
    // Push keeps the fingers closed whatever the command.
    assert!(obs[3].abs() < 1e-3 && obs[4].abs() < 1e-3);
}

#[test]
fn experts_solve_most_episodes() {
    let cases = [
        (TaskSpec::push(), InitMode::Uniform),
        (TaskSpec::picklift(), InitMode::Line),
        (TaskSpec::picklift(), InitMode::Independent),
    ];
    for (task, init) in cases {
        let model = load_model(task.n_cubes).unwrap();
        let mut env = env_for(&model, task);
        let mut policy: Box<dyn Policy> = match task.kind {
            TaskKind::Push => Box::new(PushExpert::default()),
            TaskKind::PickLift => Box::new(PickLiftExpert::default()),
        };
        let n = 30;
        let ok = (0..n).filter(|&ep| run_episode(&mut env, policy.as_mut(), init, 2024, ep, |_| {}).success).count();
        assert!(ok * 10 >= n as usize * 8, "{} {init:?}: {ok}/{n}", task.name());
    }
}

#[test]
fn picklift_expert_lifts_without_disturbing_others() {
    let model = load_model(4).unwrap();
    let mut env = env_for(&model, TaskSpec::picklift());
    let mut expert = PickLiftExpert::default();
    let mut lifted = std::collections::BTreeSet::new();
    for ep in 0..8 {
        run_episode(&mut env, &mut expert, InitMode::Line, 8, ep, |_| {});
        let ag = env.achieved_goal();
        let g = env.desired_goal();
        let target = lift_target(&g);
        if !env.is_success() {
            continue;
        }
        lifted.insert(target);
        assert!(ag[3 * target + 2] > (TABLE_Z + 0.09) as f32, "cube {target} lifted: z={}", ag[3 * target + 2]);
        for i in 0..4 {
            let d: f32 = (0..3).map(|k| (ag[3 * i + k] - g[3 * i + k]).powi(2)).sum::<f32>().sqrt();
            assert!((d as f64) < SUCCESS_THRESHOLD, "cube {i} off by {d}");
        }
    }
    assert!(lifted.len() >= 2, "the expert lifts whichever cube the goal names: {lifted:?}");
}

#[test]
fn pinched_cube_lifts_by_friction_alone() {
    // No code writes forces: the expert's grasp carries the cube by the pads' friction.
    let model = load_model(4).unwrap();
    let mut env = env_for(&model, TaskSpec::picklift());
    let mut expert = PickLiftExpert::default();
    run_episode(&mut env, &mut expert, InitMode::Line, 8, 0, |_| {});
    let target = lift_target(&env.desired_goal());
    assert!(env.achieved_goal()[3 * target + 2] > (TABLE_Z + 0.09) as f32, "lifted: {:?}", env.achieved_goal());
    assert!(env.data().xfrc_applied().iter().all(|w| w.iter().all(|&f| f == 0.0)), "no external forces");
    // Opening the fingers drops it.
    for _ in 0..15 {
        env.step([0.0, 0.0, 0.0, 1.0]);
    }
    assert!(env.achieved_goal()[3 * target + 2] < (TABLE_Z + CUBE_HALF + 0.01) as f32, "dropped when released");
}

#[test]
fn a_spec_written_for_another_scene_revision_is_refused_with_what_to_change() {
    let text = include_str!("../../../schemas/envs/picklift4.toml");
    let current = caiac_schemas::EnvSpec::from_toml(text, "picklift4.toml").unwrap();
    assert!(task_for_spec(&current).is_ok());
    for old in [text.replace("scene_version = 2\n", ""), text.replace("scene_version = 2", "scene_version = 1")] {
        let spec = caiac_schemas::EnvSpec::from_toml(&old, "old.toml").unwrap();
        assert_ne!(spec.content_hash(), current.content_hash(), "tables of the old physics carry another hash");
        let msg = task_for_spec(&spec).unwrap_err().to_string();
        assert!(msg.contains("scene_version") && msg.contains("collect the tables again"), "{msg}");
    }
}
