//! The fuzz target's properties (`fuzz/fuzz_targets/decoder.rs`) over 1,000,000 inputs on
//! stable Rust, so CI checks them without cargo-fuzz: random bytes, and valid frames with
//! bytes flipped, dropped, duplicated or spliced. The decoder must never panic, every packet it
//! returns must re-encode to a frame that decodes to the same bytes, and a good frame after a
//! delimiter must always come out intact.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use firmware_protocol::{Frame, FrameDecoder, Message, MoveDone, MoveResult, MoveTo};

/// xorshift64*: deterministic, dependency-free, and good enough to spread inputs.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn sample_message(rng: &mut Rng) -> Message {
    match rng.below(5) {
        0 => Message::GetStatus,
        1 => Message::MoveTo(MoveTo {
            position_steps: rng.next() as i32,
            max_speed_steps_per_s: rng.next() as u32,
        }),
        2 => Message::Home,
        3 => Message::Stop,
        _ => Message::MoveDone(MoveDone {
            move_seq: rng.next() as u8,
            result: MoveResult::Stalled,
            position_steps: rng.next() as i32,
        }),
    }
}

fn check(input: &[u8], probe: &Frame) {
    let mut dec = FrameDecoder::new();
    dec.feed(input, |r| {
        if let Ok(packet) = r {
            let frame = Frame::new(packet.seq, &packet.message);
            let mut again = FrameDecoder::new();
            let mut n = 0;
            again.feed(frame.as_bytes(), |r2| {
                let p2 = r2.expect("a re-encoded packet decodes");
                assert_eq!(Frame::new(p2.seq, &p2.message), frame, "{input:02x?}");
                n += 1;
            });
            assert_eq!(n, 1, "{input:02x?}");
        }
    });
    let mut got = None;
    dec.feed(&[0], |_| {});
    dec.feed(probe.as_bytes(), |r| got = Some(r));
    assert!(matches!(got, Some(Ok(_))), "no resync after {input:02x?}");
}

#[test]
fn a_million_hostile_inputs_never_panic_and_always_resync() {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let probe = Frame::new(0x5A, &Message::GetStatus);
    let mut buf = Vec::with_capacity(512);
    for i in 0..1_000_000u32 {
        buf.clear();
        if i % 2 == 0 {
            // Random bytes, zero-rich so that many short "frames" are tried.
            let len = rng.below(96);
            for _ in 0..len {
                let b = rng.next() as u8;
                buf.push(if b < 24 { 0 } else { b });
            }
        } else {
            // Valid frames, then damaged: the near misses a real serial line produces.
            for _ in 0..1 + rng.below(3) {
                let m = sample_message(&mut rng);
                buf.extend_from_slice(Frame::new(rng.next() as u8, &m).as_bytes());
            }
            for _ in 0..rng.below(4) {
                let at = rng.below(buf.len());
                match rng.below(4) {
                    0 => buf[at] ^= 1 << rng.below(8),
                    1 => {
                        buf.remove(at);
                    }
                    2 => buf.insert(at, buf[at]),
                    _ => buf[at] = rng.next() as u8,
                }
                if buf.is_empty() {
                    break;
                }
            }
        }
        check(&buf, &probe);
    }
}
