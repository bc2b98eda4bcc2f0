//! Property tests of the codec: round trips, arbitrary input, resynchronisation, split reads.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use firmware_protocol::*;
use proptest::prelude::*;

fn arb_move_result() -> impl Strategy<Value = MoveResult> {
    (0u8..5).prop_filter_map("0..5 are valid", MoveResult::from_u8)
}

fn arb_nak_reason() -> impl Strategy<Value = NakReason> {
    (1u8..9).prop_filter_map("1..9 are valid", NakReason::from_u8)
}

fn arb_message() -> impl Strategy<Value = Message> {
    prop_oneof![
        Just(Message::Identify),
        Just(Message::Home),
        Just(Message::Stop),
        Just(Message::GetStatus),
        (any::<i32>(), any::<u32>()).prop_map(|(position_steps, max_speed_steps_per_s)| {
            Message::MoveTo(MoveTo {
                position_steps,
                max_speed_steps_per_s,
            })
        }),
        (
            any::<[u8; 3]>(),
            any::<u8>(),
            any::<u32>(),
            any::<u32>(),
            any::<i32>(),
            any::<i32>(),
            -1.0e6f32..1.0e6,
            any::<u32>(),
            any::<u32>(),
            any::<u32>(),
            any::<u16>()
        )
            .prop_map(
                |(fw, pv, sh, boot, min, max, spm, vmax, acc, home, settle)| {
                    Message::IdentifyReply(Identity {
                        firmware_version: fw,
                        protocol_version: pv,
                        schema_hash: sh,
                        boot_id: boot,
                        min_position_steps: min,
                        max_position_steps: max,
                        steps_per_mm: spm,
                        max_speed_steps_per_s: vmax,
                        acceleration_steps_per_s2: acc,
                        homing_speed_steps_per_s: home,
                        settle_time_ms: settle,
                    })
                }
            ),
        (
            any::<i32>(),
            any::<i32>(),
            any::<u8>(),
            any::<u8>(),
            any::<u8>(),
            proptest::option::of(arb_move_result()),
            any::<u32>()
        )
            .prop_map(|(p, t, fl, fa, ms, lr, boot)| Message::Status(Status {
                position_steps: p,
                target_steps: t,
                flags: fl,
                faults: fa,
                move_seq: ms,
                last_result: lr,
                boot_id: boot,
            })),
        any::<u8>().prop_map(|command_id| Message::Ack { command_id }),
        (any::<u8>(), arb_nak_reason())
            .prop_map(|(command_id, reason)| Message::Nak { command_id, reason }),
        (any::<u8>(), arb_move_result(), any::<i32>()).prop_map(|(s, r, p)| {
            Message::MoveDone(MoveDone {
                move_seq: s,
                result: r,
                position_steps: p,
            })
        }),
        any::<u32>().prop_map(|boot_id| Message::Booted { boot_id }),
    ]
}

