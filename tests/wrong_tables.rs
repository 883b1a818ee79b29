//! Bad inputs and unsafe outputs, tried as an adversarial user would on a tiny job directory:
//! every command given a table of the wrong kind refuses with exit code 2 (no panic, no exit
//! 1); `--out` never deletes what the command did not write; a failed score leaves the old
//! table whole; readers read exactly the manifest's files; `caiac sql` cannot write.

use caiac_integration_tests::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use arrow::array::{Array, RecordBatch};
use arrow::datatypes::DataType;
use std::sync::Arc;

/// Rewrites the table part `part` with `change` applied to each batch, as another tool would,
/// and updates its manifest entry (hash; the checksum removed) so that only the content is wrong.
fn rewrite(part: &Path, change: &dyn Fn(&RecordBatch) -> RecordBatch) {
    let file = std::fs::File::open(part).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| change(&b.unwrap())).collect();
    let mut out = Vec::new();
    let mut w = parquet::arrow::ArrowWriter::try_new(&mut out, batches[0].schema(), None).unwrap();
    for b in &batches {
        w.write(b).unwrap();
    }
    w.close().unwrap();
    std::fs::write(part, out).unwrap();
    let sha = caiac_pipeline::data::table::sha256_file(part).unwrap();
    let name = part.file_name().unwrap().to_string_lossy().into_owned();
    edit_manifest(part, |m| {
        for f in m["files"].as_array_mut().unwrap() {
            if f["path"] == serde_json::json!(name) {
                f["sha256"] = serde_json::json!(sha);
            }
        }
        m.as_object_mut().unwrap().remove("checksum");
    });
}

/// `b` with column `name` replaced by `array` (of `data_type` when given, else the old type).
fn with_column(b: &RecordBatch, name: &str, array: Arc<dyn Array>, data_type: Option<DataType>) -> RecordBatch {
    let i = b.schema().index_of(name).unwrap();
    let mut fields: Vec<_> = b.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    if let Some(t) = data_type {
        fields[i] = fields[i].clone().with_data_type(t);
    }
    let mut columns = b.columns().to_vec();
    columns[i] = array;
    let schema = arrow::datatypes::Schema::new_with_metadata(fields, b.schema().metadata().clone());
    RecordBatch::try_new(Arc::new(schema), columns).unwrap()
}

/// One tiny job, run once per test process: (scratch root, job directory).
fn job() -> &'static (PathBuf, PathBuf) {
    static JOB: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    JOB.get_or_init(|| {
        let root_dir = process_tempdir("caiac-wrong-tables-");
        let job_dir = root_dir.join("job");
        let job = root_dir.join("tiny.toml");
        std::fs::write(&job, tiny_job(&job_dir)).unwrap();
        assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0, "the tiny job runs");
        (root_dir, job_dir)
    })
}

/// SHA-256 of every file under `dir`, by relative path.
fn snapshot(dir: &Path) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if path.is_dir() {
            out.extend(snapshot(&path).into_iter().map(|(n, h)| (format!("{name}/{n}"), h)));
        } else {
            out.push((name, caiac_pipeline::data::table::sha256_file(&path).unwrap()));
        }
    }
    out.sort();
    out
}

fn args(parts: &[&dyn AsRef<std::ffi::OsStr>]) -> Vec<String> {
    parts.iter().map(|p| p.as_ref().to_string_lossy().into_owned()).collect()
}

fn run(parts: &[&dyn AsRef<std::ffi::OsStr>]) -> i32 {
    let owned = args(parts);
    caiac(&owned.iter().map(String::as_str).collect::<Vec<_>>())
}

/// `caiac calibrate` with the model and transitions of job directory `job`, against `oracle`.
fn calibrate(job: &Path, oracle: &Path, extra: &[&str]) -> i32 {
    let mut argv = args(&[&"calibrate", &"--env", &"push2", &"--model", &job.join("model")]);
    argv.extend(args(&[&"--data", &job.join("transitions"), &"--oracle", &oracle]));
    argv.extend(extra.iter().map(|s| s.to_string()));
    caiac(&argv.iter().map(String::as_str).collect::<Vec<_>>())
}

/// Asserts that every case exited with 2, listing those that did not.
fn assert_all_exit_2(cases: &[(&str, i32)], what: &str) {
    let wrong: Vec<String> = cases.iter().filter(|(_, c)| *c != 2).map(|(w, c)| format!("{w}: exit {c}")).collect();
    assert!(wrong.is_empty(), "{what}:\n{}", wrong.join("\n"));
}

#[test]
fn outputs_never_replace_what_the_command_did_not_write() {
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-outputs-");
    let t = |name: &str| job_dir.join(name);
    // A user directory with a file of its own, a regular file, and the job directory.
    let user = scratch.join("user");
    std::fs::create_dir_all(&user).unwrap();
    std::fs::write(user.join("notes.txt"), "mine").unwrap();
    let file = scratch.join("file.txt");
    std::fs::write(&file, "mine").unwrap();
    let before = (snapshot(&user), snapshot(job_dir), std::fs::read(&file).unwrap());
    let cases: Vec<(&str, i32)> = vec![
        ("collect into a user directory", run(&[&"collect", &"--env", &"push2", &"--episodes", &"2", &"--out", &user])),
        ("collect into a regular file", run(&[&"collect", &"--env", &"push2", &"--episodes", &"2", &"--out", &file])),
        (
            "train-model into the job directory",
            run(&[
                &"train-model",
                &"--env",
                &"push2",
                &"--data",
                &t("transitions"),
                &"--out",
                job_dir,
                &"--steps",
                &"5",
            ]),
        ),
        (
            "train-model into a table",
            run(&[
                &"train-model",
                &"--env",
                &"push2",
                &"--data",
                &t("transitions"),
                &"--out",
                &t("oracle"),
                &"--steps",
                &"5",
            ]),
        ),
        (
            "score into its input",
            run(&[
                &"score",
                &"--env",
                &"push2",
                &"--model",
                &t("model"),
                &"--data",
                &t("transitions"),
                &"--out",
                &t("transitions"),
            ]),
        ),
        (
            "oracle into the directory holding its input",
            run(&[&"oracle", &"--env", &"push2", &"--data", &t("transitions"), &"--out", job_dir]),
        ),
        (
            "oracle into the transitions table",
            run(&[&"oracle", &"--env", &"push2", &"--data", &t("transitions"), &"--out", &t("transitions")]),
        ),
    ];
    assert_all_exit_2(&cases, "expected exit 2");
    assert_eq!((snapshot(&user), snapshot(job_dir), std::fs::read(&file).unwrap()), before, "nothing was changed");
}

