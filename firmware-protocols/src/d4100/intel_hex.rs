//! A small Intel HEX reader for the user-supplied FX2 firmware (`.hex`/`.ihx`), so the driver
//! can feed [`fx2_load_sequence`](super::fx2_load_sequence) without another dependency.

use super::commands::Fx2Segment;
use super::error::D4100Error;

/// Parses an Intel HEX image into contiguous segments (adjacent records merged). Only 16-bit
/// addresses are accepted, as the FX2 has no more; `#` lines are comments, as in fxload.
pub fn parse_intel_hex(text: &str) -> Result<Vec<Fx2Segment>, D4100Error> {
    let mut segments: Vec<Fx2Segment> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let err = |reason| D4100Error::IntelHex {
            line: line_no,
            reason,
        };
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let hex = line
            .strip_prefix(':')
            .ok_or(err("record does not start with ':'"))?;
        let bytes = decode_hex(hex).ok_or(err("not an even number of hex digits"))?;
        let [count, addr_hi, addr_lo, kind, rest @ ..] = bytes.as_slice() else {
            return Err(err("record shorter than its header"));
        };
        let count = usize::from(*count);
        if rest.len() != count + 1 {
            return Err(err("byte count does not match the record length"));
        }
        if bytes.iter().fold(0u8, |s, b| s.wrapping_add(*b)) != 0 {
            return Err(err("checksum mismatch"));
        }
        let data = rest.get(..count).ok_or(err("record truncated"))?;
        let address = u16::from_be_bytes([*addr_hi, *addr_lo]);
        match kind {
            0x00 => {
                if usize::from(address) + count > 0x1_0000 {
                    return Err(err("data runs past address 0xFFFF"));
                }
                if data.is_empty() {
                    continue;
                }
                match segments.last_mut() {
                    Some(last)
                        if usize::from(last.address) + last.data.len() == usize::from(address) =>
                    {
                        last.data.extend_from_slice(data);
                    }
                    _ => segments.push(Fx2Segment {
                        address,
                        data: data.to_vec(),
                    }),
                }
            }
            0x01 => return Ok(segments),
            0x02 | 0x04 => {
                if data.iter().any(|&b| b != 0) {
                    return Err(err("extended address beyond 64 KiB"));
                }
            }
            0x03 | 0x05 => {}
            _ => return Err(err("unknown record type")),
        }
    }
    Err(D4100Error::IntelHex {
        line: text.lines().count(),
        reason: "no end-of-file record",
    })
}

/// Decodes pairs of hex digits; `None` on odd length or a non-hex character.
fn decode_hex(s: &str) -> Option<Vec<u8>> {
    let b = s.as_bytes();
    if !b.len().is_multiple_of(2) {
        return None;
    }
    b.chunks_exact(2)
        .map(|p| Some(nibble(*p.first()?)? << 4 | nibble(*p.get(1)?)?))
        .collect()
}

/// One hex digit.
fn nibble(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Builds a valid record, so tests do not hand-compute checksums.
    fn record(kind: u8, address: u16, data: &[u8]) -> String {
        let mut bytes = vec![data.len() as u8, (address >> 8) as u8, address as u8, kind];
        bytes.extend_from_slice(data);
        let sum = bytes.iter().fold(0u8, |s, b| s.wrapping_add(*b));
        bytes.push(sum.wrapping_neg());
        let hex: String = bytes.iter().map(|b| format!("{b:02X}")).collect();
        format!(":{hex}")
    }

    #[test]
    fn merges_contiguous_records() {
        let text = [
            "# firmware".to_string(),
            record(0, 0x0000, &[1, 2, 3, 4]),
            record(0, 0x0004, &[5, 6]),
            record(4, 0x0000, &[0, 0]),
            record(0, 0x0100, &[9]),
            record(1, 0, &[]),
            "garbage after EOF is ignored".to_string(),
        ]
        .join("\n");
        let segs = parse_intel_hex(&text).expect("valid");
        assert_eq!(segs.len(), 2);
        assert_eq!(segs[0].data, vec![1, 2, 3, 4, 5, 6]);
        assert_eq!((segs[1].address, segs[1].data.clone()), (0x0100, vec![9]));
    }

    #[test]
    fn rejects_bad_records() {
        let eof = record(1, 0, &[]);
        let cases = [
            format!("{}\n{eof}", record(0, 0, &[1]).replace(':', ";")),
            format!("{}\n{eof}", &record(0, 0, &[1])[..9]),
            format!("{}0\n{eof}", record(0, 0, &[1])),
            format!(":0100000001FF\n{eof}"),
            format!("{}\n{eof}", record(4, 0, &[0, 1])),
            format!("{}\n{eof}", record(0, 0xFFFF, &[1, 2])),
            format!("{}\n{eof}", record(9, 0, &[])),
            record(0, 0, &[1]),
        ];
        for c in cases {
            let e = parse_intel_hex(&c).expect_err(&c);
            assert_eq!(e.kind(), "invalid-argument");
        }
    }
}
