//! USB identity, endpoints and timing constants of the D4100 board.

/// Texas Instruments vendor ID.
pub const VID: u16 = 0x0451;
/// Product ID before the FX2 firmware is loaded ("TI D4100 Loader"); only 0xA0 works.
pub const PID_LOADER: u16 = 0xAF32;
/// Product ID once the FX2 firmware runs ("TI D4100 Explorer"); the vendor requests work.
pub const PID_RUNNING: u16 = 0xAF33;
/// Configuration to select.
pub const CONFIGURATION: u8 = 1;
/// Interface to claim.
pub const INTERFACE: u8 = 0;
/// Bulk OUT endpoint of row data to the APPSFPGA FIFO.
pub const EP_ROW_DATA: u8 = 0x02;
/// Bulk OUT endpoint of the APPSFPGA bitstream.
pub const EP_BITSTREAM: u8 = 0x08;
/// Bulk IN endpoint read after 0xB3 (no data path in the stock FPGA).
pub const EP_DATA_IN: u8 = 0x86;
/// High-speed bulk max packet size; row transfers are padded to a multiple of it.
pub const BULK_PACKET: usize = 512;
/// Bulk timeout of the TI DLL; a generous upper bound for one row transfer.
pub const BULK_TIMEOUT_MS: u32 = 2000;
/// Control timeout used by the Linux D4000 port for every request.
pub const CONTROL_TIMEOUT_MS: u32 = 1000;
/// Poll interval of RESET_COMPLETE in the TI DLL.
pub const RESET_COMPLETE_POLL_MS: u32 = 100;
