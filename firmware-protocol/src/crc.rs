//! CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740): poly 0x1021, init 0xFFFF, no reflection,
//! xorout 0x0000. Check value for the ASCII string "123456789" is 0x29B1.
//!
//! Chosen because it is cheap bitwise on a Cortex-M0 without tables and its error detection
//! (Hamming distance 4 up to 32,767 bits) covers our ≤ 54-byte packets.

/// Initial register value of CRC-16/CCITT-FALSE.
pub const CRC16_INIT: u16 = 0xFFFF;
/// The standard check value: CRC of the nine ASCII bytes "123456789".
pub const CRC16_CHECK: u16 = 0x29B1;

/// Continues a CRC-16/CCITT-FALSE computation over `data` from register value `crc`.
pub const fn crc16_update(mut crc: u16, data: &[u8]) -> u16 {
    let mut i = 0;
    while i < data.len() {
        crc ^= (data[i] as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
            bit += 1;
        }
        i += 1;
    }
    crc
}

/// CRC-16/CCITT-FALSE of `data`.
pub const fn crc16(data: &[u8]) -> u16 {
    crc16_update(CRC16_INIT, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_check_value() {
        assert_eq!(crc16(b"123456789"), CRC16_CHECK);
    }

    #[test]
    fn more_vectors() {
        // Empty input leaves the initial value; the others were cross-checked with Python's
        // `binascii.crc_hqx(data, 0xFFFF)`, an independent implementation of the same CRC.
        assert_eq!(crc16(b""), 0xFFFF);
        assert_eq!(crc16(b"A"), 0xB915);
        assert_eq!(crc16(&[0x00]), 0xE1F0);
    }

    #[test]
    fn incremental_equals_one_shot() {
        let data = b"focusd lens servo";
        for split in 0..=data.len() {
            let (a, b) = data.split_at(split);
            assert_eq!(crc16_update(crc16_update(CRC16_INIT, a), b), crc16(data));
        }
    }

    #[test]
    fn table_driven_reference_agrees() {
        // An independent table-driven implementation must agree on arbitrary data.
        let mut table = [0u16; 256];
        for (n, entry) in table.iter_mut().enumerate() {
            let mut c = (n as u16) << 8;
            for _ in 0..8 {
                c = if c & 0x8000 != 0 {
                    (c << 1) ^ 0x1021
                } else {
                    c << 1
                };
            }
            *entry = c;
        }
        let data: [u8; 64] = core::array::from_fn(|i| (i as u8).wrapping_mul(37) ^ 0x5A);
        let mut crc = 0xFFFFu16;
        for &b in &data {
            crc = (crc << 8) ^ table[usize::from((crc >> 8) as u8 ^ b)];
        }
        assert_eq!(crc, crc16(&data));
    }

    #[test]
    fn detects_every_single_bit_flip() {
        let data = *b"\x01\x07\x03\x08\x10\x27\x00\x00\x00\x00\x00\x00";
        let good = crc16(&data);
        for byte in 0..data.len() {
            for bit in 0..8 {
                let mut d = data;
                d[byte] ^= 1 << bit;
                assert_ne!(crc16(&d), good, "flip at byte {byte} bit {bit} undetected");
            }
        }
    }
}
