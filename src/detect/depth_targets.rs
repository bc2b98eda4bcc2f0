//! Class-agnostic targets from a depth map, for when no detector is configured: connected
//! regions that stand out towards the camera from their surroundings.
//!
//! The surroundings are a local plane fitted (least squares over a square window, iterated with
//! the standing-out pixels left out) so that a slanted table top is background everywhere, even
//! at the image border; pixels nearer than that plane by a margin, joined across continuous
//! depth only, form the regions.
//!
//! Known limit: an object in continuous depth contact with a surface that itself stands out and
//! spans the view (a box standing on a table seen in front of a wall) joins that surface's
//! region, which the border rule then drops; free-standing or occluding objects are found.

use rayon::prelude::*;
use serde::Serialize;

use super::{BoxXyxy, DetectError};

/// Tuning of [`depth_targets`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthTargetParams {
    /// Half-size of the background window (0: a third of the larger image side). Regions much
    /// larger than the window read as background.
    pub window_radius_px: usize,
    /// A pixel stands out when nearer than the background by max(this, rel · background).
    pub min_prominence_m: f32,
    pub min_prominence_rel: f32,
    /// Smallest region kept (0: 0.1 % of the image).
    pub min_area_px: usize,
    /// Regions covering more of the image than this are background, not targets.
    pub max_area_fraction: f32,
    /// Background re-fits without the standing-out pixels.
    pub iterations: usize,
    /// Regions touching at least this many image sides are support surfaces or foreground
    /// clutter spanning the view (a table top), not targets.
    pub max_border_sides: usize,
}

impl Default for DepthTargetParams {
    fn default() -> Self {
        Self {
            window_radius_px: 0,
            min_prominence_m: 0.01,
            min_prominence_rel: 0.03,
            min_area_px: 0,
            max_area_fraction: 0.5,
            iterations: 4,
            max_border_sides: 3,
        }
    }
}

/// A class-agnostic target found in the depth map (reference-frame pixels).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DepthTarget {
    #[serde(rename = "box")]
    pub bbox: BoxXyxy,
    pub area_px: usize,
    /// Mean depth of the region.
    pub depth_m: f32,
    /// Mean background depth under it.
    pub background_depth_m: f32,
}

/// Summed-area tables of the moments needed for a local plane fit, over every `step`-th pixel
/// of every `step`-th row: the fit window is hundreds of pixels wide, and a thousand samples
/// fit its plane as well as all of them, at a fraction of the memory traffic.
struct Moments {
    step: usize,
    /// Samples per row, plus one.
    w1: usize,
    tables: [Vec<f64>; 9], // n, x, y, xx, xy, yy, d, xd, yd
}

impl Moments {
    fn new(depth: &[f32], use_px: &[bool], width: usize, height: usize, step: usize) -> Self {
        let step = step.max(1);
        let (gw, gh) = (width.div_ceil(step), height.div_ceil(step));
        let w1 = gw + 1;
        // The nine tables are independent: one task each.
        let table = |k: usize| {
            let mut t = vec![0f64; w1 * (gh + 1)];
            for gy in 0..gh {
                let mut row = 0f64;
                for gx in 0..gw {
                    let (x, y) = (gx * step, gy * step);
                    let i = y * width + x;
                    if use_px[i] {
                        let (xf, yf, d) = (x as f64, y as f64, f64::from(depth[i]));
                        row += match k {
                            0 => 1.0,
                            1 => xf,
                            2 => yf,
                            3 => xf * xf,
                            4 => xf * yf,
                            5 => yf * yf,
                            6 => d,
                            7 => xf * d,
                            _ => yf * d,
                        };
                    }
                    let o = (gy + 1) * w1 + gx + 1;
                    t[o] = t[o - w1] + row;
                }
            }
            t
        };
        let mut built: Vec<Vec<f64>> = (0..9).into_par_iter().map(table).collect();
        let tables: [Vec<f64>; 9] = std::array::from_fn(|k| std::mem::take(&mut built[k]));
        Self { step, w1, tables }
    }

    /// The sampled columns in [x0, x1]: table columns [⌈x0/s⌉, ⌊x1/s⌋ + 1) (see [`Self::sums`]).
    fn columns(&self, x0: usize, x1: usize) -> (usize, usize) {
        (x0.div_ceil(self.step), x1 / self.step + 1)
    }

