//! Calibration sweeps on the live rig: move the lens through a [`Sweep`], grab a frame at each
//! position, measure it; the math is `crate::calibrate`'s. [`Session`] is the REST API's
//! calibration (`/v1/calibrations`), swept by the orchestrator between captures.

use std::time::Duration;

use thiserror::Error;
use tokio::sync::mpsc;

use super::api::AppState;
use super::events::CalibrationEvent;
use super::orchestrator::Devices;
use crate::calibrate::{
    self, fit_peak, BreathingFrame, BreathingSweep, CalibrateError, CalibrationFile, FitSummary,
    MeasuredPoint, Peak, Sweep, SweepSample,
};
use crate::camera::Camera;
use crate::reconstruct::register::Warp;
use crate::servo::ServoHandle;

#[derive(Debug, Error)]
pub enum SweepError {
    #[error("moving the lens to {steps} steps: {message}")]
    Servo { steps: i64, message: String },
    #[error("camera at {steps} steps: {message}")]
    Camera { steps: i64, message: String },
    #[error(transparent)]
    Calibrate(#[from] CalibrateError),
}

/// What one sweep over a target found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SweepReport {
    pub peak: Peak,
    pub samples: Vec<SweepSample>,
    /// Magnifications of the frames near the peak, relative to the sharpest (None where
    /// registration trusted none).
    pub breathing: Option<BreathingSweep>,
}

/// One measured frame, for progress displays.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct SweepStep {
    pub frame: usize,
    pub lens_position_steps: i64,
    pub sharpness: f64,
}

/// Frames kept for breathing: those at least this sharp relative to the sharpest so far (the
/// rest are too blurred to register well against it).
const KEEP_FOR_BREATHING: f64 = 0.2;

/// Extra steps moved past each batch's first position before it, so that every position is
/// approached from above (larger steps), the way a near → far capture approaches its own: a
/// lead screw's backlash then puts both in the same place.
const APPROACH_STEPS: i64 = 40;

/// Sweep the lens over `travel` in front of a target and find its position of best focus
/// (`at` names the target in errors, e.g. "at 1.2 m").
pub async fn sweep(
    servo: &ServoHandle,
    camera: &Camera,
    travel: (i64, i64),
    settle: Duration,
    at: &str,
    mut progress: impl FnMut(SweepStep),
) -> Result<SweepReport, SweepError> {
    let mut sweep = Sweep::new(travel)?;
    let mut kept: Vec<(f64, BreathingFrame)> = Vec::new();
    let mut size = (0usize, 0usize);
    let mut best = 0f64;
    let mut frame = 0usize;
    let move_to = |steps: i64| async move {
        let s = i32::try_from(steps).map_err(|_| SweepError::Servo {
            steps,
            message: "out of range".into(),
        })?;
        servo
            .move_to(s)
            .await
            .map(|_| ())
            .map_err(|e| SweepError::Servo {
                steps,
                message: e.to_string(),
            })
    };
    while let Some(mut batch) = sweep.next_batch() {
        batch.sort_unstable_by(|a, b| b.cmp(a));
        if let Some(&first) = batch.first() {
            let approach = (first + APPROACH_STEPS).min(sweep.travel().1);
            if approach > first {
                move_to(approach).await?;
            }
        }
        for p in batch {
            move_to(p).await?;
            tokio::time::sleep(settle).await;
            let grabbed = camera.capture().await.map_err(|e| SweepError::Camera {
                steps: p,
                message: e.to_string(),
            })?;
            let img = grabbed.image;
            let (w, h) = (img.width, img.height);
            let (s, luma) = tokio::task::spawn_blocking(move || {
                let mut luma = vec![0f32; w * h];
                Warp::IDENTITY.luma_into(&img, 0..h, 0..w, &mut luma);
                (calibrate::band_energy(&luma, w, h), luma)
            })
            .await
            .map_err(|e| SweepError::Camera {
                steps: p,
                message: format!("measuring the frame: {e}"),
            })?;
            if size != (0, 0) && size != (w, h) {
                return Err(SweepError::Camera {
                    steps: p,
                    message: format!(
                        "frame size changed from {}×{} to {w}×{h} during the sweep",
                        size.0, size.1
                    ),
                });
            }
            size = (w, h);
            sweep.record(p, s);
            best = best.max(s);
            if s >= KEEP_FOR_BREATHING * best {
                kept.push((
                    s,
                    BreathingFrame {
                        lens_position_steps: p,
                        luma,
                    },
                ));
            }
            kept.retain(|(k, _)| *k >= KEEP_FOR_BREATHING * best);
            progress(SweepStep {
                frame,
                lens_position_steps: p,
                sharpness: s,
            });
            frame += 1;
        }
    }
    let peak = fit_peak(sweep.samples(), 4.0 * sweep.spacing()).map_err(|reason| {
        CalibrateError::NoPeak {
            at: format!(" {at}"),
            reason,
        }
    })?;
    let reference = sweep.best().map(|b| b.lens_position_steps);
    let frames: Vec<BreathingFrame> = kept.into_iter().map(|(_, f)| f).collect();
    let breathing = match reference {
        Some(r) => tokio::task::spawn_blocking(move || {
            calibrate::measure_breathing(frames, size.0, size.1, r)
        })
        .await
        .ok()
        .flatten(),
        None => None,
    };
    Ok(SweepReport {
        peak,
        samples: sweep.samples().to_vec(),
        breathing,
    })
}

