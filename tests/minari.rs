//! Real datasets in, real datasets out: Minari datasets written by the `minari` package in the
//! layouts of Gymnasium-Robotics FetchPush-v4 and FrankaKitchen-v1 (tests/fixtures/
//! make_minari_fixtures.py) go through ingest with the specs' source layouts and through a whole
//! job, and `caiac export` writes them back as a Minari dataset that the `minari` package loads
//! (tests/interop/check_minari.py checks both directions independently, in Python).

use caiac_integration_tests::*;
use caiac_pipeline::data::table::Manifest;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The Minari fixtures, generated once per test process.
pub(crate) fn minari_fixture(name: &str) -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let dir = process_tempdir("caiac-minari-fixtures-");
        run_python(&root().join("tests/fixtures/make_minari_fixtures.py"), &[dir.to_str().unwrap()]);
        dir
    });
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    PathBuf::from(expected[name]["dir"].as_str().unwrap_or_else(|| panic!("no fixture {name}")))
}

fn check(mode: &str, env: &str, a: &Path, b: &Path) {
    let out = run_python(
        &root().join("tests/interop/check_minari.py"),
        &[mode, env, a.to_str().unwrap(), b.to_str().unwrap()],
    );
    assert!(out.contains(&format!("ok {mode} {env}")), "{out}");
}

/// `caiac ingest --env ENV --input RAW --out OUT`'s exit code.
fn ingest(env: &str, raw: &Path, out: &Path) -> i32 {
    caiac(&["ingest", "--env", env, "--input", raw.to_str().unwrap(), "--out", out.to_str().unwrap()])
}

#[test]
fn fetch_push_minari_ingests_into_the_canonical_entity_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = minari_fixture("fetch_push");
    let out = tmp.path().join("transitions");
    assert_eq!(ingest("fetch-push", &raw, &out), 0);
    let m = Manifest::load(&out).unwrap();
    assert_eq!((m.episodes, m.rows), (40, 2000));
    // Python maps the raw 25 dims with its own statement of the layout and compares.
    check("ingest", "fetch-push", &raw, &out);
}

#[test]
fn a_stale_derived_dim_is_named_and_its_episode_can_be_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = minari_fixture("fetch_push_stale");
    let out = tmp.path().join("transitions");
    let args = ["ingest", "--env", "fetch-push", "--input", raw.to_str().unwrap(), "--out", out.to_str().unwrap()];
    let msg = ingest_error("fetch-push", &raw, &out);
    for part in ["main_data.hdf5", "episode_1/observations", "episode 1", "row 7 dim 7", "object_rel_pos", "fetch-push"]
    {
        assert!(msg.contains(part), "`{part}` missing from: {msg}");
    }
    assert!(!out.exists(), "nothing is written");
    assert_eq!(caiac(&args), 2);
    let mut dropping = args.to_vec();
    dropping.push("--drop-invalid-episodes");
    assert_eq!(caiac(&dropping), 0);
    let m = Manifest::load(&out).unwrap();
    assert_eq!((m.episodes, m.stats["dropped_episodes"].as_u64()), (2, Some(1)));
}

