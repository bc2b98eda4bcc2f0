//! The camera thread: owns every Aravis object, serves [`Request`]s, re-acquires rejected
//! frames and rebuilds the connection after a disconnect.

use std::net::{Ipv4Addr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use aravis::glib::prelude::Cast;
use aravis::prelude::*;
use tokio::sync::{broadcast, oneshot};

use super::{
    pixels, CameraConfig, CameraError, CameraEvent, CameraSettings, Counters, DeviceSelector,
    Frame, FrameMeta, PixelFormat, Request, Roi, TriggerMode,
};

/// GVCP port: used only to let the kernel pick the local interface towards a camera.
const GVCP_PORT: u16 = 3956;
/// Bootstrap register probed to tell a slow frame from a lost camera (heartbeat timeout).
const PROBE_REGISTER: u64 = 0x0938;
/// How often the idle thread checks the connection.
const IDLE_TICK: Duration = Duration::from_millis(200);

/// `Aravis::initialize` may run once per process; the token itself guards nothing we use.
fn init_aravis() {
    static INIT: OnceLock<()> = OnceLock::new();
    INIT.get_or_init(|| {
        aravis::Aravis::initialize().ok();
    });
}

/// Aravis's device creation (the GenICam XML parse) and its discovery list are not thread-safe
/// (AravisProject/aravis#159, #164: two `arv_gv_device_new` at once corrupt its DOM and can
/// crash the process), so every camera thread opens and discovers under this one lock.
/// Opening is rare and short next to streaming, which needs no lock (one thread per camera);
/// an open that waits on an unreachable camera holds it for Aravis's timeout, which only
/// delays another camera's open (a daemon drives one camera; tests open several at once).
fn open_lock() -> std::sync::MutexGuard<'static, ()> {
    static OPEN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    OPEN.lock().unwrap_or_else(|p| p.into_inner())
}

