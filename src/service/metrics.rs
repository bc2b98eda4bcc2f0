//! Prometheus metrics (text exposition format 0.0.4), kept as plain atomics.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Stage names with duration histograms.
pub const STAGES: &[&str] = &[
    "move",
    "exposure",
    "transfer",
    "detect",
    "reconstruct",
    "total",
];
const BUCKETS_S: &[f64] = &[0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

#[derive(Debug, Default)]
struct Histogram {
    counts: Vec<u64>,
    sum_s: f64,
    n: u64,
}

#[derive(Debug, Default)]
pub struct Metrics {
    pub captures_started: AtomicU64,
    pub captures_done: AtomicU64,
    pub captures_failed: AtomicU64,
    pub captures_rejected: AtomicU64,
    stages: Mutex<Vec<Histogram>>,
}

impl Metrics {
    pub fn new() -> Self {
        let m = Self::default();
        if let Ok(mut s) = m.stages.lock() {
            *s = STAGES
                .iter()
                .map(|_| Histogram {
                    counts: vec![0; BUCKETS_S.len()],
                    ..Default::default()
                })
                .collect();
        }
        m
    }

    pub fn inc(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Record how long `stage` (one of [`STAGES`]) took.
    pub fn observe(&self, stage: &str, seconds: f64) {
        let Some(i) = STAGES.iter().position(|s| *s == stage) else {
            return;
        };
        if let Ok(mut s) = self.stages.lock() {
            let h = &mut s[i];
            for (b, c) in BUCKETS_S.iter().zip(h.counts.iter_mut()) {
                if seconds <= *b {
                    *c += 1;
                }
            }
            h.sum_s += seconds;
            h.n += 1;
        }
    }

    /// Render, with extra device counters (name, help, value) appended.
    pub fn render(&self, extra: &[(&str, &str, u64)]) -> String {
        // Writing to a String cannot fail (`.ok()` below).
        let mut out = String::new();
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}"
            )
            .ok();
        };
        counter(
            &mut out,
            "focusd_captures_started_total",
            "Captures accepted.",
            self.captures_started.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "focusd_captures_done_total",
            "Captures finished.",
            self.captures_done.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "focusd_captures_failed_total",
            "Captures failed.",
            self.captures_failed.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "focusd_captures_rejected_total",
            "Triggers refused (queue full).",
            self.captures_rejected.load(Ordering::Relaxed),
        );
        for (name, help, v) in extra {
            counter(&mut out, name, help, *v);
        }
        writeln!(out, "# HELP focusd_stage_seconds Duration of capture stages.\n# TYPE focusd_stage_seconds histogram").ok();
        if let Ok(s) = self.stages.lock() {
            for (stage, h) in STAGES.iter().zip(s.iter()) {
                for (b, c) in BUCKETS_S.iter().zip(&h.counts) {
                    writeln!(
                        out,
                        "focusd_stage_seconds_bucket{{stage=\"{stage}\",le=\"{b}\"}} {c}"
                    )
                    .ok();
                }
                writeln!(
                    out,
                    "focusd_stage_seconds_bucket{{stage=\"{stage}\",le=\"+Inf\"}} {}",
                    h.n
                )
                .ok();
                writeln!(
                    out,
                    "focusd_stage_seconds_sum{{stage=\"{stage}\"}} {}",
                    h.sum_s
                )
                .ok();
                writeln!(
                    out,
                    "focusd_stage_seconds_count{{stage=\"{stage}\"}} {}",
                    h.n
                )
                .ok();
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let m = Metrics::new();
        m.observe("move", 0.03);
        m.observe("move", 0.2);
        m.observe("nonsense", 1.0);
        Metrics::inc(&m.captures_done);
        let text = m.render(&[(
            "focusd_servo_retransmissions_total",
            "Retransmitted commands.",
            7,
        )]);
        assert!(text.contains("focusd_stage_seconds_bucket{stage=\"move\",le=\"0.05\"} 1"));
        assert!(text.contains("focusd_stage_seconds_bucket{stage=\"move\",le=\"0.25\"} 2"));
        assert!(text.contains("focusd_stage_seconds_count{stage=\"move\"} 2"));
        assert!(text.contains("focusd_captures_done_total 1"));
        assert!(text.contains("focusd_servo_retransmissions_total 7"));
    }
}
