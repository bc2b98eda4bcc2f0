//! Distributed ray tracing through a thin lens, the sensor model, and whole-stack output.
//!
//! Each pixel integrates radiance over the aperture disc: every ray leaves its own lens point
//! towards the pixel's conjugate point on the plane in focus, so defocus blur and occlusion
//! edges come out of the geometry rather than from a blur kernel. This module deliberately
//! re-derives the thin lens instead of reusing focusd's `optics`, so the reconstruction is
//! judged on images whose optics it did not write.

use std::path::{Path, PathBuf};
use std::time::Instant;

use focusd::imageio::{self, FloatMap, Image};
use focusd::stack::{CameraManifest, FrameManifest, Manifest, TruthManifest};
use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

use crate::geometry::{Ray, Vec3};
use crate::scene::{Scene, SensorSpec};
use crate::texture::Rgb;

#[derive(Debug, Error)]
pub enum RenderError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Image(#[from] imageio::ImageIoError),
    #[error(transparent)]
    Stack(#[from] focusd::stack::StackError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Thin-lens camera geometry in metres.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LensCamera {
    pub focal_length_m: f64,
    pub aperture_radius_m: f64,
    pub pixel_pitch_m: f64,
    pub width_px: usize,
    pub height_px: usize,
    pub principal_point_px: [f64; 2],
}

impl LensCamera {
    /// From the scene's camera, optionally at another resolution (same field of view).
    pub fn new(scene: &Scene, width_px: Option<u32>, height_px: Option<u32>) -> Self {
        let c = &scene.file.camera;
        let w = width_px.unwrap_or(c.width_px).max(1) as usize;
        let h = match (width_px, height_px) {
            (_, Some(h)) => h.max(1) as usize,
            (Some(w), None) => {
                ((w as f64 * c.height_px as f64 / c.width_px as f64).round() as usize).max(1)
            }
            (None, None) => c.height_px as usize,
        };
        let focal_length_m = c.focal_length_mm / 1000.0;
        Self {
            focal_length_m,
            aperture_radius_m: focal_length_m / c.f_number / 2.0,
            pixel_pitch_m: c.sensor_width_mm / 1000.0 / w as f64,
            width_px: w,
            height_px: h,
            principal_point_px: [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0],
        }
    }

    /// Lens-to-sensor distance focusing `focus_m` (Gaussian thin lens 1/f = 1/z + 1/s).
    pub fn sensor_distance_m(&self, focus_m: f64) -> f64 {
        self.focal_length_m * focus_m / (focus_m - self.focal_length_m)
    }
}

/// Where a frame's image lands on the sensor beyond the thin lens: a real lens "breathes"
/// (changes magnification with focus) by other than the thin lens' s/s₀, and a mount that does
/// not hold still shifts the image. Pixel p sees the sensor point (p − pp − shift)·pitch·gain,
/// so a scene point moves to pp + (p − pp)·m + shift with m = (thin-lens scale)/gain.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SensorWarp {
    pub gain: f64,
    pub shift_px: [f64; 2],
}

impl SensorWarp {
    pub const IDENTITY: SensorWarp = SensorWarp {
        gain: 1.0,
        shift_px: [0.0, 0.0],
    };

    /// A lens at sensor distance `s` whose magnification relative to sensor distance `s_base`
    /// changes by `breathing_factor` times the thin lens' (1 = thin lens, 0 = none), shifted
    /// by `shift_px`. Returns the warp and the true scale relative to `s_base`.
    pub fn breathing(
        s: f64,
        s_base: f64,
        breathing_factor: f64,
        shift_px: [f64; 2],
    ) -> (Self, f64) {
        let thin = s / s_base;
        let m = 1.0 + breathing_factor * (thin - 1.0);
        (
            SensorWarp {
                gain: thin / m,
                shift_px,
            },
            m,
        )
    }

    /// A seeded mount jitter of σ = `sigma_px` in each axis.
    pub fn jitter(sigma_px: f64, keys: &[u64]) -> [f64; 2] {
        if sigma_px <= 0.0 {
            return [0.0, 0.0];
        }
        let mut rng = PixelRng::new(keys);
        [sigma_px * rng.normal(), sigma_px * rng.normal()]
    }
}

/// A linear radiance image (RGB, interleaved, row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct Radiance {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<f32>,
}

/// SplitMix64: tiny, fast, and seeded per pixel so output never depends on thread scheduling.
#[derive(Debug, Clone)]
pub struct PixelRng(u64);

