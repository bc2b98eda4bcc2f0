//! Surface textures (albedo, linear RGB in [0, 1]) over texture coordinates in metres.
//!
//! Procedural textures are band-limited by construction (smooth value noise) so that
//! supersampling converges; image textures are sampled bilinearly.

use std::sync::Arc;

pub type Rgb = [f32; 3];

/// A compiled texture.
#[derive(Debug, Clone)]
pub enum Texture {
    Solid(Rgb),
    Checker {
        size_m: f64,
        a: Rgb,
        b: Rgb,
    },
    Stripes {
        period_m: f64,
        a: Rgb,
        b: Rgb,
    },
    /// `a` for s < `at_m`, `b` beyond: a straight, ideally sharp edge (for blur measurements).
    Split {
        at_m: f64,
        a: Rgb,
        b: Rgb,
    },
    /// Fractal value noise blending `a` → `b`; `contrast` (≥ 1) sharpens the blend.
    Noise {
        scale_m: f64,
        octaves: u32,
        a: Rgb,
        b: Rgb,
        contrast: f32,
        seed: u32,
    },
    Bricks {
        size_m: [f64; 2],
        mortar_m: f64,
        brick: Rgb,
        mortar: Rgb,
        seed: u32,
    },
    /// An RGB image stretched over `size_m` (origin at uv = 0), clamped at the borders.
    Image {
        pixels: Arc<ImageTexture>,
        size_m: [f64; 2],
        origin_m: [f64; 2],
    },
}

/// Decoded image texture, linear-as-stored RGB in [0, 1].
#[derive(Debug)]
pub struct ImageTexture {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<f32>,
}

impl Texture {
    /// Albedo at texture coordinates `uv_m` (metres along the surface).
    pub fn sample(&self, uv_m: [f64; 2]) -> Rgb {
        let [s, t] = uv_m;
        match self {
            Texture::Solid(c) => *c,
            Texture::Checker { size_m, a, b } => {
                let i = (s / size_m).floor() as i64 + (t / size_m).floor() as i64;
                if i.rem_euclid(2) == 0 {
                    *a
                } else {
                    *b
                }
            }
            Texture::Stripes { period_m, a, b } => {
                if (s / period_m).floor() as i64 % 2 == 0 {
                    *a
                } else {
                    *b
                }
            }
            Texture::Split { at_m, a, b } => {
                if s < *at_m {
                    *a
                } else {
                    *b
                }
            }
            Texture::Noise {
                scale_m,
                octaves,
                a,
                b,
                contrast,
                seed,
            } => {
                let n = fractal_noise(s / scale_m, t / scale_m, *octaves, *seed);
                let w = (((n - 0.5) * contrast) + 0.5).clamp(0.0, 1.0);
                mix(*a, *b, w)
            }
            Texture::Bricks {
                size_m,
                mortar_m,
                brick,
                mortar,
                seed,
            } => {
                let row = (t / size_m[1]).floor();
                let offset = if (row as i64).rem_euclid(2) == 1 {
                    0.5
                } else {
                    0.0
                };
                let col = (s / size_m[0] + offset).floor();
                let fs = (s / size_m[0] + offset - col) * size_m[0];
                let ft = (t / size_m[1] - row) * size_m[1];
                if fs < *mortar_m || ft < *mortar_m {
                    let n = fractal_noise(s / 0.004, t / 0.004, 2, seed ^ 0x55);
                    return scale(*mortar, 0.85 + 0.3 * n);
                }
                // Per-brick tint plus fine grain.
                let tint = hash2(col as i64, row as i64, *seed) as f32 / u32::MAX as f32;
                let grain = fractal_noise(s / 0.01, t / 0.01, 3, *seed);
                scale(*brick, 0.7 + 0.35 * tint + 0.3 * (grain - 0.5))
            }
            Texture::Image {
                pixels,
                size_m,
                origin_m,
            } => {
                let u = ((s - origin_m[0]) / size_m[0]).clamp(0.0, 1.0) * (pixels.width - 1) as f64;
                let v =
                    ((t - origin_m[1]) / size_m[1]).clamp(0.0, 1.0) * (pixels.height - 1) as f64;
                pixels.bilinear(u, v)
            }
        }
    }
}

impl ImageTexture {
    fn bilinear(&self, u: f64, v: f64) -> Rgb {
        let x0 = (u.floor() as usize).min(self.width - 1);
        let y0 = (v.floor() as usize).min(self.height - 1);
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let fx = (u - x0 as f64) as f32;
        let fy = (v - y0 as f64) as f32;
        let px = |x: usize, y: usize, c: usize| self.rgb[(y * self.width + x) * 3 + c];
        let mut out = [0f32; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let top = px(x0, y0, c) * (1.0 - fx) + px(x1, y0, c) * fx;
            let bottom = px(x0, y1, c) * (1.0 - fx) + px(x1, y1, c) * fx;
            *o = top * (1.0 - fy) + bottom * fy;
        }
        out
    }
}

