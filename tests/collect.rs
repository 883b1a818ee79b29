//! Collection in MuJoCo and the oracle, end to end through the `caiac` command and the
//! library: determinism across thread counts, restore-and-replay of table rows, expert
//! success, `line` vs `independent` initialisation, observation layout against the env spec,
//! and the oracle's ground truth on clear cases.

use arrow::array::{AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, Float64Type, UInt32Type, UInt64Type};
use caiac_integration_tests::*;
use caiac_pipeline::data::table::read_table;
use caiac_pipeline::sim::{self, FetchEnv, InitMode, SimState};
use caiac_pipeline::stages::collect::{self, CollectConfig};
use caiac_schemas::{EnvSpec, TransitionsLayout};
use std::path::Path;

fn config(episodes: u64, fraction: f64, seed: u64, out: &Path) -> CollectConfig {
    CollectConfig {
        episodes,
        expert_fraction: fraction,
        expert_noise: 0.1,
        seed,
        init: None,
        demos: Vec::new(),
        out: out.to_path_buf(),
        rows_per_file: 1000,
        rows_per_group: 300,
        progress: false,
        partition: None,
    }
}

fn concat(batches: &[RecordBatch]) -> RecordBatch {
    arrow::compute::concat_batches(&batches[0].schema(), batches).unwrap()
}

fn f32_row(b: &RecordBatch, col: &str, i: usize) -> Vec<f32> {
    b.column_by_name(col).unwrap().as_fixed_size_list().value(i).as_primitive::<Float32Type>().values().to_vec()
}

fn f64_row(b: &RecordBatch, col: &str, i: usize) -> Vec<f64> {
    b.column_by_name(col).unwrap().as_fixed_size_list().value(i).as_primitive::<Float64Type>().values().to_vec()
}

#[test]
fn output_is_identical_for_any_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let spec = EnvSpec::builtin("push2").unwrap();
    let mut hashes = Vec::new();
    for threads in [1, 2, 3] {
        let out = dir.path().join(format!("t{threads}"));
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let (m, _) = pool.install(|| collect::run(&spec, &config(12, 0.3, 5, &out))).unwrap();
        assert_eq!(m.rows, 1200);
        hashes.push(m.content_hash());
    }
    assert_eq!(hashes[0], hashes[1]);
    assert_eq!(hashes[0], hashes[2]);
    // A different seed gives different data.
    let (other, _) = collect::run(&spec, &config(12, 0.3, 6, &dir.path().join("s6"))).unwrap();
    assert_ne!(other.content_hash(), hashes[0]);
}

#[test]
fn partitioned_collection_writes_the_unpartitioned_table() {
    let dir = tempfile::tempdir().unwrap();
    let spec = EnvSpec::builtin("push2").unwrap();
    // 270 episodes: past one parallel chunk (256), 27 files of 10 episodes, row groups of 3;
    // 4 partitions whose shares align with neither.
    let whole = dir.path().join("whole");
    collect::run(&spec, &config(270, 0.3, 5, &whole)).unwrap();
    let out = dir.path().join("parts");
    let staging = dir.path().join(".parts.partial");
    for (k, i) in [2, 0, 3, 1].into_iter().enumerate() {
        let (table, s) = collect::run_partition(&spec, &config(270, 0.3, 5, &out), (i, 4)).unwrap();
        let range = caiac_pipeline::data::partition::partition_range(270, i, 4);
        assert!(s.transitions >= range.len() as u64 * 100, "partition {i} collected its share");
        assert_eq!(table.is_some(), k == 3, "only the partition that completes the set writes the table");
        assert_eq!(out.exists(), k == 3);
    }
    assert!(dir_files(&out) == dir_files(&whole), "partitioned and unpartitioned tables are identical");
    assert!(!staging.exists(), "the staged shares are removed once assembled");
    // Shares of a different run (another seed) are not assembled with this run's.
    let other = dir.path().join("other");
    collect::run_partition(&spec, &config(270, 0.3, 5, &other), (0, 2)).unwrap();
    let (table, _) = collect::run_partition(&spec, &config(270, 0.3, 6, &other), (1, 2)).unwrap();
    assert!(table.is_none() && !other.exists());
}

