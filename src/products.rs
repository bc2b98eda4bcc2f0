//! Stack → products: one reconstruction job, typed from the trigger to the files.
//!
//! A [`ReconstructJob`] holds everything a reconstruction is asked to do (the method and all
//! its parameters, the registration, where targets come from, the class filter, the cloud's
//! confidence threshold, which outputs to keep). [`run`] turns a stored stack into
//! [`Products`] in memory (depth, confidence, all-in-focus, the scene cloud, each target's
//! cloud, the report), and [`Products::write`] puts them in a directory. `focusd reconstruct`
//! and the daemon are both thin callers: the CLI builds the job from its flags (or reads
//! `--job job.json`), the daemon from the capture request, and both get the same files.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::detect::depth_targets::{depth_targets, DepthTargetParams};
use crate::detect::merge::Member;
use crate::imageio::{self, FloatMap, Image, ImageIoError};
use crate::reconstruct::{self, Params, Progress, ReconstructError, StackSource};
use crate::stack::Stack;
use crate::{fuse, ply};

/// Products a job can keep (absent from [`ReconstructJob::outputs`]: not written).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Product {
    /// depth_m.pfm (depth_index.pfm for order-only stacks), depth_mm.png, depth_preview.png
    /// (confidence.png and report.json are always written).
    Depth,
    /// allfocus.png.
    Allfocus,
    /// cloud.ply.
    Cloud,
    /// targets.json and targets/N/cloud.ply (needs [`ReconstructJob::targets`]).
    Targets,
}

impl Product {
    pub const ALL: [Product; 4] = [
        Product::Depth,
        Product::Allfocus,
        Product::Cloud,
        Product::Targets,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Product::Depth => "depth",
            Product::Allfocus => "allfocus",
            Product::Cloud => "cloud",
            Product::Targets => "targets",
        }
    }
}

/// Where a job's targets come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum TargetsSource {
    /// Class-agnostic targets found in this reconstruction's depth map (no detector).
    Depth,
    /// A targets document ([`TargetsDoc`], e.g. `focusd detect --stack DIR --json` or the
    /// daemon's merged uplink `detections.json`).
    File(PathBuf),
}

/// Everything one reconstruction is asked to do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReconstructJob {
    /// Method, registration and every stage's parameters.
    pub params: Params,
    /// Points below this confidence are left out of the clouds (the report says how many).
    /// 0.3 by measurement: of the pixels kept, those off by more than 25 % drop from 3.2 % to
    /// 0.9 % (outdoor, 75 % kept), 0.6 % to 0 (slanted plane, 67 % kept), 15.1 % to 5.5 %
    /// (tabletop, 52 % kept); 0.2 keeps 86 %, 77 %, 60 % with 2.1 %, 0.1 %, 7.3 %.
    pub min_confidence: f32,
    /// Targets to fuse into per-target clouds; None: no targets.
    pub targets: Option<TargetsSource>,
    /// Keep only targets of these classes (empty: all).
    pub target_classes: Vec<String>,
    /// Products to write.
    pub outputs: Vec<Product>,
    /// Order-only stacks: also write cloud.ply in relative units (z = focus index − the
    /// nearest frame's + 1; not metric, hence off unless asked for).
    pub relative_cloud: bool,
    /// Also write the reconstructed light-field views (light-field path) to views/.
    pub write_views: bool,
}

impl Default for ReconstructJob {
    fn default() -> Self {
        ReconstructJob {
            params: Params::default(),
            min_confidence: 0.3,
            targets: None,
            target_classes: Vec::new(),
            outputs: Product::ALL.to_vec(),
            relative_cloud: false,
            write_views: false,
        }
    }
}

/// A job field whose value cannot be used: `field` is its path in the job (`params.direct.
/// coarse_gain`), for the caller to word (a flag, a JSON field).
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {problem}")]
pub struct InvalidField {
    pub field: String,
    pub problem: String,
}

impl InvalidField {
    fn new(field: &str, problem: impl Into<String>) -> Self {
        InvalidField {
            field: field.to_string(),
            problem: problem.into(),
        }
    }
}

impl ReconstructJob {
    pub fn wants(&self, p: Product) -> bool {
        self.outputs.contains(&p)
    }

