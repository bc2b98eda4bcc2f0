//! The simulated GigE Vision camera: an Aravis `GvFakeCamera` on a (loopback) address whose
//! frames are ray-traced from a scene at the *current* simulated lens position.
//!
//! Aravis calls the fill callback on the fake camera's own thread for every frame; it reads the
//! lens position from a [`LensPositionSource`], renders (or fetches from the cache) the radiance
//! for that position and the current ROI, and applies the sensor model with the exposure and
//! gain the client set. Lens position → focus follows the thin lens: focusing moves the lens
//! away from the sensor, `s = f + steps / steps_per_mm`, and the plane in focus is
//! `z = f·s / (s − f)` (infinity at 0 steps).

use std::collections::{HashMap, VecDeque};
use std::ffi::c_void;
use std::net::Ipv4Addr;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use aravis::glib::translate::ToGlibPtr;
use focusd::imageio::{Image, PixelData};
use serde::Serialize;
use thiserror::Error;

use crate::render::{expose, Exposure, LensCamera, Radiance, Renderer, SensorWarp};
use crate::scene::{Scene, SensorSpec};

/// Where the camera reads the lens position (motor steps from the infinity stop) for each frame.
pub type LensPositionSource = Arc<dyn Fn() -> i64 + Send + Sync>;

/// A lens-position source backed by an atomic the caller sets (fixed position, control channel).
pub fn atomic_lens_source(position: Arc<AtomicI64>) -> LensPositionSource {
    Arc::new(move || position.load(Ordering::Relaxed))
}

/// Lens-to-sensor distance (m) at `lens_position_steps`: the lens moves away from the sensor by
/// one millimetre every `steps_per_mm` steps, starting from `f` (focus at infinity) at 0 steps.
pub fn sensor_distance_m(lens_position_steps: i64, focal_length_m: f64, steps_per_mm: f64) -> f64 {
    focal_length_m + lens_position_steps.max(0) as f64 / steps_per_mm / 1000.0
}

/// Distance (m) of the plane in focus at `lens_position_steps` (Gaussian thin lens
/// 1/f = 1/z + 1/s); `f64::INFINITY` at or below 0 steps.
pub fn focus_distance_m(lens_position_steps: i64, focal_length_m: f64, steps_per_mm: f64) -> f64 {
    let s = sensor_distance_m(lens_position_steps, focal_length_m, steps_per_mm);
    if s <= focal_length_m {
        return f64::INFINITY;
    }
    focal_length_m * s / (s - focal_length_m)
}

/// Lens position (steps, fractional) that focuses the plane at `focus_distance_m`.
pub fn lens_position_for_focus(
    focus_distance_m: f64,
    focal_length_m: f64,
    steps_per_mm: f64,
) -> f64 {
    let s = focal_length_m * focus_distance_m / (focus_distance_m - focal_length_m);
    (s - focal_length_m) * 1000.0 * steps_per_mm
}

#[derive(Debug, Error)]
pub enum SimCameraError {
    #[error("{0}")]
    Invalid(String),
    #[error(
        "failed to start the fake GigE Vision camera on {0}: is the address on an interface? \
         (e.g. `ip addr add {0}/32 dev lo`, as root)"
    )]
    NotRunning(Ipv4Addr),
}

/// Settings of one simulated camera.
#[derive(Debug, Clone, Serialize)]
pub struct SimCameraConfig {
    pub address: Ipv4Addr,
    pub serial: String,
    /// Full sensor size in pixels (the field of view is the scene's; ROIs crop it).
    pub sensor_width_px: u32,
    pub sensor_height_px: u32,
    pub steps_per_mm: f64,
    /// Rays per pixel of each render.
    pub samples: u32,
    pub seed: u64,
    /// Shot and read noise on (each frame draws its own); off: frames are cached whole.
    pub noise: bool,
    /// Fraction of GVSP packets the camera drops on purpose.
    pub gvsp_lost_ratio: f64,
    /// Renders kept (one per lens position and ROI).
    pub cache_capacity: usize,
    /// Lens breathing relative to the thin lens (1 = thin lens), about the infinity position.
    pub breathing_factor: f64,
    /// Mount jitter σ (px per axis), seeded by the lens position (the same position, the same
    /// shift, so renders stay cacheable).
    pub jitter_px: f64,
    /// Keep every render on disk here too, keyed by everything it depends on (scene, sensor,
    /// ROI, rays, seed, optics, lens position): a second run of the same rig renders nothing.
    pub render_cache_dir: Option<std::path::PathBuf>,
    /// Extra time each render takes (ms): stands in for a slow renderer or a large sensor in
    /// tests of what rendering must not block.
    pub render_delay_ms: u64,
}

