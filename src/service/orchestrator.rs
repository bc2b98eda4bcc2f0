//! Capture orchestration: for each queued capture, move the lens through the planned focus
//! positions, wait for MoveDone and settle, acquire each frame and store it; then hand the
//! complete stack to the bounded reconstruction pool, so capture N+1 can start while N is
//! processed.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::json;
use tokio::sync::{mpsc, Mutex, Semaphore};
use tracing::Instrument;

use super::api::{AppState, Job};
use super::db::blocking;
use super::events::{Event, Step};
use super::metrics::Metrics;
use super::request::Output;
use super::streaming::{self, Ended, Streaming};
use crate::acquire;
use crate::camera::{Camera, CameraConfig};
use crate::detect::merge::{merge, FrameDetections, MergeParams, Target};
use crate::detect::Detector;
use crate::products::{
    AlternativeRecord, ReconstructJob, TargetOrigin, TargetRecord, TargetsDoc, TargetsSource,
};
use crate::servo::ServoHandle;
use crate::stack::{CameraManifest, FrameManifest, Manifest};
use crate::store::{CaptureId, CaptureState, StoreError};

/// The hardware, reached only through the drivers' async handles. The camera is `None` until
/// its first connection (its driver reconnects on its own after that).
pub struct Devices {
    pub servo: ServoHandle,
    pub camera: Mutex<Option<Camera>>,
    /// The configuration the camera was opened with; captures change exposure and gain.
    pub camera_config: CameraConfig,
    /// The detector (uplink), created once at start when a model is configured; it runs on
    /// each frame as it arrives, while the lens moves to the next position.
    pub detector: Option<Arc<std::sync::Mutex<Detector>>>,
    /// The open camera's live counters and its settings, readable while a capture holds
    /// `camera` (for `/v1/device` and `/metrics`).
    pub camera_view: std::sync::Mutex<Option<CameraView>>,
}

/// What the device watcher shows of the camera without locking it.
#[derive(Debug, Clone)]
pub struct CameraView {
    pub stats: crate::camera::StatsHandle,
    pub settings: serde_json::Value,
}

impl Devices {
    /// Record the camera's counters and settings for the watcher (on open and on reconfigure).
    pub fn show_camera(&self, camera: &crate::camera::Camera) {
        if let Ok(mut v) = self.camera_view.lock() {
            *v = Some(CameraView {
                stats: camera.stats_handle(),
                settings: serde_json::to_value(camera.opened_settings()).unwrap_or_default(),
            });
        }
    }
}

/// Answer preview requests one at a time, each with a fresh frame, only while no capture or
/// sweep holds the camera (those lock it for their whole acquisition; a preview waits for
/// nothing and takes nothing from them).
pub async fn answer_previews(
    devices: Arc<Devices>,
    mut requests: mpsc::Receiver<super::api::PreviewReply>,
) {
    use super::api::PreviewError;
    while let Some(reply) = requests.recv().await {
        // Its client has gone: take no frame for nobody.
        if reply.is_closed() {
            continue;
        }
        let answer = match devices.camera.try_lock() {
            Err(_) => Err(PreviewError::Busy),
            Ok(camera) => match camera.as_ref() {
                None => Err(PreviewError::NoCamera),
                Some(camera) => camera
                    .capture()
                    .await
                    .map(|f| f.image)
                    .map_err(|e| PreviewError::Camera(e.to_string())),
            },
        };
        // The client may have hung up meanwhile: then nobody wants the frame.
        reply.send(answer).ok();
    }
}

/// A stack on disk, ready for the pool.
struct Acquired {
    /// The reconstruction the request asked for (None: a capture re-run after a restart, whose
    /// job is read back from its directory).
    job: Option<ReconstructJob>,
    timings: Timings,
    /// `detections.json` (targets merged from the per-frame detections), when a detector ran.
    detections: Option<std::path::PathBuf>,
    /// The reconstruction fed while acquiring (direct path, a pool slot free at the start).
    stream: Option<Streaming>,
    /// When the last frame arrived (None: re-run after a restart).
    last_frame_at: Option<Instant>,
}

/// One frame's detections, computed beside the acquisition (frame index and scale are set
/// once the stack is on disk).
struct FrameResult {
    file: String,
    detections: FrameDetections,
    busy_s: f64,
}

fn detect_frame(
    detector: &std::sync::Mutex<Detector>,
    file: String,
    img: &crate::imageio::Image,
) -> Result<FrameResult, String> {
    let t = Instant::now();
    let mut d = detector
        .lock()
        .map_err(|_| "the detector panicked on an earlier frame".to_string())?;
    let detections = d
        .frame_detections(0, 1.0, img)
        .map_err(|e| format!("{file}: {e}"))?;
    Ok(FrameResult {
        file,
        detections,
        busy_s: t.elapsed().as_secs_f64(),
    })
}

