//! `focusd reconstruct DIR --out OUT` and `focusd eval OUT --truth DIR`.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use focusd::products::{self, ReconstructJob, TargetsSource};
use focusd::reconstruct::{self, Params};
use focusd::stack::Stack;

use super::choice::{FocusMeasure, Method, Output, PeakFit, Registration};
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
    #[arg(long, value_enum, default_value_t = defaults().method.into())]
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
    #[arg(long, value_enum, default_value_t = defaults().direct.measure.into())]
    pub focus_measure: FocusMeasure,
    /// A coarser focus measure run beside it, at half resolution; where its peak is the more
    /// prominent (confidence × --coarse-gain), its depth is taken (the fine measure itself: off).
    #[arg(long, value_enum,
          default_value_t = defaults().direct.coarse_measure.map_or(FocusMeasure::BandEnergy, Into::into))]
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
    #[arg(long, value_enum, default_value_t = defaults().direct.peak_fit.into())]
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
    /// Passes of the surface fill: a wide, depth-guided smoothing that weakly confident
    /// pixels take (0: off)
    #[arg(long, default_value_t = defaults().direct.surface_passes)]
    pub surface_passes: usize,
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
    #[arg(long, default_value_t = ReconstructJob::default().min_confidence)]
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
    /// Products to write (comma-separated; confidence.png and report.json always are).
    #[arg(long, value_enum, value_delimiter = ',',
          default_values_t = [Output::Depth, Output::Allfocus, Output::Cloud, Output::Targets])]
    pub outputs: Vec<Output>,
    /// Order-only stacks (focus_index, no distances): also write cloud.ply in relative units
    /// (z = focus index − the nearest frame's + 1, x and y back-projected through the pinhole at
    /// that z; the shape is not metric, hence off unless asked for).
    #[arg(long)]
    pub relative_cloud: bool,
    /// The whole job from a JSON file (`ReconstructJob`: `params`, `min_confidence`, `targets`,
    /// `target_classes`, `outputs`, …; absent fields take the defaults), in place of the flags
    /// above. The daemon runs its captures this way.
    #[arg(long, conflicts_with_all = JOB_FLAGS)]
    pub job: Option<PathBuf>,
    /// Progress on stderr for people (`text`), or as JSON lines on stdout (`json`: one
    /// `{"event": "progress", "stage", "done", "total"}` per step, then `{"event": "done", …}`
    /// or `{"event": "error", "input", "message"}`), for a supervising process.
    #[arg(long, value_enum, default_value_t = ProgressFormat::Text)]
    pub progress: ProgressFormat,
}

/// The flags that `--job` replaces.
const JOB_FLAGS: [&str; 31] = [
    "method",
    "views",
    "iterations",
    "roi",
    "view_spacing",
    "focus_measure",
    "coarse_measure",
    "no_coarse",
    "coarse_gain",
    "window_radius",
    "peak_fit",
    "no_regularise",
    "sigma_spatial",
    "sigma_range",
    "confidence_power",
    "robust_passes",
    "surface_passes",
    "allfocus_confidence",
    "relaxation",
    "sine_window",
    "block_radius",
    "match_highpass_radius",
    "tv_beta",
    "tv_iterations",
    "nlmeans_h",
    "registration",
    "min_confidence",
    "write_views",
    "targets",
    "target_classes",
    "relative_cloud",
];

/// `--progress`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressFormat {
    Text,
    Json,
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
    /// Another tool's all-in-focus image of the same frames (PNG, TIFF, JPEG; e.g. enfuse's) to
    /// score against the same truth, reported in `allfocus.compared`. Repeatable.
    #[arg(long = "compare-allfocus", value_name = "IMAGE")]
    pub compare_allfocus: Vec<PathBuf>,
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
        "registration: {} frames by image, {} agree with the optics (kept), {} took the \
         breathing the other frames measured, {} fell back to the optics; scale off the \
         optics' by up to {:+.3} %, shifts up to {max_shift:.2} px",
        count("image"),
        count("optics_agrees"),
        count("breathing"),
        count("optics"),
        100.0 * worst,
    );
    for (i, f) in r.frames.iter().enumerate() {
        if let (Some(note), "optics") = (&f.note, f.source) {
            eprintln!("warning: frame {i}: registration by image not used ({note}); the optics' scale is used");
        }
    }
}

