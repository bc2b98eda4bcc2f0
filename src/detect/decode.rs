//! Exact decoders for the raw outputs of the supported detector families. Each takes the output
//! buffer and its shape and yields candidate boxes in model-input pixels, above the confidence
//! threshold, before NMS. The family always comes from config: a shape that does not fit the
//! named family is an error, never a reason to try another decoder.

use super::config::Family;
use super::{BoxXyxy, DetectError, Detection};

/// YOLOX head strides, in output order.
pub const YOLOX_STRIDES: [usize; 3] = [8, 16, 32];

/// What a decoder needs to know besides the output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodeParams {
    pub family: Family,
    pub input_width: usize,
    pub input_height: usize,
    pub confidence_threshold: f32,
    /// From the class-names file when there is one; checked against the output shape.
    pub num_classes: Option<usize>,
}

/// The output layout once checked: number of classes and of candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputLayout {
    pub num_classes: usize,
    /// Anchors (YOLO) or grid cells (FastestDet).
    pub candidates: usize,
}

/// Grid size of a stride-`s` YOLOX head on an input of `len` pixels (stride-2 3x3 convs with
/// padding 1 round up).
fn grid_len(len: usize, stride: usize) -> usize {
    len.div_ceil(stride)
}

/// Number of YOLOX anchors for an input size (Σ over strides 8, 16, 32 of the grid sizes).
pub fn yolox_anchor_count(input_width: usize, input_height: usize) -> usize {
    YOLOX_STRIDES
        .iter()
        .map(|&s| grid_len(input_width, s) * grid_len(input_height, s))
        .sum()
}

/// Check an output shape against a family; `shape` may hold `None` for dimensions not yet
/// known (a model's symbolic dimensions), which then match anything.
pub fn check_shape(
    shape: &[Option<usize>],
    p: &DecodeParams,
) -> Result<Option<OutputLayout>, DetectError> {
    let expected = expected_shape(p);
    let bad = || DetectError::OutputShape {
        family: p.family,
        shape: shape.iter().map(|d| d.map_or(-1, |v| v as i64)).collect(),
        expected: expected.clone(),
    };
    let rank = match p.family {
        Family::Fastestdet => 4,
        _ => 3,
    };
    if shape.len() != rank || shape[0].is_some_and(|b| b != 1) {
        return Err(bad());
    }
    // (index of the class-count axis, number of non-class entries in it)
    let (class_axis, extra) = match p.family {
        Family::Yolov8 => (1, 4),
        Family::Yolov5 | Family::Yolox => (2, 5),
        Family::Fastestdet => (1, 5),
    };
    let num_classes = match shape[class_axis] {
        Some(n) if n <= extra => return Err(bad()),
        Some(n) => Some(n - extra),
        None => None,
    };
    if let (Some(c), Some(expect)) = (num_classes, p.num_classes) {
        if c != expect {
            return Err(bad());
        }
    }
    let candidates = match p.family {
        Family::Yolov8 => shape[2],
        Family::Yolov5 | Family::Yolox => shape[1],
        Family::Fastestdet => match (shape[2], shape[3]) {
            (Some(h), Some(w)) => Some(h * w),
            _ => None,
        },
    };
    if candidates == Some(0) {
        return Err(bad());
    }
    if p.family == Family::Yolox {
        if let Some(n) = candidates {
            if n != yolox_anchor_count(p.input_width, p.input_height) {
                return Err(bad());
            }
        }
    }
    Ok(match (num_classes, candidates) {
        (Some(num_classes), Some(candidates)) => Some(OutputLayout {
            num_classes,
            candidates,
        }),
        _ => None,
    })
}

/// Human-readable shape the family expects (for error messages).
fn expected_shape(p: &DecodeParams) -> String {
    let c = p
        .num_classes
        .map_or_else(|| "C".to_string(), |c| c.to_string());
    match p.family {
        Family::Yolov8 => format!("[1, 4+{c}, N]"),
        Family::Yolov5 => format!("[1, N, 5+{c}]"),
        Family::Yolox => format!(
            "[1, {}, 5+{c}] (anchors of strides 8/16/32 on {}x{})",
            yolox_anchor_count(p.input_width, p.input_height),
            p.input_width,
            p.input_height
        ),
        Family::Fastestdet => format!("[1, 5+{c}, H, W]"),
    }
}

