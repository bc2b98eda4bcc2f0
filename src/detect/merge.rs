//! The paper's merge across the stack (Sec. III-A): each frame's detections are mapped into the
//! reference frame's pixels (undoing the focus breathing, p = pp + (q − pp)/scale), associated
//! into targets (same class, overlapping boxes or close centres, at most one detection per frame),
//! and each target's region is the union of its boxes over the frames it was seen in.

use serde::Serialize;

use super::nms::{area, iou, union_box};
use super::{BoxXyxy, Detection};

/// One frame's detections, in that frame's own pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDetections {
    /// Index of the frame in the stack (`Stack::frames`, near → far).
    pub frame: usize,
    /// Magnification relative to the reference frame (`Frame::scale`).
    pub scale: f64,
    pub detections: Vec<Detection>,
    /// Focus measure of each detection's region in this frame (same order as `detections`);
    /// empty: the detection score stands in for it.
    pub sharpness: Vec<f32>,
}

/// How detections are associated and which targets are kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MergeParams {
    /// Principal point (reference-frame pixels): the fixed point of the magnification.
    pub principal_point_px: [f64; 2],
    /// Boxes overlapping at least this much (IoU) belong to the same target…
    pub min_iou: f32,
    /// …as do boxes whose centres are closer than this fraction of their mean diagonal.
    pub max_centre_distance: f32,
    /// Targets seen in fewer frames are dropped (capped at the number of frames).
    pub min_frames: usize,
    /// Targets whose best score is below this are dropped.
    pub min_score: f32,
    /// A target whose union box overlaps a better target of another class at least this much
    /// (IoU) is the same object under a competing label (car/truck): it is folded into the
    /// better one as an alternative. Above 1: never.
    pub cross_class_iou: f32,
}

impl Default for MergeParams {
    fn default() -> Self {
        Self {
            principal_point_px: [0.0, 0.0],
            min_iou: 0.3,
            max_centre_distance: 0.25,
            min_frames: 2,
            min_score: 0.0,
            cross_class_iou: 0.7,
        }
    }
}

/// One detection that joined a target, in reference-frame pixels.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Member {
    pub frame: usize,
    pub score: f32,
    #[serde(rename = "box")]
    pub bbox: BoxXyxy,
    pub sharpness: f32,
}

/// A competing label for the same object (see [`MergeParams::cross_class_iou`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alternative {
    pub class_id: usize,
    pub best_score: f32,
    pub frames: Vec<usize>,
}

/// A target: one object seen across the stack.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Target {
    pub class_id: usize,
    pub best_score: f32,
    /// Union of the member boxes, reference-frame pixels.
    #[serde(rename = "box")]
    pub bbox: BoxXyxy,
    /// Frames it was seen in, ascending.
    pub frames: Vec<usize>,
    /// The frame where its region is sharpest.
    pub sharpest_frame: usize,
    pub members: Vec<Member>,
    /// Other classes the detector gave the same object, weaker than `class_id`.
    pub alternatives: Vec<Alternative>,
}

/// Map a box from a frame with magnification `scale` into reference-frame pixels.
pub fn to_reference(b: BoxXyxy, scale: f64, pp: [f64; 2]) -> BoxXyxy {
    let x = |q: f32| (pp[0] + (q as f64 - pp[0]) / scale) as f32;
    let y = |q: f32| (pp[1] + (q as f64 - pp[1]) / scale) as f32;
    [x(b[0]), y(b[1]), x(b[2]), y(b[3])]
}

fn centre(b: &BoxXyxy) -> (f32, f32) {
    (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]))
}

fn diagonal(b: &BoxXyxy) -> f32 {
    (b[2] - b[0]).hypot(b[3] - b[1])
}

/// Target under construction: members and their score-weighted mean box.
struct Building {
    class_id: usize,
    members: Vec<Member>,
    mean: [f64; 4],
    weight: f64,
}

impl Building {
    fn mean_box(&self) -> BoxXyxy {
        self.mean.map(|v| (v / self.weight) as f32)
    }

    fn add(&mut self, m: Member) {
        let w = f64::from(m.score.max(1e-6));
        for (acc, v) in self.mean.iter_mut().zip(m.bbox) {
            *acc += w * f64::from(v);
        }
        self.weight += w;
        self.members.push(m);
    }
}