    /// Sums over the samples in the inclusive pixel rectangle [x0, x1] × [y0, y1].
    fn sums(&self, x0: usize, y0: usize, x1: usize, y1: usize) -> [f64; 9] {
        let s = self.step;
        // Samples gx·s with x0 ≤ gx·s ≤ x1: gx in [⌈x0/s⌉, ⌊x1/s⌋] (table columns g + 1).
        let (gx0, gy0) = (x0.div_ceil(s), y0.div_ceil(s));
        let (gx1, gy1) = (x1 / s + 1, y1 / s + 1);
        if gx1 <= gx0 || gy1 <= gy0 {
            return [0.0; 9];
        }
        let (a, b, c, d) = (
            gy0 * self.w1 + gx0,
            gy0 * self.w1 + gx1,
            gy1 * self.w1 + gx0,
            gy1 * self.w1 + gx1,
        );
        std::array::from_fn(|k| {
            let t = &self.tables[k];
            t[d] - t[b] - t[c] + t[a]
        })
    }
}

/// Background depth at (px, py) and its slope along x: the plane fitted to the window sums,
/// at that pixel; the window mean (slope 0) where the plane is ill-determined; NaN without
/// samples. The slope carries the value along a run of pixels whose window holds the same
/// samples (the same plane).
fn plane_at(s: [f64; 9], px: f64, py: f64) -> (f64, f64) {
    let n = s[0];
    if n < 1.0 {
        return (f64::NAN, 0.0);
    }
    // Centre the coordinates on the pixel: u = x − px, v = y − py.
    let su = s[1] - n * px;
    let sv = s[2] - n * py;
    let suu = s[3] - 2.0 * px * s[1] + n * px * px;
    let suv = s[4] - px * s[2] - py * s[1] + n * px * py;
    let svv = s[5] - 2.0 * py * s[2] + n * py * py;
    let sd = s[6];
    let sud = s[7] - px * s[6];
    let svd = s[8] - py * s[6];
    // Solve [[n su sv] [su suu suv] [sv suv svv]] · [a b c] = [sd sud svd] for a (Cramer).
    let det3 = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let a = [[n, su, sv], [su, suu, suv], [sv, suv, svv]];
    let det = det3(a);
    // Relative conditioning: compare with the product of the diagonal.
    if n < 6.0 || det.abs() <= 1e-9 * (n * suu * svv).abs().max(1e-300) {
        return (sd / n, 0.0);
    }
    let a0 = [[sd, su, sv], [sud, suu, suv], [svd, suv, svv]];
    let a1 = [[n, sd, sv], [su, sud, suv], [sv, svd, svv]];
    (det3(a0) / det, det3(a1) / det)
}

/// Depth maps larger than this on their longer side are searched at a whole fraction of their
/// size (every k-th pixel of every k-th row): targets are at least 0.1 % of the image, so a
/// 1024-pixel working size keeps every one of them, with a ninth of the pixels at 2736×2192.
const WORK_SIDE_PX: usize = 1024;

/// Find regions of `depth_m` (row-major `width`×`height`, metres; NaN, ≤ 0 or inf = no depth)
/// that stand out towards the camera. Sorted by area, largest first.
pub fn depth_targets(
    depth_m: &[f32],
    width: usize,
    height: usize,
    p: &DepthTargetParams,
) -> Result<Vec<DepthTarget>, DetectError> {
    if width == 0 || height == 0 || depth_m.len() != width * height {
        return Err(DetectError::Preprocess(format!(
            "depth map of {} values is not {width}x{height}",
            depth_m.len()
        )));
    }
    let k = width.max(height).div_ceil(WORK_SIDE_PX);
    if k <= 1 {
        return depth_targets_at(depth_m, width, height, p);
    }
    // Point samples, not block means: a mean across a depth edge would make a ramp that joins
    // an object to its background.
    let (w, h) = (width.div_ceil(k), height.div_ceil(k));
    let small: Vec<f32> = (0..w * h)
        .map(|i| depth_m[(i / w) * k * width + (i % w) * k])
        .collect();
    let q = DepthTargetParams {
        window_radius_px: p.window_radius_px / k,
        min_area_px: p.min_area_px.div_ceil(k * k),
        ..*p
    };
    let mut found = depth_targets_at(&small, w, h, &q)?;
    for t in &mut found {
        let [x0, y0, x1, y1] = t.bbox;
        let s = k as f32;
        t.bbox = [
            x0 * s,
            y0 * s,
            (x1 * s).min(width as f32),
            (y1 * s).min(height as f32),
        ];
        t.area_px *= k * k;
    }
    Ok(found)
}

