//! `focusd-sim`: render focus stacks, run a simulated servo or a whole simulated rig.

fn main() -> std::process::ExitCode {
    std::process::ExitCode::SUCCESS
}
