//! The simulated lens-servo controller: the firmware logic of [`firmware`] behind a real
//! pseudo-terminal, with fault injection on the line and on the mechanics.
//!
//! Start it in-process with [`SimServo::start`]; the returned handle reads the lens position at
//! any time (the simulated camera renders there) and changes faults while it runs. The
//! `focusd-sim servo` command wraps the same API.

pub mod firmware;
pub mod motion;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use firmware_protocol::{Frame, FrameDecoder, Packet};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use firmware::{AxisConfig, Firmware, FirmwareCounters, FirmwareInfo};

use crate::pty::{publish_link, unpublish_link, Pty, PtyError};

/// Faults that can be set at start and changed at run time.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Faults {
    /// Probability that a bit on the line is flipped (both directions).
    pub bit_error_rate: f64,
    /// Probability that a frame is lost (both directions, decided per frame).
    pub drop_rate: f64,
    /// Extra latency before every frame the controller sends.
    #[serde(with = "duration_ms")]
    pub reply_delay: Duration,
    /// The lens carriage jams when it reaches this position (homed coordinates).
    pub stall_at_steps: Option<i32>,
}

mod duration_ms {
    use std::time::Duration;

    pub fn serialize<S: serde::Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(d.as_secs_f64() * 1000.0)
    }
    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let ms: f64 = serde::Deserialize::deserialize(d)?;
        Duration::try_from_secs_f64(ms / 1000.0).map_err(serde::de::Error::custom)
    }
}

impl Faults {
    fn validate(&self) -> Result<(), SimServoError> {
        let p_ok = |p: f64| (0.0..=1.0).contains(&p);
        if !p_ok(self.bit_error_rate) || !p_ok(self.drop_rate) {
            return Err(SimServoError::Config(format!(
                "bit_error_rate {} and drop_rate {} must be probabilities in [0, 1]",
                self.bit_error_rate, self.drop_rate
            )));
        }
        Ok(())
    }
}

/// Everything needed to start a simulated controller.
#[derive(Debug, Clone)]
pub struct SimServoConfig {
    /// Where the pty slave is published (a symlink), e.g. `/tmp/focusd-servo`.
    pub link_path: PathBuf,
    pub axis: AxisConfig,
    pub firmware: FirmwareInfo,
    pub faults: Faults,
    /// Seeds fault injection and boot ids, so a fault run is reproducible.
    pub seed: u64,
}

impl SimServoConfig {
    pub fn new(link_path: impl Into<PathBuf>) -> Self {
        Self {
            link_path: link_path.into(),
            axis: AxisConfig::default(),
            firmware: FirmwareInfo::default(),
            faults: Faults::default(),
            seed: 1,
        }
    }
}

/// Errors starting or controlling the simulated controller.
#[derive(Debug, thiserror::Error)]
pub enum SimServoError {
    #[error(transparent)]
    Pty(#[from] PtyError),
    #[error("could not start the simulator thread: {0}")]
    Spawn(#[source] std::io::Error),
    #[error("invalid simulator configuration: {0}")]
    Config(String),
    #[error("the simulator thread has stopped")]
    Stopped,
}

/// What the simulator counted (line faults it injected and what the firmware saw).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SimCounters {
    pub frames_received: u64,
    pub frames_sent: u64,
    /// Host → controller frames in which injected bit errors flipped at least one bit.
    pub rx_frames_corrupted: u64,
    /// Controller → host frames in which injected bit errors flipped at least one bit.
    pub tx_frames_corrupted: u64,
    pub rx_frames_dropped: u64,
    pub tx_frames_dropped: u64,
    /// Frames the firmware could not decode (bad CRC, COBS, ...).
    pub bad_frames: u64,
    /// Retransmitted commands answered from the duplicate cache.
    pub duplicates: u64,
    pub naks_sent: u64,
    pub commands: u64,
    pub moves_completed: u64,
    pub stalls: u64,
    pub resets: u64,
    pub disconnects: u64,
    pub garbage_bytes_injected: u64,
}

/// A snapshot of the simulated controller.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SimSnapshot {
    /// True lens carriage position (homed coordinates): what the camera sees.
    pub lens_position_steps: f64,
    pub lens_position_mm: f64,
    /// What the firmware reports (its own counter; 0 at boot until homed).
    pub reported_position_steps: i32,
    pub target_steps: i32,
    pub moving: bool,
    pub homed: bool,
    pub stalled: bool,
    pub boot_id: u32,
    pub link_up: bool,
}

enum Control {
    Reset,
    Disconnect(Duration),
    Inject(Vec<u8>),
    SettleGate(SettleGate),
}

