//! Prometheus metrics of a server: counters and fixed-bucket histograms on atomics, so recording
//! on the control path is a few relaxed atomic adds (no lock, no allocation), and the text
//! exposition format served over plain HTTP at `GET /metrics`.
//!
//! | metric | kind | what |
//! |---|---|---|
//! | `torqued_sessions` | gauge | sessions hosted |
//! | `torqued_streams_attached` | gauge | Control streams attached |
//! | `torqued_framed_streams_total` | counter | framed connections attached (`docs/frames.md`; a framed batch counts once; its sessions are counted in the gauge while attached) |
//! | `torqued_samples_total` | counter | state samples answered with a torque (rate = samples/s) |
//! | `torqued_samples_rejected_total` | counter | state samples refused |
//! | `torqued_trajectory_updates_total{result}` | counter | trajectory updates, `accepted` / `rejected` |
//! | `torqued_errors_total{code}` | counter | calls and streams ended with a gRPC error, by code |
//! | `torqued_step_seconds` | histogram | the controller step of one sample (validation included) |
//! | `torqued_reply_seconds` | histogram | server-side latency: sample decoded → reply queued |
//!
//! The round trip a client sees is the reply latency plus the transport both ways; `torqued
//! loadgen` measures it from the client's side.

mod histogram;

use std::fmt::Write as _;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};

pub use histogram::Histogram;

/// gRPC status codes 0..=16, for the per-code error counter.
const CODE_NAMES: [&str; 17] = [
    "OK",
    "CANCELLED",
    "UNKNOWN",
    "INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED",
    "NOT_FOUND",
    "ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "RESOURCE_EXHAUSTED",
    "FAILED_PRECONDITION",
    "ABORTED",
    "OUT_OF_RANGE",
    "UNIMPLEMENTED",
    "INTERNAL",
    "UNAVAILABLE",
    "DATA_LOSS",
    "UNAUTHENTICATED",
];

/// Everything a server counts.
#[derive(Default)]
pub struct Metrics {
    pub streams_attached: AtomicI64,
    pub framed_streams: AtomicU64,
    pub samples: AtomicU64,
    pub samples_rejected: AtomicU64,
    pub updates_accepted: AtomicU64,
    pub updates_rejected: AtomicU64,
    errors: [AtomicU64; 17],
    pub step: Histogram,
    pub reply: Histogram,
}

impl Metrics {
    pub fn count_error(&self, code: tonic::Code) {
        let i = (code as usize).min(CODE_NAMES.len() - 1);
        self.errors[i].fetch_add(1, Ordering::Relaxed);
    }

    /// Errors counted with this code.
    pub fn errors(&self, code: tonic::Code) -> u64 {
        self.errors[(code as usize).min(CODE_NAMES.len() - 1)].load(Ordering::Relaxed)
    }

    /// The Prometheus text exposition (format 0.0.4).
    pub fn render(&self, sessions: usize) -> String {
        let mut out = String::with_capacity(4096);
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let _ = writeln!(
            out,
            "# HELP torqued_sessions Sessions hosted.\n# TYPE torqued_sessions gauge\n\
             torqued_sessions {sessions}"
        );
        let _ = writeln!(
            out,
            "# HELP torqued_streams_attached Control streams attached.\n\
             # TYPE torqued_streams_attached gauge\ntorqued_streams_attached {}",
            self.streams_attached.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP torqued_framed_streams_total Framed connections attached (a batch counts once).\n\
             # TYPE torqued_framed_streams_total counter\ntorqued_framed_streams_total {}",
            load(&self.framed_streams)
        );
        let _ = writeln!(
            out,
            "# HELP torqued_samples_total State samples answered with a torque.\n\
             # TYPE torqued_samples_total counter\ntorqued_samples_total {}",
            load(&self.samples)
        );
        let _ = writeln!(
            out,
            "# HELP torqued_samples_rejected_total State samples refused.\n\
             # TYPE torqued_samples_rejected_total counter\ntorqued_samples_rejected_total {}",
            load(&self.samples_rejected)
        );
        let _ = writeln!(
            out,
            "# HELP torqued_trajectory_updates_total Trajectory updates by result.\n\
             # TYPE torqued_trajectory_updates_total counter\n\
             torqued_trajectory_updates_total{{result=\"accepted\"}} {}\n\
             torqued_trajectory_updates_total{{result=\"rejected\"}} {}",
            load(&self.updates_accepted),
            load(&self.updates_rejected)
        );
        let _ = writeln!(
            out,
            "# HELP torqued_errors_total Calls and streams ended with a gRPC error, by code.\n\
             # TYPE torqued_errors_total counter"
        );
        for (name, n) in CODE_NAMES.iter().zip(&self.errors).skip(1) {
            let _ = writeln!(out, "torqued_errors_total{{code=\"{name}\"}} {}", load(n));
        }
        self.step.render(
            "torqued_step_seconds",
            "Controller step of one state sample, validation included.",
            &mut out,
        );
        self.reply.render(
            "torqued_reply_seconds",
            "Server-side latency of a state sample: decoded to reply queued.",
            &mut out,
        );
        out
    }
}

/// Serves `GET /metrics` on `listener` until the task is dropped; everything else is 404.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    render: impl Fn() -> String + Clone + Send + Sync + 'static,
) {
    let router = axum::Router::new()
        .route(
            "/metrics",
            axum::routing::get(move || {
                let render = render.clone();
                async move { crate::http::reply(PROMETHEUS_TEXT, render()) }
            }),
        )
        .fallback(|| async { crate::http::not_found("only GET /metrics is served here\n") });
    crate::http::serve(listener, router).await
}

/// The content type of the Prometheus text format.
pub const PROMETHEUS_TEXT: &str = "text/plain; version=0.0.4";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_are_counted_by_code() {
        let m = Metrics::default();
        m.count_error(tonic::Code::NotFound);
        m.count_error(tonic::Code::NotFound);
        m.count_error(tonic::Code::Unauthenticated);
        let text = m.render(3);
        assert!(text.contains("torqued_errors_total{code=\"NOT_FOUND\"} 2\n"));
        assert!(text.contains("torqued_errors_total{code=\"UNAUTHENTICATED\"} 1\n"));
        assert!(text.contains("torqued_sessions 3\n"));
    }
}
