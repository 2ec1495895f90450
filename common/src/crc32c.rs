//! CRC-32C (Castagnoli), as TFRecord files, our checkpoints and the weight
//! updates on the wire use it.

/// CRC-32C of `data`, by the `crc32c` crate (SSE 4.2 / ARMv8 CRC
/// instructions where the CPU has them, a table otherwise).
pub fn crc32c(data: &[u8]) -> u32 {
    ::crc32c::crc32c(data)
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant.
pub fn masked(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The check value of CRC-32C (RFC 3720, appendix B.4): "123456789" ->
    /// 0xE3069283; 32 zero bytes -> 0x8A9136AA.
    #[test]
    fn standard_check_values() {
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
    }

    /// TFRecord's masking of the first check value, by hand:
    /// 0xE3069283 rotated right by 15 is 0x2507C60D; + 0xA282EAD8 =
    /// 0xC78AB0E5 (mod 2^32).
    #[test]
    fn masked_check_value() {
        assert_eq!(masked(b"123456789"), 0xc78a_b0e5);
    }
}
