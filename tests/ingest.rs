//! Ingest of every input format from generated fixtures, through the `caiac ingest` command:
//! row counts, schema, episode structure, and one test per class of bad input asserting the
//! message and that no output is left behind.

use arrow::array::{AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use caiac_integration_tests::*;
use caiac_pipeline::data::table::{Manifest, read_table};
use caiac_pipeline::stages::ingest::{self, Format, IngestConfig, IngestError};
use caiac_schemas::{EnvSpec, TransitionsLayout};
use std::path::Path;

fn ingest_ok(env: &str, fixture: &str, out: &Path, extra: &[&str]) -> (Manifest, Vec<RecordBatch>) {
    let input = fixtures().join(fixture);
    let mut args = vec!["ingest", "--env", env, "--input", input.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    assert_eq!(caiac(&args), 0, "caiac {args:?}");
    read_table(out).unwrap()
}

fn concat(batches: &[RecordBatch]) -> RecordBatch {
    arrow::compute::concat_batches(&batches[0].schema(), batches).unwrap()
}

fn list_row(batch: &RecordBatch, col: &str, row: usize) -> Vec<f32> {
    let l = batch.column_by_name(col).unwrap().as_fixed_size_list();
    l.value(row).as_primitive::<Float32Type>().values().to_vec()
}

/// Checks what holds for every transitions table: layout matches the spec, `t` runs 0..len
/// within each episode, episodes are contiguous and end with exactly one terminated or
/// truncated flag, and `next_obs[t] == obs[t+1]` inside an episode when `chained`.
fn check_table(spec: &EnvSpec, m: &Manifest, batches: &[RecordBatch], chained: bool) {
    let b = concat(batches);
    let layout = TransitionsLayout::from_schema(&b.schema()).unwrap();
    assert_eq!(layout, TransitionsLayout::for_spec(spec, false));
    assert_eq!(m.metadata["caiac.env.hash"], spec.content_hash());
    assert_eq!(m.metadata["caiac.schema_version"], "1");
    let ep = b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>();
    let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
    let term = b.column_by_name("terminated").unwrap().as_boolean();
    let trunc = b.column_by_name("truncated").unwrap().as_boolean();
    for i in 0..b.num_rows() {
        let first = i == 0 || ep.value(i) != ep.value(i - 1);
        let last = i + 1 == b.num_rows() || ep.value(i + 1) != ep.value(i);
        if first {
            assert_eq!(t.value(i), 0, "row {i}");
        } else {
            assert_eq!(t.value(i), t.value(i - 1) + 1, "row {i}");
            assert!(ep.value(i) >= ep.value(i - 1));
        }
        let ended = term.value(i) || trunc.value(i);
        assert_eq!(ended, last, "row {i}: end flags only on an episode's last row");
        if chained && !last {
            assert_eq!(list_row(&b, "next_obs", i), list_row(&b, "obs", i + 1), "row {i}");
        }
    }
}

#[test]
fn d4rl_kitchen_keeps_30_dims_and_splits_at_terminals_and_timeouts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("kitchen").unwrap();
    let (m, batches) = ingest_ok("kitchen", "kitchen_d4rl.hdf5", &out, &[]);
    assert_eq!((m.episodes, m.rows), expected("kitchen_d4rl.hdf5"));
    check_table(&spec, &m, &batches, true);
    let b = concat(&batches);
    // Episode lengths 20, 15, 10 lose their last row (no next_observations in the file).
    let ep = b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>();
    let counts: Vec<usize> = (0..3).map(|e| ep.values().iter().filter(|&&x| x == e).count()).collect();
    assert_eq!(counts, [19, 14, 9]);
    // The first episode ended at a terminal whose next state the file does not hold: counted.
    assert_eq!(m.stats["terminal_rows_dropped"], 1);
    assert_eq!(list_row(&b, "obs", 0).len(), 30);
    assert!(no_leftovers(&out));
}

#[test]
fn d4rl_push2_uses_next_observations_and_goals() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("push2").unwrap();
    let (m, batches) = ingest_ok("push2", "push2_d4rl.hdf5", &out, &[]);
    assert_eq!((m.episodes, m.rows), expected("push2_d4rl.hdf5"));
    check_table(&spec, &m, &batches, false);
    let b = concat(&batches);
    // The achieved goal is computed from the observation with the spec's goal layout.
    for row in [0, 7, 19] {
        assert_eq!(list_row(&b, "achieved_goal", row), spec.achieved_goal(&list_row(&b, "obs", row)));
        assert_eq!(list_row(&b, "next_achieved_goal", row), spec.achieved_goal(&list_row(&b, "next_obs", row)));
    }
    assert!(b.column_by_name("truncated").unwrap().as_boolean().value(9));
}