/// The job the flags describe.
fn job_from_args(args: &ReconstructArgs) -> ReconstructJob {
    let mut params = Params {
        method: args.method.into(),
        roi: args.roi,
        ..Params::default()
    };
    let d = &mut params.direct;
    d.measure = args.focus_measure.into();
    d.window_radius = args.window_radius;
    d.coarse_measure = (!args.no_coarse).then_some(args.coarse_measure.into());
    d.coarse_gain = args.coarse_gain;
    d.peak_fit = args.peak_fit.into();
    d.regularise = !args.no_regularise;
    d.sigma_spatial_px = args.sigma_spatial;
    d.sigma_range = args.sigma_range;
    d.confidence_power = args.confidence_power;
    d.robust_passes = args.robust_passes;
    d.surface_passes = args.surface_passes;
    d.allfocus_confidence = match args.allfocus_confidence[..] {
        [lo, hi] => [lo, hi],
        // Not a pair: validation refuses it, naming the flag.
        _ => [f32::NAN, f32::NAN],
    };
    let lf = &mut params.lightfield;
    lf.views_per_side = args.views;
    lf.iterations = args.iterations;
    lf.view_spacing = args.view_spacing;
    lf.relaxation = args.relaxation;
    lf.sine_window = args.sine_window;
    params.disparity.block_radius = args.block_radius;
    params.disparity.highpass_radius = args.match_highpass_radius;
    params.disparity.beta = args.tv_beta;
    params.disparity.tv_iterations = args.tv_iterations;
    params.nlmeans.h_factor = args.nlmeans_h;
    params.registration.mode = args.registration.into();
    ReconstructJob {
        params,
        min_confidence: args.min_confidence,
        targets: args.targets.as_ref().map(|t| match t.as_str() {
            "depth" => TargetsSource::Depth,
            path => TargetsSource::File(path.into()),
        }),
        target_classes: args.target_classes.clone(),
        outputs: args.outputs.iter().map(|&o| o.into()).collect(),
        relative_cloud: args.relative_cloud,
        write_views: args.write_views,
    }
}

/// The flag a job field comes from, for messages.
fn flag_for(field: &str) -> Option<&'static str> {
    Some(match field {
        "params.lightfield.views_per_side" => "--views",
        "params.lightfield.iterations" => "--iterations",
        "params.lightfield.view_spacing" => "--view-spacing",
        "params.lightfield.relaxation" => "--relaxation",
        "params.direct.window_radius" => "--window-radius",
        "params.direct.coarse_gain" => "--coarse-gain",
        "params.direct.confidence_power" => "--confidence-power",
        "params.direct.sigma_spatial_px" => "--sigma-spatial",
        "params.direct.sigma_range" => "--sigma-range",
        "params.direct.allfocus_confidence" => "--allfocus-confidence",
        "params.direct.robust_passes" => "--robust-passes",
        "params.direct.surface_passes" => "--surface-passes",
        "params.disparity.block_radius" => "--block-radius",
        "params.disparity.beta" => "--tv-beta",
        "params.nlmeans.h_factor" => "--nlmeans-h",
        "params.roi" => "--roi",
        "min_confidence" => "--min-confidence",
        "target_classes" => "--target-classes",
        _ => return None,
    })
}

/// Progress and the outcome, for people or for a supervising process.
enum Reporter {
    Text(ProgressBar),
    Json,
}

impl Reporter {
    fn progress(&mut self, stage: &str, done: usize, total: usize) {
        match self {
            Reporter::Text(bar) => bar.update(stage, done, total),
            Reporter::Json => json_line(&serde_json::json!({
                "event": "progress", "stage": stage, "done": done, "total": total,
            })),
        }
    }

    /// A failure that the caller returns as an error (printed once, by `cli::finish`): the
    /// bar is closed; a JSON reader gets it as an `error` event too.
    fn failed(&mut self, input: bool, message: &str) {
        match self {
            Reporter::Text(bar) => bar.finish(),
            Reporter::Json => self.error(input, message),
        }
    }

