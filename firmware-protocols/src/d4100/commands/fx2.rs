//! 0xA0: the FX2 silicon loader, used while the board enumerates as 0451:AF32 to put the
//! user-supplied firmware into internal RAM and start it.

use serde::{Deserialize, Serialize};

use super::{expect_no_reply, VendorRequest, REQ_FX2_RAM};
use crate::d4100::error::{check_range, expect_reply_len, D4100Error};
use crate::d4100::transfer::{ControlRequest, Transfer};

/// Address of the FX2 CPUCS register; bit 0 holds the 8051 in reset.
pub const FX2_CPUCS: u16 = 0xE600;
/// Largest data stage per 0xA0 write. The research gives no limit (wLength allows 64 KiB);
/// common FX2 loaders merge HEX records into chunks of about 1 KiB, which we follow.
pub const FX2_RAM_CHUNK_MAX: usize = 1024;
/// How long the TI loader waits for the board to come back as 0451:AF33 after release.
pub const FX2_RENUMERATION_WAIT_MS: u32 = 2000;

/// On-chip RAM the silicon loader can write on the FX2LP: 16 KiB code/data and 512 B data.
const INTERNAL_RAM: [(u32, u32); 2] = [(0x0000, 0x4000), (0xE000, 0xE200)];

/// Whether `len` bytes at `address` lie inside one on-chip RAM region.
fn in_internal_ram(address: u16, len: usize) -> bool {
    let start = u32::from(address);
    let Ok(len) = u32::try_from(len) else {
        return false;
    };
    let Some(end) = start.checked_add(len) else {
        return false;
    };
    INTERNAL_RAM
        .iter()
        .any(|&(lo, hi)| start >= lo && end <= hi)
}

/// Writes up to [`FX2_RAM_CHUNK_MAX`] bytes of FX2 internal RAM.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Fx2RamWrite {
    address: u16,
    data: Vec<u8>,
}

impl Fx2RamWrite {
    /// A write checked against the chunk limit and the on-chip RAM map, because the silicon
    /// loader cannot reach external memory and silently ignores what it cannot store.
    pub fn new(address: u16, data: Vec<u8>) -> Result<Self, D4100Error> {
        check_range(
            "FX2 RAM chunk length",
            data.len() as u64,
            1,
            FX2_RAM_CHUNK_MAX as u64,
        )?;
        if !in_internal_ram(address, data.len()) {
            return Err(D4100Error::InvalidArgument {
                reason: "FX2 RAM write leaves on-chip RAM (0x0000-0x3FFF, 0xE000-0xE1FF)",
            });
        }
        Ok(Self { address, data })
    }

    /// Target address.
    pub fn address(&self) -> u16 {
        self.address
    }

    /// Bytes written.
    pub fn data(&self) -> &[u8] {
        &self.data
    }
}

impl VendorRequest for Fx2RamWrite {
    const REQUEST: u8 = REQ_FX2_RAM;
    type Response = ();

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_out(Self::REQUEST, self.address, self.data.clone())
    }

    fn parse_response(&self, reply: &[u8]) -> Result<(), D4100Error> {
        expect_no_reply(Self::REQUEST, reply)
    }
}

/// Reads FX2 internal RAM back, to verify a load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Fx2RamRead {
    address: u16,
    length: u16,
}

impl Fx2RamRead {
    /// A read checked against the chunk limit and the on-chip RAM map.
    pub fn new(address: u16, length: u16) -> Result<Self, D4100Error> {
        check_range(
            "FX2 RAM read length",
            u64::from(length),
            1,
            FX2_RAM_CHUNK_MAX as u64,
        )?;
        if !in_internal_ram(address, usize::from(length)) {
            return Err(D4100Error::InvalidArgument {
                reason: "FX2 RAM read leaves on-chip RAM (0x0000-0x3FFF, 0xE000-0xE1FF)",
            });
        }
        Ok(Self { address, length })
    }
}

impl VendorRequest for Fx2RamRead {
    const REQUEST: u8 = REQ_FX2_RAM;
    type Response = Vec<u8>;

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_in(Self::REQUEST, self.address, self.length)
    }

    fn parse_response(&self, reply: &[u8]) -> Result<Vec<u8>, D4100Error> {
        expect_reply_len(Self::REQUEST, reply, usize::from(self.length))?;
        Ok(reply.to_vec())
    }
}

/// Holds or releases the 8051 through CPUCS.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Fx2CpuControl {
    /// `true` writes 1 (halt, before loading), `false` writes 0 (run the loaded code).
    pub hold: bool,
}

