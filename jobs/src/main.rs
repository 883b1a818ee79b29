fn main() {
    std::process::exit(caiac::run(std::env::args_os()));
}