/// Row `y` of the background (`bg.len()` pixels wide): at each pixel, the plane fitted to the
/// samples of the window of `radius` around it. The window's samples change only where one
/// of its edges crosses a sampled column, so one plane is solved per run of pixels and carried
/// along the run by its slope: the same plane as a solve at every pixel, with about one solve
/// per half sampling step (a fifth of the pixels at the 1024-px working size, whose step is
/// 10 px).
fn background_row(m: &Moments, y: usize, radius: usize, height: usize, bg: &mut [f32]) {
    let width = bg.len();
    let (y0, y1) = (y.saturating_sub(radius), (y + radius).min(height - 1));
    let mut run: Option<((usize, usize), f64, f64, usize)> = None;
    for (x, b) in bg.iter_mut().enumerate() {
        let (x0, x1) = (x.saturating_sub(radius), (x + radius).min(width - 1));
        let cols = m.columns(x0, x1);
        let (value, slope, at) = match run {
            Some((c, value, slope, at)) if c == cols => (value, slope, at),
            _ => {
                let (value, slope) = plane_at(m.sums(x0, y0, x1, y1), x as f64, y as f64);
                run = Some((cols, value, slope, x));
                (value, slope, x)
            }
        };
        *b = (value + slope * (x - at) as f64) as f32;
    }
}

