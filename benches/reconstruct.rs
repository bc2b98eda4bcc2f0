//! Speed targets of issue 3 on synthetic stacks generated in memory (no decoding):
//! direct path on 17 × 1024×768 RGB (target ≤ 0.35 s: depth + all-in-focus + cloud), on
//! 17 × 2736×2192 Mono8 (≤ 1.5 s), light-field path 5×5 views × 8 iterations on 17 × 1024×768
//! (≤ 10 s). The direct benches run the default registration (`auto`: by image, then the
//! optics where they agree); `direct_17x1024x768_rgb_optics` skips it, so the pair gives the
//! cost of registration by image (issue 11: at most 30 % on top), and
//! `direct_17x1024x768_rgb_robust0` the cost of the robust passes of the depth smoothing.
//! `stream_last_frame_*` time what the daemon does after a capture's last frame when it
//! reconstructs while acquiring (issue 13 §2): sixteen frames are folded beforehand (setup,
//! not timed), then the last frame is pushed and the reconstruction finished.
//! Run: `cargo bench --bench reconstruct` (`-- direct` etc. to filter).

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use criterion::{criterion_group, criterion_main, Criterion};
use focusd::fuse::{point_cloud, Pinhole};
use focusd::reconstruct::register::Registration;
use focusd::reconstruct::stream::DirectStream;
use focusd::reconstruct::{self, synth, FrameSource, Method, Params};

fn run(s: &synth::Synth, params: &Params) -> usize {
    let out = reconstruct::reconstruct(&s.source, params, &mut |_, _, _| {}).expect("reconstruct");
    let g = &s.source.geometry;
    let cam = Pinhole {
        focal_length_px: g.focal_length_px(),
        principal_point_px: g.principal_point_px,
    };
    point_cloud(
        &out.depth_m,
        &out.confidence,
        &out.allfocus,
        out.channels,
        out.width,
        out.height,
        &cam,
        0.2,
        None,
    )
    .len()
}

/// The stream of `s` with every frame but the nearest folded (far to near, as the daemon
/// acquires), and that last frame.
fn all_but_last(s: &synth::Synth) -> (DirectStream, focusd::imageio::Image) {
    let g = s.source.geometry();
    let mut st = DirectStream::new(g.clone(), &Params::default()).expect("stream");
    for k in (1..g.frames.len()).rev() {
        st.push(k, s.source.load(k).expect("frame")).expect("push");
    }
    (st, s.source.load(0).expect("frame"))
}

/// Push the last frame and finish: what is left after the acquisition.
fn last_frame(st: DirectStream, last: focusd::imageio::Image) -> usize {
    let mut st = st;
    st.push(0, last).expect("push");
    st.finish(&mut |_, _, _| {}).expect("finish").depth_m.len()
}

fn benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("reconstruct");
    g.sample_size(10);
    let rgb = synth::timing_stack(1024, 768, 3);
    g.bench_function("direct_17x1024x768_rgb", |b| {
        b.iter(|| run(&rgb, &Params::default()))
    });
    let mut optics = Params::default();
    optics.registration.mode = Registration::Optics;
    g.bench_function("direct_17x1024x768_rgb_optics", |b| {
        b.iter(|| run(&rgb, &optics))
    });
    // Without the robust re-weighting of the depth smoothing: the pair gives its cost.
    let mut plain = Params::default();
    plain.direct.robust_passes = 0;
    g.bench_function("direct_17x1024x768_rgb_robust0", |b| {
        b.iter(|| run(&rgb, &plain))
    });
    g.bench_function("stream_last_frame_17x1024x768_rgb", |b| {
        b.iter_batched(
            || all_but_last(&rgb),
            |(st, last)| last_frame(st, last),
            criterion::BatchSize::PerIteration,
        )
    });
    // The fine focus measure alone (no coarse band-energy measure beside it): its cost.
    let mut fine = Params::default();
    fine.direct.coarse_measure = None;
    g.bench_function("direct_17x1024x768_rgb_fine_only", |b| {
        b.iter(|| run(&rgb, &fine))
    });
    let lf = Params {
        method: Method::Lightfield,
        ..Params::default()
    };
    let grey = synth::timing_stack(1024, 768, 1);
    g.bench_function("lightfield_5x5_8it_17x1024x768", |b| {
        b.iter(|| run(&grey, &lf))
    });
    drop((rgb, grey));
    let big = synth::timing_stack(2736, 2192, 1);
    g.bench_function("direct_17x2736x2192_mono8", |b| {
        b.iter(|| run(&big, &Params::default()))
    });
    g.bench_function("stream_last_frame_17x2736x2192_mono8", |b| {
        b.iter_batched(
            || all_but_last(&big),
            |(st, last)| last_frame(st, last),
            criterion::BatchSize::PerIteration,
        )
    });
    g.finish();
    // Peak RSS of the whole bench process (includes the synthetic stacks themselves).
    if let Ok(st) = std::fs::read_to_string("/proc/self/status") {
        if let Some(l) = st.lines().find(|l| l.starts_with("VmHWM")) {
            eprintln!("bench process {l}");
        }
    }
}

criterion_group!(reconstruct_benches, benches);
criterion_main!(reconstruct_benches);