impl PixelRng {
    pub fn new(keys: &[u64]) -> Self {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        for &k in keys {
            s = splitmix(s ^ k);
        }
        Self(s)
    }
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        splitmix(self.0)
    }
    /// Uniform in [0, 1).
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    /// Poisson sample (Knuth below 30, normal approximation above).
    pub fn poisson(&mut self, mean: f64) -> f64 {
        if mean <= 0.0 {
            return 0.0;
        }
        if mean > 30.0 {
            return (mean + mean.sqrt() * self.normal()).max(0.0).round();
        }
        let l = (-mean).exp();
        let mut k = 0.0;
        let mut p = 1.0;
        loop {
            p *= self.uniform();
            if p <= l {
                return k;
            }
            k += 1.0;
        }
    }
}

#[inline]
fn splitmix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Shirley–Chiu concentric map of the unit square onto the unit disc (area-preserving, so
/// stratified square samples stay stratified on the aperture).
#[inline]
fn concentric_disc(u: f64, v: f64) -> (f64, f64) {
    let a = 2.0 * u - 1.0;
    let b = 2.0 * v - 1.0;
    if a == 0.0 && b == 0.0 {
        return (0.0, 0.0);
    }
    let (r, phi) = if a.abs() > b.abs() {
        (a, std::f64::consts::FRAC_PI_4 * (b / a))
    } else {
        (
            b,
            std::f64::consts::FRAC_PI_2 - std::f64::consts::FRAC_PI_4 * (a / b),
        )
    };
    (r * phi.cos(), r * phi.sin())
}

/// Number of precomputed jittered aperture patterns (one is picked per pixel, then rotated).
const PATTERNS: usize = 64;
/// Adaptive sampling: a pixel's rays are cast in this many stratified passes.
const PASSES: usize = 4;
/// Stop casting further passes once the standard error of the pixel's mean luma is below this
/// (radiance units; ≈ 0.5 DN at 8 bits, well under the shot noise of a mid-grey pixel).
const TARGET_STANDARD_ERROR: f32 = 0.002;

/// Ray tracer over a compiled scene.
pub struct Renderer<'a> {
    scene: &'a Scene,
    pub camera: LensCamera,
    light: Vec3,
    /// Aperture strata per side: `side²` rays per pixel.
    side: usize,
    /// `PATTERNS` jittered-stratified point sets on the unit disc, `side²` points each.
    disc: Vec<(f64, f64)>,
}

impl<'a> Renderer<'a> {
    pub fn new(scene: &'a Scene, camera: LensCamera, samples: u32) -> Self {
        let side = (samples as f64).sqrt().ceil().max(1.0) as usize;
        let mut rng = PixelRng::new(&[0xd15c]);
        // With an even side the pattern is stored as `PASSES` interleaved sub-grids, each itself
        // stratified on a (side/2)² grid, so adaptive sampling can stop after any pass.
        let passes = if side.is_multiple_of(2) { PASSES } else { 1 };
        let mut disc = Vec::with_capacity(PATTERNS * side * side);
        for _ in 0..PATTERNS {
            let mut points = Vec::with_capacity(side * side);
            for i in 0..side {
                for j in 0..side {
                    let pass = if passes == 1 {
                        0
                    } else {
                        (i % 2) * 2 + (j % 2)
                    };
                    let p = concentric_disc(
                        (i as f64 + rng.uniform()) / side as f64,
                        (j as f64 + rng.uniform()) / side as f64,
                    );
                    points.push((pass, p));
                }
            }
            points.sort_by_key(|&(pass, _)| pass);
            disc.extend(points.into_iter().map(|(_, p)| p));
        }
        Self {
            scene,
            camera,
            light: Vec3::from_array(scene.file.light.towards).normalized(),
            side,
            disc,
        }
    }

    pub fn rays_per_pixel(&self) -> usize {
        self.side * self.side
    }

