//! `focusd camera --ip IP [settings] info|grab --out F.png|bench N`: camera bench tool (JSON).

use std::net::Ipv4Addr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use focusd::camera::{Camera, CameraConfig, DeviceSelector, PixelFormat, Roi, TriggerMode};
use serde_json::json;

/// Arguments of `focusd camera`.
#[derive(Debug, clap::Args)]
pub struct CameraArgs {
    /// GigE Vision camera address (opened directly).
    #[arg(long, conflicts_with_all = ["serial", "user_id", "device_id"])]
    ip: Option<Ipv4Addr>,
    /// Open the device with this serial number.
    #[arg(long, conflicts_with_all = ["user_id", "device_id"])]
    serial: Option<String>,
    /// Open the device with this user-defined name.
    #[arg(long, conflicts_with = "device_id")]
    user_id: Option<String>,
    /// Open the device with this Aravis device id (as `arv-tool-0.8` lists it).
    #[arg(long)]
    device_id: Option<String>,
    #[arg(long)]
    exposure_us: Option<f64>,
    #[arg(long)]
    gain_db: Option<f64>,
    /// Mono8, Mono16, RGB8, BayerRG8, BayerGR8, BayerGB8 or BayerBG8.
    #[arg(long)]
    pixel_format: Option<PixelFormat>,
    /// Region of interest `X,Y,W,H`.
    #[arg(long, value_parser = parse_roi)]
    roi: Option<Roi>,
    /// GigE packet size in bytes (default: negotiate, else the camera's).
    #[arg(long)]
    packet_size: Option<u32>,
    /// Stream continuously instead of one software trigger per frame.
    #[arg(long)]
    free_run: bool,
    /// Free-run frame rate.
    #[arg(long)]
    frame_rate: Option<f64>,
    /// Stream buffers.
    #[arg(long, default_value_t = 32)]
    buffers: usize,
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
    /// Re-acquisitions of a frame before a capture fails.
    #[arg(long, default_value_t = 5)]
    max_reacquire: u32,
    /// Do not ask for lost packets to be resent.
    #[arg(long)]
    no_resend: bool,
    #[command(subcommand)]
    action: Action,
}

#[derive(Debug, clap::Subcommand)]
enum Action {
    /// Print what the camera reports it uses.
    Info,
    /// Capture one frame into a PNG.
    Grab {
        #[arg(long)]
        out: PathBuf,
    },
    /// Capture N frames and report the frame rate and counters.
    Bench { frames: u32 },
}

fn parse_roi(s: &str) -> Result<Roi, String> {
    let v: Vec<u32> = s
        .split(',')
        .map(|p| p.trim().parse::<u32>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{s:?}: {e} (expected X,Y,W,H)"))?;
    match v[..] {
        [x, y, width, height] => Ok(Roi {
            x,
            y,
            width,
            height,
        }),
        _ => Err(format!("{s:?}: expected X,Y,W,H")),
    }
}

pub fn run(args: CameraArgs) -> anyhow::Result<ExitCode> {
    let device = if let Some(ip) = args.ip {
        DeviceSelector::Ip(ip)
    } else if let Some(s) = &args.serial {
        DeviceSelector::Serial(s.clone())
    } else if let Some(u) = &args.user_id {
        DeviceSelector::UserId(u.clone())
    } else if let Some(d) = &args.device_id {
        DeviceSelector::DeviceId(d.clone())
    } else {
        DeviceSelector::First
    };
    let mut config = CameraConfig::new(device);
    config.exposure_us = args.exposure_us;
    config.gain_db = args.gain_db;
    config.pixel_format = args.pixel_format;
    config.roi = args.roi;
    config.packet_size_bytes = args.packet_size;
    config.trigger = if args.free_run {
        TriggerMode::FreeRun
    } else {
        TriggerMode::Software
    };
    config.frame_rate_hz = args.frame_rate;
    config.buffer_count = args.buffers;
    config.frame_timeout_ms = args.timeout_ms;
    config.max_reacquire = args.max_reacquire;
    config.packet_resend = !args.no_resend;
    config.reconnect.give_up_after_ms = 5_000;
    let camera = Camera::open_blocking(config).context("opening the camera")?;
    let settings = camera.opened_settings().clone();
    match args.action {
        Action::Info => {
            println!("{}", serde_json::to_string_pretty(&settings)?);
        }
        Action::Grab { out } => {
            let frame = camera.capture_blocking().context("capturing a frame")?;
            focusd::imageio::write_png(&out, &frame.image)?;
            println!(
                "{}",
                serde_json::to_string_pretty(&json!({
                    "out": out, "meta": frame.meta, "stats": camera.stats()
                }))?
            );
        }
        Action::Bench { frames } => {
            let grab = |c: &Camera| {
                if args.free_run {
                    c.next_frame_blocking()
                } else {
                    c.capture_blocking()
                }
            };
            // The first frame pays for renders and socket set-up: not timed.
            grab(&camera).context("first frame")?;
            let t0 = Instant::now();
            let mut bytes = 0usize;
            for i in 0..frames {
                let f = grab(&camera).with_context(|| format!("frame {i}"))?;
                bytes += f.image.pixel_count() * settings.pixel_format.bytes_per_pixel();
            }
            let seconds = t0.elapsed().as_secs_f64();
            println!(
                "{}",
                serde_json::to_string_pretty(&json!({
                    "frames": frames,
                    "seconds": seconds,
                    "fps": frames as f64 / seconds,
                    "megabytes_per_s": bytes as f64 / seconds / 1e6,
                    "settings": settings,
                    "stats": camera.stats(),
                }))?
            );
        }
    }
    camera.close_blocking();
    Ok(ExitCode::SUCCESS)
}
