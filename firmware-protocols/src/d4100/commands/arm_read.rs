//! 0xB3: arm a bulk IN read on EP 0x86 (the stock FPGA has no data path behind it).

use super::{expect_no_reply, VendorRequest, REQ_ARM_DATA_READ};
use crate::d4100::error::D4100Error;
use crate::d4100::transfer::ControlRequest;

/// Arms a data read; kept for completeness and for custom FPGA designs that return data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ArmDataRead;

impl VendorRequest for ArmDataRead {
    const REQUEST: u8 = REQ_ARM_DATA_READ;
    type Response = ();

    fn to_request(&self) -> ControlRequest {
        // The DLL sends two dummy zero bytes.
        ControlRequest::vendor_out(Self::REQUEST, 0, vec![0, 0])
    }

    fn parse_response(&self, reply: &[u8]) -> Result<(), D4100Error> {
        expect_no_reply(Self::REQUEST, reply)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes() {
        let r = ArmDataRead.to_request();
        assert_eq!(
            r.setup_packet().expect("out"),
            [0x40, 0xB3, 0, 0, 0, 0, 2, 0]
        );
        assert_eq!(r.out_data(), &[0, 0]);
    }
}
