//! Minari's Arrow (and Parquet) storage, in and out: datasets written by the `minari` package
//! itself in each storage (tests/fixtures/make_minari_fixtures.py) ingest into the same rows as
//! the same episodes in its HDF5 storage; `caiac export --format minari-arrow` writes a dataset
//! that `minari.MinariDataset` loads (tests/interop/check_minari_arrow.py, in Python) and that
//! ingests back into the job's rows bit for bit; bad episode files are refused by file, column
//! and episode, writing nothing.

use crate::minari::minari_fixture;
use arrow::array::{Array, RecordBatch};
use caiac_integration_tests::*;
use caiac_pipeline::data::table::Manifest;
use std::path::Path;

/// `caiac ingest --env ENV --input RAW --out OUT [EXTRA...]`'s exit code.
fn ingest(env: &str, raw: &Path, out: &Path, extra: &[&str]) -> i32 {
    let mut args = vec!["ingest", "--env", env, "--input", raw.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend(extra);
    caiac(&args)
}

/// A table's rows as one batch.
fn rows(dir: &Path) -> RecordBatch {
    let (_, batches) = caiac_pipeline::data::table::read_table(dir).unwrap();
    arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
}

/// Table `b`'s first rows (all of them when `n` is `None`) are table `a`'s rows bit for bit,
/// column by column (every column of `a`; the schemas' metadata, which names the source, may
/// differ).
fn assert_same_rows(a: &Path, b: &Path, n: Option<usize>) {
    let (a, b) = (rows(a), rows(b));
    let n = n.unwrap_or(a.num_rows());
    assert_eq!(a.num_rows(), n, "table a has {} rows", a.num_rows());
    assert!(b.num_rows() >= n, "table b has {} rows, fewer than {n}", b.num_rows());
    for field in a.schema().fields() {
        let name = field.name();
        let col_b = b.column_by_name(name).unwrap_or_else(|| panic!("table b has no column {name}"));
        assert_eq!(a.column_by_name(name).unwrap().to_data(), col_b.slice(0, n).to_data(), "column {name} differs");
    }
}

/// Copies a directory tree.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

#[test]
fn arrow_and_parquet_storage_ingest_as_the_hdf5_storage_does() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: [(&str, &str, &[&str]); 2] = [
        ("push2", "push2_hdf5", &["push2_arrow", "push2_parquet"]),
        ("kitchen-minari", "kitchen_v2_small_hdf5", &["kitchen_v2_small_arrow"]),
    ];
    for (env, hdf5, others) in cases {
        let want = tmp.path().join(hdf5);
        assert_eq!(ingest(env, &minari_fixture(hdf5), &want, &[]), 0, "{hdf5}");
        for other in others {
            // The storage is detected from data/metadata.json's data_format.
            let got = tmp.path().join(other);
            assert_eq!(ingest(env, &minari_fixture(other), &got, &[]), 0, "{other}");
            assert_eq!(Manifest::load(&got).unwrap().stats["format"], "minari-arrow", "{other}");
            assert_same_rows(&want, &got, None);
        }
    }
    // Named explicitly, too; HDF5 storage named as Arrow is refused with the flag to pass.
    let named = tmp.path().join("named");
    assert_eq!(ingest("push2", &minari_fixture("push2_arrow"), &named, &["--format", "minari-arrow"]), 0);
    assert_same_rows(&tmp.path().join("push2_hdf5"), &named, None);
    let config = caiac_pipeline::stages::ingest::IngestConfig {
        input: minari_fixture("push2_hdf5"),
        format: Some(caiac_pipeline::stages::ingest::Format::MinariArrow),
        out: tmp.path().join("refused"),
        ..Default::default()
    };
    let msg = caiac_pipeline::stages::ingest::run(&caiac_schemas::EnvSpec::builtin("push2").unwrap(), &config)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("data_format") && msg.contains("`hdf5`") && msg.contains("--format minari"), "{msg}");
    // Another task set gets the spec for its tasks, as in HDF5 storage.
    let out = tmp.path().join("mixed");
    assert_eq!(ingest("kitchen-minari", &minari_fixture("kitchen_v2_mixed_arrow"), &out, &[]), 0);
    let spec = caiac_schemas::EnvSpec::builtin("kitchen-minari[bottom burner,light switch,microwave,kettle]").unwrap();
    Manifest::load(&out).unwrap().check_spec(&spec, &out).unwrap();
}

/// Exports the job directory `dir` in Arrow storage into `out` (extra flags appended), checks
/// it in Python, and ingests it back: the real rows come back bit for bit.
fn export_check_and_ingest_back(env: &str, dir: &Path, out: &Path, extra: &[&str]) -> Manifest {
    let mut args = vec!["export", "--env", env, "--format", "minari-arrow", "--dir", dir.to_str().unwrap()];
    args.extend(["--out", out.to_str().unwrap()]);
    args.extend(extra);
    assert_eq!(caiac(&args), 0);
    let check = run_python(
        &root().join("tests/interop/check_minari_arrow.py"),
        &["export", env, out.to_str().unwrap(), dir.to_str().unwrap()],
    );
    assert!(check.contains(&format!("ok export-arrow {env}")), "{check}");
    let again = out.with_extension("ingested");
    assert_eq!(ingest(env, out, &again, &["--format", "minari-arrow"]), 0);
    let real = Manifest::load(&dir.join("transitions")).unwrap();
    assert_same_rows(&dir.join("transitions"), &again, Some(real.rows as usize));
    Manifest::load(&again).unwrap()
}