    /// Radiance along a ray and the z (depth along the optical axis) of the surface it meets.
    #[inline]
    pub fn trace(&self, ray: &Ray) -> (Rgb, f64) {
        let mut best: Option<(crate::geometry::Hit, usize)> = None;
        for (i, o) in self.scene.objects.iter().enumerate() {
            let t_max = best.as_ref().map_or(f64::INFINITY, |(h, _)| h.t);
            if let Some((c, r2)) = o.bound {
                // Reject rays missing the bounding sphere, or meeting it only beyond t_max.
                let oc = c - ray.origin;
                let b = oc.dot(ray.dir);
                let d2 = oc.dot(oc) - b * b;
                if d2 > r2 || b + r2.sqrt() < 0.0 || (b - r2.sqrt()) > t_max {
                    continue;
                }
            }
            if let Some(h) = o.shape.hit(ray, 1e-6) {
                if h.t < t_max {
                    best = Some((h, i));
                }
            }
        }
        match best {
            Some((h, i)) => {
                let albedo = self.scene.objects[i].texture.sample(h.uv_m);
                let l = &self.scene.file.light;
                let shade = (l.ambient + l.diffuse * h.normal.dot(self.light).max(0.0)) as f32;
                (
                    [albedo[0] * shade, albedo[1] * shade, albedo[2] * shade],
                    h.point.z,
                )
            }
            None => {
                let bg = &self.scene.file.background;
                let w =
                    (0.5 * (ray.dir.y / ray.dir.z.abs().max(1e-9)).clamp(-1.0, 1.0) + 0.5) as f32;
                (
                    [
                        bg.top[0] + (bg.bottom[0] - bg.top[0]) * w,
                        bg.top[1] + (bg.bottom[1] - bg.top[1]) * w,
                        bg.top[2] + (bg.bottom[2] - bg.top[2]) * w,
                    ],
                    f64::NAN,
                )
            }
        }
    }

    /// Image-plane coordinates (m, upright image) of a point inside pixel (px, py).
    #[inline]
    fn image_xy(&self, px: usize, py: usize, jx: f64, jy: f64) -> (f64, f64) {
        self.image_xy_warped(px, py, jx, jy, &SensorWarp::IDENTITY)
    }

    /// [`Self::image_xy`] through a frame's [`SensorWarp`].
    #[inline]
    fn image_xy_warped(
        &self,
        px: usize,
        py: usize,
        jx: f64,
        jy: f64,
        w: &SensorWarp,
    ) -> (f64, f64) {
        let c = &self.camera;
        let k = c.pixel_pitch_m * w.gain;
        (
            (px as f64 - 0.5 + jx - c.principal_point_px[0] - w.shift_px[0]) * k,
            (py as f64 - 0.5 + jy - c.principal_point_px[1] - w.shift_px[1]) * k,
        )
    }

    /// Render the frame focused at `focus_m`: per pixel, `side²` rays stratified over the
    /// aperture disc, each aimed at the pixel's conjugate point on the plane z = `focus_m`.
    /// `vignetting` multiplies by cos⁴ of the chief-ray angle; `warp` moves the image on the
    /// sensor (breathing other than the thin lens', mount jitter).
    pub fn render_defocus(
        &self,
        focus_m: f64,
        seed: u64,
        frame_key: u64,
        vignetting: bool,
        warp: SensorWarp,
    ) -> Radiance {
        let c = self.camera;
        let s = c.sensor_distance_m(focus_m);
        let zf_over_s = focus_m / s;
        let side = self.side;
        let mut rgb = vec![0f32; c.width_px * c.height_px * 3];
        rgb.par_chunks_mut(c.width_px * 3)
            .enumerate()
            .for_each(|(py, row)| {
                for px in 0..c.width_px {
                    let mut rng = PixelRng::new(&[seed, frame_key, px as u64, py as u64]);
                    let mut acc = [0f32; 3];
                    // A jittered-stratified aperture pattern, picked and rotated at random per
                    // pixel: the strata stay intact and neighbouring pixels decorrelate.
                    let n = side * side;
                    let pattern = (rng.next_u64() % PATTERNS as u64) as usize;
                    let (sin, cos) = (std::f64::consts::TAU * rng.uniform()).sin_cos();
                    let (rs, rc) = (sin * c.aperture_radius_m, cos * c.aperture_radius_m);
                    let points = &self.disc[pattern * n..(pattern + 1) * n];
                    let passes = if side.is_multiple_of(2) { PASSES } else { 1 };
                    let per_pass = n / passes;
                    // Luma moments for the adaptive stop.
                    let (mut sum, mut sum2) = (0f32, 0f32);
                    let mut cast = 0usize;
                    for pass in points.chunks(per_pass) {
                        for &(dx, dy) in pass {
                            let lens = Vec3::new(dx * rc - dy * rs, dx * rs + dy * rc, 0.0);
                            let (xi, yi) =
                                self.image_xy_warped(px, py, rng.uniform(), rng.uniform(), &warp);
                            let focus = Vec3::new(xi * zf_over_s, yi * zf_over_s, focus_m);
                            let ray = Ray {
                                origin: lens,
                                dir: (focus - lens).normalized(),
                            };
                            let (l, _) = self.trace(&ray);
                            acc[0] += l[0];
                            acc[1] += l[1];
                            acc[2] += l[2];
                            let y = 0.2126 * l[0] + 0.7152 * l[1] + 0.0722 * l[2];
                            sum += y;
                            sum2 += y * y;
                        }
                        cast += pass.len();
                        let m = cast as f32;
                        let var = ((sum2 - sum * sum / m) / (m - 1.0).max(1.0)).max(0.0);
                        if (var / m).sqrt() < TARGET_STANDARD_ERROR {
                            break;
                        }
                    }
                    let inv = 1.0 / cast as f32;
                    let mut k = inv;
                    if vignetting {
                        let (xi, yi) = self.image_xy_warped(px, py, 0.5, 0.5, &warp);
                        let cos2 = (s * s / (xi * xi + yi * yi + s * s)) as f32;
                        k *= cos2 * cos2;
                    }
                    row[px * 3..px * 3 + 3].copy_from_slice(&[acc[0] * k, acc[1] * k, acc[2] * k]);
                }
            });
        Radiance {
            width: c.width_px,
            height: c.height_px,
            rgb,
        }
    }

