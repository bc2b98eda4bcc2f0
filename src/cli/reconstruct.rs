//! `focusd reconstruct DIR --out OUT` and `focusd eval OUT --truth DIR`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use focusd::imageio::{self, FloatMap, Image};
use focusd::reconstruct::register::Registration;
use focusd::reconstruct::{self, FocusMeasure, Method, Params, PeakFit, StackSource};
use focusd::stack::Stack;
use focusd::{fuse, ply};

use super::EXIT_INVALID_INPUT;

/// The library's defaults: the options below show and use these, so the CLI, the daemon (which
/// runs this command) and library callers agree.
fn defaults() -> Params {
    Params::default()
}

/// Arguments of `focusd reconstruct`.
#[derive(Debug, clap::Args)]
pub struct ReconstructArgs {
    /// The stack directory (holding `stack.toml`).
    pub dir: PathBuf,
    /// Output directory (created if absent).
    #[arg(long)]
    pub out: PathBuf,
    /// Reconstruction method.
    #[arg(long, value_enum, default_value_t = defaults().method)]
    pub method: Method,
    /// Light-field views per side (A×A views; 3, 5, 7 or 9).
    #[arg(long, default_value_t = defaults().lightfield.views_per_side)]
    pub views: usize,
    /// Landweber iterations (light-field path).
    #[arg(long, default_value_t = defaults().lightfield.iterations)]
    pub iterations: usize,
    /// Region of interest x0,y0,x1,y1 (reference pixels, end exclusive); computed with a margin.
    #[arg(long, value_parser = parse_roi)]
    pub roi: Option<[usize; 4]>,
    /// View spacing as a fraction of the aperture (default 1/A: the views tile the aperture).
    #[arg(long)]
    pub view_spacing: Option<f64>,
    /// Focus measure of the direct path.
    #[arg(long, value_enum, default_value_t = defaults().direct.measure)]
    pub focus_measure: FocusMeasure,
    /// A coarser focus measure run beside it, at half resolution; where its peak is the more
    /// prominent (confidence × --coarse-gain), its depth is taken (the fine measure itself: off).
    #[arg(long, value_enum,
          default_value_t = defaults().direct.coarse_measure.unwrap_or(FocusMeasure::BandEnergy))]
    pub coarse_measure: FocusMeasure,
    /// Run the fine focus measure alone (no --coarse-measure).
    #[arg(long)]
    pub no_coarse: bool,
    /// Weight of the coarse measure's confidence against the fine one's.
    #[arg(long, default_value_t = defaults().direct.coarse_gain)]
    pub coarse_gain: f32,
    /// Focus-measure window radius (px) of the direct path.
    #[arg(long, default_value_t = defaults().direct.window_radius)]
    pub window_radius: usize,
    /// Sub-frame peak interpolation of the direct path.
    #[arg(long, value_enum, default_value_t = defaults().direct.peak_fit)]
    pub peak_fit: PeakFit,
    /// Skip the edge-aware regularisation (direct path; for comparisons).
    #[arg(long)]
    pub no_regularise: bool,
    /// Spatial scale (px) of the direct path's edge-aware smoothing.
    #[arg(long, default_value_t = defaults().direct.sigma_spatial_px)]
    pub sigma_spatial: f32,
    /// Range scale (luma 0–1) of the direct path's edge-aware smoothing.
    #[arg(long, default_value_t = defaults().direct.sigma_range)]
    pub sigma_range: f32,
    /// Exponent p of the confidence weight (confidence^p) in the direct path's depth smoothing.
    #[arg(long, default_value_t = defaults().direct.confidence_power)]
    pub confidence_power: f32,
    /// Passes of robust re-weighting of the depth smoothing (0: the plain weighted fill)
    #[arg(long, default_value_t = defaults().direct.robust_passes)]
    pub robust_passes: usize,
    /// Confidence ramp LO,HI of the map the direct path reads the all-in-focus image at (below
    /// LO a pixel takes the depth of confident pixels on its surface).
    #[arg(long, value_delimiter = ',', default_values_t = defaults().direct.allfocus_confidence)]
    pub allfocus_confidence: Vec<f32>,
    /// Landweber relaxation α (eq. 8; the paper uses 2, the edge of the convergent range 0 < α < 2).
    #[arg(long, default_value_t = defaults().lightfield.relaxation)]
    pub relaxation: f32,
    /// Sinusoidal window on the Landweber corrections.
    #[arg(long)]
    pub sine_window: bool,
    /// Block radius of the light-field block matching (1 → 3×3, 2 → 5×5).
    #[arg(long, default_value_t = defaults().disparity.block_radius)]
    pub block_radius: usize,
    /// Light-field block matching compares the views after removing their local mean over
    /// (2r+1)² px (0 = raw views).
    #[arg(long, default_value_t = defaults().disparity.highpass_radius)]
    pub match_highpass_radius: usize,
    /// TV weight β of the disparity regularisation (eq. 9).
    #[arg(long, default_value_t = defaults().disparity.beta)]
    pub tv_beta: f32,
    /// Primal–dual iterations of the TV step (0 = block matching only).
    #[arg(long, default_value_t = defaults().disparity.tv_iterations)]
    pub tv_iterations: usize,
    /// NL-means strength h in units of the map's noise σ (0 = off).
    #[arg(long, default_value_t = defaults().nlmeans.h_factor)]
    pub nlmeans_h: f32,
    /// How frames are brought to the reference grid: `optics` (the manifest's scale, else the
    /// thin lens), `image` (each frame's scale and shift measured from the frames, neighbour to
    /// neighbour), `auto` (the image estimate where it is trustworthy, else the optics, saying
    /// so in report.json and here).
    #[arg(long, value_enum, default_value_t = Registration::Auto)]
    pub registration: Registration,
    /// Points below this confidence are left out of cloud.ply (report.json says how many).
    /// 0.3 by measurement: of the pixels kept, those off by more than 25 % drop from 3.2 % to
    /// 0.9 % (outdoor, 75 % kept), 0.6 % to 0 (slanted plane, 67 % kept), 15.1 % to 5.5 %
    /// (tabletop, 52 % kept); 0.2 keeps 86 %, 77 %, 60 % with 2.1 %, 0.1 %, 7.3 %.
    #[arg(long, default_value_t = 0.3)]
    pub min_confidence: f32,
    /// Also write the reconstructed light-field views (light-field path) to OUT/views/.
    #[arg(long)]
    pub write_views: bool,
    /// Targets to fuse into per-target point clouds (OUT/targets.json, OUT/targets/N/cloud.ply):
    /// a `focusd detect --stack DIR --json` file, or `depth` for class-agnostic targets found in
    /// this reconstruction's depth map.
    #[arg(long)]
    pub targets: Option<String>,
    /// Keep only targets of these classes (comma-separated; default: all).
    #[arg(long, value_delimiter = ',')]
    pub target_classes: Vec<String>,
    /// Order-only stacks (focus_index, no distances): also write cloud.ply in relative units
    /// (z = focus index − the nearest frame's + 1, x and y back-projected through the pinhole at
    /// that z; the shape is not metric, hence off unless asked for).
    #[arg(long)]
    pub relative_cloud: bool,
}

