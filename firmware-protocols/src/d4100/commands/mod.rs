//! One type per vendor request, in the probe-rs style: each knows its bRequest, how to build
//! the control transfer and how to check and decode the reply, so a request and its decoder
//! cannot drift apart.

mod arm_read;
mod firmware_revision;
mod fpga_config;
mod fx2;
mod register;

pub use arm_read::ArmDataRead;
pub use firmware_revision::{FirmwareRevision, FirmwareVersion, EXPECTED_FIRMWARE};
pub use fpga_config::{
    bitstream_chunks, fpga_config_sequence, FpgaConfigStart, FpgaConfigState, FpgaConfigStatus,
    BITSTREAM_LEN_D4100, FPGA_CHUNK_LEN, FPGA_STATUS_POLLS, FPGA_STATUS_POLL_INTERVAL_MS,
    MAX_BITSTREAM_LEN,
};
pub use fx2::{
    fx2_load_sequence, Fx2CpuControl, Fx2RamRead, Fx2RamWrite, Fx2Segment, FX2_CPUCS,
    FX2_RAM_CHUNK_MAX, FX2_RENUMERATION_WAIT_MS,
};
pub use register::{RegisterRead, RegisterWrite};

use super::error::D4100Error;
use super::transfer::ControlRequest;

/// bRequest of register writes and reads.
pub const REQ_REGISTER: u8 = 0xBA;
/// bRequest that starts APPSFPGA configuration.
pub const REQ_FPGA_CONFIG_START: u8 = 0xBB;
/// bRequest that reads the APPSFPGA configuration status.
pub const REQ_FPGA_CONFIG_STATUS: u8 = 0xBC;
/// bRequest of the FX2 firmware revision.
pub const REQ_FIRMWARE_REVISION: u8 = 0xBD;
/// bRequest that arms a bulk IN read on EP 0x86.
pub const REQ_ARM_DATA_READ: u8 = 0xB3;
/// bRequest of the FX2 silicon loader ("Anchor load"): internal RAM and CPUCS access.
pub const REQ_FX2_RAM: u8 = 0xA0;

/// Most bytes a dummy payload (0xBB, 0xB3) may carry: one EP0 packet.
pub(crate) const MAX_DUMMY_PAYLOAD: usize = 64;

/// A vendor request: the shape every wire command shares.
pub trait VendorRequest {
    /// bRequest.
    const REQUEST: u8;
    /// What a successful reply decodes to (`()` for OUT requests).
    type Response;
    /// The control transfer to issue.
    fn to_request(&self) -> ControlRequest;
    /// Checks and decodes the bytes the device returned (empty for OUT requests); never
    /// panics, whatever the bytes.
    fn parse_response(&self, reply: &[u8]) -> Result<Self::Response, D4100Error>;
}

/// The reply check shared by OUT requests: an OUT transfer returns no data.
pub(crate) fn expect_no_reply(request: u8, reply: &[u8]) -> Result<(), D4100Error> {
    super::error::expect_reply_len(request, reply, 0)
}
