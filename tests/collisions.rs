//! Counterfactuals that do not put one cube inside another or inside a finger: on collected
//! push2 and picklift4 (`line`) data, with the default redraws no swapped cube of any
//! counterfactual row (in `obs` or `next_obs`) is closer than the cube's edge to another cube
//! or reaches (its inscribed sphere) into a finger box of the row's gripper, while without
//! redraws (the paper's independent swaps) some are; the plan is the same for the same seed.

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::Float32Type;
use caiac_integration_tests::*;
use caiac_pipeline::data::table::{Manifest, read_table};
use caiac_schemas::EnvSpec;
use std::path::Path;

/// Whether a cube centred at `p` (inscribed radius `edge / 2`) reaches into a finger box of the
/// gripper whose observation slice (grip position, finger coordinates) is `agent`.
fn in_finger(p: &[f32], agent: &[f32], edge: f32) -> bool {
    let half = caiac_pipeline::sim::scene::FINGER_HALF.map(|h| h as f32);
    [(1.0f32, agent[3]), (-1.0, agent[4])].iter().any(|&(side, q)| {
        let centre = [agent[0], agent[1] + side * (q + half[1]), agent[2]];
        let d2: f32 = (0..3).map(|k| ((p[k] - centre[k]).abs() - half[k]).max(0.0).powi(2)).sum();
        d2 < (edge / 2.0) * (edge / 2.0)
    })
}

