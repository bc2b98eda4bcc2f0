//! Synthetic thin-lens focus stacks for tests and benchmarks (no files): a random texture on a
//! depth map, each frame defocused by the thin-lens blur disc of every pixel's own depth
//! (gathered, so exact for smooth depth) and magnified by its breathing scale.

use rayon::prelude::*;

use crate::imageio::Image;
use crate::optics;

use super::{FrameGeometry, MemorySource, StackGeometry};

/// What to synthesise.
#[derive(Debug, Clone)]
pub struct SynthSpec {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub focal_length_mm: f64,
    pub f_number: f64,
    pub pixel_pitch_um: f64,
    /// Focus distances of the frames (any order; sorted near → far).
    pub focus_distances_m: Vec<f64>,
    pub seed: u64,
    /// Frames are blurred with the blur of the window-mean depth only (fast; benchmarks).
    pub uniform_blur: bool,
    /// Additive noise σ (normalised units).
    pub noise: f32,
}

/// A synthetic stack with its truth.
pub struct Synth {
    pub source: MemorySource,
    pub depth_m: Vec<f32>,
    /// Pinhole (all-in-focus) image of the reference frame, interleaved, normalised.
    pub allfocus: Vec<f32>,
}

fn hash(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51afd7ed558ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ceb9fe1a85ec53);
    x ^ (x >> 33)
}

/// Multi-scale value-noise texture on the reference grid (per channel), values in [0, 1].
fn texture(w: usize, h: usize, c: usize, seed: u64) -> Vec<f32> {
    let mut t = vec![0f32; w * h * c];
    for (scale, amp) in [(1usize, 0.45f32), (3, 0.3), (9, 0.25)] {
        let gw = w / scale + 2;
        let gh = h / scale + 2;
        let grid: Vec<f32> = (0..gw * gh * c)
            .map(|i| {
                (hash(seed ^ (i as u64 * 31 + scale as u64 * 1_000_003)) % 10_000) as f32 / 10_000.0
            })
            .collect();
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 / scale as f32, y as f32 / scale as f32);
                let (x0, y0) = (fx as usize, fy as usize);
                let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
                for k in 0..c {
                    let g = |xx: usize, yy: usize| grid[(yy * gw + xx) * c + k];
                    let top = g(x0, y0) + tx * (g(x0 + 1, y0) - g(x0, y0));
                    let bot = g(x0, y0 + 1) + tx * (g(x0 + 1, y0 + 1) - g(x0, y0 + 1));
                    t[(y * w + x) * c + k] += amp * (top + ty * (bot - top));
                }
            }
        }
    }
    t
}