#[test]
fn a_failed_score_leaves_the_old_table_whole() {
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-failed-score-");
    // A copy of the job's transitions table with its data file missing.
    let broken = scratch.join("transitions");
    std::fs::create_dir_all(&broken).unwrap();
    let manifest = caiac_pipeline::data::table::MANIFEST;
    std::fs::copy(job_dir.join("transitions").join(manifest), broken.join(manifest)).unwrap();
    // A copy of the complete influence table (the other tests read the job directory).
    let influence = scratch.join("influence");
    std::fs::create_dir_all(&influence).unwrap();
    for entry in std::fs::read_dir(job_dir.join("influence")).unwrap().flatten() {
        std::fs::copy(entry.path(), influence.join(entry.file_name())).unwrap();
    }
    let before = snapshot(&influence);
    let code = run(&[
        &"score",
        &"--env",
        &"push2",
        &"--model",
        &job_dir.join("model"),
        &"--data",
        &broken,
        &"--out",
        &influence,
        &"--seed",
        &"7",
    ]);
    assert_eq!(code, 2, "the missing part is the user's to fix");
    assert_eq!(snapshot(&influence), before, "the complete influence table is untouched");
}

#[test]
fn readers_read_exactly_the_manifest_and_sql_cannot_write() {
    let (_, job_dir) = job();
    // A copy of the job directory with a stray copy of a part in its transitions table.
    let copy = process_tempdir("caiac-stray-part-").join("job");
    std::fs::create_dir_all(copy.join("transitions")).unwrap();
    for entry in std::fs::read_dir(job_dir.join("transitions")).unwrap().flatten() {
        std::fs::copy(entry.path(), copy.join("transitions").join(entry.file_name())).unwrap();
    }
    std::fs::copy(copy.join("transitions/part-00000.parquet"), copy.join("transitions/part-00004.parquet")).unwrap();
    let rows = caiac_pipeline::data::table::Manifest::load(&copy.join("transitions")).unwrap().rows;
    let counted = caiac_pipeline::data::sql::query(&copy, "SELECT count(*) AS n FROM transitions").unwrap();
    let n = counted[0].column(0).as_any().downcast_ref::<arrow::array::Int64Array>().unwrap().value(0);
    assert_eq!(n as u64, rows, "the stray part is not read");
    let before = snapshot(&copy);
    let target = copy.join("copied.parquet");
    for query in [
        "INSERT INTO transitions SELECT * FROM transitions".to_string(),
        format!("COPY (SELECT 1 AS x) TO '{}'", target.display()),
        "CREATE TABLE x AS SELECT 1".to_string(),
    ] {
        assert_eq!(run(&[&"sql", &"--dir", &copy, &query]), 2, "{query}");
    }
    assert_eq!(snapshot(&copy), before, "sql wrote nothing");
}

#[test]
fn every_command_refuses_a_table_of_the_wrong_kind() {
    let (root_dir, job_dir) = job();
    let t = |name: &str| job_dir.join(name);
    let out = |name: &str| root_dir.join(name);
    // A job directory whose `transitions` is the influence table.
    let fake = root_dir.join("fake");
    std::fs::create_dir_all(&fake).unwrap();
    std::os::unix::fs::symlink(t("influence"), fake.join("transitions")).unwrap();
    std::os::unix::fs::symlink(t("counterfactuals"), fake.join("counterfactuals")).unwrap();
    let missing = root_dir.join("no-such-dir");
    let env: [&dyn AsRef<std::ffi::OsStr>; 2] = [&"--env", &"push2"];
    let with_env = |cmd: &str, rest: &[&dyn AsRef<std::ffi::OsStr>]| {
        let mut a = vec![cmd.to_string()];
        a.extend(args(&env));
        a.extend(args(rest));
        a
    };
    let cases: Vec<(&str, Vec<String>)> = vec![
        (
            "train-model on the influence table",
            with_env("train-model", &[&"--data", &t("influence"), &"--out", &out("m1"), &"--steps", &"10"]),
        ),
        (
            "train-model on the oracle table",
            with_env("train-model", &[&"--data", &t("oracle"), &"--out", &out("m2"), &"--steps", &"10"]),
        ),
        (
            "train-model with a zero-width layer",
            with_env("train-model", &[&"--data", &t("transitions"), &"--out", &out("m3"), &"--hidden", &"0"]),
        ),
        (
            "train-model with lr nan",
            with_env("train-model", &[&"--data", &t("transitions"), &"--out", &out("m4"), &"--lr", &"nan"]),
        ),
        (
            "score with a table as the model",
            with_env("score", &[&"--model", &t("transitions"), &"--data", &t("transitions"), &"--out", &out("i1")]),
        ),
        (
            "score on the influence table",
            with_env("score", &[&"--model", &t("model"), &"--data", &t("influence"), &"--out", &out("i2")]),
        ),
        (
            "score with theta nan",
            with_env(
                "score",
                &[&"--model", &t("model"), &"--data", &t("transitions"), &"--out", &out("i3"), &"--threshold", &"nan"],
            ),
        ),
        ("oracle on the influence table", with_env("oracle", &[&"--data", &t("influence"), &"--out", &out("o1")])),
        (
            "oracle with no sample",
            with_env("oracle", &[&"--data", &t("transitions"), &"--out", &out("o2"), &"--sample", &"0"]),
        ),
        (
            "calibrate with the influence table as the oracle",
            with_env(
                "calibrate",
                &[&"--model", &t("model"), &"--data", &t("transitions"), &"--oracle", &t("influence")],
            ),
        ),
        (
            "calibrate on the influence table as data",
            with_env("calibrate", &[&"--model", &t("model"), &"--data", &t("influence"), &"--oracle", &t("oracle")]),
        ),
        (
            "evaluate-influence with the oracle as influence",
            with_env("evaluate-influence", &[&"--influence", &t("oracle"), &"--oracle", &t("oracle")]),
        ),
        (
            "evaluate-influence with the influence as oracle",
            with_env("evaluate-influence", &[&"--influence", &t("influence"), &"--oracle", &t("influence")]),
        ),
        (
            "augment on the influence table as data",
            with_env("augment", &[&"--data", &t("influence"), &"--influence", &t("influence"), &"--out", &out("a1")]),
        ),
        (
            "augment with the transitions as influence",
            with_env(
                "augment",
                &[&"--data", &t("transitions"), &"--influence", &t("transitions"), &"--out", &out("a2")],
            ),
        ),
        (
            "validate with the influence table as transitions",
            with_env("validate", &[&"--dir", &fake, &"--sample", &"5"]),
        ),
        ("report on a directory that does not exist", with_env("report", &[&"--dir", &missing])),
        (
            "report with another env's spec",
            vec![
                "report".into(),
                "--env".into(),
                "picklift4".into(),
                "--dir".into(),
                job_dir.to_string_lossy().into_owned(),
            ],
        ),
        ("sql over a directory that does not exist", args(&[&"sql", &"--dir", &missing, &"SELECT 1"])),
    ];
    let codes: Vec<(&str, i32)> =
        cases.iter().map(|(what, a)| (*what, caiac(&a.iter().map(String::as_str).collect::<Vec<_>>()))).collect();
    assert_all_exit_2(&codes, "expected exit 2 from every case");
    assert!(!missing.exists(), "report must not create the directory it was given");
}