/// Wait for the per-frame detections and merge them into targets across the stack (the
/// paper's union of each target's boxes), written as `detections.json` in the format of
/// `focusd detect --stack DIR --json`.
async fn merge_detections(
    state: &AppState,
    devices: &Devices,
    id: CaptureId,
    pending: Vec<tokio::task::JoinHandle<Result<FrameResult, String>>>,
    timings: &mut Timings,
) -> Result<Option<std::path::PathBuf>, String> {
    let Some(detector) = &devices.detector else {
        return Ok(None);
    };
    let t = Instant::now();
    let mut results = Vec::with_capacity(pending.len());
    for h in pending {
        let r = h.await.map_err(|e| format!("detection task: {e}"))??;
        timings.detect_busy_s += r.busy_s;
        results.push(r);
    }
    let dir = state.inner().store.capture_dir(id);
    let stack = blocking(|| crate::stack::Stack::open(&dir))
        .map_err(|e| format!("reading the stack back: {e}"))?;
    let mut per_frame = Vec::with_capacity(results.len());
    for r in results {
        let Some(k) = stack
            .frames
            .iter()
            .position(|f| f.path.file_name().is_some_and(|n| n == r.file.as_str()))
        else {
            return Err(format!("{} is not in the stack", r.file));
        };
        per_frame.push(FrameDetections {
            frame: k,
            scale: stack.frames[k].scale,
            ..r.detections
        });
    }
    let path = blocking(|| {
        let d = detector
            .lock()
            .map_err(|_| "the detector panicked".to_string())?;
        let params = merge_params(&d, &stack);
        write_detections(state, id, &d, &stack, merge(&per_frame, &params))
    })?;
    timings.detect_s = t.elapsed().as_secs_f64();
    state
        .inner()
        .metrics
        .observe("detect", timings.detect_busy_s);
    Ok(Some(path))
}

/// The merge of the paper's uplink with the detector's own confidence threshold.
fn merge_params(d: &Detector, stack: &crate::stack::Stack) -> MergeParams {
    MergeParams {
        principal_point_px: stack.camera.principal_point_px,
        min_score: d.config().confidence_threshold(),
        ..MergeParams::default()
    }
}

/// Store the merged targets as `detections.json` (the format of `focusd detect --stack DIR
/// --json`, which `focusd reconstruct --targets` reads); returns its path.
fn write_detections(
    state: &AppState,
    id: CaptureId,
    d: &Detector,
    stack: &crate::stack::Stack,
    targets: Vec<Target>,
) -> Result<std::path::PathBuf, String> {
    let name = |c: usize| d.class_name(c);
    let doc = TargetsDoc {
        source: TargetOrigin::Detector,
        note: None,
        stack: None,
        reference_frame: Some(stack.reference),
        frame_count: Some(stack.frames.len()),
        class_filter: Vec::new(),
        targets: targets
            .into_iter()
            .map(|t| TargetRecord {
                best_score: Some(t.best_score),
                frames: t.frames,
                sharpest_frame: Some(t.sharpest_frame),
                alternatives: t
                    .alternatives
                    .iter()
                    .map(|a| AlternativeRecord {
                        class: name(a.class_id),
                        class_id: a.class_id,
                        best_score: a.best_score,
                        frames: a.frames.clone(),
                    })
                    .collect(),
                ..TargetRecord::new(name(t.class_id), Some(t.class_id), t.bbox)
            })
            .collect(),
    };
    let doc = serde_json::to_string(&doc).map_err(|e| format!("encoding detections.json: {e}"))?;
    let store = &state.inner().store;
    store
        .write_file(id, "detections.json", doc.as_bytes())
        .map_err(|e| format!("storing detections.json: {e}"))?;
    Ok(store.capture_dir(id).join("detections.json"))
}

/// Detect on every frame of a stored stack and merge (captures re-run after a restart,
/// whose frames were not seen as they arrived).
fn detect_stored_stack(
    state: &AppState,
    id: CaptureId,
    detector: &std::sync::Mutex<Detector>,
) -> Result<std::path::PathBuf, String> {
    let stack = crate::stack::Stack::open(&state.inner().store.capture_dir(id))
        .map_err(|e| format!("reading the stack: {e}"))?;
    let mut d = detector
        .lock()
        .map_err(|_| "the detector panicked".to_string())?;
    let params = merge_params(&d, &stack);
    let targets = d.detect_stack(&stack, &params).map_err(|e| e.to_string())?;
    write_detections(state, id, &d, &stack, targets)
}

