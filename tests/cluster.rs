//! The SQL stages on Ballista: a scheduler and executors started from our code (in this test
//! process, and as separate processes), against the in-process results on collected data.

use arrow::array::RecordBatch;
use caiac_integration_tests::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Child mode: run `caiac` with the arguments in `CAIAC_TEST_ARGS` (tab-separated) and exit.
#[test]
fn child_runs_caiac_when_asked() {
    if let Ok(args) = std::env::var("CAIAC_TEST_ARGS") {
        let args: Vec<&str> = args.split('\t').collect();
        std::process::exit(caiac(&args));
    }
}

fn spawn_caiac(args: &[&str]) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "cluster::child_runs_caiac_when_asked", "--nocapture", "--test-threads", "1"])
        .env("CAIAC_TEST_ARGS", args.join("\t"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// A port nothing listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Waits until something accepts connections on `port` of this host.
fn wait_for_port(port: u16) {
    wait_for("127.0.0.1", port);
}

/// A small collected push2 job directory: transitions, a briefly trained model's influence,
/// an oracle sample.
fn collected_job(dir: &Path) {
    let p = |name: &str| dir.join(name).to_string_lossy().into_owned();
    let env = ["--env", "push2"];
    let ok = |args: &[&str]| assert_eq!(caiac(args), 0, "caiac {args:?}");
    // Four files of three episodes: the materialization's cluster tasks split by file.
    let collect = ["--episodes", "12", "--seed", "5", "--rows-per-file", "300", "--out"];
    ok(&[&["collect"][..], &env, &collect, &[&p("transitions")]].concat());
    ok(&[&["train-model"][..], &env, &["--data", &p("transitions"), "--out", &p("model"), "--steps", "200"]].concat());
    ok(&[
        &["score"][..],
        &env,
        &["--model", &p("model"), "--data", &p("transitions"), "--out", &p("influence"), "--actions", "8"],
    ]
    .concat());
    ok(&[
        &["oracle"][..],
        &env,
        &["--data", &p("transitions"), "--sample", "60", "--actions", "8", "--out", &p("oracle")],
    ]
    .concat());
}

/// `caiac augment` from `job`'s transitions and influence into `out`, with `extra` flags.
fn augment(job: &Path, out: &Path, extra: &[&str]) -> i32 {
    let (t, i, o) = (job.join("transitions"), job.join("influence"), out.to_string_lossy().into_owned());
    let mut args = vec![
        "augment",
        "--env",
        "push2",
        "--data",
        t.to_str().unwrap(),
        "--influence",
        i.to_str().unwrap(),
        "--out",
        &o,
        "--copies",
        "2",
        "--replay",
        "false",
        "--cluster-partitions",
        "2",
    ];
    args.extend_from_slice(extra);
    caiac(&args)
}

/// A table's rows, files concatenated.
fn rows(dir: &Path) -> RecordBatch {
    let (_, batches) = caiac_pipeline::data::table::read_table(dir).unwrap();
    arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
}

fn assert_same_tables(a: &Path, b: &Path) {
    for table in ["swap_plan", "counterfactuals"] {
        let (x, y) = (rows(&a.join(table)), rows(&b.join(table)));
        assert_eq!(x.num_rows(), y.num_rows(), "{table}: row counts");
        assert_eq!(x.schema(), y.schema(), "{table}: schemas");
        for (i, f) in x.schema().fields().iter().enumerate() {
            assert_eq!(x.column(i), y.column(i), "{table}: column {}", f.name());
        }
    }
}

/// The README's example queries over a push2 job directory.
const README_QUERIES: &[&str] = &[
    "SELECT CAST(entity AS VARCHAR) AS entity, avg(CAST(controlled AS DOUBLE)) AS share_controlled FROM influence GROUP BY 1 ORDER BY 1",
    "SELECT CAST(entity AS VARCHAR) AS entity, count(DISTINCT (donor_episode, donor_t)) AS donor_windows, count(*) AS swaps FROM swap_plan GROUP BY 1 ORDER BY 1",
    "SELECT episode, count(DISTINCT \"window\") AS windows, count(*) AS rows FROM counterfactuals GROUP BY episode ORDER BY episode",
    "SELECT CAST(i.entity AS VARCHAR) AS entity, o.influenced, avg(i.cai) AS mean_cai, count(*) AS n FROM influence i JOIN oracle o USING (episode, t, entity) GROUP BY 1, 2 ORDER BY 1, 2",
];

fn printed(batches: &[RecordBatch]) -> String {
    arrow::util::pretty::pretty_format_batches(batches).unwrap().to_string()
}

/// One job directory for both tests (built once: collecting and scoring take a while).
fn shared_job() -> &'static Path {
    static JOB: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    JOB.get_or_init(|| {
        let dir = process_tempdir("caiac-cluster-");
        collected_job(&dir);
        // The in-process reference: the Arrow materialization, and the SQL one.
        assert_eq!(augment(&dir, &dir, &[]), 0);
        assert_eq!(augment(&dir, &dir.join("local-sql"), &["--materialize", "sql"]), 0);
        dir
    })
}

/// A scheduler and an executor on threads of this test process.
fn in_process_cluster() -> String {
    static URL: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    URL.get_or_init(|| {
        let port = free_port();
        std::thread::spawn(move || {
            caiac_pipeline::data::cluster::run_scheduler(
                &caiac_pipeline::data::cluster::SchedulerOptions {
                    bind_host: "127.0.0.1".into(),
                    port,
                    external_host: None,
                    task_max_failures: 4,
                    executor_timeout_seconds: 180,
                    shuffle_cleanup_seconds: 300,
                },
                &caiac_pipeline::stages::cluster_extensions(),
            )
        });
        wait_for_port(port);
        let (flight, grpc) = (free_port(), free_port());
        std::thread::spawn(move || {
            caiac_pipeline::data::cluster::run_executor(
                &caiac_pipeline::data::cluster::ExecutorOptions {
                    scheduler_host: "127.0.0.1".into(),
                    scheduler_port: port,
                    bind_host: "127.0.0.1".into(),
                    external_host: None,
                    port: flight,
                    grpc_port: grpc,
                    vcores: 2,
                    work_dir: None,
                    heartbeat_seconds: 60,
                },
                &caiac_pipeline::stages::cluster_extensions(),
            )
        });
        wait_for_port(flight);
        format!("df://127.0.0.1:{port}")
    })
    .clone()
}

#[test]
fn the_cluster_gives_the_in_process_plan_counterfactuals_and_queries() {
    let job = shared_job();
    let url = in_process_cluster();
    // The SQL materialization in-process equals the Arrow path, goals and rewards included.
    assert_same_tables(job, &job.join("local-sql"));
    // The swap plan and the SQL materialization on the cluster.
    let out = job.join("cluster");
    assert_eq!(augment(job, &out, &["--cluster", &url, "--materialize", "sql"]), 0);
    assert_same_tables(job, &out);
    // The plan and the Arrow materialization's gather and splice tasks on the cluster: the
    // in-process files, byte for byte.
    let out = job.join("cluster-arrow");
    assert_eq!(augment(job, &out, &["--cluster", &url]), 0);
    for table in ["swap_plan", "counterfactuals"] {
        assert!(table_bytes(&job.join(table)) == table_bytes(&out.join(table)), "{table}: the files differ");
    }
    // `caiac sql` on the cluster prints what it prints in-process.
    let engine = caiac_pipeline::data::cluster::SqlEngine::new(Some(url.clone()), 2);
    for q in README_QUERIES {
        let local = caiac_pipeline::data::sql::query(job, q).unwrap();
        let remote = caiac_pipeline::data::sql::query_on(&engine, job, q).unwrap();
        assert_eq!(printed(&local), printed(&remote), "{q}");
    }
    assert_eq!(caiac(&["sql", "--dir", job.to_str().unwrap(), "--cluster", &url, README_QUERIES[0]]), 0);
}

#[test]
fn an_unreachable_scheduler_is_a_clear_error_and_writes_nothing() {
    let job = shared_job();
    let out = job.join("unreachable");
    let url = format!("df://127.0.0.1:{}", free_port());
    assert_eq!(augment(job, &out, &["--cluster", &url]), 2);
    assert!(!out.join("swap_plan").exists() && !out.join("counterfactuals").exists());
    assert_eq!(caiac(&["sql", "--dir", job.to_str().unwrap(), "--cluster", "localhost:1", "SELECT 1"]), 2);
    // A port where something else listens (here: a server that answers every connection with
    // a line of text) is named as not a scheduler instead of a query that never finishes.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let other = format!("df://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for mut conn in listener.incoming().flatten() {
            use std::io::Write;
            let _ = conn.write_all(b"HTTP/1.1 400 Bad Request\r\n\r\n");
        }
    });
    assert_eq!(caiac(&["sql", "--dir", job.to_str().unwrap(), "--cluster", &other, "SELECT 1"]), 2);
    let engine = caiac_pipeline::data::cluster::SqlEngine::new(Some(other.clone()), 2);
    let err = caiac_pipeline::data::sql::query_on(&engine, job, "SELECT 1").unwrap_err().to_string();
    assert!(err.contains(&other) && err.contains("Ballista scheduler"), "{err}");
    // An executor pointed at no scheduler is the user's to fix: exit 2, before Ballista starts.
    let scheduler = format!("127.0.0.1:{}", free_port());
    assert_eq!(caiac(&["cluster", "executor", "--scheduler", &scheduler]), 2);
}