/// Merge per-frame detections into targets (sorted by best score, descending).
pub fn merge(frames: &[FrameDetections], p: &MergeParams) -> Vec<Target> {
    // All detections in reference pixels, best first.
    let mut all: Vec<(usize, Member)> = Vec::new();
    for f in frames {
        if !(f.scale > 0.0 && f.scale.is_finite()) {
            continue;
        }
        for (i, d) in f.detections.iter().enumerate() {
            let sharpness = f
                .sharpness
                .get(i)
                .copied()
                .filter(|s| s.is_finite())
                .unwrap_or(d.score);
            all.push((
                d.class_id,
                Member {
                    frame: f.frame,
                    score: d.score,
                    bbox: to_reference(d.bbox, f.scale, p.principal_point_px),
                    sharpness,
                },
            ));
        }
    }
    all.sort_by(|a, b| b.1.score.total_cmp(&a.1.score));

    let mut building: Vec<Building> = Vec::new();
    for (class_id, m) in all {
        // Best compatible target: highest IoU, then nearest centre.
        let mut best: Option<(usize, f32, f32)> = None;
        for (t, b) in building.iter().enumerate() {
            if b.class_id != class_id {
                continue;
            }
            let mb = b.mean_box();
            let o = iou(&mb, &m.bbox);
            let (cx, cy) = centre(&mb);
            let (dx, dy) = centre(&m.bbox);
            let dist =
                (cx - dx).hypot(cy - dy) / (0.5 * (diagonal(&mb) + diagonal(&m.bbox))).max(1e-6);
            if o < p.min_iou && dist > p.max_centre_distance {
                continue;
            }
            let better = match best {
                None => true,
                Some((_, bo, bd)) => o > bo || (o == bo && dist < bd),
            };
            if better {
                best = Some((t, o, dist));
            }
        }
        match best {
            Some((t, _, _)) if !building[t].members.iter().any(|x| x.frame == m.frame) => {
                building[t].add(m)
            }
            Some((t, _, _)) => {
                // Second box of this frame on the same object: a duplicate when it lies mostly
                // inside the target, else (an adjacent object of the same class) a new target.
                let mb = building[t].mean_box();
                let inter = {
                    let iw = (mb[2].min(m.bbox[2]) - mb[0].max(m.bbox[0])).max(0.0);
                    let ih = (mb[3].min(m.bbox[3]) - mb[1].max(m.bbox[1])).max(0.0);
                    iw * ih
                };
                if inter < 0.7 * area(&m.bbox) {
                    building.push(new_building(class_id, m));
                }
            }
            None => building.push(new_building(class_id, m)),
        }
    }

    let n_frames = frames.len().max(1);
    let min_frames = p.min_frames.clamp(1, n_frames);
    let mut targets: Vec<Target> = building
        .into_iter()
        .filter_map(|b| {
            let mut frames_seen: Vec<usize> = b.members.iter().map(|m| m.frame).collect();
            frames_seen.sort_unstable();
            frames_seen.dedup();
            let best_score = b.members.iter().map(|m| m.score).fold(f32::MIN, f32::max);
            if frames_seen.len() < min_frames || best_score.is_nan() || best_score < p.min_score {
                return None;
            }
            let bbox = b
                .members
                .iter()
                .map(|m| m.bbox)
                .reduce(|a, c| union_box(&a, &c))?;
            let sharpest_frame = b
                .members
                .iter()
                .max_by(|a, c| a.sharpness.total_cmp(&c.sharpness))
                .map(|m| m.frame)?;
            let mut members = b.members;
            members.sort_by_key(|m| m.frame);
            Some(Target {
                class_id: b.class_id,
                best_score,
                bbox,
                frames: frames_seen,
                sharpest_frame,
                members,
                alternatives: Vec::new(),
            })
        })
        .collect();
    targets.sort_by(|a, b| b.best_score.total_cmp(&a.best_score));

    // One target per object: fold competing labels into the best-scoring one.
    let mut kept: Vec<Target> = Vec::with_capacity(targets.len());
    for t in targets {
        let same_object = kept
            .iter_mut()
            .find(|k| k.class_id != t.class_id && iou(&k.bbox, &t.bbox) >= p.cross_class_iou);
        match same_object {
            Some(k) => k.alternatives.push(Alternative {
                class_id: t.class_id,
                best_score: t.best_score,
                frames: t.frames,
            }),
            None => kept.push(t),
        }
    }
    kept
}

fn new_building(class_id: usize, m: Member) -> Building {
    let mut b = Building {
        class_id,
        members: Vec::new(),
        mean: [0.0; 4],
        weight: 0.0,
    };
    b.add(m);
    b
}

