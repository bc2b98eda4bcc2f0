//! Progress events of every capture, fanned out to `GET /v1/events` subscribers.

use serde::Serialize;
use tokio::sync::broadcast;

use crate::store::{CaptureId, CaptureState};

/// One progress event.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    pub capture: CaptureId,
    pub state: CaptureState,
    pub stage: String,
    pub frames_done: u32,
    pub frames_total: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// While reconstructing: the step the reconstruction is at, and how far through it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step: Option<Step>,
}

/// A reconstruction step's progress (`focus measure` 5 of 17).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Step {
    pub name: String,
    pub done: u32,
    pub total: u32,
}

/// Progress of a calibration sweep (`POST /v1/calibrations`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationEvent {
    /// `queued`, `sweeping` (one per frame), `measured`, `failed`, `fitted` or `cleared`.
    pub stage: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f64>,
    pub frames_done: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lens_position_steps: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sharpness: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl CalibrationEvent {
    /// An event of `stage` with nothing else to say.
    pub fn new(stage: &str) -> Self {
        CalibrationEvent {
            stage: stage.into(),
            distance_m: None,
            frames_done: 0,
            lens_position_steps: None,
            sharpness: None,
            error: None,
        }
    }
}

/// What the bus carries: capture progress (SSE `progress`) or calibration progress (SSE
/// `calibration`).
#[derive(Debug, Clone, PartialEq)]
pub enum BusEvent {
    Progress(Event),
    Calibration(CalibrationEvent),
}

/// A lossy broadcast bus: slow subscribers miss events rather than stall captures.
#[derive(Debug, Clone)]
pub struct Bus(broadcast::Sender<BusEvent>);

impl Bus {
    pub fn new(capacity: usize) -> Self {
        Self(broadcast::channel(capacity.max(1)).0)
    }
    pub fn publish(&self, event: Event) {
        // No subscriber is not an error.
        // Err: nobody is subscribed; events are for whoever listens.
        self.0.send(BusEvent::Progress(event)).ok();
    }
    pub fn publish_calibration(&self, event: CalibrationEvent) {
        // No subscriber is not an error.
        self.0.send(BusEvent::Calibration(event)).ok();
    }
    pub fn subscribe(&self) -> broadcast::Receiver<BusEvent> {
        self.0.subscribe()
    }
}
