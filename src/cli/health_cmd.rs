//! `torqued health`: asks a server's gRPC health service (grpc.health.v1) whether it serves;
//! exit status 0 when it does. For container health checks and scripts.

use anyhow::{bail, Context, Result};

#[derive(clap::Args, Debug)]
pub struct HealthArgs {
    /// The server, http://HOST:PORT or https://HOST:PORT.
    #[arg(long, default_value = "http://127.0.0.1:50051", env = "TORQUED_URL")]
    url: String,
    /// The service to ask about ("" for the server as a whole).
    #[arg(long, default_value = "torqued.v1.ControlService")]
    service: String,
    /// https: the CA that signed the server's certificate (PEM).
    #[arg(long, env = "TORQUED_CA")]
    ca: Option<std::path::PathBuf>,
    /// https: the name in the server's certificate (default: the url's host).
    #[arg(long)]
    domain: Option<String>,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
}

pub fn run(a: &HealthArgs) -> Result<()> {
    let mut cfg = torqued::client::ClientConfig::plaintext(a.url.clone());
    if let Some(ca) = &a.ca {
        let tls = torqued::client::ClientTls::from_ca_file(ca, a.domain.clone(), &a.url)
            .with_context(|| format!("--ca {}", ca.display()))?;
        cfg = cfg.with_tls(tls);
    }
    if !(a.timeout_s.is_finite() && a.timeout_s > 0.0) {
        bail!("--timeout-s: must be > 0, got {}", a.timeout_s);
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let limit = std::time::Duration::from_secs_f64(a.timeout_s);
    let serving = rt
        .block_on(async {
            tokio::time::timeout(limit, torqued::client::is_serving(&cfg, &a.service)).await
        })
        .with_context(|| format!("{}: no answer within {} s", a.url, a.timeout_s))?
        .with_context(|| format!("{}: health check of '{}'", a.url, a.service))?;
    if !serving {
        bail!("{}: '{}' is not serving", a.url, a.service);
    }
    println!("{}: '{}' serving", a.url, a.service);
    Ok(())
}
