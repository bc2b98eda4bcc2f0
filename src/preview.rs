//! Pictures for a person: the depth map colour-mapped, with a colour bar under it that carries
//! its range in metres (a 16-bit depth PNG is near-black in any viewer). Pure buffers in and out.

/// Height of the strip under the image that holds the colour bar and its labels.
fn strip_height(width: usize) -> usize {
    (width / 16).clamp(28, 64)
}

/// The colour of `t` in [0, 1] (near = warm, far = cool): red → yellow → green → cyan → blue.
pub fn ramp(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = (1.5 - (4.0 * t - 0.5).abs())
        .clamp(0.0, 1.0)
        .max(if t < 0.25 { 1.0 } else { 0.0 });
    let g = (1.5 - (4.0 * t - 2.0).abs()).clamp(0.0, 1.0);
    let b = (1.5 - (4.0 * t - 3.5).abs()).clamp(0.0, 1.0);
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// The 2nd–98th percentile of the finite, positive depths (the preview's range), or None.
pub fn depth_range_m(depth_m: &[f32]) -> Option<(f32, f32)> {
    value_range(depth_m, metric)
}

/// A metric depth counts where it is finite and positive.
fn metric(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// The 2nd–98th percentile of the values that count.
fn value_range(values: &[f32], counts: fn(f32) -> bool) -> Option<(f32, f32)> {
    let mut v: Vec<f32> = values.iter().copied().filter(|&d| counts(d)).collect();
    if v.is_empty() {
        return None;
    }
    // The two ranks a sort would give, by selection (a full sort of a 6 Mpx map took a
    // tenth of a second); the lower one is then among the values below the upper.
    let rank = |p: f64| ((v.len() - 1) as f64 * p) as usize;
    let (i_lo, i_hi) = (rank(0.02), rank(0.98));
    let hi = *v.select_nth_unstable_by(i_hi, f32::total_cmp).1;
    let lo = *v[..=i_hi].select_nth_unstable_by(i_lo, f32::total_cmp).1;
    // A flat range still gets a width that f32 can resolve at its distance.
    Some((lo, hi.max(lo + lo.abs().max(1.0) * 1e-4)))
}

/// Colour-mapped depth (invalid = black) over a strip with the colour bar and the range's
/// ends and middle in metres. Returns (width, height, RGB8).
pub fn depth_preview(depth_m: &[f32], width: usize, height: usize) -> (usize, usize, Vec<u8>) {
    preview(depth_m, width, height, metric, " m")
}

/// The same for an order-only stack's relative depth (focus index, any finite value; the
/// labels carry no unit).
pub fn index_preview(index: &[f32], width: usize, height: usize) -> (usize, usize, Vec<u8>) {
    preview(index, width, height, f32::is_finite, "")
}

fn preview(
    depth_m: &[f32],
    width: usize,
    height: usize,
    counts: fn(f32) -> bool,
    unit: &str,
) -> (usize, usize, Vec<u8>) {
    let (lo, hi) = value_range(depth_m, counts).unwrap_or((0.0, 1.0));
    let strip = strip_height(width);
    let out_h = height + strip;
    let mut rgb = vec![0u8; width * out_h * 3];
    for (px, &d) in rgb
        .chunks_exact_mut(3)
        .zip(depth_m.iter().take(width * height))
    {
        if counts(d) {
            px.copy_from_slice(&ramp((d - lo) / (hi - lo)));
        }
    }
    // The strip: dark grey, the bar across the middle 80 %, labels under its ends and middle.
    let strip_rgb = &mut rgb[width * height * 3..];
    strip_rgb.fill(32);
    let scale = (strip / 14).max(1);
    let (bar_y0, bar_y1) = (strip / 8, strip / 8 + strip / 3);
    let (bar_x0, bar_x1) = (width / 10, width - width / 10);
    if bar_x1 > bar_x0 + 1 {
        for y in bar_y0..bar_y1 {
            for x in bar_x0..bar_x1 {
                let t = (x - bar_x0) as f32 / (bar_x1 - bar_x0 - 1) as f32;
                let i = (y * width + x) * 3;
                strip_rgb[i..i + 3].copy_from_slice(&ramp(t));
            }
        }
    }
    let label_y = bar_y1 + strip / 10;
    let labels = [
        (bar_x0, format!("{lo:.2}{unit}")),
        (
            (bar_x0 + bar_x1) / 2,
            format!("{:.2}{unit}", 0.5 * (lo + hi)),
        ),
        (bar_x1, format!("{hi:.2}{unit}")),
    ];
    for (x_centre, text) in &labels {
        let text_w = text.len() * 6 * scale;
        let x0 = x_centre.saturating_sub(text_w / 2);
        draw_text(strip_rgb, width, strip, x0, label_y, scale, text);
    }
    (width, out_h, rgb)
}

/// 5×7 glyphs (rows top to bottom, bit 4 = leftmost column) for what the labels use.
fn glyph(c: char) -> Option<[u8; 7]> {
    Some(match c {
        '0' => [0x0e, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0e],
        '1' => [0x04, 0x0c, 0x04, 0x04, 0x04, 0x04, 0x0e],
        '2' => [0x0e, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1f],
        '3' => [0x1f, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0e],
        '4' => [0x02, 0x06, 0x0a, 0x12, 0x1f, 0x02, 0x02],
        '5' => [0x1f, 0x10, 0x1e, 0x01, 0x01, 0x11, 0x0e],
        '6' => [0x06, 0x08, 0x10, 0x1e, 0x11, 0x11, 0x0e],
        '7' => [0x1f, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0e, 0x11, 0x11, 0x0e, 0x11, 0x11, 0x0e],
        '9' => [0x0e, 0x11, 0x11, 0x0f, 0x01, 0x02, 0x0c],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0c, 0x0c],
        '-' => [0x00, 0x00, 0x00, 0x1f, 0x00, 0x00, 0x00],
        'm' => [0x00, 0x00, 0x1a, 0x15, 0x15, 0x11, 0x11],
        ' ' => [0; 7],
        _ => return None,
    })
}

/// Draw `text` in white at (x0, y0), each glyph pixel `scale`² pixels; clipped to the buffer.
fn draw_text(
    rgb: &mut [u8],
    width: usize,
    height: usize,
    x0: usize,
    y0: usize,
    scale: usize,
    text: &str,
) {
    for (n, c) in text.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let gx = x0 + n * 6 * scale;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let (x, y) = (gx + col * scale + dx, y0 + r * scale + dy);
                        if x < width && y < height {
                            let i = (y * width + x) * 3;
                            rgb[i..i + 3].copy_from_slice(&[255, 255, 255]);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_runs_warm_to_cool() {
        let near = ramp(0.0);
        let far = ramp(1.0);
        assert!(near[0] > 200 && near[2] < 50, "{near:?}");
        assert!(far[2] > 200 && far[0] < 50, "{far:?}");
    }

    #[test]
    fn preview_maps_depth_and_draws_a_labelled_bar() {
        let (w, h) = (320, 120);
        // Depth from 1 m (left) to 3 m (right); one invalid pixel.
        let mut depth: Vec<f32> = (0..w * h)
            .map(|i| 1.0 + 2.0 * (i % w) as f32 / (w - 1) as f32)
            .collect();
        depth[5 * w + 5] = f32::NAN;
        let (ow, oh, rgb) = depth_preview(&depth, w, h);
        assert_eq!(ow, w);
        let strip = oh - h;
        assert!(strip >= 28);
        let px = |x: usize, y: usize| {
            let i = (y * ow + x) * 3;
            [rgb[i], rgb[i + 1], rgb[i + 2]]
        };
        assert_eq!(px(5, 5), [0, 0, 0], "invalid depth is black");
        // Near is warm, far is cool, in the image and along the bar.
        assert!(px(10, 60)[0] > px(w - 10, 60)[0]);
        assert!(px(10, 60)[2] < px(w - 10, 60)[2]);
        let bar_y = h + strip / 8 + 1;
        assert_eq!(px(w / 10, bar_y), ramp(0.0));
        assert_eq!(px(w - w / 10 - 1, bar_y), ramp(1.0));
        // Labels: white pixels under the bar, and none where no label is.
        let white = (h + strip / 2..oh)
            .flat_map(|y| (0..ow).map(move |x| (x, y)))
            .filter(|&(x, y)| px(x, y) == [255, 255, 255])
            .count();
        assert!(white > 50, "{white} label pixels");
    }

    #[test]
    fn index_preview_counts_negative_indices_and_labels_without_metres() {
        let (w, h) = (320, 40);
        // Focus index from −0.5 (half a step nearer than the nearest frame) to 6.
        let index: Vec<f32> = (0..w * h)
            .map(|i| -0.5 + 6.5 * (i % w) as f32 / (w - 1) as f32)
            .collect();
        let (_, _, rgb) = index_preview(&index, w, h);
        let (_, _, as_depth) = depth_preview(&index, w, h);
        // Left column: the near colour (warm) as an index, black (invalid) as a depth.
        let left = &rgb[(10 * w) * 3..(10 * w) * 3 + 3];
        assert!(left[0] > 200, "{left:?}");
        assert_eq!(&as_depth[(10 * w) * 3..(10 * w) * 3 + 3], &[0, 0, 0]);
        // The labels differ (no " m" glyph pair) but both strips carry text.
        assert_ne!(rgb[w * h * 3..], as_depth[w * h * 3..]);
    }

    #[test]
    fn range_ignores_invalid_depths_and_none_when_empty() {
        assert_eq!(depth_range_m(&[f32::NAN, 0.0, -1.0]), None);
        let (lo, hi) = depth_range_m(&[1.0, 2.0, f32::INFINITY, 3.0]).unwrap();
        assert!((1.0..=3.0).contains(&lo) && hi > lo);
    }

    #[test]
    fn range_is_the_sorted_values_percentiles() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for n in [1usize, 2, 3, 50, 51, 10_007] {
            // Coarse values (many ties), some invalid.
            let v: Vec<f32> = (0..n)
                .map(|_| match rng.gen_range(0..10) {
                    0 => f32::NAN,
                    1 => -1.0,
                    _ => (rng.gen_range(1..200) as f32) * 0.01,
                })
                .collect();
            let mut s: Vec<f32> = v.iter().copied().filter(|&d| metric(d)).collect();
            s.sort_by(f32::total_cmp);
            let got = depth_range_m(&v);
            if s.is_empty() {
                assert_eq!(got, None);
                continue;
            }
            let q = |p: f64| s[((s.len() - 1) as f64 * p) as usize];
            let (lo, hi) = got.unwrap();
            assert_eq!(lo.to_bits(), q(0.02).to_bits(), "n = {n}");
            let want_hi = q(0.98).max(lo + lo.abs().max(1.0) * 1e-4);
            assert_eq!(hi.to_bits(), want_hi.to_bits(), "n = {n}");
        }
    }

    #[test]
    fn every_label_character_has_a_glyph() {
        for c in "0123456789.- m".chars() {
            assert!(glyph(c).is_some(), "{c}");
        }
    }
}