/// Focus measure of a box in a luma image: mean squared 4-neighbour Laplacian over the box's
/// interior pixels (larger = sharper). 0 for boxes too small to measure.
pub fn box_sharpness(luma: &[f32], width: usize, height: usize, bbox: BoxXyxy) -> f32 {
    if luma.len() != width * height || width < 3 || height < 3 {
        return 0.0;
    }
    let clampi = |v: f32, hi: usize| (v.max(0.0) as usize).clamp(1, hi - 2);
    let (x0, x1) = (
        clampi(bbox[0].floor(), width),
        clampi(bbox[2].ceil(), width),
    );
    let (y0, y1) = (
        clampi(bbox[1].floor(), height),
        clampi(bbox[3].ceil(), height),
    );
    if x1 <= x0 || y1 <= y0 {
        return 0.0;
    }
    let mut sum = 0f64;
    for y in y0..=y1 {
        for x in x0..=x1 {
            let i = y * width + x;
            let lap = luma[i - 1] + luma[i + 1] + luma[i - width] + luma[i + width] - 4.0 * luma[i];
            sum += f64::from(lap * lap);
        }
    }
    (sum / ((x1 - x0 + 1) * (y1 - y0 + 1)) as f64) as f32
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

    /// Where a reference-frame box appears in a frame of magnification `s`.
    fn in_frame(b: BoxXyxy, s: f64, pp: [f64; 2]) -> BoxXyxy {
        let x = |v: f32| (pp[0] + (v as f64 - pp[0]) * s) as f32;
        let y = |v: f32| (pp[1] + (v as f64 - pp[1]) * s) as f32;
        [x(b[0]), y(b[1]), x(b[2]), y(b[3])]
    }

    #[test]
    fn reference_mapping_inverts_magnification() {
        let pp = [100.0, 50.0];
        let b = [10.0, 20.0, 180.0, 90.0];
        for s in [1.0, 1.05, 1.3] {
            let back = to_reference(in_frame(b, s, pp), s, pp);
            for k in 0..4 {
                assert!((back[k] - b[k]).abs() < 1e-3);
            }
        }
    }

    /// Two objects seen in 5 frames with a strong (up to 30 %) magnification change: without the
    /// mapping the far-off-centre object's boxes would not overlap across frames.
    #[test]
    fn merges_across_magnification_into_one_target_per_object() {
        let pp = [320.0, 240.0];
        let dog = [20.0, 20.0, 80.0, 70.0]; // far from the principal point
        let cup = [300.0, 220.0, 340.0, 270.0];
        let scales = [1.3, 1.2, 1.1, 1.05, 1.0];
        let frames: Vec<FrameDetections> = scales
            .iter()
            .enumerate()
            .map(|(i, &s)| {
                let jitter = i as f32 * 0.7;
                let d = dog.map(|v| v + jitter);
                FrameDetections {
                    frame: i,
                    scale: s,
                    detections: vec![
                        det(16, 0.5 + 0.1 * i as f32, in_frame(d, s, pp)),
                        det(41, 0.8, in_frame(cup, s, pp)),
                    ],
                    sharpness: vec![if i == 1 { 9.0 } else { 1.0 }, 1.0],
                }
            })
            .collect();
        // Sanity: in raw frame pixels the far dog boxes of frames 0 and 4 do not overlap.
        assert_eq!(
            iou(&frames[0].detections[0].bbox, &frames[4].detections[0].bbox),
            0.0
        );

        let p = MergeParams {
            principal_point_px: pp,
            ..MergeParams::default()
        };
        let targets = merge(&frames, &p);
        assert_eq!(targets.len(), 2, "{targets:#?}");
        let dog_t = targets.iter().find(|t| t.class_id == 16).unwrap();
        assert_eq!(dog_t.frames, vec![0, 1, 2, 3, 4]);
        assert_eq!(dog_t.sharpest_frame, 1);
        assert!((dog_t.best_score - 0.9).abs() < 1e-6);
        // The union covers every frame's (reference-mapped) box and no more.
        let expect = [dog[0], dog[1], dog[2] + 2.8, dog[3] + 2.8];
        for (got, want) in dog_t.bbox.iter().zip(expect) {
            assert!((got - want).abs() < 1e-3, "{:?}", dog_t.bbox);
        }
        for m in &dog_t.members {
            let u = union_box(&dog_t.bbox, &m.bbox);
            assert_eq!(u, dog_t.bbox);
        }
    }

    #[test]
    fn drops_rare_and_weak_targets_and_keeps_classes_apart() {
        let b = [0.0, 0.0, 10.0, 10.0];
        let frames: Vec<FrameDetections> = (0..4)
            .map(|i| FrameDetections {
                frame: i,
                scale: 1.0,
                detections: if i == 0 {
                    vec![
                        det(1, 0.9, b),
                        det(2, 0.9, b),
                        det(3, 0.2, [50.0, 50.0, 60.0, 60.0]),
                    ]
                } else {
                    vec![det(1, 0.6, b), det(3, 0.2, [50.0, 50.0, 60.0, 60.0])]
                },
                sharpness: Vec::new(),
            })
            .collect();
        let p = MergeParams {
            min_frames: 2,
            min_score: 0.3,
            ..MergeParams::default()
        };
        let t = merge(&frames, &p);
        // Class 2 seen once (dropped), class 3 too weak (dropped), class 1 kept; the sharpest
        // frame falls back to the best score.
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].class_id, 1);
        assert_eq!(t[0].frames.len(), 4);
        assert_eq!(t[0].sharpest_frame, 0);
        // With a single frame, min_frames is capped: class 2 survives, as a competing label of
        // the same box.
        let t = merge(&frames[..1], &p);
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].alternatives.len(), 1);
        assert_eq!(t[0].alternatives[0].class_id, 2);
    }

    #[test]
    fn competing_labels_of_one_object_fold_into_one_target() {
        let car = [100.0, 50.0, 300.0, 150.0];
        let truck = [104.0, 48.0, 296.0, 152.0];
        let rider = [150.0, 0.0, 250.0, 120.0];
        let frames: Vec<FrameDetections> = (0..3)
            .map(|i| FrameDetections {
                frame: i,
                scale: 1.0,
                detections: vec![det(2, 0.8, car), det(7, 0.5, truck), det(0, 0.9, rider)],
                sharpness: Vec::new(),
            })
            .collect();
        let t = merge(&frames, &MergeParams::default());
        assert_eq!(t.len(), 2, "{t:#?}");
        assert_eq!(t[0].class_id, 0);
        assert!(t[0].alternatives.is_empty());
        assert_eq!(t[1].class_id, 2);
        assert_eq!(t[1].alternatives.len(), 1);
        assert_eq!(t[1].alternatives[0].class_id, 7);
        assert_eq!(t[1].alternatives[0].frames, vec![0, 1, 2]);
        // Disabled: three targets.
        let p = MergeParams {
            cross_class_iou: 1.1,
            ..MergeParams::default()
        };
        assert_eq!(merge(&frames, &p).len(), 3);
    }

    #[test]
    fn two_same_class_objects_side_by_side_stay_apart() {
        let left = [0.0, 0.0, 10.0, 10.0];
        let right = [12.0, 0.0, 22.0, 10.0];
        let frames: Vec<FrameDetections> = (0..3)
            .map(|i| FrameDetections {
                frame: i,
                scale: 1.0,
                detections: vec![det(0, 0.9, left), det(0, 0.8, right)],
                sharpness: Vec::new(),
            })
            .collect();
        let t = merge(&frames, &MergeParams::default());
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].bbox, left);
        assert_eq!(t[1].bbox, right);
        // A duplicate box inside an object in one frame does not make a new target.
        let mut dup = frames.clone();
        dup[1].detections.push(det(0, 0.5, [1.0, 1.0, 8.0, 8.0]));
        let t = merge(&dup, &MergeParams::default());
        assert_eq!(t.len(), 2);
    }

    #[test]
    fn sharpness_prefers_the_focused_frame() {
        let (w, h) = (16, 16);
        let sharp: Vec<f32> = (0..w * h).map(|i| ((i % w + i / w) % 2) as f32).collect();
        let blurred: Vec<f32> = vec![0.5; w * h];
        let b = [2.0, 2.0, 12.0, 12.0];
        assert!(box_sharpness(&sharp, w, h, b) > 1.0);
        assert_eq!(box_sharpness(&blurred, w, h, b), 0.0);
        // Degenerate inputs give 0, never a panic.
        assert_eq!(box_sharpness(&sharp, w, h, [20.0, 20.0, 30.0, 30.0]), 0.0);
        assert_eq!(box_sharpness(&sharp[..10], w, h, b), 0.0);
        assert!(box_sharpness(&sharp, w, h, [f32::NAN, 0.0, 5.0, 5.0]) >= 0.0);
    }
}
