//! `caiac run` end to end on a tiny push2 job: every stage's table, resuming after the process
//! is killed at stage boundaries and mid-stage gives the same outputs as an uninterrupted run
//! with no partial or duplicate files, `--force` redoes one stage, and bad job files are
//! refused with the key named.

use caiac_integration_tests::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn write_job(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// Content hashes of every output of a job directory.
fn outputs(dir: &Path) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for t in ["transitions", "oracle", "influence", "swap_plan", "counterfactuals", "validation"] {
        out.push((t.to_string(), caiac_pipeline::data::table::Manifest::load(&dir.join(t)).unwrap().content_hash()));
    }
    for f in ["model/model.safetensors", "calibration.json", "report/summary.json"] {
        out.push((f.to_string(), caiac_pipeline::data::table::sha256_file(&dir.join(f)).unwrap()));
    }
    out
}

/// No temporary files or directories anywhere, and table directories hold exactly their
/// manifest's files (plus the influence table's shard sidecars).
fn assert_clean(dir: &Path) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        assert!(!name.ends_with(".tmp") && !name.ends_with(".spill") && !name.ends_with(".old"), "leftover {name}");
        let path = entry.path();
        if caiac_pipeline::data::table::Manifest::exists(&path) {
            let m = caiac_pipeline::data::table::Manifest::load(&path).unwrap();
            for f in std::fs::read_dir(&path).unwrap().flatten() {
                let n = f.file_name().to_string_lossy().into_owned();
                let listed = m.files.iter().any(|x| x.path == n)
                    || n == caiac_pipeline::data::table::MANIFEST
                    || (name == "influence" && m.files.iter().any(|x| x.path.replace(".parquet", ".json") == n));
                assert!(listed, "{}: unexpected file {n}", path.display());
            }
        }
    }
}

/// Child mode: run the job named by `CAIAC_TEST_JOB` (the parent kills this process).
#[test]
fn child_runs_job_when_asked() {
    if let Ok(job) = std::env::var("CAIAC_TEST_JOB") {
        std::process::exit(caiac(&["run", &job]));
    }
}

fn spawn_child(job: &Path) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "jobs::child_runs_job_when_asked", "--nocapture", "--test-threads", "1"])
        .env("CAIAC_TEST_JOB", job)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