#[test]
fn kitchen_goal_groups_are_read_in_the_declared_order_and_other_task_sets_get_their_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = minari_fixture("kitchen_v2");
    let out = tmp.path().join("transitions");
    assert_eq!(ingest("kitchen-minari", &raw, &out), 0);
    check("ingest", "kitchen-minari", &raw, &out);
    // mixed-v2's tasks and a two-task dataset ingest with the built-in spec: the table records
    // the spec for the dataset's tasks, in FrankaKitchen-v1's task order, which --env accepts.
    for (fixture, env) in [
        ("kitchen_v2_mixed", "kitchen-minari[bottom burner,light switch,microwave,kettle]"),
        ("kitchen_v2_two_tasks", "kitchen-minari[microwave,kettle]"),
    ] {
        let raw = minari_fixture(fixture);
        let out = tmp.path().join(fixture);
        assert_eq!(ingest("kitchen-minari", &raw, &out), 0, "{fixture}");
        let m = Manifest::load(&out).unwrap();
        let spec = caiac_schemas::EnvSpec::builtin(env).unwrap();
        m.check_spec(&spec, &out).unwrap();
        check("ingest", env, &raw, &out);
        // Every --env takes the recorded name; the base spec's goal does not fit the table.
        assert_eq!(caiac(&["spec", env]), 0);
        assert!(m.check_spec(&caiac_schemas::EnvSpec::builtin("kitchen-minari").unwrap(), &out).is_err());
        assert_eq!(ingest(env, &raw, &tmp.path().join(format!("{fixture}-named"))), 0);
    }
    // A spec without a task catalogue still names the tasks it declares.
    let mut spec = caiac_schemas::EnvSpec::builtin("kitchen-minari").unwrap();
    spec.source.as_mut().unwrap().tasks.clear();
    let config = caiac_pipeline::stages::ingest::IngestConfig {
        input: minari_fixture("kitchen_v2_mixed"),
        out: tmp.path().join("refused"),
        ..Default::default()
    };
    let msg = caiac_pipeline::stages::ingest::run(&spec, &config).unwrap_err().to_string();
    assert!(msg.contains("episode_0/observations/achieved_goal"), "{msg}");
    assert!(msg.contains("[bottom burner, kettle, light switch, microwave]"), "{msg}");
    assert!(msg.contains("declare [microwave, kettle, light switch, slide cabinet]"), "{msg}");
    assert!(!tmp.path().join("refused").exists());
    // An unknown task is named.
    let err = caiac_schemas::EnvSpec::builtin("kitchen-minari[microwave,oven]").unwrap_err().to_string();
    assert!(err.contains("unknown task `oven`"), "{err}");
}

/// Round 3's case 10: groups `episode_1` and `episode_01` name one episode id; ingest refuses
/// the dataset naming both groups instead of writing episode 1 twice.
#[test]
fn an_episode_id_named_twice_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("twice");
    copy_dataset(&minari_fixture("fetch_push"), &raw);
    let script = tmp.path().join("copy_group.py");
    std::fs::write(
        &script,
        "import sys, h5py\nwith h5py.File(sys.argv[1], 'a') as f:\n    f.copy('episode_1', 'episode_01')\n",
    )
    .unwrap();
    run_python(&script, &[raw.join("data/main_data.hdf5").to_str().unwrap()]);
    let out = tmp.path().join("transitions");
    let msg = ingest_error("fetch-push", &raw, &out);
    assert!(msg.contains("episode_01") && msg.contains("episode_1") && msg.contains("appear once"), "{msg}");
    assert_eq!(ingest("fetch-push", &raw, &out), 2);
    assert!(!out.exists());
}

/// Copies a Minari dataset directory (its `data/` files).
fn copy_dataset(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.join("data")).unwrap();
    for f in ["main_data.hdf5", "metadata.json"] {
        std::fs::copy(from.join("data").join(f), to.join("data").join(f)).unwrap();
    }
}