/// Counterfactual rows where a swapped cube's centre is closer than `edge` to another cube's
/// or the cube reaches into a finger.
fn interpenetrating_rows(spec: &EnvSpec, cf: &Path, edge: f32) -> usize {
    let agent = spec.agent().obs.start..spec.agent().obs.start + 5;
    let (_, batches) = read_table(cf).unwrap();
    let objects: Vec<(String, std::ops::Range<usize>)> =
        spec.objects().map(|e| (e.name.clone(), e.obs.start..e.obs.start + 3)).collect();
    let mut bad = 0;
    for b in &batches {
        let swapped = b.column_by_name("swapped_entities").unwrap().as_list::<i32>();
        let rows = |col: &str, b: &RecordBatch| -> Vec<f32> {
            b.column_by_name(col).unwrap().as_fixed_size_list().values().as_primitive::<Float32Type>().values().to_vec()
        };
        let (obs, next) = (rows("obs", b), rows("next_obs", b));
        for r in 0..b.num_rows() {
            let names = swapped.value(r);
            let names = names.as_string::<i32>();
            let swapped: Vec<usize> =
                (0..names.len()).map(|k| objects.iter().position(|(n, _)| n == names.value(k)).unwrap()).collect();
            let collides = [&obs, &next].iter().any(|v| {
                let row = &v[r * spec.obs_dim..(r + 1) * spec.obs_dim];
                swapped.iter().any(|&e| {
                    in_finger(&row[objects[e].1.clone()], &row[agent.clone()], edge)
                        || (0..objects.len()).filter(|&o| o != e).any(|o| {
                            let (a, c) = (&row[objects[e].1.clone()], &row[objects[o].1.clone()]);
                            let d2: f32 = a.iter().zip(c).map(|(x, y)| (x - y).powi(2)).sum();
                            d2 < edge * edge
                        })
                })
            });
            bad += collides as usize;
        }
    }
    bad
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn pipeline(env: &str, dir: &Path, episodes: &str, init: &[&str]) {
    let mut collect = vec!["collect", "--env", env, "--episodes", episodes, "--expert-fraction", "0.5", "--seed", "3"];
    collect.extend_from_slice(init);
    let t = dir.join("transitions");
    collect.extend(["--out", s(&t)]);
    assert_eq!(caiac(&collect), 0);
    let m = dir.join("model");
    assert_eq!(
        caiac(&["train-model", "--env", env, "--data", s(&t), "--out", s(&m), "--steps", "400", "--eval-every", "200"]),
        0
    );
    assert_eq!(
        caiac(&[
            "score",
            "--env",
            env,
            "--model",
            s(&m),
            "--data",
            s(&t),
            "--out",
            s(&dir.join("influence")),
            "--actions",
            "16"
        ]),
        0
    );
}

fn augment(env: &str, dir: &Path, out: &Path, redraws: &str) {
    let (t, i) = (dir.join("transitions"), dir.join("influence"));
    assert_eq!(
        caiac(&[
            "augment",
            "--env",
            env,
            "--data",
            s(&t),
            "--influence",
            s(&i),
            "--out",
            s(out),
            "--max-redraws",
            redraws
        ]),
        0
    );
}

#[test]
fn redrawn_counterfactuals_never_interpenetrate() {
    let edge = (2.0 * caiac_pipeline::sim::scene::CUBE_HALF) as f32;
    let root = process_tempdir("caiac-collisions-");
    for (env, episodes, init) in [("push2", "60", vec![]), ("picklift4", "120", vec!["--init", "line"])] {
        let spec = EnvSpec::builtin(env).unwrap();
        let dir = root.join(env);
        pipeline(env, &dir, episodes, &init);
        let (paper, ours, again) = (dir.join("paper"), dir.join("ours"), dir.join("again"));
        augment(env, &dir, &paper, "0");
        augment(env, &dir, &ours, "3");
        augment(env, &dir, &again, "3");
        let before = interpenetrating_rows(&spec, &paper.join("counterfactuals"), edge);
        let after = interpenetrating_rows(&spec, &ours.join("counterfactuals"), edge);
        let rows = |d: &Path| Manifest::load(&d.join("counterfactuals")).unwrap().rows;
        assert!(before > 0, "{env}: independent swaps put cubes inside each other on this data");
        assert_eq!(after, 0, "{env}: {after} of {} rows interpenetrate after redraws", rows(&ours));
        // At most 10% fewer counterfactual rows than without redraws.
        assert!(rows(&ours) as f64 >= 0.9 * rows(&paper) as f64, "{env}: {} vs {}", rows(&ours), rows(&paper));
        let hash = |d: &Path| Manifest::load(&d.join("swap_plan")).unwrap().content_hash();
        assert_eq!(hash(&ours), hash(&again), "{env}: the same seed gives the same plan");
        let stats = Manifest::load(&ours.join("swap_plan")).unwrap().stats;
        let redrawn: u64 =
            stats["entities"].as_array().unwrap().iter().map(|e| e["collisions_redrawn"].as_u64().unwrap()).sum();
        assert!(redrawn > 0, "{env}: redraws are counted");
    }
}

/// `(episode, t, copy)` and `replay_error` of every counterfactual row.
fn replay_errors(cf: &Path) -> Vec<((u64, u32, u32), f32)> {
    use arrow::datatypes::{UInt32Type, UInt64Type};
    let (_, batches) = read_table(cf).unwrap();
    let mut out = Vec::new();
    for b in &batches {
        let col = |n: &str| b.column_by_name(n).unwrap_or_else(|| panic!("column `{n}`"));
        let (ep, t, copy) = (
            col("episode").as_primitive::<UInt64Type>(),
            col("t").as_primitive::<UInt32Type>(),
            col("copy").as_primitive::<UInt32Type>(),
        );
        let err = col("replay_error").as_primitive::<Float32Type>();
        let per = col("entity_replay_error").as_fixed_size_list();
        for r in 0..b.num_rows() {
            let ents = per.value(r);
            let worst = ents.as_primitive::<Float32Type>().values().iter().copied().fold(0f32, f32::max);
            assert_eq!(worst, err.value(r), "replay_error is the largest entity_replay_error");
            out.push(((ep.value(r), t.value(r), copy.value(r)), err.value(r)));
        }
    }
    out
}

/// Exact replay (docs/METHOD.md section 5): real windows replay with error 0, counterfactuals
/// that put a cube inside another do not, and `--max-replay-error` drops exactly the windows
/// above it.
#[test]
fn replay_error_is_zero_for_real_windows_and_the_filter_drops_exactly_those_above() {
    let edge = (2.0 * caiac_pipeline::sim::scene::CUBE_HALF) as f32;
    let env = "push2";
    let spec = EnvSpec::builtin(env).unwrap();
    let dir = process_tempdir("caiac-replay-");
    pipeline(env, &dir, "40", &[]);
    // `ours` is the job directory itself, so that `validate --dir` finds both tables.
    let (paper, ours, filtered) = (dir.join("paper"), dir.clone(), dir.join("filtered"));
    augment(env, &dir, &paper, "0");
    augment(env, &dir, &ours, "3");

    // Swaps that put one cube inside another are pushed apart by the first step.
    let colliding = interpenetrating_rows(&spec, &paper.join("counterfactuals"), edge);
    assert!(colliding > 0);
    let paper_errors = replay_errors(&paper.join("counterfactuals"));
    let above = paper_errors.iter().filter(|(_, e)| *e > 1e-3).count();
    assert!(above >= colliding / 2, "{above} rows above 1 mm, {colliding} interpenetrating rows");

    // The filter keeps exactly the windows at or below the threshold (the plan is the same).
    let max = 1e-3f32;
    let (t, i) = (dir.join("transitions"), dir.join("influence"));
    let args = ["augment", "--env", env, "--data", s(&t), "--influence", s(&i), "--out", s(&filtered)];
    assert_eq!(caiac(&[&args[..], &["--max-replay-error", "0.001"]].concat()), 0);
    let all = replay_errors(&ours.join("counterfactuals"));
    let kept: Vec<_> = replay_errors(&filtered.join("counterfactuals")).into_iter().map(|(k, _)| k).collect();
    let expected: Vec<_> = all.iter().filter(|(_, e)| *e <= max).map(|(k, _)| *k).collect();
    assert!(expected.len() < all.len(), "some windows of this data replay with an error above 1 mm");
    assert_eq!(kept, expected);
    let stats = Manifest::load(&filtered.join("counterfactuals")).unwrap().stats;
    assert_eq!(stats["replay"]["dropped_windows"].as_u64().unwrap() as usize, all.len() - expected.len());
    assert_eq!(stats["windows"].as_u64().unwrap() as usize, expected.len());

    // Real windows replay with error 0; the validation reports the shares per method.
    let v = ["validate", "--env", env, "--dir", s(&dir), "--sample", "60", "--rollouts", "4"];
    assert_eq!(caiac(&v), 0);
    let methods = Manifest::load(&dir.join("validation")).unwrap().stats["methods"].clone();
    let real = methods.as_array().unwrap().iter().find(|m| m["method"] == "real").unwrap().clone();
    assert_eq!(real["replay_median"].as_f64(), Some(0.0), "{real}");
    assert_eq!(real["replay_above_1mm"].as_f64(), Some(0.0), "{real}");
    let random = methods.as_array().unwrap().iter().find(|m| m["method"] == "random_swap").unwrap().clone();
    assert!(random["replay_above_1mm"].as_f64().unwrap() > 0.0, "{random}");
}
