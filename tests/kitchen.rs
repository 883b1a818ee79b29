//! The Franka-Kitchen simulator (pipeline/sim/src/kitchen.rs) against FrankaKitchen-v1 itself:
//! tests/fixtures/kitchen_steps.json holds 40 steps of Gymnasium-Robotics' own Python
//! environment (recorded by tests/fixtures/record_kitchen_steps.py, noise off), and our step
//! must reproduce them from the same reset and actions.

use caiac_integration_tests::root;
use caiac_pipeline::sim::kitchen::{KITCHEN_OBS_DIM, KitchenEnv, KitchenModel, default_assets_dir};

struct Recorded {
    dt: f64,
    actions: Vec<Vec<f32>>,
    observations: Vec<Vec<f64>>,
}

fn recorded() -> Recorded {
    let text = std::fs::read_to_string(root().join("tests/fixtures/kitchen_steps.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let rows = |k: &str| -> Vec<Vec<f64>> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect())
            .collect()
    };
    Recorded {
        dt: v["dt"].as_f64().unwrap(),
        actions: rows("actions").into_iter().map(|a| a.into_iter().map(|x| x as f32).collect()).collect(),
        observations: rows("observations"),
    }
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

#[test]
fn kitchen_steps_match_gymnasium_robotics() {
    let model = KitchenModel::load(&default_assets_dir()).unwrap();
    let rec = recorded();
    assert!((model.dt() - rec.dt).abs() < 1e-12, "dt {} vs {}", model.dt(), rec.dt);
    let mut env = KitchenEnv::new(&model);
    let first = env.reset();
    assert_eq!(first.len(), KITCHEN_OBS_DIM);
    assert!(max_diff(&first, &rec.observations[0]) < 1e-12, "reset state");
    // The actions were recorded as float64; ours are float32 actions, so the targets differ
    // by float32 rounding (measured: at most 4.7e-8 over the 40 steps).
    let mut worst: f64 = 0.0;
    for (t, a) in rec.actions.iter().enumerate() {
        let obs = env.step(a);
        let d = max_diff(&obs, &rec.observations[t + 1]);
        worst = worst.max(d);
        assert!(d < 1e-6, "step {t}: our observation differs by {d:e} from FrankaKitchen-v1's");
    }
    eprintln!("max |ours - FrankaKitchen-v1| over 40 steps: {worst:e}");
}

#[test]
fn restoring_an_observation_continues_the_episode() {
    let model = KitchenModel::load(&default_assets_dir()).unwrap();
    let rec = recorded();
    let mut env = KitchenEnv::new(&model);
    // From each recorded observation alone, the recorded action gives the next observation, up
    // to the constraint solver's warm start, which a restore cannot carry.
    let mut worst: f64 = 0.0;
    for (t, a) in rec.actions.iter().enumerate() {
        env.restore_observation(&rec.observations[t]);
        assert!(max_diff(&env.observation(), &rec.observations[t]) < 1e-12, "restore reproduces the observation");
        let obs = env.step(a);
        worst = worst.max(max_diff(&obs, &rec.observations[t + 1]));
    }
    eprintln!("max one-step error after a restore: {worst:e}");
    assert!(worst < 1e-6, "one step after a restore differs by {worst:e}");
}

/// The joint positions of a 59-dim observation (what D4RL's 30 kept dims hold).
fn positions(obs: &[f64]) -> Vec<f64> {
    obs[..9].iter().chain(&obs[18..39]).copied().collect()
}

#[test]
fn restoring_d4rl_positions_with_finite_difference_velocities_is_approximate() {
    let model = KitchenModel::load(&default_assets_dir()).unwrap();
    let rec = recorded();
    let mut env = KitchenEnv::new(&model);
    let (mut worst_pos, mut worst_zero): (f64, f64) = (0.0, 0.0);
    for t in 1..rec.actions.len() {
        let q = positions(&rec.observations[t]);
        let want = positions(&rec.observations[t + 1]);
        env.restore_positions(&q, Some(&positions(&rec.observations[t - 1])));
        worst_pos = worst_pos.max(max_diff(&positions(&env.step(&rec.actions[t])), &want));
        env.restore_positions(&q, None);
        worst_zero = worst_zero.max(max_diff(&positions(&env.step(&rec.actions[t])), &want));
    }
    eprintln!(
        "max one-step joint position error after a D4RL restore: {worst_pos:e} (finite differences), {worst_zero:e} (zero velocities)"
    );
    // Velocities from positions are an estimate: the error is bounded, not zero.
    assert!(worst_pos < 0.05, "{worst_pos}");
}

#[test]
fn missing_assets_say_how_to_get_them() {
    let err = KitchenModel::load(std::path::Path::new("/nonexistent/kitchen")).err().unwrap().to_string();
    assert!(err.contains("kitchen_env_model.xml is missing") && err.contains("scripts/setup.sh"), "{err}");
}

#[test]
fn each_scripted_controller_completes_its_task_from_the_reset_state() {
    use caiac_pipeline::sim::kitchen::{TASK_THRESHOLD, task_goal};
    use caiac_pipeline::sim::kitchen_expert::{KitchenExpert, KitchenTask};
    let model = KitchenModel::load(&default_assets_dir()).unwrap();
    let mut env = KitchenEnv::new(&model);
    // Each task's joints in the 59-dim observation (robot qpos 9, qvel 9, then object qpos).
    let joints = |t: KitchenTask| -> std::ops::Range<usize> {
        match t {
            KitchenTask::LightSwitch => 26..28,
            KitchenTask::SlideCabinet => 28..29,
            KitchenTask::Microwave => 31..32,
            KitchenTask::Kettle => 32..39,
        }
    };
    for task in KitchenTask::ALL {
        env.reset();
        let mut expert = KitchenExpert::new(&env, &[task]).unwrap();
        let goal = task_goal(task.name()).unwrap();
        let mut first = None;
        for t in 0..150 {
            let obs = env.step(&expert.act(&env));
            let d: f64 = obs[joints(task)].iter().zip(goal).map(|(q, g)| (q - g).powi(2)).sum::<f64>().sqrt();
            if d < TASK_THRESHOLD {
                first = Some(t);
                break;
            }
        }
        eprintln!("{}: complete at step {first:?}", task.name());
        assert!(first.is_some(), "the {} controller did not complete its task in 150 steps", task.name());
    }
}

#[test]
fn a_kitchen_job_collects_scores_against_the_oracle_and_replays_in_the_kitchen_model() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("kitchen");
    let demo = std::fs::read_to_string(root().join("jobs/kitchen-demo.toml")).unwrap();
    // Without its policies (tests/minari.rs trains and evaluates skill models on a small job).
    let demo = demo.split("\n[policy]").next().unwrap();
    let text = demo
        .replace("dir = \"out/kitchen-demo\"", &format!("dir = \"{}\"", dir.display()))
        .replace("episodes = 200", "episodes = 12")
        .replace("steps = 10000", "steps = 200")
        .replace("eval_every = 1000", "eval_every = 100")
        .replace("sample = 2000", "sample = 120")
        .replace("actions = 64", "actions = 8")
        .replace("window = 10", "window = 3")
        .replace("sample = 100", "sample = 8")
        .replace("rollouts = 50", "rollouts = 4");
    let job = tmp.path().join("kitchen.toml");
    std::fs::write(&job, text).unwrap();
    assert_eq!(caiac_integration_tests::caiac(&["run", job.to_str().unwrap()]), 0);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    // The policy stages are not in the job; every other stage runs in the kitchen model.
    assert!(summary.get("left_out").and_then(|v| v.as_array()).is_none_or(|l| l.is_empty()), "{summary}");
    use caiac_pipeline::data::table::Manifest;
    let transitions = Manifest::load(&dir.join("transitions")).unwrap();
    // 6 random episodes of 280 steps, 6 scripted ones that end early only if all four tasks
    // are done; the scripted ones complete tasks.
    assert!(transitions.rows > 6 * 280 && transitions.rows <= 12 * 280, "{}", transitions.rows);
    let completed = &transitions.stats["tasks_completed"];
    let by_experts: u64 = ["microwave", "kettle", "light switch", "slide cabinet"]
        .iter()
        .map(|t| completed[t]["expert_episodes"].as_u64().unwrap())
        .sum();
    assert!(by_experts >= 6, "{completed}");
    // Validation ran in the kitchen model: three methods per sampled window.
    let validation = Manifest::load(&dir.join("validation")).unwrap();
    assert_eq!(validation.rows, 3 * 8);
    // The oracle ran in the kitchen model: the agent is always influenced, the bottom right
    // burner never (no script reaches it, and random actions from the reset state do not).
    let oracle = Manifest::load(&dir.join("oracle")).unwrap();
    assert_eq!(oracle.stats["influenced_fraction.agent"], 1.0);
    assert_eq!(oracle.stats["influenced_fraction.br_burner"], 0.0);
    // Counterfactual windows were replayed in the kitchen model.
    let (_, cf) = caiac_pipeline::data::table::read_table(&dir.join("counterfactuals")).unwrap();
    assert!(cf.iter().map(|b| b.num_rows()).sum::<usize>() > 0);
    assert!(cf[0].column_by_name("replay_error").is_some());
}
