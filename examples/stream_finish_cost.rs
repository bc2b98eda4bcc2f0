//! Where the time goes after a capture's last frame when the daemon reconstructs while
//! acquiring (issue 13 §2/§3): on a synthetic stack in memory, sixteen frames are folded
//! (not timed), then the last frame is pushed and the reconstruction finished; the total and
//! each stage's time (the `timings` the daemon reports) are printed as medians over the runs.
//! The criterion bench `stream_last_frame_*` gives the total alone. The allocator runs as the
//! daemon's streams run it ([`focusd::memory::reuse_within_capture`]: large buffers from the
//! heap, its top trimmed as it is freed, the free pages handed back after each run);
//! `FOCUSD_REUSE=1` runs it as `focusd reconstruct` and the criterion bench do
//! ([`focusd::memory::reuse_freed_buffers`]).
//!
//! `cargo run --release --example stream_finish_cost -- [WIDTH HEIGHT CHANNELS [RUNS]]`
//! (default 2736 2192 1 5: the 6 Mpx Mono8 sensor the issue bounds at 0.8 s).

use std::collections::BTreeMap;
use std::error::Error;
use std::time::Instant;

use focusd::reconstruct::stream::DirectStream;
use focusd::reconstruct::{synth, FrameSource, Params};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let (w, h, c, runs) = match args[..] {
        [] => (2736, 2192, 1, 5),
        [w, h, c] => (w, h, c, 5),
        [w, h, c, r] => (w, h, c, r),
        _ => return Err("usage: stream_finish_cost [WIDTH HEIGHT CHANNELS [RUNS]]".into()),
    };
    if std::env::var_os("FOCUSD_REUSE").is_some_and(|v| v == "1") {
        focusd::memory::reuse_freed_buffers();
    } else {
        focusd::memory::reuse_within_capture();
    }
    let stack = synth::timing_stack(w, h, c);
    let g = stack.source.geometry();
    let params = Params::default();
    let (mut totals, mut stages) = (Vec::new(), BTreeMap::<String, Vec<f64>>::new());
    for _ in 0..runs.max(1) {
        let mut st = DirectStream::new(g.clone(), &params)?;
        // Far to near, as the daemon acquires; the nearest frame is the last.
        for k in (1..g.frames.len()).rev() {
            st.push(k, stack.source.load(k)?)?;
        }
        let last = stack.source.load(0)?;
        let t = Instant::now();
        st.push(0, last)?;
        let pushed = t.elapsed().as_secs_f64();
        let out = st.finish(&mut |_, _, _| {})?;
        totals.push(t.elapsed().as_secs_f64());
        stages
            .entry("fold the last frame".into())
            .or_default()
            .push(pushed);
        for s in &out.timings {
            stages.entry(s.stage.clone()).or_default().push(s.wall_s);
        }
        drop(out);
        focusd::memory::return_freed_memory();
    }
    println!(
        "after the last frame, {} frames of {w}x{h}, {c} channel(s) (medians of {}): {:.3} s",
        g.frames.len(),
        runs.max(1),
        median(&mut totals)
    );
    // The stream's own timings also hold the folding of every frame as it came (mostly
    // before the last one: not part of the total above).
    for (stage, times) in &mut stages {
        println!("  {stage:<50} {:.3} s", median(times));
    }
    Ok(())
}
