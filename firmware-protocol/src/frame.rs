//! Packets and frames: `COBS(version seq msg_id len payload crc16_le) 0x00`.

use crate::cobs;
use crate::crc::crc16;
use crate::message::{Message, MessageError};
use crate::{HEADER_LEN, MAX_FRAME, MAX_PACKET, MAX_PAYLOAD, PROTOCOL_VERSION};

/// A decoded packet: the sequence number and the message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Packet {
    pub seq: u8,
    pub message: Message,
}

/// Why a frame could not be decoded. A decoder always resynchronises at the next 0x00.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// More than [`MAX_FRAME`] bytes without a delimiter; the bytes up to the next 0x00 are lost.
    Overflow,
    /// The COBS encoding is invalid (a corrupted code byte).
    Cobs,
    /// Shorter than a header plus CRC.
    TooShort { len: u8 },
    /// The CRC does not match: the frame was corrupted on the line.
    BadCrc { expected: u16, got: u16 },
    /// The `len` byte disagrees with the frame length (CRC was valid: a sender bug).
    LengthMismatch { seq: u8, msg_id: u8 },
    /// Another protocol version (CRC was valid).
    BadVersion { seq: u8, msg_id: u8, version: u8 },
    /// A CRC-valid packet whose message is unknown or malformed.
    Message {
        seq: u8,
        msg_id: u8,
        error: MessageError,
    },
}

impl DecodeError {
    /// Whether the frame was damaged on the line (as opposed to a well-formed frame the receiver
    /// does not accept).
    pub const fn is_corruption(&self) -> bool {
        matches!(
            self,
            Self::Overflow | Self::Cobs | Self::TooShort { .. } | Self::BadCrc { .. }
        )
    }
}

impl core::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Overflow => write!(f, "frame longer than {MAX_FRAME} bytes"),
            Self::Cobs => write!(f, "invalid COBS encoding"),
            Self::TooShort { len } => write!(f, "packet of {len} bytes is too short"),
            Self::BadCrc { expected, got } => {
                write!(
                    f,
                    "CRC mismatch: computed {expected:#06x}, frame says {got:#06x}"
                )
            }
            Self::LengthMismatch { msg_id, .. } => {
                write!(
                    f,
                    "length byte disagrees with frame length (message {msg_id:#04x})"
                )
            }
            Self::BadVersion { version, .. } => write!(
                f,
                "protocol version {version} (this build speaks version {PROTOCOL_VERSION})"
            ),
            Self::Message { msg_id, error, .. } => match error {
                MessageError::UnknownMessage => write!(f, "unknown message id {msg_id:#04x}"),
                MessageError::BadLength { expected, got } => write!(
                    f,
                    "message {msg_id:#04x}: payload of {got} bytes, expected {expected}"
                ),
                MessageError::BadValue => write!(f, "message {msg_id:#04x}: field out of range"),
            },
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for DecodeError {}

/// Builds the unencoded packet `version seq msg_id len payload crc` into `out`; returns its length.
pub fn encode_packet(seq: u8, message: &Message, out: &mut [u8; MAX_PACKET]) -> usize {
    let mut payload = [0u8; MAX_PAYLOAD];
    let n = message.encode_payload(&mut payload);
    out[0] = PROTOCOL_VERSION;
    out[1] = seq;
    out[2] = message.id();
    out[3] = n as u8;
    out[HEADER_LEN..HEADER_LEN + n].copy_from_slice(&payload[..n]);
    let crc = crc16(&out[..HEADER_LEN + n]);
    out[HEADER_LEN + n..HEADER_LEN + n + 2].copy_from_slice(&crc.to_le_bytes());
    HEADER_LEN + n + 2
}

const _: () = assert!(MAX_FRAME == cobs::max_encoded_len(MAX_PACKET) + 1);

/// Encodes a complete wire frame (COBS packet plus the 0x00 delimiter); returns its length.
pub fn encode_frame(seq: u8, message: &Message, out: &mut [u8; MAX_FRAME]) -> usize {
    let mut packet = [0u8; MAX_PACKET];
    let n = encode_packet(seq, message, &mut packet);
    // MAX_FRAME = max_encoded_len(MAX_PACKET) + 1 (asserted at compile time): cannot fail.
    let m = match cobs::encode(&packet[..n], &mut out[..MAX_FRAME - 1]) {
        Ok(m) => m,
        Err(_) => unreachable!("MAX_FRAME holds every encoded packet"),
    };
    out[m] = 0;
    m + 1
}

/// A fixed-size encoded frame, convenient for queues.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    bytes: [u8; MAX_FRAME],
    len: u8,
}

impl Frame {
    pub fn new(seq: u8, message: &Message) -> Self {
        let mut bytes = [0u8; MAX_FRAME];
        let len = encode_frame(seq, message, &mut bytes) as u8;
        Self { bytes, len }
    }
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }
}

impl core::fmt::Debug for Frame {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Frame(")?;
        for b in self.as_bytes() {
            write!(f, "{b:02x}")?;
        }
        write!(f, ")")
    }
}

/// Parses an unencoded packet (after COBS decoding).
pub fn decode_packet(p: &[u8]) -> Result<Packet, DecodeError> {
    if p.len() < HEADER_LEN + 2 {
        return Err(DecodeError::TooShort {
            len: p.len().min(255) as u8,
        });
    }
    let body_len = p.len() - 2;
    let expected = crc16(&p[..body_len]);
    let got = u16::from_le_bytes([p[body_len], p[body_len + 1]]);
    if expected != got {
        return Err(DecodeError::BadCrc { expected, got });
    }
    let (version, seq, msg_id, len) = (p[0], p[1], p[2], p[3]);
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::BadVersion {
            seq,
            msg_id,
            version,
        });
    }
    if usize::from(len) != body_len - HEADER_LEN {
        return Err(DecodeError::LengthMismatch { seq, msg_id });
    }
    let message = Message::decode(msg_id, &p[HEADER_LEN..body_len])
        .map_err(|error| DecodeError::Message { seq, msg_id, error })?;
    Ok(Packet { seq, message })
}

/// Streaming frame decoder: feed it bytes as they arrive, in any split, get packets out.
///
/// Never panics; after any error it resynchronises at the next 0x00. Empty frames (repeated
/// delimiters) are ignored.
#[derive(Clone)]
pub struct FrameDecoder {
    buf: [u8; MAX_FRAME],
    len: usize,
    overflow: bool,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_FRAME],
            len: 0,
            overflow: false,
        }
    }

    /// Forgets a partially received frame (e.g. after reopening the port).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflow = false;
    }

    /// Feeds one byte; returns a result when the byte completed a (non-empty) frame.
    pub fn push(&mut self, byte: u8) -> Option<Result<Packet, DecodeError>> {
        if byte != 0 {
            if self.len < self.buf.len() {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflow = true;
            }
            return None;
        }
        let (len, overflow) = (self.len, self.overflow);
        self.reset();
        if overflow {
            return Some(Err(DecodeError::Overflow));
        }
        if len == 0 {
            return None;
        }
        let mut packet = [0u8; MAX_FRAME];
        let result = match cobs::decode(&self.buf[..len], &mut packet) {
            Ok(n) => decode_packet(&packet[..n]),
            Err(_) => Err(DecodeError::Cobs),
        };
        Some(result)
    }

    /// Feeds a slice, calling `on_result` for every completed frame.
    pub fn feed(&mut self, bytes: &[u8], mut on_result: impl FnMut(Result<Packet, DecodeError>)) {
        for &b in bytes {
            if let Some(r) = self.push(b) {
                on_result(r);
            }
        }
    }
}