#[inline]
fn mix(a: Rgb, b: Rgb, w: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * w,
        a[1] + (b[1] - a[1]) * w,
        a[2] + (b[2] - a[2]) * w,
    ]
}

#[inline]
fn scale(c: Rgb, k: f32) -> Rgb {
    [
        (c[0] * k).clamp(0.0, 1.0),
        (c[1] * k).clamp(0.0, 1.0),
        (c[2] * k).clamp(0.0, 1.0),
    ]
}

/// 32-bit integer hash of a lattice point (a variant of the "lowbias32" mixer).
#[inline]
pub fn hash2(x: i64, y: i64, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

/// Floor as an integer without a libm call (x86-64 baseline has no SSE4.1 `roundsd`).
#[inline]
fn ifloor(x: f64) -> i64 {
    let i = x as i64;
    i - ((x < i as f64) as i64)
}

/// Side of the lattice table value noise reads from (a power of two: indices wrap by masking).
const LATTICE: usize = 256;

/// Random lattice values in [0, 1], from [`hash2`]: a table lookup is cheaper per ray than
/// hashing four lattice points.
fn lattice() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        (0..LATTICE * LATTICE)
            .map(|i| {
                hash2((i % LATTICE) as i64, (i / LATTICE) as i64, 0x0f0c_u32) as f32
                    / u32::MAX as f32
            })
            .collect()
    })
}

/// Smooth value noise in [0, 1] (quintic interpolation of lattice values); `seed` shifts the
/// lattice so octaves and textures decorrelate.
#[inline]
fn value_noise(table: &[f32], x: f64, y: f64, seed: u32) -> f32 {
    let (xi, yi) = (ifloor(x), ifloor(y));
    let fx = (x - xi as f64) as f32;
    let fy = (y - yi as f64) as f32;
    let q = |t: f32| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let (sx, sy) = (q(fx), q(fy));
    let m = LATTICE as i64 - 1;
    let x0 = (xi.wrapping_add(seed as i64 * 71)) & m;
    let y0 = (yi.wrapping_add(seed as i64 * 37)) & m;
    let x1 = (x0 + 1) & m;
    let y1 = (y0 + 1) & m;
    let at = |x: i64, y: i64| table[(y as usize) * LATTICE + x as usize];
    let top = at(x0, y0) + (at(x1, y0) - at(x0, y0)) * sx;
    let bottom = at(x0, y1) + (at(x1, y1) - at(x0, y1)) * sx;
    top + (bottom - top) * sy
}

/// Sum of `octaves` value-noise octaves, each twice the frequency and half the amplitude.
pub fn fractal_noise(x: f64, y: f64, octaves: u32, seed: u32) -> f32 {
    let mut sum = 0.0f32;
    let mut norm = 0.0f32;
    let mut amp = 1.0f32;
    let mut f = 1.0f64;
    let table = lattice();
    for o in 0..octaves.max(1) {
        sum += amp * value_noise(table, x * f, y * f, seed.wrapping_add(o.wrapping_mul(1013)));
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_bounded_and_varied() {
        let mut lo = f32::MAX;
        let mut hi = f32::MIN;
        for i in 0..1000 {
            let x = i as f64 * 0.173;
            let n = fractal_noise(x, x * 0.7, 4, 9);
            assert_eq!(n, fractal_noise(x, x * 0.7, 4, 9));
            assert!((0.0..=1.0).contains(&n));
            lo = lo.min(n);
            hi = hi.max(n);
        }
        assert!(hi - lo > 0.4, "noise should vary: {lo}..{hi}");
    }

    #[test]
    fn checker_and_split() {
        let c = Texture::Checker {
            size_m: 0.1,
            a: [0.0; 3],
            b: [1.0; 3],
        };
        assert_eq!(c.sample([0.05, 0.05]), [0.0; 3]);
        assert_eq!(c.sample([0.15, 0.05]), [1.0; 3]);
        assert_eq!(c.sample([-0.05, 0.05]), [1.0; 3]);
        let s = Texture::Split {
            at_m: 0.5,
            a: [0.1; 3],
            b: [0.9; 3],
        };
        assert_eq!(s.sample([0.49, 3.0]), [0.1; 3]);
        assert_eq!(s.sample([0.51, 3.0]), [0.9; 3]);
    }
}
