//! 0xBA: register write (OUT) and read (IN), 16-bit big-endian data.

use super::{expect_no_reply, VendorRequest, REQ_REGISTER};
use crate::d4100::error::{expect_reply_len, D4100Error};
use crate::d4100::registers::Register;
use crate::d4100::transfer::ControlRequest;

/// Writes one APPSFPGA register.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RegisterWrite {
    /// Bus address (wValue; the FPGA looks only at the low byte).
    pub address: u8,
    /// Value, sent big-endian.
    pub value: u16,
}

impl RegisterWrite {
    /// A write to a named register.
    pub fn new(register: Register, value: u16) -> Self {
        Self {
            address: register.address(),
            value,
        }
    }
}

impl VendorRequest for RegisterWrite {
    const REQUEST: u8 = REQ_REGISTER;
    type Response = ();

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_out(
            Self::REQUEST,
            u16::from(self.address),
            self.value.to_be_bytes().to_vec(),
        )
    }

    fn parse_response(&self, reply: &[u8]) -> Result<(), D4100Error> {
        expect_no_reply(Self::REQUEST, reply)
    }
}

/// Reads one APPSFPGA register.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RegisterRead {
    /// Bus address.
    pub address: u8,
}

impl RegisterRead {
    /// A read of a named register.
    pub fn new(register: Register) -> Self {
        Self {
            address: register.address(),
        }
    }

    /// The two reply bytes for a value, for the emulator side.
    pub fn encode_reply(value: u16) -> [u8; 2] {
        value.to_be_bytes()
    }
}

impl VendorRequest for RegisterRead {
    const REQUEST: u8 = REQ_REGISTER;
    type Response = u16;

    fn to_request(&self) -> ControlRequest {
        ControlRequest::vendor_in(Self::REQUEST, u16::from(self.address), 2)
    }

    fn parse_response(&self, reply: &[u8]) -> Result<u16, D4100Error> {
        expect_reply_len(Self::REQUEST, reply, 2)?;
        match reply {
            [hi, lo] => Ok(u16::from_be_bytes([*hi, *lo])),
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
    use crate::d4100::transfer::ControlData;

    #[test]
    fn write_is_big_endian_on_wvalue_address() {
        let r = RegisterWrite::new(Register::Ctl2, 0x0018).to_request();
        assert_eq!(r.request_type, 0x40);
        assert_eq!(r.request, 0xBA);
        assert_eq!(r.value, 0x0016);
        assert_eq!(r.index, 0);
        assert_eq!(r.data, ControlData::Out(vec![0x00, 0x18]));
        let r = RegisterWrite::new(Register::NumRows, 0x017F).to_request();
        assert_eq!(r.out_data(), &[0x01, 0x7F]);
        assert!(RegisterWrite::new(Register::Echo, 1)
            .parse_response(&[])
            .is_ok());
        assert!(RegisterWrite::new(Register::Echo, 1)
            .parse_response(&[0])
            .is_err());
    }

    #[test]
    fn read_decodes_big_endian_and_checks_length() {
        let rd = RegisterRead::new(Register::Version);
        let r = rd.to_request();
        assert_eq!(
            (r.request_type, r.request, r.value, r.index),
            (0xC0, 0xBA, 0, 0)
        );
        assert_eq!(r.data, ControlData::In { length: 2 });
        assert_eq!(rd.parse_response(&[0xAC, 0x02]).expect("2 bytes"), 0xAC02);
        assert_eq!(RegisterRead::encode_reply(0xAC02), [0xAC, 0x02]);
        let e = rd.parse_response(&[0xAC]).expect_err("short");
        assert_eq!(e.kind(), "short-reply");
        assert_eq!(
            rd.parse_response(&[]).expect_err("empty").kind(),
            "short-reply"
        );
        assert_eq!(
            rd.parse_response(&[1, 2, 3]).expect_err("long").kind(),
            "protocol"
        );
    }
}