    /// The pinhole (all-in-focus) image for a sensor at `sensor_distance_m`, supersampled over
    /// the pixel, and the depth (m along the optical axis) of the ray through each pixel centre
    /// (NaN where it meets nothing).
    pub fn render_pinhole(&self, sensor_distance_m: f64, seed: u64) -> (Radiance, Vec<f32>) {
        let c = self.camera;
        let s = sensor_distance_m;
        let side = self.side;
        let inv = 1.0 / (side * side) as f32;
        let mut rgb = vec![0f32; c.width_px * c.height_px * 3];
        let mut depth = vec![0f32; c.width_px * c.height_px];
        rgb.par_chunks_mut(c.width_px * 3)
            .zip(depth.par_chunks_mut(c.width_px))
            .enumerate()
            .for_each(|(py, (row, drow))| {
                for px in 0..c.width_px {
                    let mut rng = PixelRng::new(&[seed, u64::MAX, px as u64, py as u64]);
                    let mut acc = [0f32; 3];
                    for i in 0..side {
                        for j in 0..side {
                            let jx = (i as f64 + rng.uniform()) / side as f64;
                            let jy = (j as f64 + rng.uniform()) / side as f64;
                            let (xi, yi) = self.image_xy(px, py, jx, jy);
                            let ray = Ray {
                                origin: Vec3::default(),
                                dir: Vec3::new(xi, yi, s).normalized(),
                            };
                            let (l, _) = self.trace(&ray);
                            acc[0] += l[0];
                            acc[1] += l[1];
                            acc[2] += l[2];
                        }
                    }
                    row[px * 3..px * 3 + 3].copy_from_slice(&[
                        acc[0] * inv,
                        acc[1] * inv,
                        acc[2] * inv,
                    ]);
                    let (xi, yi) = self.image_xy(px, py, 0.5, 0.5);
                    let (_, z) = self.trace(&Ray {
                        origin: Vec3::default(),
                        dir: Vec3::new(xi, yi, s).normalized(),
                    });
                    drow[px] = z as f32;
                }
            });
        (
            Radiance {
                width: c.width_px,
                height: c.height_px,
                rgb,
            },
            depth,
        )
    }
}

/// Exposure settings applied by the sensor model (the simulated camera changes these live).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Exposure {
    pub exposure_us: f64,
    pub gain_db: f64,
}

