fn main() -> std::process::ExitCode {
    octorm::cli::main()
}
