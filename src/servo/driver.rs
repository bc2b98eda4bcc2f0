//! The driver thread (owns the port and the engine) and the async [`ServoHandle`] facing the
//! rest of the daemon.

use std::collections::VecDeque;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use super::engine::{Engine, Interrupts, NoInterrupts};
use super::transport::SerialTransport;
use super::{
    bump, ControllerInfo, CountersSnapshot, DriverState, LinkState, MoveReport, Reply, Request,
    ServoConfig, ServoError, ServoStatus, Shared,
};
use crate::servo::HomePolicy;

/// Cloneable async handle on the servo driver thread. The thread ends when the last handle is
/// dropped or [`ServoHandle::shutdown`] is called.
#[derive(Clone)]
pub struct ServoHandle {
    tx: mpsc::Sender<Request>,
    shared: Arc<Shared>,
}

impl ServoHandle {
    /// Starts the driver and waits for the first connection: open, Identify (versions and schema
    /// hash checked) and, under [`HomePolicy::Auto`], homing if the controller is not homed.
    /// Fails fast with the first error (missing port, wrong firmware, ...); a failed homing
    /// leaves the driver connected in [`LinkState::NotHomed`] (see [`ServoHandle::state`]).
    pub async fn connect(config: ServoConfig) -> Result<Self, ServoError> {
        let (done_tx, done_rx) = oneshot::channel();
        let handle = Self::spawn(config, Some(done_tx))?;
        match done_rx.await {
            Ok(Ok(())) => Ok(handle),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(ServoError::DriverGone),
        }
    }

    /// Starts the driver in the background; it keeps trying to connect with exponential backoff.
    /// Watch [`ServoHandle::subscribe`] or call [`ServoHandle::wait_ready`].
    pub fn start(config: ServoConfig) -> Result<Self, ServoError> {
        Self::spawn(config, None)
    }

    fn spawn(
        config: ServoConfig,
        initial: Option<oneshot::Sender<Result<(), ServoError>>>,
    ) -> Result<Self, ServoError> {
        config.validate()?;
        let shared = Shared::new();
        let (tx, rx) = mpsc::channel();
        let backoff = config.backoff_initial;
        let driver = Driver {
            cfg: Arc::new(config),
            shared: Arc::clone(&shared),
            rx,
            backlog: VecDeque::new(),
            engine: None,
            needs_home: false,
            ever_connected: false,
            last_boot_id: None,
            position_steps: None,
            backoff,
            next_session_seq: 0x10,
            shutdown: false,
        };
        std::thread::Builder::new()
            .name("servo-driver".into())
            .spawn(move || driver.run(initial))
            .map_err(|e| ServoError::Config(format!("cannot start the driver thread: {e}")))?;
        Ok(Self { tx, shared })
    }

    async fn request<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, ServoError> {
        let (reply_tx, reply_rx) = oneshot::channel();
        self.tx
            .send(make(reply_tx))
            .map_err(|_| ServoError::DriverGone)?;
        reply_rx.await.map_err(|_| ServoError::DriverGone)?
    }

    /// What the controller reported at the last Identify.
    pub async fn identify(&self) -> Result<ControllerInfo, ServoError> {
        self.request(Request::Identify).await
    }

    /// A fresh GetStatus.
    pub async fn status(&self) -> Result<ServoStatus, ServoError> {
        self.request(Request::Status).await
    }

    /// Homes the axis and waits until done.
    pub async fn home(&self) -> Result<MoveReport, ServoError> {
        self.request(Request::Home).await
    }

    /// Moves to an absolute lens position at the controller's maximum speed and waits for
    /// MoveDone (under [`HomePolicy::Auto`] it homes first if homing was lost).
    pub async fn move_to(&self, position_steps: i32) -> Result<MoveReport, ServoError> {
        self.move_to_at(position_steps, 0).await
    }

    /// Like [`ServoHandle::move_to`] with a speed cap (0 = controller maximum).
    pub async fn move_to_at(
        &self,
        position_steps: i32,
        max_speed_steps_per_s: u32,
    ) -> Result<MoveReport, ServoError> {
        self.request(|reply| Request::MoveTo {
            position_steps,
            max_speed_steps_per_s,
            reply,
        })
        .await
    }

    /// Stops any motion (also one running on behalf of another caller) and returns the status.
    pub async fn stop(&self) -> Result<ServoStatus, ServoError> {
        self.request(Request::Stop).await
    }