/// Counters of the simulated camera (updated on the fake camera's thread).
#[derive(Debug, Default)]
struct SimStats {
    frames: AtomicU64,
    renders: AtomicU64,
    cache_hits: AtomicU64,
    disk_hits: AtomicU64,
    errors: AtomicU64,
    last_lens_position_steps: AtomicI64,
}

/// A snapshot of the simulated camera's counters.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
pub struct SimCameraStats {
    pub frames: u64,
    pub renders: u64,
    pub cache_hits: u64,
    /// Renders read from the on-disk render cache.
    pub disk_hits: u64,
    pub errors: u64,
    pub last_lens_position_steps: i64,
}

/// How often the fake camera looks for a software trigger (see [`SimCamera::start`]).
const TRIGGER_POLL_HZ: f64 = 100.0;

/// Bumped when the cached radiance's meaning or layout changes.
const RENDER_CACHE_VERSION: u32 = 1;

/// Sensor size and ROI `(x, y, w, h)` of a frame request.
type FrameGeometry = ((u32, u32), (u32, u32, u32, u32));
/// Key of one render: scene generation, lens position, ROI.
type RenderKey = (u64, i64, u32, u32, u32, u32);
/// Key of one noise-free finished frame: the render key plus exposure, gain raw, pixel format.
type FrameKey = (RenderKey, u32, u32, u32);

#[derive(Default)]
struct Cache {
    radiance: HashMap<RenderKey, Arc<Radiance>>,
    radiance_order: VecDeque<RenderKey>,
    frames: HashMap<FrameKey, Arc<Vec<u8>>>,
    frames_order: VecDeque<FrameKey>,
}

/// What rendering needs, shared by the fill callback and the background renders.
struct Core {
    /// The scene rendered now; `set_scene` replaces it (a calibration target, say).
    scene: Mutex<SceneSlot>,
    config: SimCameraConfig,
    cache: Mutex<Cache>,
    stats: SimStats,
    /// Sensor size and ROI of the last frame request (the full sensor before the first): what
    /// a background render renders.
    geometry: Mutex<FrameGeometry>,
    /// Render keys being rendered in the background.
    pending: Mutex<std::collections::HashSet<RenderKey>>,
}

/// The current scene, its generation (part of every render key, so that a render of the
/// scene before a swap is never served after it) and its disk-cache key.
#[derive(Clone)]
struct SceneSlot {
    generation: u64,
    scene: Arc<Scene>,
    /// What every on-disk render of this scene depends on besides the frame geometry and lens
    /// position (None without a disk cache).
    disk_key: Option<String>,
}

/// The per-camera part of a disk-cache key: cache version, simulator build, scene, rays, seed,
/// optics.
fn disk_key(scene: &Scene, c: &SimCameraConfig) -> Option<String> {
    c.render_cache_dir.as_ref()?;
    // The renderer itself: a rebuilt simulator invalidates the cache (its binary's time).
    let build = std::env::current_exe()
        .and_then(std::fs::metadata)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_secs());
    Some(format!(
        "v{RENDER_CACHE_VERSION}|{build}|{}|{}|{}|{}|{}|{}",
        serde_json::to_string(&scene.file).ok()?,
        c.samples,
        c.seed,
        c.steps_per_mm,
        c.breathing_factor,
        c.jitter_px
    ))
}

/// Everything the fill callback needs; lives (boxed, never moved) as long as the camera.
struct FillState {
    lens: LensPositionSource,
    fake: *mut aravis_sys::ArvFakeCamera,
    core: Arc<Core>,
}

// SAFETY: `fake` is only used for register reads (plain memory reads inside Aravis) on the fake
// camera's thread while the camera, which outlives this state, is alive; all else is Sync.
unsafe impl Send for FillState {}
unsafe impl Sync for FillState {}