/// Asked, with the lens position (steps), whether a reached motion may complete; false keeps
/// it settling (reported as moving). See [`SimServoHandle::set_settle_gate`].
pub type SettleGate = Box<dyn FnMut(f64) -> bool + Send>;

struct Shared {
    lens_position_bits: AtomicU64,
    snapshot: Mutex<SimSnapshot>,
    counters: Mutex<SimCounters>,
    faults: Mutex<Faults>,
    slave_path: Mutex<Option<PathBuf>>,
    stop: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A poisoned lock only means another thread panicked mid-update of plain data.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A cheap, cloneable handle on a running simulated controller.
#[derive(Clone)]
pub struct SimServoHandle {
    shared: Arc<Shared>,
    control: mpsc::Sender<Control>,
    link_path: PathBuf,
    steps_per_mm: f32,
}

impl SimServoHandle {
    /// The true lens position (homed coordinates, steps), lock-free.
    pub fn lens_position_steps(&self) -> f64 {
        f64::from_bits(self.shared.lens_position_bits.load(Ordering::Acquire))
    }

    /// The true lens position in millimetres of lens travel from the home switch.
    pub fn lens_position_mm(&self) -> f64 {
        self.lens_position_steps() / f64::from(self.steps_per_mm)
    }

    pub fn snapshot(&self) -> SimSnapshot {
        *lock(&self.shared.snapshot)
    }

    pub fn counters(&self) -> SimCounters {
        *lock(&self.shared.counters)
    }

    pub fn faults(&self) -> Faults {
        *lock(&self.shared.faults)
    }

    /// Replaces the fault settings (takes effect within a millisecond or two).
    pub fn set_faults(&self, faults: Faults) -> Result<(), SimServoError> {
        faults.validate()?;
        *lock(&self.shared.faults) = faults;
        Ok(())
    }

    /// Edits the fault settings in place.
    pub fn update_faults(&self, edit: impl FnOnce(&mut Faults)) -> Result<(), SimServoError> {
        let mut f = self.faults();
        edit(&mut f);
        self.set_faults(f)
    }

    /// Resets the controller: homing and the counter are lost; the lens stays where it is.
    pub fn reset(&self) -> Result<(), SimServoError> {
        self.send(Control::Reset)
    }

    /// Pulls the cable: closes the pty and removes the link; after `down_for` a new pty is
    /// published at the same path. The firmware keeps running meanwhile.
    pub fn disconnect(&self, down_for: Duration) -> Result<(), SimServoError> {
        self.send(Control::Disconnect(down_for))
    }

    /// Writes raw bytes to the host, bypassing framing and faults.
    pub fn inject_bytes(&self, bytes: Vec<u8>) -> Result<(), SimServoError> {
        self.send(Control::Inject(bytes))
    }

    /// The published path (the symlink).
    pub fn link_path(&self) -> &Path {
        &self.link_path
    }

    /// The current pty slave device, `None` while disconnected.
    pub fn slave_path(&self) -> Option<PathBuf> {
        lock(&self.shared.slave_path).clone()
    }

    /// Hold each reached motion until `gate` says the lens position is ready (the rig: until
    /// the camera has rendered it), so the controller reports MoveDone, and status "moving"
    /// until then, as a slow servo would.
    pub fn set_settle_gate(&self, gate: SettleGate) -> Result<(), SimServoError> {
        self.send(Control::SettleGate(gate))
    }