    /// Counters (retransmissions, CRC errors, reconnects, ...).
    pub fn counters(&self) -> CountersSnapshot {
        self.shared.counters.snapshot()
    }

    /// The current driver state.
    pub fn state(&self) -> DriverState {
        self.shared.state.borrow().clone()
    }

    /// Last known lens position (from the last status or completed motion).
    pub fn lens_position_steps(&self) -> Option<i32> {
        self.shared
            .state
            .borrow()
            .last_status
            .map(|s| s.lens_position_steps)
    }

    /// A receiver that sees every state change.
    pub fn subscribe(&self) -> watch::Receiver<DriverState> {
        self.shared.state.subscribe()
    }

    /// Waits until the link is [`LinkState::Ready`].
    pub async fn wait_ready(&self, timeout: Duration) -> Result<(), ServoError> {
        let mut rx = self.subscribe();
        let started = Instant::now();
        let result =
            tokio::time::timeout(timeout, rx.wait_for(|s| s.link == LinkState::Ready)).await;
        match result {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(_)) => Err(ServoError::DriverGone),
            Err(_) => {
                let s = self.state();
                Err(ServoError::NotReady {
                    state: s.link,
                    waited_ms: started.elapsed().as_millis() as u64,
                    last_error: s.last_error.unwrap_or_else(|| "none".into()),
                })
            }
        }
    }

    /// Asks the driver thread to stop the motor and exit.
    pub fn shutdown(&self) {
        self.tx.send(Request::Shutdown).ok();
    }
}

struct Driver {
    cfg: Arc<ServoConfig>,
    shared: Arc<Shared>,
    rx: mpsc::Receiver<Request>,
    /// Requests that arrived while busy or reconnecting, with the time they give up.
    backlog: VecDeque<(Instant, Request)>,
    engine: Option<Engine<SerialTransport>>,
    /// Homing must be redone before the next move (reconnect, reset, stall).
    needs_home: bool,
    ever_connected: bool,
    last_boot_id: Option<u32>,
    position_steps: Option<i32>,
    backoff: Duration,
    next_session_seq: u8,
    shutdown: bool,
}

/// Lets a running motion notice Stop and Shutdown requests; everything else waits.
struct ChannelInterrupts<'a> {
    rx: &'a mpsc::Receiver<Request>,
    backlog: &'a mut VecDeque<(Instant, Request)>,
    ready_timeout: Duration,
    stop_replies: Vec<Reply<ServoStatus>>,
    shutdown: bool,
}

impl Interrupts for ChannelInterrupts<'_> {
    fn stop_requested(&mut self) -> bool {
        while let Ok(req) = self.rx.try_recv() {
            match req {
                Request::Stop(reply) => self.stop_replies.push(reply),
                Request::Shutdown => self.shutdown = true,
                other => self
                    .backlog
                    .push_back((Instant::now() + self.ready_timeout, other)),
            }
        }
        self.shutdown || !self.stop_replies.is_empty()
    }
}

/// Exponential backoff: double, capped.
fn next_backoff(current: Duration, max: Duration) -> Duration {
    current.saturating_mul(2).min(max)
}

fn fail(req: Request, err: ServoError) {
    match req {
        Request::Identify(r) => drop(r.send(Err(err))),
        Request::Status(r) | Request::Stop(r) => drop(r.send(Err(err))),
        Request::Home(r) => drop(r.send(Err(err))),
        Request::MoveTo { reply, .. } => drop(reply.send(Err(err))),
        Request::Shutdown => {}
    }
}

