//! Box geometry and greedy non-maximum suppression.

use super::{BoxXyxy, Detection};

/// Area of a box (0 for degenerate or inverted boxes).
pub fn area(b: &BoxXyxy) -> f32 {
    (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
}

/// Intersection over union of two boxes (0 when both are empty).
pub fn iou(a: &BoxXyxy, b: &BoxXyxy) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let union = area(a) + area(b) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// Smallest box holding both.
pub fn union_box(a: &BoxXyxy, b: &BoxXyxy) -> BoxXyxy {
    [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[2].max(b[2]),
        a[3].max(b[3]),
    ]
}

/// Greedy NMS: highest score first, dropping any later box whose IoU with a kept one exceeds
/// `iou_threshold` (within its class unless `class_agnostic`). Keeps at most `max_keep`; the
/// result is sorted by descending score (ties: lower class id, then input order).
pub fn nms(
    mut dets: Vec<Detection>,
    iou_threshold: f32,
    class_agnostic: bool,
    max_keep: usize,
) -> Vec<Detection> {
    dets.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(a.class_id.cmp(&b.class_id))
    });
    let mut kept: Vec<Detection> = Vec::new();
    for d in dets {
        if kept.len() >= max_keep {
            break;
        }
        let suppressed = kept.iter().any(|k| {
            (class_agnostic || k.class_id == d.class_id) && iou(&k.bbox, &d.bbox) > iou_threshold
        });
        if !suppressed {
            kept.push(d);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(class_id: usize, score: f32, bbox: BoxXyxy) -> Detection {
        Detection {
            class_id,
            score,
            bbox,
        }
    }

    #[test]
    fn iou_of_known_boxes() {
        let a = [0.0, 0.0, 2.0, 2.0];
        assert_eq!(iou(&a, &a), 1.0);
        assert_eq!(iou(&a, &[1.0, 0.0, 3.0, 2.0]), 2.0 / 6.0);
        assert_eq!(iou(&a, &[5.0, 5.0, 6.0, 6.0]), 0.0);
        assert_eq!(iou(&[0.0; 4], &[0.0; 4]), 0.0);
        assert_eq!(union_box(&a, &[1.0, -1.0, 3.0, 1.0]), [0.0, -1.0, 3.0, 2.0]);
    }

    #[test]
    fn suppresses_overlaps_within_a_class_only() {
        let dets = vec![
            det(0, 0.5, [0.0, 0.0, 10.0, 10.0]),
            det(0, 0.9, [1.0, 1.0, 11.0, 11.0]),
            det(1, 0.7, [0.0, 0.0, 10.0, 10.0]),
            det(0, 0.4, [50.0, 50.0, 60.0, 60.0]),
        ];
        let kept = nms(dets.clone(), 0.45, false, 100);
        let scores: Vec<f32> = kept.iter().map(|d| d.score).collect();
        assert_eq!(scores, vec![0.9, 0.7, 0.4]);
        let agnostic = nms(dets.clone(), 0.45, true, 100);
        let scores: Vec<f32> = agnostic.iter().map(|d| d.score).collect();
        assert_eq!(scores, vec![0.9, 0.4]);
        assert_eq!(nms(dets, 0.45, false, 1).len(), 1);
    }

    #[test]
    fn threshold_is_strict() {
        // IoU exactly 1/3: kept at threshold 1/3, dropped just below it.
        let dets = vec![
            det(0, 0.9, [0.0, 0.0, 2.0, 2.0]),
            det(0, 0.8, [1.0, 0.0, 3.0, 2.0]),
        ];
        assert_eq!(nms(dets.clone(), 1.0 / 3.0, false, 10).len(), 2);
        assert_eq!(nms(dets, 0.3, false, 10).len(), 1);
    }
}