fn decode_all(bytes: &[u8]) -> Vec<Result<Packet, DecodeError>> {
    let mut dec = FrameDecoder::new();
    let mut out = Vec::new();
    dec.feed(bytes, |r| out.push(r));
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn frame_round_trip(seq in any::<u8>(), message in arb_message()) {
        let frame = Frame::new(seq, &message);
        let bytes = frame.as_bytes();
        prop_assert!(bytes.len() <= MAX_FRAME);
        prop_assert_eq!(*bytes.last().unwrap(), 0);
        prop_assert!(!bytes[..bytes.len() - 1].contains(&0));
        let got = decode_all(bytes);
        prop_assert_eq!(got, vec![Ok(Packet { seq, message })]);
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_resync(
        garbage in proptest::collection::vec(any::<u8>(), 0..300),
        seq in any::<u8>(),
        message in arb_message(),
    ) {
        // Garbage, then a delimiter, then a good frame: the good frame must come out intact.
        let mut bytes = garbage.clone();
        bytes.push(0);
        bytes.extend_from_slice(Frame::new(seq, &message).as_bytes());
        let got = decode_all(&bytes);
        prop_assert_eq!(got.last().cloned(), Some(Ok(Packet { seq, message })));
        // Garbage alone yields at most one result per delimiter and never panics.
        let zeros = garbage.iter().filter(|&&b| b == 0).count();
        prop_assert!(decode_all(&garbage).len() <= zeros);
    }

    #[test]
    fn split_and_merged_reads(
        msgs in proptest::collection::vec((any::<u8>(), arb_message()), 1..8),
        cuts in proptest::collection::vec(0usize..400, 0..10),
    ) {
        let mut stream = Vec::new();
        for (seq, m) in &msgs {
            stream.extend_from_slice(Frame::new(*seq, m).as_bytes());
        }
        let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (stream.len() + 1)).collect();
        cuts.sort_unstable();
        let mut dec = FrameDecoder::new();
        let mut got = Vec::new();
        let mut start = 0;
        for c in cuts.into_iter().chain(std::iter::once(stream.len())) {
            dec.feed(&stream[start..c], |r| got.push(r));
            start = c;
        }
        let want: Vec<_> = msgs.iter().map(|(seq, m)| Ok(Packet { seq: *seq, message: *m })).collect();
        prop_assert_eq!(got, want);
    }

    #[test]
    fn single_bit_flips_are_detected(
        seq in any::<u8>(),
        message in arb_message(),
        bit in any::<proptest::sample::Index>(),
    ) {
        let mut bytes = Frame::new(seq, &message).as_bytes().to_vec();
        let body = bytes.len() - 1; // keep the delimiter intact
        let i = bit.index(body * 8);
        bytes[i / 8] ^= 1 << (i % 8);
        for r in decode_all(&bytes) {
            prop_assert!(r.is_err(), "corrupted frame decoded as {:?}", r);
        }
    }
}

#[test]
fn oversized_frame_is_dropped_and_next_frame_decodes() {
    let mut bytes = vec![0x42u8; MAX_FRAME * 3];
    bytes.push(0);
    let good = Frame::new(9, &Message::GetStatus);
    bytes.extend_from_slice(good.as_bytes());
    let got = decode_all(&bytes);
    assert_eq!(got[0], Err(DecodeError::Overflow));
    assert_eq!(
        got[1],
        Ok(Packet {
            seq: 9,
            message: Message::GetStatus
        })
    );
    assert_eq!(got.len(), 2);
}

#[test]
fn well_formed_but_unknown_message_reports_seq_and_id() {
    // Build a valid packet with an unassigned id by hand.
    let mut packet = vec![PROTOCOL_VERSION, 7, 0x3E, 0];
    let crc = crc::crc16(&packet);
    packet.extend_from_slice(&crc.to_le_bytes());
    let mut enc = [0u8; 16];
    let n = cobs::encode(&packet, &mut enc).unwrap();
    let mut frame = enc[..n].to_vec();
    frame.push(0);
    assert_eq!(
        decode_all(&frame),
        vec![Err(DecodeError::Message {
            seq: 7,
            msg_id: 0x3E,
            error: MessageError::UnknownMessage
        })]
    );
}

#[test]
fn other_protocol_version_is_reported() {
    let mut packet = [0u8; MAX_PACKET];
    let n = encode_packet(3, &Message::Identify, &mut packet);
    packet[0] = PROTOCOL_VERSION + 1;
    let crc = crc::crc16(&packet[..n - 2]);
    packet[n - 2..n].copy_from_slice(&crc.to_le_bytes());
    assert_eq!(
        decode_packet(&packet[..n]),
        Err(DecodeError::BadVersion {
            seq: 3,
            msg_id: message::id::IDENTIFY,
            version: PROTOCOL_VERSION + 1
        })
    );
}

#[test]
fn payload_lengths_follow_the_table() {
    for spec in schema::MESSAGE_TABLE {
        // A zero payload of the table length decodes (or fails only on enum values); any other
        // length is a BadLength error.
        let p = vec![0u8; usize::from(spec.payload_len) + 1];
        assert!(matches!(
            Message::decode(spec.id, &p),
            Err(MessageError::BadLength { .. })
        ));
    }
}
