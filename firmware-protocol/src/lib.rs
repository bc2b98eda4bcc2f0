//! The focusd lens-servo wire protocol, shared by the host driver, the firmware and the simulator.
//!
//! `no_std` and allocation-free; the `std` feature adds host conveniences (`std::error::Error`,
//! `Vec`-returning encoders). The byte layouts, state machine and timeouts are specified in
//! `PROTOCOL.md` beside this crate.
#![cfg_attr(not(feature = "std"), no_std)]

pub mod cobs;
pub mod crc;
pub mod frame;
pub mod id;
pub mod message;
pub mod schema;

pub use frame::{
    decode_packet, encode_frame, encode_packet, DecodeError, Frame, FrameDecoder, Packet,
};
pub use message::{
    faults, flags, Identity, Message, MessageError, MoveDone, MoveResult, MoveTo, NakReason, Status,
};
pub use schema::SCHEMA_HASH;

/// Version byte of every packet header; bumped on incompatible framing changes.
pub const PROTOCOL_VERSION: u8 = 1;
/// Header: version, seq, msg_id, len.
pub const HEADER_LEN: usize = 4;
/// Largest payload of any message (the table's largest is 38 bytes).
pub const MAX_PAYLOAD: usize = 48;
/// Largest unencoded packet: header, payload and CRC-16.
pub const MAX_PACKET: usize = HEADER_LEN + MAX_PAYLOAD + 2;
/// Largest wire frame: COBS-encoded packet plus the 0x00 delimiter.
pub const MAX_FRAME: usize = cobs::max_encoded_len(MAX_PACKET) + 1;

/// Formats bytes as lowercase hex pairs separated by spaces (for logs).
#[cfg(feature = "std")]
pub fn to_hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}