#[test]
fn killed_jobs_resume_to_the_uninterrupted_outputs() {
    let _alone = alone();
    let tmp = tempfile::Builder::new().prefix("caiac-jobs-").tempdir().unwrap();
    // Uninterrupted reference run.
    let reference_dir = tmp.path().join("reference");
    let reference_job = write_job(tmp.path(), "reference.toml", &tiny_job(&reference_dir));
    let started = Instant::now();
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap()]), 0);
    let full = started.elapsed();
    let reference = outputs(&reference_dir);
    assert_clean(&reference_dir);
    stage_outputs_move_only_with_their_versions(&reference_dir);
    check_counterfactuals_of_collected_data(&reference_dir);
    // A rerun skips every stage and changes nothing.
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap()]), 0);
    assert_eq!(outputs(&reference_dir), reference);

    // Kill at stage boundaries (when a stage's state file appears) and at fractions of the
    // run's duration (mid-stage), then resume.
    let kill_points: Vec<(&str, Option<&str>, f64)> = vec![
        ("after-collect", Some("collect"), 0.0),
        ("after-score", Some("score"), 0.0),
        ("mid-early", None, 0.2),
        ("mid-late", None, 0.6),
    ];
    // Each run in a directory of its own: tables record content hashes, not paths, so identical
    // jobs in different directories write identical tables.
    for (name, boundary, fraction) in kill_points {
        let dir = tmp.path().join(name);
        let job = write_job(tmp.path(), &format!("{name}.toml"), &tiny_job(&dir));
        let mut child = spawn_child(&job);
        let deadline = Instant::now() + full.mul_f64(3.0) + Duration::from_secs(30);
        match boundary {
            Some(stage) => {
                let state = dir.join(".stages").join(format!("{stage}.json"));
                while !state.exists() && Instant::now() < deadline {
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            None => std::thread::sleep(full.mul_f64(fraction)),
        }
        let _ = child.kill();
        let _ = child.wait();
        assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0, "{name}: the rerun finishes");
        let got = outputs(&dir);
        assert_eq!(got, reference, "{name}: outputs equal the uninterrupted run's");
        assert_clean(&dir);
    }

    // --force redoes one stage; its output is identical, so later stages stay current.
    let before = std::fs::read_to_string(reference_dir.join(".stages/validate.json")).unwrap();
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap(), "--force", "augment"]), 0);
    assert_eq!(outputs(&reference_dir), reference);
    assert_eq!(
        std::fs::read_to_string(reference_dir.join(".stages/validate.json")).unwrap(),
        before,
        "validate was not redone"
    );
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap(), "--force", "nonsense"]), 2);
    // Every stage name is accepted by --force, the source stage of the other kind included.
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap(), "--force", "ingest"]), 0);
    assert_eq!(outputs(&reference_dir), reference);

    // Two runs of one job at once: the second waits for the first's lock, says so, then finds
    // every stage up to date; the tables are a single run's.
    let dir = tmp.path().join("concurrent");
    let job = write_job(tmp.path(), "concurrent.toml", &tiny_job(&dir));
    let spawn = || {
        Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "jobs::child_runs_job_when_asked", "--nocapture", "--test-threads", "1"])
            .env("CAIAC_TEST_JOB", &job)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (first, second) = (spawn(), spawn());
    let (first, second) = (first.wait_with_output().unwrap(), second.wait_with_output().unwrap());
    assert!(first.status.success() && second.status.success(), "both runs finish");
    let said = format!("{}{}", String::from_utf8_lossy(&first.stderr), String::from_utf8_lossy(&second.stderr));
    assert!(said.contains("waiting for it to finish"), "one run says it waited:\n{said}");
    assert_eq!(outputs(&dir), reference, "the tables are a single run's");
    assert_clean(&dir);
    // A device libtorch does not see is refused before any stage runs (on a GPU machine the
    // tch stages would rerun on it instead: their fingerprints name a non-CPU device).
    if std::process::Command::new("nvidia-smi").output().is_err() {
        assert_eq!(caiac(&["run", reference_job.to_str().unwrap(), "--device", "cuda"]), 2);
        assert_eq!(outputs(&reference_dir), reference, "nothing changed");
    }

    // A deleted or changed part is noticed: the run redoes the stage that wrote it (and what
    // depends on it) instead of reporting everything up to date, and ends with the same outputs.
    let part = reference_dir.join("counterfactuals/part-00000-00000.parquet");
    std::fs::remove_file(&part).unwrap();
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap()]), 0);
    assert_eq!(outputs(&reference_dir), reference, "the deleted counterfactual part was written again");
    let mut bytes = std::fs::read(&part).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 1;
    std::fs::write(&part, bytes).unwrap();
    assert_eq!(caiac(&["run", reference_job.to_str().unwrap()]), 0);
    assert_eq!(outputs(&reference_dir), reference, "the bit-flipped counterfactual part was written again");
}

/// The recorded outputs of the tiny job's stages (tests/fixtures/stage_outputs.json), by
/// platform: libtorch's and MuJoCo's floating point differ in the last bits between CPU kinds.
const STAGE_OUTPUTS: &str = "tests/fixtures/stage_outputs.json";

/// What decides the bits of the stages' floating-point results on this machine.
fn platform() -> String {
    let mut p = std::env::consts::ARCH.to_string();
    #[cfg(target_arch = "x86_64")]
    for (name, on) in [
        ("avx2", std::arch::is_x86_feature_detected!("avx2")),
        ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
    ] {
        if on {
            p.push('+');
            p.push_str(name);
        }
    }
    p
}

