//! How the rig drives the DLPC410: the CTL2 flags plus the host-side choices that the
//! research could not settle (bit order, rows per load, FIFO strategy).

use serde::{Deserialize, Serialize};

use super::error::{check_range, D4100Error};
use super::registers::Ctl2;
use super::usb::BULK_PACKET;

/// Row FIFO capacity of the stock APPSFPGA (16 x RAMB36 as 32 K x 16 bit); overflow is silent.
pub const FIFO_CAPACITY: usize = 64 * 1024;
/// Most rows one FIFO fill can hold (padding counts against the FIFO too).
pub const MAX_ROWS_PER_LOAD: u16 = (FIFO_CAPACITY / crate::ROW_BYTES) as u16;
/// Default rows per FIFO fill: 49,152 bytes = 96 packets, leaving a quarter of the FIFO free
/// because TI's own limits (400/500 rows) disagree with the netlist (512).
pub const DEFAULT_ROWS_PER_LOAD: u16 = 384;
/// Most no-op row cycles accepted after a block command.
pub const MAX_NOOP_CYCLES: u8 = 3;

/// Which way the 8 mirrors of a byte are ordered on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum BitOrder {
    /// Bit 7 is the leftmost column of the byte (the traced stock-FPGA behaviour, and the
    /// order of [`DmdFrame`](crate::DmdFrame)).
    #[default]
    MsbFirst,
    /// Bit 0 is the leftmost column; the encoder reverses every byte of the frame.
    LsbFirst,
}

impl BitOrder {
    /// A frame byte (bit 7 = leftmost) as sent on the wire (or the reverse; it is its own
    /// inverse).
    pub const fn convert(self, byte: u8) -> u8 {
        match self {
            BitOrder::MsbFirst => byte,
            BitOrder::LsbFirst => byte.reverse_bits(),
        }
    }
}

/// How rows are pushed through the FIFO.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum LoadStrategy {
    /// TI's `LoadData` discipline: every WRITEBLOCK gets its own CLRFIFO and bulk transfer,
    /// so the first row of each run costs a padded 512-byte transfer. Proven on hardware.
    #[default]
    TiLoadData,
    /// One CLRFIFO + bulk transfer per FIFO fill, consumed by several WRITEBLOCKs (the pointer
    /// set-up row and the rest of the run). Saves a bulk transfer and a control transfer per
    /// run, but relies on WRITEBLOCK leaving unread rows in the FIFO: plausible from the FPGA
    /// trace, not yet verified on hardware.
    SharedFifo,
}

/// Everything the sequences need to know about how the DMD is driven.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(default)]
pub struct Config {
    /// CTL2.COMPDATA: the DLPC410 inverts every bit (mirrors show the complement).
    pub comp_data: bool,
    /// CTL2.NSFLIP: the DLPC410 reverses the row order (the picture is flipped north/south).
    pub ns_flip: bool,
    /// CTL2.RST2BLKZ as normally left; block commands that need the other value switch it and
    /// restore it.
    pub rst2blkz: bool,
    /// CTL2.LOAD4: every row sent fills four DMD rows; only whole-frame loads are allowed.
    pub load4: bool,
    /// CTL2.WDT as written. The reset value is 1; whether 1 means on or off is disputed and
    /// v2.0 of the FPGA takes the pin from DIP switch SW1-8 instead, so keep the reset value.
    pub wdt: bool,
    /// Bit order of the hardware, compensated by the encoder.
    pub bit_order: BitOrder,
    /// Most rows per FIFO fill, 1..=512.
    pub rows_per_load: u16,
    /// FIFO usage.
    pub strategy: LoadStrategy,
    /// No-op row cycles after a block command (after BLKMD is back to 0); 0..=3. TI's sequence
    /// shows one as optional and an e2e answer suggests more; none is required by the spec.
    pub noop_cycles_after_block: u8,
    /// With [`RowSelection::Used`](super::RowSelection), interior gaps of at most this many
    /// dark rows are sent (as the zeros the SRAM already holds) instead of restarting the row
    /// pointer with ROWMD 2 + ROWAD. A restart costs about four control transfers, a dark row
    /// 128 bulk bytes, so a few dozen rows is a likely break-even; 0 restarts at every gap.
    pub max_gap_fill: u16,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            comp_data: false,
            ns_flip: false,
            rst2blkz: false,
            load4: false,
            wdt: true,
            bit_order: BitOrder::MsbFirst,
            rows_per_load: DEFAULT_ROWS_PER_LOAD,
            strategy: LoadStrategy::TiLoadData,
            noop_cycles_after_block: 1,
            max_gap_fill: 0,
        }
    }
}

impl Config {
    /// Checks the numeric knobs, so a bad configuration fails before any transfer is built.
    pub fn validate(&self) -> Result<(), D4100Error> {
        check_range(
            "rows per load",
            u64::from(self.rows_per_load),
            1,
            u64::from(MAX_ROWS_PER_LOAD),
        )?;
        check_range(
            "no-op cycles after a block command",
            u64::from(self.noop_cycles_after_block),
            0,
            u64::from(MAX_NOOP_CYCLES),
        )?;
        check_range(
            "gap fill",
            u64::from(self.max_gap_fill),
            0,
            (crate::DMD_ROWS - 2) as u64,
        )
    }

    /// CTL2 as this configuration wants it in normal operation: mirrors powered, external
    /// trigger off, STEPVCC 0.
    pub fn ctl2(&self) -> Ctl2 {
        Ctl2 {
            step_vcc: false,
            comp_data: self.comp_data,
            ns_flip: self.ns_flip,
            wdt: self.wdt,
            pwr_floatz: true,
            ext_reset: false,
            rst2blkz: self.rst2blkz,
            load4: self.load4,
        }
    }
}

/// Bytes of a bulk transfer carrying `rows` rows: padded up to whole 512-byte packets.
pub const fn padded_len(rows: usize) -> usize {
    (rows * crate::ROW_BYTES).div_ceil(BULK_PACKET) * BULK_PACKET
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_arithmetic() {
        assert_eq!(padded_len(0), 0);
        assert_eq!(padded_len(1), 512);
        assert_eq!(padded_len(4), 512);
        assert_eq!(padded_len(5), 1024);
        assert_eq!(padded_len(383), 49_152);
        assert_eq!(padded_len(384), 49_152);
        assert_eq!(padded_len(512), FIFO_CAPACITY);
        assert_eq!(MAX_ROWS_PER_LOAD, 512);
    }

    #[test]
    fn validation_and_ctl2() {
        let c = Config::default();
        assert!(c.validate().is_ok());
        assert_eq!(c.ctl2().bits(), 0x0018);
        let c = Config {
            comp_data: true,
            ns_flip: true,
            rst2blkz: true,
            load4: true,
            ..Config::default()
        };
        assert_eq!(c.ctl2().bits(), 0x0018 | 0x02 | 0x04 | 0x40 | 0x80);
        for bad in [0u16, 513] {
            let c = Config {
                rows_per_load: bad,
                ..Config::default()
            };
            assert_eq!(c.validate().expect_err("range").kind(), "invalid-argument");
        }
        let c = Config {
            noop_cycles_after_block: 4,
            ..Config::default()
        };
        assert!(c.validate().is_err());
        assert_eq!(BitOrder::LsbFirst.convert(0x80), 0x01);
        assert_eq!(BitOrder::MsbFirst.convert(0x80), 0x80);
    }
}
