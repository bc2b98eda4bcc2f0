//! `focusd serve`: the daemon. Loads the layered config (exit 2 when invalid), opens the store
//! and recovers interrupted captures, starts the servo and camera drivers in the background,
//! serves the REST API, notifies systemd (READY=1 once the devices are up, WATCHDOG=1 pings)
//! and shuts down gracefully on SIGTERM / SIGINT.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use serde_json::json;
use tokio::sync::{mpsc, watch, Mutex};

use focusd::camera::{Camera, CameraConfig, DeviceSelector};
use focusd::config::Config;
use focusd::detect::config::ModelConfig;
use focusd::detect::{DetectError, Detector};
use focusd::service::api::{self, AppState, DeviceState, Inner};
use focusd::service::events::Bus;
use focusd::service::metrics::Metrics;
use focusd::service::orchestrator::{self, Devices};
use focusd::service::server;
use focusd::service::systemd;
use focusd::servo::{LinkState, ServoConfig, ServoHandle};
use focusd::store::{CaptureState, Store, StoreError};

use super::EXIT_INVALID_INPUT;

/// Arguments of `focusd serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Config file (default: /etc/focusd/focusd.toml where it exists, else built-in defaults).
    #[arg(long, env = "FOCUSD_CONFIG")]
    pub config: Option<PathBuf>,
    /// Load and validate the configuration, print it as JSON, and exit.
    #[arg(long)]
    pub check_config: bool,
}

/// Load the config for `serve`; an invalid one is reported with its key (exit status 2).
pub fn load_config(args: &ServeArgs) -> Result<Config, ExitCode> {
    Config::load(args.config.as_deref()).map_err(|e| {
        eprintln!("error: invalid configuration: {e}");
        ExitCode::from(EXIT_INVALID_INPUT)
    })
}