/// A job over the raw dataset (ingest, train, score, augment, report), then the export. The
/// job's input is a glob over a directory of datasets; a dataset added to it reruns ingest.
fn job_then_export(env: &str, fixture: &str, threshold: f64, left_out: &[&str]) {
    let _alone = alone();
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("raw");
    copy_dataset(&minari_fixture(fixture), &raw.join("a"));
    let dir = tmp.path().join("job");
    let text = format!(
        "name = \"{fixture}\"\nenv = \"{env}\"\ndir = \"{}\"\n\n[ingest]\ninput = \"{}\"\n\n[train]\nsteps = 200\nbatch_size = 64\neval_every = 100\n\n[oracle]\nsample = 60\n\n[score]\nactions = 8\nthreshold = {threshold}\n\n[augment]\nwindow = 2\ncopies = 1\nswap_prob = 1.0\n\n[validate]\nsample = 10\nrollouts = 4\n",
        dir.display(),
        raw.join("*").display()
    );
    let job = tmp.path().join("job.toml");
    std::fs::write(&job, text).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    let left: Vec<&str> = summary
        .get("left_out")
        .and_then(|v| v.as_array())
        .map(|l| l.iter().map(|v| v["stage"].as_str().unwrap()).collect())
        .unwrap_or_default();
    assert_eq!(left, left_out, "{summary}");
    let cf = Manifest::load(&dir.join("counterfactuals")).unwrap();
    assert!(cf.rows > 0, "the job made counterfactuals to export");

    let out = tmp.path().join("exported");
    let args = ["export", "--env", env, "--dir", dir.to_str().unwrap(), "--out", out.to_str().unwrap()];
    assert_eq!(caiac(&args), 0);
    check("export", env, &out, &dir);
    // A rerun replaces its own export (here with a sample of the windows); a directory the user
    // owns is refused and left alone.
    let mut sample = args.to_vec();
    sample.extend(["--max-windows", "10"]);
    assert_eq!(caiac(&sample), 0);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("data/metadata.json")).unwrap()).unwrap();
    assert_eq!(meta["caiac"]["counterfactual_episodes"], 10);
    let mine = tmp.path().join("mine");
    std::fs::create_dir(&mine).unwrap();
    std::fs::write(mine.join("notes.txt"), "keep").unwrap();
    assert_eq!(caiac(&["export", "--env", env, "--dir", dir.to_str().unwrap(), "--out", mine.to_str().unwrap()]), 2);
    assert_eq!(std::fs::read_to_string(mine.join("notes.txt")).unwrap(), "keep");
    assert_eq!(std::fs::read_dir(&mine).unwrap().count(), 1);

    // A second dataset under the glob: the rerun ingests both, numbering episodes on.
    let before = Manifest::load(&dir.join("transitions")).unwrap();
    copy_dataset(&minari_fixture(fixture), &raw.join("b"));
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let after = Manifest::load(&dir.join("transitions")).unwrap();
    assert_eq!((after.episodes, after.rows), (2 * before.episodes, 2 * before.rows));
    assert_eq!(after.stats["inputs"].as_array().map(Vec::len), Some(2), "{:?}", after.stats);
}

#[test]
fn fetch_push_job_from_minari_and_export_round_trip() {
    job_then_export("fetch-push", "fetch_push", 0.5, &["oracle", "validate"]);
}

#[test]
fn kitchen_job_from_minari_and_export_round_trip() {
    // The kitchen observation is the simulator state: the oracle and the validation run in the
    // kitchen model on the ingested rows.
    job_then_export("kitchen-minari", "kitchen_v2", 2.0, &[]);
}

