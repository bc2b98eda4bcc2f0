//! `focusd-sim servo --link PATH`: the simulated lens-servo controller on a pty.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use focusd_sim::servo::{
    AxisConfig, Faults, FirmwareInfo, SimServo, SimServoConfig, SimServoHandle,
};

const CONTROL_HELP: &str = "\
Run-time control: one command per line on stdin, one JSON line back on stdout:
  ber P            bit-error rate on the line (both directions), e.g. ber 1e-3
  drop P           probability a frame is lost (both directions), e.g. drop 0.01
  delay MS         extra latency before every reply/event
  stall STEPS|off  jam the lens when it reaches STEPS (homed coordinates)
  reset            reset the controller (forgets homing; the lens stays put)
  disconnect MS    close the pty, remove the link, reopen after MS milliseconds
  garbage N        send N random bytes to the host
  status | counters | faults   print the simulator state
  quit             exit (as do SIGINT, SIGTERM and end of stdin)";

/// Arguments of `focusd-sim servo`.
#[derive(Debug, clap::Args)]
#[command(after_help = CONTROL_HELP)]
pub struct ServoArgs {
    /// Path at which the pty slave is published (a symlink), e.g. /tmp/focusd-servo.
    #[arg(long)]
    link: PathBuf,
    /// Bit-error rate on the line (probability per bit, both directions).
    #[arg(long, default_value_t = 0.0)]
    ber: f64,
    /// Probability that a frame is dropped (both directions).
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Extra delay before every frame the controller sends, in milliseconds.
    #[arg(long, default_value_t = 0)]
    reply_delay_ms: u64,
    /// Jam the lens when it reaches this position (homed coordinates, steps).
    #[arg(long, allow_negative_numbers = true)]
    stall_at: Option<i32>,
    /// Seed for fault injection and boot ids.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Physical lens position at power-on (steps from the home switch).
    #[arg(long, default_value_t = 3000.0, allow_negative_numbers = true)]
    initial_position: f64,
    /// Maximum speed in steps/s.
    #[arg(long, default_value_t = 8000)]
    max_speed: u32,
    /// Acceleration in steps/s².
    #[arg(long, default_value_t = 40_000)]
    acceleration: u32,
    /// Homing speed in steps/s.
    #[arg(long, default_value_t = 4000)]
    homing_speed: u32,
    /// Settle time after each motion, in milliseconds.
    #[arg(long, default_value_t = 20)]
    settle_ms: u16,
    /// Mechanical backlash in steps (the firmware compensates the same amount).
    #[arg(long, default_value_t = 12.0)]
    backlash: f64,
    /// Upper soft limit in steps (the lower one is 0, at the home switch).
    #[arg(long, default_value_t = 12_000)]
    max_position: i32,
    /// Report this schema hash (hex) instead of the real one, emulating a firmware built from
    /// another message table.
    #[arg(long, value_parser = parse_hex_u32)]
    schema_hash: Option<u32>,
    /// Keep running when stdin closes (stop with SIGINT/SIGTERM only).
    #[arg(long)]
    ignore_stdin: bool,
}

fn parse_hex_u32(s: &str) -> Result<u32, String> {
    u32::from_str_radix(s.trim_start_matches("0x"), 16).map_err(|e| format!("{s}: {e}"))
}

pub fn run(args: ServoArgs) -> anyhow::Result<ExitCode> {
    let mut config = SimServoConfig::new(args.link.clone());
    config.axis = AxisConfig {
        max_position_steps: args.max_position,
        max_speed_steps_per_s: args.max_speed,
        acceleration_steps_per_s2: args.acceleration,
        homing_speed_steps_per_s: args.homing_speed,
        settle_time_ms: args.settle_ms,
        backlash_steps: args.backlash,
        backlash_compensation_steps: args.backlash,
        initial_lens_position_steps: args.initial_position,
        ..AxisConfig::default()
    };
    if let Some(h) = args.schema_hash {
        config.firmware = FirmwareInfo {
            schema_hash: h,
            ..FirmwareInfo::default()
        };
    }
    config.faults = Faults {
        bit_error_rate: args.ber,
        drop_rate: args.drop_rate,
        reply_delay: Duration::from_millis(args.reply_delay_ms),
        stall_at_steps: args.stall_at,
    };
    config.seed = args.seed;
    super::install_signal_handlers()?;
    let sim = SimServo::start(config).context("starting the simulated servo")?;
    let ready = serde_json::json!({
        "event": "ready",
        "link": args.link,
        "slave": sim.slave_path(),
    });
    println!("{ready}");

    for line in super::control_lines(args.ignore_stdin) {
        let (reply, quit) = control(&sim.handle(), line.trim());
        println!("{reply}");
        if quit {
            break;
        }
    }
    let counters = sim.counters();
    sim.stop();
    println!(
        "{}",
        serde_json::json!({ "event": "stopped", "counters": counters })
    );
    Ok(ExitCode::SUCCESS)
}

