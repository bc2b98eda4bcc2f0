//! 2D FFT on row-major complex buffers (rustfft rows, transpose, rows), rayon-parallel.

use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// Forward and inverse plans for a w×h grid. The inverse is unnormalised, like rustfft's.
pub struct Fft2 {
    pub width: usize,
    pub height: usize,
    fw_row: Arc<dyn Fft<f32>>,
    fw_col: Arc<dyn Fft<f32>>,
    inv_row: Arc<dyn Fft<f32>>,
    inv_col: Arc<dyn Fft<f32>>,
}

fn run(plan: &Arc<dyn Fft<f32>>, data: &mut [Complex32], len: usize) {
    let rows_per = (4096 / len).max(1);
    data.par_chunks_mut(len * rows_per).for_each(|chunk| {
        let mut scratch = vec![Complex32::default(); plan.get_inplace_scratch_len()];
        plan.process_with_scratch(chunk, &mut scratch);
    });
}

fn transpose(src: &[Complex32], w: usize, h: usize, dst: &mut [Complex32]) {
    const B: usize = 32;
    // dst is h wide and w tall; fill it in parallel over blocks of destination rows.
    dst.par_chunks_mut(h * B)
        .enumerate()
        .for_each(|(bx, chunk)| {
            let x0 = bx * B;
            let xs = chunk.len() / h;
            for y0 in (0..h).step_by(B) {
                for y in y0..(y0 + B).min(h) {
                    let row = &src[y * w..];
                    for dx in 0..xs {
                        chunk[dx * h + y] = row[x0 + dx];
                    }
                }
            }
        });
}

impl Fft2 {
    pub fn new(width: usize, height: usize) -> Self {
        let mut p = FftPlanner::new();
        Fft2 {
            width,
            height,
            fw_row: p.plan_fft_forward(width),
            fw_col: p.plan_fft_forward(height),
            inv_row: p.plan_fft_inverse(width),
            inv_col: p.plan_fft_inverse(height),
        }
    }

    fn apply(&self, data: &mut [Complex32], forward: bool) {
        let (w, h) = (self.width, self.height);
        let (r, c) = if forward {
            (&self.fw_row, &self.fw_col)
        } else {
            (&self.inv_row, &self.inv_col)
        };
        run(r, data, w);
        let mut t = vec![Complex32::default(); w * h];
        transpose(data, w, h, &mut t);
        run(c, &mut t, h);
        transpose(&t, h, w, data);
    }

    /// In-place forward 2D DFT.
    pub fn forward(&self, data: &mut [Complex32]) {
        self.apply(data, true);
    }

    /// In-place inverse 2D DFT, normalised by 1/(w·h) so that inverse(forward(x)) = x.
    pub fn inverse(&self, data: &mut [Complex32]) {
        self.apply(data, false);
        let s = 1.0 / (self.width * self.height) as f32;
        data.par_iter_mut().for_each(|v| *v *= s);
    }

    /// Forward transform of a real image.
    pub fn forward_real(&self, img: &[f32]) -> Vec<Complex32> {
        let mut d: Vec<Complex32> = img.iter().map(|&v| Complex32::new(v, 0.0)).collect();
        self.forward(&mut d);
        d
    }
}

/// Signed angular frequency of DFT bin `k` of an `n`-point transform, in (−π, π].
#[inline]
pub fn omega(k: usize, n: usize) -> f32 {
    let k = if 2 * k > n {
        k as f64 - n as f64
    } else {
        k as f64
    };
    (2.0 * std::f64::consts::PI * k / n as f64) as f32
}

/// An FFT-friendly size ≥ `n` that is odd (so no Nyquist bin: real shifts stay real).
pub fn odd_fft_size(n: usize) -> usize {
    let mut m = n.max(1) | 1;
    loop {
        let mut r = m;
        for p in [3, 5, 7] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_shift_theorem() {
        let (w, h) = (15, 9);
        let img: Vec<f32> = (0..w * h).map(|i| ((i * 7919) % 23) as f32).collect();
        let f = Fft2::new(w, h);
        let mut d = f.forward_real(&img);
        // Shift by one column: multiply by exp(−iω).
        for y in 0..h {
            for x in 0..w {
                d[y * w + x] *= Complex32::from_polar(1.0, -omega(x, w));
            }
        }
        f.inverse(&mut d);
        for y in 0..h {
            for x in 0..w {
                let want = img[y * w + (x + w - 1) % w];
                assert!((d[y * w + x].re - want).abs() < 1e-3);
                assert!(d[y * w + x].im.abs() < 1e-3);
            }
        }
        assert_eq!(odd_fft_size(100), 105);
        assert_eq!(odd_fft_size(9), 9);
    }
}