/// A stage whose output on the tiny job changed must have raised its output version
/// (`StageDef::version` in cli/src/job.rs), or `caiac run` after an upgrade keeps outputs the
/// new code computes differently. `CAIAC_RECORD_STAGE_OUTPUTS=1` records this run's outputs
/// and versions, refusing a stage whose output changed under the same version.
fn stage_outputs_move_only_with_their_versions(dir: &Path) {
    let path = root().join(STAGE_OUTPUTS);
    let mut recorded: serde_json::Value = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::json!({}));
    let platform = platform();
    let mut now = serde_json::Map::new();
    for entry in std::fs::read_dir(dir.join(".stages")).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(stage) = name.strip_suffix(".json") else { continue };
        let state: caiac::job::StageState =
            serde_json::from_str(&std::fs::read_to_string(entry.path()).unwrap()).unwrap();
        now.insert(stage.to_string(), serde_json::json!({"version": state.version, "outputs": state.outputs}));
    }
    let record = std::env::var("CAIAC_RECORD_STAGE_OUTPUTS").is_ok_and(|v| v == "1");
    let Some(before) = recorded.get(&platform).and_then(|v| v.as_object()).cloned() else {
        if record {
            recorded[&platform] = serde_json::Value::Object(now);
            std::fs::write(&path, serde_json::to_string_pretty(&recorded).unwrap() + "\n").unwrap();
        } else {
            eprintln!(
                "{STAGE_OUTPUTS} has no outputs for platform {platform}; record them with CAIAC_RECORD_STAGE_OUTPUTS=1"
            );
        }
        return;
    };
    for (stage, got) in &now {
        let Some(was) = before.get(stage) else { continue };
        let same_version = was["version"] == got["version"];
        assert!(
            was["outputs"] == got["outputs"] || !same_version,
            "stage {stage}: its output on the tiny job changed ({} -> {}) but its version ({}) did not: \
             raise `version` of {stage} in cli/src/job.rs STAGES, then record with CAIAC_RECORD_STAGE_OUTPUTS=1",
            was["outputs"],
            got["outputs"],
            got["version"]
        );
        assert!(
            record || (was == got),
            "stage {stage}: version {} -> {}; record its new outputs: CAIAC_RECORD_STAGE_OUTPUTS=1 scripts/test.sh -- jobs::killed",
            was["version"],
            got["version"]
        );
    }
    if record {
        recorded[&platform] = serde_json::Value::Object(now);
        std::fs::write(&path, serde_json::to_string_pretty(&recorded).unwrap() + "\n").unwrap();
    }
}

#[test]
fn bad_job_files_name_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let good = tiny_job(&tmp.path().join("job"));
    let cases = [
        (good.replace("[augment]\n", "[augment]\nwindw = 3\n"), "windw"),
        (good.replace("threshold = \"oracle\"", "threshold = \"median\""), "threshold `median`"),
        (good.replace("episodes = 60", "episodes = 0"), "collect.episodes"),
        (good.replace("env = \"push2\"", "env = \"nope\""), "env"),
        (good.replace("swap_prob = 1.0", "swap_prob = 2.0"), "augment"),
        (good.replace("[collect]\n", "[colect]\n"), "colect"),
        (format!("{good}[policy]\nstesp = 3\n"), "stesp"),
        (format!("{good}[policy]\nvariant = \"caiac\"\n"), "variant"),
        (format!("{good}[baselines]\nmethods = [\"caiac\"]\n"), "baselines.methods"),
        (format!("{good}[baselines]\nmethods = [\"coda-actoin\"]\n"), "coda-actoin"),
        (format!("{good}[baselines]\nsteps = 0\n"), "baselines.steps"),
        (format!("{good}[policy]\nvariants = [\"coda\"]\n"), "policy.variants"),
    ];
    for (text, key) in cases {
        let path = write_job(tmp.path(), "bad.toml", &text);
        let out = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "jobs::child_runs_job_when_asked", "--nocapture"])
            .env("CAIAC_TEST_JOB", &path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{key}: {stderr}");
        assert!(stderr.contains(key) && stderr.contains("bad.toml"), "{key}: {stderr}");
        assert!(!tmp.path().join("job").exists(), "{key}: nothing written for a bad job file");
    }
}