fn glib_err(feature: &'static str) -> impl Fn(aravis::glib::Error) -> CameraError {
    move |e| CameraError::Config {
        feature,
        reason: e.to_string(),
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// One live connection: dropped whole (never reused) when the camera is lost.
struct Connection {
    camera: aravis::Camera,
    stream: aravis::Stream,
    lost: Arc<AtomicBool>,
    settings: CameraSettings,
    acquiring: bool,
}

impl Connection {
    fn gv_stream(&self) -> Option<&aravis::GvStream> {
        self.stream.downcast_ref::<aravis::GvStream>()
    }

    /// Return every completed buffer to the pool (stale frames from before a request).
    fn flush(&self) {
        while let Some(b) = self.stream.try_pop_buffer() {
            self.stream.push_buffer(b);
        }
    }

    /// Is the device still answering (a register read that bypasses every cache)?
    fn alive(&self) -> bool {
        if self.lost.load(Ordering::Relaxed) {
            return false;
        }
        match self.camera.device() {
            Some(d) if self.camera.is_gv_device() => d.read_register(PROBE_REGISTER).is_ok(),
            Some(_) => true,
            None => false,
        }
    }

    /// Stop the stream; on a lost camera skip the commands (they would only time out).
    fn stop(&mut self) {
        if self.acquiring && !self.lost.load(Ordering::Relaxed) {
            if let Err(e) = self.camera.stop_acquisition() {
                tracing::debug!(error = %e, "AcquisitionStop refused; the stream stops anyway");
            }
        }
        self.acquiring = false;
        self.stream.set_emit_signals(false);
    }
}

/// Why one acquisition attempt produced no frame.
enum Miss {
    /// A buffer arrived but is unusable (status, payload type, size).
    Rejected(String),
    /// Nothing arrived in time.
    Timeout,
    /// The camera is gone.
    Lost(String),
}

pub(super) struct Worker {
    config: CameraConfig,
    counters: Arc<Counters>,
    events: broadcast::Sender<CameraEvent>,
    conn: Option<Connection>,
    /// When the connection was lost, and the next reconnect try (idle backoff).
    lost_since: Option<Instant>,
    next_try: Instant,
    backoff: Duration,
    tries: u32,
    sequence: u64,
}

impl Worker {
    pub(super) fn new(
        config: CameraConfig,
        counters: Arc<Counters>,
        events: broadcast::Sender<CameraEvent>,
    ) -> Self {
        let backoff = Duration::from_millis(config.reconnect.initial_backoff_ms);
        Self {
            config,
            counters,
            events,
            conn: None,
            lost_since: None,
            next_try: Instant::now(),
            backoff,
            tries: 0,
            sequence: 0,
        }
    }

    /// Tell the subscribers (none listening is fine: events are for whoever watches).
    fn emit(&self, event: CameraEvent) {
        self.events.send(event).ok();
    }

    pub(super) fn run(
        mut self,
        rx: mpsc::Receiver<Request>,
        ready: oneshot::Sender<Result<CameraSettings, CameraError>>,
    ) {
        init_aravis();
        match self.connect() {
            Ok(s) => {
                self.emit(CameraEvent::Connected {
                    device: self.config.device.to_string(),
                });
                if ready.send(Ok(s)).is_err() {
                    return;
                }
            }
            Err(e) => {
                ready.send(Err(e)).ok();
                return;
            }
        }
        loop {
            match rx.recv_timeout(IDLE_TICK) {
                Ok(Request::Capture(reply)) => {
                    reply.send(self.capture(true)).ok();
                }
                Ok(Request::Next(reply)) => {
                    reply.send(self.capture(false)).ok();
                }
                Ok(Request::Settings(reply)) => {
                    let r = self
                        .ensure_connected()
                        .and_then(|_| self.read_back_current());
                    reply.send(r).ok();
                }
                Ok(Request::Configure(config, reply)) => {
                    reply.send(self.reconfigure(*config)).ok();
                }
                Ok(Request::Shutdown(done)) => {
                    self.drop_connection();
                    done.send(()).ok();
                    return;
                }
                Err(mpsc::RecvTimeoutError::Timeout) => self.idle(),
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
        self.drop_connection();
    }

    /// Between requests: notice a lost camera, and try to get it back with backoff.
    fn idle(&mut self) {
        if let Some(c) = &self.conn {
            if c.lost.load(Ordering::Relaxed) {
                self.disconnected("control lost (heartbeat)".into());
            }
        }
        if self.conn.is_none() && Instant::now() >= self.next_try {
            self.try_reconnect_once();
        }
    }

    fn drop_connection(&mut self) {
        if let Some(mut c) = self.conn.take() {
            c.stop();
        }
    }

    /// Report a lost camera and drop every Aravis object (stale ones crash when reused).
    fn disconnected(&mut self, reason: String) {
        tracing::warn!(device = %self.config.device, %reason, "camera disconnected");
        if let Some(c) = self.conn.as_ref() {
            c.lost.store(true, Ordering::Relaxed);
        }
        self.drop_connection();
        self.counters.disconnects.fetch_add(1, Ordering::Relaxed);
        self.emit(CameraEvent::Disconnected { reason });
        self.lost_since = Some(Instant::now());
        self.backoff = Duration::from_millis(self.config.reconnect.initial_backoff_ms);
        self.next_try = Instant::now();
        self.tries = 0;
    }

    fn try_reconnect_once(&mut self) -> bool {
        self.tries += 1;
        match self.connect() {
            Ok(_) => {
                let after_ms = self
                    .lost_since
                    .take()
                    .map_or(0, |t| t.elapsed().as_millis() as u64);
                self.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                tracing::info!(device = %self.config.device, attempts = self.tries, after_ms, "camera reconnected");
                self.emit(CameraEvent::Reconnected {
                    attempts: self.tries,
                    after_ms,
                });
                self.tries = 0;
                true
            }
            Err(e) => {
                tracing::debug!(device = %self.config.device, error = %e, "reconnect failed");
                self.next_try = Instant::now() + self.backoff;
                let max = Duration::from_millis(self.config.reconnect.max_backoff_ms.max(1));
                self.backoff = (self.backoff * 2).min(max);
                false
            }
        }
    }

    /// Connected, or reconnected within the policy's bound.
    fn ensure_connected(&mut self) -> Result<(), CameraError> {
        if self.conn.is_some() {
            return Ok(());
        }
        let since = *self.lost_since.get_or_insert_with(Instant::now);
        let give_up = Duration::from_millis(self.config.reconnect.give_up_after_ms);
        loop {
            let wait = self.next_try.saturating_duration_since(Instant::now());
            if since.elapsed() + wait > give_up {
                return Err(CameraError::Disconnected {
                    reason: format!("{} does not answer", self.config.device),
                    waited_ms: since.elapsed().as_millis() as u64,
                });
            }
            std::thread::sleep(wait);
            if self.try_reconnect_once() {
                return Ok(());
            }
        }
    }

    /// Open the device, configure it, read back the settings and start the stream.
    fn connect(&mut self) -> Result<CameraSettings, CameraError> {
        let open_err = |reason: String| CameraError::Open {
            device: self.config.device.to_string(),
            reason,
        };
        let device = match &self.config.device {
            DeviceSelector::Serial(serial) => match find_by_serial(serial) {
                Some(found) => found,
                None => return Err(open_err("no device with this serial number found".into())),
            },
            other => other.clone(),
        };
        let opening = open_lock();
        let (camera, address) = match &device {
            DeviceSelector::Ip(ip) => {
                let local = local_address_towards(*ip).map_err(|e| open_err(e.to_string()))?;
                let iface = gio::InetAddress::from_string(&local.to_string())
                    .ok_or_else(|| open_err(format!("bad local address {local}")))?;
                let dev = gio::InetAddress::from_string(&ip.to_string())
                    .ok_or_else(|| open_err(format!("bad address {ip}")))?;
                let device =
                    aravis::GvDevice::new(&iface, &dev).map_err(|e| open_err(e.to_string()))?;
                let camera =
                    aravis::Camera::with_device(&device).map_err(|e| open_err(e.to_string()))?;
                (camera, Some(*ip))
            }
            // Serial numbers were resolved to an address or a device id above.
            DeviceSelector::Serial(s) | DeviceSelector::UserId(s) | DeviceSelector::DeviceId(s) => {
                (
                    aravis::Camera::new(Some(s)).map_err(|e| open_err(e.to_string()))?,
                    None,
                )
            }
            DeviceSelector::First => (
                aravis::Camera::new(None).map_err(|e| open_err(e.to_string()))?,
                None,
            ),
        };
        drop(opening);
        let lost = Arc::new(AtomicBool::new(false));
        if let Some(device) = camera.device() {
            let flag = lost.clone();
            device.connect_control_lost(move |_| flag.store(true, Ordering::Relaxed));
        }
        configure(&camera, &self.config)?;
        let mut settings = read_back(&camera, &self.config)?;
        settings.address = address;
        let stream = camera
            .create_stream()
            .map_err(|e| open_err(format!("stream: {e}")))?;
        let mut conn = Connection {
            camera,
            stream,
            lost,
            settings: settings.clone(),
            acquiring: false,
        };
        if let Some(gv) = conn.gv_stream() {
            gv.set_packet_resend(if self.config.packet_resend {
                aravis::GvStreamPacketResend::Always
            } else {
                aravis::GvStreamPacketResend::Never
            });
            gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Auto);
        }
        for _ in 0..self.config.buffer_count {
            conn.stream
                .push_buffer(aravis::Buffer::new_allocate(settings.payload_bytes));
        }
        conn.camera
            .start_acquisition()
            .map_err(glib_err("AcquisitionStart"))?;
        conn.acquiring = true;
        self.conn = Some(conn);
        Ok(settings)
    }

    fn read_back_current(&mut self) -> Result<CameraSettings, CameraError> {
        let Some(c) = self.conn.as_ref() else {
            return Err(CameraError::Closed);
        };
        let mut s = read_back(&c.camera, &self.config)?;
        s.address = c.settings.address;
        Ok(s)
    }

    fn reconfigure(&mut self, config: CameraConfig) -> Result<CameraSettings, CameraError> {
        if config.device != self.config.device {
            return Err(CameraError::Invalid(format!(
                "cannot switch device from {} to {} on an open camera",
                self.config.device, config.device
            )));
        }
        // Rebuild the connection with the new settings: buffers are sized for the payload.
        self.config = config;
        self.drop_connection();
        let r = self.connect();
        if let Err(e) = &r {
            tracing::warn!(error = %e, "reconfigure failed");
            self.lost_since = Some(Instant::now());
        }
        r
    }

    /// One accepted frame, re-acquiring after rejected buffers and reconnecting if lost.
    fn capture(&mut self, fresh: bool) -> Result<Frame, CameraError> {
        /// A camera that keeps dropping right after each reconnect is as good as gone.
        const MAX_LOSSES_PER_CAPTURE: u32 = 3;
        let mut attempts = 0u32;
        let mut losses = 0u32;
        let started = Instant::now();
        loop {
            if losses > MAX_LOSSES_PER_CAPTURE {
                return Err(CameraError::Disconnected {
                    reason: format!("lost {losses} times during one capture"),
                    waited_ms: started.elapsed().as_millis() as u64,
                });
            }
            self.ensure_connected()?;
            attempts += 1;
            let result = match self.conn.as_ref() {
                Some(c) => acquire_once(c, &self.config, fresh),
                None => continue,
            };
            self.update_stream_stats();
            let miss = match result {
                Ok(mut frame) => {
                    self.sequence += 1;
                    frame.meta.sequence = self.sequence;
                    frame.meta.attempts = attempts;
                    self.counters.frames.fetch_add(1, Ordering::Relaxed);
                    return Ok(frame);
                }
                Err(m) => m,
            };
            let last = match miss {
                Miss::Rejected(why) => {
                    self.counters
                        .incomplete_buffers
                        .fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(%why, attempts, "buffer rejected");
                    why
                }
                Miss::Timeout => {
                    self.counters.timeouts.fetch_add(1, Ordering::Relaxed);
                    if !self.conn.as_ref().is_some_and(Connection::alive) {
                        self.disconnected(format!(
                            "{} stopped answering (frame timeout)",
                            self.config.device
                        ));
                        attempts = 0;
                        losses += 1;
                        continue;
                    }
                    let why = format!("no frame within {} ms", self.config.frame_timeout_ms);
                    // Silent while answering: what is stuck may be either side. A stale
                    // stream destination or an acquisition another controller left running
                    // (the camera), or a stream discarding every frame as "late" (Aravis: seen
                    // under load, a fresh stream whose last frame id was bogus, 0xfe30…ffd6,
                    // dropping the next ~100 frames). A new connection renews both: the
                    // camera's stream channel and our stream. Not a loss: it answered.
                    tracing::warn!(device = %self.config.device, "no frame from a camera that answers: reopening it");
                    self.drop_connection();
                    match self.connect() {
                        Ok(_) => why,
                        Err(e) => format!("{why}; reopening the camera failed: {e}"),
                    }
                }
                Miss::Lost(why) => {
                    self.disconnected(why);
                    attempts = 0;
                    losses += 1;
                    continue;
                }
            };
            if attempts > self.config.max_reacquire {
                return Err(CameraError::Incomplete { attempts, last });
            }
            self.counters.reacquisitions.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn update_stream_stats(&self) {
        if let Some((resent, missing)) = self
            .conn
            .as_ref()
            .and_then(|c| c.gv_stream().map(|g| g.statistics()))
        {
            self.counters
                .stream_resent_packets
                .store(resent, Ordering::Relaxed);
            self.counters
                .stream_missing_packets
                .store(missing, Ordering::Relaxed);
        }
    }
}

/// Resolve a serial number through discovery: GigE devices to their address (opened
/// directly), others to their device id. Aravis's device list is global state: one at a time.
fn find_by_serial(serial: &str) -> Option<DeviceSelector> {
    let _guard = open_lock();
    let text = |p: *const std::ffi::c_char| {
        // SAFETY: Aravis returns NUL-terminated strings owned by its device list (or NULL),
        // valid until the next update, which `open_lock` excludes.
        (!p.is_null()).then(|| {
            unsafe { std::ffi::CStr::from_ptr(p) }
                .to_string_lossy()
                .into_owned()
        })
    };
    // SAFETY: plain calls into Aravis's device list, serialised by `open_lock`.
    unsafe {
        aravis_sys::arv_update_device_list();
        for i in 0..aravis_sys::arv_get_n_devices() {
            if text(aravis_sys::arv_get_device_serial_nbr(i)).as_deref() != Some(serial) {
                continue;
            }
            let protocol = text(aravis_sys::arv_get_device_protocol(i)).unwrap_or_default();
            let address = text(aravis_sys::arv_get_device_address(i)).unwrap_or_default();
            if protocol.contains("GigE") {
                if let Ok(ip) = address.parse::<Ipv4Addr>() {
                    return Some(DeviceSelector::Ip(ip));
                }
            }
            return text(aravis_sys::arv_get_device_id(i)).map(DeviceSelector::DeviceId);
        }
    }
    None
}

/// The local address the kernel routes towards `ip` (the interface to bind the stream on).
fn local_address_towards(ip: Ipv4Addr) -> std::io::Result<Ipv4Addr> {
    let s = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))?;
    s.connect((ip, GVCP_PORT))?;
    match s.local_addr()?.ip() {
        std::net::IpAddr::V4(v4) => Ok(v4),
        std::net::IpAddr::V6(_) => Err(std::io::Error::other("IPv6 route to an IPv4 camera")),
    }
}

/// Apply the configuration; features the camera lacks are errors only when asked for.
fn configure(camera: &aravis::Camera, config: &CameraConfig) -> Result<(), CameraError> {
    // Formats and ROI change the payload: never while acquiring.
    if let Err(e) = camera.stop_acquisition() {
        tracing::debug!(error = %e, "AcquisitionStop before configuring (not acquiring)");
    }
    if let Some(f) = config.pixel_format {
        camera
            .set_pixel_format(aravis::PixelFormat::from_raw(f.pfnc()))
            .map_err(glib_err("PixelFormat"))?;
    }
    if let Some(r) = config.roi {
        camera
            .set_region(r.x as i32, r.y as i32, r.width as i32, r.height as i32)
            .map_err(glib_err("region of interest"))?;
    }
    if let Some(e) = config.exposure_us {
        if camera.is_exposure_auto_available().unwrap_or(false) {
            if let Err(e) = camera.set_exposure_time_auto(aravis::Auto::Off) {
                tracing::warn!(error = %e, "ExposureAuto could not be turned off");
            }
        }
        camera
            .set_exposure_time(e)
            .map_err(glib_err("ExposureTime"))?;
    }
    if let Some(g) = config.gain_db {
        if camera.is_gain_auto_available().unwrap_or(false) {
            if let Err(e) = camera.set_gain_auto(aravis::Auto::Off) {
                tracing::warn!(error = %e, "GainAuto could not be turned off");
            }
        }
        camera.set_gain(g).map_err(glib_err("Gain"))?;
    }
    if camera.is_gv_device() {
        match config.packet_size_bytes {
            Some(p) => camera
                .gv_set_packet_size(p as i32)
                .map_err(glib_err("GevSCPSPacketSize"))?,
            None => {
                if let Err(e) = camera.gv_auto_packet_size() {
                    tracing::debug!(error = %e, "packet size negotiation unavailable; keeping the camera's");
                }
            }
        }
    }
    match config.trigger {
        TriggerMode::Software => camera
            .set_trigger("Software")
            .map_err(glib_err("TriggerSource=Software"))?,
        TriggerMode::FreeRun => {
            camera.clear_triggers().map_err(glib_err("TriggerMode"))?;
            camera
                .set_acquisition_mode(aravis::AcquisitionMode::Continuous)
                .map_err(glib_err("AcquisitionMode"))?;
            if let Some(r) = config.frame_rate_hz {
                camera
                    .set_frame_rate(r)
                    .map_err(glib_err("AcquisitionFrameRate"))?;
            }
        }
    }
    Ok(())
}

/// What the camera actually uses now.
fn read_back(
    camera: &aravis::Camera,
    config: &CameraConfig,
) -> Result<CameraSettings, CameraError> {
    let text = |r: Result<aravis::glib::GString, aravis::glib::Error>| {
        r.map(|s| s.to_string()).unwrap_or_default()
    };
    let raw_format = camera
        .pixel_format()
        .map_err(glib_err("PixelFormat"))?
        .raw();
    let pixel_format = PixelFormat::from_pfnc(raw_format)
        .ok_or(CameraError::UnsupportedPixelFormat(raw_format))?;
    let (x, y, w, h) = camera.region().map_err(glib_err("region of interest"))?;
    let (sw, sh) = camera.sensor_size().unwrap_or((w, h));
    let trigger_on = camera
        .string("TriggerMode")
        .map(|s| s.as_str() == "On")
        .unwrap_or(false);
    let trigger = if trigger_on {
        TriggerMode::Software
    } else {
        TriggerMode::FreeRun
    };
    let payload = camera.payload().map_err(glib_err("PayloadSize"))? as usize;
    let roi = Roi {
        x: x.max(0) as u32,
        y: y.max(0) as u32,
        width: w.max(0) as u32,
        height: h.max(0) as u32,
    };
    let frame_bytes = roi.width as usize * roi.height as usize * pixel_format.bytes_per_pixel();
    Ok(CameraSettings {
        vendor: text(camera.vendor_name()),
        model: text(camera.model_name()),
        serial: text(camera.device_serial_number()),
        device_id: text(camera.device_id()),
        address: None,
        sensor_px: (sw.max(0) as u32, sh.max(0) as u32),
        exposure_us: camera.exposure_time().map_err(glib_err("ExposureTime"))?,
        gain_db: camera.gain().map_err(glib_err("Gain"))?,
        pixel_format,
        roi,
        packet_size_bytes: if camera.is_gv_device() {
            camera.gv_get_packet_size().ok()
        } else {
            None
        },
        trigger,
        frame_rate_hz: if trigger == TriggerMode::FreeRun {
            camera.frame_rate().ok()
        } else {
            None
        },
        payload_bytes: payload.max(frame_bytes),
        buffer_count: config.buffer_count,
    })
}

/// One acquisition: trigger (or wait for a fresh free-run frame), pop, validate, decode.
fn acquire_once(c: &Connection, config: &CameraConfig, fresh: bool) -> Result<Frame, Miss> {
    if c.lost.load(Ordering::Relaxed) {
        return Err(Miss::Lost("control lost (heartbeat)".into()));
    }
    let requested_ns = now_ns();
    if fresh {
        c.flush();
    }
    if c.settings.trigger == TriggerMode::Software {
        if let Err(e) = c.camera.software_trigger() {
            return Err(if c.alive() {
                Miss::Rejected(format!("software trigger failed: {e}"))
            } else {
                Miss::Lost(format!("software trigger failed: {e}"))
            });
        }
    }
    let deadline = Instant::now() + Duration::from_millis(config.frame_timeout_ms);
    let mut seen_after_request = false;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(Miss::Timeout);
        }
        let Some(buffer) = c.stream.timeout_pop_buffer(left.as_micros() as u64) else {
            return Err(if c.lost.load(Ordering::Relaxed) {
                Miss::Lost("control lost (heartbeat)".into())
            } else {
                Miss::Timeout
            });
        };
        // Free run: frames that started arriving before the request predate it, and the first
        // one after it may have been exposed while the request came in: skip those.
        let stale = if fresh && c.settings.trigger == TriggerMode::FreeRun {
            if buffer.system_timestamp() < requested_ns {
                true
            } else {
                let first = !seen_after_request;
                seen_after_request = true;
                first
            }
        } else {
            false
        };
        let result = if stale {
            None
        } else {
            Some(accept(&buffer, &c.settings))
        };
        c.stream.push_buffer(buffer);
        match result {
            None => continue,
            Some(r) => return r,
        }
    }
}

/// Turn a popped buffer into a frame, or say why it is rejected.
fn accept(buffer: &aravis::Buffer, s: &CameraSettings) -> Result<Frame, Miss> {
    let status = buffer.status();
    if status != aravis::BufferStatus::Success {
        return Err(Miss::Rejected(format!("buffer status {status:?}")));
    }
    let payload = buffer.payload_type();
    if payload != aravis::BufferPayloadType::Image {
        return Err(Miss::Rejected(format!("payload type {payload:?}")));
    }
    let (w, h) = (buffer.image_width(), buffer.image_height());
    let raw_format = buffer.image_pixel_format().raw();
    let format = pixels::PixelFormat::from_pfnc(raw_format)
        .ok_or_else(|| Miss::Rejected(format!("pixel format 0x{raw_format:08x}")))?;
    if w as u32 != s.roi.width || h as u32 != s.roi.height || format != s.pixel_format {
        return Err(Miss::Rejected(format!(
            "size mismatch: {w}x{h} {format}, configured {}x{} {}",
            s.roi.width, s.roi.height, s.pixel_format
        )));
    }
    let image = pixels::decode_vec(buffer.image_data(), w as usize, h as usize, format)
        .map_err(|e| Miss::Rejected(format!("size mismatch: {e}")))?;
    Ok(Frame {
        image,
        meta: FrameMeta {
            frame_id: buffer.frame_id(),
            timestamp_ns: buffer.timestamp(),
            system_timestamp_ns: buffer.system_timestamp(),
            sequence: 0,
            attempts: 0,
            exposure_us: s.exposure_us,
            gain_db: s.gain_db,
            pixel_format: format,
            roi: s.roi,
            packet_size_bytes: s.packet_size_bytes,
        },
    })
}
