//! Consistent Overhead Byte Stuffing (Cheshire & Baker 1999): removes every 0x00 from a packet
//! so that 0x00 can delimit frames on the wire. Overhead: one byte per started 254 bytes.

/// Why a COBS encode or decode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CobsError {
    /// The output buffer is too small.
    BufferTooSmall,
    /// The encoded data contains a 0x00 byte (never valid inside a frame).
    ZeroInInput,
    /// A code byte points past the end of the frame.
    Truncated,
}

/// Worst-case encoded length of `len` source bytes (without the 0x00 delimiter).
pub const fn max_encoded_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// COBS-encodes `src` into `dst` (no delimiter added); returns the encoded length.
pub fn encode(src: &[u8], dst: &mut [u8]) -> Result<usize, CobsError> {
    if dst.len() < max_encoded_len(src.len()) {
        return Err(CobsError::BufferTooSmall);
    }
    let mut code_index = 0;
    let mut out = 1;
    let mut code: u8 = 1;
    for &byte in src {
        if byte == 0 {
            dst[code_index] = code;
            code_index = out;
            out += 1;
            code = 1;
        } else {
            dst[out] = byte;
            out += 1;
            code += 1;
            if code == 0xFF {
                dst[code_index] = code;
                code_index = out;
                out += 1;
                code = 1;
            }
        }
    }
    dst[code_index] = code;
    Ok(out)
}

/// Decodes one COBS frame `src` (delimiter already removed) into `dst`; returns the length.
pub fn decode(src: &[u8], dst: &mut [u8]) -> Result<usize, CobsError> {
    let mut i = 0;
    let mut out = 0;
    while i < src.len() {
        let code = src[i];
        if code == 0 {
            return Err(CobsError::ZeroInInput);
        }
        let run = usize::from(code) - 1;
        let start = i + 1;
        let end = start + run;
        if end > src.len() {
            return Err(CobsError::Truncated);
        }
        let block = &src[start..end];
        if block.contains(&0) {
            return Err(CobsError::ZeroInInput);
        }
        let dst_block = dst
            .get_mut(out..out + run)
            .ok_or(CobsError::BufferTooSmall)?;
        dst_block.copy_from_slice(block);
        out += run;
        i = end;
        // A code < 0xFF implies a zero after its block, except at the very end of the frame.
        if code != 0xFF && i < src.len() {
            *dst.get_mut(out).ok_or(CobsError::BufferTooSmall)? = 0;
            out += 1;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(src: &[u8]) {
        let mut enc = [0u8; 1200];
        let n = encode(src, &mut enc).unwrap();
        assert!(!enc[..n].contains(&0), "encoded data must be zero-free");
        assert!(n <= max_encoded_len(src.len()));
        let mut dec = [0u8; 1200];
        let m = decode(&enc[..n], &mut dec).unwrap();
        assert_eq!(&dec[..m], src);
    }

    #[test]
    fn known_vectors() {
        // Vectors from the COBS paper / Wikipedia.
        let cases: &[(&[u8], &[u8])] = &[
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x22, 0x33, 0x44], &[0x05, 0x11, 0x22, 0x33, 0x44]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (src, want) in cases {
            let mut enc = [0u8; 16];
            let n = encode(src, &mut enc).unwrap();
            assert_eq!(&enc[..n], *want);
            round_trip(src);
        }
    }

    #[test]
    fn long_runs_cross_254_boundary() {
        for len in [253usize, 254, 255, 508, 509, 1000] {
            let data: [u8; 1000] = core::array::from_fn(|i| (i % 255) as u8 + 1);
            round_trip(&data[..len]);
            let mixed: [u8; 1000] = core::array::from_fn(|i| (i % 7) as u8);
            round_trip(&mixed[..len]);
        }
    }

    #[test]
    fn rejects_bad_frames() {
        let mut dst = [0u8; 16];
        assert_eq!(decode(&[0x05, 0x11], &mut dst), Err(CobsError::Truncated));
        assert_eq!(
            decode(&[0x03, 0x00, 0x11], &mut dst),
            Err(CobsError::ZeroInInput)
        );
        assert_eq!(decode(&[0x00], &mut dst), Err(CobsError::ZeroInInput));
        let mut tiny = [0u8; 1];
        assert_eq!(
            decode(&[0x03, 0x11, 0x22], &mut tiny),
            Err(CobsError::BufferTooSmall)
        );
        assert_eq!(
            encode(&[1, 2, 3], &mut tiny),
            Err(CobsError::BufferTooSmall)
        );
    }
}
