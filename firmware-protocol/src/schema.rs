//! The message table as data, and its hash: host and firmware built from different tables carry
//! different [`SCHEMA_HASH`]es and refuse each other at Identify.

use crate::id;

/// Who sends a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Host → controller command.
    Command,
    /// Controller → host reply to a command.
    Reply,
    /// Controller → host unsolicited event.
    Event,
}

/// One row of the message table.
#[derive(Debug, Clone, Copy)]
pub struct MessageSpec {
    pub id: u8,
    pub name: &'static str,
    pub direction: Direction,
    /// Fields in wire order, `name:type` separated by spaces (types u8 u16 u32 i32 f32, `[u8;3]`).
    pub fields: &'static str,
    /// Payload length in bytes (sum of the field sizes; checked by a test).
    pub payload_len: u8,
}

/// The message table. Any edit here changes [`SCHEMA_HASH`].
pub const MESSAGE_TABLE: &[MessageSpec] = &[
    MessageSpec {
        id: id::IDENTIFY,
        name: "Identify",
        direction: Direction::Command,
        fields: "",
        payload_len: 0,
    },
    MessageSpec {
        id: id::HOME,
        name: "Home",
        direction: Direction::Command,
        fields: "",
        payload_len: 0,
    },
    MessageSpec {
        id: id::MOVE_TO,
        name: "MoveTo",
        direction: Direction::Command,
        fields: "position_steps:i32 max_speed_steps_per_s:u32",
        payload_len: 8,
    },
    MessageSpec {
        id: id::STOP,
        name: "Stop",
        direction: Direction::Command,
        fields: "",
        payload_len: 0,
    },
    MessageSpec {
        id: id::GET_STATUS,
        name: "GetStatus",
        direction: Direction::Command,
        fields: "",
        payload_len: 0,
    },
    MessageSpec {
        id: id::IDENTIFY_REPLY,
        name: "IdentifyReply",
        direction: Direction::Reply,
        fields: "firmware_version:[u8;3] protocol_version:u8 schema_hash:u32 boot_id:u32 \
                 min_position_steps:i32 max_position_steps:i32 steps_per_mm:f32 \
                 max_speed_steps_per_s:u32 acceleration_steps_per_s2:u32 \
                 homing_speed_steps_per_s:u32 settle_time_ms:u16",
        payload_len: 38,
    },
    MessageSpec {
        id: id::STATUS,
        name: "Status",
        direction: Direction::Reply,
        fields: "position_steps:i32 target_steps:i32 flags:u8 faults:u8 move_seq:u8 \
                 last_result:u8 boot_id:u32",
        payload_len: 16,
    },
    MessageSpec {
        id: id::ACK,
        name: "Ack",
        direction: Direction::Reply,
        fields: "command_id:u8",
        payload_len: 1,
    },
    MessageSpec {
        id: id::NAK,
        name: "Nak",
        direction: Direction::Reply,
        fields: "command_id:u8 reason:u8",
        payload_len: 2,
    },
    MessageSpec {
        id: id::MOVE_DONE,
        name: "MoveDone",
        direction: Direction::Event,
        fields: "move_seq:u8 result:u8 position_steps:i32",
        payload_len: 6,
    },
    MessageSpec {
        id: id::BOOTED,
        name: "Booted",
        direction: Direction::Event,
        fields: "boot_id:u32",
        payload_len: 4,
    },
];

/// The table row of message `msg_id`.
pub const fn spec(msg_id: u8) -> Option<&'static MessageSpec> {
    let mut i = 0;
    while i < MESSAGE_TABLE.len() {
        if MESSAGE_TABLE[i].id == msg_id {
            return Some(&MESSAGE_TABLE[i]);
        }
        i += 1;
    }
    None
}

/// Payload length of message `msg_id`, `None` for an unknown id.
pub const fn payload_len(msg_id: u8) -> Option<u8> {
    match spec(msg_id) {
        Some(s) => Some(s.payload_len),
        None => None,
    }
}

const FNV_OFFSET: u32 = 0x811C_9DC5;
const FNV_PRIME: u32 = 0x0100_0193;

const fn fnv1a(mut hash: u32, bytes: &[u8]) -> u32 {
    let mut i = 0;
    while i < bytes.len() {
        hash ^= bytes[i] as u32;
        hash = hash.wrapping_mul(FNV_PRIME);
        i += 1;
    }
    hash
}

/// FNV-1a (32 bit) over the protocol version and every table row (id, direction, name, fields,
/// payload length), in table order.
pub const fn schema_hash() -> u32 {
    let mut h = fnv1a(FNV_OFFSET, &[crate::PROTOCOL_VERSION]);
    let mut i = 0;
    while i < MESSAGE_TABLE.len() {
        let s = &MESSAGE_TABLE[i];
        let dir = match s.direction {
            Direction::Command => 0u8,
            Direction::Reply => 1,
            Direction::Event => 2,
        };
        h = fnv1a(h, &[s.id, dir]);
        h = fnv1a(h, s.name.as_bytes());
        h = fnv1a(h, &[0]);
        h = fnv1a(h, s.fields.as_bytes());
        h = fnv1a(h, &[0, s.payload_len]);
        i += 1;
    }
    h
}

/// Compile-time hash of [`MESSAGE_TABLE`], carried in IdentifyReply.
pub const SCHEMA_HASH: u32 = schema_hash();

#[cfg(test)]
mod tests {
    use super::*;

    fn field_size(ty: &str) -> usize {
        match ty {
            "u8" => 1,
            "u16" => 2,
            "u32" | "i32" | "f32" => 4,
            "[u8;3]" => 3,
            other => panic!("unknown field type {other}"),
        }
    }

    #[test]
    fn payload_lengths_match_field_lists() {
        for s in MESSAGE_TABLE {
            let sum: usize = s
                .fields
                .split_whitespace()
                .map(|f| field_size(f.split_once(':').expect("name:type").1))
                .sum();
            assert_eq!(sum, usize::from(s.payload_len), "{}", s.name);
            assert!(
                usize::from(s.payload_len) <= crate::MAX_PAYLOAD,
                "{}",
                s.name
            );
        }
    }

    #[test]
    fn ids_are_unique_and_in_their_direction_range() {
        for (i, a) in MESSAGE_TABLE.iter().enumerate() {
            for b in &MESSAGE_TABLE[i + 1..] {
                assert_ne!(a.id, b.id, "{} and {} share an id", a.name, b.name);
            }
            let range_ok = match a.direction {
                Direction::Command => a.id < 0x40,
                Direction::Reply => (0x80..0xC0).contains(&a.id),
                Direction::Event => a.id >= 0xC0,
            };
            assert!(range_ok, "{} id {:#04x} outside its range", a.name, a.id);
        }
    }

    #[test]
    fn hash_depends_on_the_table() {
        assert_eq!(SCHEMA_HASH, schema_hash());
        // The same function over an altered table must differ: emulate by hashing one more byte.
        assert_ne!(SCHEMA_HASH, fnv1a(SCHEMA_HASH, &[0]));
        assert_ne!(SCHEMA_HASH, 0);
    }
}
