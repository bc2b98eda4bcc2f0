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
//! The allocator runs as `focusd reconstruct` and the daemon run it ([`focusd::memory`]).
//! Run: `cargo bench --bench reconstruct` (`-- direct` etc. to filter).

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use criterion::measurement::WallTime;
use criterion::{criterion_group, criterion_main, BenchmarkGroup, Criterion};
use focusd::fuse::{point_cloud, Pinhole};
use focusd::imageio::Image;
use focusd::reconstruct::register::Registration;
use focusd::reconstruct::stream::DirectStream;
use focusd::reconstruct::{self, synth, FrameSource, Method, Params, ReconstructError};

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
fn all_but_last(s: &synth::Synth) -> Result<(DirectStream, Image), ReconstructError> {
    let g = s.source.geometry();
    let mut st = DirectStream::new(g.clone(), &Params::default())?;
    for k in (1..g.frames.len()).rev() {
        st.push(k, s.source.load(k)?)?;
    }
    Ok((st, s.source.load(0)?))
}

/// Push the last frame and finish: what is left after the acquisition.
fn last_frame((mut st, last): (DirectStream, Image)) -> Result<usize, ReconstructError> {
    st.push(0, last)?;
    Ok(st.finish(&mut |_, _, _| {})?.depth_m.len())
}

/// `stream_last_frame_*`: the folding of the first frames is setup, not timed. One run first,
/// so a stack the stream refuses is reported and its bench left out rather than timed.
fn bench_last_frame(g: &mut BenchmarkGroup<'_, WallTime>, name: &str, s: &synth::Synth) {
    if let Err(e) = all_but_last(s).and_then(last_frame) {
        eprintln!("{name}: left out, the stream failed: {e}");
        return;
    }
    g.bench_function(name, |b| {
        b.iter_batched(
            || all_but_last(s),
            |st| st.and_then(last_frame),
            criterion::BatchSize::PerIteration,
        )
    });
}

fn benches(c: &mut Criterion) {
    focusd::memory::reuse_freed_buffers();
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
    bench_last_frame(&mut g, "stream_last_frame_17x1024x768_rgb", &rgb);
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
    bench_last_frame(&mut g, "stream_last_frame_17x2736x2192_mono8", &big);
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