fn parse_roi(s: &str) -> Result<[usize; 4], String> {
    let v: Vec<usize> = s
        .split(',')
        .map(|p| p.trim().parse::<usize>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x0, y0, x1, y1] if x1 > x0 && y1 > y0 => Ok([*x0, *y0, *x1, *y1]),
        _ => Err("expected x0,y0,x1,y1 with x1 > x0 and y1 > y0".into()),
    }
}

/// Arguments of `focusd eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A `focusd reconstruct` output directory.
    pub out: PathBuf,
    /// The stack directory whose `[truth]` to compare against.
    #[arg(long)]
    pub truth: PathBuf,
    /// Edges (m, increasing) of the true-distance bands that depth is also reported in
    /// (`depth_by_distance`); `inf` closes the last band.
    #[arg(long, value_delimiter = ',', default_values_t = focusd::eval::DEFAULT_BANDS_M)]
    pub bands: Vec<f64>,
}

/// A line on the registration, and a warning for each step that fell back to the optics.
fn print_registration(r: &reconstruct::register::StackRegistration) {
    let count = |src: &str| r.frames.iter().filter(|f| f.source == src).count();
    let worst = r
        .frames
        .iter()
        .map(|f| f.scale / f.optics_scale - 1.0)
        .fold(0f64, |a, b| if b.abs() > a.abs() { b } else { a });
    let max_shift = r
        .frames
        .iter()
        .map(|f| f.shift_px[0].hypot(f.shift_px[1]))
        .fold(0f64, f64::max);
    eprintln!(
        "registration: {} frames by image, {} agree with the optics (kept), {} fell back to \
         the optics; scale off the optics' by up to {:+.3} %, shifts up to {max_shift:.2} px",
        count("image"),
        count("optics_agrees"),
        count("optics"),
        100.0 * worst,
    );
    for (i, f) in r.frames.iter().enumerate() {
        if let (Some(note), "optics") = (&f.note, f.source) {
            eprintln!("warning: frame {i}: registration by image not used ({note}); the optics' scale is used");
        }
    }
}

