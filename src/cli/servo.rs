//! `focusd servo`: bench tool on the same driver the daemon uses; prints one JSON object.

use std::process::ExitCode;
use std::time::Duration;

use clap::Subcommand;
use focusd::servo::{HomePolicy, ServoConfig, ServoError, ServoHandle, DEFAULT_BAUD};

/// Arguments of `focusd servo`.
#[derive(Debug, clap::Args)]
pub struct ServoArgs {
    /// Serial device of the controller, e.g. /dev/ttyACM0.
    #[arg(long, env = "FOCUSD_SERVO_PORT")]
    port: String,
    /// Line speed (ignored by USB CDC-ACM devices).
    #[arg(long, default_value_t = DEFAULT_BAUD)]
    baud: u32,
    /// Reply timeout per transmission, in milliseconds.
    #[arg(long, default_value_t = 50)]
    reply_timeout_ms: u64,
    /// Transmissions per command before giving up.
    #[arg(long, default_value_t = 6)]
    attempts: u32,
    #[command(subcommand)]
    action: Action,
}

#[derive(Debug, Subcommand)]
enum Action {
    /// Print what the controller reports about itself (firmware, schema hash, axis limits).
    Identify,
    /// Print the controller status (position, moving, homed, faults).
    Status,
    /// Home the axis (moves the lens to the home switch).
    Home,
    /// Move to an absolute position in steps and wait until it is reached.
    Move {
        /// Target lens position in steps (within the controller's soft limits).
        #[arg(allow_negative_numbers = true)]
        position_steps: i32,
        /// Speed cap in steps/s (0 = controller maximum).
        #[arg(long, default_value_t = 0)]
        max_speed: u32,
    },
    /// Stop any motion.
    Stop,
}

pub fn run(args: ServoArgs) -> anyhow::Result<ExitCode> {
    let mut config = ServoConfig::new(args.port.clone());
    config.baud = args.baud;
    config.reply_timeout = Duration::from_millis(args.reply_timeout_ms);
    config.max_attempts = args.attempts;
    // A bench tool never moves the lens unasked.
    config.home_policy = HomePolicy::Manual;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()?;
    let result = rt.block_on(async move {
        let servo = ServoHandle::connect(config).await?;
        let value = match args.action {
            Action::Identify => serde_json::to_value(servo.identify().await?),
            Action::Status => serde_json::to_value(servo.status().await?),
            Action::Home => serde_json::to_value(servo.home().await?),
            Action::Move {
                position_steps,
                max_speed,
            } => serde_json::to_value(servo.move_to_at(position_steps, max_speed).await?),
            Action::Stop => serde_json::to_value(servo.stop().await?),
        };
        let counters = servo.counters();
        servo.shutdown();
        Ok::<_, ServoError>((value, counters))
    });
    match result {
        Ok((value, counters)) => {
            let out = serde_json::json!({ "ok": true, "result": value?, "counters": counters });
            println!("{out}");
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            let out = serde_json::json!({ "ok": false, "error": e.to_string() });
            println!("{out}");
            eprintln!("error: {e}");
            let code = match e {
                ServoError::OutOfRange { .. } | ServoError::Config(_) | ServoError::NotHomed => {
                    super::EXIT_INVALID_INPUT
                }
                _ => 1,
            };
            Ok(ExitCode::from(code))
        }
    }
}
