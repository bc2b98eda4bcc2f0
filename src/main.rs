//! The `focusd` binary: parses the command line and dispatches (see `cli/`).

mod cli;

fn main() -> std::process::ExitCode {
    cli::run()
}
