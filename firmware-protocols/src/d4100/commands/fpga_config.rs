//! 0xBB / EP 0x08 / 0xBC: APPSFPGA configuration (volatile bitstream download).

use serde::{Deserialize, Serialize};

use super::{expect_no_reply, VendorRequest, REQ_FPGA_CONFIG_START, REQ_FPGA_CONFIG_STATUS};
use crate::d4100::error::{check_range, expect_reply_len, D4100Error};
use crate::d4100::transfer::{BulkOut, ControlRequest, Transfer};
use crate::d4100::usb::EP_BITSTREAM;

/// Bytes per bitstream bulk transfer (124 x 512), the last one zero-filled to this size.
pub const FPGA_CHUNK_LEN: usize = 63_488;
/// Size of the D4100 `.bin` bitstreams (XC5VLX50): 25 chunks.
pub const BITSTREAM_LEN_D4100: usize = 1_569_584;
/// Largest bitstream accepted; well above any XC5VLX50 image, so only garbage is refused.
pub const MAX_BITSTREAM_LEN: usize = 4 * 1024 * 1024;
/// Status polls the TI DLL makes before giving up.
pub const FPGA_STATUS_POLLS: u32 = 10;
/// Pause between status polls in the TI DLL.
pub const FPGA_STATUS_POLL_INTERVAL_MS: u32 = 200;

/// Puts the APPSFPGA into configuration mode (PROGRAM/INIT driven by the FX2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FpgaConfigStart;

impl VendorRequest for FpgaConfigStart {
    const REQUEST: u8 = REQ_FPGA_CONFIG_START;
    type Response = ();

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_out(Self::REQUEST, 0, vec![0, 0])
    }

    fn parse_response(&self, reply: &[u8]) -> Result<(), D4100Error> {
        expect_no_reply(Self::REQUEST, reply)
    }
}

/// Whether the APPSFPGA reports DONE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum FpgaConfigState {
    /// DONE is high: the new design runs.
    Configured,
    /// DONE is still low: poll again or give up.
    Pending,
}

/// Reads the configuration status, [0xBC, DONE].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FpgaConfigStatus;

impl FpgaConfigStatus {
    /// The reply bytes for a state, for the emulator side.
    pub fn encode_reply(state: FpgaConfigState) -> [u8; 2] {
        [
            REQ_FPGA_CONFIG_STATUS,
            u8::from(state == FpgaConfigState::Configured),
        ]
    }
}

impl VendorRequest for FpgaConfigStatus {
    const REQUEST: u8 = REQ_FPGA_CONFIG_STATUS;
    type Response = FpgaConfigState;

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_in(Self::REQUEST, 0, 2)
    }

    fn parse_response(&self, reply: &[u8]) -> Result<FpgaConfigState, D4100Error> {
        expect_reply_len(Self::REQUEST, reply, 2)?;
        match reply {
            [0xBC, 0x01] => Ok(FpgaConfigState::Configured),
            [0xBC, 0x00] => Ok(FpgaConfigState::Pending),
            [0xBC, done] => Err(D4100Error::UnexpectedValue {
                what: "FPGA DONE byte (0 or 1 expected)",
                value: u32::from(*done),
            }),
            [tag, _] => Err(D4100Error::UnexpectedValue {
                what: "FPGA status tag (0xBC expected)",
                value: u32::from(*tag),
            }),
            _ => Err(D4100Error::ShortReply {
                request: Self::REQUEST,
                expected: 2,
                actual: reply.len(),
            }),
        }
    }
}

/// The bitstream as EP 0x08 transfers: the FX2 shifts configuration bits out LSB first, so
/// every byte is bit-reversed, and the last chunk is zero-filled to the full chunk size.
pub fn bitstream_chunks(bitstream: &[u8]) -> Result<Vec<BulkOut>, D4100Error> {
    check_range(
        "bitstream length",
        bitstream.len() as u64,
        1,
        MAX_BITSTREAM_LEN as u64,
    )?;
    Ok(bitstream
        .chunks(FPGA_CHUNK_LEN)
        .map(|chunk| {
            let mut data: Vec<u8> = chunk.iter().map(|b| b.reverse_bits()).collect();
            data.resize(FPGA_CHUNK_LEN, 0);
            BulkOut {
                endpoint: EP_BITSTREAM,
                data,
                payload_len: chunk.len(),
            }
        })
        .collect())
}

/// Start request followed by every chunk; the driver then polls [`FpgaConfigStatus`] up to
/// [`FPGA_STATUS_POLLS`] times, [`FPGA_STATUS_POLL_INTERVAL_MS`] apart.
pub fn fpga_config_sequence(bitstream: &[u8]) -> Result<Vec<Transfer>, D4100Error> {
    let chunks = bitstream_chunks(bitstream)?;
    let mut out = Vec::with_capacity(chunks.len() + 1);
    out.push(Transfer::Control(FpgaConfigStart.to_request()));
    out.extend(chunks.into_iter().map(Transfer::BulkOut));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_and_status_bytes() {
        let s = FpgaConfigStart.to_request();
        assert_eq!(
            s.setup_packet().expect("out"),
            [0x40, 0xBB, 0, 0, 0, 0, 2, 0]
        );
        assert_eq!(s.out_data(), &[0, 0]);
        let st = FpgaConfigStatus.to_request();
        assert_eq!(
            st.setup_packet().expect("in"),
            [0xC0, 0xBC, 0, 0, 0, 0, 2, 0]
        );
        let p = |b: &[u8]| FpgaConfigStatus.parse_response(b);
        assert_eq!(p(&[0xBC, 1]).expect("done"), FpgaConfigState::Configured);
        assert_eq!(p(&[0xBC, 0]).expect("pending"), FpgaConfigState::Pending);
        assert_eq!(p(&[0xBC, 2]).expect_err("odd").kind(), "unexpected-value");
        assert_eq!(p(&[0xBA, 1]).expect_err("tag").kind(), "unexpected-value");
        assert_eq!(p(&[0xBC]).expect_err("short").kind(), "short-reply");
        for state in [FpgaConfigState::Configured, FpgaConfigState::Pending] {
            assert_eq!(
                p(&FpgaConfigStatus::encode_reply(state)).expect("rt"),
                state
            );
        }
    }

    #[test]
    fn bitstream_is_reversed_chunked_and_zero_filled() {
        let bits: Vec<u8> = (0..BITSTREAM_LEN_D4100).map(|i| (i % 251) as u8).collect();
        let chunks = bitstream_chunks(&bits).expect("valid");
        assert_eq!(chunks.len(), 25);
        assert!(chunks
            .iter()
            .all(|c| c.endpoint == 0x08 && c.data.len() == FPGA_CHUNK_LEN));
        assert_eq!(chunks[0].data[1], 0x80);
        assert_eq!(chunks[0].data[3], 0xC0);
        let last = &chunks[24];
        assert_eq!(last.payload_len, BITSTREAM_LEN_D4100 - 24 * FPGA_CHUNK_LEN);
        assert!(last.data[last.payload_len..].iter().all(|&b| b == 0));
        let seq = fpga_config_sequence(&bits).expect("valid");
        assert_eq!(seq.len(), 26);
        assert!(bitstream_chunks(&[]).is_err());
        assert!(bitstream_chunks(&vec![0; MAX_BITSTREAM_LEN + 1]).is_err());
    }
}
