fn main() -> std::process::ExitCode {
    gaitd_readiness::main_entry()
}
