//! `focusd-sim render --scene FILE --out DIR [--width W --height H --frames N --samples S --seed K]`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use focusd_sim::render::{render_stack, StackOptions};
use focusd_sim::scene::Scene;

/// Arguments of `focusd-sim render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Scene file (see `sim/scenes/`).
    #[arg(long)]
    scene: PathBuf,
    /// Output stack directory (created if absent).
    #[arg(long)]
    out: PathBuf,
    /// Image width in pixels (same field of view; height follows the aspect unless given).
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    /// Number of frames (focus distances spread over the scene's focus range).
    #[arg(long)]
    frames: Option<usize>,
    /// Rays per pixel (rounded up to a square: stratified over the aperture).
    #[arg(long)]
    samples: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Sensor bit depth: 8, 12 or 16.
    #[arg(long)]
    bit_depth: Option<u8>,
    /// Render without shot and read noise.
    #[arg(long)]
    no_noise: bool,
    /// Lens breathing relative to the thin lens: 1 = thin lens, 0.5 = half its magnification
    /// change. The manifest keeps the thin lens' scale; render.json has the true warps.
    #[arg(long, default_value_t = 1.0)]
    breathing_factor: f64,
    /// Mount jitter σ (px per axis) of every frame but the reference, seeded by --seed.
    #[arg(long, default_value_t = 0.0)]
    jitter_px: f64,
    /// Print nothing but errors.
    #[arg(long, short)]
    quiet: bool,
}

pub fn run(args: RenderArgs) -> anyhow::Result<ExitCode> {
    let scene = match Scene::load(&args.scene) {
        Ok(s) => s,
        Err(err) => {
            eprintln!("error: {err}");
            return Ok(ExitCode::from(2));
        }
    };
    for fb in &scene.fallbacks_used {
        eprintln!("warning: texture image missing, using its fallback: {fb}");
    }
    let opts = StackOptions {
        width_px: args.width,
        height_px: args.height,
        frames: args.frames,
        samples: args.samples,
        seed: args.seed,
        bit_depth: args.bit_depth,
        noise: args.no_noise.then_some(false),
        breathing_factor: args.breathing_factor,
        jitter_px: args.jitter_px,
    };
    if !(args.breathing_factor.is_finite() && args.jitter_px.is_finite() && args.jitter_px >= 0.0) {
        eprintln!("error: --breathing-factor must be finite and --jitter-px finite and ≥ 0");
        return Ok(ExitCode::from(2));
    }
    let quiet = args.quiet;
    let report = render_stack(&scene, &opts, &args.out, |i, n| {
        if !quiet {
            eprint!(
                "\rrendering {} [{:>2}/{n}]",
                if i + 1 < n { "frames" } else { "truth " },
                i + 1
            );
        }
    })
    .with_context(|| {
        format!(
            "rendering {} into {}",
            args.scene.display(),
            args.out.display()
        )
    })?;
    if !quiet {
        let c = &report.camera;
        let n = report.focus_distances_m.len();
        eprintln!(
            "\rrendered {n} frames {}x{} at {} rays/pixel in {:.1} s ({:.2} s/frame), truth in {:.1} s, total {:.1} s",
            c.width_px,
            c.height_px,
            report.rays_per_pixel,
            report.seconds_frames,
            report.seconds_frames / n as f64,
            report.seconds_truth,
            report.seconds_total
        );
        eprintln!("wrote {}", args.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
