//! The camera driver: GenICam cameras (GigE Vision, USB3 Vision) through Aravis.
//!
//! Aravis objects are `Send` but not `Sync`, so one dedicated thread owns the camera and its
//! stream ([`worker`]); a [`Camera`] handle sends it commands over a channel and awaits the
//! reply on a oneshot, which suits the tokio daemon (blocking twins serve the CLI). The worker
//! configures the camera, reads back what it actually set and stamps that on every frame,
//! never passes on an incomplete buffer (it re-acquires a bounded number of times), and on a
//! lost connection drops the Aravis objects, rebuilds them from scratch and reconnects with
//! backoff, reporting each step as a [`CameraEvent`] and in the [`CameraStats`] counters.

mod pixels;
mod worker;

use std::net::Ipv4Addr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use serde::Serialize;
use thiserror::Error;
use tokio::sync::{broadcast, oneshot};

pub use pixels::{decode, decode_vec, demosaic_bilinear, DecodeError, PixelFormat};

use crate::imageio::Image;

/// Errors of the camera driver.
#[derive(Debug, Error)]
pub enum CameraError {
    #[error("cannot open camera {device}: {reason}")]
    Open { device: String, reason: String },
    #[error("cannot set {feature}: {reason}")]
    Config {
        feature: &'static str,
        reason: String,
    },
    #[error("camera reports pixel format 0x{0:08x}, which focusd does not decode")]
    UnsupportedPixelFormat(u32),
    #[error("no complete frame after {attempts} attempts (last: {last})")]
    Incomplete { attempts: u32, last: String },
    #[error("camera disconnected and not back after {waited_ms} ms: {reason}")]
    Disconnected { reason: String, waited_ms: u64 },
    #[error("invalid camera configuration: {0}")]
    Invalid(String),
    #[error(transparent)]
    Decode(#[from] DecodeError),
    #[error("the camera thread has stopped")]
    Closed,
}

/// Which device to open.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum DeviceSelector {
    /// A GigE Vision camera at this address (opened directly, no discovery).
    Ip(Ipv4Addr),
    /// The device with this serial number (discovery).
    Serial(String),
    /// The device with this user-defined name (discovery).
    UserId(String),
    /// The device with this Aravis device id (e.g. `Aravis-Fake-GV01`, as `arv-tool-0.8` lists).
    DeviceId(String),
    /// The first device found.
    First,
}

impl std::fmt::Display for DeviceSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Ip(ip) => write!(f, "ip {ip}"),
            Self::Serial(s) => write!(f, "serial {s:?}"),
            Self::UserId(s) => write!(f, "user id {s:?}"),
            Self::DeviceId(s) => write!(f, "device id {s:?}"),
            Self::First => f.write_str("(first found)"),
        }
    }
}

/// Region of interest on the sensor, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Roi {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

/// How frames are started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum TriggerMode {
    /// One frame per `capture`, started by a software trigger (focus stacks: frame after move).
    Software,
    /// The camera streams continuously; `capture` skips every frame that may have been exposed
    /// before the call (those arriving earlier, and the first one after), `next_frame` none.
    FreeRun,
}

/// Reconnection after a lost camera: exponential backoff, bounded in total.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ReconnectPolicy {
    pub initial_backoff_ms: u64,
    pub max_backoff_ms: u64,
    /// A capture waiting for the camera fails after this long.
    pub give_up_after_ms: u64,
}

impl Default for ReconnectPolicy {
    fn default() -> Self {
        Self {
            initial_backoff_ms: 100,
            max_backoff_ms: 2_000,
            give_up_after_ms: 30_000,
        }
    }
}

/// What to open and how to configure it; `None` leaves the camera's current value.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraConfig {
    pub device: DeviceSelector,
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    pub pixel_format: Option<PixelFormat>,
    pub roi: Option<Roi>,
    /// GigE stream packet size; `None` negotiates the largest that passes (falls back to the
    /// camera's current value where the camera cannot test).
    pub packet_size_bytes: Option<u32>,
    pub trigger: TriggerMode,
    /// Free-run frame rate.
    pub frame_rate_hz: Option<f64>,
    /// Stream buffers: enough for a whole stack in flight.
    pub buffer_count: usize,
    pub frame_timeout_ms: u64,
    /// Re-acquisitions of a frame after an incomplete or failed buffer before giving up.
    pub max_reacquire: u32,
    /// Ask a GigE camera to resend lost packets.
    pub packet_resend: bool,
    pub reconnect: ReconnectPolicy,
}