/// Turn radiance into a quantised frame: photo-electrons ∝ radiance · exposure, Poisson shot
/// noise, Gaussian read noise, full-well clipping, gain, quantisation. 12-bit output is stored
/// MSB-aligned in 16 bits (so it reads as a normalised 16-bit frame).
pub fn expose(
    radiance: &Radiance,
    sensor: &SensorSpec,
    exposure: Exposure,
    noise: bool,
    seed: u64,
    frame_key: u64,
) -> Image {
    let channels = if sensor.color { 3 } else { 1 };
    let bits = sensor.bit_depth as u32;
    let max_dn = ((1u32 << bits) - 1) as f64;
    let e_per_unit = sensor.white_e * exposure.exposure_us / sensor.exposure_us;
    let dn_per_e = 10f64.powf(exposure.gain_db / 20.0) * max_dn / sensor.full_well_e;
    let n = radiance.width * radiance.height;
    let (w, h) = (radiance.width, radiance.height);
    let mut dn = vec![0u16; n * channels];
    dn.par_chunks_mut(w * channels)
        .enumerate()
        .for_each(|(y, row)| {
            let mut rng = PixelRng::new(&[seed, frame_key, 0x005e_750e, y as u64]);
            for x in 0..w {
                let p = y * w + x;
                let rgb = &radiance.rgb[p * 3..p * 3 + 3];
                let values: [f32; 3] = [rgb[0], rgb[1], rgb[2]];
                let luma = 0.2126 * values[0] + 0.7152 * values[1] + 0.0722 * values[2];
                for c in 0..channels {
                    let v = if channels == 1 { luma } else { values[c] };
                    let mean_e = v.max(0.0) as f64 * e_per_unit;
                    let mut e = if noise {
                        rng.poisson(mean_e) + sensor.read_noise_e * rng.normal()
                    } else {
                        mean_e
                    };
                    e = e.clamp(0.0, sensor.full_well_e);
                    row[x * channels + c] = (e * dn_per_e).round().clamp(0.0, max_dn) as u16;
                }
            }
        });
    // Constructors only fail on a size mismatch, which cannot happen here.
    let img = match bits {
        8 => Image::from_u8(w, h, channels, dn.into_iter().map(|v| v as u8).collect()),
        12 => Image::from_u16(w, h, channels, dn.into_iter().map(|v| v << 4).collect()),
        _ => Image::from_u16(w, h, channels, dn),
    };
    img.unwrap_or_else(|| unreachable!("buffer sized from the radiance image"))
}

/// Options of one stack render (command-line overrides of the scene file).
#[derive(Debug, Clone)]
pub struct StackOptions {
    pub width_px: Option<u32>,
    pub height_px: Option<u32>,
    pub frames: Option<usize>,
    pub samples: Option<u32>,
    pub seed: Option<u64>,
    pub bit_depth: Option<u8>,
    pub noise: Option<bool>,
    /// Lens breathing relative to the thin lens (1 = thin lens; the manifest keeps the thin
    /// lens' scale, as a real lens' nominal optics would).
    pub breathing_factor: f64,
    /// Mount jitter σ (px per axis) of every frame but the reference, seeded by `seed`.
    pub jitter_px: f64,
}

impl Default for StackOptions {
    fn default() -> Self {
        StackOptions {
            width_px: None,
            height_px: None,
            frames: None,
            samples: None,
            seed: None,
            bit_depth: None,
            noise: None,
            breathing_factor: 1.0,
            jitter_px: 0.0,
        }
    }
}

/// The true warp of one rendered frame to the reference (what registration should find).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TrueWarp {
    pub scale: f64,
    pub shift_px: [f64; 2],
}

/// What a stack render did: every parameter and the timings (written as `render.json`).
#[derive(Debug, Clone, Serialize)]
pub struct RenderReport {
    pub scene: String,
    pub camera: LensCamera,
    pub rays_per_pixel: usize,
    pub seed: u64,
    pub sensor: SensorSpec,
    pub light: crate::scene::LightSpec,
    pub focus_distances_m: Vec<f64>,
    pub sensor_distances_mm: Vec<f64>,
    pub scales: Vec<f64>,
    pub breathing_factor: f64,
    pub jitter_px: f64,
    /// Reference pixel p lands at pp + (p − pp)·scale + shift_px in each frame.
    pub true_warps: Vec<TrueWarp>,
    pub reference_frame: usize,
    pub fallback_textures: Vec<String>,
    pub seconds_frames: f64,
    pub seconds_truth: f64,
    pub seconds_total: f64,
    pub scene_file: crate::scene::SceneFile,
}