    /// Every value the reconstruction cannot use, the first one found. Every parameter has a
    /// range: a job is also what a REST client sends, and none may hang a worker (10⁹ TV
    /// iterations) or ask for a window larger than any frame.
    pub fn validate(&self) -> Result<(), InvalidField> {
        let p = &self.params;
        let (d, lf, dp, nl, rg) = (
            &p.direct,
            &p.lightfield,
            &p.disparity,
            &p.nlmeans,
            &p.registration,
        );
        let whole: &[(&str, usize, usize, usize)] = &[
            ("params.lightfield.views_per_side", lf.views_per_side, 1, 15),
            ("params.lightfield.iterations", lf.iterations, 0, 1000),
            ("params.direct.window_radius", d.window_radius, 1, 64),
            ("params.direct.robust_passes", d.robust_passes, 0, 16),
            ("params.direct.surface_passes", d.surface_passes, 0, 16),
            ("params.disparity.block_radius", dp.block_radius, 0, 16),
            (
                "params.disparity.highpass_radius",
                dp.highpass_radius,
                0,
                64,
            ),
            (
                "params.disparity.tv_iterations",
                dp.tv_iterations,
                0,
                10_000,
            ),
            ("params.nlmeans.patch_radius", nl.patch_radius, 0, 8),
            ("params.nlmeans.search_radius", nl.search_radius, 0, 32),
            ("params.roi_margin_px", p.roi_margin_px, 0, 4096),
            (
                "params.registration.finest_level_px",
                rg.finest_level_px,
                1_000,
                100_000_000,
            ),
            (
                "params.registration.coarsest_side_px",
                rg.coarsest_side_px,
                8,
                4096,
            ),
            ("params.registration.iterations", rg.iterations, 1, 100),
        ];
        for &(field, v, lo, hi) in whole {
            if !(lo..=hi).contains(&v) {
                return Err(InvalidField::new(
                    field,
                    format!("must be {lo} … {hi}, got {v}"),
                ));
            }
        }
        // (field, value, least, most, least excluded)
        let real: &[(&str, f64, f64, f64, bool)] = &[
            (
                "params.lightfield.relaxation",
                lf.relaxation as f64,
                0.0,
                2.0,
                true,
            ),
            (
                "params.direct.coarse_gain",
                d.coarse_gain as f64,
                0.0,
                100.0,
                false,
            ),
            (
                "params.direct.confidence_power",
                d.confidence_power as f64,
                0.0,
                16.0,
                true,
            ),
            (
                "params.direct.sigma_spatial_px",
                d.sigma_spatial_px as f64,
                0.0,
                1000.0,
                true,
            ),
            (
                "params.direct.sigma_range",
                d.sigma_range as f64,
                0.0,
                10.0,
                true,
            ),
            (
                "params.direct.surface_sigma_px",
                d.surface_sigma_px as f64,
                0.0,
                1000.0,
                true,
            ),
            (
                "params.direct.surface_step",
                d.surface_step as f64,
                0.0,
                100.0,
                true,
            ),
            (
                "params.direct.surface_confidence",
                d.surface_confidence as f64,
                0.0,
                10.0,
                true,
            ),
            (
                "params.direct.allfocus_confidence",
                d.allfocus_confidence[0] as f64,
                0.0,
                1.0,
                false,
            ),
            (
                "params.direct.allfocus_confidence",
                d.allfocus_confidence[1] as f64,
                0.0,
                1.0,
                false,
            ),
            (
                "params.disparity.step_px",
                dp.step_px as f64,
                0.0,
                100.0,
                true,
            ),
            (
                "params.disparity.match_ratio",
                dp.match_ratio as f64,
                0.0,
                1.0,
                false,
            ),
            ("params.disparity.tau1", dp.tau1 as f64, 0.0, 100.0, true),
            (
                "params.disparity.tau2_factor",
                dp.tau2_factor as f64,
                0.0,
                100.0,
                true,
            ),
            (
                "params.disparity.alpha",
                dp.alpha as f64,
                0.0,
                1000.0,
                false,
            ),
            ("params.disparity.beta", dp.beta as f64, 0.0, 1000.0, false),
            (
                "params.nlmeans.h_factor",
                nl.h_factor as f64,
                0.0,
                100.0,
                false,
            ),
            (
                "params.registration.max_uncertainty_px",
                rg.max_uncertainty_px,
                0.0,
                1000.0,
                false,
            ),
            (
                "params.registration.max_scale_step",
                rg.max_scale_step,
                0.0,
                1.0,
                false,
            ),
            (
                "params.registration.max_shift_fraction",
                rg.max_shift_fraction,
                0.0,
                1.0,
                false,
            ),
            (
                "params.registration.agree_px",
                rg.agree_px,
                0.0,
                1000.0,
                false,
            ),
            (
                "params.registration.min_improvement",
                rg.min_improvement,
                0.0,
                1.0,
                false,
            ),
            (
                "params.lightfield.view_spacing",
                lf.view_spacing.unwrap_or(0.5),
                0.0,
                10.0,
                true,
            ),
            (
                "min_confidence",
                self.min_confidence as f64,
                0.0,
                1.0,
                false,
            ),
        ];
        for &(field, v, lo, hi, open) in real {
            let above = if open { v > lo } else { v >= lo };
            if !(v.is_finite() && above && v <= hi) {
                let left = if open { "(" } else { "[" };
                return Err(InvalidField::new(
                    field,
                    format!("must be in {left}{lo}, {hi}], got {v}"),
                ));
            }
        }
        let [lo, hi] = d.allfocus_confidence;
        if lo >= hi {
            return Err(InvalidField::new(
                "params.direct.allfocus_confidence",
                format!("needs [lo, hi] with lo < hi, got [{lo}, {hi}]"),
            ));
        }
        if let Some([x0, y0, x1, y1]) = p.roi {
            if x1 <= x0 || y1 <= y0 {
                return Err(InvalidField::new(
                    "params.roi",
                    format!("needs x1 > x0 and y1 > y0, got [{x0}, {y0}, {x1}, {y1}]"),
                ));
            }
        }
        if let Some(c) = self
            .target_classes
            .iter()
            .find(|c| c.is_empty() || c.chars().count() > 64)
        {
            return Err(InvalidField::new(
                "target_classes",
                format!("class name {c:?} must be 1 … 64 characters"),
            ));
        }
        Ok(())
    }
}

