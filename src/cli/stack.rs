//! `focusd stack check DIR [--registration MODE]` and `focusd stack init DIR`.

use std::path::PathBuf;
use std::process::ExitCode;

use focusd::reconstruct::register::{
    FrameRegistration, RegisterParams, Registration, StackRegistration,
};
use focusd::reconstruct::{register_frames, StackGeometry};
use focusd::stack::init::{self, InitError, InitOptions};
use focusd::stack::{FrameCheck, Stack, StackError, MANIFEST_FILE};

use super::choice::{self, Spacing};
use super::EXIT_INVALID_INPUT;

/// Which way the frames, in name order, sweep the focus (`--sweep`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Sweep {
    /// From the images (see `init::sweep_evidence`); name order as near → far where they do
    /// not tell.
    Auto,
    NearToFar,
    FarToNear,
}

/// Arguments of `focusd stack`.
#[derive(Debug, clap::Args)]
pub struct StackArgs {
    #[command(subcommand)]
    command: StackCommand,
}

#[derive(Debug, clap::Subcommand)]
enum StackCommand {
    /// Validate a stack directory (decoding every frame); print a summary or the errors (exit 2).
    Check {
        /// The stack directory (holding `stack.toml`).
        dir: PathBuf,
        /// Print the validated stack as JSON instead of the summary.
        #[arg(long)]
        json: bool,
        /// Also register the frames by image (as `focusd reconstruct --registration MODE`
        /// would) and print each frame's measured scale, shift and residual.
        #[arg(long, value_enum)]
        registration: Option<choice::Registration>,
    },
    /// Write `stack.toml` for a folder of photos: frames in name order, the camera from EXIF
    /// or the flags, focus distances from --focus-near-m/--focus-far-m or EXIF, else an
    /// order-only stack (relative depth). Says where every value came from.
    Init(InitArgs),
}

/// Arguments of `focusd stack init`.
#[derive(Debug, clap::Args)]
struct InitArgs {
    /// The folder of frames (.png, .jpg, .jpeg, .tif, .tiff; 8- or 16-bit).
    dir: PathBuf,
    /// Write the stack here instead (links to the frames plus stack.toml), e.g. when DIR is
    /// read-only.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Sensor pixel pitch (µm), where EXIF does not give it.
    #[arg(long)]
    pixel_pitch_um: Option<f64>,
    /// Focal length (mm), over EXIF's.
    #[arg(long)]
    focal_length_mm: Option<f64>,
    /// f-number, over EXIF's.
    #[arg(long)]
    f_number: Option<f64>,
    /// Nearest focus of the sweep (m); with --focus-far-m, the frames get distances spread
    /// over the range (see --spacing). Without both: EXIF's, else order-only.
    #[arg(long, requires = "focus_far_m")]
    focus_near_m: Option<f64>,
    /// Farthest focus of the sweep (m).
    #[arg(long, requires = "focus_near_m")]
    focus_far_m: Option<f64>,
    /// How the distances spread over the range.
    #[arg(long, value_enum, default_value_t = Spacing::Dioptres)]
    spacing: Spacing,
    /// Which way the files, in name order, sweep the focus (`auto`: from the images).
    #[arg(long, value_enum, default_value_t = Sweep::Auto)]
    sweep: Sweep,
    /// Leave these names out (exact, or `*` wildcards; repeatable), e.g. a stacker's result.
    #[arg(long)]
    exclude: Vec<String>,
    /// Replace an existing stack.toml.
    #[arg(long)]
    force: bool,
}