    fn send(&self, c: Control) -> Result<(), SimServoError> {
        self.control.send(c).map_err(|_| SimServoError::Stopped)
    }
}

/// A running simulated controller; stops (and removes its link) when dropped.
pub struct SimServo {
    handle: SimServoHandle,
    thread: Option<JoinHandle<()>>,
}

impl std::ops::Deref for SimServo {
    type Target = SimServoHandle;
    fn deref(&self) -> &SimServoHandle {
        &self.handle
    }
}

impl SimServo {
    /// Opens the pty, publishes the link and starts the controller thread. The link exists when
    /// this returns.
    pub fn start(config: SimServoConfig) -> Result<Self, SimServoError> {
        config.faults.validate()?;
        let axis = &config.axis;
        if axis.min_position_steps > axis.max_position_steps
            || axis.max_speed_steps_per_s == 0
            || axis.acceleration_steps_per_s2 == 0
            || axis.homing_speed_steps_per_s == 0
            || !(axis.steps_per_mm.is_finite() && axis.steps_per_mm > 0.0)
        {
            return Err(SimServoError::Config(format!(
                "axis parameters out of range: {axis:?}"
            )));
        }
        let pty = Pty::open()?;
        publish_link(&config.link_path, pty.slave_path())?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let fw = Firmware::new(config.axis.clone(), config.firmware, rng.gen());
        let lens = fw.lens_position_steps();
        let shared = Arc::new(Shared {
            lens_position_bits: AtomicU64::new(lens.to_bits()),
            snapshot: Mutex::new(snapshot_of(&fw, true)),
            counters: Mutex::new(SimCounters::default()),
            faults: Mutex::new(config.faults),
            slave_path: Mutex::new(Some(pty.slave_path().to_path_buf())),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = mpsc::channel();
        let handle = SimServoHandle {
            shared: Arc::clone(&shared),
            control: tx,
            link_path: config.link_path.clone(),
            steps_per_mm: config.axis.steps_per_mm,
        };
        let mut link = LinkLoop {
            link_path: config.link_path,
            shared,
            control: rx,
            rng,
            fw,
            pty: Some(pty),
            reconnect_at: None,
            decoder: FrameDecoder::new(),
            rx_frame_hit: false,
            outq: VecDeque::new(),
            start: Instant::now(),
            counters: SimCounters::default(),
            settle_gate: None,
        };
        let thread = std::thread::Builder::new()
            .name("sim-servo".into())
            .spawn(move || link.run())
            .map_err(SimServoError::Spawn)?;
        Ok(Self {
            handle,
            thread: Some(thread),
        })
    }

    /// A handle that outlives borrow scopes (e.g. for the camera simulator).
    pub fn handle(&self) -> SimServoHandle {
        self.handle.clone()
    }

    /// Stops the controller and removes the link.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.handle.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            if t.join().is_err() {
                eprintln!("focusd-sim: the servo thread panicked");
            }
        }
    }
}

impl Drop for SimServo {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn snapshot_of(fw: &Firmware, link_up: bool) -> SimSnapshot {
    let s = fw.status();
    let lens = fw.lens_position_steps();
    SimSnapshot {
        lens_position_steps: lens,
        lens_position_mm: lens / f64::from(fw.axis().steps_per_mm),
        reported_position_steps: s.position_steps,
        target_steps: s.target_steps,
        moving: s.moving(),
        homed: s.homed(),
        stalled: s.stalled(),
        boot_id: s.boot_id,
        link_up,
    }
}

/// The controller thread: pty I/O, fault injection, firmware ticks.
struct LinkLoop {
    link_path: PathBuf,
    shared: Arc<Shared>,
    control: mpsc::Receiver<Control>,
    rng: ChaCha8Rng,
    fw: Firmware,
    pty: Option<Pty>,
    reconnect_at: Option<Instant>,
    decoder: FrameDecoder,
    /// Whether injected bit errors hit the frame being received.
    rx_frame_hit: bool,
    outq: VecDeque<(Instant, Vec<u8>)>,
    start: Instant,
    counters: SimCounters,
    settle_gate: Option<SettleGate>,
}

impl LinkLoop {
    fn run(&mut self) {
        let mut buf = [0u8; 512];
        while !self.shared.stop.load(Ordering::Acquire) {
            self.handle_controls();
            let faults = *lock(&self.shared.faults);
            self.fw.set_stall_at(faults.stall_at_steps);
            let wait = if self.fw.is_active() || !self.outq.is_empty() {
                Duration::from_millis(1)
            } else {
                Duration::from_millis(5)
            };
            match &self.pty {
                Some(pty) => {
                    if let Ok(true) = pty.wait_readable(wait) {
                        loop {
                            let n = match self.pty.as_ref().map(|p| p.read(&mut buf)) {
                                Some(Ok(n)) if n > 0 => n,
                                _ => break,
                            };
                            for &byte in &buf[..n] {
                                self.receive_byte(byte, &faults);
                            }
                        }
                    }
                }
                None => {
                    std::thread::sleep(wait);
                    self.maybe_reconnect();
                }
            }
            let now_s = self.start.elapsed().as_secs_f64();
            if let Some(gate) = self.settle_gate.as_mut() {
                let hold =
                    self.fw.reached_and_settled(now_s) && !gate(self.fw.lens_position_steps());
                self.fw.set_settle_hold(hold);
            }
            if let Some(event) = self.fw.tick(now_s) {
                self.send(event, &faults);
            }
            self.flush();
            self.publish();
        }
        if let Some(pty) = self.pty.take() {
            unpublish_link(&self.link_path, pty.slave_path());
        }
    }

