//! A fixed-bucket latency histogram on atomics: recording is one relaxed add per bucket search
//! (no lock, no allocation), rendering is the Prometheus histogram text, and beside it the
//! largest observation (`NAME_max`, a gauge): where the worst stall of a long run shows, which a
//! bucket past the last bound would not say.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Upper bounds of the latency buckets, seconds (1 µs … 100 ms).
const BOUNDS_S: [f64; 16] = [
    1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1,
];

/// A histogram with [`BOUNDS_S`] buckets (and +Inf).
pub struct Histogram {
    counts: [AtomicU64; BOUNDS_S.len() + 1],
    sum_ns: AtomicU64,
    max_ns: AtomicU64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self {
            counts: std::array::from_fn(|_| AtomicU64::new(0)),
            sum_ns: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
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
        let ns = d.as_nanos().min(u64::MAX as u128) as u64;
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
    }

    /// The largest observation so far (zero before the first).
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max_ns.load(Ordering::Relaxed))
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
        let max = self.max().as_secs_f64();
        let _ = writeln!(
            out,
            "# HELP {name}_max the largest of {name}\n# TYPE {name}_max gauge\n{name}_max {max:e}"
        );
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
        assert_eq!(h.max(), Duration::from_secs(1));
        assert!(out.contains("# TYPE x_max gauge\nx_max 1e0\n"), "{out}");
    }
}
