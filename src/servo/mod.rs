//! Host driver for the lens-servo controller (wire protocol in `firmware-protocol`).
//!
//! One driver thread owns the serial port and runs the protocol (stop-and-wait commands with
//! bounded retransmission, MoveDone events with status polling as fallback, reconnection with
//! exponential backoff, re-identify and re-home). The rest of the daemon talks to it through the
//! cloneable, async [`ServoHandle`]; nothing else opens the port.

mod driver;
mod engine;
mod transport;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use firmware_protocol::{NakReason, Status};
use tokio::sync::{oneshot, watch};

pub use driver::ServoHandle;

/// Default line speed of the controller (USB CDC-ACM ignores it; a real UART does not).
pub const DEFAULT_BAUD: u32 = 115_200;

/// When the driver homes on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HomePolicy {
    /// Home at connect when the controller is not homed, after every reconnect or controller
    /// reset, and before a move when homing was lost (daemon).
    Auto,
    /// Never home unasked; moves on an unhomed axis fail with [`ServoError::NotHomed`] (bench CLI).
    Manual,
}

/// Driver settings. The defaults suit a USB CDC-ACM controller at 115200 baud.
#[derive(Debug, Clone)]
pub struct ServoConfig {
    /// Serial device, e.g. `/dev/ttyACM0` or a `/dev/serial/by-id/...` link.
    pub port: String,
    pub baud: u32,
    /// How long to wait for the reply to one transmission of a command.
    pub reply_timeout: Duration,
    /// Transmissions of one command before the link is declared lost (≥ 1).
    pub max_attempts: u32,
    /// While waiting for MoveDone, poll GetStatus this often (covers a lost MoveDone and
    /// detects resets mid-move).
    pub status_poll_interval: Duration,
    /// When idle, poll GetStatus this often (detects unplug and reset between moves).
    pub heartbeat_interval: Duration,
    /// Move timeout = predicted motion time × `move_timeout_factor` + `move_timeout_margin`.
    pub move_timeout_factor: f64,
    pub move_timeout_margin: Duration,
    pub home_policy: HomePolicy,
    /// First reconnect delay; doubles after each failure up to `backoff_max`.
    pub backoff_initial: Duration,
    pub backoff_max: Duration,
    /// How long a command waits for the driver to (re)connect before failing with NotReady.
    pub ready_timeout: Duration,
}

impl ServoConfig {
    pub fn new(port: impl Into<String>) -> Self {
        Self {
            port: port.into(),
            baud: DEFAULT_BAUD,
            reply_timeout: Duration::from_millis(50),
            max_attempts: 6,
            status_poll_interval: Duration::from_millis(100),
            heartbeat_interval: Duration::from_millis(500),
            move_timeout_factor: 1.5,
            move_timeout_margin: Duration::from_millis(500),
            home_policy: HomePolicy::Auto,
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_secs(5),
            ready_timeout: Duration::from_secs(10),
        }
    }

    fn validate(&self) -> Result<(), ServoError> {
        let bad = |what: &str| Err(ServoError::Config(what.to_string()));
        if self.max_attempts == 0 {
            return bad("max_attempts must be at least 1");
        }
        if self.reply_timeout.is_zero() || self.status_poll_interval.is_zero() {
            return bad("reply_timeout and status_poll_interval must be positive");
        }
        if !(self.move_timeout_factor.is_finite() && self.move_timeout_factor >= 1.0) {
            return bad("move_timeout_factor must be a finite number >= 1");
        }
        if self.backoff_initial.is_zero() || self.backoff_max < self.backoff_initial {
            return bad("backoff_initial must be positive and at most backoff_max");
        }
        Ok(())
    }
}

