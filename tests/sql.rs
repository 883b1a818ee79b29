//! `caiac sql` over a job directory: tables registered by name, results printed or written.

use arrow::array::AsArray;
use arrow::datatypes::{Float64Type, Int64Type};
use caiac_integration_tests::*;

#[test]
fn job_tables_are_queryable_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let job = dir.path();
    let (t, o) = (job.join("transitions"), job.join("oracle"));
    assert_eq!(
        caiac(&["collect", "--env", "push2", "--episodes", "5", "--seed", "2", "--out", t.to_str().unwrap()]),
        0
    );
    assert_eq!(
        caiac(&[
            "oracle",
            "--env",
            "push2",
            "--data",
            t.to_str().unwrap(),
            "--sample",
            "60",
            "--actions",
            "8",
            "--out",
            o.to_str().unwrap()
        ]),
        0
    );
    // A leftover of an interrupted write is not a table and is not read.
    std::fs::create_dir_all(job.join(".influence.tmp")).unwrap();

    let b =
        caiac_pipeline::data::sql::query(job, "SELECT count(*) AS n, count(DISTINCT episode) AS e FROM transitions")
            .unwrap();
    assert_eq!(b[0].column(0).as_primitive::<Int64Type>().value(0), 500);
    assert_eq!(b[0].column(1).as_primitive::<Int64Type>().value(0), 5);

    let q = "SELECT CAST(entity AS VARCHAR) AS entity, avg(CAST(influenced AS DOUBLE)) AS f FROM oracle GROUP BY 1 ORDER BY 1";
    let b = caiac_pipeline::data::sql::query(job, q).unwrap();
    let b = arrow::compute::concat_batches(&b[0].schema(), &b).unwrap();
    let names = arrow::compute::cast(b.column(0), &arrow::datatypes::DataType::Utf8).unwrap();
    assert_eq!(names.as_string::<i32>().value(0), "agent");
    assert_eq!(b.column(1).as_primitive::<Float64Type>().value(0), 1.0);
    assert_eq!(b.num_rows(), 3);

    // Joins across tables work on the shared keys.
    let q = "SELECT count(*) FROM oracle o JOIN transitions t ON o.episode = t.episode AND o.t = t.t";
    let b = caiac_pipeline::data::sql::query(job, q).unwrap();
    assert_eq!(b[0].column(0).as_primitive::<Int64Type>().value(0), 180);

    // The command prints, or writes CSV / Parquet.
    let j = job.to_str().unwrap();
    assert_eq!(caiac(&["sql", "--dir", j, "SELECT episode, count(*) FROM transitions GROUP BY episode"]), 0);
    let csv = job.join("per_episode.csv");
    assert_eq!(
        caiac(&[
            "sql",
            "--dir",
            j,
            "--out",
            csv.to_str().unwrap(),
            "SELECT episode, count(*) AS n FROM transitions GROUP BY episode ORDER BY episode"
        ]),
        0
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().next(), Some("episode,n"));
    assert_eq!(text.lines().count(), 6);
    let pq = job.join("per_episode.parquet");
    assert_eq!(caiac(&["sql", "--dir", j, "--out", pq.to_str().unwrap(), "SELECT episode FROM transitions"]), 0);
    assert!(pq.exists());

    // Bad input: an unknown table, bad SQL, a directory without tables, a bad extension.
    assert_eq!(caiac(&["sql", "--dir", j, "SELECT * FROM counterfactuals"]), 2);
    assert_eq!(caiac(&["sql", "--dir", j, "SELEC 1"]), 2);
    assert_eq!(caiac(&["sql", "--dir", t.to_str().unwrap(), "SELECT 1"]), 2);
    assert_eq!(caiac(&["sql", "--dir", j, "--out", job.join("x.txt").to_str().unwrap(), "SELECT 1"]), 2);
}