/// `augment` with the SQL plan and the `materialize` materialization from `job` into `out` on
/// the cluster at `url`, `victim` (an executor) killed 300 ms in. Returns the exit code; a
/// failed run must have written no table.
fn augment_killing(job: &Path, out: &Path, url: &str, materialize: &'static str, mut victim: Child) -> i32 {
    let (job2, out2, url2) = (job.to_path_buf(), out.to_path_buf(), url.to_string());
    // A deadline: a Ballista job whose executor is lost at the wrong moment can wait on the
    // scheduler forever (apache/datafusion-ballista#2226); the run must end either way.
    let running = std::thread::spawn(move || {
        augment(&job2, &out2, &["--cluster", &url2, "--materialize", materialize, "--cluster-timeout", "120"])
    });
    std::thread::sleep(Duration::from_millis(300));
    assert!(!running.is_finished(), "the run is under way when the executor is killed");
    victim.kill().unwrap();
    victim.wait().unwrap();
    let code = running.join().unwrap();
    eprintln!("augment with an executor killed after 300 ms: exit code {code}");
    if code != 0 {
        assert!(!out.join("swap_plan").exists() && !out.join("counterfactuals").exists(), "no partial table");
    }
    code
}

struct Killed(Vec<Child>);
impl Drop for Killed {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn separate_processes_give_the_same_tables_and_a_lost_executor_never_a_partial_table() {
    let job = shared_job();
    let port = free_port();
    let port_s = port.to_string();
    // Shuffle files are deleted 2 s after each job (the client fetches this small result in
    // well under that).
    let mut procs = Killed(vec![spawn_caiac(&[
        "cluster",
        "scheduler",
        "--port",
        &port_s,
        "--executor-timeout",
        "6",
        "--shuffle-cleanup-after",
        "2",
    ])]);
    wait_for_port(port);
    let scheduler = format!("127.0.0.1:{port}");
    let mut flights = Vec::new();
    let mut work_dirs = Vec::new();
    for i in 0..2 {
        let (flight, grpc) = (free_port(), free_port());
        let (f, g) = (flight.to_string(), grpc.to_string());
        let work_dir = job.join(format!("work-{i}"));
        std::fs::create_dir_all(&work_dir).unwrap();
        procs.0.push(spawn_caiac(&[
            "cluster",
            "executor",
            "--scheduler",
            &scheduler,
            "--port",
            &f,
            "--grpc-port",
            &g,
            "--vcores",
            "1",
            "--heartbeat",
            "2",
            "--work-dir",
            &work_dir.to_string_lossy(),
        ]));
        flights.push(flight);
        work_dirs.push(work_dir);
    }
    for &f in &flights {
        wait_for_port(f);
    }
    let url = format!("df://{scheduler}");
    let out = job.join("two-executors");
    assert_eq!(augment(job, &out, &["--cluster", &url, "--materialize", "sql"]), 0);
    assert_same_tables(job, &out);
    // --shuffle-cleanup-after: the executors' shuffle files are gone soon after the jobs.
    let started = Instant::now();
    while work_dirs.iter().any(|d| holds_a_file(d)) {
        assert!(started.elapsed() < Duration::from_secs(30), "shuffle files left 30 s after the jobs: {work_dirs:?}");
        std::thread::sleep(Duration::from_millis(200));
    }