/// Rows of a transitions table by (episode, t): obs and next_obs.
fn obs_by_key(dir: &Path) -> std::collections::HashMap<(u64, u32), (Vec<f32>, Vec<f32>)> {
    use arrow::array::AsArray;
    use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
    let (_, batches) = caiac_pipeline::data::table::read_table(dir).unwrap();
    let mut out = std::collections::HashMap::new();
    for b in &batches {
        let ep = b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>();
        let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
        let obs = b.column_by_name("obs").unwrap().as_fixed_size_list();
        let next = b.column_by_name("next_obs").unwrap().as_fixed_size_list();
        for r in 0..b.num_rows() {
            let v = |l: &arrow::array::FixedSizeListArray| l.value(r).as_primitive::<Float32Type>().values().to_vec();
            out.insert((ep.value(r), t.value(r)), (v(obs), v(next)));
        }
    }
    out
}

/// On collected push2 data, every counterfactual row keeps the base's agent and takes each
/// swapped cube from its donor row; and, for picklift4 collected with the cubes in a line,
/// the counterfactuals grow the support of the joint cube positions.
/// The tiny job's counterfactuals against the rows they come from: the agent is the base's,
/// each swapped entity its donor's; no donor step is controlled; partitioned validation over
/// the shared directory assembles the unpartitioned table byte for byte.
fn check_counterfactuals_of_collected_data(dir: &Path) {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
    let spec = caiac_schemas::EnvSpec::builtin("push2").unwrap();
    let base = obs_by_key(&dir.join("transitions"));
    let (m, cfs) = caiac_pipeline::data::table::read_table(&dir.join("counterfactuals")).unwrap();
    assert!(m.rows > 100, "the tiny job makes counterfactuals ({} rows)", m.rows);
    for b in &cfs {
        let ep = b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>();
        let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
        let obs = b.column_by_name("obs").unwrap().as_fixed_size_list();
        let swapped = b.column_by_name("swapped_entities").unwrap().as_list::<i32>();
        let dep = b.column_by_name("donor_episode").unwrap().as_list::<i32>();
        let dt = b.column_by_name("donor_t").unwrap().as_list::<i32>();
        for r in 0..b.num_rows() {
            let o = obs.value(r);
            let o = o.as_primitive::<Float32Type>().values();
            let (base_obs, _) = &base[&(ep.value(r), t.value(r))];
            let agent = spec.agent().obs.range();
            assert_eq!(&o[agent.clone()], &base_obs[agent], "agent slice is the base's");
            let names = swapped.value(r);
            let names = names.as_string::<i32>();
            assert!(!names.is_empty());
            for i in 0..names.len() {
                let ent = spec.entity(names.value(i)).unwrap();
                let key = (
                    dep.value(r).as_primitive::<UInt64Type>().value(i),
                    dt.value(r).as_primitive::<UInt32Type>().value(i),
                );
                let range = ent.obs.range();
                assert_eq!(&o[range.clone()], &base[&key].0[range], "{} comes from donor {key:?}", ent.name);
            }
        }
    }
    // The swap plan is queryable with the other tables.
    let rows = caiac_pipeline::data::sql::query(dir, "SELECT count(*) AS n FROM swap_plan p JOIN influence i ON i.episode = p.donor_episode AND i.t = p.donor_t AND i.entity = p.entity WHERE i.controlled").unwrap();
    let n = arrow::compute::cast(rows[0].column(0), &arrow::datatypes::DataType::Int64).unwrap();
    assert_eq!(n.as_primitive::<arrow::datatypes::Int64Type>().value(0), 0, "no donor step is controlled");
    // Validation in two partitions, as two machines would run it over a shared directory: the
    // first to finish stages its windows and leaves the table alone, the second assembles the
    // table, byte for byte the one the unpartitioned job wrote, and removes the staging.
    let validation = dir.join("validation");
    let unpartitioned = dir_files(&validation);
    let d = dir.to_str().unwrap();
    let validate = |p: &str| {
        caiac(&["validate", "--env", "push2", "--dir", d, "--sample", "40", "--rollouts", "20", "--partition", p])
    };
    assert_eq!(validate("1/2"), 0);
    assert!(dir.join(".validation.partial/part-1-of-2.json").exists());
    assert!(dir_files(&validation) == unpartitioned, "one partition leaves the table as it is");
    assert_eq!(validate("0/2"), 0);
    assert!(!dir.join(".validation.partial").exists(), "the last partition assembled the table");
    assert!(dir_files(&validation) == unpartitioned, "partitioned and unpartitioned tables are identical");
    assert_eq!(validate("2/2"), 2, "a partition index outside 0..n is refused");
}