#[test]
fn table_rows_replay_in_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("push2").unwrap();
    let (m, _) = collect::run(&spec, &config(10, 0.5, 3, &out)).unwrap();
    let (_, batches) = read_table(&out).unwrap();
    let b = concat(&batches);
    assert_eq!(b.num_rows() as u64, m.rows);
    assert_eq!(TransitionsLayout::from_schema(&b.schema()).unwrap(), TransitionsLayout::for_spec(&spec, true));
    let task = caiac_pipeline::sim::task_for_spec(&spec).unwrap();
    let model = sim::load_model(task.n_cubes).unwrap();
    let mut env = FetchEnv::new(&model, task).unwrap();
    let mut max_err = 0.0f32;
    let mut max_state_err = 0.0f64;
    // Every 7th row: restore qpos/qvel, check the observation, apply the action.
    for i in (0..b.num_rows()).step_by(7) {
        let state = SimState { qpos: f64_row(&b, "qpos", i), qvel: f64_row(&b, "qvel", i) };
        env.restore(&state);
        assert_eq!(env.observation(), f32_row(&b, "obs", i), "row {i}: the restored state reproduces its observation");
        let a = f32_row(&b, "action", i);
        let next = env.step([a[0], a[1], a[2], a[3]]);
        for (x, y) in next.iter().zip(f32_row(&b, "next_obs", i)) {
            max_err = max_err.max((x - y).abs());
        }
        let s = env.state();
        let want: Vec<f64> = [f64_row(&b, "next_qpos", i), f64_row(&b, "next_qvel", i)].concat();
        for (x, y) in s.qpos.iter().chain(&s.qvel).zip(&want) {
            max_state_err = max_state_err.max((x - y).abs());
        }
    }
    assert!(max_err <= 1e-6, "next_obs replay error {max_err}");
    assert!(max_state_err <= 1e-6, "next qpos/qvel replay error {max_state_err}");
}

#[test]
fn observation_layout_matches_the_spec() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("picklift4").unwrap();
    collect::run(&spec, &config(3, 0.5, 1, &out)).unwrap();
    let b = concat(&read_table(&out).unwrap().1);
    for i in (0..b.num_rows()).step_by(11) {
        let obs = f32_row(&b, "obs", i);
        let qpos = f64_row(&b, "qpos", i);
        let qvel = f64_row(&b, "qvel", i);
        for e in &spec.entities {
            let q = e.qpos.unwrap();
            let v = e.qvel.unwrap();
            let o = &obs[e.obs.range()];
            if e.agent {
                // grip position and finger qpos, then grip and finger velocities
                let qp: Vec<f32> = qpos[q.range()].iter().map(|&x| x as f32).collect();
                let qv: Vec<f32> = qvel[v.range()].iter().map(|&x| x as f32).collect();
                assert_eq!(o[0..5], qp[..], "row {i}");
                assert_eq!(o[5..10], qv[..], "row {i}");
            } else {
                // cube position = free-joint position, linear velocity = free-joint qvel[0..3]
                for k in 0..3 {
                    assert_eq!(o[k], qpos[q.start + k] as f32, "{} row {i}", e.name);
                    assert_eq!(o[6 + k], qvel[v.start + k] as f32, "{} row {i}", e.name);
                }
            }
        }
        assert_eq!(f32_row(&b, "achieved_goal", i), spec.achieved_goal(&obs));
    }
}

#[test]
fn experts_succeed_and_random_mostly_fails() {
    let dir = tempfile::tempdir().unwrap();
    for (env, episodes) in [("push2", 30u64), ("picklift4", 30)] {
        let spec = EnvSpec::builtin(env).unwrap();
        let mut cfg = config(episodes, 1.0, 21, &dir.path().join(env));
        cfg.expert_noise = 0.0; // the scripted expert itself
        let (_, s) = collect::run(&spec, &cfg).unwrap();
        assert_eq!(s.expert_episodes, episodes);
        assert!(s.expert_successes * 10 >= episodes * 9, "{env}: expert {}/{episodes}", s.expert_successes);
    }
    let spec = EnvSpec::builtin("push2").unwrap();
    let (_, s) = collect::run(&spec, &config(20, 0.0, 21, &dir.path().join("random"))).unwrap();
    assert!(s.random_successes <= 2, "random push {}/20", s.random_successes);
}