    // One executor killed while a run is under way: the run either fails with a message or
    // succeeds on the other executor; the tables are complete and right, or absent.
    let out = job.join("killed");
    if augment_killing(job, &out, &url, "sql", procs.0.remove(1)) == 0 {
        assert_same_tables(job, &out);
    }

    // Every executor gone: the job waits on the scheduler for one to register, and the run
    // gives up at its deadline with a message, writing nothing.
    for mut executor in procs.0.drain(1..) {
        executor.kill().unwrap();
        executor.wait().unwrap();
    }
    let out = job.join("no-executors");
    let started = Instant::now();
    let code = augment(job, &out, &["--cluster", &url, "--materialize", "sql", "--cluster-timeout", "3"]);
    assert_eq!(code, 2, "a run past its --cluster-timeout fails as the user's to act on");
    assert!(started.elapsed() < Duration::from_secs(60), "the deadline ends the run: {:?}", started.elapsed());
    assert!(!out.join("swap_plan").exists() && !out.join("counterfactuals").exists(), "nothing written");
}

/// Hosts of their own on this machine: network namespaces, each with its own address on one
/// bridge and its own loopback; the root namespace (where the client runs) holds the bridge's
/// address. Files stay shared, as a job directory on a shared file system is. Removed on drop.
struct Hosts {
    namespaces: Vec<String>,
    bridge: String,
    subnet: String,
}

impl Hosts {
    /// `n` hosts, or why this machine cannot make them (network namespaces need root, or
    /// CAP_NET_ADMIN, and iproute2's `ip`).
    fn new(n: usize) -> Result<Hosts, String> {
        let id = std::process::id() % 100_000;
        let subnet = format!("10.213.{}", id % 250);
        let mut hosts = Hosts { namespaces: Vec::new(), bridge: format!("cb{id}"), subnet };
        let ip = |args: &[&str]| -> Result<(), String> {
            let out = Command::new("ip").args(args).output().map_err(|e| format!("ip: {e}"))?;
            if out.status.success() {
                Ok(())
            } else {
                Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
            }
        };
        ip(&["link", "add", &hosts.bridge, "type", "bridge"])?;
        ip(&["link", "set", &hosts.bridge, "up"])?;
        ip(&["addr", "add", &format!("{}.1/24", hosts.subnet), "dev", &hosts.bridge])?;
        for i in 0..n {
            let (ns, veth) = (format!("caiac-{id}-host{i}"), format!("cv{id}h{i}"));
            ip(&["netns", "add", &ns])?;
            hosts.namespaces.push(ns.clone());
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
            ip(&["link", "add", &veth, "type", "veth", "peer", "name", "eth0", "netns", &ns])?;
            ip(&["link", "set", &veth, "master", &hosts.bridge])?;
            ip(&["link", "set", &veth, "up"])?;
            ip(&["-n", &ns, "addr", "add", &format!("{}/24", hosts.addr(i)), "dev", "eth0"])?;
            ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
        }
        Ok(hosts)
    }