/// Decode a raw output buffer of shape `shape` into candidate detections (model-input pixels).
pub fn decode(
    output: &[f32],
    shape: &[usize],
    p: &DecodeParams,
) -> Result<Vec<Detection>, DetectError> {
    let known: Vec<Option<usize>> = shape.iter().map(|&d| Some(d)).collect();
    let layout = check_shape(&known, p)?.ok_or_else(|| DetectError::OutputShape {
        family: p.family,
        shape: shape.iter().map(|&d| d as i64).collect(),
        expected: expected_shape(p),
    })?;
    let len: usize = shape.iter().product();
    if output.len() != len {
        return Err(DetectError::OutputShape {
            family: p.family,
            shape: shape.iter().map(|&d| d as i64).collect(),
            expected: format!("{len} values, got {}", output.len()),
        });
    }
    let t = p.confidence_threshold;
    Ok(match p.family {
        Family::Yolov8 => decode_yolov8(output, layout, t),
        Family::Yolov5 => decode_yolov5(output, layout, t),
        Family::Yolox => decode_yolox(output, layout, p.input_width, p.input_height, t),
        Family::Fastestdet => decode_fastestdet(
            output,
            layout,
            shape[2],
            shape[3],
            p.input_width,
            p.input_height,
            t,
        ),
    })
}