/// Register addresses of Aravis's fake camera (arvfakecamera.h).
mod reg {
    pub const SENSOR_WIDTH: u32 = 0x11c;
    pub const SENSOR_HEIGHT: u32 = 0x118;
    pub const WIDTH: u32 = 0x100;
    pub const HEIGHT: u32 = 0x104;
    pub const X_OFFSET: u32 = 0x130;
    pub const Y_OFFSET: u32 = 0x134;
}

/// The pixel formats the simulated sensor produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SimFormat {
    Mono8,
    Mono16,
    Rgb8,
    /// Bayer 8-bit; the colour (0 R, 1 G, 2 B) at (even row, even col), (even, odd), (odd, even),
    /// (odd, odd).
    Bayer8([usize; 4]),
}

impl SimFormat {
    fn from_pfnc(code: u32) -> Option<Self> {
        use aravis_sys::*;
        Some(match code {
            ARV_PIXEL_FORMAT_MONO_8 => Self::Mono8,
            ARV_PIXEL_FORMAT_MONO_16 => Self::Mono16,
            ARV_PIXEL_FORMAT_RGB_8_PACKED => Self::Rgb8,
            ARV_PIXEL_FORMAT_BAYER_RG_8 => Self::Bayer8([0, 1, 1, 2]),
            ARV_PIXEL_FORMAT_BAYER_GR_8 => Self::Bayer8([1, 0, 2, 1]),
            ARV_PIXEL_FORMAT_BAYER_GB_8 => Self::Bayer8([1, 2, 0, 1]),
            ARV_PIXEL_FORMAT_BAYER_BG_8 => Self::Bayer8([2, 1, 1, 0]),
            _ => return None,
        })
    }
}

/// Geometry of one frame request read from the fake camera's registers.
#[derive(Debug, Clone, Copy)]
struct Request {
    lens_position_steps: i64,
    sensor: (u32, u32),
    roi: (u32, u32, u32, u32),
}

fn render_key(generation: u64, req: &Request) -> RenderKey {
    (
        generation,
        req.lens_position_steps,
        req.roi.0,
        req.roi.1,
        req.roi.2,
        req.roi.3,
    )
}

impl Core {
    /// The scene rendered now.
    fn slot(&self) -> SceneSlot {
        match self.scene.lock() {
            Ok(s) => s.clone(),
            Err(e) => e.into_inner().clone(),
        }
    }

    /// Radiance of the ROI at the lens position, rendered once per key.
    fn radiance(&self, req: &Request) -> Arc<Radiance> {
        let slot = self.slot();
        let key = render_key(slot.generation, req);
        if let Ok(cache) = self.cache.lock() {
            if let Some(r) = cache.radiance.get(&key) {
                self.stats.cache_hits.fetch_add(1, Ordering::Relaxed);
                return r.clone();
            }
        }
        let disk = self.disk_path(&slot, req);
        let r = match disk.as_deref().and_then(read_radiance) {
            Some(r) => {
                self.stats.disk_hits.fetch_add(1, Ordering::Relaxed);
                Arc::new(r)
            }
            None => {
                if self.config.render_delay_ms > 0 {
                    std::thread::sleep(std::time::Duration::from_millis(
                        self.config.render_delay_ms,
                    ));
                }
                let r = render_roi(
                    &slot.scene,
                    &self.config,
                    req.lens_position_steps,
                    req.sensor,
                    req.roi,
                );
                self.stats.renders.fetch_add(1, Ordering::Relaxed);
                if let Some(path) = &disk {
                    // A cache that cannot be written only costs the next run a render.
                    if let Err(e) = write_radiance(path, &r) {
                        eprintln!(
                            "focusd-sim: render cache {} not written: {e}",
                            path.display()
                        );
                    }
                }
                Arc::new(r)
            }
        };
        if let Ok(mut cache) = self.cache.lock() {
            if cache.radiance.insert(key, r.clone()).is_none() {
                cache.radiance_order.push_back(key);
            }
            while cache.radiance.len() > self.config.cache_capacity.max(1) {
                match cache.radiance_order.pop_front() {
                    Some(old) => {
                        cache.radiance.remove(&old);
                    }
                    None => break,
                }
            }
        }
        r
    }