#[test]
fn counterfactuals_grow_the_support_of_line_data() {
    let _alone = alone();
    let tmp = tempfile::Builder::new().prefix("caiac-jobs-cf-").tempdir().unwrap();
    // picklift4 collected in a line: the counterfactuals' support grows.

    let pl = std::fs::read_to_string(root().join("jobs/picklift4.toml")).unwrap();
    let pl_dir = tmp.path().join("picklift4");
    // The world model needs 1,500 steps on these 5,000 transitions: at 600 its CAI ranked the
    // oracle's influenced cubes below chance (ROC AUC 0.28) and the calibrated threshold left 9
    // counterfactual rows (measured 2026-12-17 with the dynamic gripper).
    let mut section = String::new();
    let small: String = pl
        .lines()
        .map(|l| {
            if l.starts_with('[') {
                section = l.to_string();
            }
            (section.clone(), l)
        })
        .map(|(section, l)| match l.split(" = ").next().unwrap_or("") {
            "dir" => format!("dir = \"{}\"", pl_dir.display()),
            "episodes" => "episodes = 100".into(),
            "steps" if section == "[train]" => "steps = 1500".into(),
            "steps" => "steps = 600".into(),
            "eval_every" => "eval_every = 200".into(),
            "sample" => "sample = 400".into(),
            "rollouts" => "rollouts = 10".into(),
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let job = write_job(tmp.path(), "picklift4.toml", &small);
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(pl_dir.join("report/summary.json")).unwrap()).unwrap();
    let values = summary["support"]["values"].as_array().unwrap();
    let (real, mixed) = (values[0]["support"].as_f64().unwrap(), values[1]["support"].as_f64().unwrap());
    assert!(real < 0.5, "cubes collected in a line cover few joint bins: {real}");
    assert!(mixed > real + 0.2, "counterfactuals grow the support: {real} -> {mixed}");
}

/// A scheduled job over a user's raw file: `[ingest]` as the source, the simulator stages left
/// out (the kitchen spec has none) and named in the summary, theta from the spec; a rerun skips
/// everything, and new contents of the raw file rerun ingest and what follows.
#[test]
fn ingest_job_over_a_raw_dataset_leaves_out_the_simulator_stages() {
    let _alone = alone();
    let tmp = tempfile::tempdir().unwrap();
    let raw = tmp.path().join("raw.hdf5");
    std::fs::copy(fixtures().join("kitchen_d4rl.hdf5"), &raw).unwrap();
    let dir = tmp.path().join("kitchen");
    let text = format!(
        "name = \"raw\"\nenv = \"kitchen\"\ndir = \"{}\"\n\n[ingest]\ninput = \"{}\"\ndrop_invalid_episodes = true\n\n[train]\nsteps = 100\nbatch_size = 64\neval_every = 50\n\n[score]\nactions = 8\nthreshold = \"oracle\"\n\n[policy]\nsteps = 10\n",
        dir.display(),
        raw.display()
    );
    let job = write_job(tmp.path(), "raw.toml", &text);
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let summary = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("report/summary.json")).unwrap()).unwrap()
    };
    let s = summary(&dir);
    let left: Vec<&str> = s["left_out"].as_array().unwrap().iter().map(|v| v["stage"].as_str().unwrap()).collect();
    assert_eq!(left, ["oracle", "calibrate", "validate", "train-policy", "evaluate-policy"]);
    assert!(s["left_out"][0]["reason"].as_str().unwrap().contains("declares no simulator"), "{s}");
    assert!(!dir.join("oracle").exists() && !dir.join("validation").exists() && !dir.join("policies").exists());
    let influence = caiac_pipeline::data::table::Manifest::load(&dir.join("influence")).unwrap();
    assert!(influence.rows > 0);
    assert!(caiac_pipeline::data::table::Manifest::load(&dir.join("counterfactuals")).is_ok());
    let report = std::fs::read_to_string(dir.join("report/index.md")).unwrap();
    assert!(report.contains("`oracle`: env spec `kitchen` declares no simulator"), "{report}");

    let before = caiac_pipeline::data::table::Manifest::load(&dir.join("transitions")).unwrap();
    let state = |d: &Path| std::fs::read_to_string(d.join(".stages/ingest.json")).unwrap();
    let ingest_state = state(&dir);
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    assert_eq!(state(&dir), ingest_state, "an unchanged input is not ingested again");
    // New contents under the same path: ingest reruns (here one episode with NaNs is dropped).
    std::fs::copy(fixtures().join("bad_nan_d4rl.hdf5"), &raw).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let after = caiac_pipeline::data::table::Manifest::load(&dir.join("transitions")).unwrap();
    assert_ne!(after.content_hash(), before.content_hash(), "the changed raw file was ingested again");

    // A job with both sources, or neither, is refused naming the tables.
    let both = text.replace("[ingest]\n", "[collect]\nepisodes = 2\n\n[ingest]\n");
    let job = write_job(tmp.path(), "both.toml", &both);
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 2);
}

