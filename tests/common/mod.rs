//! Helpers shared by the command-line tests.

pub mod experiments;

/// Runs the `torqued` binary built for this test run.
#[allow(dead_code)] // not every test binary that includes this module runs a command
pub fn torqued(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(args)
        .output()
        .expect("the torqued binary runs")
}

/// Starts `torqued serve --listen 127.0.0.1:0 ARGS` with stderr going to `stderr`; returns the
/// child and `http://ADDR` from its "listening on" line.
#[allow(dead_code)] // not every test binary that includes this module starts a server
pub fn serve(
    args: &[&std::ffi::OsStr],
    stderr: std::process::Stdio,
) -> (std::process::Child, String) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_torqued"))
        .args(["serve", "--listen", "127.0.0.1:0"])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("torqued serve starts");
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().expect("piped stdout"))
        .read_line(&mut line)
        .expect("a first line");
    let addr = line
        .trim()
        .strip_prefix("torqued serve: listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    (child, format!("http://{addr}"))
}