    fn handle_controls(&mut self) {
        while let Ok(c) = self.control.try_recv() {
            match c {
                Control::Reset => {
                    self.counters.resets += 1;
                    self.outq.clear();
                    let booted = self.fw.reboot(self.rng.gen());
                    let faults = *lock(&self.shared.faults);
                    self.send(booted, &faults);
                }
                Control::Disconnect(down_for) => {
                    self.counters.disconnects += 1;
                    if let Some(pty) = self.pty.take() {
                        unpublish_link(&self.link_path, pty.slave_path());
                    }
                    *lock(&self.shared.slave_path) = None;
                    self.outq.clear();
                    self.decoder.reset();
                    self.reconnect_at = Some(Instant::now() + down_for);
                }
                Control::SettleGate(gate) => self.settle_gate = Some(gate),
                Control::Inject(bytes) => {
                    self.counters.garbage_bytes_injected += bytes.len() as u64;
                    self.outq.push_back((Instant::now(), bytes));
                }
            }
        }
    }

    fn maybe_reconnect(&mut self) {
        let Some(at) = self.reconnect_at else { return };
        if Instant::now() < at {
            return;
        }
        match Pty::open().and_then(|pty| {
            publish_link(&self.link_path, pty.slave_path())?;
            Ok(pty)
        }) {
            Ok(pty) => {
                *lock(&self.shared.slave_path) = Some(pty.slave_path().to_path_buf());
                self.pty = Some(pty);
                self.reconnect_at = None;
            }
            // Try again shortly (e.g. out of ptys).
            Err(_) => self.reconnect_at = Some(Instant::now() + Duration::from_millis(100)),
        }
    }

    fn corrupt(&mut self, byte: &mut u8, ber: f64) -> bool {
        if ber <= 0.0 {
            return false;
        }
        let mut hit = false;
        for bit in 0..8 {
            if self.rng.gen_bool(ber) {
                *byte ^= 1 << bit;
                hit = true;
            }
        }
        hit
    }

    fn receive_byte(&mut self, mut byte: u8, faults: &Faults) {
        if self.corrupt(&mut byte, faults.bit_error_rate) {
            self.rx_frame_hit = true;
        }
        let Some(result) = self.decoder.push(byte) else {
            return;
        };
        if std::mem::take(&mut self.rx_frame_hit) {
            self.counters.rx_frames_corrupted += 1;
        }
        if faults.drop_rate > 0.0 && self.rng.gen_bool(faults.drop_rate) {
            self.counters.rx_frames_dropped += 1;
            return;
        }
        self.counters.frames_received += 1;
        match result {
            Ok(packet) => {
                let (reply, events) = self.fw.handle_packet(packet);
                for p in reply.into_iter().chain(events) {
                    self.send(p, faults);
                }
            }
            Err(err) => {
                if let Some(nak) = self.fw.handle_decode_error(&err) {
                    self.send(nak, faults);
                }
            }
        }
    }

    fn send(&mut self, packet: Packet, faults: &Faults) {
        if faults.drop_rate > 0.0 && self.rng.gen_bool(faults.drop_rate) {
            self.counters.tx_frames_dropped += 1;
            return;
        }
        let mut bytes = Frame::new(packet.seq, &packet.message).as_bytes().to_vec();
        let mut hit = false;
        for b in bytes.iter_mut() {
            hit |= self.corrupt(b, faults.bit_error_rate);
        }
        if hit {
            self.counters.tx_frames_corrupted += 1;
        }
        self.counters.frames_sent += 1;
        self.outq
            .push_back((Instant::now() + faults.reply_delay, bytes));
    }

    fn flush(&mut self) {
        let now = Instant::now();
        while let Some((due, bytes)) = self.outq.front_mut() {
            if *due > now {
                break;
            }
            let Some(pty) = &self.pty else {
                self.outq.clear();
                return;
            };
            match pty.write(bytes) {
                Ok(n) if n < bytes.len() && n > 0 => {
                    bytes.drain(..n);
                    return; // the line is busy; the rest goes out on the next loop
                }
                // Written, or nobody is reading and the line buffer is full: gone, like on a
                // real UART. An I/O error also loses the frame.
                _ => {
                    self.outq.pop_front();
                }
            }
        }
    }

    fn publish(&mut self) {
        let lens = self.fw.lens_position_steps();
        self.shared
            .lens_position_bits
            .store(lens.to_bits(), Ordering::Release);
        *lock(&self.shared.snapshot) = snapshot_of(&self.fw, self.pty.is_some());
        let fwc = self.fw.counters();
        let mut c = self.counters;
        c.bad_frames = fwc.bad_frames;
        c.duplicates = fwc.duplicates;
        c.naks_sent = fwc.naks_sent;
        c.commands = fwc.commands;
        c.moves_completed = fwc.moves_completed;
        c.stalls = fwc.stalls;
        *lock(&self.shared.counters) = c;
    }
}