#[test]
fn every_shipped_job_file_loads() {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(root().join("jobs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let loaded = caiac::job::JobFile::load(&path);
            assert!(loaded.is_ok(), "{}: {:?}", path.display(), loaded.err().map(|f| f.message));
            names.push(path.file_name().unwrap().to_string_lossy().into_owned());
        }
    }
    names.sort();
    assert!(
        names.contains(&"kitchen-demo.toml".to_string()) && names.contains(&"kitchen.toml".to_string()),
        "{names:?}"
    );
}

/// A job with `[baselines]`: the transformer, its mask scores and, per method, a swap plan,
/// counterfactuals and a validation of their own, named for the method, and the report's
/// Baselines section with every method side by side; a rerun skips every stage.
#[test]
fn baselines_job_builds_every_method_side_by_side() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("job");
    let text = format!("{}\n[baselines]\nsteps = 60\nlayers = 2\nwidth = 32\nfeed_forward = 32\n", tiny_job(&dir));
    let job = write_job(tmp.path(), "baselines.toml", &text);
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let mask = caiac_pipeline::data::table::Manifest::load(&dir.join("influence_mask")).unwrap();
    assert_eq!(mask.metadata.get("caiac.influence.scorer").map(String::as_str), Some("mask"));
    for method in ["coda-action", "coda"] {
        for table in ["swap_plan", "counterfactuals"] {
            let m = caiac_pipeline::data::table::Manifest::load(&dir.join(method).join(table)).unwrap();
            assert_eq!(m.metadata.get("caiac.augment.method").map(String::as_str), Some(method), "{method}/{table}");
        }
        let v = caiac_pipeline::data::table::Manifest::load(&dir.join(method).join("validation")).unwrap();
        assert_eq!(v.stats["methods"][1]["method"], method, "the validation names the method");
    }
    // CAIAC's own tables record no method: they are the tables a job without baselines writes.
    let caiac_cf = caiac_pipeline::data::table::Manifest::load(&dir.join("counterfactuals")).unwrap();
    assert!(!caiac_cf.metadata.contains_key("caiac.augment.method"));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    let methods: Vec<&str> =
        summary["baselines"].as_array().unwrap().iter().map(|m| m["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["caiac", "coda-action", "coda"]);
    for m in summary["baselines"].as_array().unwrap() {
        let auc = m["influence_auc"].as_f64().expect("an AUC per method");
        assert!((0.0..=1.0).contains(&auc), "{m}");
    }
    let share = summary["baselines_agent_outside_action_component"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share));
    let index = std::fs::read_to_string(dir.join("report/index.md")).unwrap();
    assert!(index.contains("## Baselines") && index.contains("| coda |"), "{index}");
    let before = outputs(&dir);
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    assert_eq!(outputs(&dir), before, "a rerun changes nothing");
}