/// Every failure of the servo driver.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServoError {
    #[error("invalid servo configuration: {0}")]
    Config(String),
    #[error("cannot open serial port {port}: {reason}")]
    Open { port: String, reason: String },
    #[error("serial link to the controller lost: {0}")]
    Disconnected(String),
    #[error("no valid reply to {command} after {attempts} transmissions ({timeout_ms} ms each)")]
    NoReply {
        command: &'static str,
        attempts: u32,
        timeout_ms: u64,
    },
    #[error(
        "controller speaks protocol version {firmware}, this build speaks version {host}: \
         update the firmware or focusd"
    )]
    ProtocolVersion { host: u8, firmware: u8 },
    #[error(
        "controller firmware was built from another message table (schema hash {firmware:#010x}, \
         focusd has {host:#010x}): refusing to talk to it; flash a matching firmware"
    )]
    SchemaMismatch { host: u32, firmware: u32 },
    #[error("controller reported invalid axis parameters: {0}")]
    BadIdentity(String),
    #[error("target {position_steps} steps is outside the soft limits [{min_steps}, {max_steps}]")]
    OutOfRange {
        position_steps: i32,
        min_steps: i32,
        max_steps: i32,
    },
    #[error("the axis is not homed: run `home` first")]
    NotHomed,
    #[error("the motor stalled at about {position_steps} steps; homing is lost (home to clear)")]
    Stalled { position_steps: i32 },
    #[error("a stall fault is latched on the controller; home to clear it")]
    StallLatched,
    #[error("the controller is busy homing")]
    Busy,
    #[error("the motion was stopped at {position_steps} steps before reaching {target_steps}")]
    Stopped {
        position_steps: i32,
        target_steps: i32,
    },
    #[error("homing failed: the home switch was not found")]
    HomingFailed,
    #[error(
        "move to {target_steps} steps did not finish within {timeout_ms} ms \
         (last reported position {last_position_steps:?})"
    )]
    MoveTimeout {
        target_steps: i32,
        timeout_ms: u64,
        last_position_steps: Option<i32>,
    },
    #[error(
        "the controller reset (boot id {old_boot_id:#010x} → {new_boot_id:#010x}); homing was lost"
    )]
    ControllerReset { old_boot_id: u32, new_boot_id: u32 },
    #[error("the controller refused {command}: {}", reason.describe())]
    Refused {
        command: &'static str,
        reason: NakReason,
    },
    #[error("unexpected reply to {command}: {detail}")]
    Protocol {
        command: &'static str,
        detail: String,
    },
    #[error("servo not ready after {waited_ms} ms ({state}); last error: {last_error}")]
    NotReady {
        state: LinkState,
        waited_ms: u64,
        last_error: String,
    },
    #[error("the servo driver has shut down")]
    DriverGone,
}

impl ServoError {
    /// Whether the link must be torn down and reopened after this error.
    pub fn is_link_loss(&self) -> bool {
        matches!(self, Self::Disconnected(_) | Self::NoReply { .. })
    }

    /// Whether retrying can never help (wrong firmware, bad config).
    pub fn is_incompatible(&self) -> bool {
        matches!(
            self,
            Self::ProtocolVersion { .. }
                | Self::SchemaMismatch { .. }
                | Self::BadIdentity(_)
                | Self::Config(_)
        )
    }
}

/// Where the driver's connection stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkState {
    /// Opening the port and identifying (first time or after a loss).
    Connecting,
    /// Waiting before the next reconnect attempt.
    Backoff,
    /// Homing (at connect or after a reset/reconnect).
    Homing,
    /// Connected and homed: moves are accepted.
    Ready,
    /// Connected but not homed (manual policy, or homing failed).
    NotHomed,
    /// Connected firmware is incompatible; retrying with backoff.
    Incompatible,
    /// The driver thread has exited.
    ShutDown,
}

impl std::fmt::Display for LinkState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = match self {
            Self::Connecting => "connecting",
            Self::Backoff => "waiting to reconnect",
            Self::Homing => "homing",
            Self::Ready => "ready",
            Self::NotHomed => "not homed",
            Self::Incompatible => "incompatible firmware",
            Self::ShutDown => "shut down",
        };
        f.write_str(s)
    }
}

/// What the controller said about itself at Identify: the protocol's own `Identity` (its
/// `serde` feature derives what the API reports), under the name the host uses.
pub use firmware_protocol::Identity as ControllerInfo;

/// A decoded GetStatus reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ServoStatus {
    pub lens_position_steps: i32,
    pub target_steps: i32,
    pub moving: bool,
    pub homed: bool,
    pub homing: bool,
    pub stalled: bool,
    pub homing_failed: bool,
    pub boot_id: u32,
}

impl From<Status> for ServoStatus {
    fn from(s: Status) -> Self {
        Self {
            lens_position_steps: s.position_steps,
            target_steps: s.target_steps,
            moving: s.moving(),
            homed: s.homed(),
            homing: s.homing(),
            stalled: s.stalled(),
            homing_failed: s.faults & firmware_protocol::faults::HOMING_FAILED != 0,
            boot_id: s.boot_id,
        }
    }
}

