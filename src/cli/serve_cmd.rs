//! `torqued serve`: hosts controller sessions over gRPC until SIGINT or SIGTERM.
//!
//! Settings: `--config FILE` (or `TORQUED_CONFIG`), then environment variables, then flags; see
//! `examples/torqued.toml`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use torqued::server::config::{ConfigFile, LogFormat, Overrides, Settings};
use torqued::server::{self, ServeOptions};

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// A TOML config file (see examples/torqued.toml). Flags and environment variables override
    /// it.
    #[arg(long, env = "TORQUED_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:50051], or `unix:PATH` for a Unix domain
    /// socket (mode 0660: its file permissions are the access control; for an agent on the same
    /// host). Repeat it to serve several alike (TORQUED_LISTEN: comma-separated), e.g. TCP and
    /// a Unix socket. Anything but loopback needs TLS and tokens in the config file, or
    /// --insecure.
    #[arg(long, env = "TORQUED_LISTEN", value_delimiter = ',')]
    listen: Vec<torqued::server::listener::ListenAddr>,
    /// Serve Prometheus metrics at http://ADDR/metrics (loopback unless --insecure).
    #[arg(long, env = "TORQUED_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// Allow a non-loopback address without TLS or tokens (logs a warning).
    #[arg(long)]
    insecure: bool,
    /// The most sessions hosted at once [default: 64].
    #[arg(long, env = "TORQUED_MAX_SESSIONS")]
    max_sessions: Option<usize>,
    /// The most sessions one principal may have [default: --max-sessions].
    #[arg(long, env = "TORQUED_MAX_SESSIONS_PER_PRINCIPAL")]
    max_sessions_per_principal: Option<usize>,
    /// Seconds a session without a stream (new, or whose stream ended) is kept for a re-attach
    /// [default: 10].
    #[arg(long, env = "TORQUED_DETACH_GRACE_S")]
    detach_grace_s: Option<f64>,
    /// Seconds a shutdown waits for open calls before it stops anyway [default: 5].
    #[arg(long, env = "TORQUED_SHUTDOWN_GRACE_S")]
    shutdown_grace_s: Option<f64>,
    /// Log format [default: text].
    #[arg(long, env = "TORQUED_LOG_FORMAT", value_enum)]
    log_format: Option<LogFormat>,
    /// Log filter, as RUST_LOG: e.g. `info`, `torqued=debug` [default: info].
    #[arg(long, env = "TORQUED_LOG")]
    log: Option<String>,
    /// Where experiments are stored (SQLite + series files); without it, experiments are off.
    #[arg(long, env = "TORQUED_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Keep the experiment queue in PostgreSQL instead (postgres://USER@HOST:PORT/DB), shared by
    /// every replica given the same URL.
    #[arg(long, env = "TORQUED_DATABASE_URL", hide_env_values = true)]
    database_url: Option<String>,
    /// Simulated experiments run at once [default: cores − 1, at least 1].
    #[arg(long, env = "TORQUED_EXPERIMENT_WORKERS")]
    experiment_workers: Option<usize>,
    /// Run the server's threads on these cores only (comma-separated, as `taskset -c`; the
    /// default thread counts then follow them). Beside an edge agent, give both the same core:
    /// docs/operations.md, *Real-time tuning*. [default: every core]
    #[arg(long, env = "TORQUED_CPUS", value_delimiter = ',')]
    cpus: Vec<usize>,
}

/// Pins the process to `cpus` (nothing when empty); called on `main` before any runtime or
/// thread starts, so that every thread inherits the set.
pub(crate) fn pin_process(cpus: &[usize]) -> Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    torqued::affinity::pin_current_thread(cpus).with_context(|| {
        let list: Vec<String> = cpus.iter().map(ToString::to_string).collect();
        format!("--cpus {}: cannot run on these cores", list.join(","))
    })?;
    tracing::info!(?cpus, "running on these cores only");
    Ok(())
}

pub(crate) async fn shutdown_signal() {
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

/// Logs to stderr (stdout carries only the "listening on" line).
pub(crate) fn init_logging(format: LogFormat, filter: &str) -> Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .with_context(|| format!("log filter '{filter}'"))?;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let installed = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
    installed.map_err(|e| anyhow::anyhow!("installing the logger: {e}"))
}

pub fn settings(args: &ServeArgs) -> Result<Settings> {
    let file = args.config.as_deref().map(ConfigFile::load).transpose()?;
    let over = Overrides {
        listen: args.listen.first().cloned(),
        also_listen: args.listen.iter().skip(1).cloned().collect(),
        metrics_listen: args.metrics_listen,
        insecure: args.insecure,
        max_sessions: args.max_sessions,
        max_sessions_per_principal: args.max_sessions_per_principal,
        detach_grace_s: args.detach_grace_s,
        shutdown_grace_s: args.shutdown_grace_s,
        log_format: args.log_format,
        log_filter: args.log.clone(),
        data_dir: args.data_dir.clone(),
        database_url: args.database_url.clone(),
        experiment_workers: args.experiment_workers,
    };
    Ok(Settings::resolve(file.as_ref(), &over)?)
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let settings = settings(args)?;
    init_logging(settings.log_format, &settings.log_filter)?;
    // Before the runtime, so that its workers and the connection threads inherit it.
    pin_process(&args.cpus)?;
    let tls = settings.tls.as_ref().map(|t| t.load()).transpose()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async {
        let mut listeners = Vec::with_capacity(1 + settings.also_listen.len());
        let mut addrs = Vec::with_capacity(listeners.capacity());
        for listen in std::iter::once(&settings.listen).chain(&settings.also_listen) {
            let (listener, addr) = listen
                .bind()
                .await
                .with_context(|| format!("listen {listen}: cannot bind"))?;
            listeners.push(listener);
            addrs.push(addr);
        }
        let addr = addrs.join(", ");
        let metrics_listener = match settings.metrics_listen {
            Some(m) => {
                let (l, a) = server::bind(m)
                    .await
                    .with_context(|| format!("metrics_listen {m}: cannot bind"))?;
                tracing::info!("metrics at http://{a}/metrics");
                Some(l)
            }
            None => None,
        };
        if settings.insecure {
            tracing::warn!(
                %addr,
                tls = tls.is_some(),
                tokens = settings.tokens.is_some(),
                "insecure mode (--insecure): non-loopback addresses are served even without TLS or tokens"
            );
        }
        if settings.tokens.is_none() {
            tracing::info!("no tokens configured: every caller is 'anonymous'");
        }
        tracing::info!(
            %addr,
            tls = tls.is_some(),
            mtls = settings.tls.as_ref().is_some_and(|t| t.client_ca.is_some()),
            connection_threads = settings.connection_threads,
            "serving"
        );
        // One line on stdout per address (in the order given), so scripts and tests can find an
        // ephemeral port.
        for a in &addrs {
            println!("torqued serve: listening on {a}");
        }
        let options = ServeOptions {
            limits: settings.limits,
            tokens: settings.tokens.clone(),
            tls,
            shutdown_grace: settings.shutdown_grace,
            metrics_listener,
            metrics: Arc::default(),
            experiments: settings.experiments.clone(),
            experiment_store: None,
            connection_threads: settings.connection_threads,
        };
        server::serve_on(listeners, options, shutdown_signal())
            .await
            .context("serving")?;
        tracing::info!("stopped");
        Ok(())
    })
}