impl VendorRequest for Fx2CpuControl {
    const REQUEST: u8 = REQ_FX2_RAM;
    type Response = ();

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_out(Self::REQUEST, FX2_CPUCS, vec![u8::from(self.hold)])
    }

    /// The release makes the board drop off the bus, so the driver should treat a failed
    /// status stage of the release as success; a reply with data is still an error.
    fn parse_response(&self, reply: &[u8]) -> Result<(), D4100Error> {
        expect_no_reply(Self::REQUEST, reply)
    }
}

/// A contiguous piece of firmware image.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Fx2Segment {
    /// Load address.
    pub address: u16,
    /// Bytes.
    pub data: Vec<u8>,
}

/// The whole load: hold the CPU, write every segment in chunks, release the CPU. After the
/// last transfer the board re-enumerates as 0451:AF33 within about
/// [`FX2_RENUMERATION_WAIT_MS`].
pub fn fx2_load_sequence(segments: &[Fx2Segment]) -> Result<Vec<Transfer>, D4100Error> {
    let mut out = vec![Transfer::Control(Fx2CpuControl { hold: true }.to_request())];
    for seg in segments {
        if seg.data.is_empty() {
            continue;
        }
        if !in_internal_ram(seg.address, seg.data.len()) {
            return Err(D4100Error::InvalidArgument {
                reason:
                    "firmware segment leaves on-chip RAM; a second-stage loader would be needed",
            });
        }
        for (i, chunk) in seg.data.chunks(FX2_RAM_CHUNK_MAX).enumerate() {
            // In range: the whole segment was checked to fit below 0xE200.
            let offset =
                u16::try_from(i * FX2_RAM_CHUNK_MAX).map_err(|_| D4100Error::InvalidArgument {
                    reason: "firmware segment too long",
                })?;
            let w = Fx2RamWrite::new(seg.address.wrapping_add(offset), chunk.to_vec())?;
            out.push(Transfer::Control(w.to_request()));
        }
    }
    out.push(Transfer::Control(
        Fx2CpuControl { hold: false }.to_request(),
    ));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpucs_bytes() {
        let hold = Fx2CpuControl { hold: true }.to_request();
        assert_eq!(
            hold.setup_packet().expect("out"),
            [0x40, 0xA0, 0x00, 0xE6, 0, 0, 1, 0]
        );
        assert_eq!(hold.out_data(), &[1]);
        let run = Fx2CpuControl { hold: false }.to_request();
        assert_eq!(run.out_data(), &[0]);
    }

    #[test]
    fn ram_write_limits() {
        let w = Fx2RamWrite::new(0x0100, vec![1, 2, 3]).expect("ok");
        let r = w.to_request();
        assert_eq!(
            (r.request, r.value, r.out_data()),
            (0xA0, 0x0100, &[1u8, 2, 3][..])
        );
        assert!(Fx2RamWrite::new(0x3FFF, vec![0; 2]).is_err());
        assert!(Fx2RamWrite::new(0xE1FF, vec![0; 1]).is_ok());
        assert!(Fx2RamWrite::new(0xE600, vec![0]).is_err());
        assert!(Fx2RamWrite::new(0, vec![]).is_err());
        assert!(Fx2RamWrite::new(0, vec![0; FX2_RAM_CHUNK_MAX + 1]).is_err());
        let rd = Fx2RamRead::new(0x0000, 4).expect("ok");
        assert_eq!(
            rd.parse_response(&[1, 2, 3, 4]).expect("4"),
            vec![1, 2, 3, 4]
        );
        assert_eq!(
            rd.parse_response(&[1]).expect_err("short").kind(),
            "short-reply"
        );
    }

    #[test]
    fn load_sequence_chunks_and_brackets() {
        let seg = Fx2Segment {
            address: 0x0000,
            data: (0..0x0F9B).map(|i| i as u8).collect(),
        };
        let seq = fx2_load_sequence(&[seg]).expect("fits");
        // hold + 4 chunks (3 x 1024 + 923) + release
        assert_eq!(seq.len(), 6);
        let c = |i: usize| seq[i].as_control().expect("control");
        assert_eq!(c(0).out_data(), &[1]);
        assert_eq!(c(2).value, 0x0400);
        assert_eq!(c(4).out_data().len(), 0x0F9B - 3 * 1024);
        assert_eq!((c(5).value, c(5).out_data()), (FX2_CPUCS, &[0u8][..]));
        let bad = Fx2Segment {
            address: 0x3F00,
            data: vec![0; 0x200],
        };
        assert!(fx2_load_sequence(&[bad]).is_err());
    }
}