    /// The on-disk cache file of a render: a hash of everything the render depends on.
    fn disk_path(&self, slot: &SceneSlot, req: &Request) -> Option<std::path::PathBuf> {
        let dir = self.config.render_cache_dir.as_ref()?;
        let key = format!(
            "{}|{:?}|{:?}|{}",
            slot.disk_key.as_ref()?,
            req.sensor,
            req.roi,
            req.lens_position_steps,
        );
        // FNV-1a, 64 bits: stable across runs and builds (std's hasher is not).
        let h = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        });
        Some(dir.join(format!("radiance-{h:016x}.f32")))
    }

    /// Whether the radiance at `lens_position_steps` (last request's geometry) is cached; if
    /// not, render it on a background thread (once per key) and say false.
    fn ready_or_render(self: &Arc<Self>, lens_position_steps: i64) -> bool {
        let (sensor, roi) = match self.geometry.lock() {
            Ok(g) => *g,
            Err(_) => return true,
        };
        let req = Request {
            lens_position_steps,
            sensor,
            roi,
        };
        let key = render_key(self.slot().generation, &req);
        if let Ok(cache) = self.cache.lock() {
            if cache.radiance.contains_key(&key) {
                return true;
            }
        }
        let Ok(mut pending) = self.pending.lock() else {
            return true;
        };
        if pending.insert(key) {
            let core = Arc::clone(self);
            let spawned = std::thread::Builder::new()
                .name("sim-render".into())
                .spawn(move || {
                    // Cleared also if the render panics, or the position would wait forever.
                    let _clear = ClearPending(&core, key);
                    core.radiance(&req);
                });
            if spawned.is_err() {
                // No thread: let the fill callback render it (on the camera's thread).
                pending.remove(&key);
                return true;
            }
        }
        false
    }
}

/// Removes a render key from `pending` when dropped.
struct ClearPending<'a>(&'a Core, RenderKey);

impl Drop for ClearPending<'_> {
    fn drop(&mut self) {
        if let Ok(mut p) = self.0.pending.lock() {
            p.remove(&self.1);
        }
    }
}

impl FillState {
    fn register(&self, address: u32) -> u32 {
        let mut value = 0u32;
        // SAFETY: `fake` is the live fake camera owning this state (see `SimCamera::drop`).
        unsafe { aravis_sys::arv_fake_camera_read_register(self.fake, address, &mut value) };
        value
    }

    fn payload(&self) -> usize {
        // SAFETY: as above.
        unsafe { aravis_sys::arv_fake_camera_get_payload(self.fake) }
    }

    /// The frame bytes (GenICam layout: Mono16 little-endian) for one request.
    fn frame_bytes(
        &self,
        req: &Request,
        exposure_us: u32,
        gain_raw: u32,
        pixel_format: u32,
        format: SimFormat,
        frame_id: u64,
    ) -> Arc<Vec<u8>> {
        let slot = self.core.slot();
        let key: FrameKey = (
            render_key(slot.generation, req),
            exposure_us,
            gain_raw,
            pixel_format,
        );
        if !self.core.config.noise {
            if let Ok(cache) = self.core.cache.lock() {
                if let Some(f) = cache.frames.get(&key) {
                    self.core.stats.cache_hits.fetch_add(1, Ordering::Relaxed);
                    return f.clone();
                }
            }
        }
        let radiance = self.core.radiance(req);
        let exposure = Exposure {
            exposure_us: exposure_us as f64,
            gain_db: gain_raw as f64,
        };
        let bytes = Arc::new(sensor_bytes(
            &radiance,
            &slot.scene.file.sensor,
            exposure,
            format,
            self.core.config.noise,
            self.core.config.seed,
            frame_id,
        ));
        if !self.core.config.noise {
            if let Ok(mut cache) = self.core.cache.lock() {
                if cache.frames.insert(key, bytes.clone()).is_none() {
                    cache.frames_order.push_back(key);
                }
                while cache.frames.len() > self.core.config.cache_capacity.max(1) {
                    match cache.frames_order.pop_front() {
                        Some(old) => {
                            cache.frames.remove(&old);
                        }
                        None => break,
                    }
                }
            }
        }
        bytes
    }
}

