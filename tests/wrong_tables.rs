//! Every command given a table of the wrong kind (or a path that is not a table) refuses with
//! exit code 2 and a message naming the table: no panic, no exit 1.

use caiac_integration_tests::*;

fn args(parts: &[&dyn AsRef<std::ffi::OsStr>]) -> Vec<String> {
    parts.iter().map(|p| p.as_ref().to_string_lossy().into_owned()).collect()
}

#[test]
fn every_command_refuses_a_table_of_the_wrong_kind() {
    let root_dir = process_tempdir("caiac-wrong-tables-");
    let job_dir = root_dir.join("job");
    let job = root_dir.join("tiny.toml");
    std::fs::write(&job, tiny_job(&job_dir)).unwrap();
    assert_eq!(caiac(&["run", job.to_str().unwrap()]), 0, "the tiny job runs");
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
    let mut wrong = Vec::new();
    for (what, a) in &cases {
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        let code = caiac(&refs);
        if code != 2 {
            wrong.push(format!("{what}: exit {code}"));
        }
    }
    assert!(wrong.is_empty(), "expected exit 2 from every case:\n{}", wrong.join("\n"));
    assert!(!missing.exists(), "report must not create the directory it was given");
}