/// Executes one control line; returns the JSON reply and whether to quit.
fn control(sim: &SimServoHandle, line: &str) -> (serde_json::Value, bool) {
    let mut words = line.split_whitespace();
    let cmd = words.next().unwrap_or("");
    let arg = words.next();
    let ok = |v: serde_json::Value| (serde_json::json!({ "ok": true, "result": v }), false);
    let err = |e: String| (serde_json::json!({ "ok": false, "error": e }), false);
    let num = |what: &str| -> Result<f64, String> {
        arg.ok_or_else(|| format!("{cmd} needs {what}"))?
            .parse::<f64>()
            .map_err(|e| format!("{cmd}: {e}"))
    };
    let result: Result<serde_json::Value, String> = (|| {
        Ok(match cmd {
            "" => serde_json::Value::Null,
            "quit" | "exit" => return Err("quit".into()),
            "ber" => {
                let p = num("a probability")?;
                sim.update_faults(|f| f.bit_error_rate = p)
                    .map_err(|e| e.to_string())?;
                serde_json::to_value(sim.faults()).map_err(|e| e.to_string())?
            }
            "drop" => {
                let p = num("a probability")?;
                sim.update_faults(|f| f.drop_rate = p)
                    .map_err(|e| e.to_string())?;
                serde_json::to_value(sim.faults()).map_err(|e| e.to_string())?
            }
            "delay" => {
                let ms = num("milliseconds")?;
                let d = Duration::try_from_secs_f64(ms / 1000.0).map_err(|e| e.to_string())?;
                sim.update_faults(|f| f.reply_delay = d)
                    .map_err(|e| e.to_string())?;
                serde_json::to_value(sim.faults()).map_err(|e| e.to_string())?
            }
            "stall" => {
                let at = match arg {
                    Some("off") | Some("none") => None,
                    Some(s) => Some(s.parse::<i32>().map_err(|e| format!("stall: {e}"))?),
                    None => return Err("stall needs STEPS or off".into()),
                };
                sim.update_faults(|f| f.stall_at_steps = at)
                    .map_err(|e| e.to_string())?;
                serde_json::to_value(sim.faults()).map_err(|e| e.to_string())?
            }
            "reset" => {
                sim.reset().map_err(|e| e.to_string())?;
                serde_json::json!("reset")
            }
            "disconnect" => {
                let ms = num("milliseconds")?;
                let d = Duration::try_from_secs_f64(ms / 1000.0).map_err(|e| e.to_string())?;
                sim.disconnect(d).map_err(|e| e.to_string())?;
                serde_json::json!({ "down_ms": ms })
            }
            "garbage" => {
                let n = num("a byte count")? as usize;
                let bytes: Vec<u8> = (0..n.min(1 << 20)).map(|_| rand::random()).collect();
                sim.inject_bytes(bytes).map_err(|e| e.to_string())?;
                serde_json::json!({ "bytes": n })
            }
            "status" => serde_json::to_value(sim.snapshot()).map_err(|e| e.to_string())?,
            "counters" => serde_json::to_value(sim.counters()).map_err(|e| e.to_string())?,
            "faults" => serde_json::to_value(sim.faults()).map_err(|e| e.to_string())?,
            other => return Err(format!("unknown command {other:?}; see --help")),
        })
    })();
    match result {
        Ok(v) => ok(v),
        Err(e) if e == "quit" => (serde_json::json!({ "ok": true, "result": "quit" }), true),
        Err(e) => err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_lines_change_faults_and_report_state() {
        let dir = tempfile::tempdir().unwrap();
        let sim = SimServo::start(SimServoConfig::new(dir.path().join("tty"))).unwrap();
        let h = sim.handle();
        let (r, quit) = control(&h, "ber 1e-3");
        assert_eq!((r["ok"].as_bool(), quit), (Some(true), false));
        assert_eq!(h.faults().bit_error_rate, 1e-3);
        control(&h, "drop 0.25");
        control(&h, "delay 40");
        control(&h, "stall 500");
        let f = h.faults();
        assert_eq!(f.drop_rate, 0.25);
        assert_eq!(f.reply_delay, Duration::from_millis(40));
        assert_eq!(f.stall_at_steps, Some(500));
        control(&h, "stall off");
        assert_eq!(h.faults().stall_at_steps, None);
        let (r, _) = control(&h, "status");
        assert_eq!(r["result"]["homed"], false);
        assert_eq!(r["result"]["lens_position_steps"], 3000.0);
        let boot = h.snapshot().boot_id;
        control(&h, "reset");
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while h.snapshot().boot_id == boot {
            assert!(std::time::Instant::now() < deadline, "reset not applied");
            std::thread::sleep(Duration::from_millis(5));
        }
        control(&h, "disconnect 50");
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while h.counters().disconnects == 0 || h.slave_path().is_none() {
            assert!(
                std::time::Instant::now() < deadline,
                "no disconnect/reconnect"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        let (r, _) = control(&h, "counters");
        assert_eq!(r["result"]["resets"], 1);
        let (r, _) = control(&h, "quit");
        assert_eq!(r["result"], "quit");
        assert!(control(&h, "quit").1);
    }

    #[test]
    fn bad_control_lines_are_errors_not_panics() {
        let dir = tempfile::tempdir().unwrap();
        let sim = SimServo::start(SimServoConfig::new(dir.path().join("tty"))).unwrap();
        let h = sim.handle();
        for line in [
            "ber",
            "ber x",
            "ber 2",
            "drop -1",
            "delay -5",
            "stall",
            "stall x",
            "frobnicate",
        ] {
            let (r, quit) = control(&h, line);
            assert_eq!(r["ok"], false, "{line} should fail: {r}");
            assert!(!quit);
        }
        assert_eq!(h.faults(), Faults::default());
        assert_eq!(control(&h, "").0["ok"], true);
    }

    #[test]
    fn hex_schema_hash_parses() {
        assert_eq!(parse_hex_u32("0xDEADBEEF"), Ok(0xDEAD_BEEF));
        assert_eq!(parse_hex_u32("10"), Ok(16));
        assert!(parse_hex_u32("zz").is_err());
    }
}