/// A cached render: "FRAD", width and height (u32 LE), then RGB f32 LE. None if absent or not
/// one (a truncated or foreign file is re-rendered).
fn read_radiance(path: &std::path::Path) -> Option<Radiance> {
    let bytes = std::fs::read(path).ok()?;
    let (head, body) = bytes.split_at_checked(12)?;
    if &head[..4] != b"FRAD" {
        return None;
    }
    let width = u32::from_le_bytes(head[4..8].try_into().ok()?) as usize;
    let height = u32::from_le_bytes(head[8..12].try_into().ok()?) as usize;
    if body.len() != width.checked_mul(height)?.checked_mul(12)? {
        return None;
    }
    let rgb = body
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Some(Radiance { width, height, rgb })
}

/// Write a render for [`read_radiance`], atomically (a temporary file renamed into place).
fn write_radiance(path: &std::path::Path, r: &Radiance) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut bytes = Vec::with_capacity(12 + r.rgb.len() * 4);
    bytes.extend_from_slice(b"FRAD");
    bytes.extend_from_slice(&(r.width as u32).to_le_bytes());
    bytes.extend_from_slice(&(r.height as u32).to_le_bytes());
    for v in &r.rgb {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, &bytes)?;
    std::fs::rename(&tmp, path)
}

/// Render the ROI `(x, y, w, h)` of a `sensor`-sized sensor over the scene's field of view.
fn render_roi(
    scene: &Scene,
    config: &SimCameraConfig,
    lens_position_steps: i64,
    sensor: (u32, u32),
    roi: (u32, u32, u32, u32),
) -> Radiance {
    let full = LensCamera::new(scene, Some(sensor.0), Some(sensor.1));
    let camera = LensCamera {
        width_px: roi.2 as usize,
        height_px: roi.3 as usize,
        principal_point_px: [
            full.principal_point_px[0] - roi.0 as f64,
            full.principal_point_px[1] - roi.1 as f64,
        ],
        ..full
    };
    let focus_m = focus_distance_m(
        lens_position_steps,
        camera.focal_length_m,
        config.steps_per_mm,
    )
    .min(1.0e6);
    let renderer = Renderer::new(scene, camera, config.samples.max(1));
    let s = sensor_distance_m(
        lens_position_steps,
        camera.focal_length_m,
        config.steps_per_mm,
    );
    let shift = SensorWarp::jitter(
        config.jitter_px,
        &[config.seed, 0x6a17_7e12, lens_position_steps as u64],
    );
    let (warp, _) = SensorWarp::breathing(s, camera.focal_length_m, config.breathing_factor, shift);
    renderer.render_defocus(
        focus_m,
        config.seed,
        lens_position_steps as u64,
        scene.file.sensor.vignetting,
        warp,
    )
}

/// Apply the sensor model and pack the result in the GenICam pixel layout of `format`.
fn sensor_bytes(
    radiance: &Radiance,
    base: &SensorSpec,
    exposure: Exposure,
    format: SimFormat,
    noise: bool,
    seed: u64,
    frame_id: u64,
) -> Vec<u8> {
    let mut sensor = base.clone();
    sensor.color = matches!(format, SimFormat::Rgb8 | SimFormat::Bayer8(_));
    sensor.bit_depth = match format {
        SimFormat::Mono16 if base.bit_depth > 8 => base.bit_depth,
        SimFormat::Mono16 => 16,
        _ => 8,
    };
    let img = expose(radiance, &sensor, exposure, noise, seed, frame_id);
    pack(&img, format)
}

/// Pack an exposed image (grey or RGB) as the bytes of `format`.
fn pack(img: &Image, format: SimFormat) -> Vec<u8> {
    match (&img.data, format) {
        (PixelData::U16(d), _) => d.iter().flat_map(|v| v.to_le_bytes()).collect(),
        (PixelData::U8(d), SimFormat::Bayer8(cfa)) if img.channels == 3 => {
            let (w, h) = (img.width, img.height);
            let mut out = Vec::with_capacity(w * h);
            for y in 0..h {
                for x in 0..w {
                    let c = cfa[(y & 1) * 2 + (x & 1)];
                    out.push(d[(y * w + x) * 3 + c]);
                }
            }
            out
        }
        (PixelData::U8(d), _) => d.clone(),
    }
}

