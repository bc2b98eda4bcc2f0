//! `focusd stack check DIR [--registration MODE]`.

use std::path::PathBuf;
use std::process::ExitCode;

use focusd::reconstruct::register::{
    FrameRegistration, RegisterParams, Registration, StackRegistration,
};
use focusd::reconstruct::{register_frames, StackGeometry};
use focusd::stack::{FrameCheck, Stack, StackError};

use super::EXIT_INVALID_INPUT;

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
        registration: Option<Registration>,
    },
}

pub fn run(args: StackArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        StackCommand::Check {
            dir,
            json,
            registration,
        } => match Stack::open_with(&dir, FrameCheck::Decode) {
            Ok(stack) => {
                let reg = match registration {
                    Some(mode) => Some(register(&stack, mode)?),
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
