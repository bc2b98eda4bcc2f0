//! The message table: ids, payload layouts (little-endian, fixed length) and typed values.
//!
//! Commands (host → controller) have ids 0x01–0x3F, replies 0x80–0xBF (reply id = command id |
//! 0x80 where there is a dedicated reply), events (unsolicited, controller → host) 0xC0–0xFF.

pub use crate::id;

/// Why the controller refused a command (payload of [`Message::Nak`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum NakReason {
    /// A frame arrived with a bad CRC (or undecodable COBS); the host should retransmit.
    BadCrc = 1,
    /// The message id is not a command this firmware knows.
    UnknownMessage = 2,
    /// The target is outside the soft limits.
    OutOfRange = 3,
    /// The axis has not been homed since boot (or lost homing after a stall).
    NotHomed = 4,
    /// A stall fault is latched; home to clear it.
    Stalled = 5,
    /// The controller is homing and cannot accept this command now.
    Busy = 6,
    /// The payload length does not match the message table.
    BadLength = 7,
    /// The header carries another protocol version.
    BadVersion = 8,
}

impl NakReason {
    pub const fn from_u8(code: u8) -> Option<Self> {
        Some(match code {
            1 => Self::BadCrc,
            2 => Self::UnknownMessage,
            3 => Self::OutOfRange,
            4 => Self::NotHomed,
            5 => Self::Stalled,
            6 => Self::Busy,
            7 => Self::BadLength,
            8 => Self::BadVersion,
            _ => return None,
        })
    }

    /// A short human-readable description.
    pub const fn describe(self) -> &'static str {
        match self {
            Self::BadCrc => "frame failed its CRC check",
            Self::UnknownMessage => "unknown message id",
            Self::OutOfRange => "target outside the soft limits",
            Self::NotHomed => "axis not homed",
            Self::Stalled => "stall fault latched (home to clear)",
            Self::Busy => "controller busy homing",
            Self::BadLength => "payload length does not match the message table",
            Self::BadVersion => "unsupported protocol version",
        }
    }
}

/// How a motion (a move or homing) ended (payload of [`Message::MoveDone`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MoveResult {
    /// The target was reached and the settle time has elapsed.
    Reached = 0,
    /// A Stop command (or a superseding command) ended the motion early.
    Stopped = 1,
    /// The motor stalled; homing is lost and a stall fault is latched.
    Stalled = 2,
    /// Homing completed; the position is now 0 at the home switch.
    Homed = 3,
    /// Homing failed (switch not found); the axis stays unhomed.
    HomingFailed = 4,
}

impl MoveResult {
    pub const fn from_u8(code: u8) -> Option<Self> {
        Some(match code {
            0 => Self::Reached,
            1 => Self::Stopped,
            2 => Self::Stalled,
            3 => Self::Homed,
            4 => Self::HomingFailed,
            _ => return None,
        })
    }
}

/// Status bits (byte `flags` of [`Status`]).
pub mod flags {
    /// A motion (move, homing or settling) is in progress.
    pub const MOVING: u8 = 0x01;
    /// The axis has been homed since boot and the position is trustworthy.
    pub const HOMED: u8 = 0x02;
    /// Homing is in progress.
    pub const HOMING: u8 = 0x04;
    pub const ALL: u8 = MOVING | HOMED | HOMING;
}

/// Fault bits (byte `faults` of [`Status`]); latched until the next successful homing.
pub mod faults {
    /// The motor stalled (lost steps); the position is no longer trustworthy.
    pub const STALLED: u8 = 0x01;
    /// Homing did not find the home switch.
    pub const HOMING_FAILED: u8 = 0x02;
    pub const ALL: u8 = STALLED | HOMING_FAILED;
}

/// MoveTo payload: move to an absolute position (absolute, so a retransmission is harmless).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MoveTo {
    pub position_steps: i32,
    /// Speed cap for this move; 0 means the firmware's maximum.
    pub max_speed_steps_per_s: u32,
}

/// IdentifyReply payload. Its first 8 bytes are frozen across protocol versions so that a host
/// can always tell which firmware it is talking to.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct Identity {
    pub firmware_version: [u8; 3],
    pub protocol_version: u8,
    pub schema_hash: u32,
    /// Random per boot; a change means the controller reset.
    pub boot_id: u32,
    pub min_position_steps: i32,
    pub max_position_steps: i32,
    pub steps_per_mm: f32,
    pub max_speed_steps_per_s: u32,
    pub acceleration_steps_per_s2: u32,
    pub homing_speed_steps_per_s: u32,
    pub settle_time_ms: u16,
}

