//! `focusd detect`: run the object detector on one image (`--image`) or on every frame of a
//! stack and merge the frames' detections into targets (`--stack`). Without a model, a stack's
//! class-agnostic targets come from a depth map (`--depth`).
//!
//! Exit status: 0 ok, 2 bad input (arguments, config, model, image, stack), 1 anything else
//! (e.g. the ONNX Runtime library is missing).

use std::fmt;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use serde::Serialize;

use focusd::detect::config::{InputSize, ModelConfig};
use focusd::detect::depth_targets::{depth_targets, DepthTargetParams};
use focusd::detect::merge::MergeParams;
use focusd::detect::{BoxXyxy, DetectError, Detector, Family};
use focusd::imageio::{self, read_image};
use focusd::products::{AlternativeRecord, TargetOrigin, TargetRecord, TargetsDoc};
use focusd::stack::Stack;

use super::EXIT_INVALID_INPUT;

/// Arguments of `focusd detect` (boxed: they are many, the other subcommands' are few).
#[derive(Debug, clap::Args)]
pub struct DetectArgs {
    #[command(flatten)]
    options: Box<DetectOptions>,
}

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["image", "stack"])))]
struct DetectOptions {
    /// Model description (TOML: path, family, input size, classes, thresholds, runtime).
    #[arg(long, env = "FOCUSD_MODEL_CONFIG", conflicts_with = "model")]
    model_config: Option<PathBuf>,
    /// ONNX model file (instead of --model-config); needs --family.
    #[arg(long, requires = "family")]
    model: Option<PathBuf>,
    /// Decoder family of the model (never guessed from the output shape).
    #[arg(long, value_enum)]
    family: Option<super::choice::Family>,
    /// Model input size: N (square) or WxH; default from the model's fixed input shape.
    #[arg(long, value_parser = parse_input_size)]
    input_size: Option<InputSize>,
    /// Class-names file, one per line in class-id order.
    #[arg(long)]
    classes: Option<PathBuf>,
    /// Per-frame confidence threshold (default: config, else the family's default).
    #[arg(long)]
    threshold: Option<f32>,
    /// NMS IoU threshold.
    #[arg(long)]
    nms_iou: Option<f32>,
    /// Intra-op threads of ONNX Runtime (default: config, else 2).
    #[arg(long)]
    threads: Option<usize>,
    /// The ONNX Runtime shared library (default: config, ORT_DYLIB_PATH, Python onnxruntime).
    #[arg(long)]
    ort_library: Option<PathBuf>,
    /// Image to run the detector on.
    #[arg(long, conflicts_with = "stack")]
    image: Option<PathBuf>,
    /// Stack directory: detect on every frame and merge into targets.
    #[arg(long)]
    stack: Option<PathBuf>,
    /// Depth map of the stack's reference frame (PFM in metres or 16-bit PNG in mm), for
    /// class-agnostic targets when no model is configured.
    #[arg(long, requires = "stack")]
    depth: Option<PathBuf>,
    /// Stack merge: drop targets seen in fewer frames.
    #[arg(long, default_value_t = 2)]
    min_frames: usize,
    /// Stack merge: drop targets whose best score is below this (default: --threshold).
    #[arg(long)]
    target_threshold: Option<f32>,
    /// Stack merge: boxes overlapping at least this IoU (in reference pixels) are one target.
    #[arg(long, default_value_t = 0.3)]
    merge_iou: f32,
    /// Stack merge: targets of different classes overlapping at least this IoU are one object
    /// (the weaker label is listed under `alternatives`); above 1 disables.
    #[arg(long, default_value_t = 0.7)]
    cross_class_iou: f32,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Run the image N times after a warm-up and print per-frame latency figures (JSON).
    #[arg(long, requires = "image", value_name = "N")]
    bench: Option<usize>,
}

fn parse_input_size(s: &str) -> Result<InputSize, String> {
    let num = |t: &str| {
        t.trim()
            .parse::<u32>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("{t:?} is not a positive integer"))
    };
    match s.split_once(['x', 'X']) {
        Some((w, h)) => Ok(InputSize::WidthHeight([num(w)?, num(h)?])),
        None => Ok(InputSize::Square(num(s)?)),
    }
}

