//! What registration by image costs on top of the direct path (issue 11 §4: at most 30 %), on
//! the criterion bench's synthetic 17 × 1024×768 RGB stack, in memory: the default
//! registration (`auto`) and `optics` (none) run alternately in one process, so that the slow
//! and fast phases of a shared machine fall on both alike (two criterion benches run one after
//! the other, minutes apart, and their ratio moved by ±15 % between runs here).
//!
//! `cargo run --release --example registration_cost -- [RUNS]` (default 15 of each; medians).

use std::collections::BTreeMap;
use std::error::Error;
use std::time::Instant;

use focusd::reconstruct::register::Registration;
use focusd::reconstruct::{self, synth, FrameSource, Params};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> Result<(), Box<dyn Error>> {
    let runs: usize = match std::env::args().nth(1) {
        Some(a) => a.parse()?,
        None => 15,
    };
    let stack = synth::timing_stack(1024, 768, 3);
    let auto = Params::default();
    let mut optics = Params::default();
    optics.registration.mode = Registration::Optics;
    let g = stack.source.geometry();
    let frames = (0..g.frames.len())
        .map(|k| stack.source.load(k))
        .collect::<Result<Vec<_>, _>>()?;
    let (mut with, mut without, mut alone) = (vec![], vec![], vec![]);
    // Each stage's times (ms) per setting, to show where the difference lies.
    let mut stages: [BTreeMap<String, Vec<f64>>; 2] = Default::default();
    for _ in 0..runs {
        for (j, (p, times)) in [(&auto, &mut with), (&optics, &mut without)]
            .into_iter()
            .enumerate()
        {
            let t = Instant::now();
            let out = reconstruct::reconstruct(&stack.source, p, &mut |_, _, _| {})?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            for s in &out.timings {
                stages[j]
                    .entry(s.stage.clone())
                    .or_default()
                    .push(s.wall_s * 1e3);
            }
            std::hint::black_box(out);
        }
        let t = Instant::now();
        let reg = reconstruct::register_frames(g, &frames, &auto.registration);
        alone.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(reg);
    }
    let (a, o, r) = (median(&mut with), median(&mut without), median(&mut alone));
    println!(
        "direct path, 17x1024x768 RGB in memory (medians of {runs}, alternating): \
         registration auto {a:.1} ms, optics {o:.1} ms: +{:.1} % (register_frames alone {r:.1} ms)",
        100.0 * (a / o - 1.0)
    );
    let [mut auto_stages, mut optics_stages] = stages;
    for (stage, t_auto) in auto_stages.iter_mut() {
        let t_optics = optics_stages.get_mut(stage).map_or(f64::NAN, |v| median(v));
        println!(
            "  {stage:<16} auto {:7.1} ms  optics {t_optics:7.1} ms",
            median(t_auto)
        );
    }
    Ok(())
}
