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
    std::process::exit(caiac::run(std::env::args_os()));
}