/// Per-capture stage timings (seconds), written as `timings.json`.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct Timings {
    pub queued_s: f64,
    pub move_s: f64,
    pub exposure_s: f64,
    pub transfer_s: f64,
    pub store_s: f64,
    /// Detection time not hidden behind the lens moves (waiting for the last frames, merging).
    pub detect_s: f64,
    /// Inference time over all frames, overlapped with the acquisition.
    pub detect_busy_s: f64,
    pub reconstruct_s: f64,
    pub total_s: f64,
    /// From the last frame's arrival to the products (what streaming shortens).
    pub after_last_frame_s: f64,
    /// Whether the reconstruction was fed frame by frame while acquiring.
    pub streamed: bool,
}

/// Run captures one at a time until the queue closes. `requeue`: complete stacks left
/// `processing` when focusd stopped; they go to the same bounded pool first.
pub async fn run(
    state: AppState,
    devices: Arc<Devices>,
    mut queue: mpsc::Receiver<Job>,
    mut calibrations: mpsc::Receiver<super::calibration::SweepJob>,
    requeue: Vec<CaptureId>,
) {
    let pool = Arc::new(Semaphore::new(state.inner().config.server.workers.max(1)));
    for id in requeue {
        let acquired = Acquired {
            job: None,
            timings: Timings::default(),
            detections: None,
            stream: None,
            last_frame_at: None,
        };
        let (st, pool, det) = (state.clone(), pool.clone(), devices.detector.clone());
        let span = tracing::info_span!("capture", %id);
        tokio::spawn(
            async move {
                process(st.clone(), pool, id, acquired, det).await;
                settle_size(&st, id);
            }
            .instrument(span),
        );
    }
    loop {
        // Calibration sweeps and acquisitions take turns on the devices, never both at once.
        let job = tokio::select! {
            job = queue.recv() => job,
            Some(sweep) = calibrations.recv() => {
                super::calibration::run_job(&state, &devices, sweep)
                    .instrument(tracing::info_span!("calibration", distance_m = sweep.distance_m))
                    .await;
                continue;
            }
        };
        let Some(job) = job else { break };
        let id = job.id;
        let span = tracing::info_span!("capture", %id);
        match acquire_stack(&state, &devices, &job, &pool)
            .instrument(span.clone())
            .await
        {
            Ok(Some(acquired)) => {
                let (st, pool, det) = (state.clone(), pool.clone(), devices.detector.clone());
                tokio::spawn(
                    async move {
                        process(st.clone(), pool, id, acquired, det).await;
                        settle_size(&st, id);
                    }
                    .instrument(span),
                );
            }
            Ok(None) => {
                tracing::info!("capture cancelled during acquisition");
                settle_size(&state, id);
            }
            Err(reason) => fail(&state, id, &reason),
        }
    }
}

/// Measure a cancelled capture's bytes again once its work has stopped. Its final state
/// recorded them already, but a cancel can arrive while a frame or the reconstruction's
/// outputs are still being written; retention must count what is left. (Every other final
/// state is set after the last write, so its size stands.)
fn settle_size(state: &AppState, id: CaptureId) {
    let store = &state.inner().store;
    if !matches!(store.get(id), Ok(r) if r.state == CaptureState::Cancelled) {
        return;
    }
    match store.update_size(id) {
        Ok(_) | Err(StoreError::NotFound(_)) => {}
        Err(e) => tracing::warn!(error = %e, "could not measure the capture's size"),
    }
}

fn publish(
    state: &AppState,
    id: CaptureId,
    s: CaptureState,
    stage: &str,
    done: u32,
    total: u32,
    error: Option<String>,
) {
    state.inner().events.publish(Event {
        capture: id,
        state: s,
        stage: stage.into(),
        frames_done: done,
        frames_total: total,
        error,
        step: None,
    });
}

fn fail(state: &AppState, id: CaptureId, reason: &str) {
    let store = &state.inner().store;
    match store.set_state(id, CaptureState::Failed, Some(reason)) {
        Ok(()) => {}
        // Cancelled (or deleted) meanwhile: that answer stands; this failure is its echo.
        Err(StoreError::Transition { from, .. }) => {
            tracing::info!(%reason, state = %from, "capture ended before this failure");
            return;
        }
        Err(StoreError::NotFound(_)) => {
            tracing::info!(%reason, "capture deleted before this failure");
            return;
        }
        Err(e) => tracing::error!(error = %e, %reason, "could not record the failure"),
    }
    tracing::warn!(%reason, "capture failed");
    Metrics::inc(&state.inner().metrics.captures_failed);
    publish(
        state,
        id,
        CaptureState::Failed,
        "failed",
        0,
        0,
        Some(reason.to_string()),
    );
}

