fn main() {
    caiac_pipeline::tune_allocator();
    // Like other Unix tools, end quietly when the reader of stdout goes away
    // (`caiac sql ... | head`) instead of panicking on the failed write. Rust ignores SIGPIPE
    // by default; restore the default action for the command-line binary only, and not for
    // the long-running `caiac cluster` servers: their executors were killed by SIGPIPE when a
    // peer closed a connection under a write.
    let server = std::env::args_os().nth(1).is_some_and(|a| a == "cluster");
    #[cfg(unix)]
    if !server {
        // SAFETY: resetting a signal disposition before any threads start.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    // `RUST_LOG=info` (or a filter such as `ballista=debug`) prints the engines' logs (Ballista's
    // jobs, stages and tasks) to stderr; unset, nothing is logged.
    if let Ok(filter) = tracing_subscriber::EnvFilter::try_from_default_env() {
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    }
    std::process::exit(caiac::run(std::env::args_os()));
}
