//! Helpers shared by the integration tests: the Python test environment made by
//! `scripts/setup.sh`, generated fixtures, and running the `caiac` command in-process.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, Once, OnceLock};

/// The checkout's root directory.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The venv's Python, with a clear message when the setup has not run.
pub fn python() -> PathBuf {
    let py = root().join(".native/venv/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run scripts/setup.sh (the README's test command runs it for you)",
        py.display()
    );
    py
}

/// Runs a Python script of the tests with arguments; panics with its output when it fails.
pub fn run_python(script: &Path, args: &[&str]) -> String {
    let out = Command::new(python()).arg(script).args(args).output().expect("python starts");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{} {:?} failed:\n{text}", script.display(), args);
    text
}

/// A new temporary directory for fixtures shared by the tests of this process, removed when
/// the process exits. (A `TempDir` kept in a `static` is never dropped: every test run left
/// its fixtures behind in the system's temporary directory.)
pub fn process_tempdir(prefix: &str) -> PathBuf {
    static DIRS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());
    static REGISTER: Once = Once::new();
    extern "C" fn remove_dirs() {
        if let Ok(dirs) = DIRS.lock() {
            for dir in dirs.iter() {
                let _ = std::fs::remove_dir_all(dir);
            }
        }
    }
    // SAFETY: registers a plain function to run at exit; it only removes directories.
    REGISTER.call_once(|| unsafe {
        libc::atexit(remove_dirs);
    });
    let dir = tempfile::Builder::new().prefix(prefix).tempdir().expect("tempdir").keep();
    DIRS.lock().expect("no test panicked while registering").push(dir.clone());
    dir
}

/// Fixtures generated once per test process by `tests/fixtures/make_fixtures.py`.
pub fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = process_tempdir("caiac-fixtures-");
        run_python(&root().join("tests/fixtures/make_fixtures.py"), &[dir.to_str().unwrap()]);
        dir
    })
}

/// `expected.json` of the fixtures: (episodes, rows) per fixture name.
pub fn expected(name: &str) -> (u64, u64) {
    let text = std::fs::read_to_string(fixtures().join("expected.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    (v[name]["episodes"].as_u64().unwrap(), v[name]["rows"].as_u64().unwrap())
}

/// Every in-process `caiac` run holds this lock shared; a test that needs its trainings alone
/// in the process holds it exclusively ([`alone`]). libtorch's random generator (weight init,
/// policy noise) is process-global and its CPU kernels' OpenMP teams size themselves by what
/// else is busy, so two trainings at once in one process are not bit-identical to the same
/// trainings alone (one job per process, as `caiac run` does, is).
static IN_PROCESS: std::sync::RwLock<()> = std::sync::RwLock::new(());

thread_local! {
    static ALONE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Held by a test whose in-process runs must be alone in the process (see [`IN_PROCESS`]).
pub struct Alone {
    _guard: std::sync::RwLockWriteGuard<'static, ()>,
}

impl Drop for Alone {
    fn drop(&mut self) {
        ALONE.with(|a| a.set(false));
    }
}

/// Waits until no other in-process run is going on, and keeps others out until dropped.
pub fn alone() -> Alone {
    let guard = IN_PROCESS.write().unwrap_or_else(|e| e.into_inner());
    ALONE.with(|a| a.set(true));
    Alone { _guard: guard }
}

/// Runs `caiac ARGS...` in-process; returns the exit code.
pub fn caiac(args: &[&str]) -> i32 {
    let _shared =
        if ALONE.with(|a| a.get()) { None } else { Some(IN_PROCESS.read().unwrap_or_else(|e| e.into_inner())) };
    caiac::run(std::iter::once("caiac").chain(args.iter().copied()))
}

/// Every file of a directory (not recursive) with its bytes, sorted by name: two tables are the
/// same bytes when these are equal.
pub fn dir_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect();
    v.sort();
    v
}

/// True when `dir`'s parent holds no hidden `.NAME.tmp` / `.NAME.old` leftovers of a write.
pub fn no_leftovers(dir: &Path) -> bool {
    let name = dir.file_name().unwrap().to_string_lossy();
    let parent = dir.parent().unwrap();
    !parent.join(format!(".{name}.tmp")).exists() && !parent.join(format!(".{name}.old")).exists()
}

/// The demo job scaled down to seconds.
pub fn tiny_job(dir: &Path) -> String {
    let demo = std::fs::read_to_string(root().join("jobs/push2-demo.toml")).unwrap();
    let mut out = String::new();
    for line in demo.lines() {
        let line = match line.split(" = ").next().unwrap_or("") {
            "name" => "name = \"tiny\"".to_string(),
            "dir" => format!("dir = \"{}\"", dir.display()),
            "episodes" => "episodes = 60".into(),
            "steps" => "steps = 600".into(),
            "eval_every" => "eval_every = 200".into(),
            "actions" if out.contains("[score]") => "actions = 16".into(),
            "sample" if out.contains("[validate]") => "sample = 40".into(),
            "sample" => "sample = 400".into(),
            "rollouts" => "rollouts = 20".into(),
            _ => line.to_string(),
        };
        out.push_str(&line);
        out.push('\n');
    }
    out
}

/// The message of the ingest stage's error on `raw` (called directly: the command prints it),
/// read with the env spec `env` (a built-in name or a spec file).
pub fn ingest_error(env: &str, raw: &Path, out: &Path) -> String {
    let config = caiac_pipeline::stages::ingest::IngestConfig {
        input: raw.to_path_buf(),
        out: out.to_path_buf(),
        ..Default::default()
    };
    caiac_pipeline::stages::ingest::run(&caiac_schemas::EnvSpec::load(env).unwrap(), &config).unwrap_err().to_string()
}