pub fn run(args: ServeArgs, config: Config) -> anyhow::Result<ExitCode> {
    if args.check_config {
        let mut v = serde_json::to_value(&config)?;
        if !config.server.bearer_token.is_empty() {
            v["server"]["bearer_token"] = json!("<redacted>");
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    let camera_config = match camera_config(&config) {
        Ok(c) => c,
        Err(msg) => {
            eprintln!("error: invalid configuration: {msg}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    // The detector loads once, before anything starts: a missing model or ONNX Runtime
    // library is a configuration error (exit 2), not a failure of every capture later.
    let detector = match load_detector(&config) {
        Ok(d) => d,
        Err(msg) => {
            eprintln!("error: invalid configuration: {msg}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    // The data directory is ours alone (an exclusive lock, taken before recovery touches
    // anything): a second instance on it exits 2 naming the one that holds it.
    let data_dir = config.storage.data_dir.clone();
    let store = match Store::open(&data_dir) {
        Ok(s) => Arc::new(s),
        Err(e @ StoreError::Locked { .. }) => {
            eprintln!("error: {e}: stop it first, or give this one its own storage.data_dir");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
        Err(e) => {
            return Err(e)
                .with_context(|| format!("opening the data directory {}", data_dir.display()))
        }
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("focusd")
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(serve(config, store, camera_config, detector))?;
    Ok(ExitCode::SUCCESS)
}

/// The camera driver's settings from `[camera]`.
pub(super) fn camera_config(config: &Config) -> Result<CameraConfig, String> {
    let c = &config.camera;
    let device = c.device.trim();
    let selector = if device.is_empty() {
        DeviceSelector::First
    } else if let Ok(ip) = device.parse() {
        DeviceSelector::Ip(ip)
    } else {
        DeviceSelector::Serial(device.to_string())
    };
    let mut cam = CameraConfig::new(selector);
    cam.exposure_us = Some(c.exposure_us);
    cam.gain_db = Some(c.gain_db);
    cam.pixel_format = Some(
        c.pixel_format
            .parse()
            .map_err(|e| format!("camera.pixel_format: {e}"))?,
    );
    cam.packet_size_bytes = (c.packet_size > 0).then_some(c.packet_size);
    cam.frame_timeout_ms = c.frame_timeout_ms.max(1);
    cam.max_reacquire = c.max_reacquire;
    cam.buffer_count = config.capture.frames.clamp(4, 64);
    Ok(cam)
}

/// The configured detector (`detect.model_config`), or `None` (class-agnostic targets).
fn load_detector(config: &Config) -> Result<Option<Detector>, String> {
    let path = config.detect.model_config.trim();
    if path.is_empty() {
        return Ok(None);
    }
    let key = "detect.model_config";
    let mut m = ModelConfig::load(Path::new(path)).map_err(|e| format!("{key}: {e}"))?;
    if !config.detect.ort_dylib_path.is_empty() {
        m.runtime.ort_library = Some(PathBuf::from(&config.detect.ort_dylib_path));
    }
    m.runtime.intra_op_threads = config.detect.intra_threads.max(1);
    // `Detector::new` validates the configuration; its config errors name the file already.
    // No ONNX Runtime anywhere (none configured): the daemon still runs, with class-agnostic
    // targets from depth, and says so; a configured library that is not there stays an error.
    let d = match Detector::new(m) {
        Ok(d) => d,
        Err(e @ DetectError::OrtLibraryNotFound { .. }) => {
            tracing::warn!(
                model = path,
                "no detector: {e}; targets are class-agnostic, from the depth map"
            );
            return Ok(None);
        }
        Err(e @ DetectError::Config { .. }) => return Err(format!("{key}: {e}")),
        Err(e @ DetectError::OrtLibrary { .. }) if !config.detect.ort_dylib_path.is_empty() => {
            return Err(format!("detect.ort_dylib_path: {e}"))
        }
        Err(e) => return Err(format!("{key}: {path}: {e}")),
    };
    tracing::info!(model = path, "detector loaded");
    Ok(Some(d))
}

async fn serve(
    config: Config,
    store: Arc<Store>,
    camera_config: CameraConfig,
    detector: Option<Detector>,
) -> anyhow::Result<()> {
    match store.reclaim_orphans() {
        Ok(removed) => {
            for path in removed {
                tracing::warn!(path = %path.display(), "removed a capture directory with no index row");
            }
        }
        Err(e) => tracing::warn!(error = %e, "could not look for orphan capture directories"),
    }
    match store.remove_temporaries() {
        Ok(removed) if !removed.is_empty() => tracing::warn!(
            count = removed.len(),
            first = %removed[0].display(),
            "removed temporary files of writes a crash interrupted"
        ),
        Ok(_) => {}
        Err(e) => tracing::warn!(error = %e, "could not look for temporary files"),
    }
    // After the temporaries are gone, so that the captures recovery fails count what is left.
    let requeue = store.recover().context("recovering interrupted captures")?;
    fail_queued(&store, "focusd restarted before the capture started");
    if !requeue.is_empty() {
        tracing::info!(
            count = requeue.len(),
            "re-running reconstructions of complete stacks"
        );
    }

    let mut servo_cfg = ServoConfig::new(config.servo.port.to_string_lossy().into_owned());
    servo_cfg.baud = config.servo.baud;
    servo_cfg.move_timeout_margin = Duration::from_millis(config.servo.move_timeout_ms);
    let servo = ServoHandle::start(servo_cfg).context("starting the servo driver")?;
    let devices = Arc::new(Devices {
        servo,
        camera: Mutex::new(None),
        camera_config: camera_config.clone(),
        detector: detector.map(|d| Arc::new(std::sync::Mutex::new(d))),
        camera_view: std::sync::Mutex::new(None),
    });
    tokio::spawn(open_camera(devices.clone(), camera_config));

    let (device_tx, device_rx) = watch::channel(DeviceState::default());
    tokio::spawn(watch_devices(devices.clone(), device_tx));

    let (queue_tx, queue_rx) = mpsc::channel(config.server.queue_capacity.max(1));
    let (calibration, calibration_rx) = focusd::service::calibration::Session::new();
    let (preview, preview_rx) = mpsc::channel(1);
    tokio::spawn(orchestrator::answer_previews(devices.clone(), preview_rx));
    let listen = config.server.listen;
    let state = AppState::new(Inner {
        config,
        store: focusd::service::db::Db::new(store.clone()),
        events: Bus::new(256),
        metrics: Arc::new(Metrics::new()),
        queue: queue_tx,
        device: device_rx.clone(),
        calibration,
        preview: api::Previews::new(preview),
    });
    let orchestrator = tokio::spawn(orchestrator::run(
        state.clone(),
        devices.clone(),
        queue_rx,
        calibration_rx,
        requeue,
    ));

    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .with_context(|| format!("listening on {listen}"))?;
    tracing::info!(%listen, data_dir = %store.root().display(), "focusd serving");
    tokio::spawn(notify_ready(device_rx));
    if let Some(every) = systemd::watchdog_ping_interval() {
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tick.tick().await;
                // A ping proves the runtime still schedules tasks.
                if let Err(e) = systemd::notify("WATCHDOG=1") {
                    tracing::warn!(error = %e, "watchdog ping not sent");
                }
            }
        });
    }
    // On SIGTERM stop accepting, let requests in flight finish, but not for long: an open
    // event stream (SSE) would otherwise hold the shutdown forever.
    let (stop_tx, mut stop_rx) = watch::channel(false);
    let limits = server::Limits {
        header_timeout: Duration::from_millis(state.inner().config.server.header_timeout_ms.max(1)),
        max_connections: state.inner().config.server.max_connections,
    };
    let server = server::run(listener, api::router(state.clone()), limits, async move {
        shutdown_signal().await;
        // Err: the select below has finished already; nobody waits for the word.
        stop_tx.send(true).ok();
    });
    tokio::select! {
        () = server => {}
        _ = async {
            stop_rx.wait_for(|s| *s).await.ok();
            tokio::time::sleep(Duration::from_secs(3)).await;
        } => tracing::info!("connections still open after 3 s; closing them"),
    }

    // Stop: no capture is left unmarked. Acquisitions in flight are failed (their stacks are
    // incomplete); queued ones never started; reconstructions left `processing` re-run at the
    // next start (their stacks are complete).
    if let Err(e) = systemd::notify("STOPPING=1") {
        tracing::warn!(error = %e, "STOPPING=1 not sent to systemd");
    }
    tracing::info!("shutting down");
    orchestrator.abort();
    for rec in all_captures(&store) {
        if rec.state == CaptureState::Acquiring {
            if let Err(e) = store.set_state(
                rec.id,
                CaptureState::Failed,
                Some("focusd stopped during acquisition; the stack is incomplete"),
            ) {
                // The next start fails it with the same reason (it finds it acquiring).
                tracing::warn!(error = %e, id = %rec.id, "not marked failed at stop");
            }
        } else if rec.state == CaptureState::Processing {
            if let Err(e) =
                store.set_progress(rec.id, rec.frames_done, "interrupted; re-run at start")
            {
                tracing::warn!(error = %e, id = %rec.id, "progress not stored at stop");
            }
        }
    }
    fail_queued(&store, "focusd stopped before the capture started");
    devices.servo.shutdown();
    if let Some(cam) = devices.camera.lock().await.take() {
        cam.close(Duration::from_secs(3)).await;
    }
    Ok(())
}

fn all_captures(store: &Store) -> Vec<focusd::store::CaptureRecord> {
    let mut out = Vec::new();
    let mut before = None;
    while let Ok(page) = store.list(1000, before) {
        let n = page.len();
        before = page.last().map(|r| r.id);
        out.extend(page);
        if n < 1000 {
            break;
        }
    }
    out
}

fn fail_queued(store: &Store, reason: &str) {
    for rec in all_captures(store) {
        if rec.state == CaptureState::Queued {
            if let Err(e) = store.set_state(rec.id, CaptureState::Failed, Some(reason)) {
                tracing::warn!(error = %e, id = %rec.id, reason, "queued capture not marked failed");
            }
        }
    }
}

/// Open the camera, retrying with backoff until it answers (the driver reconnects by itself
/// after that).
async fn open_camera(devices: Arc<Devices>, config: CameraConfig) {
    let mut delay = Duration::from_millis(200);
    loop {
        match Camera::open(config.clone()).await {
            Ok(cam) => {
                tracing::info!(device = %config.device, "camera open");
                devices.show_camera(&cam);
                *devices.camera.lock().await = Some(cam);
                return;
            }
            Err(e) => {
                tracing::warn!(device = %config.device, error = %e, "camera not available; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        }
    }
}

/// Publish the devices' state for `/v1/device`, `/readyz` and the metrics, twice a second.
async fn watch_devices(devices: Arc<Devices>, tx: watch::Sender<DeviceState>) {
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    loop {
        tick.tick().await;
        let servo = devices.servo.state();
        let sc = devices.servo.counters();
        // The live counters, also while a capture holds the camera.
        let view = devices.camera_view.lock().ok().and_then(|v| v.clone());
        let (camera, cam_ready, cc) = match view {
            Some(v) => {
                let st = v.stats.snapshot();
                let connected = st.connected();
                (
                    json!({"connected": connected, "settings": v.settings, "stats": st}),
                    connected,
                    Some(st),
                )
            }
            None => (json!({"connected": false}), false, None),
        };
        let mut counters = vec![
            c(
                "focusd_servo_retransmissions_total",
                "Servo command retransmissions",
                sc.retransmissions,
            ),
            c(
                "focusd_servo_crc_errors_total",
                "Servo frames failing COBS/CRC",
                sc.crc_errors,
            ),
            c(
                "focusd_servo_reply_timeouts_total",
                "Servo replies not received in time",
                sc.reply_timeouts,
            ),
            c(
                "focusd_servo_link_losses_total",
                "Servo link losses",
                sc.link_losses,
            ),
            c(
                "focusd_servo_reconnects_total",
                "Servo reconnects",
                sc.reconnects,
            ),
            c(
                "focusd_servo_moves_failed_total",
                "Servo moves that failed",
                sc.moves_failed,
            ),
        ];
        let prev_counters = tx.borrow().counters.clone();
        match cc {
            Some(st) => counters.extend([
                c(
                    "focusd_camera_frames_total",
                    "Frames delivered by the camera",
                    st.frames,
                ),
                c(
                    "focusd_camera_dropped_frames_total",
                    "Camera buffers rejected (incomplete or failed)",
                    st.incomplete_buffers,
                ),
                c(
                    "focusd_camera_reacquisitions_total",
                    "Frames acquired again after a rejected buffer or timeout",
                    st.reacquisitions,
                ),
                c(
                    "focusd_camera_timeouts_total",
                    "Camera frame timeouts",
                    st.timeouts,
                ),
                c(
                    "focusd_camera_disconnects_total",
                    "Camera disconnects (control lost, heartbeat or link)",
                    st.disconnects,
                ),
                c(
                    "focusd_camera_reconnects_total",
                    "Camera reconnects",
                    st.reconnects,
                ),
            ]),
            None => counters.extend(
                prev_counters
                    .into_iter()
                    .filter(|(n, _, _)| n.starts_with("focusd_camera_")),
            ),
        }
        let ready = servo.link == LinkState::Ready && cam_ready;
        let state = DeviceState {
            ready,
            servo: serde_json::to_value(&servo).unwrap_or_default(),
            camera,
            counters,
        };
        if tx.send(state).is_err() {
            return;
        }
    }
}

fn c(name: &str, help: &str, value: u64) -> (String, String, u64) {
    (name.to_string(), help.to_string(), value)
}

/// READY=1 once both devices are up (systemd `Type=notify`).
async fn notify_ready(mut rx: watch::Receiver<DeviceState>) {
    if rx.wait_for(|s| s.ready).await.is_ok() {
        tracing::info!("devices ready");
        if let Err(e) = systemd::notify("READY=1\nSTATUS=devices ready") {
            tracing::warn!(error = %e, "READY=1 not sent to systemd");
        }
    }
}

async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let term = async {
        match signal(SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = term => tracing::info!("SIGTERM"),
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT"),
    }
}