impl Driver {
    fn run(mut self, mut initial: Option<oneshot::Sender<Result<(), ServoError>>>) {
        while !self.shutdown {
            if self.engine.is_none() {
                match self.connect() {
                    Ok(()) => {
                        self.backoff = self.cfg.backoff_initial;
                        if let Some(tx) = initial.take() {
                            tx.send(Ok(())).ok();
                        }
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, port = %self.cfg.port, "servo connect failed");
                        if let Some(tx) = initial.take() {
                            tx.send(Err(e)).ok();
                            break;
                        }
                        let link = if e.is_incompatible() {
                            LinkState::Incompatible
                        } else {
                            LinkState::Backoff
                        };
                        self.set_link(link, Some(&e));
                        self.wait_backoff();
                        self.backoff = next_backoff(self.backoff, self.cfg.backoff_max);
                    }
                }
                continue;
            }
            let req = match self.backlog.pop_front() {
                Some((_, r)) => r,
                None => match self.rx.recv_timeout(self.cfg.heartbeat_interval) {
                    Ok(r) => r,
                    Err(RecvTimeoutError::Timeout) => {
                        self.heartbeat();
                        continue;
                    }
                    Err(RecvTimeoutError::Disconnected) => break,
                },
            };
            self.execute(req);
        }
        if let Some(engine) = self.engine.as_mut() {
            if let Err(e) = engine.stop() {
                tracing::warn!(error = %e, "Stop at driver shutdown failed");
            }
        }
        for (_, req) in self.backlog.drain(..) {
            fail(req, ServoError::DriverGone);
        }
        self.set_link(LinkState::ShutDown, None);
    }

    fn set_link(&self, link: LinkState, error: Option<&ServoError>) {
        self.shared.state.send_modify(|s| {
            s.link = link;
            if let Some(e) = error {
                s.last_error = Some(e.to_string());
            }
        });
    }

    fn publish_status(&mut self, status: ServoStatus) {
        self.position_steps = Some(status.lens_position_steps);
        self.shared
            .state
            .send_modify(|s| s.last_status = Some(status));
    }

    fn publish_position(&mut self, position_steps: i32) {
        self.position_steps = Some(position_steps);
        self.shared.state.send_modify(|s| {
            if let Some(st) = s.last_status.as_mut() {
                st.lens_position_steps = position_steps;
                st.target_steps = position_steps;
                st.moving = false;
            }
        });
    }

    /// Open, Identify, GetStatus and (under Auto) home when needed.
    fn connect(&mut self) -> Result<(), ServoError> {
        self.set_link(LinkState::Connecting, None);
        let counters = &self.shared.counters;
        let io = SerialTransport::open(&self.cfg.port, self.cfg.baud).map_err(|e| {
            bump(&counters.connect_failures);
            ServoError::Open {
                port: self.cfg.port.clone(),
                reason: e.to_string(),
            }
        })?;
        let seq = self.next_session_seq;
        self.next_session_seq = self.next_session_seq.wrapping_add(0x47);
        let mut engine = Engine::new(
            io,
            Arc::clone(&self.cfg),
            Arc::clone(&self.shared.counters),
            seq,
        );
        let hs = engine
            .handshake()
            .and_then(|info| Ok((info, engine.status()?)));
        let (info, status) = match hs {
            Ok(v) => v,
            Err(e) => {
                bump(&self.shared.counters.connect_failures);
                return Err(e);
            }
        };
        if self.ever_connected {
            bump(&self.shared.counters.reconnects);
        }
        if self.last_boot_id.is_some_and(|b| b != info.boot_id) {
            bump(&self.shared.counters.resets_detected);
        }
        let reconnected = self.ever_connected;
        self.ever_connected = true;
        self.last_boot_id = Some(info.boot_id);
        self.engine = Some(engine);
        self.shared.state.send_modify(|s| s.controller = Some(info));
        let status = ServoStatus::from(status);
        self.publish_status(status);
        tracing::info!(port = %self.cfg.port, boot_id = info.boot_id, homed = status.homed, "servo connected");
        self.needs_home |= reconnected || !status.homed;
        if self.cfg.home_policy == HomePolicy::Auto && self.needs_home {
            match self.home_now(&mut NoInterrupts) {
                Ok(_) => {}
                Err(e) if e.is_link_loss() => return Err(e),
                // Connected but unhomed: moves will try homing again.
                Err(_) => {}
            }
        } else {
            self.needs_home = !status.homed;
            self.set_link(
                if status.homed {
                    LinkState::Ready
                } else {
                    LinkState::NotHomed
                },
                None,
            );
        }
        Ok(())
    }

    fn home_now(&mut self, intr: &mut dyn Interrupts) -> Result<MoveReport, ServoError> {
        self.set_link(LinkState::Homing, None);
        let engine = self.engine.as_mut().ok_or(ServoError::DriverGone)?;
        let result = engine.home(intr);
        match &result {
            Ok(r) => {
                self.needs_home = false;
                self.publish_position(r.lens_position_steps);
                self.shared.state.send_modify(|s| {
                    if let Some(st) = s.last_status.as_mut() {
                        st.homed = true;
                        st.stalled = false;
                        st.homing_failed = false;
                    }
                });
                self.set_link(LinkState::Ready, None);
            }
            Err(e) => self.on_error(e),
        }
        result
    }

    /// Sleeps out the backoff while queueing requests (failing those that waited too long).
    fn wait_backoff(&mut self) {
        let until = Instant::now() + self.backoff;
        loop {
            self.expire_backlog();
            let now = Instant::now();
            if now >= until || self.shutdown {
                return;
            }
            match self
                .rx
                .recv_timeout((until - now).min(Duration::from_millis(50)))
            {
                Ok(Request::Shutdown) => self.shutdown = true,
                Ok(req) => self
                    .backlog
                    .push_back((Instant::now() + self.cfg.ready_timeout, req)),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => self.shutdown = true,
            }
        }
    }

    fn expire_backlog(&mut self) {
        let now = Instant::now();
        let state = self.shared.state.borrow().clone();
        let mut keep = VecDeque::new();
        for (deadline, req) in self.backlog.drain(..) {
            if deadline <= now {
                fail(
                    req,
                    ServoError::NotReady {
                        state: state.link,
                        waited_ms: self.cfg.ready_timeout.as_millis() as u64,
                        last_error: state.last_error.clone().unwrap_or_else(|| "none".into()),
                    },
                );
            } else {
                keep.push_back((deadline, req));
            }
        }
        self.backlog = keep;
    }

    /// Bookkeeping after a failed operation: drop the link, or note that homing is lost.
    fn on_error(&mut self, e: &ServoError) {
        tracing::warn!(error = %e, "servo operation failed");
        if e.is_link_loss() {
            bump(&self.shared.counters.link_losses);
            self.engine = None;
            self.needs_home = true;
            self.position_steps = None;
            self.set_link(LinkState::Connecting, Some(e));
            return;
        }
        match e {
            ServoError::ControllerReset { new_boot_id, .. } => {
                bump(&self.shared.counters.resets_detected);
                self.last_boot_id = Some(*new_boot_id);
                self.needs_home = true;
                self.position_steps = None;
                // Re-identify on the same port (the new boot id), then home under Auto.
                self.set_link(LinkState::Connecting, Some(e));
                self.engine = None;
                // The reconnect path handles identify and homing; it must not count as a loss.
                self.ever_connected = false;
            }
            ServoError::Stalled { .. }
            | ServoError::StallLatched
            | ServoError::HomingFailed
            | ServoError::NotHomed => {
                self.needs_home = true;
                self.set_link(LinkState::NotHomed, Some(e));
            }
            _ => {
                self.shared
                    .state
                    .send_modify(|s| s.last_error = Some(e.to_string()));
            }
        }
    }

    fn heartbeat(&mut self) {
        let Some(engine) = self.engine.as_mut() else {
            return;
        };
        let r = engine.drain_idle().and_then(|()| engine.status());
        match r {
            Ok(s) => {
                let s = ServoStatus::from(s);
                self.publish_status(s);
                if !s.homed && !self.needs_home {
                    // Homing lost while idle without a new boot id (should not happen).
                    self.needs_home = true;
                    self.set_link(LinkState::NotHomed, None);
                }
            }
            Err(e) => self.on_error(&e),
        }
    }

    fn execute(&mut self, req: Request) {
        let Some(_) = self.engine.as_ref() else {
            self.backlog
                .push_front((Instant::now() + self.cfg.ready_timeout, req));
            return;
        };
        match req {
            Request::Shutdown => self.shutdown = true,
            Request::Identify(reply) => {
                let info = self
                    .engine
                    .as_ref()
                    .and_then(|e| e.identity().copied())
                    .ok_or(ServoError::DriverGone);
                reply.send(info).ok();
            }
            Request::Status(reply) => {
                let r = self.status_now();
                reply.send(r).ok();
            }
            Request::Stop(reply) => {
                let r = self.stop_now();
                reply.send(r).ok();
            }
            Request::Home(reply) => {
                let (r, stops) = self.with_interrupts(|d, intr| d.home_now(intr));
                self.answer_stops(stops);
                reply.send(r).ok();
            }
            Request::MoveTo {
                position_steps,
                max_speed_steps_per_s,
                reply,
            } => {
                let (r, stops) = self.with_interrupts(|d, intr| {
                    d.move_now(position_steps, max_speed_steps_per_s, intr)
                });
                self.answer_stops(stops);
                reply.send(r).ok();
            }
        }
    }

    fn with_interrupts<T>(
        &mut self,
        op: impl FnOnce(&mut Self, &mut dyn Interrupts) -> Result<T, ServoError>,
    ) -> (Result<T, ServoError>, Vec<Reply<ServoStatus>>) {
        // The interrupt source borrows the channel; move the backlog out meanwhile.
        let mut backlog = std::mem::take(&mut self.backlog);
        let (tx_dummy, rx_dummy) = mpsc::channel();
        drop(tx_dummy);
        let rx = std::mem::replace(&mut self.rx, rx_dummy);
        let mut intr = ChannelInterrupts {
            rx: &rx,
            backlog: &mut backlog,
            ready_timeout: self.cfg.ready_timeout,
            stop_replies: Vec::new(),
            shutdown: false,
        };
        let r = op(self, &mut intr);
        let stops = std::mem::take(&mut intr.stop_replies);
        let shutdown = intr.shutdown;
        self.rx = rx;
        backlog.extend(std::mem::take(&mut self.backlog));
        self.backlog = backlog;
        self.shutdown |= shutdown;
        (r, stops)
    }

    fn answer_stops(&mut self, stops: Vec<Reply<ServoStatus>>) {
        if stops.is_empty() {
            return;
        }
        let r = self.status_now();
        for s in stops {
            s.send(r.clone()).ok();
        }
    }

    fn status_now(&mut self) -> Result<ServoStatus, ServoError> {
        let engine = self.engine.as_mut().ok_or(ServoError::DriverGone)?;
        match engine.status() {
            Ok(s) => {
                let s = ServoStatus::from(s);
                self.publish_status(s);
                Ok(s)
            }
            Err(e) => {
                self.on_error(&e);
                Err(e)
            }
        }
    }

    fn stop_now(&mut self) -> Result<ServoStatus, ServoError> {
        let engine = self.engine.as_mut().ok_or(ServoError::DriverGone)?;
        if let Err(e) = engine.stop() {
            self.on_error(&e);
            return Err(e);
        }
        self.status_now()
    }

    fn move_now(
        &mut self,
        target: i32,
        speed: u32,
        intr: &mut dyn Interrupts,
    ) -> Result<MoveReport, ServoError> {
        if self.needs_home {
            if self.cfg.home_policy == HomePolicy::Manual {
                return Err(ServoError::NotHomed);
            }
            self.home_now(intr)?;
        }
        let from = self.position_steps;
        let engine = self.engine.as_mut().ok_or(ServoError::DriverGone)?;
        let result = engine.move_to(target, speed, from, intr);
        match &result {
            Ok(r) => {
                bump(&self.shared.counters.moves_ok);
                self.publish_position(r.lens_position_steps);
            }
            Err(e) => {
                bump(&self.shared.counters.moves_failed);
                if let Some(s) = self.engine.as_ref().and_then(|e| e.last_status().copied()) {
                    self.shared
                        .state
                        .send_modify(|st| st.last_status = Some(ServoStatus::from(s)));
                }
                self.position_steps = None;
                self.on_error(e);
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_cap() {
        let max = Duration::from_secs(5);
        let mut d = Duration::from_millis(100);
        let mut seen = vec![d];
        for _ in 0..8 {
            d = next_backoff(d, max);
            seen.push(d);
        }
        let ms: Vec<u128> = seen.iter().map(|d| d.as_millis()).collect();
        assert_eq!(ms, [100, 200, 400, 800, 1600, 3200, 5000, 5000, 5000]);
        assert_eq!(next_backoff(Duration::MAX, max), max);
    }

    #[tokio::test]
    async fn requests_fail_with_not_ready_while_the_port_is_absent() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = ServoConfig::new(dir.path().join("absent").to_string_lossy());
        cfg.backoff_initial = Duration::from_millis(10);
        cfg.backoff_max = Duration::from_millis(40);
        cfg.ready_timeout = Duration::from_millis(150);
        let servo = ServoHandle::start(cfg).unwrap();
        let t0 = Instant::now();
        let err = servo.move_to(10).await.unwrap_err();
        assert!(matches!(err, ServoError::NotReady { .. }), "{err:?}");
        assert!(err.to_string().contains("cannot open serial port"), "{err}");
        assert!(t0.elapsed() >= Duration::from_millis(150));
        assert!(servo.counters().connect_failures >= 2, "it keeps retrying");
        assert!(servo.wait_ready(Duration::from_millis(20)).await.is_err());
        servo.shutdown();
    }
}