/// Render a whole focus stack with ground truth into `out` (a stack directory).
pub fn render_stack(
    scene: &Scene,
    opts: &StackOptions,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<RenderReport, RenderError> {
    let t0 = Instant::now();
    let mut file = scene.file.clone();
    if let Some(n) = opts.frames {
        if n < 3 {
            return Err(RenderError::Invalid(format!(
                "--frames {n}: a stack needs at least 3"
            )));
        }
        file.stack.frames = n;
    }
    if let Some(b) = opts.bit_depth {
        if !matches!(b, 8 | 12 | 16) {
            return Err(RenderError::Invalid(format!(
                "--bit-depth {b}: use 8, 12 or 16"
            )));
        }
        file.sensor.bit_depth = b;
    }
    if let Some(noise) = opts.noise {
        file.sensor.noise = noise;
    }
    let samples = opts.samples.unwrap_or(file.render.samples).max(1);
    let seed = opts.seed.unwrap_or(file.render.seed);
    let camera = LensCamera::new(scene, opts.width_px, opts.height_px);
    let renderer = Renderer::new(scene, camera, samples);
    std::fs::create_dir_all(out).map_err(|source| RenderError::Io {
        path: out.to_path_buf(),
        source,
    })?;

    let focus = file.stack.focus_distances_m();
    let sensor_m: Vec<f64> = focus.iter().map(|&z| camera.sensor_distance_m(z)).collect();
    let reference = focus.len() - 1;
    let s_ref = sensor_m[reference];
    let exposure = Exposure {
        exposure_us: file.sensor.exposure_us,
        gain_db: file.sensor.gain_db,
    };
    let mut frames = Vec::with_capacity(focus.len());
    let mut true_warps = Vec::with_capacity(focus.len());
    for (i, &z) in focus.iter().enumerate() {
        progress(i, focus.len() + 1);
        // The reference frame defines the truth's grid: no jitter there.
        let shift = if i == reference {
            [0.0, 0.0]
        } else {
            SensorWarp::jitter(opts.jitter_px, &[seed, 0x6a17_7e12, i as u64])
        };
        let (warp, scale) = SensorWarp::breathing(sensor_m[i], s_ref, opts.breathing_factor, shift);
        true_warps.push(TrueWarp {
            scale,
            shift_px: shift,
        });
        let radiance = renderer.render_defocus(z, seed, i as u64, file.sensor.vignetting, warp);
        let img = expose(
            &radiance,
            &file.sensor,
            exposure,
            file.sensor.noise,
            seed,
            i as u64,
        );
        let name = format!("frame_{i:02}.png");
        imageio::write_png(&out.join(&name), &img)?;
        frames.push(FrameManifest {
            file: name.into(),
            focus_distance_m: Some(z),
            focus_index: None,
            scale: Some(sensor_m[i] / s_ref),
            lens_position_steps: None,
            exposure_us: Some(exposure.exposure_us),
            gain_db: Some(exposure.gain_db),
        });
    }
    let seconds_frames = t0.elapsed().as_secs_f64();
    progress(focus.len(), focus.len() + 1);
    let t1 = Instant::now();
    let (aif, depth) = renderer.render_pinhole(s_ref, seed);
    let aif_img = expose(&aif, &file.sensor, exposure, false, seed, u64::MAX);
    imageio::write_png(&out.join("truth_allfocus.png"), &aif_img)?;
    imageio::write_pfm(
        &out.join("truth_depth_m.pfm"),
        &FloatMap {
            width: camera.width_px,
            height: camera.height_px,
            channels: 1,
            data: depth,
        },
    )?;
    let seconds_truth = t1.elapsed().as_secs_f64();

    let manifest = Manifest {
        schema: focusd::stack::SCHEMA_VERSION,
        camera: CameraManifest {
            width_px: camera.width_px as u32,
            height_px: camera.height_px as u32,
            pixel_pitch_um: camera.pixel_pitch_m * 1e6,
            focal_length_mm: camera.focal_length_m * 1000.0,
            f_number: file.camera.f_number,
            principal_point_px: Some(camera.principal_point_px),
        },
        truth: Some(TruthManifest {
            depth_m: Some("truth_depth_m.pfm".into()),
            allfocus: Some("truth_allfocus.png".into()),
            disparity_px: None,
        }),
        frames,
    };
    manifest.write(out)?;
    let report = RenderReport {
        scene: file.name.clone(),
        camera,
        rays_per_pixel: renderer.rays_per_pixel(),
        seed,
        sensor: file.sensor.clone(),
        light: file.light.clone(),
        sensor_distances_mm: sensor_m.iter().map(|s| s * 1000.0).collect(),
        scales: sensor_m.iter().map(|s| s / s_ref).collect(),
        breathing_factor: opts.breathing_factor,
        jitter_px: opts.jitter_px,
        true_warps,
        focus_distances_m: focus,
        reference_frame: reference,
        fallback_textures: scene.fallbacks_used.clone(),
        seconds_frames,
        seconds_truth,
        seconds_total: t0.elapsed().as_secs_f64(),
        scene_file: file,
    };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    imageio::write_file_atomic(&out.join("render.json"), json.as_bytes())?;
    Ok(report)
}