/// A sweep the REST API asked for: the target is in place at `distance_m`.
#[derive(Debug, Clone, Copy)]
pub struct SweepJob {
    pub distance_m: f64,
}

/// A sweep that found nothing.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Failure {
    pub distance_m: f64,
    pub error: String,
}

/// A calibration through the REST API, as `GET /v1/calibrations` shows it.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SessionState {
    /// The distance being swept now.
    pub sweeping: Option<f64>,
    /// Points measured so far (the fit takes them all).
    pub points: Vec<MeasuredPoint>,
    /// Sweeps that found no peak, with the reason.
    pub failures: Vec<Failure>,
    /// The lens travel the sweeps covered.
    pub travel_steps: Option<(i64, i64)>,
    /// Sweeps whose frames gave the breathing (shown as their count, `breathing_sweeps`).
    #[serde(rename = "breathing_sweeps", serialize_with = "count")]
    breathing: Vec<BreathingSweep>,
}

fn count<S: serde::Serializer>(v: &[BreathingSweep], s: S) -> Result<S::Ok, S::Error> {
    s.serialize_u64(v.len() as u64)
}

/// The REST calibration: one sweep at a time, points kept until cleared (also across a failed
/// sweep: nothing measured is lost).
pub struct Session {
    state: std::sync::Mutex<SessionState>,
    queue: mpsc::Sender<SweepJob>,
}

/// Why the session cannot do what was asked now.
#[derive(Debug, Error, PartialEq)]
pub enum SessionError {
    #[error("a sweep at {0} m is running; wait for its `measured` or `failed` event")]
    Busy(f64),
    #[error("the daemon is shutting down")]
    Closed,
}

