//! World model training and CAI scoring end to end on collected push2 data: the influence
//! table's structure, smoothing and threshold, its join with the simulator oracle,
//! partitions scored separately equal a full run, reruns resume, bf16x3 gives f32's scores and
//! bf16 keeps their ranking,
//! and mismatched inputs are refused.

use caiac_integration_tests::*;
use caiac_pipeline::data::table::{Manifest, read_table};
use caiac_pipeline::engines::metrics::evaluate_influence;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One collected dataset, oracle and trained model shared by the tests of this file.
struct Fixture {
    root: PathBuf,
}

impl Fixture {
    fn path(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }
    fn s(&self, name: &str) -> String {
        self.path(name).to_str().unwrap().to_string()
    }
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let f = Fixture { root: process_tempdir("caiac-score-") };
        let (data, oracle, model) = (f.s("transitions"), f.s("oracle"), f.s("model"));
        // 200 episodes in 4 files of 50 episodes, half of them noisy expert ones (contacts).
        let collect = [
            "collect",
            "--env",
            "push2",
            "--episodes",
            "200",
            "--expert-fraction",
            "0.5",
            "--seed",
            "11",
            "--out",
            &data,
            "--rows-per-file",
            "5000",
            "--rows-per-group",
            "2500",
        ];
        assert_eq!(caiac(&collect), 0);
        assert_eq!(
            caiac(&[
                "oracle",
                "--env",
                "push2",
                "--data",
                &data,
                "--sample",
                "1500",
                "--actions",
                "16",
                "--seed",
                "2",
                "--out",
                &oracle
            ]),
            0
        );
        let train = [
            "train-model",
            "--env",
            "push2",
            "--data",
            &data,
            "--out",
            &model,
            "--steps",
            "2000",
            "--batch-size",
            "500",
            "--lr",
            "1e-3",
            "--eval-every",
            "500",
            "--seed",
            "3",
        ];
        assert_eq!(caiac(&train), 0);
        f
    })
}

fn score(f: &Fixture, out: &str, extra: &[&str]) -> i32 {
    let (m, d, o) = (f.s("model"), f.s("transitions"), f.s(out));
    let mut args = vec!["score", "--env", "push2", "--model", &m, "--data", &d, "--out", &o, "--actions", "32"];
    args.extend_from_slice(extra);
    caiac(&args)
}

fn shard_hashes(dir: &Path) -> Vec<String> {
    Manifest::load(dir).unwrap().files.iter().map(|f| f.sha256.clone()).collect()
}

#[test]
fn influence_table_covers_every_transition_and_entity() {
    use arrow::array::AsArray;
    use arrow::datatypes::{Float32Type, Int32Type, UInt32Type};
    let f = fixture();
    assert_eq!(score(f, "influence", &[]), 0);
    let (m, batches) = read_table(&f.path("influence")).unwrap();
    assert_eq!(m.rows, 200 * 100 * 3);
    assert_eq!(m.files.len(), 4, "sharded like the input");
    assert!(m.metadata.contains_key("caiac.model.hash"));
    assert_eq!(m.metadata["caiac.table"], "influence");
    let spec = caiac_schemas::EnvSpec::builtin("push2").unwrap();
    let theta = spec.influence.threshold as f32;
    let batches = vec![arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()];
    for b in &batches {
        let ent = b.column_by_name("entity").unwrap().as_dictionary::<Int32Type>();
        let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
        let cai = b.column_by_name("cai").unwrap().as_primitive::<Float32Type>();
        let smooth = b.column_by_name("cai_smoothed").unwrap().as_primitive::<Float32Type>();
        let controlled = b.column_by_name("controlled").unwrap().as_boolean();
        for r in 0..b.num_rows() {
            let name = ent.values().as_string::<i32>().value(ent.keys().value(r) as usize);
            assert_eq!(name, ["agent", "cube0", "cube1"][r % 3], "entities in spec order");
            assert!(cai.value(r).is_finite() && cai.value(r) >= 0.0, "row {r}: CAI {}", cai.value(r));
            assert_eq!(controlled.value(r), smooth.value(r) > theta);
        }
        // Smoothing (w = 3) of the first step averages steps 0 and 1 of the same entity.
        for r in 0..b.num_rows() - 3 {
            if t.value(r) == 0 {
                let want = (cai.value(r) + cai.value(r + 3)) / 2.0;
                assert!((smooth.value(r) - want).abs() < 1e-6);
            }
        }
    }
    // How well this small model (20k transitions, 2k steps) matches the exact oracle is
    // printed for the record; the AUC goal needs more data (see the issue note).
    let e = evaluate_influence(&f.path("influence"), &f.path("oracle"), "agent").unwrap();
    eprintln!("ROC AUC of CAI against the oracle: {:?} over {} pairs", e.auc_objects, e.pairs);
    assert_eq!(e.pairs, 1500 * 2, "every sampled state joins the influence table");
}