/// An error in what the user gave us (exit status 2).
#[derive(Debug)]
struct BadInput(String);

impl fmt::Display for BadInput {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn bad(e: impl fmt::Display) -> anyhow::Error {
    anyhow::Error::new(BadInput(e.to_string()))
}

fn detect_err(e: DetectError) -> anyhow::Error {
    if e.is_bad_input() {
        bad(e)
    } else {
        anyhow::Error::new(e)
    }
}

pub fn run(args: DetectArgs) -> anyhow::Result<ExitCode> {
    match run_inner(*args.options) {
        Ok(()) => Ok(ExitCode::SUCCESS),
        Err(e) if e.chain().any(|c| c.is::<BadInput>()) => {
            eprintln!("error: {e:#}");
            Ok(ExitCode::from(EXIT_INVALID_INPUT))
        }
        Err(e) => Err(e),
    }
}

fn run_inner(args: DetectOptions) -> anyhow::Result<()> {
    let config = model_config(&args)?;
    if let Some(image) = &args.image {
        let Some(config) = config else {
            return Err(bad(
                "no detector model configured: give --model FILE.onnx --family F, or --model-config FILE.toml",
            ));
        };
        // The cheap check first: an undecodable image fails before the model loads.
        let img = read_image(image).map_err(bad)?;
        let threshold = config.confidence_threshold();
        let mut detector = Detector::new(config).map_err(detect_err)?;
        if let Some(n) = args.bench {
            return bench(&mut detector, &img, image, n);
        }
        let dets = detector.detect(&img).map_err(detect_err)?;
        let out: Vec<DetectionOut> = dets
            .iter()
            .map(|d| DetectionOut {
                class: detector.class_name(d.class_id),
                class_id: d.class_id,
                score: d.score,
                bbox: d.bbox,
            })
            .collect();
        if args.json {
            println!("{}", serde_json::to_string_pretty(&out)?);
        } else {
            println!(
                "{}: {} detection(s) at threshold {threshold} ({}x{} image)",
                image.display(),
                out.len(),
                img.width,
                img.height
            );
            for d in &out {
                println!("{:<16} {:.3}  {}", d.class, d.score, fmt_box(&d.bbox));
            }
        }
        return Ok(());
    }
    let Some(dir) = &args.stack else {
        return Err(bad("give --image FILE or --stack DIR"));
    };
    let stack = Stack::open(dir).map_err(bad)?;
    match config {
        Some(config) => stack_targets(&args, &stack, config),
        None => depth_fallback(&args, &stack),
    }
}

/// The model config from --model-config and/or the flags (flags win); None when neither.
fn model_config(args: &DetectOptions) -> anyhow::Result<Option<ModelConfig>> {
    let mut cfg = match (&args.model_config, &args.model) {
        (Some(path), _) => ModelConfig::load(path).map_err(detect_err)?,
        (None, Some(model)) => {
            let family = args
                .family
                .ok_or_else(|| bad("--model needs --family yolox|yolov5|yolov8|fastestdet"))?;
            ModelConfig::new(model.clone(), family.into())
        }
        (None, None) => return Ok(None),
    };
    if let Some(f) = args.family {
        cfg.family = f.into();
    }
    if let Some(s) = args.input_size {
        cfg.input_size = Some(s);
    }
    if let Some(c) = &args.classes {
        cfg.classes = Some(c.clone());
    }
    if let Some(t) = args.threshold {
        cfg.confidence_threshold = Some(t);
    }
    if let Some(t) = args.nms_iou {
        cfg.nms_iou = t;
    }
    if let Some(n) = args.threads {
        cfg.runtime.intra_op_threads = n;
    }
    if let Some(l) = &args.ort_library {
        cfg.runtime.ort_library = Some(l.clone());
    }
    cfg.validate().map_err(|m| {
        bad(format!(
            "{}: {m}",
            args.model_config
                .as_deref()
                .unwrap_or(cfg.path.as_path())
                .display()
        ))
    })?;
    Ok(Some(cfg))
}

#[derive(Serialize)]
struct DetectionOut {
    class: String,
    class_id: usize,
    score: f32,
    #[serde(rename = "box")]
    bbox: BoxXyxy,
}

fn fmt_box(b: &BoxXyxy) -> String {
    format!("[{:.1}, {:.1}, {:.1}, {:.1}]", b[0], b[1], b[2], b[3])
}

#[derive(Serialize)]
struct BenchOut {
    image: PathBuf,
    model: PathBuf,
    family: Family,
    input_size: [usize; 2],
    intra_op_threads: usize,
    execution_provider: String,
    runs: usize,
    /// Whole per-frame time: preprocess + inference + postprocess.
    median_ms: f64,
    mean_ms: f64,
    min_ms: f64,
    max_ms: f64,
    median_preprocess_ms: f64,
    median_inference_ms: f64,
    median_postprocess_ms: f64,
    /// Step minima: robust to other load on the machine.
    min_preprocess_ms: f64,
    min_inference_ms: f64,
    detections: usize,
}

fn median_ms(mut v: Vec<Duration>) -> f64 {
    v.sort();
    let n = v.len();
    let mid = if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2
    };
    mid.as_secs_f64() * 1e3
}

