//! LeRobot datasets in and out: fixtures in LeRobot's v3.0 and v2.1 layouts (written with
//! pyarrow to the documented layout by tests/fixtures/make_lerobot_fixtures.py: the lerobot
//! package pulls torch and is too heavy for the test environment) are ingested frame for frame;
//! a job over a dataset in `lerobot/pusht_keypoints`' layout runs to its report; its export as
//! LeRobot v3.0 loads as LeRobotDataset loads it (Hugging Face datasets, pandas; checked in
//! Python by tests/interop/check_lerobot.py) and ingests back to the same transitions.

use caiac_integration_tests::*;
use caiac_pipeline::data::table::{Manifest, read_table};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The LeRobot fixtures, generated once per test process.
fn lerobot_fixture(name: &str) -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let dir = process_tempdir("caiac-lerobot-fixtures-");
        run_python(&root().join("tests/fixtures/make_lerobot_fixtures.py"), &[dir.to_str().unwrap()]);
        dir
    });
    dir.join(name)
}

/// push2 with its observation split as LeRobot datasets split theirs: the agent's dims in
/// `observation.state`, the cubes' in `observation.environment_state`.
fn split_push2_spec(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join("schemas/envs/push2.toml"))
        .unwrap()
        .replace("name = \"push2\"", "name = \"push2-lerobot\"")
        + "\n[lerobot]\nobservation = [{ feature = \"observation.state\", dim = 10 }, { feature = \"observation.environment_state\", dim = 24 }]\nfps = 25\n";
    let path = dir.join("push2-lerobot.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn ingest(env: &str, raw: &Path, out: &Path) -> i32 {
    caiac(&["ingest", "--env", env, "--input", raw.to_str().unwrap(), "--out", out.to_str().unwrap()])
}

fn check(args: &[&str]) {
    let out = run_python(&root().join("tests/interop/check_lerobot.py"), args);
    assert!(out.contains(&format!("ok {}", args[0])), "{out}");
}

#[test]
fn lerobot_v3_and_v21_datasets_ingest_frame_for_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = split_push2_spec(tmp.path());
    let features = "observation.state,observation.environment_state";
    for fixture in ["push2_v3", "push2_v21"] {
        let raw = lerobot_fixture(fixture);
        let out = tmp.path().join(fixture);
        // v3.0 is detected from meta/info.json; v2.1 is named.
        let code = if fixture == "push2_v3" {
            ingest(spec.to_str().unwrap(), &raw, &out)
        } else {
            let (s, r, o) = (spec.to_str().unwrap(), raw.to_str().unwrap(), out.to_str().unwrap());
            caiac(&["ingest", "--env", s, "--input", r, "--format", "lerobot", "--out", o])
        };
        assert_eq!(code, 0, "{fixture}");
        let m = Manifest::load(&out).unwrap();
        // 28 frames in 3 episodes give 25 transitions; each episode's last frame is done.
        assert_eq!((m.episodes, m.rows), (3, 25), "{fixture}");
        assert_eq!(m.stats["terminal_rows_dropped"], 3, "{fixture}");
        assert_eq!(m.stats["format"], "lerobot");
        check(&["ingest", raw.to_str().unwrap(), out.to_str().unwrap(), features]);
    }
    // Both layouts hold the same frames: the same transitions, bit for bit.
    let (_, a) = read_table(&tmp.path().join("push2_v3")).unwrap();
    let (_, b) = read_table(&tmp.path().join("push2_v21")).unwrap();
    let cols = ["episode", "t", "obs", "action", "next_obs", "reward", "terminated", "truncated", "desired_goal"];
    for c in cols {
        let col = |batches: &[arrow::array::RecordBatch]| -> Vec<arrow::array::ArrayRef> {
            batches.iter().map(|x| x.column_by_name(c).unwrap().clone()).collect()
        };
        let concat = |v: Vec<arrow::array::ArrayRef>| {
            arrow::compute::concat(&v.iter().map(|a| a.as_ref()).collect::<Vec<_>>()).unwrap()
        };
        assert_eq!(concat(col(&a)).to_data(), concat(col(&b)).to_data(), "column {c}");
    }
}

