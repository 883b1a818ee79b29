//! The README's demo job (`jobs/push2-demo.toml`, 100k transitions) end to end: CAIAC's
//! counterfactuals are more feasible in the simulator than swaps that ignore influence, and the
//! demo's tables export as LeRobot v3.0 and Minari Arrow datasets that their readers load.
//!
//! The job runs into a temporary directory, or into `CAIAC_DEMO_DIR` when set: the README's
//! test command points it at the demo command's `out/push2-demo`, so a test run after the demo
//! finds the demo's stages up to date (their fingerprints and output hashes checked) and tests
//! the demo's own results instead of computing them again; on a fresh clone it runs the job
//! there, as the demo command would.

use caiac_integration_tests::*;
use std::path::PathBuf;

#[test]
fn demo_counterfactuals_are_closer_to_real_windows_than_random_swaps() {
    let tmp = tempfile::Builder::new().prefix("caiac-demo-").tempdir().unwrap();
    let dir = std::env::var_os("CAIAC_DEMO_DIR").map_or_else(|| tmp.path().join("push2-demo"), PathBuf::from);
    let demo = std::fs::read_to_string(root().join("jobs/push2-demo.toml")).unwrap();
    let text: String = demo
        .lines()
        .map(|l| if l.starts_with("dir = ") { format!("dir = \"{}\"", dir.display()) } else { l.to_string() })
        .collect::<Vec<_>>()
        .join("\n");
    let job = tmp.path().join("push2-demo.toml");
    std::fs::write(&job, text).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/summary.json")).unwrap()).unwrap();
    let auc = s["influence"]["auc_objects"].as_f64().unwrap();
    assert!(
        auc >= 0.9,
        "CAI detects influence at demo scale: AUC {auc} against the exact oracle (docs/BENCHMARKS.md has the measured figure)"
    );
    let proximity = s["influence"]["auc_proximity"].as_f64().unwrap();
    assert!(
        proximity > 0.9,
        "AUC {proximity} against the paper's ground truth (gripper within 7 cm; the paper reports about 0.9)"
    );
    let method = |name: &str| {
        s["validation"]["methods"].as_array().unwrap().iter().find(|m| m["method"] == name).unwrap().clone()
    };
    let (real, caiac_m, random) = (method("real"), method("caiac"), method("random_swap"));
    let med = |m: &serde_json::Value| m["median"].as_f64().unwrap();
    let (d_caiac, d_random) = ((med(&caiac_m) - med(&real)).abs(), (med(&random) - med(&real)).abs());
    assert!(
        d_caiac < d_random,
        "median log-likelihood: real {}, caiac {}, random swap {}",
        med(&real),
        med(&caiac_m),
        med(&random)
    );
    let above = |m: &serde_json::Value| m["above_real_q05"].as_f64().unwrap();
    assert!(
        above(&caiac_m) > above(&random),
        "share above the real windows' 5th percentile: caiac {}, random swap {}",
        above(&caiac_m),
        above(&random)
    );
    assert!(s["augment"]["counterfactual_rows"].as_u64().unwrap() > 10_000);

    // The demo's tables as LeRobot v3.0 load as LeRobotDataset loads them (Hugging Face
    // datasets, pandas), frame for frame and with their statistics.
    let lerobot = tmp.path().join("push2-demo-lerobot");
    let (d, o) = (dir.to_str().unwrap(), lerobot.to_str().unwrap());
    assert_eq!(caiac(&["export", "--format", "lerobot", "--dir", d, "--out", o, "--max-windows", "500"]), 0);
    let out = run_python(&root().join("tests/interop/check_lerobot.py"), &["export", o, d]);
    assert!(out.contains("ok export"), "{out}");
    // ... and in Minari's Arrow storage as `minari.MinariDataset` loads it.
    let arrow = tmp.path().join("push2-demo-arrow");
    let a = arrow.to_str().unwrap();
    assert_eq!(caiac(&["export", "--format", "minari-arrow", "--dir", d, "--out", a, "--max-windows", "500"]), 0);
    let out = run_python(&root().join("tests/interop/check_minari_arrow.py"), &["export", "push2", a, d]);
    assert!(out.contains("ok export-arrow push2"), "{out}");
}
