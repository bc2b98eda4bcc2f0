//! `focusd-sim`: render focus stacks, run a simulated servo controller or a whole simulated rig.

mod cli;

fn main() -> std::process::ExitCode {
    cli::run()
}
