//! Uplink: object detection on every frame (ONNX Runtime) and the merge across the stack
//! (Sec. III-A of the paper).
//!
//! The algorithmic parts are pure functions on plain buffers, testable without ONNX Runtime:
//! [`preprocess`] (frame → model input), [`decode`] (raw output → candidate boxes, one exact
//! decoder per family), [`nms`], [`merge`] (detections of all frames → targets) and
//! [`depth_targets`] (class-agnostic targets from a depth map). [`session`] and [`detector`] wrap
//! ONNX Runtime around them.

use std::path::PathBuf;

use serde::Serialize;
use thiserror::Error;

pub mod config;
pub mod decode;
pub mod depth_targets;
pub mod detector;
pub mod merge;
pub mod nms;
pub mod preprocess;
pub mod session;

pub use config::{Family, ModelConfig, RuntimeConfig};
pub use detector::Detector;

/// An axis-aligned box `[x0, y0, x1, y1]` in pixels.
pub type BoxXyxy = [f32; 4];

/// One detected object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Detection {
    pub class_id: usize,
    pub score: f32,
    #[serde(rename = "box")]
    pub bbox: BoxXyxy,
}

/// Errors of the detection module.
#[derive(Debug, Error)]
pub enum DetectError {
    #[error("{path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error("ONNX Runtime library not found; tried:\n{}\nInstall it with `pip install onnxruntime` or set ORT_DYLIB_PATH to libonnxruntime.so (>= 1.{})", .tried.iter().map(|t| format!("  - {t}")).collect::<Vec<_>>().join("\n"), ort::MINOR_VERSION)]
    OrtLibraryNotFound { tried: Vec<String> },
    #[error("ONNX Runtime library {path}: {message}")]
    OrtLibrary { path: PathBuf, message: String },
    #[error("ONNX Runtime ({context}): {message}")]
    Ort { context: String, message: String },
    #[error("model {path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("model output shape {shape:?} fits no {family} decoder: expected {expected}")]
    OutputShape {
        family: Family,
        shape: Vec<i64>,
        expected: String,
    },
    #[error("cannot prepare the model input: {0}")]
    Preprocess(String),
    #[error(transparent)]
    Stack(#[from] crate::stack::StackError),
}

impl DetectError {
    /// True for errors the user fixes in their input (model, config, image), as opposed to the
    /// installation (ONNX Runtime library) or the runtime itself.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            DetectError::Config { .. }
                | DetectError::Model { .. }
                | DetectError::OutputShape { .. }
                | DetectError::Preprocess(_)
                | DetectError::Stack(_)
        )
    }
}

/// Everything [`postprocess`] needs besides the raw output.
#[derive(Debug, Clone, PartialEq)]
pub struct PostprocessParams {
    pub decode: decode::DecodeParams,
    pub transform: preprocess::InputTransform,
    pub image_width: usize,
    pub image_height: usize,
    pub nms_iou: f32,
    pub class_agnostic_nms: bool,
    pub max_detections: usize,
    /// `allowed[class_id]`; None: every class.
    pub allowed_classes: Option<Vec<bool>>,
}

/// Raw model output → final detections in image pixels: decode, class filter, map back from the
/// model input (clipped to the image), drop empty boxes, NMS.
pub fn postprocess(
    output: &[f32],
    shape: &[usize],
    p: &PostprocessParams,
) -> Result<Vec<Detection>, DetectError> {
    let candidates = decode::decode(output, shape, &p.decode)?;
    let mapped: Vec<Detection> = candidates
        .into_iter()
        .filter(|d| {
            p.allowed_classes
                .as_ref()
                .is_none_or(|a| a.get(d.class_id).copied().unwrap_or(false))
        })
        .map(|d| Detection {
            bbox: p
                .transform
                .box_to_image(d.bbox, p.image_width, p.image_height),
            ..d
        })
        .filter(|d| nms::area(&d.bbox) > 0.0)
        .collect();
    Ok(nms::nms(
        mapped,
        p.nms_iou,
        p.class_agnostic_nms,
        p.max_detections,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::preprocess::InputTransform;

    #[test]
    fn postprocess_maps_filters_and_suppresses() {
        // YOLOv5 layout, 3 classes: two overlapping class-0 boxes, one class-2 box.
        let rows = [
            [20.0, 20.0, 10.0, 10.0, 0.9, 0.9, 0.0, 0.0],
            [21.0, 20.0, 10.0, 10.0, 0.8, 0.9, 0.0, 0.0],
            [50.0, 10.0, 8.0, 8.0, 0.9, 0.0, 0.0, 0.9],
        ];
        let out: Vec<f32> = rows.iter().flatten().copied().collect();
        let mut p = PostprocessParams {
            decode: decode::DecodeParams {
                family: Family::Yolov5,
                input_width: 64,
                input_height: 64,
                confidence_threshold: 0.3,
                num_classes: Some(3),
            },
            // Image 128x64 letterboxed at r = 0.5.
            transform: InputTransform {
                scale_x: 0.5,
                scale_y: 0.5,
                offset_x: 0.0,
                offset_y: 0.0,
            },
            image_width: 128,
            image_height: 64,
            nms_iou: 0.45,
            class_agnostic_nms: false,
            max_detections: 10,
            allowed_classes: None,
        };
        let d = postprocess(&out, &[1, 3, 8], &p).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!(d[0].class_id, 0);
        assert_eq!(d[0].bbox, [30.0, 30.0, 50.0, 50.0]);
        // The class-2 box [46, 6, 54, 14] maps to [92, 12, 108, 28].
        assert_eq!(d[1].bbox, [92.0, 12.0, 108.0, 28.0]);
        p.allowed_classes = Some(vec![false, false, true]);
        let d = postprocess(&out, &[1, 3, 8], &p).unwrap();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class_id, 2);
    }
}