/// Render a stack of the scene `depth_m` (reference pixels, row-major).
pub fn render(spec: &SynthSpec, depth_m: Vec<f32>) -> Synth {
    let (w, h, c) = (spec.width, spec.height, spec.channels);
    let tex = texture(w, h, c, spec.seed);
    let mut focus = spec.focus_distances_m.clone();
    focus.sort_by(f64::total_cmp);
    let f = spec.focal_length_mm;
    let sensor: Vec<f64> = focus
        .iter()
        .map(|&z| optics::sensor_distance_mm(f, z).unwrap_or(f))
        .collect();
    let s_ref = sensor[sensor.len() - 1];
    let pp = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
    let pitch_mm = spec.pixel_pitch_um / 1000.0;
    let bilinear = |x: f32, y: f32, k: usize| -> f32 {
        let x = x.clamp(0.0, (w - 1) as f32);
        let y = y.clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (x as usize, y as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (tx, ty) = (x - x0 as f32, y - y0 as f32);
        let g = |xx: usize, yy: usize| tex[(yy * w + xx) * c + k];
        let top = g(x0, y0) + tx * (g(x1, y0) - g(x0, y0));
        let bot = g(x0, y1) + tx * (g(x1, y1) - g(x0, y1));
        top + ty * (bot - top)
    };
    // Disc sample pattern (unit radius): concentric rings.
    let mut disc = vec![(0f32, 0f32)];
    for ring in 1..=4 {
        let r = ring as f32 / 4.0;
        let n = 6 * ring;
        for j in 0..n {
            let a = j as f32 / n as f32 * std::f32::consts::TAU + ring as f32;
            disc.push((r * a.cos(), r * a.sin()));
        }
    }
    // Benchmarks: the centre and first ring are enough to defocus.
    let disc = if spec.uniform_blur {
        disc[..7].to_vec()
    } else {
        disc
    };
    let mean_depth = depth_m.iter().map(|&d| d as f64).sum::<f64>() / depth_m.len() as f64;
    let frames: Vec<Image> = sensor
        .par_iter()
        .enumerate()
        .map(|(i, &s)| {
            let scale = s / s_ref;
            let mut px = vec![0f32; w * h * c];
            for y in 0..h {
                for x in 0..w {
                    // Reference position seen by frame pixel (x, y).
                    let rx = (pp[0] + (x as f64 - pp[0]) / scale) as f32;
                    let ry = (pp[1] + (y as f64 - pp[1]) / scale) as f32;
                    let di =
                        (ry.round() as usize).min(h - 1) * w + (rx.round() as usize).min(w - 1);
                    let z = if spec.uniform_blur {
                        mean_depth
                    } else {
                        depth_m[di] as f64
                    };
                    let blur_mm = optics::blur_diameter_mm(f, spec.f_number, s, z).unwrap_or(0.0);
                    // Radius in reference pixels.
                    let r = (blur_mm / pitch_mm / scale / 2.0) as f32;
                    for k in 0..c {
                        let v: f32 = disc
                            .iter()
                            .map(|&(dx, dy)| bilinear(rx + r * dx, ry + r * dy, k))
                            .sum::<f32>()
                            / disc.len() as f32;
                        let n = if spec.noise > 0.0 {
                            let u = hash(
                                spec.seed ^ ((i * w * h + y * w + x) * c + k) as u64 ^ 0x5bd1e995,
                            );
                            ((u % 20_001) as f32 / 10_000.0 - 1.0) * spec.noise * 1.732
                        } else {
                            0.0
                        };
                        px[(y * w + x) * c + k] = v + n;
                    }
                }
            }
            Image::from_f32(w, h, c, &px, 8).unwrap_or_else(|| unreachable_image(w, h, c))
        })
        .collect();
    let geometry = StackGeometry {
        width: w,
        height: h,
        channels: c,
        bit_depth: 8,
        principal_point_px: pp,
        pixel_pitch_um: spec.pixel_pitch_um,
        aperture_mm: optics::aperture_mm(f, spec.f_number),
        reference: focus.len() - 1,
        frames: focus
            .iter()
            .zip(&sensor)
            .map(|(&z, &s)| FrameGeometry {
                focus_distance_m: z,
                focus_index: None,
                sensor_distance_mm: s,
                scale: s / s_ref,
                shift_px: [0.0, 0.0],
                disparity_px: None,
            })
            .collect(),
        lightfield_views_per_side: None,
        order_only: false,
    };
    Synth {
        source: MemorySource { geometry, frames },
        depth_m,
        allfocus: tex,
    }
}

fn unreachable_image(w: usize, h: usize, c: usize) -> Image {
    // Buffer sizes are computed above; keep a safe fallback rather than panicking.
    Image::from_u8(w, h, c, vec![0; w * h * c]).unwrap_or(Image {
        width: 0,
        height: 0,
        channels: 1,
        data: crate::imageio::PixelData::U8(Vec::new()),
    })
}

/// A plane slanted along x from `near_m` (left) to `far_m` (right).
pub fn slanted_plane(w: usize, h: usize, near_m: f64, far_m: f64) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            let t = (i % w) as f64 / (w - 1).max(1) as f64;
            (1.0 / (1.0 / near_m + t * (1.0 / far_m - 1.0 / near_m))) as f32
        })
        .collect()
}

/// Evenly spaced focus distances in dioptres between `near_m` and `far_m`.
pub fn focus_sweep(near_m: f64, far_m: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let t = i as f64 / (n - 1).max(1) as f64;
            1.0 / (1.0 / near_m + t * (1.0 / far_m - 1.0 / near_m))
        })
        .collect()
}

/// The timing stack of the speed targets: 17 frames of a slanted plane (1.2–5 m) focused over
/// 1.0–5.8 m, 25 mm f/1.6, 4.54 µm pixels, per-frame uniform blur (fast to make; the timing
/// does not depend on content). Shared by the benchmarks and the stage-timing diagnostic.
pub fn timing_stack(width: usize, height: usize, channels: usize) -> Synth {
    let spec = SynthSpec {
        width,
        height,
        channels,
        focal_length_mm: 25.0,
        f_number: 1.6,
        pixel_pitch_um: 4.54,
        focus_distances_m: focus_sweep(1.0, 5.8, 17),
        seed: 1,
        uniform_blur: true,
        noise: 0.005,
    };
    render(&spec, slanted_plane(width, height, 1.2, 5.0))
}
