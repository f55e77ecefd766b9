//! Helpers shared by the command-line tests.

/// Runs the `torqued` binary built for this test run.
pub fn torqued(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .output()
        .expect("the torqued binary runs")
}