fn cxcywh(cx: f32, cy: f32, w: f32, h: f32) -> BoxXyxy {
    [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
}

fn finite(b: &BoxXyxy) -> bool {
    b.iter().all(|v| v.is_finite())
}

/// Index and value of the largest element (first one on ties); NaN never wins.
fn argmax(values: impl Iterator<Item = f32>) -> Option<(usize, f32)> {
    let mut best: Option<(usize, f32)> = None;
    for (i, v) in values.enumerate() {
        let better = match best {
            _ if v.is_nan() => false,
            None => true,
            Some((_, b)) => v > b,
        };
        if better {
            best = Some((i, v));
        }
    }
    best
}

/// True when `v` fails the threshold (NaN always does).
fn below(v: f32, threshold: f32) -> bool {
    v.is_nan() || v < threshold
}

/// Ultralytics YOLOv8/v11: `[1, 4+C, N]`, column n = (cx, cy, w, h, class scores) in input
/// pixels; score = best class score.
fn decode_yolov8(out: &[f32], l: OutputLayout, threshold: f32) -> Vec<Detection> {
    let n = l.candidates;
    let mut dets = Vec::new();
    for a in 0..n {
        let Some((class_id, score)) = argmax((0..l.num_classes).map(|c| out[(4 + c) * n + a]))
        else {
            continue;
        };
        if below(score, threshold) {
            continue;
        }
        let bbox = cxcywh(out[a], out[n + a], out[2 * n + a], out[3 * n + a]);
        if finite(&bbox) {
            dets.push(Detection {
                class_id,
                score,
                bbox,
            });
        }
    }
    dets
}

/// YOLOv5: `[1, N, 5+C]`, row = (cx, cy, w, h, objectness, class scores) in input pixels, all
/// sigmoided; score = objectness · best class score.
fn decode_yolov5(out: &[f32], l: OutputLayout, threshold: f32) -> Vec<Detection> {
    let stride = 5 + l.num_classes;
    let mut dets = Vec::new();
    for row in out.chunks_exact(stride) {
        let obj = row[4];
        if below(obj, threshold) {
            continue;
        }
        let Some((class_id, cls)) = argmax(row[5..].iter().copied()) else {
            continue;
        };
        let score = obj * cls;
        if below(score, threshold) {
            continue;
        }
        let bbox = cxcywh(row[0], row[1], row[2], row[3]);
        if finite(&bbox) {
            dets.push(Detection {
                class_id,
                score,
                bbox,
            });
        }
    }
    dets
}

/// YOLOX raw head: `[1, N, 5+C]`, anchors of strides 8, 16, 32 in that order, row-major in each
/// grid; row = (tx, ty, tw, th, obj, classes), obj and classes sigmoided.
/// cx = (tx+gx)·s, cy = (ty+gy)·s, w = exp(tw)·s, h = exp(th)·s, score = obj · class.
fn decode_yolox(
    out: &[f32],
    l: OutputLayout,
    input_width: usize,
    input_height: usize,
    threshold: f32,
) -> Vec<Detection> {
    let stride_row = 5 + l.num_classes;
    let mut dets = Vec::new();
    let mut rows = out.chunks_exact(stride_row);
    for &s in &YOLOX_STRIDES {
        let (gw, gh) = (grid_len(input_width, s), grid_len(input_height, s));
        let sf = s as f32;
        for gy in 0..gh {
            for gx in 0..gw {
                let Some(row) = rows.next() else {
                    return dets;
                };
                let obj = row[4];
                if below(obj, threshold) {
                    continue;
                }
                let Some((class_id, cls)) = argmax(row[5..].iter().copied()) else {
                    continue;
                };
                let score = obj * cls;
                if below(score, threshold) {
                    continue;
                }
                let cx = (row[0] + gx as f32) * sf;
                let cy = (row[1] + gy as f32) * sf;
                let w = row[2].exp() * sf;
                let h = row[3].exp() * sf;
                let bbox = cxcywh(cx, cy, w, h);
                if finite(&bbox) {
                    dets.push(Detection {
                        class_id,
                        score,
                        bbox,
                    });
                }
            }
        }
    }
    dets
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// FastestDet: `[1, 5+C, H, W]`; ch0 objectness (sigmoided), ch1–2 centre offsets (tanh), ch3–4
/// width/height as a fraction of the image (sigmoid), ch5… class probabilities (softmaxed).
/// score = obj^0.6 · cls^0.4; cx = (col + tanh(ch1)) / W, cy = (row + tanh(ch2)) / H.
fn decode_fastestdet(
    out: &[f32],
    l: OutputLayout,
    grid_h: usize,
    grid_w: usize,
    input_width: usize,
    input_height: usize,
    threshold: f32,
) -> Vec<Detection> {
    let plane = grid_h * grid_w;
    let (iw, ih) = (input_width as f32, input_height as f32);
    let mut dets = Vec::new();
    for row in 0..grid_h {
        for col in 0..grid_w {
            let i = row * grid_w + col;
            let obj = out[i];
            let Some((class_id, cls)) =
                argmax((0..l.num_classes).map(|c| out[(5 + c) * plane + i]))
            else {
                continue;
            };
            if !(obj >= 0.0 && cls >= 0.0) {
                continue;
            }
            let score = obj.powf(0.6) * cls.powf(0.4);
            if below(score, threshold) {
                continue;
            }
            let cx = (col as f32 + out[plane + i].tanh()) / grid_w as f32;
            let cy = (row as f32 + out[2 * plane + i].tanh()) / grid_h as f32;
            let w = sigmoid(out[3 * plane + i]);
            let h = sigmoid(out[4 * plane + i]);
            let bbox = cxcywh(cx * iw, cy * ih, w * iw, h * ih);
            if finite(&bbox) {
                dets.push(Detection {
                    class_id,
                    score,
                    bbox,
                });
            }
        }
    }
    dets
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(family: Family, w: usize, h: usize, c: Option<usize>) -> DecodeParams {
        DecodeParams {
            family,
            input_width: w,
            input_height: h,
            confidence_threshold: 0.25,
            num_classes: c,
        }
    }

    fn close(a: BoxXyxy, b: BoxXyxy) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4)
    }

    #[test]
    fn yolov8_reads_columns() {
        // C = 2, N = 3; anchor 1 is class 1 at 0.9, anchor 2 is below threshold.
        let (c, n) = (2, 3);
        let mut out = vec![0f32; (4 + c) * n];
        let set = |out: &mut Vec<f32>, row: usize, a: usize, v: f32| out[row * n + a] = v;
        for (row, v) in [
            (0, 50.0),
            (1, 40.0),
            (2, 20.0),
            (3, 10.0),
            (5, 0.9),
            (4, 0.1),
        ] {
            set(&mut out, row, 1, v);
        }
        set(&mut out, 4, 2, 0.2);
        let d = decode(
            &out,
            &[1, 4 + c, n],
            &params(Family::Yolov8, 64, 64, Some(2)),
        )
        .unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class_id, 1);
        assert!((d[0].score - 0.9).abs() < 1e-6);
        assert!(close(d[0].bbox, [40.0, 35.0, 60.0, 45.0]));
    }

    #[test]
    fn yolov5_multiplies_objectness() {
        let row_a = [10.0, 10.0, 4.0, 6.0, 0.8, 0.5, 0.75];
        let row_b = [30.0, 30.0, 4.0, 4.0, 0.9, 0.1, 0.2]; // 0.18 < 0.25
        let out: Vec<f32> = row_a.iter().chain(&row_b).copied().collect();
        let d = decode(&out, &[1, 2, 7], &params(Family::Yolov5, 64, 64, None)).unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class_id, 1);
        assert!((d[0].score - 0.6).abs() < 1e-6);
        assert!(close(d[0].bbox, [8.0, 7.0, 12.0, 13.0]));
    }

    #[test]
    fn yolox_grid_decode_uses_stride_and_cell() {
        // 64x64 input: grids 8x8 (s8), 4x4 (s16), 2x2 (s32) → 84 anchors.
        let (w, h, c) = (64, 64, 3);
        let n = yolox_anchor_count(w, h);
        assert_eq!(n, 64 + 16 + 4);
        let stride_row = 5 + c;
        let mut out = vec![0f32; n * stride_row];
        // Anchor in the stride-16 grid at (gx, gy) = (2, 1): index 64 + 1·4 + 2.
        let a = 64 + 4 + 2;
        let row = &mut out[a * stride_row..(a + 1) * stride_row];
        row.copy_from_slice(&[0.5, 0.25, 0.0, 2f32.ln(), 0.9, 0.1, 0.2, 0.8]);
        let d = decode(
            &out,
            &[1, n, stride_row],
            &params(Family::Yolox, w, h, Some(3)),
        )
        .unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class_id, 2);
        assert!((d[0].score - 0.72).abs() < 1e-6);
        let (cx, cy, bw, bh) = (2.5 * 16.0, 1.25 * 16.0, 16.0, 32.0);
        assert!(close(
            d[0].bbox,
            [cx - bw / 2.0, cy - bh / 2.0, cx + bw / 2.0, cy + bh / 2.0]
        ));
        // The same shape under another family is read differently, and a wrong anchor count
        // is an error for YOLOX.
        let e = decode(
            &out[..83 * stride_row],
            &[1, 83, stride_row],
            &params(Family::Yolox, w, h, None),
        );
        assert!(matches!(e, Err(DetectError::OutputShape { .. })));
        let v5 = decode(
            &out,
            &[1, n, stride_row],
            &params(Family::Yolov5, w, h, None),
        )
        .unwrap();
        let half_h = 0.5 * 2f32.ln();
        assert_eq!(v5.len(), 1);
        assert!(close(v5[0].bbox, [0.5, 0.25 - half_h, 0.5, 0.25 + half_h]));
    }

    #[test]
    fn fastestdet_cell_decode() {
        let (c, gh, gw) = (2, 2, 3);
        let plane = gh * gw;
        let mut out = vec![0f32; (5 + c) * plane];
        let i = gw + 2; // row 1, col 2
        out[i] = 0.81; // obj
        out[plane + i] = 0.3; // tx
        out[2 * plane + i] = -0.2; // ty
        out[3 * plane + i] = 0.0; // w → 0.5
        out[4 * plane + i] = 1.0; // h → sigmoid(1)
        out[5 * plane + i] = 0.2;
        out[6 * plane + i] = 0.8;
        let d = decode(
            &out,
            &[1, 5 + c, gh, gw],
            &params(Family::Fastestdet, 96, 64, Some(2)),
        )
        .unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class_id, 1);
        let score = 0.81f32.powf(0.6) * 0.8f32.powf(0.4);
        assert!((d[0].score - score).abs() < 1e-6);
        let cx = (2.0 + 0.3f32.tanh()) / 3.0 * 96.0;
        let cy = (1.0 + (-0.2f32).tanh()) / 2.0 * 64.0;
        let (bw, bh) = (0.5 * 96.0, 64.0 / (1.0 + (-1f32).exp()));
        assert!(close(
            d[0].bbox,
            [cx - bw / 2.0, cy - bh / 2.0, cx + bw / 2.0, cy + bh / 2.0]
        ));
    }

    #[test]
    fn shapes_that_fit_no_decoder_are_errors() {
        let p = |f| params(f, 64, 64, Some(80));
        for (family, shape) in [
            (Family::Yolov8, vec![1, 85, 100]),   // 4+80 = 84 expected
            (Family::Yolov8, vec![1, 4, 100]),    // no classes
            (Family::Yolov5, vec![1, 100, 84]),   // 5+80 = 85 expected
            (Family::Yolov5, vec![2, 100, 85]),   // batch 2
            (Family::Yolox, vec![1, 100, 85]),    // anchor count
            (Family::Fastestdet, vec![1, 85, 4]), // rank
            (Family::Yolov8, vec![1, 84, 0]),     // empty
        ] {
            let out = vec![0f32; shape.iter().product()];
            let e = decode(&out, &shape, &p(family)).unwrap_err();
            let msg = e.to_string();
            assert!(matches!(e, DetectError::OutputShape { .. }), "{msg}");
            assert!(msg.contains(family.name()), "{msg}");
        }
        // Buffer length disagreeing with the shape.
        assert!(decode(&[0.0; 3], &[1, 2, 7], &params(Family::Yolov5, 64, 64, None)).is_err());
    }

    #[test]
    fn symbolic_dimensions_pass_the_early_check() {
        let p = params(Family::Yolov8, 640, 640, Some(80));
        assert_eq!(check_shape(&[Some(1), Some(84), None], &p).unwrap(), None);
        assert!(check_shape(&[Some(1), Some(85), None], &p).is_err());
        let l = check_shape(&[None, Some(84), Some(8400)], &p)
            .unwrap()
            .unwrap();
        assert_eq!((l.num_classes, l.candidates), (80, 8400));
    }

    #[test]
    fn nan_outputs_are_skipped() {
        let out = [
            f32::NAN,
            10.0,
            4.0,
            6.0,
            0.9,
            0.9,
            f32::NAN,
            1.0,
            1.0,
            1.0,
            f32::NAN,
            0.9,
        ];
        let d = decode(&out, &[1, 2, 6], &params(Family::Yolov5, 64, 64, None)).unwrap();
        assert!(d.is_empty());
    }
}
