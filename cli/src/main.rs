fn main() {
    caiac_pipeline::tune_allocator();
    // Like other Unix tools, end quietly when the reader of stdout goes away
    // (`caiac sql ... | head`) instead of panicking on the failed write. Rust ignores SIGPIPE
    // by default; restore the default action for the command-line binary only.
    #[cfg(unix)]
    // SAFETY: resetting a signal disposition before any threads start.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    std::process::exit(caiac::run(std::env::args_os()));
}
