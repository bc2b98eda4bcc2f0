//! Reconstruction while the lens moves (issue 13 §2): a direct-path capture's frames go, from
//! memory, to a worker on the blocking pool as the camera delivers them; it registers each to
//! its neighbour and folds it into the focus measure, so that after the last frame only the
//! peak, the regularisation, the all-in-focus image and the products remain.
//!
//! The frames are still stored (PNG, off this path) for offline re-runs; a stream that fails
//! for any reason but the input leaves the capture to the stored-stack reconstruction. The
//! work runs in the daemon, not in a child process: it is the pure-Rust direct path, whose
//! panics end this worker only (the capture then falls back on the child), and its memory is
//! bounded by one stack (the frames and the accumulators).

use std::path::PathBuf;
use std::sync::mpsc;

use tokio::sync::OwnedSemaphorePermit;

use super::api::AppState;
use super::events::{Event, Step};
use crate::imageio::Image;
use crate::products::{self, ReconstructJob, TargetsSource};
use crate::stack::{FrameCheck, Manifest, Stack};
use crate::store::{CaptureId, CaptureState};

enum Msg {
    /// Frame `k` of the plan (near → far, the manifest's order).
    Frame(usize, Image),
    /// Every frame is in: finish with these targets.
    Finish(Option<TargetsSource>),
}

/// How a stream ended.
pub enum Ended {
    /// The products are written.
    Done,
    /// The stack and the job do not fit (the stored-stack path would say the same).
    Invalid(String),
    /// The stream could not finish (a fault, not the input): reconstruct the stored stack.
    Broken(String),
}

/// A capture's stream: frames in, products out.
pub struct Streaming {
    tx: mpsc::Sender<Msg>,
    done: tokio::task::JoinHandle<Ended>,
    /// The reconstruction pool's slot, held from the first frame to the products.
    _permit: OwnedSemaphorePermit,
}

/// What the worker needs to build the stack when the first frame shows its size and format.
pub struct Plan {
    pub id: CaptureId,
    /// The manifest as it will be stored, frames near → far; its size is set from the frames.
    pub manifest: Manifest,
    pub job: ReconstructJob,
    /// (frames done, frames total), for the progress events.
    pub counts: (u32, u32),
}

impl Streaming {
    /// Start a stream in the pool slot `permit`.
    pub fn start(state: &AppState, plan: Plan, permit: OwnedSemaphorePermit) -> Self {
        let (tx, rx) = mpsc::channel();
        let st = state.clone();
        let done = tokio::task::spawn_blocking(move || {
            // Process-wide: set once, before the first stream allocates.
            static SETTINGS: std::sync::Once = std::sync::Once::new();
            SETTINGS.call_once(crate::memory::reuse_within_capture);
            let ended = work(&st, plan, &rx);
            crate::memory::return_freed_memory();
            ended
        });
        Streaming {
            tx,
            done,
            _permit: permit,
        }
    }

    /// Hand frame `k` (plan order) to the worker. A worker that has stopped takes no more; its
    /// reason comes with [`Streaming::finish`].
    pub fn frame(&self, k: usize, image: Image) {
        if self.tx.send(Msg::Frame(k, image)).is_err() {
            tracing::debug!(k, "stream worker gone; the frame is stored all the same");
        }
    }

    /// Every frame is in: the products.
    pub async fn finish(self, targets: Option<TargetsSource>) -> Ended {
        if self.tx.send(Msg::Finish(targets)).is_err() {
            tracing::debug!("stream worker ended before the last frame");
        }
        drop(self.tx);
        match self.done.await {
            Ok(e) => e,
            Err(e) => Ended::Broken(format!("stream worker: {e}")),
        }
    }
}

fn work(state: &AppState, plan: Plan, rx: &mpsc::Receiver<Msg>) -> Ended {
    let Plan {
        id,
        mut manifest,
        job,
        counts: (frames_done, frames_total),
    } = plan;
    let dir: PathBuf = state.inner().store.capture_dir(id);
    let mut stream: Option<products::Stream> = None;
    // Plan index → the stack's near → far index.
    let mut index: Vec<usize> = Vec::new();
    let mut last: Option<(String, u32)> = None;
    let mut pushed = 0u32;
    // The reconstruction's steps as events, under the capture's state as it stands (the
    // folding runs while it acquires, the last steps as its acquisition settles).
    let mut step = |stage: &str, done: usize, total: usize, frames: u32| {
        let (k, total) = (done as u32, total as u32);
        let tenth = (k * 10).checked_div(total).unwrap_or(0);
        if last.as_ref() == Some(&(stage.to_string(), tenth)) {
            return;
        }
        last = Some((stage.to_string(), tenth));
        let now = state.inner().store.store().get(id).map(|r| r.state);
        state.inner().events.publish(Event {
            capture: id,
            state: now.unwrap_or(CaptureState::Processing),
            stage: "reconstructing".into(),
            frames_done: frames.min(frames_done),
            frames_total,
            error: None,
            step: Some(Step {
                name: stage.into(),
                done: k,
                total,
            }),
        });
    };
    for msg in rx {
        match msg {
            Msg::Frame(k, image) => {
                if stream.is_none() {
                    manifest.camera.width_px = image.width as u32;
                    manifest.camera.height_px = image.height as u32;
                    let check = FrameCheck::Announced {
                        bit_depth: image.bit_depth(),
                        channels: image.channels,
                    };
                    let stack = match Stack::from_manifest(&dir, &manifest, check) {
                        Ok(s) => s,
                        Err(problems) => {
                            let words: Vec<String> =
                                problems.iter().map(ToString::to_string).collect();
                            return Ended::Invalid(format!("the stack: {}", words.join("; ")));
                        }
                    };
                    index = vec![usize::MAX; manifest.frames.len()];
                    for (i, f) in stack.frames.iter().enumerate() {
                        if let Some(slot) = index.get_mut(f.manifest_index) {
                            *slot = i;
                        }
                    }
                    match products::Stream::new(stack, &job) {
                        Ok(s) => stream = Some(s),
                        Err(e) => return ended(e),
                    }
                }
                let (Some(s), Some(&i)) = (stream.as_mut(), index.get(k)) else {
                    return Ended::Broken(format!("frame {k} is not in the plan"));
                };
                // The last frame finishes the reconstruction while the acquisition stores it
                // and merges the detections.
                pushed += 1;
                let n = index.len();
                if pushed as usize == n {
                    step("focus measure", n, n, pushed);
                }
                let mut progress = |stage: &str, done: usize, total: usize| {
                    step(stage, done, total, pushed);
                };
                if let Err(e) = s.push(i, image, &mut progress) {
                    return ended(e);
                }
                if (pushed as usize) < n {
                    step("focus measure", pushed as usize, n, pushed);
                }
            }
            Msg::Finish(targets) => {
                let Some(s) = stream.take() else {
                    return Ended::Broken("no frame arrived".into());
                };
                let mut progress = |stage: &str, done: usize, total: usize| {
                    step(stage, done, total, frames_done);
                };
                let mut p = match s.finish(targets, &mut progress) {
                    Ok(p) => p,
                    Err(e) => return ended(e),
                };
                step("write", 0, 1, frames_done);
                return match p.write(&dir) {
                    Ok(()) => Ended::Done,
                    Err(e) => ended(e),
                };
            }
        }
    }
    Ended::Broken("the capture ended before its last frame".into())
}

fn ended(e: products::ProductsError) -> Ended {
    if e.is_input() {
        Ended::Invalid(e.to_string())
    } else {
        Ended::Broken(e.to_string())
    }
}