/// Outcome of a completed move or homing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct MoveReport {
    pub target_steps: i32,
    pub lens_position_steps: i32,
    /// From sending the command to receiving MoveDone (or the status that showed completion).
    #[serde(serialize_with = "ser_ms")]
    pub elapsed: Duration,
    /// Retransmissions this move needed (all commands involved).
    pub retransmissions: u64,
}

fn ser_ms<S: serde::Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(d.as_secs_f64() * 1000.0)
}

/// The driver's published state (a `watch` channel; cheap to read at any time).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DriverState {
    pub link: LinkState,
    pub controller: Option<ControllerInfo>,
    pub last_status: Option<ServoStatus>,
    pub last_error: Option<String>,
}

macro_rules! counters {
    ($($(#[$doc:meta])* $name:ident),* $(,)?) => {
        /// Live counters, shared with the driver thread (for Prometheus metrics later).
        #[derive(Debug, Default)]
        pub struct Counters { $($(#[$doc])* pub $name: AtomicU64,)* }

        /// A copy of the counters at one moment.
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
        pub struct CountersSnapshot { $($(#[$doc])* pub $name: u64,)* }

        impl Counters {
            pub fn snapshot(&self) -> CountersSnapshot {
                CountersSnapshot { $($name: self.$name.load(Ordering::Relaxed),)* }
            }
        }
    };
}

counters! {
    /// Command frames sent, retransmissions included.
    frames_sent,
    /// Frames received that decoded to a packet.
    frames_received,
    /// Second and later transmissions of a command.
    retransmissions,
    /// Received frames that failed COBS or CRC checks (line corruption).
    crc_errors,
    /// BadCrc Naks: the controller saw one of our frames corrupted.
    bad_crc_naks,
    /// Transmissions that got no reply within `reply_timeout`.
    reply_timeouts,
    /// Replies with a stale sequence number (answers to earlier transmissions), ignored.
    stale_replies,
    /// GetStatus polls while waiting for a motion.
    status_polls,
    moves_ok,
    moves_failed,
    homes,
    /// Times the link was declared lost.
    link_losses,
    /// Successful reconnects after a loss.
    reconnects,
    /// Failed connect attempts.
    connect_failures,
    /// Controller resets detected (boot id change, Booted event, homing lost).
    resets_detected,
}

pub(crate) fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

type Reply<T> = oneshot::Sender<Result<T, ServoError>>;

/// Requests from handles to the driver thread.
enum Request {
    Identify(Reply<ControllerInfo>),
    Status(Reply<ServoStatus>),
    Home(Reply<MoveReport>),
    MoveTo {
        position_steps: i32,
        max_speed_steps_per_s: u32,
        reply: Reply<MoveReport>,
    },
    Stop(Reply<ServoStatus>),
    Shutdown,
}

/// Shared between handles and the driver thread.
struct Shared {
    counters: Arc<Counters>,
    state: watch::Sender<DriverState>,
}

impl Shared {
    fn new() -> Arc<Self> {
        let (state, _) = watch::channel(DriverState {
            link: LinkState::Connecting,
            controller: None,
            last_status: None,
            last_error: None,
        });
        Arc::new(Self {
            counters: Arc::new(Counters::default()),
            state,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation_rejects_nonsense() {
        let mut c = ServoConfig::new("/dev/null");
        assert!(c.validate().is_ok());
        c.max_attempts = 0;
        assert!(matches!(c.validate(), Err(ServoError::Config(_))));
        let mut c = ServoConfig::new("/dev/null");
        c.move_timeout_factor = f64::NAN;
        assert!(c.validate().is_err());
        let mut c = ServoConfig::new("/dev/null");
        c.backoff_max = Duration::ZERO;
        assert!(c.validate().is_err());
    }

    #[test]
    fn error_messages_say_what_to_do() {
        let e = ServoError::SchemaMismatch {
            host: 1,
            firmware: 2,
        };
        assert!(e.to_string().contains("another message table"));
        assert!(e.is_incompatible() && !e.is_link_loss());
        let e = ServoError::Refused {
            command: "MoveTo",
            reason: NakReason::Busy,
        };
        assert_eq!(
            e.to_string(),
            "the controller refused MoveTo: controller busy homing"
        );
    }

    #[test]
    fn counters_snapshot_copies_values() {
        let c = Counters::default();
        bump(&c.retransmissions);
        bump(&c.retransmissions);
        bump(&c.reconnects);
        let s = c.snapshot();
        assert_eq!((s.retransmissions, s.reconnects, s.crc_errors), (2, 1, 0));
    }
}