#[test]
fn tables_of_different_datasets_are_not_joined_and_damaged_parts_are_refused() {
    let (_, job_dir) = job();
    let t = |name: &str| job_dir.join(name);
    let other = process_tempdir("caiac-other-dataset-");
    let o = |name: &str| other.join(name);
    // Another dataset of the same shape, with its own oracle.
    assert_eq!(
        run(&[&"collect", &"--env", &"push2", &"--episodes", &"20", &"--seed", &"9", &"--out", &o("transitions")]),
        0
    );
    assert_eq!(
        run(&[&"oracle", &"--env", &"push2", &"--data", &o("transitions"), &"--sample", &"50", &"--out", &o("oracle")]),
        0
    );
    let cases: Vec<(&str, i32)> = vec![
        (
            "augment with an influence table scored from another dataset",
            run(&[
                &"augment",
                &"--env",
                &"push2",
                &"--data",
                &o("transitions"),
                &"--influence",
                &t("influence"),
                &"--out",
                &o("aug"),
            ]),
        ),
        ("calibrate with another dataset's oracle", calibrate(job_dir, &o("oracle"), &[])),
        (
            "evaluate-influence against another dataset's oracle",
            run(&[
                &"evaluate-influence",
                &"--env",
                &"push2",
                &"--influence",
                &t("influence"),
                &"--oracle",
                &o("oracle"),
            ]),
        ),
    ];
    assert_all_exit_2(&cases, "expected exit 2");
    // A bit flipped in a part of the other dataset: every reader refuses it.
    let part = o("transitions/part-00000.parquet");
    let mut bytes = std::fs::read(&part).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 1;
    std::fs::write(&part, bytes).unwrap();
    let damaged: Vec<(&str, i32)> = vec![
        (
            "train-model",
            run(&[
                &"train-model",
                &"--env",
                &"push2",
                &"--data",
                &o("transitions"),
                &"--out",
                &o("m"),
                &"--steps",
                &"5",
            ]),
        ),
        (
            "score",
            run(&[
                &"score",
                &"--env",
                &"push2",
                &"--model",
                &t("model"),
                &"--data",
                &o("transitions"),
                &"--out",
                &o("i"),
            ]),
        ),
        (
            "oracle",
            run(&[&"oracle", &"--env", &"push2", &"--data", &o("transitions"), &"--sample", &"5", &"--out", &o("o2")]),
        ),
    ];
    assert_all_exit_2(&damaged, "a damaged part must be refused");
    assert!(!o("m").exists() && !o("i").exists() && !o("o2").exists(), "nothing written from damaged input");
}

/// Child mode: run `caiac` with the arguments in `CAIAC_TEST_ARGS` (unit-separated); the
/// parent kills this process.
#[test]
fn child_runs_command_when_asked() {
    if let Ok(args) = std::env::var("CAIAC_TEST_ARGS") {
        std::process::exit(caiac(&args.split('\u{1f}').collect::<Vec<_>>()));
    }
}

