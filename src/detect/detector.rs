//! A configured detector: model config + ONNX Runtime session + class names, run frame by frame.

use std::time::{Duration, Instant};

use crate::imageio::Image;
use crate::stack::Stack;

use super::config::{read_class_names, ModelConfig};
use super::decode::{check_shape, DecodeParams};
use super::merge::{box_sharpness, merge, FrameDetections, MergeParams, Target};
use super::preprocess::{preprocess, PreprocessSpec};
use super::session::InferenceSession;
use super::{postprocess, DetectError, Detection, PostprocessParams};

/// Time spent in each step of one [`Detector::detect_timed`] call.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepTimes {
    pub preprocess: Duration,
    pub inference: Duration,
    pub postprocess: Duration,
}

impl StepTimes {
    pub fn total(&self) -> Duration {
        self.preprocess + self.inference + self.postprocess
    }
}

/// A loaded model, ready to run on frames; the session is created once here.
pub struct Detector {
    config: ModelConfig,
    session: InferenceSession,
    class_names: Vec<String>,
    spec: PreprocessSpec,
    decode: DecodeParams,
    allowed_classes: Option<Vec<bool>>,
}

impl std::fmt::Debug for Detector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Detector")
            .field("config", &self.config)
            .field("session", &self.session)
            .finish()
    }
}