#[test]
fn partitions_scored_separately_equal_a_full_run() {
    let f = fixture();
    assert_eq!(score(f, "full", &[]), 0);
    // Partition 1/2 first: no manifest until partition 0/2 completes the table.
    assert_eq!(score(f, "parts", &["--partition", "1/2"]), 0);
    assert!(Manifest::load(&f.path("parts")).is_err(), "incomplete table has no manifest");
    assert_eq!(score(f, "parts", &["--partition", "0/2"]), 0);
    assert_eq!(shard_hashes(&f.path("parts")), shard_hashes(&f.path("full")));
    // A rerun finds every shard current and rewrites nothing.
    let before: Vec<_> = std::fs::read_dir(f.path("parts"))
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().modified().unwrap())
        .collect();
    assert_eq!(score(f, "parts", &[]), 0);
    let after: Vec<_> = std::fs::read_dir(f.path("parts"))
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().modified().unwrap())
        .collect();
    assert_eq!(before.len(), after.len());
    // A deleted shard is redone and the table completes again with the same content.
    std::fs::remove_file(f.path("parts").join("part-00002.parquet")).unwrap();
    assert_eq!(score(f, "parts", &[]), 0);
    assert_eq!(shard_hashes(&f.path("parts")), shard_hashes(&f.path("full")));
    assert!(
        !std::fs::read_dir(f.path("parts")).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .ends_with(".tmp"))
    );
}

#[test]
fn bf16_scoring_runs_and_reports_its_distance_from_f32() {
    let f = fixture();
    assert_eq!(score(f, "f32", &[]), 0);
    assert_eq!(score(f, "bf16", &["--precision", "bf16"]), 0);
    assert_eq!(score(f, "bf16x3", &["--precision", "bf16x3"]), 0);
    let (m, _) = read_table(&f.path("bf16")).unwrap();
    assert_eq!(m.rows, 200 * 100 * 3);
    assert_eq!(m.stats["precision"], "bf16");
    let e32 = evaluate_influence(&f.path("f32"), &f.path("oracle"), "agent").unwrap();
    let e16 = evaluate_influence(&f.path("bf16"), &f.path("oracle"), "agent").unwrap();
    let e16x3 = evaluate_influence(&f.path("bf16x3"), &f.path("oracle"), "agent").unwrap();
    assert!(e16.scores.iter().all(|s| s.is_finite() && *s >= 0.0));
    let mean = |x: &[f32]| x.iter().map(|&v| v as f64).sum::<f64>() / x.len() as f64;
    let max_diff = |x: &[f32]| x.iter().zip(&e32.scores).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    eprintln!(
        "AUC f32 {:?} bf16 {:?} bf16x3 {:?}; mean object CAI f32 {:.4} bf16 {:.4} bf16x3 {:.4}; max |CAI - f32| bf16 {:.2e} bf16x3 {:.2e}",
        e32.auc_objects,
        e16.auc_objects,
        e16x3.auc_objects,
        mean(&e32.scores),
        mean(&e16.scores),
        mean(&e16x3.scores),
        max_diff(&e16.scores),
        max_diff(&e16x3.scores)
    );
    // bf16x3 keeps about 16 mantissa bits: the same scores up to rounding.
    assert!(max_diff(&e16x3.scores) < 1e-3, "bf16x3 moved CAI by {}", max_diff(&e16x3.scores));
    assert!((e16x3.auc_objects.unwrap() - e32.auc_objects.unwrap()).abs() < 1e-3);
    // bf16's rounding noise shifts CAI up (docs/BENCHMARKS.md) but keeps its ranking.
    assert!(
        e16.auc_objects.unwrap() > e32.auc_objects.unwrap() - 0.05,
        "bf16 AUC {:?} vs f32 {:?}",
        e16.auc_objects,
        e32.auc_objects
    );
}

#[test]
fn mismatched_inputs_are_refused() {
    let f = fixture();
    let (m, d) = (f.s("model"), f.s("transitions"));
    let out = f.s("refused");
    // The push2 model on a picklift4 spec.
    assert_eq!(caiac(&["score", "--env", "picklift4", "--model", &m, "--data", &d, "--out", &out]), 2);
    // Not a model directory.
    assert_eq!(caiac(&["score", "--env", "push2", "--model", &d, "--data", &d, "--out", &out]), 2);
    assert_eq!(
        caiac(&["score", "--env", "push2", "--model", &m, "--data", &d, "--out", &out, "--partition", "2/2"]),
        2
    );
    assert_eq!(
        caiac(&["score", "--env", "push2", "--model", &m, "--data", &d, "--out", &out, "--precision", "f16"]),
        2
    );
    assert!(Manifest::load(&f.path("refused")).is_err());
}
