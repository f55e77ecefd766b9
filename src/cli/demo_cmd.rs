//! `torqued demo`: the whole service in one command, with nothing to set up. A server on an
//! ephemeral loopback port with a temporary experiment store, the paper's comparison submitted
//! through the gRPC API (three controllers, `paper-benchmark`, hall sensors), its progress, the
//! three tables, and the report written to a directory.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use torqued::client::{self, ClientConfig};
use torqued::experiment::plan::paper_comparison;
use torqued::experiment::scheduler::default_workers;
use torqued::service::experiments::{ExperimentOptions, Storage};
use torqued::service::{self, ServeOptions};

use super::experiment_cmd;

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Simulated time per run, s (the paper's benchmark is 10 s).
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// The gain preset: paper-experiment (Tables 10–11, tuned on the hall-sensor arm) or
    /// paper-sim (Tables 5–6, which go unstable with hall sensors on this model: see the README).
    #[arg(long, default_value = "paper-experiment", value_parser = ["paper-experiment", "paper-sim"])]
    gains: String,
    /// Where the report goes.
    #[arg(long, value_name = "DIR", default_value = "torqued-demo")]
    out: PathBuf,
    /// Keep the temporary experiment store (its path is printed) instead of deleting it.
    #[arg(long)]
    keep_store: bool,
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let data_dir = std::env::temp_dir().join(format!("torqued-demo-{}", std::process::id()));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let result = rt.block_on(demo(a, &data_dir));
    if a.keep_store {
        println!("experiment store kept in {}", data_dir.display());
    } else {
        let _ = std::fs::remove_dir_all(&data_dir);
    }
    result
}

async fn demo(a: &DemoArgs, data_dir: &std::path::Path) -> Result<()> {
    let (listener, addr) = service::bind(SocketAddr::from(([127, 0, 0, 1], 0)))
        .await
        .context("binding 127.0.0.1:0")?;
    let options = ServeOptions {
        experiments: Some(ExperimentOptions {
            storage: Storage::Sqlite {
                data_dir: data_dir.to_path_buf(),
            },
            workers: default_workers(),
            admins: Vec::new(),
        }),
        metrics: Arc::default(),
        ..ServeOptions::default()
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(service::serve_on(listener, options, async {
        let _ = stopped.await;
    }));
    println!(
        "torqued demo: server on {addr} (experiment store {})",
        data_dir.display()
    );
    let cfg = ClientConfig::plaintext(format!("http://{addr}"));
    let outcome = async {
        let mut c = client::experiments(&cfg).await?;
        let spec = paper_comparison(&a.gains, a.duration_s);
        let e = experiment_cmd::submit(&mut c, spec).await?;
        println!(
            "submitted {} \"{}\": {} runs of {} s (DFONTSM-STA, FONTSM-STA, FONTSM on paper-benchmark)",
            e.id,
            e.spec.as_ref().map_or("", |s| s.name.as_str()),
            e.runs_total,
            a.duration_s
        );
        let end = experiment_cmd::watch(&mut c, &e.id).await?;
        if experiment_cmd::state_name(end.state) != "succeeded" {
            anyhow::bail!("{}: {} {}", end.id, experiment_cmd::state_name(end.state), end.reason);
        }
        let r = experiment_cmd::results(&mut c, &e.id).await?;
        println!();
        print!("{}", experiment_cmd::results_text(&r));
        let written = experiment_cmd::report(&mut c, &e.id, &a.out).await?;
        println!(
            "report: {} ({} files; open report.md)",
            a.out.display(),
            written.len()
        );
        Ok::<_, anyhow::Error>(())
    }
    .await;
    let _ = stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e).context("the demo server"),
        Err(e) => return Err(e).context("the demo server task"),
    }
    outcome
}