/// Resolves once the capture is cancelled (or deleted); polled, as the API writes the state.
async fn wait_cancelled(state: &AppState, id: CaptureId) {
    loop {
        tokio::time::sleep(Duration::from_millis(200)).await;
        if cancelled(state, id) {
            return;
        }
    }
}

fn cancelled(state: &AppState, id: CaptureId) -> bool {
    matches!(
        state.inner().store.get(id).map(|r| r.state),
        Ok(CaptureState::Cancelled) | Err(_)
    )
}

/// Acquire the stack of `job` into its capture directory. `Ok(None)`: cancelled.
async fn acquire_stack(
    state: &AppState,
    devices: &Devices,
    job: &Job,
    pool: &Arc<Semaphore>,
) -> Result<Option<Acquired>, String> {
    let inner = state.inner();
    let store = &inner.store;
    let id = job.id;
    let t0 = Instant::now();
    let mut timings = Timings {
        queued_s: store
            .get(id)
            .map(|r| (now_ms() - r.created_unix_ms).max(0) as f64 / 1000.0)
            .unwrap_or(0.0),
        ..Default::default()
    };
    if cancelled(state, id) {
        return Ok(None);
    }
    let cal = inner.config.calibration().map_err(|e| e.to_string())?;
    let frames = acquire::plan(&job.plan.focus, &cal).map_err(|e| e.to_string())?;
    let total = frames.len() as u32;
    store
        .set_state(id, CaptureState::Acquiring, None)
        .map_err(|e| e.to_string())?;
    publish(state, id, CaptureState::Acquiring, "homing", 0, total, None);
    devices
        .servo
        .wait_ready(Duration::from_secs(30))
        .await
        .map_err(|e| format!("servo not ready: {e}"))?;
    let mut camera = devices.camera.lock().await;
    let Some(camera) = camera.as_mut() else {
        return Err("camera not connected".into());
    };
    let settings = camera.opened_settings();
    if (settings.exposure_us - job.plan.exposure_us).abs() > 0.5
        || (settings.gain_db - job.plan.gain_db).abs() > 1e-3
    {
        let mut cfg = devices.camera_config.clone();
        cfg.exposure_us = Some(job.plan.exposure_us);
        cfg.gain_db = Some(job.plan.gain_db);
        camera
            .configure(cfg)
            .await
            .map_err(|e| format!("camera: setting exposure and gain: {e}"))?;
        devices.show_camera(camera);
    }
    let camera_before = camera.stats();
    let c = &inner.config.camera;
    let camera_manifest = CameraManifest {
        width_px: 0,
        height_px: 0,
        pixel_pitch_um: c.pixel_pitch_um,
        focal_length_mm: c.focal_length_mm,
        f_number: c.f_number,
        principal_point_px: None,
    };
    let frame_manifest =
        |k: usize, f: &acquire::PlannedFrame, exposure_us, gain_db| FrameManifest {
            file: format!("frame_{k:02}.png").into(),
            focus_distance_m: Some(f.focus_distance_m),
            focus_index: None,
            scale: None,
            lens_position_steps: Some(f.lens_position_steps),
            exposure_us: Some(exposure_us),
            gain_db: Some(gain_db),
        };
    // Direct-path captures reconstruct as the frames arrive, when the pool has a free slot
    // now (otherwise from the stored stack once one frees up).
    let stream = (job.plan.job.params.method == crate::reconstruct::Method::Direct)
        .then(|| pool.clone().try_acquire_owned().ok())
        .flatten()
        .map(|permit| {
            let mut planned: Vec<FrameManifest> = frames
                .iter()
                .enumerate()
                .map(|(k, f)| frame_manifest(k, f, job.plan.exposure_us, job.plan.gain_db))
                .collect();
            set_measured_scales(&cal, &mut planned);
            let plan = streaming::Plan {
                id,
                manifest: Manifest {
                    schema: crate::stack::SCHEMA_VERSION,
                    camera: camera_manifest.clone(),
                    truth: None,
                    frames: planned,
                },
                job: job.plan.job.clone(),
                counts: (total, total),
            };
            Streaming::start(state, plan, permit)
        });
    let mut manifest_frames: Vec<Option<FrameManifest>> = vec![None; frames.len()];
    let mut pending = Vec::new();
    let want_targets = job.plan.job.wants(Output::Targets);
    let mut writes = std::collections::VecDeque::new();
    let mut size = (0u32, 0u32);
    let mut last_frame_at = Instant::now();
    // Far to near: the reference (the farthest-focused frame) first, so that a stream can
    // register each frame to the one before it as it arrives.
    for (done, (k, f)) in frames.iter().enumerate().rev().enumerate() {
        if cancelled(state, id) {
            // The frames in flight land before the capture's size is settled.
            for h in writes {
                if let Err(e) = stored(h).await {
                    tracing::debug!(error = %e, "a frame of the cancelled capture not stored");
                }
            }
            return Ok(None);
        }
        let t_move = Instant::now();
        let steps = i32::try_from(f.lens_position_steps)
            .map_err(|_| format!("lens position {} out of range", f.lens_position_steps))?;
        devices
            .servo
            .move_to(steps)
            .await
            .map_err(|e| format!("frame {k}: moving the lens to {steps} steps: {e}"))?;
        tokio::time::sleep(Duration::from_millis(inner.config.servo.settle_ms)).await;
        let move_s = t_move.elapsed().as_secs_f64();
        timings.move_s += move_s;
        inner.metrics.observe("move", move_s);
        let t_grab = Instant::now();
        let frame = camera
            .capture()
            .await
            .map_err(|e| format!("frame {k}: camera: {e}"))?;
        let grab_s = t_grab.elapsed().as_secs_f64();
        let exposure_s = frame.meta.exposure_us / 1e6;
        timings.exposure_s += exposure_s.min(grab_s);
        timings.transfer_s += (grab_s - exposure_s).max(0.0);
        inner.metrics.observe("exposure", exposure_s);
        inner
            .metrics
            .observe("transfer", (grab_s - exposure_s).max(0.0));
        last_frame_at = Instant::now();
        let name = format!("frame_{k:02}.png");
        if let Some(s) = &stream {
            s.frame(k, frame.image.clone());
        }
        if let (Some(det), true) = (&devices.detector, want_targets) {
            // Uplink on this frame while the lens moves on to the next one.
            let (det, img, file) = (det.clone(), frame.image.clone(), name.clone());
            pending.push(tokio::task::spawn_blocking(move || {
                detect_frame(&det, file, &img)
            }));
        }
        size = (frame.image.width as u32, frame.image.height as u32);
        // PNG encoding and the fsync'd write run on the blocking pool while the lens moves on;
        // at most one frame waits behind the one being written (memory stays bounded, and a
        // full disk stops the capture at the next frame).
        let (st, file, img) = (state.clone(), name.clone(), frame.image);
        writes.push_back(tokio::task::spawn_blocking(move || {
            let t = Instant::now();
            let png = crate::imageio::encode_png(&img)
                .map_err(|e| format!("frame {k}: encoding: {e}"))?;
            st.inner()
                .store
                .write_file(id, &file, &png)
                .map_err(|e| format!("frame {k}: storing: {e}"))?;
            Ok(t.elapsed().as_secs_f64())
        }));
        while writes.len() > 1 {
            if let Some(h) = writes.pop_front() {
                timings.store_s += stored(h).await?;
            }
        }
        manifest_frames[k] = Some(frame_manifest(
            k,
            f,
            frame.meta.exposure_us,
            frame.meta.gain_db,
        ));
        let done = done as u32 + 1;
        progress_stage(state, id, "acquiring", done);
        publish(
            state,
            id,
            CaptureState::Acquiring,
            "acquiring",
            done,
            total,
            None,
        );
    }
    // Every frame on disk before the manifest that lists them.
    for h in writes {
        timings.store_s += stored(h).await?;
    }
    // What the camera went through during this capture: the reconnects it survived.
    let during = camera.stats().since(&camera_before);
    if during.disconnects > 0 || during.timeouts > 0 || during.incomplete_buffers > 0 {
        tracing::warn!(
            disconnects = during.disconnects,
            reconnects = during.reconnects,
            timeouts = during.timeouts,
            rejected_buffers = during.incomplete_buffers,
            reacquisitions = during.reacquisitions,
            "capture survived camera trouble"
        );
    }
    if let Err(e) = store.write_file(id, "camera.json", json!(during).to_string().as_bytes()) {
        tracing::warn!(error = %e, "camera.json (the camera's counters) not stored; the stack is");
    }
    let mut manifest_frames: Vec<FrameManifest> = manifest_frames.into_iter().flatten().collect();
    set_measured_scales(&cal, &mut manifest_frames);
    let manifest = Manifest {
        schema: crate::stack::SCHEMA_VERSION,
        camera: CameraManifest {
            width_px: size.0,
            height_px: size.1,
            ..camera_manifest
        },
        truth: None,
        frames: manifest_frames,
    };
    store
        .write_file(
            id,
            crate::stack::MANIFEST_FILE,
            manifest.to_toml().as_bytes(),
        )
        .map_err(|e| format!("storing stack.toml: {e}"))?;
    if !pending.is_empty() {
        publish(
            state,
            id,
            CaptureState::Acquiring,
            "detecting",
            total,
            total,
            None,
        );
    }
    let detections = merge_detections(state, devices, id, pending, &mut timings)
        .await
        .map_err(|e| format!("detection failed (the stack is kept): {e}"))?;
    timings.total_s = t0.elapsed().as_secs_f64();
    // The job beside the stack: a re-run after a restart does what was asked.
    write_job(state, id, &job.plan.job)?;
    store
        .set_state(id, CaptureState::Processing, None)
        .map_err(|e| e.to_string())?;
    progress_stage(state, id, "queued for reconstruction", total);
    publish(
        state,
        id,
        CaptureState::Processing,
        "queued for reconstruction",
        total,
        total,
        None,
    );
    Ok(Some(Acquired {
        job: Some(job.plan.job.clone()),
        timings,
        detections,
        stream,
        last_frame_at: Some(last_frame_at),
    }))
}

