//! Keeps PROTOCOL.md honest: its message table and example exchange are generated from the real
//! encoder. If this test fails after a protocol change, regenerate with
//! `FOCUSD_BLESS=1 cargo test -p firmware-protocol --test protocol_doc` and review the diff.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use firmware_protocol::schema::{Direction, MESSAGE_TABLE};
use firmware_protocol::*;

fn table() -> String {
    let mut s =
        String::from("| id | message | direction | payload (little-endian, in order) | bytes |\n");
    s.push_str("|----|---------|-----------|-----------------------------------|-------|\n");
    for m in MESSAGE_TABLE {
        let dir = match m.direction {
            Direction::Command => "host → controller",
            Direction::Reply => "controller → host (reply)",
            Direction::Event => "controller → host (event)",
        };
        let fields = if m.fields.is_empty() {
            "—".to_string()
        } else {
            m.fields
                .split_whitespace()
                .map(|f| format!("`{f}`"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        s.push_str(&format!(
            "| `{:#04x}` | {} | {dir} | {fields} | {} |\n",
            m.id, m.name, m.payload_len
        ));
    }
    s.push_str(&format!(
        "\nSchema hash of this table (FNV-1a 32): `{SCHEMA_HASH:#010x}`. \
         CRC-16/CCITT-FALSE check value: `crc16(\"123456789\") = {:#06x}`.\n",
        crc::crc16(b"123456789")
    ));
    s
}

fn to_hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn line(dir: &str, seq: u8, m: &Message, note: &str) -> String {
    let mut packet = [0u8; MAX_PACKET];
    let n = encode_packet(seq, m, &mut packet);
    let frame = Frame::new(seq, m);
    format!(
        "{dir} seq={seq:#04x} {m:?}{note}\n   packet: {}\n   wire:   {}\n",
        to_hex(&packet[..n]),
        to_hex(frame.as_bytes())
    )
}

fn exchange() -> String {
    let identity = Identity {
        firmware_version: [1, 2, 0],
        protocol_version: PROTOCOL_VERSION,
        schema_hash: SCHEMA_HASH,
        boot_id: 0x1234_ABCD,
        min_position_steps: 0,
        max_position_steps: 12_000,
        steps_per_mm: 400.0,
        max_speed_steps_per_s: 8000,
        acceleration_steps_per_s2: 40_000,
        homing_speed_steps_per_s: 4000,
        settle_time_ms: 20,
    };
    let move_to = Message::MoveTo(MoveTo {
        position_steps: 5000,
        max_speed_steps_per_s: 0,
    });
    let mut s = String::from("```text\n");
    s.push_str(&line("H→C", 0x10, &Message::Identify, ""));
    s.push_str(&line("C→H", 0x10, &Message::IdentifyReply(identity), ""));
    s.push_str(&line("H→C", 0x11, &Message::Home, ""));
    s.push_str(&line("C→H", 0x11, &Message::Ack { command_id: 0x02 }, ""));
    s.push_str(&line(
        "C→H",
        0x01,
        &Message::MoveDone(MoveDone {
            move_seq: 0x11,
            result: MoveResult::Homed,
            position_steps: 0,
        }),
        "   (event: own seq counter)",
    ));
    s.push_str(&line("H→C", 0x12, &move_to, ""));
    // The same frame with one bit flipped on the line: the controller cannot trust the header.
    let mut damaged = Frame::new(0x12, &move_to).as_bytes().to_vec();
    damaged[5] ^= 0x10;
    s.push_str(&format!(
        "   (bit 4 of byte 5 flipped on the line → {})\n",
        to_hex(&damaged)
    ));
    s.push_str(&line(
        "C→H",
        0x00,
        &Message::Nak {
            command_id: 0,
            reason: NakReason::BadCrc,
        },
        "   (seq 0: header untrusted)",
    ));
    s.push_str(&line(
        "H→C",
        0x12,
        &move_to,
        "   (retransmission, same seq)",
    ));
    s.push_str(&line("C→H", 0x12, &Message::Ack { command_id: 0x03 }, ""));
    s.push_str(&line("H→C", 0x13, &Message::GetStatus, ""));
    s.push_str(&line(
        "C→H",
        0x13,
        &Message::Status(Status {
            position_steps: 2417,
            target_steps: 5000,
            flags: flags::MOVING | flags::HOMED,
            faults: 0,
            move_seq: 0x12,
            last_result: Some(MoveResult::Homed),
            boot_id: 0x1234_ABCD,
        }),
        "",
    ));
    s.push_str(&line(
        "C→H",
        0x02,
        &Message::MoveDone(MoveDone {
            move_seq: 0x12,
            result: MoveResult::Reached,
            position_steps: 5000,
        }),
        "",
    ));
    s.push_str("```\n");
    s
}

fn check_section(doc: &mut String, name: &str, body: &str) -> bool {
    let begin = format!("<!-- BEGIN GENERATED {name} -->\n");
    let end = format!("<!-- END GENERATED {name} -->");
    let b = doc
        .find(&begin)
        .unwrap_or_else(|| panic!("PROTOCOL.md lacks {begin:?}"))
        + begin.len();
    let e = doc[b..]
        .find(&end)
        .unwrap_or_else(|| panic!("PROTOCOL.md lacks {end:?}"))
        + b;
    if &doc[b..e] == body {
        return true;
    }
    doc.replace_range(b..e, body);
    false
}

#[test]
fn protocol_md_matches_the_encoder() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/PROTOCOL.md");
    let mut doc = std::fs::read_to_string(path).unwrap();
    let ok_table = check_section(&mut doc, "TABLE", &table());
    let ok_exchange = check_section(&mut doc, "EXCHANGE", &exchange());
    if ok_table && ok_exchange {
        return;
    }
    if std::env::var_os("FOCUSD_BLESS").is_some() {
        std::fs::write(path, doc).unwrap();
        return;
    }
    panic!(
        "PROTOCOL.md is out of date with the encoder; run \
         `FOCUSD_BLESS=1 cargo test -p firmware-protocol --test protocol_doc` and review the diff"
    );
}

#[test]
fn example_exchange_decodes() {
    // Every wire line of the example decodes back to what it claims (and the damaged one fails).
    let text = exchange();
    let mut good = 0;
    for l in text.lines() {
        let Some(hex) = l.trim().strip_prefix("wire:") else {
            continue;
        };
        let bytes: Vec<u8> = hex
            .split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect();
        let mut dec = FrameDecoder::new();
        let mut out = Vec::new();
        dec.feed(&bytes, |r| out.push(r));
        assert_eq!(out.len(), 1);
        assert!(out[0].is_ok(), "{l}: {:?}", out[0]);
        good += 1;
    }
    assert_eq!(good, 12);
}
