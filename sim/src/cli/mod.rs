//! Command-line parsing and dispatch of `focusd-sim`.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{Parser, Subcommand};

mod render;
mod rig;
mod servo;

/// The simulated focusd rig.
#[derive(Debug, Parser)]
#[command(name = "focusd-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a focus stack with ground truth from a scene file.
    Render(render::RenderArgs),
    /// Run the simulated lens-servo controller on a pseudo-terminal.
    Servo(servo::ServoArgs),
    /// Run the simulated rig: a GigE Vision camera rendering what the simulated lens sees.
    Rig(rig::RigArgs),
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(args) => render::run(args),
        Command::Servo(args) => servo::run(args),
        Command::Rig(args) => rig::run(args),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

/// Set by SIGINT or SIGTERM: the long-running commands stop cleanly (their servo link and
/// camera address are removed) instead of dying where they stand.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

pub(crate) fn install_signal_handlers() -> anyhow::Result<()> {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        let prev = unsafe { libc::signal(sig, on_signal as *const () as libc::sighandler_t) };
        if prev == libc::SIG_ERR {
            anyhow::bail!("cannot install a handler for signal {sig}");
        }
    }
    Ok(())
}

pub(crate) fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// The control channel's lines: stdin, read on a thread of its own so that the command loop
/// also sees signals. It ends at a signal, or at the end of stdin unless `keep_after_eof`
/// (then only a signal ends it).
pub(crate) fn control_lines(keep_after_eof: bool) -> ControlLines {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel::<Option<String>>();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            match line {
                Ok(l) => {
                    if tx.send(Some(l)).is_err() {
                        return;
                    }
                }
                Err(_) => break,
            }
        }
        // End of input; a reader that has gone needs no word of it.
        tx.send(None).ok();
    });
    ControlLines {
        rx,
        keep_after_eof,
        open: true,
    }
}

/// See [`control_lines`].
pub(crate) struct ControlLines {
    rx: std::sync::mpsc::Receiver<Option<String>>,
    keep_after_eof: bool,
    open: bool,
}

impl Iterator for ControlLines {
    type Item = String;

    fn next(&mut self) -> Option<String> {
        use std::sync::mpsc::RecvTimeoutError;
        let tick = std::time::Duration::from_millis(50);
        while !stop_requested() {
            if !self.open {
                std::thread::sleep(tick);
                continue;
            }
            match self.rx.recv_timeout(tick) {
                Ok(Some(line)) => return Some(line),
                Ok(None) | Err(RecvTimeoutError::Disconnected) => {
                    if !self.keep_after_eof {
                        return None;
                    }
                    self.open = false;
                }
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
        None
    }
}