/// The seconds a frame's encode-and-write task took, or why it failed.
async fn stored(h: tokio::task::JoinHandle<Result<f64, String>>) -> Result<f64, String> {
    h.await.map_err(|e| format!("storing a frame: {e}"))?
}

/// With measured breathing (`focusd calibrate`), each frame's `scale`: its magnification over
/// the reference's (the farthest-focused frame, as `stack` takes it). Without, the frames keep
/// none and the stack falls back on the thin lens.
fn set_measured_scales(cal: &acquire::Calibration, frames: &mut [FrameManifest]) {
    let farthest = frames
        .iter()
        .filter_map(|f| Some((f.focus_distance_m?, f.lens_position_steps?)))
        .max_by(|a, b| a.0.total_cmp(&b.0));
    let Some(m_ref) = farthest.and_then(|(_, p)| cal.magnification_at(p)) else {
        return;
    };
    let scales: Option<Vec<f64>> = frames
        .iter()
        .map(|f| {
            cal.magnification_at(f.lens_position_steps?)
                .map(|m| m / m_ref)
        })
        .collect();
    if let Some(scales) = scales {
        for (f, s) in frames.iter_mut().zip(scales) {
            f.scale = Some(s);
        }
    }
}

/// Reconstruct a complete stack in the bounded pool. The reconstruction runs as a child
/// `focusd reconstruct` process: a fault in it cannot take the daemon down, and its memory
/// goes back to the system when it ends.
async fn process(
    state: AppState,
    pool: Arc<Semaphore>,
    id: CaptureId,
    acquired: Acquired,
    detector: Option<Arc<std::sync::Mutex<Detector>>>,
) {
    let Acquired {
        job,
        mut timings,
        detections,
        stream,
        last_frame_at,
    } = acquired;
    // A stream holds its own slot of the pool.
    let mut permit = None;
    if stream.is_none() {
        let Ok(p) = pool.clone().acquire_owned().await else {
            return;
        };
        permit = Some(p);
    }
    let inner = state.inner();
    if cancelled(&state, id) {
        return;
    }
    let dir = inner.store.capture_dir(id);
    let mut job = match job.map_or_else(|| blocking(|| stored_job(&state, id)), Ok) {
        Ok(j) => j,
        Err(e) => return fail(&state, id, &e),
    };
    // The frames stay counted through the stages after acquisition.
    let (frames_done, frames_total) = inner
        .store
        .get(id)
        .map(|r| (r.frames_done, r.frames_total))
        .unwrap_or((0, 0));
    // Targets: none when not asked for; the uplink's targets, merged while acquiring or
    // (re-run after a restart) detected here on the stored frames; without a model,
    // class-agnostic targets from the reconstruction's depth.
    job.targets = if !job.wants(Output::Targets) {
        None
    } else if let Some(path) = detections {
        Some(TargetsSource::File(path))
    } else if let Some(det) = detector {
        let t = Instant::now();
        progress_stage(&state, id, "detecting", frames_done);
        publish(
            &state,
            id,
            CaptureState::Processing,
            "detecting",
            frames_done,
            frames_total,
            None,
        );
        let st = state.clone();
        let r = tokio::task::spawn_blocking(move || detect_stored_stack(&st, id, &det)).await;
        timings.detect_s = t.elapsed().as_secs_f64();
        timings.total_s += timings.detect_s;
        inner.metrics.observe("detect", timings.detect_s);
        match r {
            Ok(Ok(path)) => Some(TargetsSource::File(path)),
            Ok(Err(e)) => return fail(&state, id, &format!("detection failed: {e}")),
            Err(e) => return fail(&state, id, &format!("detection task: {e}")),
        }
    } else {
        Some(TargetsSource::Depth)
    };
    if let Err(e) = write_job(&state, id, &job) {
        return fail(&state, id, &e);
    }
    progress_stage(&state, id, "reconstructing", frames_done);
    publish(
        &state,
        id,
        CaptureState::Processing,
        "reconstructing",
        frames_done,
        frames_total,
        None,
    );
    let t = Instant::now();
    let counts = (frames_done, frames_total);
    if let Some(stream) = stream {
        let ended = tokio::select! {
            e = stream.finish(job.targets.clone()) => e,
            () = wait_cancelled(&state, id) => {
                tracing::info!("reconstruction stopped: the capture was cancelled");
                return;
            }
        };
        match ended {
            Ended::Done => {
                timings.streamed = true;
                timings.reconstruct_s = t.elapsed().as_secs_f64();
                return complete(&state, id, timings, last_frame_at, counts);
            }
            Ended::Invalid(reason) => {
                return fail(&state, id, &format!("reconstruction failed: {reason}"));
            }
            Ended::Broken(reason) => {
                tracing::warn!(%reason, "reconstruction while acquiring failed; reconstructing the stored stack");
            }
        }
        let Ok(p) = pool.clone().acquire_owned().await else {
            return;
        };
        permit = Some(p);
    }
    let _permit = permit;
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => return fail(&state, id, &format!("cannot find the focusd binary: {e}")),
    };
    let mut cmd = tokio::process::Command::new(&exe);
    cmd.arg("reconstruct")
        .arg(&dir)
        .arg("--out")
        .arg(&dir)
        .arg("--job")
        .arg(dir.join("job.json"))
        .args(["--progress", "json"])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true);
    // The child dies with the daemon (a `kill -9` of focusd must not leave a writer in the
    // capture directory that a restarted daemon would race).
    // SAFETY: the closure runs in the forked child before exec and only calls prctl(2),
    // which is async-signal-safe.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    // A DELETE while reconstructing stops the work: dropping the child's future kills it.
    let out = tokio::select! {
        out = run_child(&state, id, cmd, counts) => out,
        () = wait_cancelled(&state, id) => {
            tracing::info!("reconstruction stopped: the capture was cancelled");
            return;
        }
    };
    timings.reconstruct_s = t.elapsed().as_secs_f64();
    match out {
        Ok(Child::Done) => complete(&state, id, timings, last_frame_at, counts),
        Ok(Child::Failed(reason)) => fail(&state, id, &reason),
        Err(e) => fail(&state, id, &format!("cannot run the reconstruction: {e}")),
    }
}