pub fn run(args: StackArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        StackCommand::Init(a) => match init_stack(&a) {
            Ok(()) => Ok(ExitCode::SUCCESS),
            Err(InitFailure::Input(msg)) => {
                eprintln!("error: {msg}");
                Ok(ExitCode::from(EXIT_INVALID_INPUT))
            }
            Err(InitFailure::Other(e)) => Err(e),
        },
        StackCommand::Check {
            dir,
            json,
            registration,
        } => match Stack::open_with(&dir, FrameCheck::Decode) {
            Ok(stack) => {
                let reg = match registration {
                    Some(mode) => Some(register(&stack, mode.into())?),
                    None => None,
                };
                if json {
                    let mut v = serde_json::to_value(&stack)?;
                    if let Some(o) = v.as_object_mut() {
                        o.insert("ok".into(), true.into());
                        if let Some(r) = &reg {
                            o.insert("registration".into(), serde_json::to_value(r)?);
                        }
                    }
                    println!("{}", serde_json::to_string_pretty(&v)?);
                } else {
                    print!("{}", stack.summary());
                    if let Some(r) = &reg {
                        print_registration(&stack, r);
                    }
                    println!("ok");
                }
                Ok(ExitCode::SUCCESS)
            }
            Err(err) if json => {
                // `--json` promises JSON on stdout, also for a stack that is not valid.
                let v = serde_json::json!({
                    "ok": false,
                    "dir": dir,
                    "error": err.to_string(),
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
                Ok(ExitCode::from(EXIT_INVALID_INPUT))
            }
            Err(err) => {
                report_invalid(&err);
                Ok(ExitCode::from(EXIT_INVALID_INPUT))
            }
        },
    }
}

/// Why `stack init` wrote nothing: the user's input (exit 2), or the machine.
enum InitFailure {
    Input(String),
    Other(anyhow::Error),
}

impl From<InitError> for InitFailure {
    fn from(e: InitError) -> Self {
        match e {
            InitError::Io { .. } => InitFailure::Other(e.into()),
            e => InitFailure::Input(init_error_words(&e)),
        }
    }
}

/// The flag that gives a `camera.*` field (`pixel_pitch_um` → `--pixel-pitch-um`).
fn field_flag(field: &str) -> String {
    format!("--{}", field.replace('_', "-"))
}

/// The library's error in the command line's words (its flags).
fn init_error_words(e: &InitError) -> String {
    match e {
        InitError::Missing(fields) => {
            let flags: Vec<String> = fields.iter().map(|f| field_flag(f)).collect();
            format!("{e} ({})", flags.join(", "))
        }
        InitError::FocusRange { near_m, far_m } => {
            format!("--focus-near-m {near_m} and --focus-far-m {far_m}: need 0 < near < far")
        }
        other => other.to_string(),
    }
}

impl From<StackError> for InitFailure {
    fn from(e: StackError) -> Self {
        match e {
            StackError::Invalid { .. } | StackError::Parse { .. } | StackError::Image(_) => {
                InitFailure::Input(e.to_string())
            }
            StackError::Io { .. } => InitFailure::Other(e.into()),
        }
    }
}

fn other(e: impl Into<anyhow::Error>) -> InitFailure {
    InitFailure::Other(e.into())
}

fn init_stack(a: &InitArgs) -> Result<(), InitFailure> {
    let files = init::list_frames(&a.dir, &a.exclude)?;
    // `--out` naming DIR itself (or the same folder through a link) is no `--out` at all: its
    // frames must never be replaced by links.
    let same_dir = match &a.out {
        Some(o) => match (std::fs::canonicalize(o), std::fs::canonicalize(&a.dir)) {
            (Ok(x), Ok(y)) => x == y,
            _ => false,
        },
        None => true,
    };
    let out = match &a.out {
        Some(o) if !same_dir => o.clone(),
        _ => a.dir.clone(),
    };
    let manifest_path = out.join(MANIFEST_FILE);
    if manifest_path.exists() && !a.force {
        return Err(InitFailure::Input(format!(
            "{} exists: pass --force to replace it",
            manifest_path.display()
        )));
    }
    let (w, h) = image::image_dimensions(a.dir.join(&files[0]))
        .map_err(|e| InitFailure::Input(format!("{}: {e}", a.dir.join(&files[0]).display())))?;
    let (w, h) = (w as usize, h as usize);
    let exif: Vec<_> = files
        .iter()
        .map(|f| init::read_exif(&a.dir.join(f), w, h))
        .collect();
    let opts = InitOptions {
        pixel_pitch_um: a.pixel_pitch_um,
        focal_length_mm: a.focal_length_mm,
        f_number: a.f_number,
        focus_m: a.focus_near_m.zip(a.focus_far_m).map(|(n, f)| [n, f]),
        spacing: Some(a.spacing.into()),
        exclude: a.exclude.clone(),
    };
    let size = (w, h);
    let far_to_near = a.sweep == Sweep::FarToNear;
    // Every frame checked (sizes, formats, readability) together with the camera fields and
    // the focus range: every problem at once, all against DIR (nothing is written yet).
    let mut missing = Vec::new();
    let mut draft = match init::draft(&files, size, &exif, &opts, far_to_near) {
        Ok(d) => Some(d),
        Err(InitError::Missing(m)) => {
            missing = m
                .iter()
                .map(|f| format!("camera.{f} is not in the EXIF: give {}", field_flag(f)))
                .collect();
            let placeholders = InitOptions {
                pixel_pitch_um: Some(opts.pixel_pitch_um.unwrap_or(1.0)),
                focal_length_mm: Some(opts.focal_length_mm.unwrap_or(1.0)),
                f_number: Some(opts.f_number.unwrap_or(1.0)),
                ..opts.clone()
            };
            match init::draft(&files, size, &exif, &placeholders, far_to_near) {
                Ok(d) => Some(d),
                Err(e) => {
                    missing.push(init_error_words(&e));
                    None
                }
            }
        }
        Err(e) => {
            missing.push(init_error_words(&e));
            None
        }
    };
    let problems = match &draft {
        Some(d) => match Stack::from_manifest(&a.dir, &d.manifest, FrameCheck::Headers) {
            Ok(_) => Vec::new(),
            Err(problems) => problems.iter().map(|p| p.to_string()).collect(),
        },
        None => Vec::new(),
    };
    if !missing.is_empty() || !problems.is_empty() {
        let mut msg = format!("{}: cannot write a stack:", a.dir.display());
        for m in missing.iter().chain(&problems) {
            msg.push_str(&format!("\n  - {m}"));
        }
        if problems.iter().any(|p| p.contains("expected")) {
            msg.push_str("\n  (a file that is not a frame can be left out with --exclude NAME)");
        }
        return Err(InitFailure::Input(msg));
    }
    let Some(mut draft) = draft.take() else {
        return Err(InitFailure::Input("no manifest could be drafted".into()));
    };
    let metric_from_exif =
        draft.manifest.frames[0].focus_distance_m.is_some() && opts.focus_m.is_none();
    if metric_from_exif && a.sweep != Sweep::Auto {
        draft
            .provenance
            .push("--sweep is not used: every frame's EXIF gives its own focus distance".into());
    }
    if a.sweep == Sweep::Auto && !metric_from_exif {
        let (floor, breathing) = sweep_from_images(&a.dir, &files, size, &exif, &opts)?;
        // A camera that moves on a rail (metres spacing) magnifies the other way; a frame
        // stored rotated (EXIF orientation) turns the floor cue's rows.
        let breathing = breathing.filter(|_| a.spacing != Spacing::Metres);
        let upright = exif.iter().all(|e| e.orientation.is_none_or(|o| o == 1));
        let floor_dir = floor.near_to_far.filter(|_| upright);
        let words = |v: Option<bool>| match v {
            Some(true) => "near → far",
            Some(false) => "far → near",
            None => "undecided",
        };
        // Both cues are priors (see their docs): one decisive and the other not against it
        // decides; a conflict leaves name order as near → far.
        let decided = match (floor_dir, breathing) {
            (Some(a), Some(b)) if a != b => None,
            (Some(a), _) | (None, Some(a)) => Some(a),
            (None, None) => None,
        };
        draft = init::draft(&files, size, &exif, &opts, decided == Some(false))?;
        draft.provenance.push(format!(
            "sweep direction from the images: {} (floor cue: the sharpest frame's index changes \
             by {:+.2} from the bottom row to the top, correlation {:+.2}, a nearer floor at the \
             bottom of the view -> {}{}; breathing cue: magnification against file order -> \
             {}{}); pass --sweep if wrong",
            match decided {
                Some(v) => words(Some(v)).to_string(),
                None => "not told, name order taken as near → far".to_string(),
            },
            floor.index_rise_bottom_to_top,
            floor.correlation,
            words(floor_dir),
            if upright {
                ""
            } else {
                ", not used: frames stored rotated (EXIF orientation)"
            },
            words(breathing),
            if a.spacing == Spacing::Metres {
                ", not used: a rail (--spacing metres) magnifies the other way"
            } else {
                ""
            },
        ));
    }
    if out != a.dir {
        link_frames(&a.dir, &out, &files)?;
    }
    let text = draft.to_toml();
    focusd::imageio::write_file_atomic(&manifest_path, text.as_bytes()).map_err(other)?;
    let stack = Stack::open(&out)?;
    for line in &draft.provenance {
        println!("{line}");
    }
    if stack.order_only {
        println!("(give --focus-near-m and --focus-far-m for metric depth)");
    }
    print!("{}", stack.summary());
    println!("wrote {}", manifest_path.display());
    Ok(())
}

/// Link each frame of `src` into `out` (created); an existing link of that name is replaced,
/// anything else of that name is an error (never removed).
fn link_frames(
    src: &std::path::Path,
    out: &std::path::Path,
    files: &[String],
) -> Result<(), InitFailure> {
    std::fs::create_dir_all(out).map_err(other)?;
    let src = std::fs::canonicalize(src).map_err(other)?;
    for f in files {
        let link = out.join(f);
        match std::fs::symlink_metadata(&link) {
            Ok(m) if m.file_type().is_symlink() => std::fs::remove_file(&link).map_err(other)?,
            Ok(_) => {
                return Err(InitFailure::Input(format!(
                    "{} exists and is not a link: stack init does not replace files in --out",
                    link.display()
                )))
            }
            Err(_) => {}
        }
        std::os::unix::fs::symlink(src.join(f), &link).map_err(other)?;
    }
    Ok(())
}

/// Reconstruct the stack as order-only, files near → far in name order, and read the
/// direction off the relative depth ([`init::sweep_evidence`]) and off the magnification that
/// registration measured ([`init::breathing_evidence`]; frames it left at the optics count as
/// unmeasured).
fn sweep_from_images(
    dir: &std::path::Path,
    files: &[String],
    size: (usize, usize),
    exif: &[init::ExifFields],
    opts: &InitOptions,
) -> Result<(init::SweepEvidence, Option<bool>), InitFailure> {
    let order = InitOptions {
        focus_m: None,
        ..opts.clone()
    };
    let mut draft = init::draft(files, size, exif, &order, false)?;
    // EXIF distances would make it metric: force order-only for this look.
    for (i, f) in draft.manifest.frames.iter_mut().enumerate() {
        f.focus_distance_m = None;
        f.focus_index = Some(i as f64);
    }
    let stack =
        Stack::from_manifest(dir, &draft.manifest, FrameCheck::Headers).map_err(|problems| {
            StackError::Invalid {
                path: dir.join(MANIFEST_FILE),
                problems,
            }
        })?;
    let src = focusd::reconstruct::StackSource::new(&stack).map_err(other)?;
    let params = focusd::reconstruct::Params::default();
    let o = focusd::reconstruct::reconstruct(&src, &params, &mut |_, _, _| {}).map_err(other)?;
    let index = src
        .geometry
        .focus_index_map(&o.depth_m)
        .ok_or_else(|| other(anyhow::anyhow!("order-only stack without an index map")))?;
    let floor = init::sweep_evidence(&index, &o.confidence, o.width, o.height, files.len());
    // Registration's frames are near → far in the stack, which is name order here.
    let scales: Vec<f64> = o
        .registration
        .as_ref()
        .map(|r| {
            r.frames
                .iter()
                .map(|f| match f.source {
                    "image" | "reference" => f.scale,
                    _ => f64::NAN,
                })
                .collect()
        })
        .unwrap_or_default();
    Ok((floor, init::breathing_evidence(&scales)))
}

/// Register a validated stack's frames by image.
fn register(stack: &Stack, mode: Registration) -> anyhow::Result<StackRegistration> {
    let g = StackGeometry::from_stack(stack)?;
    let frames = (0..stack.frames.len())
        .map(|i| stack.load_frame(i))
        .collect::<Result<Vec<_>, _>>()?;
    let params = RegisterParams {
        mode,
        ..RegisterParams::default()
    };
    let (_, reg) = register_frames(&g, &frames, &params);
    Ok(reg.unwrap_or_else(|| StackRegistration {
        mode,
        frames: g.warps().iter().map(FrameRegistration::optics).collect(),
    }))
}

/// One line per frame: the optics' scale against the measured one, the shift, the residual.
fn print_registration(stack: &Stack, r: &StackRegistration) {
    println!("registration ({:?}):", r.mode);
    println!("  frame  optics scale  scale     shift px          residual (optics)  ±px    source");
    for (i, (f, fr)) in r.frames.iter().zip(&stack.frames).enumerate() {
        println!(
            "  {i:>5}  {:>12.5}  {:>8.5}  {:>+7.2} {:>+7.2}  {:>8.4} ({:>6.4})  {:>5.3}  {}{}  {}",
            f.optics_scale,
            f.scale,
            f.shift_px[0],
            f.shift_px[1],
            f.residual,
            f.residual_optics,
            f.uncertainty_px,
            f.source,
            f.note
                .as_deref()
                .map(|n| format!(": {n}"))
                .unwrap_or_default(),
            fr.path.file_name().and_then(|n| n.to_str()).unwrap_or(""),
        );
    }
}

/// Print a stack error for the user (the caller exits with status 2).
pub fn report_invalid(err: &StackError) {
    eprintln!("error: {err}");
}