/// [`depth_targets`] at the map's own size.
fn depth_targets_at(
    depth_m: &[f32],
    width: usize,
    height: usize,
    p: &DepthTargetParams,
) -> Result<Vec<DepthTarget>, DetectError> {
    let n = width * height;
    let valid: Vec<bool> = depth_m.iter().map(|d| d.is_finite() && *d > 0.0).collect();
    let radius = if p.window_radius_px > 0 {
        p.window_radius_px
    } else {
        (width.max(height) / 3).max(2)
    };
    let min_area = if p.min_area_px > 0 {
        p.min_area_px
    } else {
        (n / 1000).max(4)
    };

    // About 32 samples across the fit window's radius (every pixel for small windows).
    let step = (radius / 32).max(1);
    let mut foreground = vec![false; n];
    let mut background = vec![f32::NAN; n];
    for _ in 0..p.iterations.max(1) {
        let use_px: Vec<bool> = (0..n).map(|i| valid[i] && !foreground[i]).collect();
        let m = Moments::new(depth_m, &use_px, width, height, step);
        // Rows are independent (a plane fit per pixel from the moments): one row per task.
        background
            .par_chunks_mut(width)
            .zip(foreground.par_chunks_mut(width))
            .enumerate()
            .for_each(|(y, (bg, fg))| {
                background_row(&m, y, radius, height, bg);
                for (x, (&b, fg)) in bg.iter().zip(fg.iter_mut()).enumerate() {
                    let i = y * width + x;
                    *fg = valid[i]
                        && b.is_finite()
                        && b - depth_m[i] > p.min_prominence_m.max(p.min_prominence_rel * b);
                }
            });
    }

    // 4-connected components of the foreground.
    let mut seen = vec![false; n];
    let mut targets = Vec::new();
    let mut stack = Vec::new();
    for start in 0..n {
        if !foreground[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        let (mut area, mut sum_d, mut sum_b) = (0usize, 0f64, 0f64);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % width, i / width);
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
            area += 1;
            sum_d += f64::from(depth_m[i]);
            sum_b += f64::from(background[i]);
            // Neighbours join only across a continuous surface: a depth jump separates two
            // objects that touch in the image.
            let d_here = depth_m[i];
            let mut visit = |j: usize| {
                let jump = (depth_m[j] - d_here).abs();
                if foreground[j]
                    && !seen[j]
                    && jump <= p.min_prominence_m.max(p.min_prominence_rel * d_here)
                {
                    seen[j] = true;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < width {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - width);
            }
            if y + 1 < height {
                visit(i + width);
            }
        }
        let sides = [x0 == 0, y0 == 0, x1 + 1 == width, y1 + 1 == height]
            .iter()
            .filter(|&&t| t)
            .count();
        if area >= min_area
            && (area as f32) <= p.max_area_fraction * n as f32
            && sides < p.max_border_sides
        {
            targets.push(DepthTarget {
                bbox: [x0 as f32, y0 as f32, (x1 + 1) as f32, (y1 + 1) as f32],
                area_px: area,
                depth_m: (sum_d / area as f64) as f32,
                background_depth_m: (sum_b / area as f64) as f32,
            });
        }
    }
    targets.sort_by_key(|t| std::cmp::Reverse(t.area_px));
    Ok(targets)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A slanted table (depth grows towards the top of the image) with two boxes on it.
    fn scene(width: usize, height: usize) -> Vec<f32> {
        let mut d: Vec<f32> = (0..width * height)
            .map(|i| 0.8 + 0.4 * (1.0 - (i / width) as f32 / height as f32))
            .collect();
        for (x0, y0, x1, y1, dz) in [(10, 30, 30, 60, 0.15), (60, 20, 70, 35, 0.1)] {
            for y in y0..y1 {
                for x in x0..x1 {
                    d[y * width + x] -= dz;
                }
            }
        }
        d
    }

    #[test]
    fn finds_objects_on_a_slanted_plane_and_nothing_else() {
        let (w, h) = (96, 72);
        let d = scene(w, h);
        let t = depth_targets(&d, w, h, &DepthTargetParams::default()).unwrap();
        assert_eq!(t.len(), 2, "{t:#?}");
        assert_eq!(t[0].bbox, [10.0, 30.0, 30.0, 60.0]);
        assert_eq!(t[0].area_px, 600);
        assert_eq!(t[1].bbox, [60.0, 20.0, 70.0, 35.0]);
        assert!(t[0].depth_m < t[0].background_depth_m - 0.1);
    }

    #[test]
    fn touching_objects_at_different_depths_stay_apart_and_spanning_bands_are_dropped() {
        let (w, h) = (90, 60);
        let mut d = vec![2.0f32; w * h];
        for y in 10..30 {
            for x in 10..50 {
                d[y * w + x] = if x < 30 { 1.0 } else { 1.5 };
            }
        }
        // A near band across the bottom, touching three sides.
        for y in 50..60 {
            for x in 0..w {
                d[y * w + x] = 1.2;
            }
        }
        let t = depth_targets(&d, w, h, &DepthTargetParams::default()).unwrap();
        let boxes: Vec<BoxXyxy> = t.iter().map(|t| t.bbox).collect();
        assert_eq!(boxes.len(), 2, "{t:#?}");
        assert!(boxes.contains(&[10.0, 10.0, 30.0, 30.0]), "{boxes:?}");
        assert!(boxes.contains(&[30.0, 10.0, 50.0, 30.0]), "{boxes:?}");
    }

    #[test]
    fn a_large_map_is_searched_smaller_with_boxes_in_its_own_pixels() {
        // The slanted table with its two boxes at 2880×2160 (searched at every third pixel).
        let (w, h) = (96 * 30, 72 * 30);
        let small = scene(96, 72);
        let d: Vec<f32> = (0..w * h)
            .map(|i| small[(i / w / 30) * 96 + (i % w) / 30])
            .collect();
        let t = depth_targets(&d, w, h, &DepthTargetParams::default()).unwrap();
        assert_eq!(t.len(), 2, "{t:#?}");
        let s = 30.0;
        let want = [[10.0, 30.0, 30.0, 60.0], [60.0, 20.0, 70.0, 35.0]];
        for (t, b) in t.iter().zip(want) {
            for (got, edge) in t.bbox.iter().zip(b) {
                assert!((got - edge * s).abs() <= 3.0, "{:?} vs {b:?}·30", t.bbox);
            }
        }
        assert!((t[0].area_px as f32 - 600.0 * s * s).abs() < 0.02 * 600.0 * s * s);
    }

    #[test]
    fn a_background_row_is_the_plane_solved_at_every_pixel() {
        // A slanted, bumpy map with holes, fitted over a window wide enough to be sampled.
        let (w, h) = (300, 120);
        let depth: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                1.0 + 0.002 * x - 0.003 * y + 0.05 * (0.37 * x).sin() * (0.21 * y).cos()
            })
            .collect();
        let use_px: Vec<bool> = (0..w * h).map(|i| i % 7 != 3).collect();
        let (radius, step) = (96, 3);
        let m = Moments::new(&depth, &use_px, w, h, step);
        let mut solves = 0;
        for y in [0, 17, 60, h - 1] {
            let mut row = vec![0f32; w];
            background_row(&m, y, radius, h, &mut row);
            let (y0, y1) = (y.saturating_sub(radius), (y + radius).min(h - 1));
            let mut last = None;
            for (x, &got) in row.iter().enumerate() {
                let (x0, x1) = (x.saturating_sub(radius), (x + radius).min(w - 1));
                let want = plane_at(m.sums(x0, y0, x1, y1), x as f64, y as f64).0 as f32;
                assert!(
                    (got - want).abs() <= 1e-6 * want.abs(),
                    "({x}, {y}): {got} against {want}"
                );
                if last != Some(m.columns(x0, x1)) {
                    solves += 1;
                    last = Some(m.columns(x0, x1));
                }
            }
        }
        // The runs are what makes it cheaper: far fewer planes than pixels.
        assert!(solves * 2 < 4 * w, "{solves} solves for {} pixels", 4 * w);
    }

    #[test]
    fn a_plain_plane_and_invalid_pixels_give_nothing() {
        let (w, h) = (40, 30);
        let mut d: Vec<f32> = (0..w * h).map(|i| 1.0 + 0.01 * (i % w) as f32).collect();
        d[5] = f32::NAN;
        d[6] = 0.0;
        d[7] = f32::INFINITY;
        assert!(depth_targets(&d, w, h, &DepthTargetParams::default())
            .unwrap()
            .is_empty());
        assert!(depth_targets(&d, w + 1, h, &DepthTargetParams::default()).is_err());
        assert!(depth_targets(&[], 0, 0, &DepthTargetParams::default()).is_err());
    }
}
