//! Interop: Python's pyarrow and polars read ingest's output and compare it, value by value,
//! with the raw fixture read by h5py/numpy (`tests/interop/check_table.py`).

use caiac_integration_tests::*;
use caiac_schemas::EnvSpec;

fn ingest_and_check(env: &str, fixture: &str, format: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("transitions");
    let input = fixtures().join(fixture);
    // Several files and row groups, so readers must combine them.
    let args = [
        "ingest",
        "--env",
        env,
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--rows-per-file",
        "12",
        "--rows-per-group",
        "6",
    ];
    assert_eq!(caiac(&args), 0);
    let spec = EnvSpec::builtin(env).unwrap();
    let report = run_python(
        &root().join("tests/interop/check_table.py"),
        &[
            out.to_str().unwrap(),
            input.to_str().unwrap(),
            format,
            &spec.obs_dim.to_string(),
            &spec.action_dim.to_string(),
            &spec.goal_dim().to_string(),
        ],
    );
    assert!(report.contains("passed, 0 failed"), "{report}");
}

#[test]
fn pyarrow_and_polars_read_d4rl_kitchen() {
    ingest_and_check("kitchen", "kitchen_d4rl.hdf5", "d4rl");
}

#[test]
fn pyarrow_and_polars_read_d4rl_push2() {
    ingest_and_check("push2", "push2_d4rl.hdf5", "d4rl");
}

#[test]
fn pyarrow_and_polars_read_minari() {
    ingest_and_check("push2", "push2_minari", "minari");
    ingest_and_check("kitchen", "kitchen_minari", "minari");
}

#[test]
fn pyarrow_and_polars_read_npz() {
    ingest_and_check("push2", "push2.npz", "npz");
}