/// The products are written: record the timings and the capture done.
fn complete(
    state: &AppState,
    id: CaptureId,
    mut timings: Timings,
    last_frame_at: Option<Instant>,
    (frames_done, frames_total): (u32, u32),
) {
    let inner = state.inner();
    inner.metrics.observe("reconstruct", timings.reconstruct_s);
    timings.total_s += timings.reconstruct_s;
    timings.after_last_frame_s = last_frame_at.map_or(0.0, |t| t.elapsed().as_secs_f64());
    inner.metrics.observe("total", timings.total_s);
    if let Err(e) =
        inner
            .store
            .write_file(id, "timings.json", json!(timings).to_string().as_bytes())
    {
        tracing::warn!(error = %e, "timings.json not stored (the products are)");
    }
    match inner.store.set_state(id, CaptureState::Done, None) {
        Ok(()) => {}
        Err(StoreError::Transition { from, .. }) => {
            tracing::info!(state = %from, "reconstruction finished after the capture ended; kept {from}");
            return;
        }
        Err(e) => {
            tracing::error!(error = %e, "could not record completion");
            return;
        }
    }
    progress_stage(state, id, "done", frames_done);
    Metrics::inc(&inner.metrics.captures_done);
    publish(
        state,
        id,
        CaptureState::Done,
        "done",
        frames_done,
        frames_total,
        None,
    );
    let c = &inner.config.storage;
    if let Err(e) = inner
        .store
        .enforce_retention(c.retention_max_captures, c.retention_max_bytes)
    {
        tracing::warn!(error = %e, "retention");
    }
}