/// Status payload (reply to GetStatus).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Status {
    pub position_steps: i32,
    pub target_steps: i32,
    /// [`flags`] bits.
    pub flags: u8,
    /// [`faults`] bits.
    pub faults: u8,
    /// Sequence number of the command that started the current or last motion.
    pub move_seq: u8,
    /// How the last motion ended; `None` while the first motion since boot has not ended.
    pub last_result: Option<MoveResult>,
    pub boot_id: u32,
}

impl Status {
    pub const fn moving(&self) -> bool {
        self.flags & flags::MOVING != 0
    }
    pub const fn homed(&self) -> bool {
        self.flags & flags::HOMED != 0
    }
    pub const fn homing(&self) -> bool {
        self.flags & flags::HOMING != 0
    }
    pub const fn stalled(&self) -> bool {
        self.faults & faults::STALLED != 0
    }
}

/// MoveDone event payload: a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MoveDone {
    /// Sequence number of the command (MoveTo or Home) that started this motion.
    pub move_seq: u8,
    pub result: MoveResult,
    pub position_steps: i32,
}

/// Every message of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// Who are you? Also starts a host session (the controller forgets its duplicate cache).
    Identify,
    /// Find the home switch and set the position to 0 there.
    Home,
    MoveTo(MoveTo),
    /// Decelerate to a stop.
    Stop,
    GetStatus,
    IdentifyReply(Identity),
    Status(Status),
    /// The command with this id was accepted.
    Ack {
        command_id: u8,
    },
    /// The command with this id was refused.
    Nak {
        command_id: u8,
        reason: NakReason,
    },
    MoveDone(MoveDone),
    /// Sent once after every boot (seq 0); the host re-identifies and re-homes.
    Booted {
        boot_id: u32,
    },
}

/// Why a CRC-valid packet does not hold a valid message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageError {
    UnknownMessage,
    BadLength {
        expected: u8,
        got: u8,
    },
    /// A field holds a value outside its enumeration (e.g. an unknown Nak reason).
    BadValue,
}

