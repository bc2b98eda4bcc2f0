//! Per-stage wall times on synthetic stacks (a diagnostic, not a timed assertion):
//! `cargo test --release --test reconstruct_stages -- --ignored --nocapture`

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use focusd::reconstruct::{self, synth, Method, Params};

/// Process CPU time (user + system) in seconds, from /proc/self/stat.
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit(')').next().unwrap_or("");
    let f: Vec<f64> = after
        .split_whitespace()
        .map(|v| v.parse().unwrap_or(0.0))
        .collect();
    // Fields 14 and 15 (utime, stime) are the 12th and 13th after the command name.
    (f.get(11).copied().unwrap_or(0.0) + f.get(12).copied().unwrap_or(0.0)) / 100.0
}

#[test]
#[ignore = "diagnostic timing; run in release"]
fn stage_times() {
    let which = std::env::var("FOCUSD_STAGES").unwrap_or_else(|_| "rgb".into());
    let (s, method) = match which.as_str() {
        "mono" => (synth::timing_stack(2736, 2192, 1), Method::Direct),
        "lf" => (synth::timing_stack(1024, 768, 1), Method::Lightfield),
        _ => (synth::timing_stack(1024, 768, 3), Method::Direct),
    };
    let params = Params {
        method,
        ..Params::default()
    };
    for _ in 0..3 {
        let (t, c) = (std::time::Instant::now(), cpu_s());
        let out = reconstruct::reconstruct(&s.source, &params, &mut |_, _, _| {}).unwrap();
        println!(
            "total {:.3} s wall, {:.3} s CPU (all threads)",
            t.elapsed().as_secs_f64(),
            cpu_s() - c
        );
        for st in &out.timings {
            println!("  {:<40} {:.3}", st.stage, st.wall_s);
        }
    }
}