#[test]
fn bad_lerobot_datasets_are_refused_by_name_writing_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = split_push2_spec(tmp.path());
    let cases = [
        ("bad_shape", vec!["features.observation.state", "shape [9]", "expects [10]"]),
        ("bad_missing_column", vec!["file-000.parquet", "`action`", "missing"]),
        ("bad_frames", vec!["episode 1", "frame_index", "expected frames 0, 1, ... in order"]),
        ("bad_length", vec!["episode 0", "12 frames", "length 13"]),
    ];
    for (fixture, wanted) in cases {
        let out = tmp.path().join(fixture);
        let err = ingest_error(spec.to_str().unwrap(), &lerobot_fixture(fixture), &out);
        for w in wanted {
            assert!(err.contains(w), "{fixture}: `{w}` not in: {err}");
        }
        assert!(!out.exists() && no_leftovers(&out), "{fixture}: nothing written");
    }
    // A spec whose features the dataset lacks is told what the dataset has.
    let err = ingest_error("pusht-keypoints", &lerobot_fixture("push2_v3"), &tmp.path().join("wrong-spec"));
    assert!(err.contains("features.observation.state") && err.contains("expects [2]"), "{err}");
}

/// A job over a dataset in lerobot/pusht_keypoints' layout (the built-in `pusht-keypoints`
/// spec), then its export as LeRobot v3.0, loaded as LeRobot loads it, and ingested back.
#[test]
fn a_job_over_a_lerobot_dataset_runs_to_its_report_and_exports_back() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("job");
    let text = format!(
        "name = \"pusht\"\nenv = \"pusht-keypoints\"\ndir = \"{}\"\n\n[ingest]\ninput = \"{}\"\n\n[train]\nsteps = 200\nbatch_size = 64\neval_every = 100\n\n[score]\nactions = 8\nthreshold = 0.8\n\n[augment]\nwindow = 3\ncopies = 1\nswap_prob = 1.0\n",
        dir.display(),
        lerobot_fixture("pusht").display()
    );
    let job = tmp.path().join("job.toml");
    std::fs::write(&job, text).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    // No simulator for PushT: the oracle and validate are left out, the rest runs. (The world
    // model of 200 steps scores the block's CAI at 0.5-1.7; theta 0.8 leaves windows to swap.)
    let left: Vec<&str> =
        summary["left_out"].as_array().unwrap().iter().map(|v| v["stage"].as_str().unwrap()).collect();
    assert_eq!(left, ["oracle", "validate"], "{summary}");
    assert!(summary["augment"]["counterfactual_rows"].as_u64().unwrap() > 0, "{summary}");
    let real = Manifest::load(&dir.join("transitions")).unwrap();
    assert_eq!((real.episodes, real.rows), (8, 8 * 39));

    let out = tmp.path().join("pusht-caiac");
    let args = ["export", "--env", "pusht-keypoints", "--format", "lerobot", "--dir", dir.to_str().unwrap()];
    let export = |out: &Path, extra: &[&str]| {
        let mut a = args.to_vec();
        a.extend(["--out", out.to_str().unwrap()]);
        a.extend(extra);
        caiac(&a)
    };
    assert_eq!(export(&out, &[]), 0);
    check(&["export", out.to_str().unwrap(), dir.to_str().unwrap()]);
    // The export's real episodes ingest back to the job's transitions, bit for bit.
    let again = tmp.path().join("again");
    assert_eq!(export(&again, &["--include", "real"]), 0);
    let back = tmp.path().join("back");
    assert_eq!(ingest("pusht-keypoints", &again, &back), 0);
    let (_, a) = read_table(&dir.join("transitions")).unwrap();
    let (_, b) = read_table(&back).unwrap();
    for c in ["episode", "t", "obs", "action", "next_obs", "reward", "terminated", "truncated"] {
        let get = |batches: &[arrow::array::RecordBatch]| {
            let v: Vec<_> = batches.iter().map(|x| x.column_by_name(c).unwrap().clone()).collect();
            arrow::compute::concat(&v.iter().map(|a| a.as_ref()).collect::<Vec<_>>()).unwrap().to_data()
        };
        assert_eq!(get(&a), get(&b), "column {c} after export and ingest");
    }
    // A rerun replaces its own export; a directory the user owns is refused and left alone.
    assert_eq!(export(&out, &["--max-windows", "5"]), 0);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 8 + 5);
    let mine = tmp.path().join("mine");
    std::fs::create_dir(&mine).unwrap();
    std::fs::write(mine.join("notes.txt"), "keep").unwrap();
    assert_eq!(export(&mine, &[]), 2);
    assert_eq!(std::fs::read_to_string(mine.join("notes.txt")).unwrap(), "keep");
    std::fs::write(out.join("meta/mine.txt"), "keep").unwrap();
    assert_eq!(export(&out, &[]), 2, "a file the export did not write is not replaced");
    assert_eq!(std::fs::read_to_string(out.join("meta/mine.txt")).unwrap(), "keep");
}