fn bench(
    detector: &mut Detector,
    img: &imageio::Image,
    image: &Path,
    runs: usize,
) -> anyhow::Result<()> {
    if runs == 0 {
        return Err(bad("--bench needs at least 1 run"));
    }
    // Warm-up: first run allocates ONNX Runtime's buffers.
    let (dets, _) = detector.detect_timed(img).map_err(detect_err)?;
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        times.push(detector.detect_timed(img).map_err(detect_err)?.1);
    }
    let totals: Vec<Duration> = times.iter().map(|t| t.total()).collect();
    let ms = |d: &Duration| d.as_secs_f64() * 1e3;
    let (w, h) = detector.input_size();
    let out = BenchOut {
        image: image.to_path_buf(),
        model: detector.config().path.clone(),
        family: detector.config().family,
        input_size: [w, h],
        intra_op_threads: detector.config().runtime.intra_op_threads,
        execution_provider: format!("{:?}", detector.session().execution_provider),
        runs,
        median_ms: median_ms(totals.clone()),
        mean_ms: totals.iter().map(ms).sum::<f64>() / runs as f64,
        min_ms: totals.iter().map(ms).fold(f64::INFINITY, f64::min),
        max_ms: totals.iter().map(ms).fold(0.0, f64::max),
        median_preprocess_ms: median_ms(times.iter().map(|t| t.preprocess).collect()),
        median_inference_ms: median_ms(times.iter().map(|t| t.inference).collect()),
        median_postprocess_ms: median_ms(times.iter().map(|t| t.postprocess).collect()),
        min_preprocess_ms: times
            .iter()
            .map(|t| ms(&t.preprocess))
            .fold(f64::INFINITY, f64::min),
        min_inference_ms: times
            .iter()
            .map(|t| ms(&t.inference))
            .fold(f64::INFINITY, f64::min),
        detections: dets.len(),
    };
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}

#[derive(Serialize)]
struct StackOut<T> {
    stack: PathBuf,
    /// "detector" or "depth" (class-agnostic).
    source: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    note: Option<String>,
    /// Boxes are in this frame's pixels (index into the near → far frames).
    reference_frame: usize,
    frame_count: usize,
    targets: Vec<T>,
}

