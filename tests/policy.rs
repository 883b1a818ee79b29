//! The downstream stages on a tiny push2 job: `caiac run` with a `[policy]` table trains every
//! (variant, seed) and evaluates them into a table `caiac sql` reads and the report summarizes;
//! the same seed gives the same policy; bad flags and missing tables are refused with exit 2
//! and write nothing.

use caiac_integration_tests::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The tiny job with a `[policy]` table, run once per test process: the job directory.
fn job() -> &'static PathBuf {
    static JOB: OnceLock<PathBuf> = OnceLock::new();
    JOB.get_or_init(|| {
        let root = process_tempdir("caiac-policy-");
        let dir = root.join("job");
        let mut text = tiny_job(&dir);
        text += "\n[policy]\nvariants = [\"none\", \"caiac\", \"caiac-shards\", \"random-swap\"]\nseeds = [0]\nsteps = 40\nbatch_size = 64\nlog_every = 10\nsnapshot_every = 20\neval_init = [\"uniform\"]\nepisodes = 3\n";
        let path = root.join("tiny-policy.toml");
        std::fs::write(&path, text).unwrap();
        assert_eq!(caiac(&["run", path.to_str().unwrap()]), 0, "the tiny job with policies runs");
        dir
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn the_job_trains_evaluates_and_reports_every_variant() {
    let dir = job();
    for name in ["none-s0", "caiac-s0", "caiac-shards-s0", "random-swap-s0"] {
        let card: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("policies").join(name).join("card.json")).unwrap())
                .unwrap();
        assert_eq!(card["steps"], 40);
        assert_eq!(card["curve"].as_array().unwrap().len(), 4, "{name}: a curve point every 10 steps");
        let hashes = card["data"].as_object().unwrap();
        // Fresh counterfactuals (caiac, and random-swap's swap counts) read the influence
        // table; only caiac-shards reads the materialized counterfactuals.
        assert_eq!(hashes.contains_key("influence"), name != "none-s0", "{name}: {hashes:?}");
        assert_eq!(hashes.contains_key("counterfactuals"), name == "caiac-shards-s0", "{name}: {hashes:?}");
    }
    let m = caiac_pipeline::data::table::Manifest::load(&dir.join("evaluation_uniform")).unwrap();
    assert_eq!(m.rows, 24, "4 policies x (their snapshot at step 20 and the final policy) x 3 episodes");
    let out = dir.parent().unwrap().join("per_variant.csv");
    assert_eq!(
        caiac(&[
            "sql",
            "--dir",
            s(dir),
            "--out",
            s(&out),
            "SELECT variant, count(*) AS n, avg(CAST(success AS INT)) AS success FROM evaluation_uniform WHERE steps = 40 GROUP BY variant ORDER BY variant"
        ]),
        0
    );
    let csv = std::fs::read_to_string(&out).unwrap();
    for v in ["caiac", "caiac-shards", "none", "random-swap"] {
        assert!(csv.contains(&format!("\n{v},3,")), "{v}: {csv}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    let rows = summary["downstream"].as_array().expect("a downstream section");
    assert_eq!(rows.len(), 4);
    let curve = summary["downstream_curve"].as_array().expect("success against steps (snapshots)");
    let points: Vec<(&str, u64)> =
        curve.iter().map(|c| (c["variant"].as_str().unwrap(), c["steps"].as_u64().unwrap())).collect();
    assert_eq!(points.len(), 8, "{points:?}");
    for c in curve {
        let (lo, mean, hi) =
            (c["success_min"].as_f64().unwrap(), c["success"].as_f64().unwrap(), c["success_max"].as_f64().unwrap());
        assert!(lo <= mean && mean <= hi, "the seeds' spread around the mean: {c}");
    }
    assert!(points.contains(&("caiac", 20)) && points.contains(&("none", 40)), "{points:?}");
    assert!(dir.join("report/policy_success_uniform.svg").is_file());
    for r in rows {
        assert_eq!(r["episodes_per_seed"], 3, "the headline counts the final policies only: {r}");
        let (lo, mean, hi) = (
            r["success_ci"][0].as_f64().unwrap(),
            r["success"].as_f64().unwrap(),
            r["success_ci"][1].as_f64().unwrap(),
        );
        assert!(lo <= mean && mean <= hi, "{r}");
    }
    assert!(dir.join("report/policy_training.svg").is_file());
}

#[test]
fn the_same_seed_trains_the_same_policy() {
    let dir = job();
    let _one = alone();
    let scratch = process_tempdir("caiac-policy-repeat-");
    let out = scratch.join("again");
    let args = [
        "train-policy",
        "--env",
        "push2",
        "--dir",
        s(dir),
        "--variant",
        "caiac",
        "--steps",
        "40",
        "--batch-size",
        "64",
        "--log-every",
        "10",
        "--snapshot-every",
        "20",
        "--out",
        s(&out),
    ];
    assert_eq!(caiac(&args), 0);
    let weights = |p: &Path| caiac_pipeline::data::table::sha256_file(&p.join("policy.safetensors")).unwrap();
    assert_eq!(
        weights(&out),
        weights(&dir.join("policies/caiac-s0")),
        "same data, seed and steps: same weights (keeping snapshots changes nothing)"
    );

    // The snapshot at step 20 is a policy directory of its own, evaluated like the final one.
    let snapshot = out.join("snapshots/step-0000020");
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(snapshot.join("card.json")).unwrap()).unwrap();
    assert_eq!(card["steps"], 20);
    assert_eq!(card["curve"].as_array().unwrap().len(), 2, "the curve up to the snapshot");
    assert_ne!(weights(&snapshot), weights(&out));
    let snapshots: Vec<_> = std::fs::read_dir(out.join("snapshots")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(snapshots, ["step-0000020"], "no snapshot of the final step: that is the policy itself");
    let eval = scratch.join("eval").join("evaluation");
    let code = caiac(&[
        "evaluate-policy",
        "--env",
        "push2",
        "--policy",
        s(&snapshot),
        s(&out),
        "--episodes",
        "2",
        "--init",
        "uniform",
        "--out",
        s(&eval),
    ]);
    assert_eq!(code, 0);
    let csv = scratch.join("steps.csv");
    let query = "SELECT policy, steps, count(*) AS n FROM evaluation GROUP BY 1, 2 ORDER BY steps";
    assert_eq!(caiac(&["sql", "--dir", s(eval.parent().unwrap()), "--out", s(&csv), query]), 0);
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.contains("again/step-0000020,20,2") && text.contains("again,40,2"), "{text}");
}

#[test]
fn bad_flags_and_missing_tables_are_refused_and_write_nothing() {
    let dir = job();
    let _one = alone();
    let scratch = process_tempdir("caiac-policy-bad-");
    let out = scratch.join("p");
    // A job directory with only the transitions table.
    let bare = scratch.join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    std::os::unix::fs::symlink(dir.join("transitions"), bare.join("transitions")).unwrap();
    // And one with the influence table but no counterfactuals.
    let scored = scratch.join("scored");
    std::fs::create_dir_all(&scored).unwrap();
    for t in ["transitions", "influence"] {
        std::os::unix::fs::symlink(dir.join(t), scored.join(t)).unwrap();
    }
    let train_to = |to: &Path, extra: &[&str]| -> i32 {
        let mut a = vec!["train-policy", "--env", "push2", "--batch-size", "8", "--out", s(to)];
        a.extend_from_slice(extra);
        if !extra.contains(&"--steps") {
            a.extend(["--steps", "5"]);
        }
        caiac(&a)
    };
    let train = |extra: &[&str]| train_to(&out, extra);
    let cases: Vec<(&str, i32)> = vec![
        ("cf-ratio 2", train(&["--dir", s(dir), "--cf-ratio", "2"])),
        ("steps 0", train(&["--dir", s(dir), "--steps", "0"])),
        ("bc-alpha -1", train(&["--dir", s(dir), "--bc-alpha=-1"])),
        ("caiac without influence", train(&["--dir", s(&bare), "--variant", "caiac"])),
        ("caiac-shards without counterfactuals", train(&["--dir", s(&scored), "--variant", "caiac-shards"])),
        ("no transitions", train(&["--dir", s(&scratch)])),
        (
            "wrong env",
            caiac(&["train-policy", "--env", "picklift4", "--dir", s(dir), "--steps", "5", "--out", s(&out)]),
        ),
        ("output is the job's transitions", train_to(&dir.join("transitions"), &["--dir", s(dir)])),
        (
            "evaluate a model directory",
            caiac(&["evaluate-policy", "--env", "push2", "--policy", s(&dir.join("model")), "--out", s(&out)]),
        ),
        (
            "evaluate with another env",
            caiac(&[
                "evaluate-policy",
                "--env",
                "picklift4",
                "--policy",
                s(&dir.join("policies/none-s0")),
                "--out",
                s(&out),
            ]),
        ),
        (
            "evaluate 0 episodes",
            caiac(&[
                "evaluate-policy",
                "--env",
                "push2",
                "--policy",
                s(&dir.join("policies/none-s0")),
                "--episodes",
                "0",
                "--out",
                s(&out),
            ]),
        ),
    ];
    let wrong: Vec<String> = cases.iter().filter(|(_, c)| *c != 2).map(|(w, c)| format!("{w}: exit {c}")).collect();
    assert!(wrong.is_empty(), "expected exit 2:\n{}", wrong.join("\n"));
    assert!(!out.exists() && no_leftovers(&out), "nothing written");
    // The bare directory training `none` works: real data only needs the transitions.
    assert_eq!(train(&["--dir", s(&bare), "--variant", "none"]), 0);
}