/// Record a capture's stage; a store that cannot take it is logged, and the capture goes on
/// (its state transitions, checked elsewhere, are what matter).
fn progress_stage(state: &AppState, id: CaptureId, stage: &str, frames_done: u32) {
    if let Err(e) = state.inner().store.set_progress(id, frames_done, stage) {
        tracing::warn!(error = %e, stage, "progress not stored");
    }
}

/// Store a capture's reconstruction job as `job.json` (what its child reads).
fn write_job(state: &AppState, id: CaptureId, job: &ReconstructJob) -> Result<(), String> {
    let text = serde_json::to_vec_pretty(job).map_err(|e| format!("encoding job.json: {e}"))?;
    state
        .inner()
        .store
        .write_file(id, "job.json", &text)
        .map(|_| ())
        .map_err(|e| format!("storing job.json: {e}"))
}

/// The job of a capture re-run after a restart: its `job.json`, else (a capture stored by an
/// older focusd) its request planned again against the config.
fn stored_job(state: &AppState, id: CaptureId) -> Result<ReconstructJob, String> {
    let inner = state.inner();
    let path = inner.store.capture_dir(id).join("job.json");
    if let Ok(bytes) = std::fs::read(&path) {
        return serde_json::from_slice(&bytes)
            .map_err(|e| format!("{} is not a reconstruction job: {e}", path.display()));
    }
    let rec = inner.store.get(id).map_err(|e| e.to_string())?;
    let req = super::request::parse(rec.request.as_bytes())
        .map_err(|e| format!("the stored request: {}: {}", e.field, e.message))?;
    let plan = req
        .plan(&inner.config)
        .map_err(|e| format!("the stored request: {}: {}", e.field, e.message))?;
    Ok(plan.job)
}

