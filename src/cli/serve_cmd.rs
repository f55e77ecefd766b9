//! `torqued serve`: hosts controller sessions over gRPC until SIGINT or SIGTERM.

use std::net::SocketAddr;

use anyhow::{bail, Context, Result};
use torqued::service;

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// Address to listen on. Anything but loopback needs --insecure (TLS and tokens are not built
    /// yet).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Allow a non-loopback address without TLS or authentication.
    #[arg(long)]
    insecure: bool,
    /// The most sessions hosted at once.
    #[arg(long, default_value_t = 64)]
    max_sessions: usize,
    /// Seconds a session without a stream (new, or whose stream ended) is kept for a re-attach.
    #[arg(long, default_value_t = 10.0)]
    detach_grace_s: f64,
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

pub fn run(args: &ServeArgs) -> Result<()> {
    if !args.listen.ip().is_loopback() && !args.insecure {
        bail!(
            "--listen {}: not a loopback address, and TLS and tokens are not available yet; \
             pass --insecure to serve it in plaintext without authentication",
            args.listen
        );
    }
    if args.max_sessions == 0 {
        bail!("--max-sessions: must be at least 1");
    }
    if !(args.detach_grace_s.is_finite()
        && args.detach_grace_s > 0.0
        && args.detach_grace_s <= 86_400.0)
    {
        bail!(
            "--detach-grace-s: must be in (0, 86400] s, got {}",
            args.detach_grace_s
        );
    }
    let limits = service::Limits {
        max_sessions: args.max_sessions,
        detach_grace: std::time::Duration::from_secs_f64(args.detach_grace_s),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async {
        let (listener, addr) = service::bind(args.listen)
            .await
            .with_context(|| format!("--listen {}: cannot bind", args.listen))?;
        if args.insecure && !addr.ip().is_loopback() {
            eprintln!(
                "torqued: warning: serving {addr} in plaintext without authentication (--insecure)"
            );
        }
        // One line on stdout with the address, so scripts and tests can find an ephemeral port.
        println!("torqued serve: listening on {addr}");
        service::serve_on(listener, limits, shutdown_signal())
            .await
            .context("serving")?;
        eprintln!("torqued serve: stopped");
        Ok(())
    })
}