/// The kitchen skill model on an ingested Minari D4RL/kitchen layout: a job with policies
/// and the baselines trains a few steps without augmentation, with CAIAC's fresh and
/// materialized counterfactuals and with CoDA-action's and CoDA's, evaluates each goal task
/// from the out-of-distribution starts and reports per task.
#[test]
fn kitchen_skill_model_trains_and_evaluates_on_an_ingested_minari_dataset() {
    let _alone = alone();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("job");
    let text = format!(
        "name = \"kitchen-skills\"\nenv = \"kitchen-minari\"\ndir = \"{}\"\n\n[ingest]\ninput = \"{}\"\n\n[train]\nsteps = 100\nbatch_size = 64\neval_every = 50\n\n[oracle]\nsample = 20\n\n[score]\nactions = 8\nthreshold = 2.0\n\n[augment]\nwindow = 5\ncopies = 1\nswap_prob = 1.0\n\n[validate]\nsample = 4\nrollouts = 2\n\n[baselines]\nmethods = [\"coda-action\", \"coda\"]\nsteps = 20\nbatch_size = 64\nlayers = 2\n\n[policy]\nvariants = [\"none\", \"caiac\", \"caiac-shards\", \"coda-action\", \"coda\"]\nseeds = [0]\neval_init = [\"ood\"]\nepisodes = 1\nsteps = 20\nbatch_size = 16\nskill_length = 5\nlog_every = 10\n",
        dir.display(),
        minari_fixture("kitchen_v2_demos").display()
    );
    let job = tmp.path().join("job.toml");
    std::fs::write(&job, text).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("policies/caiac-s0/card.json")).unwrap()).unwrap();
    assert_eq!(card["model"], "skill");
    assert_eq!(card["demonstrations"], 6, "every ingested episode completes a task: {card}");
    assert_eq!(card["curve"].as_array().map(Vec::len), Some(2));
    let eval = Manifest::load(&dir.join("evaluation_ood")).unwrap();
    assert_eq!(eval.rows, 5 * 4, "5 policies x 4 goal tasks x 1 episode");
    // The baselines read the mask-scored table.
    for variant in ["coda-action", "coda"] {
        let path = dir.join(format!("policies/{variant}-s0/card.json"));
        let card: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert!(card["data"]["influence_mask"].is_string() && card["data"].get("influence").is_none(), "{card}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    let rows = summary["downstream"].as_array().unwrap();
    for task in ["microwave", "kettle", "light switch", "slide cabinet"] {
        for variant in ["none", "caiac", "caiac-shards", "coda-action", "coda"] {
            assert!(
                rows.iter().any(|r| r["evaluation"] == format!("ood: {task}") && r["variant"] == variant),
                "{task} {variant}: {rows:?}"
            );
        }
    }
    // A baseline pointed at CAI scores in the mask table's place is refused, writing nothing.
    let wrong = tmp.path().join("wrong");
    std::fs::create_dir(&wrong).unwrap();
    for (from, to) in [("transitions", "transitions"), ("influence", "influence_mask")] {
        let (src, dst) = (dir.join(from), wrong.join(to));
        std::fs::create_dir(&dst).unwrap();
        for e in std::fs::read_dir(&src).unwrap().flatten() {
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
    let out = wrong.join("policies/coda-s0");
    let code = caiac(&[
        "train-policy",
        "--env",
        "kitchen-minari",
        "--dir",
        wrong.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--variant",
        "coda",
    ]);
    assert_eq!(code, 2);
    assert!(!out.exists());
}

#[test]
fn a_layout_that_drops_dims_exports_only_canonically() {
    let _alone = alone();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("job");
    let out = dir.join("transitions");
    let raw = fixtures().join("kitchen_d4rl.hdf5");
    assert_eq!(ingest("kitchen", &raw, &out), 0);
    let export = tmp.path().join("exported");
    let base = [
        "export",
        "--env",
        "kitchen",
        "--dir",
        dir.to_str().unwrap(),
        "--out",
        export.to_str().unwrap(),
        "--include",
        "real",
    ];
    let err = caiac_pipeline::stages::export::run(
        &caiac_schemas::EnvSpec::builtin("kitchen").unwrap(),
        &caiac_pipeline::stages::export::ExportConfig {
            format: caiac_pipeline::stages::export::ExportFormat::Minari,
            dir: dir.clone(),
            out: export.clone(),
            include: caiac_pipeline::stages::export::Include::Real,
            layout: caiac_pipeline::stages::export::ObsLayout::Source,
            dataset_id: None,
            max_windows: None,
            fps: None,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("drops dims [30, 60]") && err.contains("--layout canonical"), "{err}");
    assert!(!export.exists());
    let mut canonical = base.to_vec();
    canonical.extend(["--layout", "canonical"]);
    assert_eq!(caiac(&canonical), 0);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(export.join("data/metadata.json")).unwrap()).unwrap();
    assert_eq!(meta["total_episodes"], Manifest::load(&out).unwrap().episodes);
    assert_eq!(meta["caiac"]["layout"], "canonical");
    // The export is ingestible again: the same rows come back.
    let again = tmp.path().join("again");
    let (m1, m2) = (Manifest::load(&out).unwrap(), {
        // A canonical kitchen export has 30-dim observations: a spec without the [source] table reads it.
        let text = std::fs::read_to_string(root().join("schemas/envs/kitchen.toml")).unwrap();
        let cut = text.find("\n[source]\n").unwrap();
        let end = text.find("\n[influence]\n").unwrap();
        let spec_path = tmp.path().join("kitchen30.toml");
        std::fs::write(&spec_path, format!("{}{}", &text[..cut], &text[end..])).unwrap();
        assert_eq!(
            caiac(&[
                "ingest",
                "--env",
                spec_path.to_str().unwrap(),
                "--input",
                export.to_str().unwrap(),
                "--out",
                again.to_str().unwrap()
            ]),
            0
        );
        Manifest::load(&again).unwrap()
    });
    assert_eq!((m1.episodes, m1.rows), (m2.episodes, m2.rows));
}