impl CameraConfig {
    pub fn new(device: DeviceSelector) -> Self {
        Self {
            device,
            exposure_us: None,
            gain_db: None,
            pixel_format: None,
            roi: None,
            packet_size_bytes: None,
            trigger: TriggerMode::Software,
            frame_rate_hz: None,
            buffer_count: 32,
            frame_timeout_ms: 2_000,
            max_reacquire: 5,
            packet_resend: true,
            reconnect: ReconnectPolicy::default(),
        }
    }

    fn validate(&self) -> Result<(), CameraError> {
        let bad = |m: String| Err(CameraError::Invalid(m));
        if let Some(e) = self.exposure_us {
            if !(e.is_finite() && e > 0.0) {
                return bad(format!("exposure_us {e} must be positive"));
            }
        }
        if let Some(g) = self.gain_db {
            if !g.is_finite() {
                return bad(format!("gain_db {g} must be finite"));
            }
        }
        if let Some(r) = self.frame_rate_hz {
            if !(r.is_finite() && r > 0.0) {
                return bad(format!("frame_rate_hz {r} must be positive"));
            }
        }
        if let Some(roi) = self.roi {
            if roi.width == 0 || roi.height == 0 {
                return bad(format!("ROI {roi:?} must be non-empty"));
            }
        }
        if self.buffer_count == 0 {
            return bad("buffer_count must be at least 1".into());
        }
        if self.frame_timeout_ms == 0 {
            return bad("frame_timeout_ms must be positive".into());
        }
        Ok(())
    }
}

/// What the camera reports it actually uses (read back after configuring).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraSettings {
    pub vendor: String,
    pub model: String,
    pub serial: String,
    pub device_id: String,
    pub address: Option<Ipv4Addr>,
    pub sensor_px: (u32, u32),
    pub exposure_us: f64,
    pub gain_db: f64,
    pub pixel_format: PixelFormat,
    pub roi: Roi,
    pub packet_size_bytes: Option<u32>,
    pub trigger: TriggerMode,
    pub frame_rate_hz: Option<f64>,
    pub payload_bytes: usize,
    pub buffer_count: usize,
}

/// Per-frame record: identity, time, and the settings the frame was taken with.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameMeta {
    /// Camera's frame (block) id.
    pub frame_id: u64,
    /// Camera timestamp (ns, camera clock).
    pub timestamp_ns: u64,
    /// Host time the frame arrived (ns since the Unix epoch).
    pub system_timestamp_ns: u64,
    /// This driver's count of delivered frames (1-based).
    pub sequence: u64,
    /// Acquisitions it took (1 = first try).
    pub attempts: u32,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub pixel_format: PixelFormat,
    pub roi: Roi,
    pub packet_size_bytes: Option<u32>,
}

/// One accepted frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: Image,
    pub meta: FrameMeta,
}

/// Connection state changes, broadcast to subscribers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum CameraEvent {
    Connected { device: String },
    Disconnected { reason: String },
    Reconnected { attempts: u32, after_ms: u64 },
}

#[derive(Debug, Default)]
struct Counters {
    frames: AtomicU64,
    reacquisitions: AtomicU64,
    incomplete_buffers: AtomicU64,
    timeouts: AtomicU64,
    disconnects: AtomicU64,
    reconnects: AtomicU64,
    stream_resent_packets: AtomicU64,
    stream_missing_packets: AtomicU64,
}

/// A snapshot of the driver's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CameraStats {
    /// Frames delivered.
    pub frames: u64,
    /// Extra acquisitions after a rejected buffer or a timeout.
    pub reacquisitions: u64,
    /// Buffers rejected: status other than success, or the wrong size.
    pub incomplete_buffers: u64,
    pub timeouts: u64,
    pub disconnects: u64,
    pub reconnects: u64,
    /// GigE stream: packets the camera resent, packets never received (current connection).
    pub stream_resent_packets: u64,
    pub stream_missing_packets: u64,
}

/// A shared view of a camera's counters (see [`Camera::stats_handle`]).
#[derive(Debug, Clone)]
pub struct StatsHandle(Arc<Counters>);

impl StatsHandle {
    pub fn snapshot(&self) -> CameraStats {
        self.0.snapshot()
    }
}

impl CameraStats {
    /// Connected now: every disconnect was followed by a reconnect.
    pub fn connected(&self) -> bool {
        self.disconnects <= self.reconnects
    }

