fn main() {
    caiac_pipeline::tune_allocator();
    std::process::exit(caiac::run(std::env::args_os()));
}