impl Session {
    /// A session and the receiving end of its sweep queue (for the orchestrator).
    pub fn new() -> (Self, mpsc::Receiver<SweepJob>) {
        let (tx, rx) = mpsc::channel(1);
        (
            Session {
                state: std::sync::Mutex::new(SessionState::default()),
                queue: tx,
            },
            rx,
        )
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, SessionState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn snapshot(&self) -> SessionState {
        self.lock().clone()
    }

    /// Queue a sweep at `distance_m` (one at a time).
    pub fn start(&self, distance_m: f64) -> Result<(), SessionError> {
        let mut st = self.lock();
        if let Some(z) = st.sweeping {
            return Err(SessionError::Busy(z));
        }
        match self.queue.try_send(SweepJob { distance_m }) {
            Ok(()) => {
                st.sweeping = Some(distance_m);
                Ok(())
            }
            Err(mpsc::error::TrySendError::Full(j)) => Err(SessionError::Busy(j.distance_m)),
            Err(mpsc::error::TrySendError::Closed(_)) => Err(SessionError::Closed),
        }
    }

    /// Forget every point (not while a sweep runs).
    pub fn clear(&self) -> Result<(), SessionError> {
        let mut st = self.lock();
        if let Some(z) = st.sweeping {
            return Err(SessionError::Busy(z));
        }
        *st = SessionState::default();
        Ok(())
    }

    /// Record a finished sweep.
    fn finish(
        &self,
        distance_m: f64,
        travel: Option<(i64, i64)>,
        result: &Result<SweepReport, String>,
    ) {
        let mut st = self.lock();
        st.sweeping = None;
        match result {
            Ok(r) => {
                st.travel_steps = travel.or(st.travel_steps);
                st.points.push(MeasuredPoint {
                    focus_distance_m: distance_m,
                    lens_position_steps: r.peak.lens_position_steps,
                    peak_contrast: r.peak.contrast,
                    residual_percent: 0.0,
                });
                if let Some(b) = &r.breathing {
                    st.breathing.push(b.clone());
                }
            }
            Err(e) => st.failures.push(Failure {
                distance_m,
                error: e.clone(),
            }),
        }
    }

    /// Fit what was measured (see [`calibrate::build_file`]).
    pub fn fit(
        &self,
        max_residual_percent: f64,
    ) -> Result<(CalibrationFile, FitSummary), FitError> {
        let st = self.lock();
        if let Some(z) = st.sweeping {
            return Err(FitError::Busy(SessionError::Busy(z)));
        }
        let travel = st
            .travel_steps
            .ok_or(FitError::Refused(CalibrateError::TooFewPoints(0)))?;
        calibrate::build_file(&st.points, &st.breathing, travel, max_residual_percent)
            .map_err(FitError::Refused)
    }
}

/// Why a fit gave no file.
#[derive(Debug, Error)]
pub enum FitError {
    #[error(transparent)]
    Busy(SessionError),
    #[error("calibration refused: {0}")]
    Refused(CalibrateError),
}

/// Run one REST sweep on the daemon's devices (called by the orchestrator between captures,
/// so that the two never share the lens), publishing its progress.
pub async fn run_job(state: &AppState, devices: &Devices, job: SweepJob) {
    let inner = state.inner();
    let bus = &inner.events;
    let event = |stage: &str| CalibrationEvent {
        distance_m: Some(job.distance_m),
        ..CalibrationEvent::new(stage)
    };
    bus.publish_calibration(event("sweeping"));
    let mut travel = None;
    let result: Result<SweepReport, String> = async {
        devices
            .servo
            .wait_ready(Duration::from_secs(30))
            .await
            .map_err(|e| format!("servo not ready: {e}"))?;
        let info = devices
            .servo
            .identify()
            .await
            .map_err(|e| format!("servo: {e}"))?;
        let t = (
            i64::from(info.min_position_steps),
            i64::from(info.max_position_steps),
        );
        travel = Some(t);
        let camera = devices.camera.lock().await;
        let camera = camera.as_ref().ok_or("camera not connected")?;
        let at = format!("at {} m", job.distance_m);
        let mut frames = 0u32;
        sweep(
            &devices.servo,
            camera,
            t,
            Duration::from_millis(inner.config.servo.settle_ms),
            &at,
            |step| {
                frames += 1;
                bus.publish_calibration(CalibrationEvent {
                    frames_done: frames,
                    lens_position_steps: Some(step.lens_position_steps as f64),
                    sharpness: Some(step.sharpness),
                    ..event("sweeping")
                });
            },
        )
        .await
        .map_err(|e| e.to_string())
    }
    .await;
    inner.calibration.finish(job.distance_m, travel, &result);
    match &result {
        Ok(r) => bus.publish_calibration(CalibrationEvent {
            frames_done: r.samples.len() as u32,
            lens_position_steps: Some(r.peak.lens_position_steps),
            ..event("measured")
        }),
        Err(e) => {
            tracing::warn!(distance_m = job.distance_m, error = %e, "calibration sweep failed");
            bus.publish_calibration(CalibrationEvent {
                error: Some(e.clone()),
                ..event("failed")
            })
        }
    }
}