fn spawn_command(args: &[String]) -> std::process::Child {
    std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "wrong_tables::child_runs_command_when_asked", "--nocapture", "--test-threads", "1"])
        .env("CAIAC_TEST_ARGS", args.join("\u{1f}"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

/// Kills `score` and `augment` at seeded random points while they replace complete tables,
/// then checks that every table directory holds either the old complete table or the new
/// complete one (never a mix), and that a rerun finishes with the new one.
#[test]
fn killed_score_and_augment_leave_the_old_or_the_new_table() {
    let (_, job_dir) = job();
    let work = process_tempdir("caiac-fault-injection-");
    let copy_dir = |from: &Path, to: &Path| {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap().flatten() {
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
    };
    let hash = |dir: &Path| caiac_pipeline::data::table::Manifest::load(dir).ok().map(|m| m.content_hash());
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let t = |name: &str| job_dir.join(name);
    // The new tables (seed 7), from uninterrupted runs, and how long those take.
    let reference = work.join("reference");
    let score_args = |out: &Path| -> Vec<String> {
        [
            "score",
            "--env",
            "push2",
            "--model",
            &s(&t("model")),
            "--data",
            &s(&t("transitions")),
            "--out",
            &s(out),
            "--seed",
            "7",
        ]
        .map(String::from)
        .to_vec()
    };
    let augment_args = |influence: &Path, out: &Path| -> Vec<String> {
        [
            "augment",
            "--env",
            "push2",
            "--data",
            &s(&t("transitions")),
            "--influence",
            &s(influence),
            "--out",
            &s(out),
            "--seed",
            "7",
        ]
        .map(String::from)
        .to_vec()
    };
    let timed = |args: Vec<String>| {
        let started = std::time::Instant::now();
        assert_eq!(spawn_command(&args).wait().unwrap().code(), Some(0), "{args:?}");
        started.elapsed()
    };
    let score_time = timed(score_args(&reference.join("influence")));
    let augment_time = timed(augment_args(&t("influence"), &reference));
    let new_influence = hash(&reference.join("influence")).unwrap();
    let new_tables = (hash(&reference.join("swap_plan")).unwrap(), hash(&reference.join("counterfactuals")).unwrap());
    let old_influence = hash(&t("influence")).unwrap();
    let old_tables = (hash(&t("swap_plan")).unwrap(), hash(&t("counterfactuals")).unwrap());
    let mut draw = 0x2545_f491_4f6c_dd1du64;
    let mut fraction = move || {
        draw ^= draw << 13;
        draw ^= draw >> 7;
        draw ^= draw << 17;
        (draw % 1000) as f64 / 1000.0 * 1.2
    };
    for round in 0..6 {
        // score over a complete table.
        let dir = work.join(format!("score-{round}"));
        copy_dir(&t("influence"), &dir.join("influence"));
        let mut child = spawn_command(&score_args(&dir.join("influence")));
        std::thread::sleep(score_time.mul_f64(fraction()));
        let _ = child.kill();
        let _ = child.wait();
        let got = hash(&dir.join("influence"));
        assert!(
            got == Some(old_influence.clone()) || got == Some(new_influence.clone()),
            "score round {round}: {got:?}"
        );
        let kind = if got == Some(old_influence.clone()) { "old" } else { "new" };
        eprintln!("score round {round}: killed with the {kind} table in place");
        assert_eq!(spawn_command(&score_args(&dir.join("influence"))).wait().unwrap().code(), Some(0));
        assert_eq!(
            hash(&dir.join("influence")),
            Some(new_influence.clone()),
            "score round {round}: the rerun finishes"
        );
        // augment over complete swap_plan and counterfactuals.
        let dir = work.join(format!("augment-{round}"));
        copy_dir(&t("swap_plan"), &dir.join("swap_plan"));
        copy_dir(&t("counterfactuals"), &dir.join("counterfactuals"));
        let mut child = spawn_command(&augment_args(&t("influence"), &dir));
        std::thread::sleep(augment_time.mul_f64(fraction()));
        let _ = child.kill();
        let _ = child.wait();
        let got = (hash(&dir.join("swap_plan")), hash(&dir.join("counterfactuals")));
        let old = (Some(old_tables.0.clone()), Some(old_tables.1.clone()));
        let new = (Some(new_tables.0.clone()), Some(new_tables.1.clone()));
        // Killed between the two moves into place: the plan is new and the counterfactuals
        // old; `caiac sql` refuses that pair (tested below) and a rerun repairs it.
        let between = (new.0.clone(), old.1.clone());
        assert!(got == old || got == new || got == between, "augment round {round}: {got:?}");
        eprintln!(
            "augment round {round}: killed with {}",
            if got == old {
                "the old tables"
            } else if got == new {
                "the new tables"
            } else {
                "a new plan beside old counterfactuals"
            }
        );
        if got == between {
            assert_eq!(run(&[&"sql", &"--dir", &dir, &"SELECT count(*) FROM counterfactuals"]), 2);
        }
        assert_eq!(spawn_command(&augment_args(&t("influence"), &dir)).wait().unwrap().code(), Some(0));
        assert_eq!(
            (hash(&dir.join("swap_plan")), hash(&dir.join("counterfactuals"))),
            new,
            "augment round {round}: the rerun finishes"
        );
    }
}

/// Copies a job directory (tables only, no hidden leftovers) so each damage case starts whole.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let name = entry.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        let path = entry.path();
        if path.is_dir() {
            copy_dir(&path, &to.join(&name));
        } else {
            std::fs::copy(&path, to.join(&name)).unwrap();
        }
    }
}

/// A command line that reads a damaged job copy (first path) and writes under a scratch dir.
type Reader = Box<dyn Fn(&Path, &Path) -> Vec<String>>;

/// The ways a table's part, or its manifest, can be damaged on disk; each one must be refused
/// by every stage that reads the table (exit 2), and nothing may be written from it.
const DAMAGES: [&str; 8] =
    ["truncated", "deleted", "bit-flipped", "foreign", "outside-path", "listed-twice", "rows-edited", "entry-deleted"];

/// Edits the manifest of the table holding `part`.
fn edit_manifest(part: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = part.parent().unwrap().join(caiac_pipeline::data::table::MANIFEST);
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

fn damage(part: &Path, how: &str, foreign: &Path) {
    match how {
        "truncated" => {
            let bytes = std::fs::read(part).unwrap();
            std::fs::write(part, &bytes[..bytes.len() * 2 / 3]).unwrap();
        }
        "deleted" => std::fs::remove_file(part).unwrap(),
        "bit-flipped" => {
            let mut bytes = std::fs::read(part).unwrap();
            let middle = bytes.len() / 2;
            bytes[middle] ^= 1;
            std::fs::write(part, bytes).unwrap();
        }
        // A valid Parquet part of the same schema, but not the file the manifest lists.
        "foreign" => {
            std::fs::copy(foreign, part).unwrap();
        }
        // The part moved out of the table and the manifest pointed at it there.
        "outside-path" => {
            let outside = part.parent().unwrap().parent().unwrap().parent().unwrap().join("outside.parquet");
            std::fs::rename(part, &outside).unwrap();
            edit_manifest(part, |m| m["files"][0]["path"] = serde_json::json!("../../outside.parquet"));
        }
        "listed-twice" => edit_manifest(part, |m| {
            let first = m["files"][0].clone();
            m["files"].as_array_mut().unwrap().push(first);
        }),
        "rows-edited" => edit_manifest(part, |m| m["rows"] = serde_json::json!(5)),
        // A file entry deleted with the totals made to agree: a consistent smaller table, which
        // only the manifest's checksum tells from the one caiac wrote.
        "entry-deleted" => edit_manifest(part, |m| {
            let files = m["files"].as_array_mut().unwrap();
            let gone = files.remove(0);
            let rows = m["rows"].as_u64().unwrap() - gone["rows"].as_u64().unwrap();
            let episodes = m["episodes"].as_u64().unwrap() - gone["episodes"].as_u64().unwrap();
            m["rows"] = serde_json::json!(rows);
            m["episodes"] = serde_json::json!(episodes);
        }),
        other => unreachable!("{other}"),
    }
}

#[test]
fn damaged_parts_are_refused_by_every_stage_that_reads_them() {
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-damaged-");
    // A foreign part: another dataset of the same shape.
    let other = scratch.join("other");
    assert_eq!(run(&[&"collect", &"--env", &"push2", &"--episodes", &"20", &"--seed", &"9", &"--out", &other]), 0);
    let mut wrong = Vec::new();
    for how in DAMAGES {
        // (table damaged, command that reads it)
        // (tables it reads, command): each command damaged once per table it reads.
        const ENV: [&str; 2] = ["--env", "push2"];
        let cmd = |parts: &[&str], paths: &[(&str, &Path)]| -> Vec<String> {
            let mut v: Vec<String> = parts.iter().map(|s| s.to_string()).collect();
            v.splice(1..1, ENV.iter().map(|s| s.to_string()));
            for (flag, p) in paths {
                v.push(flag.to_string());
                v.push(p.to_string_lossy().into_owned());
            }
            v
        };
        let commands: Vec<(&[&str], Reader)> = vec![
            (
                &["transitions"],
                Box::new(move |j: &Path, o: &Path| {
                    cmd(
                        &["train-model", "--steps", "5"],
                        &[("--data", &j.join("transitions")), ("--out", &o.join("m"))],
                    )
                }),
            ),
            (
                &["transitions"],
                Box::new(move |j: &Path, o: &Path| {
                    cmd(&["oracle", "--sample", "5"], &[("--data", &j.join("transitions")), ("--out", &o.join("o"))])
                }),
            ),
            (
                &["transitions"],
                Box::new(move |j: &Path, o: &Path| {
                    cmd(
                        &["score"],
                        &[("--model", &j.join("model")), ("--data", &j.join("transitions")), ("--out", &o.join("i"))],
                    )
                }),
            ),
            (
                &["transitions"],
                Box::new(move |j: &Path, _: &Path| {
                    cmd(
                        &["calibrate"],
                        &[
                            ("--model", &j.join("model")),
                            ("--data", &j.join("transitions")),
                            ("--oracle", &j.join("oracle")),
                        ],
                    )
                }),
            ),
            (
                &["transitions", "influence"],
                Box::new(move |j: &Path, o: &Path| {
                    cmd(
                        &["augment"],
                        &[
                            ("--data", &j.join("transitions")),
                            ("--influence", &j.join("influence")),
                            ("--out", &o.join("aug")),
                        ],
                    )
                }),
            ),
            (
                &["transitions", "counterfactuals"],
                Box::new(move |j: &Path, _: &Path| {
                    cmd(&["validate", "--sample", "5", "--rollouts", "4"], &[("--dir", j)])
                }),
            ),
            (
                &["influence", "oracle"],
                Box::new(move |j: &Path, _: &Path| {
                    cmd(
                        &["evaluate-influence"],
                        &[("--influence", &j.join("influence")), ("--oracle", &j.join("oracle"))],
                    )
                }),
            ),
        ];
        let mut readers: Vec<(&str, Reader)> = Vec::new();
        for (tables, command) in commands {
            let command: std::rc::Rc<dyn Fn(&Path, &Path) -> Vec<String>> = std::rc::Rc::from(command);
            for table in tables {
                let c = command.clone();
                readers.push((table, Box::new(move |j: &Path, o: &Path| c(j, o))));
            }
        }
        for table in ["transitions", "influence", "counterfactuals"] {
            readers.push((
                table,
                Box::new(move |j: &Path, _: &Path| {
                    let q = format!("SELECT count(*) FROM {table}");
                    vec!["sql".to_string(), "--dir".into(), j.to_string_lossy().into_owned(), q]
                }),
            ));
        }
        for (i, (table, command)) in readers.iter().enumerate() {
            let case = scratch.join(format!("{how}-{i}"));
            let copy = case.join("job");
            copy_dir(job_dir, &copy);
            let foreign = match *table {
                "transitions" => other.join("part-00000.parquet"),
                // Another valid part of the same table stands in for a foreign one.
                _ => {
                    let parts: Vec<_> = std::fs::read_dir(copy.join(table))
                        .unwrap()
                        .flatten()
                        .map(|e| e.path())
                        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
                        .collect();
                    parts.iter().max().unwrap().clone()
                }
            };
            // The table's first part (counterfactual parts are named by base file segment).
            let first = caiac_pipeline::data::table::Manifest::load(&copy.join(table)).unwrap().files[0].path.clone();
            let part = copy.join(table).join(first);
            if how == "foreign" && foreign == part {
                continue; // a one-part table has no other part to swap in
            }
            damage(&part, how, &foreign);
            let before = snapshot(&copy);
            let argv = command(&copy, &case);
            let code = caiac(&argv.iter().map(String::as_str).collect::<Vec<_>>());
            if code != 2 {
                wrong.push(format!("{how} {table}: `caiac {}` exited {code}", argv.join(" ")));
            }
            let written: Vec<_> = ["m", "o", "i", "aug"].iter().filter(|n| case.join(n).exists()).collect();
            if !written.is_empty() || snapshot(&copy) != before {
                wrong.push(format!("{how} {table}: `caiac {}` wrote {written:?} or changed the job", argv.join(" ")));
            }
        }
    }
    assert!(wrong.is_empty(), "damaged parts must be refused and nothing written:\n{}", wrong.join("\n"));
}

/// Round 3 of the data-safety review (issue 41, cases 1-5): a manifest's paths never lead out
/// of the table, `sql --out` writes only new files or its own results, a directory counts as
/// ours only through our listing, and a user's file inside one of our outputs is refused and
/// kept. Every case exits 2 and changes no byte of what was there before.
#[test]
fn nothing_outside_our_own_listing_is_ever_replaced() {
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-round3-");
    let copy = scratch.join("job");
    copy_dir(job_dir, &copy);
    let t = |name: &str| copy.join(name);
    // An export of our own to put a user's file into (the one command run before the snapshot;
    // without --env, the env is the one the tables record).
    let export = scratch.join("export");
    assert_eq!(run(&[&"export", &"--dir", &copy, &"--out", &export, &"--include", &"real"]), 0);

    // 1. Manifests naming a file outside the table (absolute, or leading up and out).
    let outside = scratch.join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::copy(t("transitions/part-00000.parquet"), outside.join("p.parquet")).unwrap();
    let escaping: Vec<PathBuf> = [outside.join("p.parquet").display().to_string(), "../../outside/p.parquet".into()]
        .iter()
        .enumerate()
        .map(|(i, path)| {
            let table = scratch.join(format!("escape-{i}")).join("transitions");
            copy_dir(&t("transitions"), &table);
            let manifest_path = table.join(caiac_pipeline::data::table::MANIFEST);
            let mut m: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&manifest_path).unwrap()).unwrap();
            m["files"][0]["path"] = serde_json::json!(path);
            std::fs::write(&manifest_path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
            table
        })
        .collect();
    // 2. A user's CSV file.
    let user_csv = scratch.join("existing.csv");
    std::fs::write(&user_csv, "mine\n").unwrap();
    // 3. Hidden entries and files named like parts, which are not our marker.
    let hidden = scratch.join("hidden");
    std::fs::create_dir_all(hidden.join(".git")).unwrap();
    std::fs::write(hidden.join(".git/HEAD"), "ref").unwrap();
    std::fs::write(hidden.join(".env"), "KEY=1").unwrap();
    let notes = scratch.join("notes");
    std::fs::create_dir_all(&notes).unwrap();
    std::fs::write(notes.join("part-notes.json"), "{}").unwrap();
    std::fs::remove_dir_all(t("validation")).unwrap();
    std::fs::create_dir_all(t("validation")).unwrap();
    std::fs::write(t("validation/.notes"), "mine").unwrap();
    // 4. and 5. A user's file in the report, a table, a model and an export.
    std::fs::write(t("report/chapter.tex"), "mine").unwrap();
    std::fs::write(t("oracle/NOTES.md"), "mine").unwrap();
    std::fs::write(t("model/notes.txt"), "mine").unwrap();
    std::fs::write(export.join("README.md"), "mine").unwrap();
    let before = snapshot(&scratch);

    let mut cases: Vec<(String, i32)> = Vec::new();
    for table in &escaping {
        let out = table.parent().unwrap().join("influence");
        let code = run(&[&"score", &"--env", &"push2", &"--model", &t("model"), &"--data", table, &"--out", &out]);
        cases.push((format!("score on {}", table.display()), code));
        let model = table.parent().unwrap().join("model");
        let code = run(&[&"train-model", &"--env", &"push2", &"--data", table, &"--out", &model, &"--steps", &"5"]);
        cases.push((format!("train-model on {}", table.display()), code));
        let code = run(&[&"sql", &"--dir", &table.parent().unwrap(), &"SELECT count(*) FROM transitions"]);
        cases.push((format!("sql on {}", table.display()), code));
    }
    for (what, out) in [
        ("sql --out over a part of an input", t("transitions/part-00000.parquet")),
        ("sql --out into a table", t("transitions/extra.parquet")),
        ("sql --out over a user's file", user_csv.clone()),
    ] {
        cases.push((what.into(), run(&[&"sql", &"--dir", &copy, &"--out", &out, &"SELECT episode FROM transitions"])));
    }
    for (what, out) in [("collect into .git and .env", &hidden), ("collect into part-notes.json", &notes)] {
        cases.push((what.into(), run(&[&"collect", &"--env", &"push2", &"--episodes", &"2", &"--out", out])));
    }
    cases.push((
        "validate into a directory holding .notes".into(),
        run(&[&"validate", &"--env", &"push2", &"--dir", &copy, &"--sample", &"2"]),
    ));
    cases.push(("report over chapter.tex".into(), run(&[&"report", &"--env", &"push2", &"--dir", &copy])));
    cases.push((
        "oracle over a table holding NOTES.md".into(),
        run(&[&"oracle", &"--env", &"push2", &"--data", &t("transitions"), &"--out", &t("oracle"), &"--sample", &"20"]),
    ));
    cases.push((
        "train-model over a model holding notes.txt".into(),
        run(&[
            &"train-model",
            &"--env",
            &"push2",
            &"--data",
            &t("transitions"),
            &"--out",
            &t("model"),
            &"--steps",
            &"5",
        ]),
    ));
    cases.push((
        "export over an export holding README.md".into(),
        run(&[&"export", &"--env", &"push2", &"--dir", &copy, &"--out", &export, &"--include", &"real"]),
    ));
    let cases: Vec<(&str, i32)> = cases.iter().map(|(w, c)| (w.as_str(), *c)).collect();
    assert_all_exit_2(&cases, "expected exit 2");
    assert_eq!(snapshot(&scratch), before, "no byte changed, nothing added");
    assert!(no_leftovers(&export) && no_leftovers(&t("model")) && no_leftovers(&t("report")));
}

/// Round 3, cases 6-8 and 14: settings outside their domain and diverged training are refused
/// (exit 2) and write nothing.
#[test]
fn nonsense_settings_and_diverged_training_write_nothing() {
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-round3-flags-");
    let copy = scratch.join("job");
    copy_dir(job_dir, &copy);
    let t = |name: &str| copy.join(name);
    std::fs::remove_dir_all(t("validation")).unwrap();
    let before = snapshot(&copy);
    let mut cases: Vec<(&str, i32)> = Vec::new();
    for (what, flag, value) in [
        ("validate --ridge NaN", "--ridge", "NaN"),
        ("validate --ridge -1", "--ridge", "-1"),
        ("validate --action-noise NaN", "--action-noise", "NaN"),
        ("validate --action-noise -1", "--action-noise", "-1"),
    ] {
        cases.push((what, run(&[&"validate", &"--env", &"push2", &"--dir", &copy, &flag, &value])));
    }
    for actions in ["0", "1"] {
        cases.push(("calibrate --actions 0 or 1", calibrate(&copy, &t("oracle"), &["--actions", actions])));
    }
    let model = scratch.join("model");
    let code = run(&[
        &"train-model",
        &"--env",
        &"push2",
        &"--data",
        &t("transitions"),
        &"--out",
        &model,
        &"--lr",
        &"1e30",
        &"--steps",
        &"20",
    ]);
    cases.push(("train-model --lr 1e30", code));
    let job = scratch.join("empty-dir.toml");
    std::fs::write(&job, tiny_job(Path::new("x")).replace("dir = \"x\"", "dir = \"\"")).unwrap();
    cases.push(("a job with dir = \"\"", run(&[&"run", &job])));
    assert_all_exit_2(&cases, "expected exit 2");
    assert!(!model.exists() && no_leftovers(&model), "a diverged model is not written");
    assert_eq!(snapshot(&copy), before, "nothing written");
}

/// A part rewritten by another tool, its manifest entry updated to match (so hashes and row
/// counts agree): `t` with a gap or a repeat, `t` of another integer type, a NaN in `obs`.
/// The stages that read every row (train-model, score, train-policy) refuse each with exit 2
/// and write nothing.
#[test]
fn rewritten_parts_with_bad_episodes_or_values_are_refused() {
    use arrow::array::{AsArray, FixedSizeListArray, Float32Array, UInt32Array};
    use arrow::datatypes::UInt32Type;
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-rewritten-");
    let shift_t = |b: &RecordBatch, to: u32| {
        let mut t: Vec<u32> = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>().values().to_vec();
        t[1] = to;
        with_column(b, "t", Arc::new(UInt32Array::from(t)), None)
    };
    type Change<'a> = Box<dyn Fn(&RecordBatch) -> RecordBatch + 'a>;
    let damages: Vec<(&str, Change)> = vec![
        ("a gap in t", Box::new(move |b: &RecordBatch| shift_t(b, 2))),
        ("a repeated t", Box::new(move |b: &RecordBatch| shift_t(b, 0))),
        (
            "t as Int64",
            Box::new(move |b: &RecordBatch| {
                let t = arrow::compute::cast(b.column_by_name("t").unwrap(), &DataType::Int64).unwrap();
                with_column(b, "t", t, Some(DataType::Int64))
            }),
        ),
        (
            "NaN in obs",
            Box::new(move |b: &RecordBatch| {
                let obs = b.column_by_name("obs").unwrap().as_fixed_size_list().clone();
                let mut values = obs.values().as_primitive::<arrow::datatypes::Float32Type>().values().to_vec();
                values[3] = f32::NAN;
                let (field, width) = match obs.data_type() {
                    DataType::FixedSizeList(f, w) => (f.clone(), *w),
                    _ => unreachable!(),
                };
                let array = FixedSizeListArray::new(field, width, Arc::new(Float32Array::from(values)), None);
                with_column(b, "obs", Arc::new(array), None)
            }),
        ),
    ];
    let mut wrong = Vec::new();
    for (i, (what, change)) in damages.iter().enumerate() {
        let copy = scratch.join(format!("case-{i}"));
        copy_dir(job_dir, &copy);
        rewrite(&copy.join("transitions/part-00000.parquet"), change.as_ref());
        let before = snapshot(&copy);
        let out = scratch.join(format!("out-{i}"));
        let cases: Vec<(&str, Vec<String>)> = [("train-model", "m"), ("score", "i"), ("train-policy", "p")]
            .map(|(stage, o)| (stage, reader_argv(stage, &copy, &out.join(o))))
            .into();
        for (stage, argv) in cases {
            let code = caiac(&argv.iter().map(String::as_str).collect::<Vec<_>>());
            if code != 2 {
                wrong.push(format!("{what}: {stage} exited {code}"));
            }
        }
        // (score keeps the shards it finished in its `.i.partial` staging sibling, to resume.)
        if ["m", "i", "p"].iter().any(|n| out.join(n).exists()) || snapshot(&copy) != before {
            wrong.push(format!("{what}: something was written"));
        }
    }
    assert!(wrong.is_empty(), "rewritten parts must be refused:\n{}", wrong.join("\n"));
}

/// The command line of a stage that reads the job copy `copy`'s transitions, writing `out`
/// (train-model, score, oracle over every row, train-policy, export of the real rows).
fn reader_argv(reader: &str, copy: &Path, out: &Path) -> Vec<String> {
    let t = copy.join("transitions");
    match reader {
        "train-model" => args(&[&"train-model", &"--env", &"push2", &"--data", &t, &"--out", &out, &"--steps", &"5"]),
        "score" => {
            args(&[&"score", &"--env", &"push2", &"--model", &copy.join("model"), &"--data", &t, &"--out", &out])
        }
        "oracle" => args(&[&"oracle", &"--env", &"push2", &"--data", &t, &"--sample", &"1000000", &"--out", &out]),
        "train-policy" => args(&[
            &"train-policy",
            &"--env",
            &"push2",
            &"--dir",
            &copy,
            &"--variant",
            &"none",
            &"--steps",
            &"5",
            &"--out",
            &out,
        ]),
        "export" => args(&[&"export", &"--dir", &copy, &"--include", &"real", &"--out", &out]),
        other => unreachable!("{other}"),
    }
}

/// The property test of damaged tables: random damages (a gap or a repeat in `t`, a row moved
/// into another episode, a NaN or an infinity at a random place of a column the reader reads,
/// a column of another type) at random rows of a random part of the transitions table, each
/// given to a random stage that reads it (train-model, score, oracle, train-policy, export).
/// The part is rewritten with its manifest entry updated, so only the content is wrong. None
/// may exit 0 or panic (exit 2 names the input), and nothing may be written. The seed is
/// printed on failure; `CAIAC_DAMAGE_SEED` replays or varies it.
#[test]
fn randomly_damaged_tables_are_refused_by_every_reader() {
    use arrow::array::{AsArray, FixedSizeListArray, Float32Array, Float64Array, UInt32Array, UInt64Array};
    use arrow::datatypes::{Float32Type, Float64Type, UInt32Type, UInt64Type};
    use caiac_pipeline::rng::Rng;
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-random-damage-");
    let seed: u64 = std::env::var("CAIAC_DAMAGE_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(41);
    let mut rng = Rng::seed_from_u64(seed);
    let parts: Vec<PathBuf> = {
        let m = caiac_pipeline::data::table::Manifest::load(&job_dir.join("transitions")).unwrap();
        m.files.iter().map(|f| PathBuf::from(&f.path)).collect()
    };
    // (reader, the float columns it reads)
    let readers: [(&str, &[&str]); 5] = [
        ("train-model", &["obs", "action", "next_obs"]),
        ("score", &["obs"]),
        ("oracle", &["qpos", "qvel"]),
        ("train-policy", &["obs", "action", "next_obs", "desired_goal", "next_achieved_goal"]),
        ("export", &["obs", "action", "next_obs", "reward", "achieved_goal", "desired_goal"]),
    ];
    let damages = ["gap in t", "repeated t", "row moved to another episode", "not finite", "another type"];
    let mut wrong = Vec::new();
    for case in 0..10 {
        let (reader, floats) = readers[rng.below(readers.len() as u64) as usize];
        let damage = damages[rng.below(damages.len() as u64) as usize];
        let part_name = &parts[rng.below(parts.len() as u64) as usize];
        let column = floats[rng.below(floats.len() as u64) as usize];
        let (pick_row, pick_value) = (rng.next_u64(), rng.next_u64());
        let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][(pick_value % 3) as usize];
        let what = format!("case {case}: {damage} ({column}) in {} for {reader}", part_name.display());
        let copy = scratch.join(format!("case-{case}"));
        copy_dir(job_dir, &copy);
        let change = |b: &RecordBatch| -> RecordBatch {
            let row = (pick_row % b.num_rows() as u64) as usize;
            let ts = || b.column_by_name("t").unwrap().as_primitive::<UInt32Type>().values().to_vec();
            match damage {
                "gap in t" | "repeated t" => {
                    let mut t = ts();
                    t[row] = match (damage, t[row]) {
                        ("gap in t", v) => v + 1,
                        (_, 0) => 1,
                        (_, v) => v - 1,
                    };
                    with_column(b, "t", Arc::new(UInt32Array::from(t)), None)
                }
                "row moved to another episode" => {
                    let mut e = b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>().values().to_vec();
                    let other = e.iter().copied().find(|&x| x != e[row]).unwrap_or(e[row] + 1_000_000);
                    e[row] = other;
                    with_column(b, "episode", Arc::new(UInt64Array::from(e)), None)
                }
                "not finite" => {
                    let array = b.column_by_name(column).unwrap();
                    // The float values: a fixed-size list's, or the plain column's (reward).
                    let values = match array.data_type() {
                        DataType::FixedSizeList(..) => array.as_fixed_size_list().values().clone(),
                        _ => array.clone(),
                    };
                    let at = (pick_value as usize / 3) % values.len();
                    let values: Arc<dyn Array> = match values.data_type() {
                        DataType::Float32 => {
                            let mut v = values.as_primitive::<Float32Type>().values().to_vec();
                            v[at] = bad as f32;
                            Arc::new(Float32Array::from(v))
                        }
                        _ => {
                            let mut v = values.as_primitive::<Float64Type>().values().to_vec();
                            v[at] = bad;
                            Arc::new(Float64Array::from(v))
                        }
                    };
                    let damaged: Arc<dyn Array> = match array.data_type() {
                        DataType::FixedSizeList(f, w) => Arc::new(FixedSizeListArray::new(f.clone(), *w, values, None)),
                        _ => values,
                    };
                    with_column(b, column, damaged, None)
                }
                _ => {
                    // `t` as Int64, or a float column as strings.
                    if pick_value % 2 == 0 {
                        let t = arrow::compute::cast(b.column_by_name("t").unwrap(), &DataType::Int64).unwrap();
                        with_column(b, "t", t, Some(DataType::Int64))
                    } else {
                        let text: Vec<String> = (0..b.num_rows()).map(|r| format!("row {r}")).collect();
                        let array = Arc::new(arrow::array::StringArray::from(text));
                        with_column(b, column, array, Some(DataType::Utf8))
                    }
                }
            }
        };
        rewrite(&copy.join("transitions").join(part_name), &change);
        let before = snapshot(&copy);
        let out = scratch.join(format!("out-{case}"));
        let argv = reader_argv(reader, &copy, &out);
        let code = caiac(&argv.iter().map(String::as_str).collect::<Vec<_>>());
        if code != 2 {
            wrong.push(format!("{what}: `caiac {}` exited {code}", argv.join(" ")));
        }
        if out.exists() || snapshot(&copy) != before {
            wrong.push(format!("{what}: something was written"));
        }
    }
    assert!(wrong.is_empty(), "randomly damaged tables must be refused (seed {seed}):\n{}", wrong.join("\n"));
}

/// Round 3's cases 12, 13 and 16 as a user meets them: an export of counterfactuals derived
/// from another dataset, dataset ids Minari would refuse, and flag values whose memory or time
/// would explode. Each exits 2 before any work and writes nothing.
#[test]
fn exports_of_mixed_tables_bad_ids_and_unbounded_flags_are_refused() {
    let (_, job_dir) = job();
    let scratch = process_tempdir("caiac-round3-rest-");
    let copy = scratch.join("job");
    copy_dir(job_dir, &copy);
    let t = |name: &str| copy.join(name);
    let before = snapshot(&copy);
    let out = scratch.join("out");
    let mut cases: Vec<(&str, i32)> = vec![
        ("export --dataset-id \"\"", run(&[&"export", &"--dir", &copy, &"--out", &out, &"--dataset-id", &""])),
        (
            "export --dataset-id with a path",
            run(&[&"export", &"--dir", &copy, &"--out", &out, &"--dataset-id", &"not a valid id/../../x"]),
        ),
        (
            "augment --max-redraws 4294967295",
            run(&[
                &"augment",
                &"--env",
                &"push2",
                &"--data",
                &t("transitions"),
                &"--influence",
                &t("influence"),
                &"--out",
                &out,
                &"--max-redraws",
                &"4294967295",
            ]),
        ),
        (
            "augment --memory-mib 0",
            run(&[
                &"augment",
                &"--env",
                &"push2",
                &"--data",
                &t("transitions"),
                &"--influence",
                &t("influence"),
                &"--out",
                &out,
                &"--memory-mib",
                &"0",
            ]),
        ),
        (
            "train-model --batch-size 1000000000000",
            run(&[
                &"train-model",
                &"--env",
                &"push2",
                &"--data",
                &t("transitions"),
                &"--out",
                &out,
                &"--batch-size",
                &"1000000000000",
            ]),
        ),
        (
            "score --actions 100000000000",
            run(&[
                &"score",
                &"--env",
                &"push2",
                &"--model",
                &t("model"),
                &"--data",
                &t("transitions"),
                &"--out",
                &out,
                &"--actions",
                &"100000000000",
            ]),
        ),
        (
            "oracle --actions 100000000000",
            run(&[
                &"oracle",
                &"--env",
                &"push2",
                &"--data",
                &t("transitions"),
                &"--out",
                &out,
                &"--actions",
                &"100000000000",
            ]),
        ),
    ];
    // Counterfactuals of another dataset beside these transitions (case 12).
    let mixed = scratch.join("mixed");
    copy_dir(job_dir, &mixed);
    std::fs::remove_dir_all(mixed.join("transitions")).unwrap();
    let other = mixed.join("transitions");
    assert_eq!(run(&[&"collect", &"--env", &"push2", &"--episodes", &"20", &"--seed", &"9", &"--out", &other]), 0);
    cases.push(("export of counterfactuals from another dataset", run(&[&"export", &"--dir", &mixed, &"--out", &out])));
    assert_all_exit_2(&cases, "expected exit 2");
    assert!(!out.exists(), "nothing written");
    assert_eq!(snapshot(&copy), before, "the job is unchanged");
}
