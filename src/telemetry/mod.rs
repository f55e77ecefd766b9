//! Prometheus metrics of a server: counters and fixed-bucket histograms on atomics, so recording
//! on the control path is a few relaxed atomic adds (no lock, no allocation), and the text
//! exposition format served over plain HTTP at `GET /metrics`.
//!
//! | metric | kind | what |
//! |---|---|---|
//! | `torqued_sessions` | gauge | sessions hosted |
//! | `torqued_streams_attached` | gauge | Control streams attached |
//! | `torqued_samples_total` | counter | state samples answered with a torque (rate = samples/s) |
//! | `torqued_samples_rejected_total` | counter | state samples refused |
//! | `torqued_trajectory_updates_total{result}` | counter | trajectory updates, `accepted` / `rejected` |
//! | `torqued_errors_total{code}` | counter | calls and streams ended with a gRPC error, by code |
//! | `torqued_step_seconds` | histogram | the controller step of one sample (validation included) |
//! | `torqued_reply_seconds` | histogram | server-side latency: sample decoded → reply queued |
//!
//! The round trip a client sees is the reply latency plus the transport both ways; `torqued
//! loadgen` measures it from the client's side.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Duration;

/// Upper bounds of the latency buckets, seconds (1 µs … 100 ms).
const BOUNDS_S: [f64; 16] = [
    1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1,
];

/// A histogram with [`BOUNDS_S`] buckets (and +Inf).
pub struct Histogram {
    counts: [AtomicU64; BOUNDS_S.len() + 1],
    sum_ns: AtomicU64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self {
            counts: std::array::from_fn(|_| AtomicU64::new(0)),
            sum_ns: AtomicU64::new(0),
        }
    }
}

impl Histogram {
    pub fn observe(&self, d: Duration) {
        let s = d.as_secs_f64();
        let i = BOUNDS_S
            .iter()
            .position(|&b| s <= b)
            .unwrap_or(BOUNDS_S.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.sum_ns
            .fetch_add(d.as_nanos().min(u64::MAX as u128) as u64, Ordering::Relaxed);
    }

    /// Observations so far.
    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    /// Appends the histogram in the Prometheus text format.
    pub fn render(&self, name: &str, help: &str, out: &mut String) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        let mut cumulative = 0u64;
        for (i, c) in self.counts.iter().enumerate() {
            cumulative += c.load(Ordering::Relaxed);
            match BOUNDS_S.get(i) {
                Some(b) => {
                    let _ = writeln!(out, "{name}_bucket{{le=\"{b:e}\"}} {cumulative}");
                }
                None => {
                    let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {cumulative}");
                }
            }
        }
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 * 1e-9;
        let _ = writeln!(out, "{name}_sum {sum:e}\n{name}_count {cumulative}");
    }
}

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

/// Serves `GET /metrics` over HTTP/1.1 on `listener` until the task is dropped. Every other
/// request gets 404.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    render: impl Fn() -> String + Send + Sync + 'static,
) {
    serve_routes(listener, move |method, path| match (method, path) {
        ("GET", "/metrics") => HttpReply::ok(PROMETHEUS_TEXT, render()),
        _ => HttpReply::not_found("only GET /metrics is served here\n"),
    })
    .await
}

/// The content type of the Prometheus text format.
pub const PROMETHEUS_TEXT: &str = "text/plain; version=0.0.4";

/// An answer of [`serve_routes`]' handler.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HttpReply {
    pub status: &'static str,
    pub content_type: &'static str,
    pub body: String,
}

impl HttpReply {
    pub fn ok(content_type: &'static str, body: String) -> Self {
        Self {
            status: "200 OK",
            content_type,
            body,
        }
    }

    pub fn not_found(body: &str) -> Self {
        Self {
            status: "404 Not Found",
            content_type: "text/plain",
            body: body.to_string(),
        }
    }
}

/// A tiny HTTP/1.1 server for operators' endpoints: `handler(method, path)` answers each
/// request (bodies are not read). One short-lived connection per request, the request head
/// read with a 5 s limit.
pub async fn serve_routes(
    listener: tokio::net::TcpListener,
    handler: impl Fn(&str, &str) -> HttpReply + Send + Sync + 'static,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let handler = std::sync::Arc::new(handler);
    loop {
        let Ok((mut conn, _)) = listener.accept().await else {
            continue;
        };
        let handler = handler.clone();
        tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            let mut len = 0;
            let read = tokio::time::timeout(Duration::from_secs(5), async {
                while len < buf.len() {
                    match conn.read(&mut buf[len..]).await {
                        Ok(0) | Err(_) => break,
                        Ok(n) => len += n,
                    }
                    if buf[..len].windows(4).any(|w| w == b"\r\n\r\n") {
                        break;
                    }
                }
            })
            .await;
            if read.is_err() {
                return;
            }
            let head = String::from_utf8_lossy(&buf[..len]);
            let mut words = head.split_whitespace();
            let (method, path) = (words.next().unwrap_or(""), words.next().unwrap_or(""));
            let reply = handler(method, path);
            let head = format!(
                "HTTP/1.1 {}\r\ncontent-type: {}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
                reply.status,
                reply.content_type,
                reply.body.len()
            );
            let _ = conn.write_all(head.as_bytes()).await;
            let _ = conn.write_all(reply.body.as_bytes()).await;
            let _ = conn.shutdown().await;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative_and_count_every_observation() {
        let h = Histogram::default();
        for ns in [500, 1_500, 3_000, 700_000, 1_000_000_000] {
            h.observe(Duration::from_nanos(ns));
        }
        assert_eq!(h.count(), 5);
        let mut out = String::new();
        h.render("x", "help", &mut out);
        assert!(out.contains("x_bucket{le=\"1e-6\"} 1\n"), "{out}");
        assert!(out.contains("x_bucket{le=\"2e-6\"} 2\n"), "{out}");
        assert!(out.contains("x_bucket{le=\"5e-6\"} 3\n"), "{out}");
        assert!(out.contains("x_bucket{le=\"1e-3\"} 4\n"), "{out}");
        assert!(out.contains("x_bucket{le=\"1e-1\"} 4\n"), "{out}");
        assert!(
            out.contains("x_bucket{le=\"+Inf\"} 5\nx_sum 1.000705e0\nx_count 5\n"),
            "{out}"
        );
    }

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