fn stack_targets(args: &DetectOptions, stack: &Stack, config: ModelConfig) -> anyhow::Result<()> {
    let threshold = config.confidence_threshold();
    let mut detector = Detector::new(config).map_err(detect_err)?;
    let params = MergeParams {
        principal_point_px: stack.camera.principal_point_px,
        min_iou: args.merge_iou,
        min_frames: args.min_frames,
        min_score: args.target_threshold.unwrap_or(threshold),
        cross_class_iou: args.cross_class_iou,
        ..MergeParams::default()
    };
    let targets: Vec<TargetRecord> = detector
        .detect_stack(stack, &params)
        .map_err(detect_err)?
        .into_iter()
        .map(|t| TargetRecord {
            best_score: Some(t.best_score),
            sharpest_file: stack.frames.get(t.sharpest_frame).map(|f| f.path.clone()),
            sharpest_frame: Some(t.sharpest_frame),
            alternatives: t
                .alternatives
                .into_iter()
                .map(|a| AlternativeRecord {
                    class: detector.class_name(a.class_id),
                    class_id: a.class_id,
                    best_score: a.best_score,
                    frames: a.frames,
                })
                .collect(),
            frames: t.frames,
            members: t.members,
            ..TargetRecord::new(detector.class_name(t.class_id), Some(t.class_id), t.bbox)
        })
        .collect();
    if args.json {
        let out = TargetsDoc {
            source: TargetOrigin::Detector,
            note: None,
            stack: Some(stack.dir.clone()),
            reference_frame: Some(stack.reference),
            frame_count: Some(stack.frames.len()),
            class_filter: Vec::new(),
            targets,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{}: {} target(s) over {} frames (boxes in reference-frame pixels)",
            stack.dir.display(),
            targets.len(),
            stack.frames.len()
        );
        for t in &targets {
            println!(
                "{:<16} {:.3}  {}  frames {:?}, sharpest {}",
                t.class,
                t.best_score.unwrap_or(f32::NAN),
                fmt_box(&t.bbox),
                t.frames,
                t.sharpest_frame.unwrap_or_default()
            );
        }
    }
    Ok(())
}

#[derive(Serialize)]
struct DepthTargetOut {
    class: &'static str,
    class_id: Option<usize>,
    class_agnostic: bool,
    #[serde(rename = "box")]
    bbox: BoxXyxy,
    area_px: usize,
    depth_m: f32,
    background_depth_m: f32,
}

fn depth_fallback(args: &DetectOptions, stack: &Stack) -> anyhow::Result<()> {
    const NOTE: &str = "no detector model configured: class-agnostic targets from the depth map";
    let Some(depth_path) = &args.depth else {
        return Err(bad(format!(
            "{NOTE} need a depth map (--depth FILE); or configure a model with --model/--model-config"
        )));
    };
    eprintln!("note: {NOTE}");
    let depth = imageio::read_depth_m(depth_path).map_err(bad)?;
    if (depth.width, depth.height) != (stack.camera.width_px, stack.camera.height_px) {
        return Err(bad(format!(
            "{}: depth map is {}x{}, the stack's frames are {}x{}",
            depth_path.display(),
            depth.width,
            depth.height,
            stack.camera.width_px,
            stack.camera.height_px
        )));
    }
    let found = depth_targets(
        &depth.data,
        depth.width,
        depth.height,
        &DepthTargetParams::default(),
    )
    .map_err(detect_err)?;
    let targets: Vec<DepthTargetOut> = found
        .into_iter()
        .map(|t| DepthTargetOut {
            class: "object",
            class_id: None,
            class_agnostic: true,
            bbox: t.bbox,
            area_px: t.area_px,
            depth_m: t.depth_m,
            background_depth_m: t.background_depth_m,
        })
        .collect();
    if args.json {
        let out = StackOut {
            stack: stack.dir.clone(),
            source: "depth",
            note: Some(NOTE.to_string()),
            reference_frame: stack.reference,
            frame_count: stack.frames.len(),
            targets,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{}: {} class-agnostic target(s) from {}",
            stack.dir.display(),
            targets.len(),
            depth_path.display()
        );
        for t in &targets {
            println!(
                "object (depth)   {}  {} px, {:.3} m in front of {:.3} m",
                fmt_box(&t.bbox),
                t.area_px,
                t.depth_m,
                t.background_depth_m
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_size_parses_square_and_pair() {
        assert_eq!(parse_input_size("416").unwrap(), InputSize::Square(416));
        assert_eq!(
            parse_input_size("640x480").unwrap(),
            InputSize::WidthHeight([640, 480])
        );
        assert!(parse_input_size("0").is_err());
        assert!(parse_input_size("ax3").is_err());
    }

    #[test]
    fn median_of_odd_and_even() {
        let ms = |v: &[u64]| median_ms(v.iter().map(|&m| Duration::from_millis(m)).collect());
        assert_eq!(ms(&[5, 1, 3]), 3.0);
        assert_eq!(ms(&[4, 1, 3, 2]), 2.5);
    }
}