    /// What happened between `before` and `self` (counters only grow).
    pub fn since(&self, before: &CameraStats) -> CameraStats {
        let d = |a: u64, b: u64| a.saturating_sub(b);
        CameraStats {
            frames: d(self.frames, before.frames),
            reacquisitions: d(self.reacquisitions, before.reacquisitions),
            incomplete_buffers: d(self.incomplete_buffers, before.incomplete_buffers),
            timeouts: d(self.timeouts, before.timeouts),
            disconnects: d(self.disconnects, before.disconnects),
            reconnects: d(self.reconnects, before.reconnects),
            stream_resent_packets: d(self.stream_resent_packets, before.stream_resent_packets),
            stream_missing_packets: d(self.stream_missing_packets, before.stream_missing_packets),
        }
    }
}

impl Counters {
    fn snapshot(&self) -> CameraStats {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        CameraStats {
            frames: l(&self.frames),
            reacquisitions: l(&self.reacquisitions),
            incomplete_buffers: l(&self.incomplete_buffers),
            timeouts: l(&self.timeouts),
            disconnects: l(&self.disconnects),
            reconnects: l(&self.reconnects),
            stream_resent_packets: l(&self.stream_resent_packets),
            stream_missing_packets: l(&self.stream_missing_packets),
        }
    }
}

type Reply<T> = oneshot::Sender<Result<T, CameraError>>;

/// Commands to the camera thread.
enum Request {
    /// A fresh frame (software trigger, or the first free-run frame begun after the call).
    Capture(Reply<Frame>),
    /// The next frame in stream order (free-run streaming: no flush).
    Next(Reply<Frame>),
    Settings(Reply<CameraSettings>),
    Configure(Box<CameraConfig>, Reply<CameraSettings>),
    Shutdown(oneshot::Sender<()>),
}

/// A started camera thread still waiting for its first connection.
struct Spawned {
    tx: mpsc::Sender<Request>,
    counters: Arc<Counters>,
    events: broadcast::Sender<CameraEvent>,
}

impl Spawned {
    fn with_settings(self, settings: CameraSettings) -> Camera {
        Camera {
            tx: self.tx,
            counters: self.counters,
            events: self.events,
            settings,
        }
    }
}

/// Handle to one camera; its thread stops when the last handle is dropped or on `close`.
pub struct Camera {
    tx: mpsc::Sender<Request>,
    counters: Arc<Counters>,
    events: broadcast::Sender<CameraEvent>,
    settings: CameraSettings,
}

impl Camera {
    /// Open and configure the camera on its own thread.
    pub async fn open(config: CameraConfig) -> Result<Self, CameraError> {
        let (parts, ready) = Self::spawn(config)?;
        let settings = ready.await.map_err(|_| CameraError::Closed)??;
        Ok(parts.with_settings(settings))
    }

    /// `open` for synchronous callers (not from inside an async runtime).
    pub fn open_blocking(config: CameraConfig) -> Result<Self, CameraError> {
        let (parts, ready) = Self::spawn(config)?;
        let settings = ready.blocking_recv().map_err(|_| CameraError::Closed)??;
        Ok(parts.with_settings(settings))
    }

    fn spawn(
        config: CameraConfig,
    ) -> Result<
        (
            Spawned,
            oneshot::Receiver<Result<CameraSettings, CameraError>>,
        ),
        CameraError,
    > {
        config.validate()?;
        let (tx, rx) = mpsc::channel();
        let (ready_tx, ready_rx) = oneshot::channel();
        let counters = Arc::new(Counters::default());
        let (events, _) = broadcast::channel(64);
        let worker = worker::Worker::new(config, counters.clone(), events.clone());
        std::thread::Builder::new()
            .name("focusd-camera".into())
            .spawn(move || worker.run(rx, ready_tx))
            .map_err(|e| CameraError::Open {
                device: "camera thread".into(),
                reason: e.to_string(),
            })?;
        Ok((
            Spawned {
                tx,
                counters,
                events,
            },
            ready_rx,
        ))
    }

    /// The settings read back when the camera was (last) configured through this handle.
    pub fn opened_settings(&self) -> &CameraSettings {
        &self.settings
    }

    pub fn stats(&self) -> CameraStats {
        self.counters.snapshot()
    }

    /// The live counters, readable without this handle (which a capture holds for its whole
    /// length): what `/v1/device` and `/metrics` show while a capture runs.
    pub fn stats_handle(&self) -> StatsHandle {
        StatsHandle(self.counters.clone())
    }