fn put_u16(out: &mut [u8], at: usize, v: u16) {
    out[at..at + 2].copy_from_slice(&v.to_le_bytes());
}
fn put_u32(out: &mut [u8], at: usize, v: u32) {
    out[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn get_u16(p: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([p[at], p[at + 1]])
}
fn get_u32(p: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

impl Message {
    /// The message id.
    pub const fn id(&self) -> u8 {
        match self {
            Self::Identify => id::IDENTIFY,
            Self::Home => id::HOME,
            Self::MoveTo(_) => id::MOVE_TO,
            Self::Stop => id::STOP,
            Self::GetStatus => id::GET_STATUS,
            Self::IdentifyReply(_) => id::IDENTIFY_REPLY,
            Self::Status(_) => id::STATUS,
            Self::Ack { .. } => id::ACK,
            Self::Nak { .. } => id::NAK,
            Self::MoveDone(_) => id::MOVE_DONE,
            Self::Booted { .. } => id::BOOTED,
        }
    }

    /// Whether this is a host → controller command.
    pub const fn is_command(&self) -> bool {
        self.id() < 0x40
    }

    /// Whether this command changes controller state (and so is answered from the duplicate
    /// cache when retransmitted).
    pub const fn is_mutating(&self) -> bool {
        matches!(self, Self::Home | Self::MoveTo(_) | Self::Stop)
    }

    /// Writes the payload into `out` (at least [`crate::MAX_PAYLOAD`] bytes); returns its length.
    ///
    /// # Panics
    /// Never for `out.len() >= MAX_PAYLOAD` (all payloads are shorter, checked by tests).
    pub fn encode_payload(&self, out: &mut [u8; crate::MAX_PAYLOAD]) -> usize {
        match *self {
            Self::Identify | Self::Home | Self::Stop | Self::GetStatus => 0,
            Self::MoveTo(m) => {
                put_u32(out, 0, m.position_steps as u32);
                put_u32(out, 4, m.max_speed_steps_per_s);
                8
            }
            Self::IdentifyReply(i) => {
                out[0..3].copy_from_slice(&i.firmware_version);
                out[3] = i.protocol_version;
                put_u32(out, 4, i.schema_hash);
                put_u32(out, 8, i.boot_id);
                put_u32(out, 12, i.min_position_steps as u32);
                put_u32(out, 16, i.max_position_steps as u32);
                put_u32(out, 20, i.steps_per_mm.to_bits());
                put_u32(out, 24, i.max_speed_steps_per_s);
                put_u32(out, 28, i.acceleration_steps_per_s2);
                put_u32(out, 32, i.homing_speed_steps_per_s);
                put_u16(out, 36, i.settle_time_ms);
                38
            }
            Self::Status(s) => {
                put_u32(out, 0, s.position_steps as u32);
                put_u32(out, 4, s.target_steps as u32);
                out[8] = s.flags;
                out[9] = s.faults;
                out[10] = s.move_seq;
                out[11] = s.last_result.map_or(0xFF, |r| r as u8);
                put_u32(out, 12, s.boot_id);
                16
            }
            Self::Ack { command_id } => {
                out[0] = command_id;
                1
            }
            Self::Nak { command_id, reason } => {
                out[0] = command_id;
                out[1] = reason as u8;
                2
            }
            Self::MoveDone(d) => {
                out[0] = d.move_seq;
                out[1] = d.result as u8;
                put_u32(out, 2, d.position_steps as u32);
                6
            }
            Self::Booted { boot_id } => {
                put_u32(out, 0, boot_id);
                4
            }
        }
    }

    /// Decodes the payload of message `msg_id`.
    pub fn decode(msg_id: u8, p: &[u8]) -> Result<Self, MessageError> {
        let expected = crate::schema::payload_len(msg_id).ok_or(MessageError::UnknownMessage)?;
        if p.len() != usize::from(expected) {
            return Err(MessageError::BadLength {
                expected,
                got: p.len().min(255) as u8,
            });
        }
        // From here on every index is within `expected`, the fixed layout length.
        Ok(match msg_id {
            id::IDENTIFY => Self::Identify,
            id::HOME => Self::Home,
            id::STOP => Self::Stop,
            id::GET_STATUS => Self::GetStatus,
            id::MOVE_TO => Self::MoveTo(MoveTo {
                position_steps: get_u32(p, 0) as i32,
                max_speed_steps_per_s: get_u32(p, 4),
            }),
            id::IDENTIFY_REPLY => Self::IdentifyReply(Identity {
                firmware_version: [p[0], p[1], p[2]],
                protocol_version: p[3],
                schema_hash: get_u32(p, 4),
                boot_id: get_u32(p, 8),
                min_position_steps: get_u32(p, 12) as i32,
                max_position_steps: get_u32(p, 16) as i32,
                steps_per_mm: f32::from_bits(get_u32(p, 20)),
                max_speed_steps_per_s: get_u32(p, 24),
                acceleration_steps_per_s2: get_u32(p, 28),
                homing_speed_steps_per_s: get_u32(p, 32),
                settle_time_ms: get_u16(p, 36),
            }),
            id::STATUS => Self::Status(Status {
                position_steps: get_u32(p, 0) as i32,
                target_steps: get_u32(p, 4) as i32,
                flags: p[8],
                faults: p[9],
                move_seq: p[10],
                last_result: match p[11] {
                    0xFF => None,
                    code => Some(MoveResult::from_u8(code).ok_or(MessageError::BadValue)?),
                },
                boot_id: get_u32(p, 12),
            }),
            id::ACK => Self::Ack { command_id: p[0] },
            id::NAK => Self::Nak {
                command_id: p[0],
                reason: NakReason::from_u8(p[1]).ok_or(MessageError::BadValue)?,
            },
            id::MOVE_DONE => Self::MoveDone(MoveDone {
                move_seq: p[0],
                result: MoveResult::from_u8(p[1]).ok_or(MessageError::BadValue)?,
                position_steps: get_u32(p, 2) as i32,
            }),
            id::BOOTED => Self::Booted {
                boot_id: get_u32(p, 0),
            },
            _ => return Err(MessageError::UnknownMessage),
        })
    }
}
