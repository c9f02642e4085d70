//! The device side of the vendor requests: a control transfer back into a typed command, so
//! the byte-level emulator and the [`RowEngine`](super::RowEngine) share one reading of the
//! protocol with the request builders.

use serde::{Deserialize, Serialize};

use super::commands::{
    FX2_CPUCS, MAX_DUMMY_PAYLOAD, REQ_ARM_DATA_READ, REQ_FIRMWARE_REVISION, REQ_FPGA_CONFIG_START,
    REQ_FPGA_CONFIG_STATUS, REQ_FX2_RAM, REQ_REGISTER,
};
use super::error::D4100Error;
use super::transfer::{
    ControlData, ControlRequest, REQUEST_TYPE_VENDOR_IN, REQUEST_TYPE_VENDOR_OUT,
};

/// What a control request asks the device to do.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DeviceCommand {
    /// 0xBA OUT: write `value` to the register at `address` (low byte of wValue).
    RegisterWrite {
        /// Register address.
        address: u8,
        /// Value (sent big-endian).
        value: u16,
    },
    /// 0xBA IN: read the register at `address`; reply is 2 bytes big-endian.
    RegisterRead {
        /// Register address.
        address: u8,
    },
    /// 0xBD IN: FX2 firmware revision; reply [major, minor].
    FirmwareRevision,
    /// 0xBB OUT: start APPSFPGA configuration; bitstream follows on EP 0x08.
    FpgaConfigStart,
    /// 0xBC IN: configuration status; reply [0xBC, DONE].
    FpgaConfigStatus,
    /// 0xB3 OUT: arm a bulk IN read on EP 0x86.
    ArmDataRead,
    /// 0xA0 OUT to RAM: silicon loader write.
    Fx2RamWrite {
        /// Start address (wValue).
        address: u16,
        /// Bytes.
        data: Vec<u8>,
    },
    /// 0xA0 IN: silicon loader read.
    Fx2RamRead {
        /// Start address (wValue).
        address: u16,
        /// Bytes requested.
        length: u16,
    },
    /// 0xA0 OUT of one byte to CPUCS: hold (bit 0 = 1) or release the 8051.
    Fx2CpuControl {
        /// Whether the 8051 is held in reset afterwards.
        hold: bool,
    },
}

/// The exact wLength an IN request must use.
fn expect_in_len(request: u8, length: u16, expected: u16) -> Result<(), D4100Error> {
    if length != expected {
        return Err(D4100Error::DataLength {
            request,
            expected: usize::from(expected),
            actual: usize::from(length),
        });
    }
    Ok(())
}