/// Where a targets document's boxes came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetOrigin {
    Detector,
    /// Class-agnostic, from the depth map.
    Depth,
}

/// The targets document: `focusd detect --stack DIR --json`, the daemon's `detections.json`
/// (its input) and `targets.json` (the same targets after fusion) are all this type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetsDoc {
    pub source: TargetOrigin,
    #[serde(default)]
    pub note: Option<String>,
    /// The stack the boxes were found in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stack: Option<PathBuf>,
    /// Boxes are in this frame's pixels (index into the near → far frames).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_count: Option<usize>,
    /// The classes kept by fusion (empty: all).
    #[serde(default)]
    pub class_filter: Vec<String>,
    pub targets: Vec<TargetRecord>,
}

/// One target of a [`TargetsDoc`]; the fusion fields are set in `targets.json` only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetRecord {
    pub class: String,
    #[serde(default)]
    pub class_id: Option<usize>,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub class_agnostic: bool,
    /// Reference-frame pixels [x0, y0, x1, y1].
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_score: Option<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub frames: Vec<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sharpest_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sharpest_file: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub members: Vec<Member>,
    /// Weaker labels the detector gave the same object.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub alternatives: Vec<AlternativeRecord>,
    /// Class-agnostic targets: their area and the depth around them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub area_px: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub background_depth_m: Option<f32>,
    /// After fusion: the target's number, its cloud's points and file, its depth statistics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub points: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cloud: Option<String>,
    /// (`focusd detect --depth` gives a plain number here, which fusion replaces.)
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "stats_or_none"
    )]
    pub depth_m: Option<fuse::DepthStats>,
}

/// Depth statistics where a document has them, nothing where it has another value there.
fn stats_or_none<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Option<fuse::DepthStats>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Either {
        Stats(fuse::DepthStats),
        Other(serde::de::IgnoredAny),
    }
    Ok(match Either::deserialize(d)? {
        Either::Stats(s) => Some(s),
        Either::Other(_) => None,
    })
}

/// A weaker label for a target (see [`TargetRecord::alternatives`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlternativeRecord {
    pub class: String,
    pub class_id: usize,
    pub best_score: f32,
    pub frames: Vec<usize>,
}

impl TargetRecord {
    /// A target with only a class and a box.
    pub fn new(class: String, class_id: Option<usize>, bbox: [f32; 4]) -> Self {
        TargetRecord {
            class,
            class_id,
            class_agnostic: false,
            bbox,
            best_score: None,
            frames: Vec::new(),
            sharpest_frame: None,
            sharpest_file: None,
            members: Vec::new(),
            alternatives: Vec::new(),
            area_px: None,
            background_depth_m: None,
            n: None,
            points: None,
            cloud: None,
            depth_m: None,
        }
    }
}