    /// Connection events (disconnects, reconnects) from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<CameraEvent> {
        self.events.subscribe()
    }

    fn send<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Request,
    ) -> Result<oneshot::Receiver<Result<T, CameraError>>, CameraError> {
        let (tx, rx) = oneshot::channel();
        self.tx.send(make(tx)).map_err(|_| CameraError::Closed)?;
        Ok(rx)
    }

    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, CameraError> {
        self.send(make)?.await.map_err(|_| CameraError::Closed)?
    }

    fn call_blocking<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, CameraError> {
        self.send(make)?
            .blocking_recv()
            .map_err(|_| CameraError::Closed)?
    }

    /// A fresh, complete frame.
    pub async fn capture(&self) -> Result<Frame, CameraError> {
        self.call(Request::Capture).await
    }

    /// The next complete frame in stream order (free run: no frames skipped on purpose).
    pub async fn next_frame(&self) -> Result<Frame, CameraError> {
        self.call(Request::Next).await
    }

    /// Read the camera's current settings back.
    pub async fn settings(&self) -> Result<CameraSettings, CameraError> {
        self.call(Request::Settings).await
    }

    /// Reconfigure (the device selector must not change); returns the read-back settings.
    pub async fn configure(&mut self, config: CameraConfig) -> Result<CameraSettings, CameraError> {
        config.validate()?;
        let s = self
            .call(|r| Request::Configure(Box::new(config), r))
            .await?;
        self.settings = s.clone();
        Ok(s)
    }

    pub fn capture_blocking(&self) -> Result<Frame, CameraError> {
        self.call_blocking(Request::Capture)
    }

    pub fn next_frame_blocking(&self) -> Result<Frame, CameraError> {
        self.call_blocking(Request::Next)
    }

    pub fn settings_blocking(&self) -> Result<CameraSettings, CameraError> {
        self.call_blocking(Request::Settings)
    }

    pub fn configure_blocking(
        &mut self,
        config: CameraConfig,
    ) -> Result<CameraSettings, CameraError> {
        config.validate()?;
        let s = self.call_blocking(|r| Request::Configure(Box::new(config), r))?;
        self.settings = s.clone();
        Ok(s)
    }

    /// Stop acquisition and release the camera; waits for the thread (up to `timeout`).
    pub async fn close(self, timeout: Duration) {
        let (tx, rx) = oneshot::channel();
        if self.tx.send(Request::Shutdown(tx)).is_ok()
            && tokio::time::timeout(timeout, rx).await.is_err()
        {
            tracing::warn!(
                ?timeout,
                "the camera thread did not stop in time; left to exit"
            );
        }
    }

    /// `close` for synchronous callers.
    pub fn close_blocking(self) {
        let (tx, rx) = oneshot::channel();
        if self.tx.send(Request::Shutdown(tx)).is_ok() {
            // Err: the thread ended before answering; it is gone either way.
            rx.blocking_recv().ok();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_configs_are_rejected_before_any_thread_starts() {
        let base = CameraConfig::new(DeviceSelector::Ip(Ipv4Addr::new(127, 0, 0, 1)));
        for bad in [
            CameraConfig {
                exposure_us: Some(-1.0),
                ..base.clone()
            },
            CameraConfig {
                gain_db: Some(f64::NAN),
                ..base.clone()
            },
            CameraConfig {
                roi: Some(Roi {
                    x: 0,
                    y: 0,
                    width: 0,
                    height: 4,
                }),
                ..base.clone()
            },
            CameraConfig {
                buffer_count: 0,
                ..base.clone()
            },
            CameraConfig {
                frame_rate_hz: Some(0.0),
                ..base.clone()
            },
        ] {
            assert!(matches!(
                Camera::open_blocking(bad),
                Err(CameraError::Invalid(_))
            ));
        }
        assert!(base.validate().is_ok());
    }

    #[test]
    fn nobody_at_the_address_is_an_open_error() {
        // 127.0.0.254 carries no camera: opening fails cleanly (no panic, no hang).
        let mut config = CameraConfig::new(DeviceSelector::Ip(Ipv4Addr::new(127, 0, 0, 254)));
        config.reconnect.give_up_after_ms = 0;
        match Camera::open_blocking(config) {
            Err(CameraError::Open { device, .. }) => assert!(device.contains("127.0.0.254")),
            Err(e) => panic!("unexpected error {e}"),
            Ok(_) => panic!("opened a camera that is not there"),
        }
    }
}
