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
}

/// A lossy broadcast bus: slow subscribers miss events rather than stall captures.
#[derive(Debug, Clone)]
pub struct Bus(broadcast::Sender<Event>);

impl Bus {
    pub fn new(capacity: usize) -> Self {
        Self(broadcast::channel(capacity.max(1)).0)
    }
    pub fn publish(&self, event: Event) {
        // No subscriber is not an error.
        let _ = self.0.send(event);
    }
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.0.subscribe()
    }
}