impl Detector {
    /// Load the model and check its input and output against the config.
    pub fn new(config: ModelConfig) -> Result<Self, DetectError> {
        config.validate().map_err(|message| DetectError::Config {
            path: config.path.clone(),
            message,
        })?;
        let class_names = match &config.classes {
            Some(path) => read_class_names(path)?,
            None => Vec::new(),
        };
        let allowed_classes = if config.class_filter.is_empty() {
            None
        } else {
            if class_names.is_empty() {
                return Err(DetectError::Config {
                    path: config.path.clone(),
                    message: "class_filter needs a class-names file (classes = ...)".into(),
                });
            }
            let mut allowed = vec![false; class_names.len()];
            for name in &config.class_filter {
                match class_names.iter().position(|n| n == name) {
                    Some(i) => allowed[i] = true,
                    None => {
                        return Err(DetectError::Config {
                            path: config.path.clone(),
                            message: format!("class_filter: no class named {name:?}"),
                        })
                    }
                }
            }
            Some(allowed)
        };

        let session = InferenceSession::new(&config.path, &config.runtime)?;
        let model_err = |message: String| DetectError::Model {
            path: config.path.clone(),
            message,
        };
        let in_shape = &session.input.shape;
        if in_shape.len() != 4
            || in_shape[0].is_some_and(|b| b != 1)
            || in_shape[1].is_some_and(|c| c != 3)
        {
            return Err(model_err(format!(
                "input {:?} has shape {}, expected [1, 3, H, W]",
                session.input.name,
                fmt_shape(in_shape)
            )));
        }
        let model_size = match (in_shape[3], in_shape[2]) {
            (Some(w), Some(h)) => Some((w, h)),
            _ => None,
        };
        let (width, height) = match (config.input_size.map(|s| s.width_height()), model_size) {
            (Some(c), Some(m)) if c != m => {
                return Err(model_err(format!(
                    "input_size {}x{} disagrees with the model's fixed input {}x{}",
                    c.0, c.1, m.0, m.1
                )))
            }
            (Some(c), _) => c,
            (None, Some(m)) => m,
            (None, None) => {
                return Err(model_err(format!(
                    "the model's input size is not fixed ({}): give input_size",
                    fmt_shape(in_shape)
                )))
            }
        };
        let decode = DecodeParams {
            family: config.family,
            input_width: width,
            input_height: height,
            confidence_threshold: config.confidence_threshold(),
            num_classes: (!class_names.is_empty()).then_some(class_names.len()),
        };
        // Catch a wrong family or class list before the first frame when the shape is static.
        check_shape(&session.output.shape, &decode)?;
        let spec = PreprocessSpec::from_config(&config, width, height);
        tracing::debug!(
            model = %config.path.display(),
            family = %config.family,
            width,
            height,
            provider = ?session.execution_provider,
            "detector ready"
        );
        Ok(Self {
            config,
            session,
            class_names,
            spec,
            decode,
            allowed_classes,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Model input size (width, height).
    pub fn input_size(&self) -> (usize, usize) {
        (self.spec.width, self.spec.height)
    }

    pub fn session(&self) -> &InferenceSession {
        &self.session
    }

    /// Name of a class (`class_<id>` without a class-names file).
    pub fn class_name(&self, class_id: usize) -> String {
        self.class_names
            .get(class_id)
            .cloned()
            .unwrap_or_else(|| format!("class_{class_id}"))
    }

    /// Detect objects in a frame; boxes in the frame's pixels, best first.
    pub fn detect(&mut self, img: &Image) -> Result<Vec<Detection>, DetectError> {
        self.detect_timed(img).map(|(d, _)| d)
    }

    /// Detect on every frame of a stack and merge into targets (reference-frame pixels); the
    /// sharpest frame of a target is the one with the largest focus measure in its box.
    pub fn detect_stack(
        &mut self,
        stack: &Stack,
        params: &MergeParams,
    ) -> Result<Vec<Target>, DetectError> {
        let mut per_frame = Vec::with_capacity(stack.frames.len());
        for (i, frame) in stack.frames.iter().enumerate() {
            let img = stack.load_frame(i)?;
            let fd = self
                .frame_detections(i, frame.scale, &img)
                .map_err(|e| match e {
                    DetectError::Preprocess(m) => {
                        DetectError::Preprocess(format!("{}: {m}", frame.path.display()))
                    }
                    other => other,
                })?;
            tracing::debug!(frame = %frame.path.display(), detections = fd.detections.len(), "frame done");
            per_frame.push(fd);
        }
        Ok(merge(&per_frame, params))
    }

    /// Detections of frame `frame` (magnification `scale`) with the focus measure of each box,
    /// as [`merge`] takes them; a stream of frames can be detected one by one as they arrive.
    pub fn frame_detections(
        &mut self,
        frame: usize,
        scale: f64,
        img: &Image,
    ) -> Result<FrameDetections, DetectError> {
        let detections = self.detect(img)?;
        let luma = img.to_luma_f32();
        let sharpness = detections
            .iter()
            .map(|d| box_sharpness(&luma, img.width, img.height, d.bbox))
            .collect();
        Ok(FrameDetections {
            frame,
            scale,
            detections,
            sharpness,
        })
    }

    /// [`Detector::detect`] with the time of each step.
    pub fn detect_timed(
        &mut self,
        img: &Image,
    ) -> Result<(Vec<Detection>, StepTimes), DetectError> {
        let t0 = Instant::now();
        let (input, transform) = preprocess(img, &self.spec)?;
        let t1 = Instant::now();
        let (shape, output) = self
            .session
            .run(&input, [1, 3, self.spec.height, self.spec.width])?;
        let t2 = Instant::now();
        let params = PostprocessParams {
            decode: self.decode,
            transform,
            image_width: img.width,
            image_height: img.height,
            nms_iou: self.config.nms_iou,
            class_agnostic_nms: self.config.class_agnostic_nms,
            max_detections: self.config.max_detections,
            allowed_classes: self.allowed_classes.clone(),
        };
        let dets = postprocess(&output, &shape, &params)?;
        let t3 = Instant::now();
        Ok((
            dets,
            StepTimes {
                preprocess: t1 - t0,
                inference: t2 - t1,
                postprocess: t3 - t2,
            },
        ))
    }
}

fn fmt_shape(shape: &[Option<usize>]) -> String {
    let dims: Vec<String> = shape
        .iter()
        .map(|d| d.map_or_else(|| "?".to_string(), |v| v.to_string()))
        .collect();
    format!("[{}]", dims.join(", "))
}

#[cfg(test)]
mod tests {
    #[test]
    fn detector_can_move_to_a_worker_thread() {
        fn send<T: Send>() {}
        send::<super::Detector>();
    }
}