#[test]
fn line_mode_aligns_cubes_and_independent_draws_each_cube_from_the_same_positions() {
    let dir = tempfile::tempdir().unwrap();
    let spec = EnvSpec::builtin("picklift4").unwrap();
    let xs_at_start = |init: InitMode, name: &str| -> Vec<Vec<f32>> {
        let mut cfg = config(20, 0.0, 9, &dir.path().join(name));
        cfg.init = Some(init);
        collect::run(&spec, &cfg).unwrap();
        let b = concat(&read_table(&dir.path().join(name)).unwrap().1);
        let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
        (0..b.num_rows())
            .filter(|&i| t.value(i) == 0)
            .map(|i| {
                let ag = f32_row(&b, "achieved_goal", i);
                (0..4).map(|c| ag[3 * c]).collect()
            })
            .collect()
    };
    let line = xs_at_start(InitMode::Line, "line");
    assert_eq!(line.len(), 20);
    assert!(line.iter().all(|xs| xs.iter().all(|&x| x == xs[0])), "line: all cubes share x");
    let independent = xs_at_start(InitMode::Independent, "independent");
    // Four cubes each at one of five x positions line up by chance in 1 of 125 episodes.
    let aligned = independent.iter().filter(|xs| xs.iter().all(|&x| (x - xs[0]).abs() < 1e-3)).count();
    assert!(aligned <= 2, "independent placement rarely lines cubes up: {aligned}/20");
    // The same x positions in both modes: only the combination differs.
    let positions = |v: &[Vec<f32>]| {
        let mut p: Vec<i32> = v.iter().flatten().map(|&x| (x * 1000.0).round() as i32).collect();
        p.sort();
        p.dedup();
        p
    };
    let (pl, pi) = (positions(&line), positions(&independent));
    assert!(pi.iter().all(|x| [-100, -50, 0, 50, 100].contains(x)), "independent x positions {pi:?}");
    assert!(pl.iter().all(|x| pi.contains(x)), "line x positions {pl:?} also occur independently");
}

#[test]
fn oracle_marks_the_agent_always_and_far_cubes_never() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("transitions");
    let oracle_dir = dir.path().join("oracle");
    let d = data.to_str().unwrap();
    assert_eq!(
        caiac(&["collect", "--env", "push2", "--episodes", "8", "--expert-fraction", "0.5", "--seed", "4", "--out", d]),
        0
    );
    assert_eq!(
        caiac(&[
            "oracle",
            "--env",
            "push2",
            "--data",
            d,
            "--sample",
            "200",
            "--actions",
            "16",
            "--out",
            oracle_dir.to_str().unwrap()
        ]),
        0
    );
    let (m, batches) = read_table(&oracle_dir).unwrap();
    assert_eq!(m.rows, 600);
    let o = concat(&batches);
    let t = concat(&read_table(&data).unwrap().1);
    let spec = EnvSpec::builtin("push2").unwrap();
    // Row index of (episode, t) in the transitions table: 100 steps per episode.
    let ep = o.column_by_name("episode").unwrap().as_primitive::<UInt64Type>();
    let step = o.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
    let entity = o.column_by_name("entity").unwrap().as_dictionary::<arrow::datatypes::Int32Type>();
    let names = entity.values().as_string::<i32>();
    let influenced = o.column_by_name("influenced").unwrap().as_boolean();
    let (mut far, mut near_influenced) = (0, 0);
    for r in 0..o.num_rows() {
        let name = names.value(entity.keys().value(r) as usize);
        let row = ep.value(r) as usize * 100 + step.value(r) as usize;
        let obs = f32_row(&t, "obs", row);
        if name == "agent" {
            assert!(influenced.value(r), "agent influenced at row {r}");
            continue;
        }
        let cube = spec.entity(name).unwrap();
        let c = &obs[cube.obs.start..cube.obs.start + 3];
        let dist = ((obs[0] - c[0]).powi(2) + (obs[1] - c[1]).powi(2) + (obs[2] - c[2]).powi(2)).sqrt();
        // Farther than the grip can travel in one step (5 cm per axis) plus cube and finger
        // sizes, and the cube at rest: the actions cannot reach it.
        let speed: f32 = obs[cube.obs.start + 6..cube.obs.start + 9].iter().map(|v| v * v).sum::<f32>().sqrt();
        if dist > 0.25 && speed < 1e-3 {
            far += 1;
            assert!(!influenced.value(r), "{name} at {dist:.3} m from the grip marked influenced (row {r})");
        }
        if dist < 0.04 {
            near_influenced += influenced.value(r) as usize;
        }
    }
    assert!(far > 20, "enough far cases checked: {far}");
    assert!(near_influenced > 0, "cubes touching the grip are influenced");
}
