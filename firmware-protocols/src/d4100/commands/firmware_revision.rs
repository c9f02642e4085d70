//! 0xBD: FX2 firmware revision.

use serde::{Deserialize, Serialize};

use super::{VendorRequest, REQ_FIRMWARE_REVISION};
use crate::d4100::error::{expect_reply_len, D4100Error};
use crate::d4100::transfer::ControlRequest;

/// Asks the FX2 firmware for its revision; a cheap liveness check that does not touch the FPGA.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FirmwareRevision;

/// A firmware revision, major.minor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct FirmwareVersion {
    /// First reply byte.
    pub major: u8,
    /// Second reply byte.
    pub minor: u8,
}

/// What the firmware embedded in TI's loader driver appears to report ("2.0").
pub const EXPECTED_FIRMWARE: FirmwareVersion = FirmwareVersion { major: 2, minor: 0 };

impl VendorRequest for FirmwareRevision {
    const REQUEST: u8 = REQ_FIRMWARE_REVISION;
    type Response = FirmwareVersion;

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_in(Self::REQUEST, 0, 2)
    }

    fn parse_response(&self, reply: &[u8]) -> Result<FirmwareVersion, D4100Error> {
        expect_reply_len(Self::REQUEST, reply, 2)?;
        match reply {
            [major, minor] => Ok(FirmwareVersion {
                major: *major,
                minor: *minor,
            }),
            _ => Err(D4100Error::ShortReply {
                request: Self::REQUEST,
                expected: 2,
                actual: reply.len(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_and_reply() {
        let r = FirmwareRevision.to_request();
        assert_eq!(
            r.setup_packet().expect("in"),
            [0xC0, 0xBD, 0, 0, 0, 0, 2, 0]
        );
        assert_eq!(
            FirmwareRevision.parse_response(&[2, 0]).expect("ok"),
            EXPECTED_FIRMWARE
        );
        assert_eq!(
            FirmwareRevision
                .parse_response(&[2])
                .expect_err("short")
                .kind(),
            "short-reply"
        );
    }
}
