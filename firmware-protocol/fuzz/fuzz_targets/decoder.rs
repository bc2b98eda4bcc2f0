//! Feeds arbitrary bytes to the frame decoder: it must never panic, every decoded packet must
//! re-encode to a frame that decodes back to the same bytes, and a good frame after a delimiter must
//! always come out intact (resynchronisation).
#![no_main]

use firmware_protocol::{Frame, FrameDecoder, Message, Packet};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut dec = FrameDecoder::new();
    dec.feed(data, |r| {
        if let Ok(packet) = r {
            let frame = Frame::new(packet.seq, &packet.message);
            let mut again = FrameDecoder::new();
            let mut n = 0;
            again.feed(frame.as_bytes(), |r2| {
                // Compare re-encoded bytes, not values: a NaN `steps_per_mm` is not equal to itself.
                let p2 = r2.expect("a re-encoded packet decodes");
                assert_eq!(Frame::new(p2.seq, &p2.message), frame);
                n += 1;
            });
            assert_eq!(n, 1);
        }
    });
    let probe = Packet {
        seq: 0x5A,
        message: Message::GetStatus,
    };
    let mut got = None;
    dec.feed(&[0], |_| {});
    dec.feed(Frame::new(probe.seq, &probe.message).as_bytes(), |r| {
        got = Some(r)
    });
    assert_eq!(got, Some(Ok(probe)));
});