#[test]
fn minari_dict_observations_with_goals() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("push2").unwrap();
    let (m, batches) = ingest_ok("push2", "push2_minari", &out, &[]);
    assert_eq!((m.episodes, m.rows), expected("push2_minari"));
    assert_eq!(m.metadata["caiac.source"], "ingest:minari:caiac/push2_minari-v0");
    check_table(&spec, &m, &batches, true);
    let b = concat(&batches);
    assert_eq!(list_row(&b, "achieved_goal", 3), spec.achieved_goal(&list_row(&b, "obs", 3)));
}

#[test]
fn minari_plain_observations_for_kitchen() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("kitchen").unwrap();
    let (m, batches) = ingest_ok("kitchen", "kitchen_minari", &out, &["--format", "minari"]);
    assert_eq!((m.episodes, m.rows), expected("kitchen_minari"));
    check_table(&spec, &m, &batches, true);
}

#[test]
fn npz_fetch_layout_recomputes_rewards() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let spec = EnvSpec::builtin("push2").unwrap();
    let (m, batches) = ingest_ok("push2", "push2.npz", &out, &[]);
    assert_eq!((m.episodes, m.rows), expected("push2.npz"));
    check_table(&spec, &m, &batches, true);
    let b = concat(&batches);
    let reward = b.column_by_name("reward").unwrap().as_primitive::<Float32Type>();
    // The fixture puts episode 0's goal at step 4 on the next achieved goal: reward 0 there.
    assert_eq!(reward.value(4), 0.0);
    assert_eq!(reward.values().iter().filter(|&&r| r == 0.0).count(), 1);
    for row in 0..b.num_rows() {
        let want = spec.reward(&list_row(&b, "next_achieved_goal", row), &list_row(&b, "desired_goal", row)).unwrap();
        assert_eq!(reward.value(row), want, "row {row}");
    }
}

#[test]
fn episodes_never_span_files_or_row_groups() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    // Episodes of 8, 9 and 10 rows: a new file starts once a file holds >= 10 rows, a row
    // group ends once it holds >= 5 rows, both only between episodes.
    let (m, _) = ingest_ok("push2", "push2_minari", &out, &["--rows-per-file", "10", "--rows-per-group", "5"]);
    let spans: Vec<(u64, u64, u64, u64)> =
        m.files.iter().map(|f| (f.first_episode, f.last_episode, f.rows, f.row_groups)).collect();
    assert_eq!(spans, [(0, 1, 17, 2), (2, 2, 10, 1)]);
    let mut seen = std::collections::HashSet::new();
    for f in &m.files {
        let path = out.join(&f.path);
        let builder =
            parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).unwrap())
                .unwrap();
        let groups = builder.metadata().num_row_groups();
        for g in 0..groups {
            let file = std::fs::File::open(&path).unwrap();
            let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
                .unwrap()
                .with_row_groups(vec![g])
                .build()
                .unwrap();
            let mut in_group = std::collections::HashSet::new();
            for b in reader {
                let b = b.unwrap();
                in_group
                    .extend(b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>().values().iter().copied());
            }
            for e in in_group {
                assert!(seen.insert(e), "episode {e} appears in more than one row group");
            }
        }
    }
    assert_eq!(seen.len(), 3);
}

#[test]
fn same_input_gives_identical_tables() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = ingest_ok("push2", "push2.npz", &dir.path().join("a"), &[]);
    let (b, _) = ingest_ok("push2", "push2.npz", &dir.path().join("b"), &[]);
    assert_eq!(a.content_hash(), b.content_hash());
    // Rerunning into the same directory replaces it with the same content.
    let (c, _) = ingest_ok("push2", "push2.npz", &dir.path().join("a"), &[]);
    assert_eq!(a, c);
}

/// Runs ingest on a bad fixture; asserts exit code 2, message parts, and no output.
fn assert_rejected(env: &str, fixture: &str, parts: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let input = fixtures().join(fixture);
    let spec = EnvSpec::builtin(env).unwrap();
    let config = IngestConfig {
        input: input.clone(),
        format: None,
        out: out.clone(),
        drop_invalid_episodes: false,
        ..IngestConfig::default()
    };
    let err = ingest::run(&spec, &config).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, IngestError::Input(_)), "{msg}");
    assert!(msg.contains(input.file_name().unwrap().to_str().unwrap()), "names the file: {msg}");
    for p in parts {
        assert!(msg.contains(p), "expected `{p}` in: {msg}");
    }
    assert!(!out.exists(), "no output after an error");
    assert!(no_leftovers(&out));
    // The command reports the same as a bad-input exit code.
    let args = ["ingest", "--env", env, "--input", input.to_str().unwrap(), "--out", out.to_str().unwrap()];
    assert_eq!(caiac(&args), 2);
    assert!(!out.exists());
}

