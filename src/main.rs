//! The `torqued` command: see `torqued --help`.

mod cli;

fn main() -> std::process::ExitCode {
    cli::run()
}