/// Peak resident set size (VmHWM) in bytes, where /proc is available.
fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(args: ReconstructArgs) -> anyhow::Result<ExitCode> {
    let t0 = Instant::now();
    let stack = match Stack::open(&args.dir) {
        Ok(s) => s,
        Err(err) => {
            super::stack::report_invalid(&err);
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    let src = match StackSource::new(&stack) {
        Ok(s) => s,
        Err(err) => {
            eprintln!("error: {err}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    if !matches!(args.views, 1..=15) || args.iterations > 1000 {
        eprintln!("error: --views must be 1..=15 and --iterations ≤ 1000");
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    let mut params = Params {
        method: args.method,
        roi: args.roi,
        ..Params::default()
    };
    params.direct.measure = args.focus_measure;
    params.direct.window_radius = args.window_radius;
    params.direct.coarse_measure = (!args.no_coarse).then_some(args.coarse_measure);
    params.direct.coarse_gain = args.coarse_gain;
    params.direct.peak_fit = args.peak_fit;
    params.direct.regularise = !args.no_regularise;
    params.lightfield.views_per_side = args.views;
    params.lightfield.iterations = args.iterations;
    params.lightfield.view_spacing = args.view_spacing;
    params.direct.sigma_spatial_px = args.sigma_spatial;
    params.direct.sigma_range = args.sigma_range;
    params.direct.confidence_power = args.confidence_power;
    params.direct.robust_passes = args.robust_passes;
    match args.allfocus_confidence[..] {
        [lo, hi] if lo.is_finite() && hi.is_finite() && lo < hi => {
            params.direct.allfocus_confidence = [lo, hi]
        }
        _ => anyhow::bail!(
            "--allfocus-confidence needs LO,HI with LO < HI, got {:?}",
            args.allfocus_confidence
        ),
    }
    if !(args.confidence_power.is_finite() && args.confidence_power > 0.0) {
        anyhow::bail!(
            "--confidence-power must be a positive number, got {}",
            args.confidence_power
        );
    }
    if !(args.coarse_gain.is_finite() && args.coarse_gain >= 0.0) {
        anyhow::bail!(
            "--coarse-gain must be a finite number ≥ 0, got {}",
            args.coarse_gain
        );
    }
    params.lightfield.relaxation = args.relaxation;
    params.lightfield.sine_window = args.sine_window;
    params.disparity.block_radius = args.block_radius;
    params.disparity.highpass_radius = args.match_highpass_radius;
    params.disparity.beta = args.tv_beta;
    params.disparity.tv_iterations = args.tv_iterations;
    params.nlmeans.h_factor = args.nlmeans_h;
    params.registration.mode = args.registration;
    if stack.order_only && args.targets.is_some() {
        eprintln!(
            "error: --targets needs metric depth, and this stack is order-only (focus_index): \
             give focus distances (focusd stack init --focus-near-m/--focus-far-m)"
        );
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    if !stack.order_only && args.relative_cloud {
        eprintln!("error: --relative-cloud is for order-only stacks; this one is metric");
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;

    let mut bar = ProgressBar::new(t0, std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let mut progress = |stage: &str, done: usize, total: usize| bar.update(stage, done, total);
    let out = match reconstruct::reconstruct(&src, &params, &mut progress) {
        Ok(o) => o,
        Err(
            e @ (reconstruct::ReconstructError::Roi { .. }
            | reconstruct::ReconstructError::Param(_)
            | reconstruct::ReconstructError::LightfieldManifest { .. }),
        ) => {
            eprintln!("\nerror: {e}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
        Err(e) => return Err(e).context("reconstruction failed"),
    };
    bar.finish();
    if let Some(r) = &out.registration {
        print_registration(r);
    }
    let t_write = Instant::now();
    let cam = fuse::Pinhole {
        focal_length_px: src.geometry.focal_length_px(),
        principal_point_px: src.geometry.principal_point_px,
    };
    let roi_box = params.roi;
    // Order-only: depth in focus-index units; a cloud (relative units) only on request.
    let index_map = src.geometry.focus_index_map(&out.depth_m);
    let cloud_depth: Option<std::borrow::Cow<[f32]>> = match &index_map {
        Some(k) => args.relative_cloud.then(|| {
            // One unit in front of the nearest frame's focus index, so every depth is positive
            // (the end fit stays within half a step of the sweep).
            let first = src
                .geometry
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
    let points = match &cloud_depth {
        Some(depth) => fuse::point_cloud(
            depth,
            &out.confidence,
            &out.allfocus,
            out.channels,
            out.width,
            out.height,
            &cam,
            args.min_confidence,
            roi_box,
        ),
        None => Vec::new(),
    };
    let t_cloud = t_write.elapsed().as_secs_f64();
    write_outputs(
        &args.out,
        &out,
        index_map.as_deref(),
        cloud_depth.is_some().then_some(&points[..]),
        args.write_views,
    )?;
    let target_count = match &args.targets {
        Some(spec) => match write_targets(&args, spec, &out, &cam) {
            Ok(n) => Some(n),
            Err(TargetsError::Input(msg)) => {
                eprintln!("error: {msg}");
                return Ok(ExitCode::from(EXIT_INVALID_INPUT));
            }
            Err(TargetsError::Other(e)) => return Err(e),
        },
        None => None,
    };
    let wall_write = t_write.elapsed().as_secs_f64() - t_cloud;
    let mut timings = serde_json::to_value(&out.timings)?;
    if let Some(a) = timings.as_array_mut() {
        a.push(serde_json::json!({"stage": "point_cloud", "wall_s": t_cloud}));
        a.push(serde_json::json!({"stage": "write_outputs", "wall_s": wall_write}));
    }
    let valid = out.depth_m.iter().filter(|d| d.is_finite()).count();
    let confident = out
        .depth_m
        .iter()
        .zip(&out.confidence)
        .filter(|(d, &c)| d.is_finite() && c >= args.min_confidence)
        .count();
    let report = serde_json::json!({
        "stack": stack,
        "geometry": src.geometry,
        "parameters": params,
        "min_confidence": args.min_confidence,
        "window": out.window,
        "timings": timings,
        "total_wall_s": t0.elapsed().as_secs_f64(),
        "peak_rss_bytes": peak_rss_bytes(),
        "average_gradient": {
            "frames": out.average_gradient_frames,
            "allfocus": out.average_gradient_allfocus,
        },
        "registration": out.registration,
        "depth_units": if index_map.is_some() { "focus_index" } else { "m" },
        "depth_file": if index_map.is_some() { "depth_index.pfm" } else { "depth_m.pfm" },
        "order_only": index_map.as_ref().map(|_| serde_json::json!({
            "note": "no focus distance is known, only the frames' order: depth_index.pfm holds \
                     each pixel's depth in the manifest's focus_index units (stack init writes \
                     0, 1, 2, …: the fractional place in the sweep, 0 = the nearest frame's \
                     focus), affine in dioptres where the frames are evenly spaced in dioptres; no \
                     metric depth, no depth_mm.png; cloud.ply only with --relative-cloud",
            "relative_cloud": args.relative_cloud,
        })),
        "points": points.len(),
        "targets": target_count,
        "valid_depth_pixels": valid,
        "cloud": {
            "points": points.len(),
            "min_confidence": (args.min_confidence as f64 * 1e6).round() / 1e6,
            "left_out_low_confidence": valid - confident,
            "left_out_fraction": (valid - confident) as f64 / valid.max(1) as f64,
            "written": cloud_depth.is_some(),
            "note": if index_map.is_some() {
                "depth_index.pfm stays dense; cloud.ply (only with --relative-cloud) leaves out the pixels whose confidence is below min_confidence (and, with an ROI, those outside it)"
            } else {
                "depth_m.pfm stays dense; cloud.ply leaves out the pixels whose confidence is below min_confidence (and, with an ROI, those outside it)"
            },
        },
        "log": out.log,
    });
    let path = args.out.join("report.json");
    imageio::write_file_atomic(&path, serde_json::to_string_pretty(&report)?.as_bytes())?;
    eprintln!(
        "wrote {} ({} points, {:.3} s)",
        args.out.display(),
        points.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// Write the products; an order-only stack's depth (`index_map`) goes to depth_index.pfm in
/// place of depth_m.pfm and depth_mm.png; `points: None` writes no cloud.
fn write_outputs(
    dir: &Path,
    out: &reconstruct::Output,
    index_map: Option<&[f32]>,
    points: Option<&[ply::Point]>,
    write_views: bool,
) -> anyhow::Result<()> {
    let (w, h) = (out.width, out.height);
    let img = |r: Option<Image>| r.context("image buffer size");
    let pfm = |data: &[f32]| FloatMap {
        width: w,
        height: h,
        channels: 1,
        data: data.to_vec(),
    };
    // A rerun into the same OUT must not leave the other kind's files behind.
    let stale: &[&str] = match (index_map.is_some(), points.is_some()) {
        (true, true) => &["depth_m.pfm", "depth_mm.png"],
        (true, false) => &["depth_m.pfm", "depth_mm.png", "cloud.ply"],
        (false, _) => &["depth_index.pfm"],
    };
    for name in stale {
        match std::fs::remove_file(dir.join(name)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(anyhow::Error::new(e).context(format!("removing a stale {name}")))
            }
            _ => {}
        }
    }
    if let Some(k) = index_map {
        imageio::write_pfm(&dir.join("depth_index.pfm"), &pfm(k))?;
    } else {
        imageio::write_pfm(&dir.join("depth_m.pfm"), &pfm(&out.depth_m))?;
        let mm: Vec<u16> = out
            .depth_m
            .iter()
            .map(|&d| {
                if d.is_finite() && d > 0.0 {
                    (d * 1000.0).round().clamp(1.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect();
        imageio::write_png(
            &dir.join("depth_mm.png"),
            &img(Image::from_u16(w, h, 1, mm))?,
        )?;
    }
    let conf: Vec<u8> = out
        .confidence
        .iter()
        .map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    imageio::write_png(
        &dir.join("confidence.png"),
        &img(Image::from_u8(w, h, 1, conf))?,
    )?;
    imageio::write_png(
        &dir.join("depth_preview.png"),
        &img({
            let (pw, ph, rgb) = match index_map {
                Some(k) => focusd::preview::index_preview(k, w, h),
                None => focusd::preview::depth_preview(&out.depth_m, w, h),
            };
            Image::from_u8(pw, ph, 3, rgb)
        })?,
    )?;
    let bits = if out.bit_depth == 16 { 16 } else { 8 };
    imageio::write_png(
        &dir.join("allfocus.png"),
        &img(Image::from_f32(w, h, out.channels, &out.allfocus, bits))?,
    )?;
    if let Some(points) = points {
        ply::write(&dir.join("cloud.ply"), points)?;
    }
    if write_views {
        if let Some(lf) = &out.lightfield {
            std::fs::create_dir_all(dir.join("views"))?;
            // Where each view sits on the aperture, so `focusd eval` can match views by position
            // (a 9×9 reconstruction's inner 5×5 against the truth's inner 5×5).
            let index = serde_json::json!({
                "views_per_side": lf.views_per_side,
                "offsets_aperture": lf.offsets,
                "weights": lf.weights,
                "files": "views/view_{row}_{col}.png",
            });
            imageio::write_file_atomic(
                &dir.join("views/views.json"),
                &serde_json::to_vec_pretty(&index)?,
            )?;
            for (k, v) in lf.views.iter().enumerate() {
                let (r, c) = lf.grid_position(k);
                let im = img(Image::from_f32(lf.width, lf.height, 1, v, 16))?;
                imageio::write_png(&dir.join(format!("views/view_{r}_{c}.png")), &im)?;
            }
        }
    }
    Ok(())
}

enum TargetsError {
    /// The targets file is unreadable or malformed (exit 2).
    Input(String),
    Other(anyhow::Error),
}

impl From<anyhow::Error> for TargetsError {
    fn from(e: anyhow::Error) -> Self {
        Self::Other(e)
    }
}

/// Fusion (eqs. 14–15 per target): each target's box of the reference frame, back-projected
/// with this reconstruction's depth and all-in-focus colour, becomes `targets/N/cloud.ply`;
/// `targets.json` lists the targets with their depth statistics. Returns the target count.
fn write_targets(
    args: &ReconstructArgs,
    spec: &str,
    out: &reconstruct::Output,
    cam: &fuse::Pinhole,
) -> Result<usize, TargetsError> {
    use focusd::detect::depth_targets::{depth_targets, DepthTargetParams};
    let (w, h) = (out.width, out.height);
    let (source, note, mut targets): (&str, Option<String>, Vec<serde_json::Value>) =
        if spec == "depth" {
            let found = depth_targets(&out.depth_m, w, h, &DepthTargetParams::default())
                .map_err(|e| TargetsError::Other(e.into()))?;
            let t = found
                .into_iter()
                .map(|t| {
                    serde_json::json!({
                        "class": "object",
                        "class_id": null,
                        "class_agnostic": true,
                        "box": t.bbox,
                        "area_px": t.area_px,
                        "background_depth_m": t.background_depth_m,
                    })
                })
                .collect();
            let note = "no detector model configured: class-agnostic targets from the depth map";
            ("depth", Some(note.to_string()), t)
        } else {
            let bytes = std::fs::read(spec)
                .map_err(|e| TargetsError::Input(format!("--targets {spec}: {e}")))?;
            let v: serde_json::Value = serde_json::from_slice(&bytes)
                .map_err(|e| TargetsError::Input(format!("--targets {spec}: {e}")))?;
            let list = v
                .as_array()
                .or_else(|| v.get("targets").and_then(|t| t.as_array()))
                .cloned()
                .ok_or_else(|| {
                    TargetsError::Input(format!(
                        "--targets {spec}: expected an array or an object with `targets`"
                    ))
                })?;
            let source = match v.get("source").and_then(|s| s.as_str()) {
                Some("depth") => "depth",
                _ => "detector",
            };
            let note = v.get("note").and_then(|n| n.as_str()).map(str::to_string);
            (source, note, list)
        };
    if !args.target_classes.is_empty() {
        targets.retain(|t| {
            t.get("class")
                .and_then(|c| c.as_str())
                .is_some_and(|c| args.target_classes.iter().any(|k| k == c))
        });
    }
    let dir = args.out.join("targets");
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    for (n, t) in targets.iter_mut().enumerate() {
        let bbox: [f32; 4] = t
            .get("box")
            .and_then(|b| serde_json::from_value(b.clone()).ok())
            .ok_or_else(|| {
                TargetsError::Input(format!(
                    "--targets {spec}: target {n} has no `box` [x0, y0, x1, y1]"
                ))
            })?;
        let region = fuse::pixel_region(bbox, w, h);
        let points = match region {
            Some(r) => fuse::point_cloud(
                &out.depth_m,
                &out.confidence,
                &out.allfocus,
                out.channels,
                w,
                h,
                cam,
                args.min_confidence,
                Some(r),
            ),
            None => Vec::new(),
        };
        let rel = format!("targets/{n}/cloud.ply");
        let path = args.out.join(&rel);
        std::fs::create_dir_all(path.parent().unwrap_or(&dir))
            .with_context(|| format!("creating {}", dir.display()))?;
        ply::write(&path, &points).with_context(|| format!("writing {}", path.display()))?;
        let stats = region.and_then(|r| fuse::depth_stats(&out.depth_m, w, r));
        if let Some(o) = t.as_object_mut() {
            o.insert("n".into(), n.into());
            o.insert("points".into(), points.len().into());
            o.insert("cloud".into(), rel.into());
            o.insert(
                "depth_m".into(),
                serde_json::to_value(stats).map_err(anyhow::Error::from)?,
            );
        }
    }
    let doc = serde_json::json!({
        "source": source,
        "note": note,
        "class_filter": args.target_classes,
        "targets": targets,
    });
    let text = serde_json::to_string_pretty(&doc).map_err(anyhow::Error::from)?;
    imageio::write_file_atomic(&args.out.join("targets.json"), text.as_bytes())
        .context("writing targets.json")?;
    Ok(targets.len())
}

/// Reconstruct's progress on stderr: on a terminal a bar per stage, redrawn in place (`\r`) and
/// completed at its total when the next stage starts; elsewhere (a file, the journal, a pipe)
/// one plain line per stage, written when it ends.
struct ProgressBar {
    t0: Instant,
    terminal: bool,
    stage: String,
    total: usize,
}

impl ProgressBar {
    fn new(t0: Instant, terminal: bool) -> Self {
        ProgressBar {
            t0,
            terminal,
            stage: String::new(),
            total: 0,
        }
    }

    fn update(&mut self, stage: &str, done: usize, total: usize) {
        if stage != self.stage {
            self.finish();
            self.stage = stage.to_string();
        }
        self.total = total;
        if self.terminal {
            self.draw(done);
        }
    }

    /// End the current stage: its bar drawn full, or its plain line.
    fn finish(&mut self) {
        if self.stage.is_empty() {
            return;
        }
        if self.terminal {
            self.draw(self.total);
            eprintln!();
        } else {
            eprintln!(
                "[{:>6.2}s] {} {}/{}",
                self.t0.elapsed().as_secs_f64(),
                self.stage,
                self.total,
                self.total
            );
        }
        self.stage.clear();
    }

    fn draw(&self, done: usize) {
        let width = 24;
        let filled = (done.min(self.total) * width)
            .checked_div(self.total)
            .unwrap_or(width);
        eprint!(
            "\r[{:>6.2}s] {:<16} [{}{}] {done}/{}",
            self.t0.elapsed().as_secs_f64(),
            self.stage,
            "#".repeat(filled),
            "-".repeat(width - filled),
            self.total
        );
        let _ = std::io::stderr().flush();
    }
}

pub fn run_eval(args: EvalArgs) -> anyhow::Result<ExitCode> {
    // What the reconstruction in OUT wrote (report.json), else which depth file is there.
    let units = std::fs::read(args.out.join("report.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["depth_units"].as_str().map(str::to_owned));
    let relative = match units.as_deref() {
        Some(u) => u == "focus_index",
        None => !args.out.join("depth_m.pfm").exists() && args.out.join("depth_index.pfm").exists(),
    };
    if relative {
        eprintln!(
            "error: {} holds relative depth (depth_index.pfm, an order-only stack): focusd eval \
             scores metric depth; give the stack focus distances to compare with a truth",
            args.out.display()
        );
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    let stack = match Stack::open(&args.truth) {
        Ok(s) => s,
        Err(err) => {
            super::stack::report_invalid(&err);
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    if stack.truth.is_none() {
        eprintln!("error: {} has no [truth] table", args.truth.display());
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    if stack.order_only {
        eprintln!(
            "error: {} is order-only (focus_index): a truth in metres needs the frames' focus \
             distances",
            args.truth.display()
        );
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    if args.bands.len() < 2
        || args.bands.windows(2).any(|e| e[0] >= e[1])
        || args.bands.iter().any(|b| b.is_nan() || *b < 0.0)
    {
        eprintln!(
            "error: --bands needs at least two increasing non-negative edges (m), got {:?}",
            args.bands
        );
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    match focusd::eval::evaluate(&args.out, &stack, &args.bands) {
        Ok(v) => {
            println!("{}", serde_json::to_string_pretty(&v)?);
            Ok(ExitCode::SUCCESS)
        }
        Err(e @ (focusd::eval::EvalError::Mismatch(_) | focusd::eval::EvalError::Image(_))) => {
            eprintln!("error: {e}");
            Ok(ExitCode::from(EXIT_INVALID_INPUT))
        }
        Err(e) => Err(e.into()),
    }
}