impl TargetsDoc {
    /// Read a targets document (a bare array of targets is taken as the detector's).
    pub fn load(path: &Path) -> Result<Self, ProductsError> {
        let bad = |e: String| ProductsError::Targets {
            path: path.to_path_buf(),
            problem: e,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Either {
            Doc(TargetsDoc),
            List(Vec<TargetRecord>),
        }
        match serde_json::from_slice::<Either>(&bytes) {
            Ok(Either::Doc(d)) => Ok(d),
            Ok(Either::List(targets)) => Ok(TargetsDoc {
                source: TargetOrigin::Detector,
                note: None,
                stack: None,
                reference_frame: None,
                frame_count: None,
                class_filter: Vec::new(),
                targets,
            }),
            // The untagged error says nothing; the document's own says where.
            Err(_) => Err(bad(match serde_json::from_slice::<TargetsDoc>(&bytes) {
                Err(e) => e.to_string(),
                Ok(_) => "not a targets document".into(),
            })),
        }
    }
}

/// Why a job produced nothing.
#[derive(Debug, Error)]
pub enum ProductsError {
    /// A job value the reconstruction cannot use.
    #[error(transparent)]
    Invalid(#[from] InvalidField),
    /// The stack and the job do not fit together (e.g. metric products of an order-only stack).
    #[error("{0}")]
    Unsuitable(String),
    #[error(transparent)]
    Reconstruct(#[from] ReconstructError),
    /// The targets document is unreadable or malformed.
    #[error("targets {path}: {problem}")]
    Targets { path: PathBuf, problem: String },
    #[error("{what}: {source}")]
    Write {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{what}: {source}")]
    Encode {
        what: String,
        #[source]
        source: ImageIoError,
    },
}

impl ProductsError {
    /// The input was at fault (the stack, the job, the targets), not the machine.
    pub fn is_input(&self) -> bool {
        match self {
            ProductsError::Invalid(_)
            | ProductsError::Unsuitable(_)
            | ProductsError::Targets { .. } => true,
            ProductsError::Reconstruct(e) => matches!(
                e,
                ReconstructError::Roi { .. }
                    | ReconstructError::Param(_)
                    | ReconstructError::LightfieldManifest { .. }
            ),
            _ => false,
        }
    }
}

/// A job's products, in memory.
pub struct Products {
    pub job: ReconstructJob,
    pub output: reconstruct::Output,
    /// Depth in focus-index units (order-only stacks; written in place of metric depth).
    pub index_map: Option<Vec<f32>>,
    /// The scene cloud (None: none is written: not asked for, or an order-only stack without
    /// `relative_cloud`).
    pub cloud: Option<Vec<ply::Point>>,
    /// The fused targets and each one's cloud, in order (None: no targets asked for).
    pub targets: Option<(TargetsDoc, Vec<Vec<ply::Point>>)>,
    /// The report (report.json) so far; `write` adds its own timings.
    pub report: serde_json::Value,
    started: Instant,
    cloud_s: f64,
    /// The files of `output`, `index_map`, `cloud` and `targets` (targets.json aside) as
    /// `assemble` made them, encoded beside the fusion or right after it: (path relative to
    /// the output directory, bytes). `write` writes these bytes, not a fresh encoding.
    encoded: Vec<(String, Vec<u8>)>,
    encode_s: f64,
}

/// Reconstruct `stack` as `job` says, fuse the clouds and targets, and build the report.
pub fn run(
    stack: &Stack,
    job: &ReconstructJob,
    progress: Progress,
) -> Result<Products, ProductsError> {
    let started = Instant::now();
    check(stack, job)?;
    let src = StackSource::new(stack)?;
    let out = reconstruct::reconstruct(&src, &job.params, progress)?;
    assemble(stack, &src.geometry, job, out, started)
}

/// Whether `job` suits `stack`.
fn check(stack: &Stack, job: &ReconstructJob) -> Result<(), ProductsError> {
    job.validate()?;
    if stack.order_only && job.targets.is_some() && job.wants(Product::Targets) {
        return Err(ProductsError::Unsuitable(
            "targets need metric depth, and this stack is order-only (focus_index): give each \
             frame's focus_distance_m"
                .into(),
        ));
    }
    if !stack.order_only && job.relative_cloud {
        return Err(ProductsError::Unsuitable(
            "a relative cloud is for order-only stacks; this one is metric".into(),
        ));
    }
    Ok(())
}

/// A direct-path job fed frame by frame while the stack is acquired (issue 13 §2): the same
/// products as [`run`] on the stored stack, with the registration and focus measure done as
/// the frames arrive, and the reconstruction finished as soon as the last one is in (before
/// the targets, which only the fusion needs).
pub struct Stream {
    stack: Stack,
    job: ReconstructJob,
    geometry: reconstruct::StackGeometry,
    direct: Option<reconstruct::stream::DirectStream>,
    output: Option<reconstruct::Output>,
    started: Instant,
}

impl Stream {
    /// `stack`: the stack as it will be stored (its frames need not be on disk yet).
    pub fn new(stack: Stack, job: &ReconstructJob) -> Result<Self, ProductsError> {
        let started = Instant::now();
        check(&stack, job)?;
        let geometry = reconstruct::StackGeometry::from_stack(&stack)?;
        let direct = reconstruct::stream::DirectStream::new(geometry.clone(), &job.params)?;
        Ok(Stream {
            stack,
            job: job.clone(),
            geometry,
            direct: Some(direct),
            output: None,
            started,
        })
    }

    /// Frame `k` of the stack (its near → far order); the last one finishes the
    /// reconstruction.
    pub fn push(
        &mut self,
        k: usize,
        frame: Image,
        progress: Progress,
    ) -> Result<(), ProductsError> {
        let Some(d) = self.direct.as_mut() else {
            return Err(ReconstructError::Frame {
                index: k,
                what: "arrived after the stack was complete".into(),
            }
            .into());
        };
        d.push(k, frame)?;
        if d.complete() {
            if let Some(d) = self.direct.take() {
                self.output = Some(d.finish(progress)?);
            }
        }
        Ok(())
    }

    /// The products, with the targets known by now (the uplink's, merged while acquiring).
    pub fn finish(
        self,
        targets: Option<TargetsSource>,
        progress: Progress,
    ) -> Result<Products, ProductsError> {
        let mut job = self.job;
        job.targets = targets;
        check(&self.stack, &job)?;
        let out = match (self.output, self.direct) {
            (Some(out), _) => out,
            (None, Some(d)) => d.finish(progress)?,
            // A failed push took the stream and returned its error already.
            (None, None) => {
                return Err(ProductsError::Unsuitable(
                    "the stream's reconstruction failed before".into(),
                ))
            }
        };
        assemble(&self.stack, &self.geometry, &job, out, self.started)
    }
}

/// The image products the job keeps (depth maps, preview, confidence, all-in-focus), encoded,
/// each on its own task. [`assemble`] runs this beside the fusion, which needs none of them:
/// the encoders are most of the time the products take, and most of them run on one thread.
fn encode_images(
    job: &ReconstructJob,
    out: &reconstruct::Output,
    index_map: Option<&[f32]>,
) -> Result<Vec<(&'static str, Vec<u8>)>, ProductsError> {
    let (w, h) = (out.width, out.height);
    let enc = |what: &str| {
        let what = what.to_string();
        move |source| ProductsError::Encode { what, source }
    };
    let image = |what: &str, r: Option<Image>| {
        r.ok_or_else(|| ProductsError::Unsuitable(format!("{what}: image buffer size")))
    };
    let png = |what: &str, r: Option<Image>| -> Result<Vec<u8>, ProductsError> {
        let im = image(what, r)?;
        imageio::encode_png(&im).map_err(|e| {
            enc(what)(ImageIoError::Encode {
                path: what.into(),
                source: e,
            })
        })
    };
    type Encode<'a> = Box<dyn Fn() -> Result<Vec<u8>, ProductsError> + Send + Sync + 'a>;
    let mut files: Vec<(&'static str, Encode)> = Vec::new();
    let pfm = |data: &[f32]| {
        imageio::encode_pfm(
            &FloatMap {
                width: w,
                height: h,
                channels: 1,
                data: data.to_vec(),
            },
            imageio::Endian::Little,
        )
    };
    if job.wants(Product::Depth) {
        if let Some(k) = index_map {
            files.push(("depth_index.pfm", Box::new(move || Ok(pfm(k)))));
        } else {
            files.push(("depth_m.pfm", Box::new(move || Ok(pfm(&out.depth_m)))));
            files.push((
                "depth_mm.png",
                Box::new(move || {
                    let mm: Vec<u16> = out
                        .depth_m
                        .iter()
                        .map(|&d| {
                            if d.is_finite() && d > 0.0 {
                                imageio::round_non_negative(d * 1000.0).clamp(1, 65535) as u16
                            } else {
                                0
                            }
                        })
                        .collect();
                    png("depth_mm.png", Image::from_u16(w, h, 1, mm))
                }),
            ));
        }
        files.push((
            "depth_preview.png",
            Box::new(move || {
                let (pw, ph, rgb) = match index_map {
                    Some(k) => crate::preview::index_preview(k, w, h),
                    None => crate::preview::depth_preview(&out.depth_m, w, h),
                };
                png("depth_preview.png", Image::from_u8(pw, ph, 3, rgb))
            }),
        ));
    }
    // Always: it says how far to trust every other product.
    files.push((
        "confidence.png",
        Box::new(move || {
            let conf: Vec<u8> = out
                .confidence
                .iter()
                .map(|&c| imageio::quantise(c, 255.0) as u8)
                .collect();
            png("confidence.png", Image::from_u8(w, h, 1, conf))
        }),
    ));
    if job.wants(Product::Allfocus) {
        files.push((
            "allfocus.png",
            Box::new(move || {
                let bits = if out.bit_depth == 16 { 16 } else { 8 };
                png(
                    "allfocus.png",
                    Image::from_f32(w, h, out.channels, &out.allfocus, bits),
                )
            }),
        ));
    }
    files
        .par_iter()
        .map(|(name, encode)| Ok((*name, encode()?)))
        .collect()
}

/// The products of a reconstruction: clouds, targets and the report.
fn assemble(
    stack: &Stack,
    geometry: &reconstruct::StackGeometry,
    job: &ReconstructJob,
    out: reconstruct::Output,
    started: Instant,
) -> Result<Products, ProductsError> {
    let t_cloud = Instant::now();
    let cam = fuse::Pinhole {
        focal_length_px: geometry.focal_length_px(),
        principal_point_px: geometry.principal_point_px,
    };
    let index_map = geometry.focus_index_map(&out.depth_m);
    // Order-only: depth in focus-index units; a cloud (relative units) only on request.
    let cloud_depth: Option<Cow<[f32]>> = match &index_map {
        Some(k) => job.relative_cloud.then(|| {
            // One unit in front of the nearest frame's focus index, so every depth is positive
            // (the end fit stays within half a step of the sweep).
            let first = geometry
                .frames
                .iter()
                .filter_map(|f| f.focus_index)
                .fold(f64::INFINITY, f64::min) as f32;
            k.iter()
                .map(|&v| v - first + 1.0)
                .collect::<Vec<f32>>()
                .into()
        }),
        None => Some(out.depth_m.as_slice().into()),
    };
    // The clouds and targets, and beside them the images encoded for `Products::write`.
    let (fused, encoded) = rayon::join(
        || -> Result<_, ProductsError> {
            // Not asked for: not made (a daemon capture may keep depth alone).
            let cloud = cloud_depth
                .as_ref()
                .filter(|_| job.wants(Product::Cloud))
                .map(|depth| cloud_of(&out, depth, &cam, job.min_confidence, job.params.roi));
            let targets = match (&job.targets, job.wants(Product::Targets)) {
                (Some(source), true) => Some(fuse_targets(source, job, &out, &cam)?),
                _ => None,
            };
            // The clouds encoded here, while the images still are (they take longer).
            let mut clouds: Vec<(String, &[ply::Point])> = Vec::new();
            if let Some(points) = &cloud {
                clouds.push(("cloud.ply".into(), points));
            }
            if let Some((doc, target_clouds)) = &targets {
                for (t, c) in doc.targets.iter().zip(target_clouds) {
                    if let Some(rel) = &t.cloud {
                        clouds.push((rel.clone(), c));
                    }
                }
            }
            let clouds: Vec<(String, Vec<u8>)> = clouds
                .into_par_iter()
                .map(|(rel, points)| (rel, ply::encode(points)))
                .collect();
            Ok((cloud, targets, clouds, t_cloud.elapsed().as_secs_f64()))
        },
        || {
            let t = Instant::now();
            encode_images(job, &out, index_map.as_deref()).map(|e| (e, t.elapsed().as_secs_f64()))
        },
    );
    let (cloud, targets, clouds, cloud_s) = fused?;
    let (images, encode_s) = encoded?;
    let mut encoded: Vec<(String, Vec<u8>)> = images
        .into_iter()
        .map(|(name, bytes)| (name.to_string(), bytes))
        .collect();
    encoded.extend(clouds);
    let points = cloud.as_ref().map_or(0, Vec::len);
    let valid = out.depth_m.iter().filter(|d| d.is_finite()).count();
    let confident = out
        .depth_m
        .iter()
        .zip(&out.confidence)
        .filter(|(d, &c)| d.is_finite() && c >= job.min_confidence)
        .count();
    let depth_name = if index_map.is_some() {
        "depth_index.pfm"
    } else {
        "depth_m.pfm"
    };
    let report = serde_json::json!({
        "stack": stack,
        "geometry": geometry,
        "parameters": job.params,
        "job": job,
        "min_confidence": job.min_confidence,
        "window": out.window,
        "average_gradient": {
            "frames": out.average_gradient_frames,
            "allfocus": out.average_gradient_allfocus,
        },
        "registration": out.registration,
        "depth_units": if index_map.is_some() { "focus_index" } else { "m" },
        "depth_file": depth_name,
        "order_only": index_map.as_ref().map(|_| serde_json::json!({
            "note": "no focus distance is known, only the frames' order: depth_index.pfm holds \
                     each pixel's depth in the manifest's focus_index units (stack init writes \
                     0, 1, 2, …: the fractional place in the sweep, 0 = the nearest frame's \
                     focus), affine in dioptres where the frames are evenly spaced in dioptres; no \
                     metric depth, no depth_mm.png; cloud.ply only with a relative cloud",
            "relative_cloud": job.relative_cloud,
        })),
        "points": points,
        "targets": targets.as_ref().map(|(d, _)| d.targets.len()),
        "valid_depth_pixels": valid,
        "cloud": {
            "points": points,
            "min_confidence": (job.min_confidence as f64 * 1e6).round() / 1e6,
            "left_out_low_confidence": valid - confident,
            "left_out_fraction": (valid - confident) as f64 / valid.max(1) as f64,
            "written": cloud.is_some(),
            "note": format!(
                "{depth_name} stays dense; cloud.ply leaves out the pixels whose confidence is \
                 below min_confidence (and, with an ROI, those outside it)"
            ),
        },
        "log": out.log,
    });
    Ok(Products {
        job: job.clone(),
        output: out,
        index_map,
        cloud,
        targets,
        report,
        started,
        cloud_s,
        encoded,
        encode_s,
    })
}

/// Fusion (eqs. 14–15 per target): each target's box of the reference frame, back-projected
/// with this reconstruction's depth and all-in-focus colour, becomes its cloud; the document
/// gets each target's number, point count, cloud file and depth statistics.
fn fuse_targets(
    source: &TargetsSource,
    job: &ReconstructJob,
    out: &reconstruct::Output,
    cam: &fuse::Pinhole,
) -> Result<(TargetsDoc, Vec<Vec<ply::Point>>), ProductsError> {
    let (w, h) = (out.width, out.height);
    let mut doc = match source {
        TargetsSource::Depth => {
            let found = depth_targets(&out.depth_m, w, h, &DepthTargetParams::default())
                .map_err(|e| ProductsError::Unsuitable(format!("targets from depth: {e}")))?;
            TargetsDoc {
                source: TargetOrigin::Depth,
                note: Some(
                    "no detector model configured: class-agnostic targets from the depth map"
                        .into(),
                ),
                stack: None,
                reference_frame: None,
                frame_count: None,
                class_filter: Vec::new(),
                targets: found
                    .into_iter()
                    .map(|t| TargetRecord {
                        class_agnostic: true,
                        area_px: Some(t.area_px),
                        background_depth_m: Some(t.background_depth_m),
                        ..TargetRecord::new("object".into(), None, t.bbox)
                    })
                    .collect(),
            }
        }
        TargetsSource::File(path) => TargetsDoc::load(path)?,
    };
    doc.class_filter = job.target_classes.clone();
    if !job.target_classes.is_empty() {
        doc.targets
            .retain(|t| job.target_classes.contains(&t.class));
    }
    // Targets are independent: one task each (their clouds in the targets' order).
    let mut clouds: Vec<Vec<ply::Point>> = doc
        .targets
        .par_iter_mut()
        .map(|t| {
            let region = fuse::pixel_region(t.bbox, w, h);
            let points = match region {
                Some(r) => cloud_of(out, &out.depth_m, cam, job.min_confidence, Some(r)),
                None => Vec::new(),
            };
            t.points = Some(points.len());
            t.depth_m = region.and_then(|r| fuse::depth_stats(&out.depth_m, w, r));
            points
        })
        .collect();
    // A class-agnostic target is a region of the depth map; where none of its pixels is
    // confident enough for the cloud, that region is the smoothing's fill, not a measured
    // object (a patch of weakly textured wall), so it is no target.
    if matches!(source, TargetsSource::Depth) {
        let keep: Vec<bool> = clouds.iter().map(|c| !c.is_empty()).collect();
        let mut k = keep.iter();
        doc.targets.retain(|_| k.next().copied().unwrap_or(false));
        let mut k = keep.iter();
        clouds.retain(|_| k.next().copied().unwrap_or(false));
    }
    for (n, t) in doc.targets.iter_mut().enumerate() {
        t.n = Some(n);
        t.cloud = Some(format!("targets/{n}/cloud.ply"));
    }
    Ok((doc, clouds))
}

/// The points of `depth` (the output's own or a relative one) with the output's confidence and
/// colour, inside `region` if given (eqs. 14–15).
fn cloud_of(
    out: &reconstruct::Output,
    depth: &[f32],
    cam: &fuse::Pinhole,
    min_confidence: f32,
    region: Option<[usize; 4]>,
) -> Vec<ply::Point> {
    fuse::point_cloud(
        depth,
        &out.confidence,
        &out.allfocus,
        out.channels,
        out.width,
        out.height,
        cam,
        min_confidence,
        region,
    )
}

impl Products {
    /// Write the products the job keeps into `dir` (created if absent), report.json last.
    /// A rerun into the same directory leaves no stale product of another kind behind.
    pub fn write(&mut self, dir: &Path) -> Result<(), ProductsError> {
        let t = Instant::now();
        let io = |what: String| move |source| ProductsError::Write { what, source };
        std::fs::create_dir_all(dir).map_err(io(format!("creating {}", dir.display())))?;
        let job = &self.job;
        let depth_files: &[&str] = &[
            "depth_m.pfm",
            "depth_mm.png",
            "depth_index.pfm",
            "depth_preview.png",
        ];
        // Everything this write may produce, removed first where it will not be rewritten.
        let mut stale: Vec<&str> = Vec::new();
        if !job.wants(Product::Depth) {
            stale.extend(depth_files);
        } else if self.index_map.is_some() {
            stale.extend(["depth_m.pfm", "depth_mm.png"]);
        } else {
            stale.push("depth_index.pfm");
        }
        if !job.wants(Product::Allfocus) {
            stale.push("allfocus.png");
        }
        if self.cloud.is_none() {
            stale.push("cloud.ply");
        }
        if self.targets.is_none() {
            stale.push("targets.json");
        }
        for name in stale {
            match std::fs::remove_file(dir.join(name)) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(ProductsError::Write {
                        what: format!("removing a stale {name}"),
                        source: e,
                    })
                }
                _ => {}
            }
        }
        let tdir = dir.join("targets");
        if tdir.exists() {
            std::fs::remove_dir_all(&tdir).map_err(io(format!("clearing {}", tdir.display())))?;
        }
        let enc = |what: &str| {
            let what = what.to_string();
            move |source| ProductsError::Encode { what, source }
        };
        // Every file but the two JSON documents, encoded by `assemble`, written at once;
        // targets.json after the clouds it names, report.json last.
        let mut files: Vec<(PathBuf, &[u8])> = Vec::with_capacity(self.encoded.len());
        for (rel, bytes) in &self.encoded {
            let path = dir.join(rel);
            // `dir` itself exists by now; the targets' directories are made here.
            if let Some(parent) = path.parent().filter(|p| *p != dir) {
                std::fs::create_dir_all(parent)
                    .map_err(io(format!("creating {}", parent.display())))?;
            }
            files.push((path, bytes));
        }
        imageio::write_files_atomic(&files).map_err(enc("writing the products"))?;
        if job.write_views {
            self.write_views(dir)?;
        }
        if let Some((doc, _)) = &self.targets {
            let text = serde_json::to_vec_pretty(doc).map_err(|e| ProductsError::Write {
                what: "encoding targets.json".into(),
                source: e.into(),
            })?;
            imageio::write_file_atomic(&dir.join("targets.json"), &text)
                .map_err(enc("targets.json"))?;
        }
        let write_s = t.elapsed().as_secs_f64();
        let mut timings = serde_json::to_value(&self.output.timings).unwrap_or_default();
        if let Some(a) = timings.as_array_mut() {
            a.push(serde_json::json!({
                "stage": "point_cloud (fused and encoded)",
                "wall_s": self.cloud_s,
            }));
            a.push(serde_json::json!({
                "stage": "encode_images (beside point_cloud)",
                "wall_s": self.encode_s,
            }));
            a.push(serde_json::json!({"stage": "write_outputs", "wall_s": write_s}));
        }
        if let Some(r) = self.report.as_object_mut() {
            r.insert("timings".into(), timings);
            r.insert(
                "total_wall_s".into(),
                self.started.elapsed().as_secs_f64().into(),
            );
            r.insert("peak_rss_bytes".into(), peak_rss_bytes().into());
        }
        let text = serde_json::to_vec_pretty(&self.report).map_err(|e| ProductsError::Write {
            what: "encoding report.json".into(),
            source: e.into(),
        })?;
        imageio::write_file_atomic(&dir.join("report.json"), &text).map_err(enc("report.json"))
    }

    fn write_views(&self, dir: &Path) -> Result<(), ProductsError> {
        let Some(lf) = &self.output.lightfield else {
            return Ok(());
        };
        let vdir = dir.join("views");
        std::fs::create_dir_all(&vdir).map_err(|source| ProductsError::Write {
            what: format!("creating {}", vdir.display()),
            source,
        })?;
        // Where each view sits on the aperture, so `focusd eval` can match views by position
        // (a 9×9 reconstruction's inner 5×5 against the truth's inner 5×5).
        let index = serde_json::json!({
            "views_per_side": lf.views_per_side,
            "offsets_aperture": lf.offsets,
            "weights": lf.weights,
            "files": "views/view_{row}_{col}.png",
        });
        let text = serde_json::to_vec_pretty(&index).map_err(|e| ProductsError::Write {
            what: "encoding views.json".into(),
            source: e.into(),
        })?;
        let enc = |what: String| move |source| ProductsError::Encode { what, source };
        imageio::write_file_atomic(&vdir.join("views.json"), &text)
            .map_err(enc("views/views.json".into()))?;
        for (k, v) in lf.views.iter().enumerate() {
            let (r, c) = lf.grid_position(k);
            let name = format!("view_{r}_{c}.png");
            let im = Image::from_f32(lf.width, lf.height, 1, v, 16)
                .ok_or_else(|| ProductsError::Unsuitable(format!("{name}: image buffer size")))?;
            imageio::write_png(&vdir.join(&name), &im).map_err(enc(format!("views/{name}")))?;
        }
        Ok(())
    }
}

/// Peak resident set size (VmHWM) in bytes, where /proc is available.
fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_round_trips_through_json_and_names_a_bad_field() {
        let mut job = ReconstructJob::default();
        job.params.direct.window_radius = 7;
        job.targets = Some(TargetsSource::File("detections.json".into()));
        job.outputs = vec![Product::Depth, Product::Targets];
        let text = serde_json::to_string(&job).unwrap();
        let back: ReconstructJob = serde_json::from_str(&text).unwrap();
        assert_eq!(back, job);
        // Partial documents take the defaults for the rest.
        let partial: ReconstructJob =
            serde_json::from_str(r#"{"params": {"direct": {"coarse_gain": 0.5}}}"#).unwrap();
        assert_eq!(partial.params.direct.coarse_gain, 0.5);
        assert_eq!(partial.params.direct.window_radius, 5);
        assert_eq!(partial.outputs, Product::ALL.to_vec());
        // An unknown field is refused, naming it.
        let e = serde_json::from_str::<ReconstructJob>(r#"{"params": {"direct": {"gain": 1}}}"#)
            .unwrap_err();
        assert!(e.to_string().contains("gain"), "{e}");
        // A value out of range names its path.
        let mut bad = ReconstructJob::default();
        bad.params.direct.coarse_gain = -1.0;
        assert_eq!(
            bad.validate().unwrap_err().field,
            "params.direct.coarse_gain"
        );
        bad = ReconstructJob::default();
        bad.params.direct.allfocus_confidence = [0.7, 0.2];
        assert_eq!(
            bad.validate().unwrap_err().field,
            "params.direct.allfocus_confidence"
        );
        bad = ReconstructJob::default();
        bad.min_confidence = f32::NAN;
        assert_eq!(bad.validate().unwrap_err().field, "min_confidence");
        assert!(ReconstructJob::default().validate().is_ok());
    }

    #[test]
    fn targets_documents_of_either_form_load() {
        let dir = tempfile::tempdir().unwrap();
        let doc = dir.path().join("doc.json");
        std::fs::write(
            &doc,
            r#"{"source": "detector", "reference_frame": 3, "frame_count": 9,
                "targets": [{"class": "cup", "class_id": 41, "best_score": 0.8,
                             "box": [1, 2, 30, 40], "frames": [1, 2], "sharpest_frame": 2,
                             "alternatives": [], "members": []}]}"#,
        )
        .unwrap();
        let d = TargetsDoc::load(&doc).unwrap();
        assert_eq!(d.source, TargetOrigin::Detector);
        assert_eq!(d.targets[0].class, "cup");
        assert_eq!(d.targets[0].bbox, [1.0, 2.0, 30.0, 40.0]);
        let list = dir.path().join("list.json");
        std::fs::write(&list, r#"[{"class": "person", "box": [0, 0, 5, 5]}]"#).unwrap();
        assert_eq!(TargetsDoc::load(&list).unwrap().targets.len(), 1);
        let bad = dir.path().join("bad.json");
        std::fs::write(
            &bad,
            r#"{"source": "detector", "targets": [{"class": "x"}]}"#,
        )
        .unwrap();
        let e = TargetsDoc::load(&bad).unwrap_err();
        assert!(e.to_string().contains("box"), "{e}");
    }
}