/// How a reconstruction child ended.
enum Child {
    Done,
    /// Why it failed, in its own words where it said them.
    Failed(String),
}

/// One line of the child's `--progress json` stream.
#[derive(serde::Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
enum ChildLine {
    Progress {
        stage: String,
        done: u32,
        total: u32,
    },
    Done {},
    Error {
        message: String,
    },
}

/// Run the reconstruction child, relaying its progress to the event stream step by step.
async fn run_child(
    state: &AppState,
    id: CaptureId,
    mut cmd: tokio::process::Command,
    (frames_done, frames_total): (u32, u32),
) -> std::io::Result<Child> {
    use tokio::io::{AsyncBufReadExt, AsyncReadExt};
    let mut child = cmd.spawn()?;
    // Stderr (its log lines) is read beside, so a chatty child never blocks on a full pipe.
    let stderr = child.stderr.take().map(|mut e| {
        tokio::spawn(async move {
            let mut text = String::new();
            match e.read_to_string(&mut text).await {
                Ok(_) => text,
                Err(err) => format!("(stderr unreadable: {err})"),
            }
        })
    });
    let (mut done, mut error) = (false, None);
    if let Some(out) = child.stdout.take() {
        let mut lines = tokio::io::BufReader::new(out).lines();
        let mut last: Option<(String, u32)> = None;
        while let Some(line) = lines.next_line().await? {
            match serde_json::from_str::<ChildLine>(&line) {
                Ok(ChildLine::Progress {
                    stage,
                    done: k,
                    total,
                }) => {
                    // One event per step and per tenth of it: enough to watch, not a flood.
                    let tenth = (k * 10).checked_div(total).unwrap_or(0);
                    if last.as_ref() == Some(&(stage.clone(), tenth)) {
                        continue;
                    }
                    last = Some((stage.clone(), tenth));
                    state.inner().events.publish(Event {
                        capture: id,
                        state: CaptureState::Processing,
                        stage: "reconstructing".into(),
                        frames_done,
                        frames_total,
                        error: None,
                        step: Some(Step {
                            name: stage,
                            done: k,
                            total,
                        }),
                    });
                }
                Ok(ChildLine::Done {}) => done = true,
                Ok(ChildLine::Error { message }) => error = Some(message),
                Err(_) => tracing::debug!(%line, "reconstruction child: not a progress line"),
            }
        }
    }
    let status = child.wait().await?;
    let log = match stderr {
        Some(h) => h.await.unwrap_or_default(),
        None => String::new(),
    };
    if status.success() && done {
        return Ok(Child::Done);
    }
    let last_log = log
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("no output");
    Ok(Child::Failed(match error {
        Some(m) => format!("reconstruction failed: {m}"),
        None => format!("reconstruction failed ({status}): {last_log}"),
    }))
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}
