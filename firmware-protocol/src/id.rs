//! Message ids. Changing any of these or any payload layout changes [`crate::SCHEMA_HASH`].
//! In a module of their own: the message codec (`message.rs`) and the table (`schema.rs`)
//! both read them, and neither reads the other's ids.

pub const IDENTIFY: u8 = 0x01;
pub const HOME: u8 = 0x02;
pub const MOVE_TO: u8 = 0x03;
pub const STOP: u8 = 0x04;
pub const GET_STATUS: u8 = 0x05;
pub const IDENTIFY_REPLY: u8 = 0x81;
pub const STATUS: u8 = 0x85;
pub const ACK: u8 = 0x90;
pub const NAK: u8 = 0x91;
pub const MOVE_DONE: u8 = 0xC0;
pub const BOOTED: u8 = 0xC1;