#[test]
fn nan_values_are_located() {
    assert_rejected(
        "kitchen",
        "bad_nan_d4rl.hdf5",
        &["key `observations`", "episode 1", "NaN", "step 12 dim 5", "--drop-invalid-episodes"],
    );
    assert_rejected("push2", "bad_nan.npz", &["key `u`", "episode 2", "inf", "step 3 dim 1"]);
}

#[test]
fn wrong_dims_are_reported_with_the_expected_shape() {
    assert_rejected(
        "kitchen",
        "bad_dims_d4rl.hdf5",
        &["key `observations`", "[45, 59]", "expected [N, 60]", "kitchen"],
    );
    assert_rejected("push2", "bad_dims.npz", &["key `o`", "[3, 11, 33]", "expected [3, 11, 34]"]);
    // The right file under the wrong spec is a dims error too.
    assert_rejected("push2", "kitchen_d4rl.hdf5", &["key `observations`", "expected [N, 34]"]);
}

#[test]
fn missing_keys_are_named() {
    assert_rejected("kitchen", "bad_missing_d4rl.hdf5", &["key `actions`", "is missing"]);
    assert_rejected("push2", "bad_missing.npz", &["key `g`", "is missing", "found: "]);
    // A goal env needs desired goals, which a kitchen-style file lacks.
    assert_rejected("push2", "kitchen_minari", &["episode 0", "observations"]);
}

#[test]
fn ragged_episodes_are_reported() {
    assert_rejected("kitchen", "bad_ragged_d4rl.hdf5", &["key `rewards`", "44 rows", "observations has 45"]);
    assert_rejected(
        "push2",
        "bad_ragged_minari",
        &["key `episode_1/observations`", "episode 1", "ragged", "expected 10"],
    );
}

#[test]
fn drop_invalid_episodes_drops_and_counts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nan");
    let (m, batches) = ingest_ok("kitchen", "bad_nan_d4rl.hdf5", &out, &["--drop-invalid-episodes"]);
    assert_eq!(m.episodes, 2);
    assert_eq!(m.rows, 19 + 9);
    assert_eq!(m.stats["dropped_episodes"], 1);
    assert!(m.stats["dropped"][0]["reason"].as_str().unwrap().contains("NaN"));
    let ep = concat(&batches).column_by_name("episode").unwrap().as_primitive::<UInt64Type>().clone();
    assert!(!ep.values().contains(&1));
    let out = dir.path().join("ragged");
    let (m, _) = ingest_ok("push2", "bad_ragged_minari", &out, &["--drop-invalid-episodes"]);
    assert_eq!((m.episodes, m.stats["dropped_episodes"].as_u64().unwrap()), (2, 1));
}

#[test]
fn a_failed_ingest_keeps_the_previous_table() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let (good, _) = ingest_ok("kitchen", "kitchen_d4rl.hdf5", &out, &[]);
    let bad = fixtures().join("bad_nan_d4rl.hdf5");
    let args = ["ingest", "--env", "kitchen", "--input", bad.to_str().unwrap(), "--out", out.to_str().unwrap()];
    assert_eq!(caiac(&args), 2);
    assert_eq!(Manifest::load(&out).unwrap(), good);
    assert!(no_leftovers(&out));
}

#[test]
fn format_detection_and_bad_arguments() {
    assert_eq!(Format::detect(&fixtures().join("push2.npz")).unwrap(), Format::Npz);
    assert_eq!(Format::detect(&fixtures().join("push2_minari")).unwrap(), Format::Minari);
    assert_eq!(Format::detect(&fixtures().join("kitchen_d4rl.hdf5")).unwrap(), Format::D4rl);
    assert!(Format::detect(Path::new("data.csv")).unwrap_err().contains("--format"));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t");
    let o = out.to_str().unwrap();
    assert_eq!(caiac(&["ingest", "--env", "nope", "--input", "x.npz", "--out", o]), 2);
    assert_eq!(caiac(&["ingest", "--env", "push2", "--input", "/does/not/exist.npz", "--out", o]), 2);
    assert_eq!(caiac(&["ingest", "--env", "push2", "--format", "csv", "--input", "x", "--out", o]), 2);
    // A file that is not HDF5 at all.
    let npz_as_hdf5 = fixtures().join("push2.npz");
    assert_eq!(
        caiac(&["ingest", "--env", "push2", "--format", "d4rl", "--input", npz_as_hdf5.to_str().unwrap(), "--out", o]),
        2
    );
    assert!(!out.exists());
}

#[test]
fn help_lists_the_stages() {
    use clap::CommandFactory;
    let help = caiac::Cli::command().render_long_help().to_string();
    for stage in ["ingest", "collect", "train-model", "score", "augment", "validate"] {
        assert!(help.contains(stage), "{stage} in {help}");
    }
}

#[test]
fn native_libraries_work_from_the_command() {
    assert_eq!(caiac(&["doctor"]), 0);
}