#[test]
fn an_arrow_export_loads_in_minari_and_ingests_back_bit_for_bit() {
    let _alone = alone();
    let tmp = tempfile::tempdir().unwrap();
    // A small job over the Arrow fixture (ingest, train, score, augment), for counterfactuals.
    let dir = tmp.path().join("job");
    let text = format!(
        "name = \"push2-arrow\"\nenv = \"push2\"\ndir = \"{}\"\n\n[ingest]\ninput = \"{}\"\n\n[train]\nsteps = 200\nbatch_size = 64\neval_every = 100\n\n[score]\nactions = 8\nthreshold = 5.0\n\n[augment]\nwindow = 2\ncopies = 1\nswap_prob = 1.0\n",
        dir.display(),
        minari_fixture("push2_arrow").display()
    );
    let job = tmp.path().join("job.toml");
    std::fs::write(&job, text).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0);
    let (real, cf) =
        (Manifest::load(&dir.join("transitions")).unwrap(), Manifest::load(&dir.join("counterfactuals")).unwrap());
    assert!(cf.rows > 0, "the job made counterfactuals to export");
    let out = tmp.path().join("exported");
    let again = export_check_and_ingest_back("push2", &dir, &out, &[]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("data/metadata.json")).unwrap()).unwrap();
    let windows = meta["caiac"]["counterfactual_episodes"].as_u64().unwrap();
    assert_eq!(again.episodes, real.episodes + windows);
    assert_eq!(meta["total_episodes"].as_u64(), Some(again.episodes));
    // A rerun replaces its own export whole (here with fewer windows: no stale episode left).
    export_check_and_ingest_back("push2", &dir, &out, &["--max-windows", "3"]);
    assert!(!out.join(format!("data/{}", real.episodes + 3)).exists());
    assert!(no_leftovers(&out));

    // Per-task goal structs (FrankaKitchen-v1) in the source layout: the real rows only.
    let kitchen = tmp.path().join("kitchen");
    assert_eq!(
        ingest("kitchen-minari", &minari_fixture("kitchen_v2_small_arrow"), &kitchen.join("transitions"), &[]),
        0
    );
    export_check_and_ingest_back(
        "kitchen-minari",
        &kitchen,
        &tmp.path().join("kitchen-exported"),
        &["--include", "real"],
    );
}

/// Rewrites episode `episode`'s files in an Arrow dataset copy as a broken writer would.
const BREAK: &str = r#"
import json, sys
import numpy as np
import pyarrow as pa, pyarrow.ipc as ipc
mode, ep = sys.argv[1], sys.argv[2]
path = ep + "/part-0.arrow"
t = ipc.open_file(path).read_all()
if mode == "ragged":
    m = json.load(open(ep + "/metadata.json"))
    m["total_steps"] += 1
    json.dump(m, open(ep + "/metadata.json", "w"))
    sys.exit(0)
if mode == "missing":
    t = t.remove_column(t.schema.get_field_index("actions"))
if mode == "width":
    obs = t.column("observations").combine_chunks()
    o = np.asarray(obs.field("observation").flatten()).reshape(len(obs), -1)[:, :33]
    narrow = pa.FixedSizeListArray.from_arrays(pa.array(o.reshape(-1)), 33)
    new = pa.StructArray.from_arrays([narrow, obs.field("achieved_goal"), obs.field("desired_goal")],
                                     names=["observation", "achieved_goal", "desired_goal"])
    t = t.set_column(t.schema.get_field_index("observations"), "observations", new)
with ipc.new_file(path, t.schema) as w:
    w.write_table(t)
"#;

#[test]
fn a_broken_episode_file_is_named_by_file_column_and_episode_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let script = tmp.path().join("break.py");
    std::fs::write(&script, BREAK).unwrap();
    let cases = [
        ("missing", 2, vec!["data/2/part-0.arrow", "key `actions`", "episode 2", "is missing", "found: observations"]),
        ("width", 1, vec!["data/1/part-0.arrow", "key `observations`", "episode 1", "expected [T+1, 34]"]),
        ("ragged", 3, vec!["data/3/metadata.json", "key `total_steps`", "episode 3", "21 rows", "ragged"]),
    ];
    for (mode, episode, parts) in cases {
        let raw = tmp.path().join(mode);
        copy_tree(&minari_fixture("push2_arrow"), &raw);
        run_python(&script, &[mode, raw.join(format!("data/{episode}")).to_str().unwrap()]);
        let out = tmp.path().join(format!("{mode}-transitions"));
        let msg = ingest_error("push2", &raw, &out);
        for part in parts {
            assert!(msg.contains(part), "{mode}: `{part}` missing from: {msg}");
        }
        assert_eq!(ingest("push2", &raw, &out, &[]), 2, "{mode}");
        assert!(!out.exists() && no_leftovers(&out), "{mode}: nothing is written");
        if mode == "ragged" {
            // The episode's own problem: it can be dropped.
            assert_eq!(ingest("push2", &raw, &out, &["--drop-invalid-episodes"]), 0);
            let m = Manifest::load(&out).unwrap();
            assert_eq!((m.episodes, m.stats["dropped_episodes"].as_u64()), (7, Some(1)));
        }
    }
}
