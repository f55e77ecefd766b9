//! The `torqued serve` child a load run starts (a separate process: in-process, the server and
//! the load would share one runtime and measure each other), and its CPU time from `/proc`.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use torqued::server::DEFAULT_MAX_STREAMS_PER_CONNECTION;

/// The server child: killed (SIGTERM, then SIGKILL) when dropped.
pub(super) struct ServerChild {
    pub(super) child: Child,
    pub(super) addr: String,
    /// `unix:PATH`, when it also listens on a Unix socket.
    pub(super) unix_addr: Option<String>,
}

impl ServerChild {
    /// Starts `torqued serve` on an ephemeral loopback port and, with `unix`, also on a Unix
    /// socket at that path (one server for both, so the two transports are compared on the same
    /// process). `streams_per_connection`: how many Control streams share one connection
    /// (`--connections` fewer than `--sessions`); above the server's default a config file in
    /// `run_dir` says so, or the streams past it would wait for a free slot for ever.
    pub(super) fn start(
        sessions: usize,
        streams_per_connection: usize,
        run_dir: &Path,
        unix: Option<&Path>,
    ) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the torqued binary")?;
        let mut cmd = Command::new(exe);
        cmd.args(["serve", "--listen", "127.0.0.1:0", "--log", "warn"]);
        if streams_per_connection > DEFAULT_MAX_STREAMS_PER_CONNECTION as usize {
            let path = run_dir.join("serve.toml");
            // A Control stream per session, and room for the unary calls beside them.
            let text = format!(
                "[server]\nmax_streams_per_connection = {}\n",
                (streams_per_connection + 8).min(1000)
            );
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
            cmd.arg("--config").arg(&path);
        }
        if let Some(p) = unix {
            cmd.arg("--listen").arg(format!("unix:{}", p.display()));
        }
        let mut child = cmd
            .args(["--max-sessions", &sessions.max(1).to_string()])
            // Every session is loadgen's own (one principal): all of them for it.
            .args(["--max-sessions-per-principal", &sessions.max(1).to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting `torqued serve`")?;
        // One line per address, in the order of the --listen flags.
        let mut addrs = read_addresses(
            &mut child,
            1 + usize::from(unix.is_some()),
            "torqued serve: listening on ",
            "the server",
        )?;
        let unix_addr = addrs.get(1).cloned();
        Ok(Self {
            addr: addrs.swap_remove(0),
            unix_addr,
            child,
        })
    }

    /// User + system CPU seconds of the server so far.
    pub(super) fn cpu_s(&self) -> Option<f64> {
        cpu_s_of(&self.child.id().to_string())
    }
}

/// The first `count` lines of a child's stdout, each `prefix` then an address (how `serve` and
/// the echo partner announce where they listen); the child is killed if a line is not one.
pub(super) fn read_addresses(
    child: &mut Child,
    count: usize,
    prefix: &str,
    who: &str,
) -> Result<Vec<String>> {
    let stdout = child
        .stdout
        .take()
        .with_context(|| format!("{who}'s stdout"))?;
    let mut stdout = BufReader::new(stdout);
    let mut addrs = Vec::with_capacity(count);
    for _ in 0..count {
        let mut line = String::new();
        stdout
            .read_line(&mut line)
            .with_context(|| format!("reading {who}'s address"))?;
        match line.trim().strip_prefix(prefix) {
            Some(a) => addrs.push(a.to_string()),
            None => {
                let _ = child.kill();
                bail!("{who} printed '{}' instead of its address", line.trim());
            }
        }
    }
    Ok(addrs)
}

/// User + system CPU seconds of a process so far (Linux /proc; `None` elsewhere).
pub(super) fn cpu_s_of(pid: &str) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name, which is in parentheses and may contain spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / clock_ticks_per_s())
}

impl Drop for ServerChild {
    fn drop(&mut self) {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        for _ in 0..200 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub(super) fn clock_ticks_per_s() -> f64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100.0)
}