/// Decodes a control request into the command it carries. Strict where the TI host code is
/// uniform (register data is exactly 2 bytes, replies are requested with wLength 2), lenient
/// where the firmware ignores fields (wIndex, the high byte of wValue for 0xBA, the contents of
/// dummy payloads). Requests the device would STALL return a `unsupported`-kind error.
pub fn decode_control(req: &ControlRequest) -> Result<DeviceCommand, D4100Error> {
    let unsupported = D4100Error::Unsupported {
        request_type: req.request_type,
        request: req.request,
    };
    let is_in = match req.request_type {
        REQUEST_TYPE_VENDOR_OUT => false,
        REQUEST_TYPE_VENDOR_IN => true,
        _ => return Err(unsupported),
    };
    let r = req.request;
    match (&req.data, is_in) {
        (ControlData::Out(_), true) | (ControlData::In { .. }, false) => {
            Err(D4100Error::Protocol {
                reason: "bmRequestType direction bit disagrees with the data stage",
            })
        }
        (ControlData::Out(data), false) => match r {
            REQ_REGISTER => match data.as_slice() {
                [hi, lo] => Ok(DeviceCommand::RegisterWrite {
                    address: (req.value & 0xFF) as u8,
                    value: u16::from_be_bytes([*hi, *lo]),
                }),
                _ => Err(D4100Error::DataLength {
                    request: r,
                    expected: 2,
                    actual: data.len(),
                }),
            },
            REQ_FPGA_CONFIG_START | REQ_ARM_DATA_READ => {
                if data.len() > MAX_DUMMY_PAYLOAD {
                    return Err(D4100Error::DataLength {
                        request: r,
                        expected: MAX_DUMMY_PAYLOAD,
                        actual: data.len(),
                    });
                }
                Ok(if r == REQ_FPGA_CONFIG_START {
                    DeviceCommand::FpgaConfigStart
                } else {
                    DeviceCommand::ArmDataRead
                })
            }
            REQ_FX2_RAM => {
                if usize::from(req.value) + data.len() > 0x1_0000 {
                    return Err(D4100Error::Protocol {
                        reason: "FX2 RAM write runs past address 0xFFFF",
                    });
                }
                match data.as_slice() {
                    [b] if req.value == FX2_CPUCS => {
                        Ok(DeviceCommand::Fx2CpuControl { hold: b & 1 != 0 })
                    }
                    _ => Ok(DeviceCommand::Fx2RamWrite {
                        address: req.value,
                        data: data.clone(),
                    }),
                }
            }
            _ => Err(unsupported),
        },
        (ControlData::In { length }, true) => match r {
            REQ_REGISTER => {
                expect_in_len(r, *length, 2)?;
                Ok(DeviceCommand::RegisterRead {
                    address: (req.value & 0xFF) as u8,
                })
            }
            REQ_FIRMWARE_REVISION => {
                expect_in_len(r, *length, 2)?;
                Ok(DeviceCommand::FirmwareRevision)
            }
            REQ_FPGA_CONFIG_STATUS => {
                expect_in_len(r, *length, 2)?;
                Ok(DeviceCommand::FpgaConfigStatus)
            }
            REQ_FX2_RAM => {
                if usize::from(req.value) + usize::from(*length) > 0x1_0000 {
                    return Err(D4100Error::Protocol {
                        reason: "FX2 RAM read runs past address 0xFFFF",
                    });
                }
                Ok(DeviceCommand::Fx2RamRead {
                    address: req.value,
                    length: *length,
                })
            }
            _ => Err(unsupported),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::d4100::commands::*;
    use crate::d4100::registers::Register;

    #[test]
    fn builders_decode_back() {
        let cases: Vec<(ControlRequest, DeviceCommand)> = vec![
            (
                RegisterWrite::new(Register::Ctl2, 0x1234).to_request(),
                DeviceCommand::RegisterWrite {
                    address: 0x16,
                    value: 0x1234,
                },
            ),
            (
                RegisterRead::new(Register::Version).to_request(),
                DeviceCommand::RegisterRead { address: 0 },
            ),
            (
                FirmwareRevision.to_request(),
                DeviceCommand::FirmwareRevision,
            ),
            (FpgaConfigStart.to_request(), DeviceCommand::FpgaConfigStart),
            (
                FpgaConfigStatus.to_request(),
                DeviceCommand::FpgaConfigStatus,
            ),
            (ArmDataRead.to_request(), DeviceCommand::ArmDataRead),
            (
                Fx2CpuControl { hold: true }.to_request(),
                DeviceCommand::Fx2CpuControl { hold: true },
            ),
            (
                Fx2RamWrite::new(0x10, vec![7, 8]).expect("ok").to_request(),
                DeviceCommand::Fx2RamWrite {
                    address: 0x10,
                    data: vec![7, 8],
                },
            ),
            (
                Fx2RamRead::new(0x10, 3).expect("ok").to_request(),
                DeviceCommand::Fx2RamRead {
                    address: 0x10,
                    length: 3,
                },
            ),
        ];
        for (req, cmd) in cases {
            assert_eq!(decode_control(&req).expect("decodes"), cmd, "{req:?}");
        }
    }

    #[test]
    fn bad_requests_are_classified() {
        let kind = |r: ControlRequest| decode_control(&r).expect_err("bad").kind();
        assert_eq!(
            kind(ControlRequest::vendor_out(0xBA, 0x14, vec![1])),
            "protocol"
        );
        assert_eq!(kind(ControlRequest::vendor_in(0xBA, 0x14, 4)), "protocol");
        assert_eq!(kind(ControlRequest::vendor_in(0xB7, 0, 2)), "unsupported");
        let mut std_req = ControlRequest::vendor_in(0x06, 0x0100, 18);
        std_req.request_type = 0x80;
        assert_eq!(kind(std_req), "unsupported");
        let mut mixed = ControlRequest::vendor_out(0xBA, 0x14, vec![0, 1]);
        mixed.request_type = 0xC0;
        assert_eq!(kind(mixed), "protocol");
        assert_eq!(
            kind(ControlRequest::vendor_out(0xA0, 0xFFFF, vec![0, 0])),
            "protocol"
        );
        assert_eq!(
            kind(ControlRequest::vendor_out(0xBB, 0, vec![0; 65])),
            "protocol"
        );
        // The FPGA looks only at the low byte of wValue.
        assert_eq!(
            decode_control(&ControlRequest::vendor_in(0xBA, 0xFF21, 2)).expect("ok"),
            DeviceCommand::RegisterRead { address: 0x21 }
        );
    }
}