    /// Host `i`'s address.
    fn addr(&self, i: usize) -> String {
        format!("{}.{}", self.subnet, i + 2)
    }

    /// `caiac args` on host `i` (`ip netns exec` execs the test binary: killing the child
    /// kills the process on that host).
    fn spawn_caiac(&self, i: usize, args: &[&str]) -> Child {
        Command::new("ip")
            .args(["netns", "exec", &self.namespaces[i]])
            .arg(std::env::current_exe().unwrap())
            .args(["--exact", "cluster::child_runs_caiac_when_asked", "--nocapture", "--test-threads", "1"])
            .env("CAIAC_TEST_ARGS", args.join("\t"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in &self.namespaces {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
        let _ = Command::new("ip").args(["link", "del", &self.bridge]).status();
    }
}

/// Waits until something accepts connections on `host:port`.
fn wait_for(host: &str, port: u16) {
    let started = Instant::now();
    while std::net::TcpStream::connect((host, port)).is_err() {
        assert!(started.elapsed() < Duration::from_secs(60), "nothing listens on {host}:{port} after 60 s");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A table's data files by name with their bytes, and its manifest's content hash (the
/// manifest itself names the run's own paths and settings).
fn table_bytes(dir: &Path) -> (Vec<(PathBuf, Vec<u8>)>, String) {
    let manifest = caiac_pipeline::data::table::Manifest::load(dir).unwrap();
    let data = files(dir).into_iter().filter(|(p, _)| p.extension().is_some_and(|e| e == "parquet")).collect();
    (data, manifest.content_hash())
}

/// Every file under `dir`, relative, with its bytes.
fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// Whether a directory tree holds any file.
fn holds_a_file(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .map(|rd| rd.flatten().any(|e| if e.path().is_dir() { holds_a_file(&e.path()) } else { true }))
        .unwrap_or(false)
}

#[test]
fn separate_hosts_give_the_in_process_files_byte_for_byte_and_survive_a_killed_executor() {
    let hosts = match Hosts::new(3) {
        Ok(h) => h,
        Err(why) => {
            // Not a pass: said on stderr, so that a run without root shows what it skipped.
            eprintln!("SKIPPED: this machine cannot make network namespaces ({why}); run the tests as root");
            return;
        }
    };
    let job = shared_job();
    let (scheduler_host, port) = (hosts.addr(0), 50080);
    let port_s = port.to_string();
    let mut procs = Killed(vec![hosts.spawn_caiac(
        0,
        &[
            "cluster",
            "scheduler",
            "--bind",
            "0.0.0.0",
            "--external-host",
            &scheduler_host,
            "--port",
            &port_s,
            "--executor-timeout",
            "6",
        ],
    )]);
    wait_for(&scheduler_host, port);
    let scheduler = format!("{scheduler_host}:{port}");
    let work = process_tempdir("caiac-hosts-work-");
    for i in 1..3 {
        let (addr, work_dir) = (hosts.addr(i), work.join(format!("host{i}")));
        std::fs::create_dir_all(&work_dir).unwrap();
        let w = work_dir.to_string_lossy().into_owned();
        procs.0.push(hosts.spawn_caiac(
            i,
            &[
                "cluster",
                "executor",
                "--scheduler",
                &scheduler,
                "--bind",
                &addr,
                "--port",
                "50051",
                "--grpc-port",
                "50052",
                "--vcores",
                "1",
                "--work-dir",
                &w,
                "--heartbeat",
                "2",
            ],
        ));
    }
    for i in 1..3 {
        wait_for(&hosts.addr(i), 50051);
    }
    // The client here, the scheduler and both executors on hosts of their own: the plan and
    // the SQL materialization give the in-process tables' files, byte for byte.
    let url = format!("df://{scheduler}");
    let out = job.join("hosts");
    assert_eq!(augment(job, &out, &["--cluster", &url, "--materialize", "sql"]), 0);
    for table in ["swap_plan", "counterfactuals"] {
        let (local, remote) = (table_bytes(&job.join(table)), table_bytes(&out.join(table)));
        assert!(!local.0.is_empty(), "{table}: no data file");
        assert!(local == remote, "{table}: the files differ from in-process");
    }
    for i in 1..3 {
        assert!(holds_a_file(&work.join(format!("host{i}"))), "host {i}'s executor wrote no shuffle file");
    }
    // The Arrow materialization's tasks on the two hosts write the table's files themselves
    // (into its staging directory, on the shared filesystem): the in-process files again.
    let out = job.join("hosts-arrow");
    assert_eq!(augment(job, &out, &["--cluster", &url, "--materialize", "arrow"]), 0);
    assert!(table_bytes(&job.join("counterfactuals")) == table_bytes(&out.join("counterfactuals")), "arrow tasks");

    // An executor's host loses its process mid-stage: the run succeeds on the other host with
    // the same files, or fails with a message writing nothing.
    let out = job.join("hosts-killed");
    if augment_killing(job, &out, &url, "arrow", procs.0.remove(2)) == 0 {
        for table in ["swap_plan", "counterfactuals"] {
            assert!(table_bytes(&job.join(table)) == table_bytes(&out.join(table)), "{table} after the kill");
        }
    }
}