    /// A refusal or failure: said once, on stderr (text) or as the last JSON line.
    fn error(&mut self, input: bool, message: &str) {
        match self {
            Reporter::Text(bar) => {
                bar.finish();
                eprintln!("error: {message}");
            }
            Reporter::Json => json_line(&serde_json::json!({
                "event": "error", "input": input, "message": message,
            })),
        }
    }
}

fn json_line(v: &serde_json::Value) {
    let mut out = std::io::stdout().lock();
    // A supervisor that stopped reading has gone; the products are still written.
    if writeln!(out, "{v}").and_then(|()| out.flush()).is_err() {
        tracing::debug!("progress reader gone");
    }
}

pub fn run(args: ReconstructArgs) -> anyhow::Result<ExitCode> {
    let t0 = Instant::now();
    // A one-shot process: what it frees goes back to the system when it exits.
    focusd::memory::reuse_freed_buffers();
    let mut reporter = match args.progress {
        ProgressFormat::Json => Reporter::Json,
        ProgressFormat::Text => Reporter::Text(ProgressBar::new(
            t0,
            std::io::IsTerminal::is_terminal(&std::io::stderr()),
        )),
    };
    let invalid = |reporter: &mut Reporter, message: &str| {
        reporter.error(true, message);
        Ok(ExitCode::from(EXIT_INVALID_INPUT))
    };
    let stack = match Stack::open(&args.dir) {
        Ok(s) => s,
        Err(err) => {
            if args.progress == ProgressFormat::Text {
                super::stack::report_invalid(&err);
                return Ok(ExitCode::from(EXIT_INVALID_INPUT));
            }
            return invalid(&mut reporter, &err.to_string());
        }
    };
    let job = match &args.job {
        None => job_from_args(&args),
        Some(path) => {
            let parsed = std::fs::read(path)
                .map_err(|e| e.to_string())
                .and_then(|b| serde_json::from_slice(&b).map_err(|e| e.to_string()));
            match parsed {
                Ok(job) => job,
                Err(e) => return invalid(&mut reporter, &format!("--job {}: {e}", path.display())),
            }
        }
    };
    if let Err(e) = job.validate() {
        let name = match (&args.job, flag_for(&e.field)) {
            (None, Some(flag)) => flag.to_string(),
            (_, _) => e.field.clone(),
        };
        return invalid(&mut reporter, &format!("{name} {}", e.problem));
    }
    let mut progress =
        |stage: &str, done: usize, total: usize| reporter.progress(stage, done, total);
    let result = products::run(&stack, &job, &mut progress);
    let mut products = match result {
        Ok(p) => p,
        Err(e) if e.is_input() => return invalid(&mut reporter, &e.to_string()),
        Err(e) => {
            reporter.failed(false, &format!("reconstruction failed: {e}"));
            return Err(e).context("reconstruction failed");
        }
    };
    if let Reporter::Text(bar) = &mut reporter {
        bar.finish();
    }
    if let Some(r) = &products.output.registration {
        print_registration(r);
    }
    if let Err(e) = products.write(&args.out) {
        reporter.failed(e.is_input(), &e.to_string());
        return Err(e).context(format!("writing {}", args.out.display()));
    }
    let points = products.cloud.as_ref().map_or(0, Vec::len);
    let targets = products.targets.as_ref().map(|(d, _)| d.targets.len());
    match reporter {
        Reporter::Json => json_line(&serde_json::json!({
            "event": "done", "points": points, "targets": targets,
            "wall_s": t0.elapsed().as_secs_f64(),
        })),
        Reporter::Text(_) => eprintln!(
            "wrote {} ({points} points, {:.3} s)",
            args.out.display(),
            t0.elapsed().as_secs_f64()
        ),
    }
    Ok(ExitCode::SUCCESS)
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
        // Progress that cannot be drawn is not worth failing the reconstruction for.
        std::io::stderr().flush().ok();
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
    match focusd::eval::evaluate(&args.out, &stack, &args.bands, &args.compare_allfocus) {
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