/// The fill callback Aravis calls on the fake camera's thread for every frame.
unsafe extern "C" fn fill_pattern(
    buffer: *mut aravis_sys::ArvBuffer,
    data: *mut c_void,
    exposure_us: u32,
    gain_raw: u32,
    pixel_format: aravis_sys::ArvPixelFormat,
) {
    if buffer.is_null() || data.is_null() {
        return;
    }
    // SAFETY: `data` is the boxed `FillState` registered in `SimCamera::start`, alive until the
    // callback is unregistered in `SimCamera::drop`.
    let state = unsafe { &*(data as *const FillState) };
    let mut size = 0usize;
    // SAFETY: `buffer` is the fake camera's live frame buffer.
    let ptr = unsafe { aravis_sys::arv_buffer_get_data(buffer, &mut size) };
    let frame_id = unsafe { aravis_sys::arv_buffer_get_frame_id(buffer) };
    if ptr.is_null() {
        state.core.stats.errors.fetch_add(1, Ordering::Relaxed);
        return;
    }
    // Never unwind into C.
    let filled = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let format = SimFormat::from_pfnc(pixel_format)?;
        let req = Request {
            lens_position_steps: (state.lens)(),
            sensor: (
                state.register(reg::SENSOR_WIDTH),
                state.register(reg::SENSOR_HEIGHT),
            ),
            roi: (
                state.register(reg::X_OFFSET),
                state.register(reg::Y_OFFSET),
                state.register(reg::WIDTH),
                state.register(reg::HEIGHT),
            ),
        };
        if req.roi.2 == 0 || req.roi.3 == 0 || req.sensor.0 == 0 || req.sensor.1 == 0 {
            return None;
        }
        if let Ok(mut g) = state.core.geometry.lock() {
            *g = (req.sensor, req.roi);
        }
        state
            .core
            .stats
            .last_lens_position_steps
            .store(req.lens_position_steps, Ordering::Relaxed);
        Some(state.frame_bytes(&req, exposure_us, gain_raw, pixel_format, format, frame_id))
    }));
    match filled {
        Ok(Some(bytes)) => {
            // The buffer was checked by Aravis to hold at least the camera's payload (its
            // reported size is still 0 here): write at most that much.
            let expected = state.payload();
            let n = bytes.len().min(expected);
            // SAFETY: `ptr` points at an allocation of at least `payload()` bytes.
            unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), ptr, n) };
            if bytes.len() < expected {
                // A format whose payload the sensor model does not fill (never expected).
                state.core.stats.errors.fetch_add(1, Ordering::Relaxed);
            }
            state.core.stats.frames.fetch_add(1, Ordering::Relaxed);
        }
        _ => {
            state.core.stats.errors.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// See [`SimCamera::prefetcher`].
#[derive(Clone)]
pub struct Prefetcher(Arc<Core>);

impl Prefetcher {
    /// Whether the frame at `lens_position_steps` is rendered; if not, starts rendering it.
    pub fn ready_or_render(&self, lens_position_steps: i64) -> bool {
        self.0.ready_or_render(lens_position_steps)
    }
}

/// A running simulated GigE Vision camera.
pub struct SimCamera {
    gv: Option<aravis::GvFakeCamera>,
    fake: Option<aravis::FakeCamera>,
    state: Box<FillState>,
}

// SAFETY: the Aravis objects are Send; the state is Send + Sync (see `FillState`).
unsafe impl Send for SimCamera {}

impl SimCamera {
    /// Start the fake camera on `config.address` with frames rendered from `scene`.
    pub fn start(
        scene: Arc<Scene>,
        lens: LensPositionSource,
        config: SimCameraConfig,
    ) -> Result<Self, SimCameraError> {
        if !(config.steps_per_mm > 0.0 && config.steps_per_mm.is_finite()) {
            return Err(SimCameraError::Invalid(format!(
                "steps_per_mm {} must be positive",
                config.steps_per_mm
            )));
        }
        if !(0.0..=1.0).contains(&config.gvsp_lost_ratio) {
            return Err(SimCameraError::Invalid(format!(
                "packet loss ratio {} must be within [0, 1]",
                config.gvsp_lost_ratio
            )));
        }
        if config.sensor_width_px == 0 || config.sensor_height_px == 0 {
            return Err(SimCameraError::Invalid(
                "sensor size must be non-zero".into(),
            ));
        }
        if config.serial.is_empty() || config.serial.len() >= 16 {
            return Err(SimCameraError::Invalid(format!(
                "serial {:?}: 1 to 15 characters",
                config.serial
            )));
        }
        let address = config.address.to_string();
        let gv = aravis::GvFakeCamera::new_full(Some(&address), Some(&config.serial), None);
        if !gv.is_running() {
            return Err(SimCameraError::NotRunning(config.address));
        }
        let fake = gv
            .fake_camera()
            .ok_or_else(|| SimCameraError::Invalid("fake camera object missing".into()))?;
        let fake_ptr: *mut aravis_sys::ArvFakeCamera = fake.to_glib_none().0;
        let (sw, sh) = (config.sensor_width_px, config.sensor_height_px);
        fake.write_register(reg::SENSOR_WIDTH, sw);
        fake.write_register(reg::SENSOR_HEIGHT, sh);
        fake.write_register(reg::WIDTH, sw);
        fake.write_register(reg::HEIGHT, sh);
        fake.write_register(reg::X_OFFSET, 0);
        fake.write_register(reg::Y_OFFSET, 0);
        // In trigger mode the fake camera polls for triggers at this rate (default 25 Hz). Its
        // thread sleeps in whole milliseconds and spins through the last one of each period,
        // so the rate costs CPU: at 1 kHz it spun all the time (0.64 of a core, idle or not,
        // taken from the daemon it feeds on a small machine), at 200 Hz 0.19 of one; at 100 Hz
        // a trigger waits 5 ms on average, 10 at most.
        fake.set_trigger_frequency(TRIGGER_POLL_HZ);
        gv.set_gvsp_lost_ratio(config.gvsp_lost_ratio);
        let state = Box::new(FillState {
            lens,
            fake: fake_ptr,
            core: Arc::new(Core {
                scene: Mutex::new(SceneSlot {
                    generation: 0,
                    disk_key: disk_key(&scene, &config),
                    scene,
                }),
                geometry: Mutex::new(((sw, sh), (0, 0, sw, sh))),
                config,
                cache: Mutex::new(Cache::default()),
                stats: SimStats::default(),
                pending: Mutex::new(Default::default()),
            }),
        });
        // SAFETY: the state is boxed (stable address) and outlives the registration (`drop`).
        unsafe {
            aravis_sys::arv_fake_camera_set_fill_pattern(
                fake_ptr,
                Some(fill_pattern),
                &*state as *const FillState as *mut c_void,
            );
        }
        Ok(Self {
            gv: Some(gv),
            fake: Some(fake),
            state,
        })
    }

    /// Render (and cache) the full sensor at `lens_position_steps` now, so the first frame at
    /// that position costs no render on the camera's thread.
    pub fn prerender(&self, lens_position_steps: i64) {
        let s = &self.state.core;
        let req = Request {
            lens_position_steps,
            sensor: (s.config.sensor_width_px, s.config.sensor_height_px),
            roi: (0, 0, s.config.sensor_width_px, s.config.sensor_height_px),
        };
        s.radiance(&req);
    }

    pub fn set_gvsp_lost_ratio(&self, ratio: f64) -> Result<(), SimCameraError> {
        if !(0.0..=1.0).contains(&ratio) {
            return Err(SimCameraError::Invalid(format!(
                "packet loss ratio {ratio} must be within [0, 1]"
            )));
        }
        if let Some(gv) = &self.gv {
            gv.set_gvsp_lost_ratio(ratio);
        }
        Ok(())
    }

    pub fn config(&self) -> &SimCameraConfig {
        &self.state.core.config
    }

    /// A handle that asks whether a lens position's frame is rendered, and starts rendering it
    /// in the background if not: the rig's servo holds each move until it is (see
    /// `SimServoHandle::set_settle_gate`), so the fake camera's thread, which also answers the
    /// client's control packets and heartbeats, does not spend seconds in a render. It renders
    /// the geometry (sensor, ROI) of the last frame request: the first frame after an ROI
    /// change, and free-run frames taken while the lens moves, still render on that thread.
    /// Render `scene` from now on (the control channel's `target`): the frames of the old one
    /// leave the memory cache, and a render of it still running is never served.
    pub fn set_scene(&self, scene: Arc<Scene>) {
        let core = &self.state.core;
        if let Ok(mut slot) = core.scene.lock() {
            slot.generation += 1;
            slot.disk_key = disk_key(&scene, &core.config);
            slot.scene = scene;
        }
        if let Ok(mut cache) = core.cache.lock() {
            *cache = Cache::default();
        }
    }

    pub fn prefetcher(&self) -> Prefetcher {
        Prefetcher(Arc::clone(&self.state.core))
    }

    pub fn stats(&self) -> SimCameraStats {
        let s = &self.state.core.stats;
        SimCameraStats {
            frames: s.frames.load(Ordering::Relaxed),
            renders: s.renders.load(Ordering::Relaxed),
            cache_hits: s.cache_hits.load(Ordering::Relaxed),
            disk_hits: s.disk_hits.load(Ordering::Relaxed),
            errors: s.errors.load(Ordering::Relaxed),
            last_lens_position_steps: s.last_lens_position_steps.load(Ordering::Relaxed),
        }
    }
}

impl Drop for SimCamera {
    fn drop(&mut self) {
        if let Some(fake) = &self.fake {
            // Back to the built-in pattern: Aravis swaps it under the fill mutex, so once this
            // returns our callback is not running and will not run again.
            unsafe {
                aravis_sys::arv_fake_camera_set_fill_pattern(
                    fake.to_glib_none().0,
                    None,
                    std::ptr::null_mut(),
                )
            };
        }
        self.fake = None;
        // Stops the camera's thread and closes its sockets.
        self.gv = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lens_mapping_round_trips_and_focuses_infinity_at_zero() {
        let f = 0.025;
        assert!(focus_distance_m(0, f, 1000.0).is_infinite());
        for n in [1, 50, 300, 641, 2000, 20_000] {
            let z = focus_distance_m(n, f, 1000.0);
            assert!(z.is_finite() && z > f);
            let back = lens_position_for_focus(z, f, 1000.0);
            assert!((back - n as f64).abs() < 1e-6, "{n} steps → {z} m → {back}");
        }
        // The test scene's plane at 1 m: s = 25·1000/975 mm, 0.641 mm out → 641 steps.
        assert!((lens_position_for_focus(1.0, f, 1000.0) - 641.03).abs() < 0.01);
        assert!(focus_distance_m(-5, f, 1000.0).is_infinite());
        // Further from the sensor focuses nearer.
        assert!(focus_distance_m(900, f, 1000.0) < focus_distance_m(300, f, 1000.0));
    }

    #[test]
    fn bayer_packing_picks_the_pattern_colour() {
        let img = Image::from_u8(2, 2, 3, (0..12).collect()).unwrap();
        // RGGB: (0,0) R, (0,1) G, (1,0) G, (1,1) B.
        let packed = pack(&img, SimFormat::Bayer8([0, 1, 1, 2]));
        assert_eq!(packed, vec![0, 4, 7, 11]);
        let packed = pack(&img, SimFormat::Bayer8([2, 1, 1, 0]));
        assert_eq!(packed, vec![2, 4, 7, 9]);
    }

    #[test]
    fn cached_render_round_trips_and_rejects_a_truncated_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/r.f32");
        let r = Radiance {
            width: 3,
            height: 2,
            rgb: (0..18).map(|i| i as f32 * 0.25 - 1.0).collect(),
        };
        write_radiance(&path, &r).unwrap();
        let back = read_radiance(&path).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        assert_eq!(back.rgb, r.rgb);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        assert!(read_radiance(&path).is_none());
        std::fs::write(&path, b"FRA").unwrap();
        assert!(read_radiance(&path).is_none());
    }

    #[test]
    fn mono16_packs_little_endian() {
        let img = Image::from_u16(2, 1, 1, vec![0x1234, 0xabcd]).unwrap();
        assert_eq!(pack(&img, SimFormat::Mono16), vec![0x34, 0x12, 0xcd, 0xab]);
    }

    #[test]
    fn pixel_format_codes_map_to_sensor_formats() {
        use aravis_sys::*;
        assert_eq!(
            SimFormat::from_pfnc(ARV_PIXEL_FORMAT_MONO_8),
            Some(SimFormat::Mono8)
        );
        assert_eq!(
            SimFormat::from_pfnc(ARV_PIXEL_FORMAT_MONO_16),
            Some(SimFormat::Mono16)
        );
        assert_eq!(
            SimFormat::from_pfnc(ARV_PIXEL_FORMAT_RGB_8_PACKED),
            Some(SimFormat::Rgb8)
        );
        assert!(SimFormat::from_pfnc(0).is_none());
    }
}
