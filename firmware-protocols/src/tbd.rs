//! TBD: the binary protocol between r3dcgi and its time-resolved bucket detector, an FPGA or MCU
//! time-to-digital histogrammer reached over USB bulk endpoints or a serial line.
//!
//! The protocol is our own. Its normative description, with byte tables, the CRC, the command
//! sequence, timing and error codes, is the "TBD histogram-frame protocol" section of this
//! crate's `README.md`; this module is the reference implementation of both ends, so the host
//! driver and the device emulator share one encoder and one decoder.
//!
//! Everything is sans-IO. Bytes go into a [`TbdDecoder`] in whatever chunks the transport
//! delivers (a few bytes from a UART, 512-byte USB packets, or a whole bulk transfer) and whole
//! [`Frame`]s come out; [`Frame::encode`] and [`TbdEncoder`] turn frames into bytes.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Marks the start of every frame. The last byte is not ASCII, so console text or log lines
/// sharing a serial line can never contain the whole magic.
pub const MAGIC: [u8; 4] = [0x54, 0x42, 0x44, 0xF1];

/// The protocol version this module speaks; frames of other versions are skipped whole rather
/// than misread, because the common header is frozen across versions.
pub const VERSION: u8 = 1;

/// Bytes of the common header (magic to header CRC). Frozen for every version, so any receiver
/// can find the end of any frame.
pub const HEADER_LEN: usize = 20;

/// Bytes of the frame CRC that closes every frame.
pub const TRAILER_LEN: usize = 4;

/// Most bins one histogram may have. It bounds every allocation the decoder makes and keeps a
/// frame below a quarter of a megabyte, which a USB 2.0 link moves in a few milliseconds.
pub const MAX_BINS: u32 = 65_536;

/// Bytes of a histogram payload in front of the counts.
pub const HISTOGRAM_FIXED_LEN: usize = 40;

/// Longest payload any valid version-1 frame has (a histogram of [`MAX_BINS`] bins); longer
/// length fields are refused before the decoder waits for, or buffers, their bytes.
pub const MAX_PAYLOAD_LEN: u32 = HISTOGRAM_FIXED_LEN as u32 + 4 * MAX_BINS;

/// Longest whole frame (header, payload and frame CRC); the most a decoder ever has to hold.
pub const MAX_FRAME_LEN: usize = HEADER_LEN + MAX_PAYLOAD_LEN as usize + TRAILER_LEN;

/// Longest identity string (vendor, model, serial) in bytes of UTF-8, so an MCU can build its
/// Identity frame in a small fixed buffer.
pub const MAX_IDENTITY_STR_LEN: usize = 64;

/// Bytes of the header that the header CRC covers (everything in front of it).
const HEADER_CRC_COVERS: usize = 16;

/// CRC-32 as IEEE 802.3 / zlib define it (CRC-32/ISO-HDLC: reflected polynomial 0xEDB88320,
/// init and xorout 0xFFFFFFFF), which every MCU vendor library and FPGA IP core offers; one
/// wrapper keeps the choice in one place.
fn crc32(data: &[u8]) -> u32 {
    crc32fast::hash(data)
}

// ---------------------------------------------------------------------------------------------
// Frame types and codes
// ---------------------------------------------------------------------------------------------

/// The type byte of a frame. Bit 7 set means the device sent it, so a stray echo of the host's
/// own commands on a loop-back serial line is recognisable at a glance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum FrameType {
    /// Host asks who the device is; answered by Identity, then Ack.
    Identify = 0x01,
    /// Host sets the time axis and the pattern clock.
    Configure = 0x02,
    /// Host starts a run of histograms.
    Start = 0x03,
    /// Host ends the run; the Ack follows the last histogram.
    Stop = 0x04,
    /// Host opens the accumulation of one pattern (host pattern clock only).
    Open = 0x05,
    /// Host closes the open pattern; its histogram follows, then the Ack.
    Close = 0x06,
    /// Device accepted a command.
    Ack = 0x81,
    /// Device refused a command, with a reason.
    Nack = 0x82,
    /// Device describes itself and its limits.
    Identity = 0x83,
    /// Device sends one pattern's histogram.
    Histogram = 0x84,
    /// Device reports its state, unprompted.
    Status = 0x85,
}

impl FrameType {
    /// The wire value, for logs and for the `command` field of Ack and Nack.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// Reads a wire value; `None` for a type this version does not know, which the decoder
    /// reports and skips instead of guessing a layout.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0x01 => Self::Identify,
            0x02 => Self::Configure,
            0x03 => Self::Start,
            0x04 => Self::Stop,
            0x05 => Self::Open,
            0x06 => Self::Close,
            0x81 => Self::Ack,
            0x82 => Self::Nack,
            0x83 => Self::Identity,
            0x84 => Self::Histogram,
            0x85 => Self::Status,
            _ => return None,
        })
    }

    /// Whether the device sends this type; a host drops commands it receives, a device answers
    /// device frames it receives with Nack `UnknownCommand`.
    pub fn from_device(self) -> bool {
        self.code() & 0x80 != 0
    }
}

/// What closes one histogram and opens the next.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PatternClock {
    /// A rising edge on the device's pattern-trigger input (wired to the DMD's trigger out).
    ExternalRising,
    /// A falling edge on the pattern-trigger input, for DMD boards whose trigger is active low.
    ExternalFalling,
    /// The device's own timer, every `dwell_ns`; for bench tests without a DMD.
    Internal,
    /// Host commands: Open starts a pattern, Close ends it. Slow (one round trip per pattern)
    /// but needs no trigger wiring and matches the engine's begin/end brackets exactly.
    Host,
}

impl PatternClock {
    /// The wire value.
    pub fn code(self) -> u8 {
        match self {
            Self::ExternalRising => 0,
            Self::ExternalFalling => 1,
            Self::Internal => 2,
            Self::Host => 3,
        }
    }

    /// Reads a wire value; `None` for an unknown clock, which makes the Configure malformed.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => Self::ExternalRising,
            1 => Self::ExternalFalling,
            2 => Self::Internal,
            3 => Self::Host,
            _ => return None,
        })
    }
}

/// Why a device refused a command. New codes may appear within a version; they arrive as
/// [`NackCode::Other`] so an old host still reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum NackCode {
    /// The command's fields are invalid (bins = 0, unknown clock, wrong payload length, ...).
    Malformed,
    /// The frame type is not a command this device knows.
    UnknownCommand,
    /// The command's header carries a protocol version the device does not speak.
    UnsupportedVersion,
    /// A run is in progress; Configure and Start need Stop first.
    Busy,
    /// Start arrived before any Configure was accepted.
    NotConfigured,
    /// Open or Close arrived outside a running host-clocked run, Open while a pattern is open,
    /// or Close while none is.
    WrongState,
    /// Open named a pattern other than the next one, or Close a pattern other than the open one.
    WrongPattern,
    /// The device is in its fault state; only Configure (which clears it), Stop and Identify
    /// are accepted.
    Fault,
    /// More bins than the device has; `detail` holds the device's maximum.
    BinsOutOfRange,
    /// A bin width the device cannot make; `detail` holds its smallest bin width in ps.
    BinWidthOutOfRange,
    /// An offset beyond the device's delay range.
    OffsetOutOfRange,
    /// A dwell time the device's timer cannot make.
    DwellOutOfRange,
    /// A code this version does not know (never 0 or one of the codes above).
    Other(u8),
}

impl NackCode {
    /// The wire value.
    pub fn code(self) -> u8 {
        match self {
            Self::Malformed => 1,
            Self::UnknownCommand => 2,
            Self::UnsupportedVersion => 3,
            Self::Busy => 4,
            Self::NotConfigured => 5,
            Self::WrongState => 6,
            Self::WrongPattern => 7,
            Self::Fault => 8,
            Self::BinsOutOfRange => 9,
            Self::BinWidthOutOfRange => 10,
            Self::OffsetOutOfRange => 11,
            Self::DwellOutOfRange => 12,
            Self::Other(code) => code,
        }
    }

    /// Reads a wire value; `None` for 0, which no device may send as a refusal.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => return None,
            1 => Self::Malformed,
            2 => Self::UnknownCommand,
            3 => Self::UnsupportedVersion,
            4 => Self::Busy,
            5 => Self::NotConfigured,
            6 => Self::WrongState,
            7 => Self::WrongPattern,
            8 => Self::Fault,
            9 => Self::BinsOutOfRange,
            10 => Self::BinWidthOutOfRange,
            11 => Self::OffsetOutOfRange,
            12 => Self::DwellOutOfRange,
            other => Self::Other(other),
        })
    }

    /// A stable machine-readable name, used as the [`TbdError::kind`] of a refusal so a driver
    /// can map refusals onto its own error classes without matching on text.
    pub fn kind(self) -> &'static str {
        match self {
            Self::Malformed => "nack-malformed",
            Self::UnknownCommand => "nack-unknown-command",
            Self::UnsupportedVersion => "nack-unsupported-version",
            Self::Busy => "nack-busy",
            Self::NotConfigured => "nack-not-configured",
            Self::WrongState => "nack-wrong-state",
            Self::WrongPattern => "nack-wrong-pattern",
            Self::Fault => "nack-fault",
            Self::BinsOutOfRange => "nack-bins-out-of-range",
            Self::BinWidthOutOfRange => "nack-bin-width-out-of-range",
            Self::OffsetOutOfRange => "nack-offset-out-of-range",
            Self::DwellOutOfRange => "nack-dwell-out-of-range",
            Self::Other(_) => "nack-other",
        }
    }

    /// Whether the value survives a wire round trip (an `Other` holding a known code would come
    /// back as that code).
    fn is_canonical(self) -> bool {
        match self {
            Self::Other(code) => code > 12,
            _ => true,
        }
    }
}

/// The device's run state, as Status reports it. A new state would change the command rules,
/// so unlike the code enums this one is closed within a version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DeviceState {
    /// Powered up, no accepted Configure yet.
    Idle,
    /// Configured and waiting for Start.
    Configured,
    /// A run is in progress.
    Running,
    /// Something broke; the fault code says what. Configure clears it.
    Fault,
}

impl DeviceState {
    /// The wire value.
    pub fn code(self) -> u8 {
        match self {
            Self::Idle => 0,
            Self::Configured => 1,
            Self::Running => 2,
            Self::Fault => 3,
        }
    }

    /// Reads a wire value; `None` for an unknown state, which makes the Status malformed.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => Self::Idle,
            1 => Self::Configured,
            2 => Self::Running,
            3 => Self::Fault,
            _ => return None,
        })
    }
}

/// Why the device sent a Status frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum StatusReason {
    /// The once-a-second heartbeat of a running device, so a host can tell a stalled trigger
    /// from a dead link.
    Heartbeat,
    /// The run produced its `pattern_count` histograms and ended by itself.
    RunComplete,
    /// The device entered its fault state.
    Fault,
    /// A reason this version does not know (never one of the codes above).
    Other(u8),
}

impl StatusReason {
    /// The wire value.
    pub fn code(self) -> u8 {
        match self {
            Self::Heartbeat => 0,
            Self::RunComplete => 1,
            Self::Fault => 2,
            Self::Other(code) => code,
        }
    }

    /// Reads a wire value; unknown values are kept, not refused, so new reasons need no new
    /// version.
    pub fn from_code(code: u8) -> Self {
        match code {
            0 => Self::Heartbeat,
            1 => Self::RunComplete,
            2 => Self::Fault,
            other => Self::Other(other),
        }
    }

    fn is_canonical(self) -> bool {
        match self {
            Self::Other(code) => code > 2,
            _ => true,
        }
    }
}

/// What broke, when the device is in its fault state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum FaultCode {
    /// No fault; the only value allowed outside [`DeviceState::Fault`].
    None,
    /// The time-to-digital converter reported an error or lost calibration.
    Tdc,
    /// The laser sync input stopped while a run needed it.
    SyncLost,
    /// The histogram buffer overflowed faster than the device could account for it.
    BufferOverflow,
    /// The device got too hot to trust its timing.
    Overtemperature,
    /// A code this version does not know (never one of the codes above).
    Other(u8),
}

impl FaultCode {
    /// The wire value.
    pub fn code(self) -> u8 {
        match self {
            Self::None => 0,
            Self::Tdc => 1,
            Self::SyncLost => 2,
            Self::BufferOverflow => 3,
            Self::Overtemperature => 4,
            Self::Other(code) => code,
        }
    }

    /// Reads a wire value; unknown values are kept so new faults need no new version.
    pub fn from_code(code: u8) -> Self {
        match code {
            0 => Self::None,
            1 => Self::Tdc,
            2 => Self::SyncLost,
            3 => Self::BufferOverflow,
            4 => Self::Overtemperature,
            other => Self::Other(other),
        }
    }

    fn is_canonical(self) -> bool {
        match self {
            Self::Other(code) => code > 4,
            _ => true,
        }
    }
}

/// Quality flags of one histogram. Bits this version does not name are kept as received, so
/// a newer device's flags survive logging by an older host.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct HistogramFlags(u32);

impl HistogramFlags {
    /// A counter wrapped during the accumulation: the counts are not trustworthy at all.
    pub const OVERFLOW: Self = Self(1 << 0);
    /// At least one bin reached the device's limit and stopped: such bins are lower bounds.
    pub const SATURATED: Self = Self(1 << 1);
    /// Histograms were lost just before this one; [`Histogram::dropped`] says how many.
    pub const DROPPED: Self = Self(1 << 2);

    /// No flag set: a clean histogram.
    pub const fn empty() -> Self {
        Self(0)
    }

    /// Wraps raw wire bits, unknown ones included.
    pub const fn from_bits(bits: u32) -> Self {
        Self(bits)
    }

    /// The raw wire bits.
    pub const fn bits(self) -> u32 {
        self.0
    }

    /// Whether every flag of `other` is set.
    pub const fn contains(self, other: Self) -> bool {
        self.0 & other.0 == other.0
    }

    /// Sets or clears the flags of `other`.
    pub fn set(&mut self, other: Self, on: bool) {
        if on {
            self.0 |= other.0;
        } else {
            self.0 &= !other.0;
        }
    }
}

impl std::ops::BitOr for HistogramFlags {
    type Output = Self;
    fn bitor(self, rhs: Self) -> Self {
        Self(self.0 | rhs.0)
    }
}

// ---------------------------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------------------------

/// The time axis and pattern clock of the following runs; the histograms echo the time axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Configure {
    /// Width of one bin in picoseconds (at least 1; u32 reaches 4.29 ms).
    pub bin_width_ps: u32,
    /// Bins per histogram, 1 to [`MAX_BINS`].
    pub bins: u32,
    /// Start of bin 0 after the laser sync edge, in picoseconds.
    pub offset_ps: u64,
    /// What closes one histogram and opens the next.
    pub clock: PatternClock,
    /// Accumulation time per pattern in ns with [`PatternClock::Internal`] (at least 1); must
    /// be 0 with every other clock, where the edges or commands set the time.
    pub dwell_ns: u32,
}

/// Starts a run: the device numbers its histograms from `first_pattern` upwards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Start {
    /// Pattern index of the first histogram of the run.
    pub first_pattern: u64,
    /// Histograms after which the run ends by itself; 0 runs until Stop.
    pub pattern_count: u64,
}

/// Opens or closes one pattern under [`PatternClock::Host`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct PatternCommand {
    /// The pattern being opened or closed; lets the device refuse a host that lost count.
    pub pattern: u64,
}

/// The device accepted a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Ack {
    /// Header sequence number of the accepted command, so the host can match the reply.
    pub command_seq: u32,
    /// Frame type of the accepted command, as a cross-check.
    pub command: u8,
}

/// The device refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Nack {
    /// Header sequence number of the refused command.
    pub command_seq: u32,
    /// Frame type of the refused command (may be a type the device does not know).
    pub command: u8,
    /// Why.
    pub code: NackCode,
    /// Code-specific value (a device limit, for the out-of-range codes), else 0.
    pub detail: u32,
}

impl Nack {
    /// The refusal as an error, so a host can `?` it like any other failure.
    pub fn to_error(&self) -> TbdError {
        TbdError::Nack {
            command_seq: self.command_seq,
            command: self.command,
            code: self.code,
            detail: self.detail,
        }
    }
}

/// The firmware version, so logs and bug reports say which firmware produced the data.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct FirmwareVersion {
    /// Major version.
    pub major: u8,
    /// Minor version.
    pub minor: u8,
    /// Patch level.
    pub patch: u16,
}

/// Who the device is and what it can do, so the host can check a configuration before sending
/// it and record the instrument with the data.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Identity {
    /// Most bins the device can histogram (1 to [`MAX_BINS`]).
    pub max_bins: u32,
    /// Smallest bin width in ps, the TDC's resolution; bin widths are multiples of it.
    pub min_bin_width_ps: u32,
    /// Largest bin width in ps.
    pub max_bin_width_ps: u32,
    /// Firmware version.
    pub firmware: FirmwareVersion,
    /// Maker, at most [`MAX_IDENTITY_STR_LEN`] bytes of UTF-8.
    pub vendor: String,
    /// Model, at most [`MAX_IDENTITY_STR_LEN`] bytes of UTF-8.
    pub model: String,
    /// Serial number, at most [`MAX_IDENTITY_STR_LEN`] bytes of UTF-8.
    pub serial: String,
}

/// One pattern's histogram. It repeats the time axis it was taken with, so every frame is
/// self-describing and one from a stale configuration cannot pass for a current one.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Histogram {
    /// The pattern the photons were counted under.
    pub pattern_index: u64,
    /// Bin width in ps, as configured.
    pub bin_width_ps: u32,
    /// Start of bin 0 after the sync edge in ps, as configured.
    pub offset_ps: u64,
    /// Quality flags.
    pub flags: HistogramFlags,
    /// Histograms lost just before this one (saturating); non-zero exactly when
    /// [`HistogramFlags::DROPPED`] is set.
    pub dropped: u32,
    /// Laser sync pulses seen during the accumulation (0 without a sync input), to normalise
    /// the bucket against laser rate drift.
    pub sync_count: u32,
    /// Counts per bin; the bin count is its length (1 to [`MAX_BINS`]).
    pub counts: Vec<u32>,
}

impl Histogram {
    /// The bin count as the wire carries it.
    pub fn bins(&self) -> u32 {
        u32::try_from(self.counts.len()).unwrap_or(u32::MAX)
    }
}

/// The device's state, sent unprompted: on a fault, when a run completes, and once a second
/// while running.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Status {
    /// Run state.
    pub state: DeviceState,
    /// Why this Status was sent.
    pub reason: StatusReason,
    /// What broke; [`FaultCode::None`] exactly when the state is not `Fault`.
    pub fault: FaultCode,
    /// Finished histograms waiting in the device for the link.
    pub buffered: u32,
    /// Pattern index the next histogram will carry.
    pub next_pattern: u64,
    /// Histograms dropped since the last Start.
    pub dropped_total: u64,
}

/// The content of a frame, one variant per frame type.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Message {
    /// Host: who are you?
    Identify,
    /// Host: set the time axis and pattern clock.
    Configure(Configure),
    /// Host: start a run.
    Start(Start),
    /// Host: end the run.
    Stop,
    /// Host: open a pattern (host clock).
    Open(PatternCommand),
    /// Host: close the open pattern (host clock).
    Close(PatternCommand),
    /// Device: command accepted.
    Ack(Ack),
    /// Device: command refused.
    Nack(Nack),
    /// Device: description and limits.
    Identity(Identity),
    /// Device: one pattern's histogram.
    Histogram(Histogram),
    /// Device: unprompted state report.
    Status(Status),
}

impl Message {
    /// The frame type that carries this message.
    pub fn frame_type(&self) -> FrameType {
        match self {
            Self::Identify => FrameType::Identify,
            Self::Configure(_) => FrameType::Configure,
            Self::Start(_) => FrameType::Start,
            Self::Stop => FrameType::Stop,
            Self::Open(_) => FrameType::Open,
            Self::Close(_) => FrameType::Close,
            Self::Ack(_) => FrameType::Ack,
            Self::Nack(_) => FrameType::Nack,
            Self::Identity(_) => FrameType::Identity,
            Self::Histogram(_) => FrameType::Histogram,
            Self::Status(_) => FrameType::Status,
        }
    }

    /// If this is the reply to the command sent with `command_seq`: `Ok` for its Ack, the
    /// refusal as an error for its Nack. `None` for anything else, which a host waiting for a
    /// reply keeps handling (histograms and Status frames interleave with replies).
    pub fn reply_to(&self, command_seq: u32) -> Option<Result<(), TbdError>> {
        match self {
            Self::Ack(ack) if ack.command_seq == command_seq => Some(Ok(())),
            Self::Nack(nack) if nack.command_seq == command_seq => Some(Err(nack.to_error())),
            _ => None,
        }
    }
}

/// One frame: the sender's sequence number and the message.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Frame {
    /// The sender's frame counter: +1 for every frame it sends (any type), wrapping. Each side
    /// counts its own; a gap shows frames lost on the link, see [`frames_missed`].
    pub seq: u32,
    /// What the frame says.
    pub message: Message,
}

impl Frame {
    /// Bundles a message with the sequence number it goes out under.
    pub fn new(seq: u32, message: Message) -> Self {
        Self { seq, message }
    }

    /// The frame's wire bytes. Fails, without output, on a message the decoder would refuse
    /// (bins = 0, too many bins, strings too long, inconsistent flags, ...).
    pub fn encode(&self) -> Result<Vec<u8>, TbdError> {
        let mut out = Vec::new();
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// Appends the frame's wire bytes to `out` (a transmit buffer that several frames share)
    /// and returns how many were added; on error `out` is left as it was.
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<usize, TbdError> {
        encode_message(self.seq, &self.message, out)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// Everything that can go wrong between bytes and frames, plus the device's refusals.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum TbdError {
    /// Bytes that do not start a frame were dropped while looking for the next magic.
    #[error("skipped {skipped} byte(s) that do not start a TBD frame")]
    BadMagic {
        /// How many bytes were dropped.
        skipped: usize,
    },
    /// The header CRC does not match; the decoder skipped one byte and resynchronises.
    #[error("TBD header CRC mismatch (stored {stored:#010x}, computed {computed:#010x})")]
    HeaderCrc {
        /// CRC in the header.
        stored: u32,
        /// CRC of the received header bytes.
        computed: u32,
    },
    /// The frame CRC does not match; the decoder skipped one byte and resynchronises.
    #[error("TBD frame CRC mismatch on frame type {frame_type:#04x} seq {seq} (stored {stored:#010x}, computed {computed:#010x})")]
    FrameCrc {
        /// Type byte from the (CRC-checked) header.
        frame_type: u8,
        /// Sequence number from the header.
        seq: u32,
        /// CRC at the end of the frame.
        stored: u32,
        /// CRC of the received bytes.
        computed: u32,
    },
    /// The stream ended inside a frame.
    #[error("TBD stream ended inside a frame ({have} of {need} bytes)")]
    Truncated {
        /// Bytes received.
        have: usize,
        /// Bytes the frame (or, before a whole header, the header) needs.
        need: usize,
    },
    /// A frame of another protocol version; it was skipped whole.
    #[error("TBD protocol version {version} is not supported (this side speaks {VERSION})")]
    UnsupportedVersion {
        /// Version byte of the frame.
        version: u8,
        /// Type byte of the frame.
        frame_type: u8,
        /// Sequence number of the frame.
        seq: u32,
    },
    /// A header announces a payload longer than this decoder accepts.
    #[error("TBD payload of {len} bytes exceeds the limit of {max}")]
    TooLarge {
        /// Announced payload length.
        len: u32,
        /// The decoder's limit.
        max: u32,
    },
    /// A frame type this version does not know; it was skipped whole.
    #[error("unknown TBD frame type {frame_type:#04x} (seq {seq})")]
    UnknownFrameType {
        /// The type byte.
        frame_type: u8,
        /// Sequence number of the frame.
        seq: u32,
    },
    /// A well-formed frame whose content breaks a rule, or a message that cannot be encoded.
    #[error("TBD frame type {frame_type:#04x} seq {seq}: field {field} {problem}")]
    InvalidField {
        /// Type byte of the frame.
        frame_type: u8,
        /// Sequence number of the frame.
        seq: u32,
        /// Which field.
        field: &'static str,
        /// What is wrong with it.
        problem: &'static str,
    },
    /// The device refused a command.
    #[error("TBD device refused command {command:#04x} (seq {command_seq}): {} (detail {detail})", code.kind())]
    Nack {
        /// Sequence number of the refused command.
        command_seq: u32,
        /// Frame type of the refused command.
        command: u8,
        /// Why.
        code: NackCode,
        /// Code-specific value.
        detail: u32,
    },
}

impl TbdError {
    /// A stable, machine-readable name of the error class, for logs, metrics and mapping onto
    /// driver errors without matching on message text.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::BadMagic { .. } => "bad-magic",
            Self::HeaderCrc { .. } | Self::FrameCrc { .. } => "crc",
            Self::Truncated { .. } => "truncated",
            Self::UnsupportedVersion { .. } => "unsupported-version",
            Self::TooLarge { .. } => "too-large",
            Self::UnknownFrameType { .. } => "unknown-type",
            Self::InvalidField { .. } => "invalid-field",
            Self::Nack { code, .. } => code.kind(),
        }
    }

    /// The Nack a device answers this decode error with, when the error names a frame whose
    /// sequence number can be trusted (its CRCs were good). Lets the emulator and firmware
    /// ports reply uniformly; corruption gets no reply, the host's timeout covers it.
    pub fn nack_reply(&self) -> Option<Nack> {
        let (command_seq, command, code, detail) = match *self {
            Self::UnknownFrameType { frame_type, seq } => {
                (seq, frame_type, NackCode::UnknownCommand, 0)
            }
            Self::InvalidField {
                frame_type, seq, ..
            } => (seq, frame_type, NackCode::Malformed, 0),
            Self::UnsupportedVersion {
                frame_type, seq, ..
            } => (
                seq,
                frame_type,
                NackCode::UnsupportedVersion,
                u32::from(VERSION),
            ),
            _ => return None,
        };
        Some(Nack {
            command_seq,
            command,
            code,
            detail,
        })
    }
}

/// A rule broken by one field, before the frame it belongs to is known.
#[derive(Debug, Clone, Copy)]
struct FieldError {
    field: &'static str,
    problem: &'static str,
}

impl FieldError {
    fn at(self, frame_type: u8, seq: u32) -> TbdError {
        TbdError::InvalidField {
            frame_type,
            seq,
            field: self.field,
            problem: self.problem,
        }
    }
}

fn bad(field: &'static str, problem: &'static str) -> FieldError {
    FieldError { field, problem }
}

// ---------------------------------------------------------------------------------------------
// Validation (shared by encoder and decoder, so both ends enforce the same rules)
// ---------------------------------------------------------------------------------------------

fn check_bins(bins: u32) -> Result<(), FieldError> {
    if bins == 0 || bins > MAX_BINS {
        return Err(bad("bins", "must be 1..=65536"));
    }
    Ok(())
}

fn check_bin_width(bin_width_ps: u32) -> Result<(), FieldError> {
    if bin_width_ps == 0 {
        return Err(bad("bin_width_ps", "must be at least 1 ps"));
    }
    Ok(())
}

fn check_identity_str(field: &'static str, s: &str) -> Result<(), FieldError> {
    if s.len() > MAX_IDENTITY_STR_LEN {
        return Err(bad(field, "is longer than 64 bytes"));
    }
    Ok(())
}

fn validate(message: &Message) -> Result<(), FieldError> {
    match message {
        Message::Identify | Message::Stop | Message::Open(_) | Message::Close(_) => Ok(()),
        Message::Ack(_) => Ok(()),
        Message::Configure(c) => {
            check_bin_width(c.bin_width_ps)?;
            check_bins(c.bins)?;
            match (c.clock, c.dwell_ns) {
                (PatternClock::Internal, 0) => Err(bad(
                    "dwell_ns",
                    "must be at least 1 ns with the internal clock",
                )),
                (PatternClock::Internal, _) | (_, 0) => Ok(()),
                _ => Err(bad("dwell_ns", "must be 0 unless the clock is internal")),
            }
        }
        Message::Start(s) => {
            if s.first_pattern.checked_add(s.pattern_count).is_none() {
                return Err(bad(
                    "pattern_count",
                    "takes the pattern index past 2^64 - 1",
                ));
            }
            Ok(())
        }
        Message::Nack(n) => {
            if !n.code.is_canonical() {
                return Err(bad("code", "Other holds a known code"));
            }
            Ok(())
        }
        Message::Identity(id) => {
            check_bins(id.max_bins).map_err(|_| bad("max_bins", "must be 1..=65536"))?;
            if id.min_bin_width_ps == 0 {
                return Err(bad("min_bin_width_ps", "must be at least 1 ps"));
            }
            if id.max_bin_width_ps < id.min_bin_width_ps {
                return Err(bad("max_bin_width_ps", "is below min_bin_width_ps"));
            }
            check_identity_str("vendor", &id.vendor)?;
            check_identity_str("model", &id.model)?;
            check_identity_str("serial", &id.serial)
        }
        Message::Histogram(h) => {
            check_bin_width(h.bin_width_ps)?;
            if h.counts.is_empty() || h.counts.len() > MAX_BINS as usize {
                return Err(bad("counts", "must hold 1..=65536 bins"));
            }
            if h.flags.contains(HistogramFlags::DROPPED) != (h.dropped > 0) {
                return Err(bad(
                    "dropped",
                    "must be non-zero exactly when the DROPPED flag is set",
                ));
            }
            Ok(())
        }
        Message::Status(s) => {
            if !s.reason.is_canonical() {
                return Err(bad("reason", "Other holds a known code"));
            }
            if !s.fault.is_canonical() {
                return Err(bad("fault", "Other holds a known code"));
            }
            if (s.state == DeviceState::Fault) == (s.fault == FaultCode::None) {
                return Err(bad(
                    "fault",
                    "must be None exactly when the state is not Fault",
                ));
            }
            Ok(())
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Encoding
// ---------------------------------------------------------------------------------------------

fn put_u16(out: &mut Vec<u8>, v: u16) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    // Validation has bounded the length to 64.
    out.push(u8::try_from(s.len()).unwrap_or(u8::MAX));
    out.extend_from_slice(s.as_bytes());
}

fn put_payload(out: &mut Vec<u8>, message: &Message) {
    match message {
        Message::Identify | Message::Stop => {}
        Message::Configure(c) => {
            put_u32(out, c.bin_width_ps);
            put_u32(out, c.bins);
            put_u64(out, c.offset_ps);
            put_u32(out, c.dwell_ns);
            out.push(c.clock.code());
            out.extend_from_slice(&[0; 3]);
        }
        Message::Start(s) => {
            put_u64(out, s.first_pattern);
            put_u64(out, s.pattern_count);
        }
        Message::Open(p) | Message::Close(p) => put_u64(out, p.pattern),
        Message::Ack(a) => {
            put_u32(out, a.command_seq);
            out.push(a.command);
            out.extend_from_slice(&[0; 3]);
        }
        Message::Nack(n) => {
            put_u32(out, n.command_seq);
            out.push(n.command);
            out.push(n.code.code());
            out.extend_from_slice(&[0; 2]);
            put_u32(out, n.detail);
        }
        Message::Identity(id) => {
            put_u32(out, id.max_bins);
            put_u32(out, id.min_bin_width_ps);
            put_u32(out, id.max_bin_width_ps);
            out.push(id.firmware.major);
            out.push(id.firmware.minor);
            put_u16(out, id.firmware.patch);
            put_str(out, &id.vendor);
            put_str(out, &id.model);
            put_str(out, &id.serial);
        }
        Message::Histogram(h) => {
            put_u64(out, h.pattern_index);
            put_u32(out, h.bin_width_ps);
            put_u32(out, h.bins());
            put_u64(out, h.offset_ps);
            put_u32(out, h.flags.bits());
            put_u32(out, h.dropped);
            put_u32(out, h.sync_count);
            put_u32(out, 0);
            out.reserve(h.counts.len() * 4);
            for &c in &h.counts {
                put_u32(out, c);
            }
        }
        Message::Status(s) => {
            out.push(s.state.code());
            out.push(s.reason.code());
            out.push(s.fault.code());
            out.push(0);
            put_u32(out, s.buffered);
            put_u64(out, s.next_pattern);
            put_u64(out, s.dropped_total);
        }
    }
}

fn encode_message(seq: u32, message: &Message, out: &mut Vec<u8>) -> Result<usize, TbdError> {
    let frame_type = message.frame_type().code();
    validate(message).map_err(|e| e.at(frame_type, seq))?;
    let start = out.len();
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(frame_type);
    out.extend_from_slice(&[0; 2]);
    put_u32(out, seq);
    put_u32(out, 0); // payload length, patched below
    put_u32(out, 0); // header CRC, patched below
    put_payload(out, message);
    let payload_len = out.len() - start - HEADER_LEN;
    // Validation bounds every payload far below u32::MAX; the check keeps that a fact here.
    let len = match u32::try_from(payload_len) {
        Ok(len) if len <= MAX_PAYLOAD_LEN => len,
        _ => {
            out.truncate(start);
            return Err(bad("payload_len", "exceeds the protocol limit").at(frame_type, seq));
        }
    };
    let frame = &mut out[start..];
    frame[12..16].copy_from_slice(&len.to_le_bytes());
    let header_crc = crc32(&frame[..HEADER_CRC_COVERS]);
    frame[16..20].copy_from_slice(&header_crc.to_le_bytes());
    let frame_crc = crc32(frame);
    put_u32(out, frame_crc);
    Ok(out.len() - start)
}

/// Host-side or device-side frame writer that numbers frames itself, so a sender cannot reuse
/// or skip a sequence number by mistake.
#[derive(Debug, Clone, Default)]
pub struct TbdEncoder {
    next_seq: u32,
}

impl TbdEncoder {
    /// Starts counting at 0, as a device does after power-up.
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts counting at `seq`, for a host that resumes a session or a test that wants a
    /// wrap-around.
    pub fn starting_at(seq: u32) -> Self {
        Self { next_seq: seq }
    }

    /// The sequence number the next frame will carry.
    pub fn next_seq(&self) -> u32 {
        self.next_seq
    }

    /// Appends the frame for `message` to `out` and returns its sequence number, which a host
    /// keeps to match the reply. A message that fails validation consumes no number.
    pub fn encode_into(&mut self, message: &Message, out: &mut Vec<u8>) -> Result<u32, TbdError> {
        let seq = self.next_seq;
        encode_message(seq, message, out)?;
        self.next_seq = seq.wrapping_add(1);
        Ok(seq)
    }

    /// The frame for `message` and its sequence number.
    pub fn encode(&mut self, message: &Message) -> Result<(u32, Vec<u8>), TbdError> {
        let mut out = Vec::new();
        let seq = self.encode_into(message, &mut out)?;
        Ok((seq, out))
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------------

/// Bounds-checked little-endian reads over a payload; every read is an `Option`, so a short
/// payload is an error value, never a panic.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }

    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.bytes.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }

    fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.take(N)?.try_into().ok()
    }

    fn u8(&mut self) -> Option<u8> {
        Some(self.array::<1>()?[0])
    }

    fn u16(&mut self) -> Option<u16> {
        self.array().map(u16::from_le_bytes)
    }

    fn u32(&mut self) -> Option<u32> {
        self.array().map(u32::from_le_bytes)
    }

    fn u64(&mut self) -> Option<u64> {
        self.array().map(u64::from_le_bytes)
    }

    fn skip(&mut self, n: usize) -> Option<()> {
        self.take(n).map(|_| ())
    }

    fn at_end(&self) -> bool {
        self.pos == self.bytes.len()
    }
}

fn short() -> FieldError {
    bad("payload_len", "is too short for this frame type")
}

fn fixed_len(payload: &[u8], len: usize) -> Result<Reader<'_>, FieldError> {
    if payload.len() != len {
        return Err(bad("payload_len", "is wrong for this frame type"));
    }
    Ok(Reader::new(payload))
}

fn get_str(r: &mut Reader<'_>, field: &'static str) -> Result<String, FieldError> {
    let len = usize::from(r.u8().ok_or_else(short)?);
    if len > MAX_IDENTITY_STR_LEN {
        return Err(bad(field, "is longer than 64 bytes"));
    }
    let bytes = r.take(len).ok_or_else(short)?;
    std::str::from_utf8(bytes)
        .map(str::to_owned)
        .map_err(|_| bad(field, "is not UTF-8"))
}

fn parse_payload(frame_type: FrameType, payload: &[u8]) -> Result<Message, FieldError> {
    let message = match frame_type {
        FrameType::Identify => {
            fixed_len(payload, 0)?;
            Message::Identify
        }
        FrameType::Stop => {
            fixed_len(payload, 0)?;
            Message::Stop
        }
        FrameType::Configure => {
            let mut r = fixed_len(payload, 24)?;
            let bin_width_ps = r.u32().ok_or_else(short)?;
            let bins = r.u32().ok_or_else(short)?;
            let offset_ps = r.u64().ok_or_else(short)?;
            let dwell_ns = r.u32().ok_or_else(short)?;
            let clock = PatternClock::from_code(r.u8().ok_or_else(short)?)
                .ok_or_else(|| bad("clock", "is not a known pattern clock"))?;
            Message::Configure(Configure {
                bin_width_ps,
                bins,
                offset_ps,
                clock,
                dwell_ns,
            })
        }
        FrameType::Start => {
            let mut r = fixed_len(payload, 16)?;
            Message::Start(Start {
                first_pattern: r.u64().ok_or_else(short)?,
                pattern_count: r.u64().ok_or_else(short)?,
            })
        }
        FrameType::Open | FrameType::Close => {
            let mut r = fixed_len(payload, 8)?;
            let p = PatternCommand {
                pattern: r.u64().ok_or_else(short)?,
            };
            if frame_type == FrameType::Open {
                Message::Open(p)
            } else {
                Message::Close(p)
            }
        }
        FrameType::Ack => {
            let mut r = fixed_len(payload, 8)?;
            Message::Ack(Ack {
                command_seq: r.u32().ok_or_else(short)?,
                command: r.u8().ok_or_else(short)?,
            })
        }
        FrameType::Nack => {
            let mut r = fixed_len(payload, 12)?;
            let command_seq = r.u32().ok_or_else(short)?;
            let command = r.u8().ok_or_else(short)?;
            let code = NackCode::from_code(r.u8().ok_or_else(short)?)
                .ok_or_else(|| bad("code", "is 0, which is not a refusal"))?;
            r.skip(2).ok_or_else(short)?;
            Message::Nack(Nack {
                command_seq,
                command,
                code,
                detail: r.u32().ok_or_else(short)?,
            })
        }
        FrameType::Identity => {
            let mut r = Reader::new(payload);
            let max_bins = r.u32().ok_or_else(short)?;
            let min_bin_width_ps = r.u32().ok_or_else(short)?;
            let max_bin_width_ps = r.u32().ok_or_else(short)?;
            let firmware = FirmwareVersion {
                major: r.u8().ok_or_else(short)?,
                minor: r.u8().ok_or_else(short)?,
                patch: r.u16().ok_or_else(short)?,
            };
            let vendor = get_str(&mut r, "vendor")?;
            let model = get_str(&mut r, "model")?;
            let serial = get_str(&mut r, "serial")?;
            if !r.at_end() {
                return Err(bad("payload_len", "is longer than the identity strings"));
            }
            Message::Identity(Identity {
                max_bins,
                min_bin_width_ps,
                max_bin_width_ps,
                firmware,
                vendor,
                model,
                serial,
            })
        }
        FrameType::Histogram => {
            let mut r = Reader::new(payload);
            let pattern_index = r.u64().ok_or_else(short)?;
            let bin_width_ps = r.u32().ok_or_else(short)?;
            let bins = r.u32().ok_or_else(short)?;
            let offset_ps = r.u64().ok_or_else(short)?;
            let flags = HistogramFlags::from_bits(r.u32().ok_or_else(short)?);
            let dropped = r.u32().ok_or_else(short)?;
            let sync_count = r.u32().ok_or_else(short)?;
            r.skip(4).ok_or_else(short)?;
            check_bins(bins)?;
            let counts_bytes = r
                .take(bins as usize * 4)
                .filter(|_| r.at_end())
                .ok_or_else(|| bad("counts", "length does not match 4 x bins"))?;
            // The counts are already in memory, so this allocation is bounded by input received.
            let counts = counts_bytes
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            Message::Histogram(Histogram {
                pattern_index,
                bin_width_ps,
                offset_ps,
                flags,
                dropped,
                sync_count,
                counts,
            })
        }
        FrameType::Status => {
            let mut r = fixed_len(payload, 24)?;
            let state = DeviceState::from_code(r.u8().ok_or_else(short)?)
                .ok_or_else(|| bad("state", "is not a known device state"))?;
            let reason = StatusReason::from_code(r.u8().ok_or_else(short)?);
            let fault = FaultCode::from_code(r.u8().ok_or_else(short)?);
            r.skip(1).ok_or_else(short)?;
            Message::Status(Status {
                state,
                reason,
                fault,
                buffered: r.u32().ok_or_else(short)?,
                next_pattern: r.u64().ok_or_else(short)?,
                dropped_total: r.u64().ok_or_else(short)?,
            })
        }
    };
    validate(&message)?;
    Ok(message)
}

/// The fields of a common header.
#[derive(Debug, Clone, Copy)]
struct Header {
    version: u8,
    frame_type: u8,
    seq: u32,
    payload_len: u32,
    stored_crc: u32,
}

impl Header {
    /// Reads the 20 header bytes (the caller has checked the magic).
    fn parse(bytes: &[u8]) -> Option<Self> {
        let mut r = Reader::new(bytes);
        r.skip(4)?;
        let version = r.u8()?;
        let frame_type = r.u8()?;
        r.skip(2)?;
        Some(Self {
            version,
            frame_type,
            seq: r.u32()?,
            payload_len: r.u32()?,
            stored_crc: r.u32()?,
        })
    }
}

/// What the front of the buffer holds.
enum Step {
    /// Not enough bytes to decide; wait for more.
    Wait,
    /// Drop `n` bytes and report `error`.
    Skip(usize, TbdError),
    /// A whole frame of `len` bytes (CRCs good) and what it decodes to.
    Frame(usize, Result<Frame, TbdError>),
}

/// Offset of the first byte that may start a frame: a whole magic, or a prefix of the magic
/// that runs into the end of the buffer.
fn magic_candidate(buf: &[u8]) -> usize {
    (0..buf.len())
        .find(|&i| {
            let rest = buf.get(i..).unwrap_or(&[]);
            let n = rest.len().min(MAGIC.len());
            rest.get(..n) == MAGIC.get(..n)
        })
        .unwrap_or(buf.len())
}

/// A header whose CRC is good and whose length this decoder accepts, with the frame's total
/// length; otherwise the reason to skip a byte.
fn checked_header(buf: &[u8], max_payload: u32) -> Option<Result<(Header, usize), TbdError>> {
    let bytes = buf.get(..HEADER_LEN)?;
    let header = Header::parse(bytes)?;
    let computed = crc32(bytes.get(..HEADER_CRC_COVERS)?);
    if computed != header.stored_crc {
        return Some(Err(TbdError::HeaderCrc {
            stored: header.stored_crc,
            computed,
        }));
    }
    if header.payload_len > max_payload {
        return Some(Err(TbdError::TooLarge {
            len: header.payload_len,
            max: max_payload,
        }));
    }
    Some(Ok((
        header,
        HEADER_LEN + header.payload_len as usize + TRAILER_LEN,
    )))
}

fn scan(buf: &[u8], max_payload: u32) -> Step {
    let skip = magic_candidate(buf);
    if skip > 0 {
        return Step::Skip(skip, TbdError::BadMagic { skipped: skip });
    }
    let (header, total) = match checked_header(buf, max_payload) {
        None => return Step::Wait,
        Some(Err(e)) => return Step::Skip(1, e),
        Some(Ok(h)) => h,
    };
    let Some(frame) = buf.get(..total) else {
        return Step::Wait;
    };
    let body_len = total - TRAILER_LEN;
    let (body, trailer) = frame.split_at(body_len);
    let stored = trailer
        .try_into()
        .map(u32::from_le_bytes)
        .unwrap_or_default();
    let computed = crc32(body);
    if computed != stored {
        return Step::Skip(
            1,
            TbdError::FrameCrc {
                frame_type: header.frame_type,
                seq: header.seq,
                stored,
                computed,
            },
        );
    }
    Step::Frame(
        total,
        decode_body(&header, body.get(HEADER_LEN..).unwrap_or(&[])),
    )
}

fn decode_body(header: &Header, payload: &[u8]) -> Result<Frame, TbdError> {
    if header.version != VERSION {
        return Err(TbdError::UnsupportedVersion {
            version: header.version,
            frame_type: header.frame_type,
            seq: header.seq,
        });
    }
    let frame_type = FrameType::from_code(header.frame_type).ok_or(TbdError::UnknownFrameType {
        frame_type: header.frame_type,
        seq: header.seq,
    })?;
    let message =
        parse_payload(frame_type, payload).map_err(|e| e.at(header.frame_type, header.seq))?;
    Ok(Frame {
        seq: header.seq,
        message,
    })
}

/// Running totals of a decoder, for link-quality logging.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecoderStats {
    /// Frames decoded successfully.
    pub frames: u64,
    /// Errors returned (each skipped run of bytes, bad CRC, refused frame, ...).
    pub errors: u64,
    /// Bytes dropped while resynchronising.
    pub skipped_bytes: u64,
}

/// Streaming decoder for a byte stream of TBD frames, in both directions.
///
/// It copes with whatever chunking the transport produces (frames split across reads, several
/// frames per USB packet) and resynchronises after corruption: on a bad magic, header CRC or
/// frame CRC it drops one byte and searches for the next magic. Memory stays bounded: after
/// [`TbdDecoder::next_frame`] has returned `None`, fewer than [`MAX_FRAME_LEN`] bytes remain
/// buffered, and no allocation is sized from a length field before its bytes have arrived.
#[derive(Debug, Clone)]
pub struct TbdDecoder {
    buf: Vec<u8>,
    start: usize,
    max_payload: u32,
    stats: DecoderStats,
}

impl Default for TbdDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl TbdDecoder {
    /// A decoder that accepts every valid frame (payloads up to [`MAX_PAYLOAD_LEN`]).
    pub fn new() -> Self {
        Self::with_max_payload(MAX_PAYLOAD_LEN)
    }

    /// A decoder that refuses payloads above `max_payload` bytes (clamped to
    /// [`MAX_PAYLOAD_LEN`]), for a host that knows its configured bin count and wants a
    /// corrupted length to cost less buffering, or a device decoding small commands.
    pub fn with_max_payload(max_payload: u32) -> Self {
        Self {
            buf: Vec::new(),
            start: 0,
            max_payload: max_payload.min(MAX_PAYLOAD_LEN),
            stats: DecoderStats::default(),
        }
    }

    /// Adds received bytes. Call [`TbdDecoder::next_frame`] until it returns `None` after each
    /// push, or the buffer holds everything pushed in between.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.start > 0 {
            self.buf.drain(..self.start.min(self.buf.len()));
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next frame or error, `None` when more bytes are needed. Errors do not stop the
    /// decoder: keep calling, it has already skipped past the cause.
    pub fn next_frame(&mut self) -> Option<Result<Frame, TbdError>> {
        let pending = self.buf.get(self.start..).unwrap_or(&[]);
        match scan(pending, self.max_payload) {
            Step::Wait => {
                self.compact_if_empty();
                None
            }
            Step::Skip(n, error) => {
                self.consume(n);
                self.stats.skipped_bytes += n as u64;
                self.stats.errors += 1;
                Some(Err(error))
            }
            Step::Frame(n, result) => {
                self.consume(n);
                match result {
                    Ok(_) => self.stats.frames += 1,
                    Err(_) => self.stats.errors += 1,
                }
                Some(result)
            }
        }
    }

    /// Ends the stream (link closed, or silence in the middle of a frame): drops what is
    /// buffered and reports a frame cut short. Call it after `next_frame` returned `None`.
    pub fn finish(&mut self) -> Result<(), TbdError> {
        let pending = self.buf.get(self.start..).unwrap_or(&[]);
        let have = pending.len();
        let need = match checked_header(pending, self.max_payload) {
            Some(Ok((_, total))) => total,
            _ => HEADER_LEN,
        };
        self.buf.clear();
        self.start = 0;
        if have == 0 {
            Ok(())
        } else {
            self.stats.errors += 1;
            Err(TbdError::Truncated { have, need })
        }
    }

    /// Bytes received but not yet decoded or skipped.
    pub fn buffered(&self) -> usize {
        self.buf.len().saturating_sub(self.start)
    }

    /// Running totals since the decoder was made.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    fn consume(&mut self, n: usize) {
        self.start = self.start.saturating_add(n).min(self.buf.len());
    }

    /// Releases the buffer once everything in it is used, so one huge push does not pin its
    /// memory for the rest of the session.
    fn compact_if_empty(&mut self) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        }
        if self.buf.is_empty() && self.buf.capacity() > 2 * MAX_FRAME_LEN {
            self.buf.shrink_to(MAX_FRAME_LEN);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Continuity
// ---------------------------------------------------------------------------------------------

/// A break in the pattern numbering of a run's histograms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Gap {
    /// The pattern index the host expected next.
    pub expected: u64,
    /// The index the histogram carried.
    pub got: u64,
    /// How many lost histograms the device itself reported in that frame.
    pub reported_dropped: u32,
}

impl Gap {
    /// Patterns that never arrived; `None` when the index went backwards (a repeat or a stale
    /// frame from an earlier run), which no drop explains.
    pub fn missing(&self) -> Option<u64> {
        self.got.checked_sub(self.expected)
    }

    /// Whether the device's `dropped` count accounts exactly for the missing patterns (the
    /// count saturates, so a saturated count covers any larger gap). A reported gap is lost
    /// data; an unreported one means host and device disagree about the numbering.
    pub fn is_reported(&self) -> bool {
        match self.missing() {
            Some(0) | None => false,
            Some(m) => {
                m == u64::from(self.reported_dropped)
                    || (self.reported_dropped == u32::MAX && m >= u64::from(u32::MAX))
            }
        }
    }
}

impl fmt::Display for Gap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "expected pattern {}, got {} (device reported {} dropped)",
            self.expected, self.got, self.reported_dropped
        )
    }
}

/// Checks that `histogram` is the one the host expected next. `Ok` only for the expected index
/// with no drop reported; the host then expects `pattern_index + 1`, whatever the outcome.
pub fn check_sequence(expected_pattern: u64, histogram: &Histogram) -> Result<(), Gap> {
    if histogram.pattern_index == expected_pattern && histogram.dropped == 0 {
        return Ok(());
    }
    Err(Gap {
        expected: expected_pattern,
        got: histogram.pattern_index,
        reported_dropped: histogram.dropped,
    })
}

/// Frames lost on the link between two consecutive received frames of one sender, from their
/// header sequence numbers (wrapping). 0 means none; a repeated or older number shows up as a
/// huge count, which no real link loses, so treat anything above a few thousand as a restart.
pub fn frames_missed(previous_seq: u32, seq: u32) -> u32 {
    seq.wrapping_sub(previous_seq).wrapping_sub(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    // ---- helpers ------------------------------------------------------------------------------

    /// Bytes from the space-separated hex of the README's examples.
    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).expect("hex byte"))
            .collect()
    }

    /// A frame with arbitrary header fields and payload but correct CRCs, for content the
    /// encoder refuses to produce.
    fn raw_frame(version: u8, frame_type: u8, seq: u32, payload: &[u8]) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.push(version);
        out.push(frame_type);
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(&seq.to_le_bytes());
        out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        let hcrc = crc32(&out);
        out.extend_from_slice(&hcrc.to_le_bytes());
        out.extend_from_slice(payload);
        let fcrc = crc32(&out);
        out.extend_from_slice(&fcrc.to_le_bytes());
        out
    }

    fn enc(frame: &Frame) -> Vec<u8> {
        frame.encode().expect("valid frame encodes")
    }

    /// Pushes `bytes` cut at `cuts` (offsets, any order, out-of-range ones clamped) and drains
    /// after every push, checking the buffering bound each time.
    fn decode_chunked(
        dec: &mut TbdDecoder,
        bytes: &[u8],
        cuts: &[usize],
    ) -> (Vec<Frame>, Vec<TbdError>) {
        let mut points: Vec<usize> = cuts.iter().map(|&c| c.min(bytes.len())).collect();
        points.push(0);
        points.push(bytes.len());
        points.sort_unstable();
        let mut frames = Vec::new();
        let mut errors = Vec::new();
        for w in points.windows(2) {
            dec.push(&bytes[w[0]..w[1]]);
            while let Some(r) = dec.next_frame() {
                match r {
                    Ok(f) => frames.push(f),
                    Err(e) => errors.push(e),
                }
            }
            assert!(
                dec.buffered() < MAX_FRAME_LEN,
                "buffered {}",
                dec.buffered()
            );
        }
        (frames, errors)
    }

    fn decode_all(bytes: &[u8]) -> (Vec<Frame>, Vec<TbdError>) {
        decode_chunked(&mut TbdDecoder::new(), bytes, &[])
    }

    fn configure() -> Configure {
        Configure {
            bin_width_ps: 250,
            bins: 4,
            offset_ps: 1_000_000,
            clock: PatternClock::Internal,
            dwell_ns: 50_000,
        }
    }

    fn histogram() -> Histogram {
        Histogram {
            pattern_index: 7,
            bin_width_ps: 250,
            offset_ps: 1_000_000,
            flags: HistogramFlags::SATURATED,
            dropped: 0,
            sync_count: 40,
            counts: vec![1, 0, 65_535, 2],
        }
    }

    // ---- CRC ------------------------------------------------------------------------------------

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    // ---- golden bytes (the README's examples, byte for byte) -------------------------------------

    fn assert_golden(frame: Frame, golden: &str) {
        let bytes = hex(golden);
        assert_eq!(enc(&frame), bytes, "{:?}", frame.message.frame_type());
        let (frames, errors) = decode_all(&bytes);
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(frames, vec![frame]);
    }

    #[test]
    fn golden_identify() {
        assert_golden(
            Frame::new(1, Message::Identify),
            "54 42 44 f1 01 01 00 00 01 00 00 00 00 00 00 00 97 6e 32 9b
             1c df 44 21",
        );
    }

    #[test]
    fn golden_configure() {
        assert_golden(
            Frame::new(2, Message::Configure(configure())),
            "54 42 44 f1 01 02 00 00 02 00 00 00 18 00 00 00 05 70 f2 19
             fa 00 00 00 04 00 00 00 40 42 0f 00 00 00 00 00 50 c3 00 00 02 00 00 00
             22 d4 3e 37",
        );
    }

    #[test]
    fn golden_start() {
        assert_golden(
            Frame::new(
                3,
                Message::Start(Start {
                    first_pattern: 0,
                    pattern_count: 2,
                }),
            ),
            "54 42 44 f1 01 03 00 00 03 00 00 00 10 00 00 00 b4 87 62 d1
             00 00 00 00 00 00 00 00 02 00 00 00 00 00 00 00
             f0 9c f0 4d",
        );
    }

    #[test]
    fn golden_stop() {
        assert_golden(
            Frame::new(4, Message::Stop),
            "54 42 44 f1 01 04 00 00 04 00 00 00 00 00 00 00 b1 cc 85 a2
             1c df 44 21",
        );
    }

    #[test]
    fn golden_open() {
        assert_golden(
            Frame::new(5, Message::Open(PatternCommand { pattern: 7 })),
            "54 42 44 f1 01 05 00 00 05 00 00 00 08 00 00 00 00 3b 15 6a
             07 00 00 00 00 00 00 00
             76 cf 10 71",
        );
    }

    #[test]
    fn golden_close() {
        assert_golden(
            Frame::new(6, Message::Close(PatternCommand { pattern: 7 })),
            "54 42 44 f1 01 06 00 00 06 00 00 00 08 00 00 00 e2 5a 78 7d
             07 00 00 00 00 00 00 00
             76 cf 10 71",
        );
    }

    #[test]
    fn golden_ack() {
        assert_golden(
            Frame::new(
                0,
                Message::Ack(Ack {
                    command_seq: 2,
                    command: 0x02,
                }),
            ),
            "54 42 44 f1 01 81 00 00 00 00 00 00 08 00 00 00 79 73 cd e5
             02 00 00 00 02 00 00 00
             99 09 f9 93",
        );
    }

    #[test]
    fn golden_nack() {
        assert_golden(
            Frame::new(
                1,
                Message::Nack(Nack {
                    command_seq: 3,
                    command: 0x03,
                    code: NackCode::NotConfigured,
                    detail: 0,
                }),
            ),
            "54 42 44 f1 01 82 00 00 01 00 00 00 0c 00 00 00 b1 82 e7 3f
             03 00 00 00 03 05 00 00 00 00 00 00
             e1 b1 92 47",
        );
    }

    #[test]
    fn golden_identity() {
        assert_golden(
            Frame::new(
                2,
                Message::Identity(Identity {
                    max_bins: 4096,
                    min_bin_width_ps: 25,
                    max_bin_width_ps: 1_000_000,
                    firmware: FirmwareVersion {
                        major: 1,
                        minor: 2,
                        patch: 3,
                    },
                    vendor: "r3d".into(),
                    model: "TBD-E".into(),
                    serial: "0001".into(),
                }),
            ),
            "54 42 44 f1 01 83 00 00 02 00 00 00 1f 00 00 00 e3 a2 4a 32
             00 10 00 00 19 00 00 00 40 42 0f 00 01 02 03 00
             03 72 33 64 05 54 42 44 2d 45 04 30 30 30 31
             f7 29 24 ee",
        );
    }

    #[test]
    fn golden_histogram() {
        assert_golden(
            Frame::new(3, Message::Histogram(histogram())),
            "54 42 44 f1 01 84 00 00 03 00 00 00 38 00 00 00 79 20 3e ea
             07 00 00 00 00 00 00 00 fa 00 00 00 04 00 00 00 40 42 0f 00 00 00 00 00
             02 00 00 00 00 00 00 00 28 00 00 00 00 00 00 00
             01 00 00 00 00 00 00 00 ff ff 00 00 02 00 00 00
             76 99 ca 81",
        );
    }

    #[test]
    fn golden_status() {
        assert_golden(
            Frame::new(
                4,
                Message::Status(Status {
                    state: DeviceState::Running,
                    reason: StatusReason::Heartbeat,
                    fault: FaultCode::None,
                    buffered: 1,
                    next_pattern: 8,
                    dropped_total: 0,
                }),
            ),
            "54 42 44 f1 01 85 00 00 04 00 00 00 18 00 00 00 9e 59 47 81
             02 00 00 00 01 00 00 00 08 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00
             ef 1f 3f 4f",
        );
    }

    // ---- strategies ---------------------------------------------------------------------------

    fn arb_configure() -> impl Strategy<Value = Configure> {
        let clock = prop_oneof![
            (Just(PatternClock::Internal), 1..=u32::MAX),
            (
                prop_oneof![
                    Just(PatternClock::ExternalRising),
                    Just(PatternClock::ExternalFalling),
                    Just(PatternClock::Host)
                ],
                Just(0u32)
            ),
        ];
        (1..=u32::MAX, 1..=MAX_BINS, any::<u64>(), clock).prop_map(
            |(bin_width_ps, bins, offset_ps, (clock, dwell_ns))| Configure {
                bin_width_ps,
                bins,
                offset_ps,
                clock,
                dwell_ns,
            },
        )
    }

    fn arb_start() -> impl Strategy<Value = Start> {
        (any::<u64>(), any::<u64>()).prop_map(|(first_pattern, c)| Start {
            first_pattern,
            pattern_count: c.min(u64::MAX - first_pattern),
        })
    }

    fn arb_pattern() -> impl Strategy<Value = PatternCommand> {
        any::<u64>().prop_map(|pattern| PatternCommand { pattern })
    }

    fn arb_ack() -> impl Strategy<Value = Ack> {
        (any::<u32>(), any::<u8>()).prop_map(|(command_seq, command)| Ack {
            command_seq,
            command,
        })
    }

    fn arb_nack() -> impl Strategy<Value = Nack> {
        (any::<u32>(), any::<u8>(), 1..=u8::MAX, any::<u32>()).prop_map(
            |(command_seq, command, code, detail)| Nack {
                command_seq,
                command,
                code: NackCode::from_code(code).expect("non-zero code"),
                detail,
            },
        )
    }

    fn arb_identity() -> impl Strategy<Value = Identity> {
        (
            1..=MAX_BINS,
            1..=u32::MAX,
            any::<u32>(),
            any::<(u8, u8, u16)>(),
            "\\PC{0,16}",
            "\\PC{0,16}",
            "\\PC{0,16}",
        )
            .prop_map(
                |(max_bins, min_bw, extra, (major, minor, patch), vendor, model, serial)| {
                    Identity {
                        max_bins,
                        min_bin_width_ps: min_bw,
                        max_bin_width_ps: min_bw.saturating_add(extra),
                        firmware: FirmwareVersion {
                            major,
                            minor,
                            patch,
                        },
                        vendor,
                        model,
                        serial,
                    }
                },
            )
    }

    fn arb_histogram() -> impl Strategy<Value = Histogram> {
        (
            any::<u64>(),
            1..=u32::MAX,
            any::<u64>(),
            any::<u32>(),
            prop_oneof![Just(0u32), any::<u32>()],
            any::<u32>(),
            prop::collection::vec(any::<u32>(), 1..48),
        )
            .prop_map(
                |(pattern_index, bin_width_ps, offset_ps, bits, dropped, sync_count, counts)| {
                    let mut flags = HistogramFlags::from_bits(bits);
                    flags.set(HistogramFlags::DROPPED, dropped > 0);
                    Histogram {
                        pattern_index,
                        bin_width_ps,
                        offset_ps,
                        flags,
                        dropped,
                        sync_count,
                        counts,
                    }
                },
            )
    }

    fn arb_status() -> impl Strategy<Value = Status> {
        (
            0u8..4,
            any::<u8>(),
            1..=u8::MAX,
            any::<u32>(),
            any::<u64>(),
            any::<u64>(),
        )
            .prop_map(
                |(state, reason, fault, buffered, next_pattern, dropped_total)| {
                    let state = DeviceState::from_code(state).expect("state code");
                    Status {
                        state,
                        reason: StatusReason::from_code(reason),
                        fault: if state == DeviceState::Fault {
                            FaultCode::from_code(fault)
                        } else {
                            FaultCode::None
                        },
                        buffered,
                        next_pattern,
                        dropped_total,
                    }
                },
            )
    }

    fn arb_message() -> impl Strategy<Value = Message> {
        prop_oneof![
            Just(Message::Identify),
            arb_configure().prop_map(Message::Configure),
            arb_start().prop_map(Message::Start),
            Just(Message::Stop),
            arb_pattern().prop_map(Message::Open),
            arb_pattern().prop_map(Message::Close),
            arb_ack().prop_map(Message::Ack),
            arb_nack().prop_map(Message::Nack),
            arb_identity().prop_map(Message::Identity),
            arb_histogram().prop_map(Message::Histogram),
            arb_status().prop_map(Message::Status),
        ]
    }

    fn arb_frame() -> impl Strategy<Value = Frame> {
        (any::<u32>(), arb_message()).prop_map(|(seq, message)| Frame { seq, message })
    }

    /// Encodes, cuts at random points, decodes, and demands exactly the frame back.
    fn round_trip(frame: Frame, cuts: &[usize]) -> Result<(), TestCaseError> {
        let bytes = enc(&frame);
        let mut dec = TbdDecoder::new();
        let (frames, errors) = decode_chunked(&mut dec, &bytes, cuts);
        prop_assert!(errors.is_empty(), "{:?}", errors);
        prop_assert_eq!(frames, vec![frame]);
        prop_assert_eq!(dec.buffered(), 0);
        Ok(())
    }

    fn cuts() -> impl Strategy<Value = Vec<usize>> {
        prop::collection::vec(0usize..400, 0..8)
    }

    // ---- round trips, one per frame type --------------------------------------------------------

    proptest! {
        #[test]
        fn round_trip_identify(seq in any::<u32>(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Identify), &c)?;
        }

        #[test]
        fn round_trip_configure(seq in any::<u32>(), m in arb_configure(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Configure(m)), &c)?;
        }

        #[test]
        fn round_trip_start(seq in any::<u32>(), m in arb_start(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Start(m)), &c)?;
        }

        #[test]
        fn round_trip_stop(seq in any::<u32>(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Stop), &c)?;
        }

        #[test]
        fn round_trip_open(seq in any::<u32>(), m in arb_pattern(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Open(m)), &c)?;
        }

        #[test]
        fn round_trip_close(seq in any::<u32>(), m in arb_pattern(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Close(m)), &c)?;
        }

        #[test]
        fn round_trip_ack(seq in any::<u32>(), m in arb_ack(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Ack(m)), &c)?;
        }

        #[test]
        fn round_trip_nack(seq in any::<u32>(), m in arb_nack(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Nack(m)), &c)?;
        }

        #[test]
        fn round_trip_identity(seq in any::<u32>(), m in arb_identity(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Identity(m)), &c)?;
        }

        #[test]
        fn round_trip_histogram(seq in any::<u32>(), m in arb_histogram(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Histogram(m)), &c)?;
        }

        #[test]
        fn round_trip_status(seq in any::<u32>(), m in arb_status(), c in cuts()) {
            round_trip(Frame::new(seq, Message::Status(m)), &c)?;
        }

        /// Many frames back to back, cut anywhere (serial reads) or every 512 bytes (USB bulk).
        #[test]
        fn many_frames_any_chunking(
            frames in prop::collection::vec(arb_frame(), 1..24),
            cuts in prop::collection::vec(0usize..4000, 0..40),
            packet in prop_oneof![Just(512usize), 1usize..700],
        ) {
            let mut bytes = Vec::new();
            for f in &frames {
                f.encode_into(&mut bytes).expect("valid frame encodes");
            }
            let (got, errors) = decode_all_cuts(&bytes, &cuts);
            prop_assert!(errors.is_empty(), "{:?}", errors);
            prop_assert_eq!(&got, &frames);
            let fixed: Vec<usize> = (packet..bytes.len()).step_by(packet).collect();
            let (got, errors) = decode_all_cuts(&bytes, &fixed);
            prop_assert!(errors.is_empty(), "{:?}", errors);
            prop_assert_eq!(&got, &frames);
        }

        /// CRC-32 catches every single-bit error; the decoder then finds the frame after it.
        #[test]
        fn any_single_bit_flip_is_detected_and_resynchronised(
            before in arb_frame(),
            hit in arb_frame(),
            after in arb_frame(),
            bit in any::<prop::sample::Index>(),
            cuts in cuts(),
        ) {
            let a = enc(&before);
            let mut b = enc(&hit);
            let c = enc(&after);
            let bit = bit.index(b.len() * 8);
            b[bit / 8] ^= 1 << (bit % 8);
            let bytes = [a, b, c].concat();
            let (got, errors) = decode_all_cuts(&bytes, &cuts);
            prop_assert_eq!(got, vec![before, after]);
            prop_assert!(!errors.is_empty());
        }

        /// Line noise before the first frame is skipped and reported, the frame still decodes.
        #[test]
        fn garbage_prefix_is_skipped(
            garbage in prop::collection::vec(any::<u8>(), 1..300),
            frame in arb_frame(),
            cuts in cuts(),
        ) {
            let bytes = [garbage, enc(&frame)].concat();
            let (got, errors) = decode_all_cuts(&bytes, &cuts);
            prop_assert_eq!(got, vec![frame]);
            prop_assert!(errors.iter().any(|e| e.kind() == "bad-magic"));
        }

        /// A frame cut short at the end of the stream is held, not reported, until it completes.
        #[test]
        fn truncated_frame_stays_pending(frame in arb_frame(), keep in any::<prop::sample::Index>()) {
            let bytes = enc(&frame);
            let keep = keep.index(bytes.len());
            let mut dec = TbdDecoder::new();
            dec.push(&bytes[..keep]);
            prop_assert!(dec.next_frame().is_none());
            prop_assert_eq!(dec.buffered(), keep);
            dec.push(&bytes[keep..]);
            prop_assert_eq!(dec.next_frame(), Some(Ok(frame)));
            prop_assert!(dec.next_frame().is_none());
        }

        /// Arbitrary bytes never panic and never make the decoder hold a frame's worth of bytes
        /// after draining, however they are chunked.
        #[test]
        fn arbitrary_bytes_never_panic(
            bytes in prop::collection::vec(any::<u8>(), 0..2000),
            cuts in prop::collection::vec(0usize..2000, 0..20),
            small_cap in any::<bool>(),
        ) {
            let mut dec = if small_cap { TbdDecoder::with_max_payload(64) } else { TbdDecoder::new() };
            let (_, _) = decode_chunked(&mut dec, &bytes, &cuts);
            prop_assert!(dec.buffered() <= bytes.len());
            prop_assert!(dec.buf.capacity() <= 2 * bytes.len() + 16);
            let _ = dec.finish();
            prop_assert_eq!(dec.buffered(), 0);
        }

        /// Headers with good CRCs but arbitrary fields (any length up to u32::MAX) and a random
        /// tail: the length field never drives an allocation, only received bytes do.
        #[test]
        fn forged_headers_never_allocate_from_their_length(
            version in any::<u8>(),
            frame_type in any::<u8>(),
            seq in any::<u32>(),
            len in prop_oneof![0u32..600, any::<u32>()],
            tail in prop::collection::vec(any::<u8>(), 0..600),
            cuts in cuts(),
        ) {
            let mut bytes = MAGIC.to_vec();
            bytes.extend_from_slice(&[version, frame_type, 0, 0]);
            bytes.extend_from_slice(&seq.to_le_bytes());
            bytes.extend_from_slice(&len.to_le_bytes());
            let crc = crc32(&bytes);
            bytes.extend_from_slice(&crc.to_le_bytes());
            bytes.extend_from_slice(&tail);
            let mut dec = TbdDecoder::new();
            let (_, errors) = decode_chunked(&mut dec, &bytes, &cuts);
            prop_assert!(dec.buf.capacity() <= 2 * bytes.len() + 16);
            if len > MAX_PAYLOAD_LEN {
                prop_assert_eq!(&errors[0], &TbdError::TooLarge { len, max: MAX_PAYLOAD_LEN });
            }
        }

        /// Valid streams with random bytes overwritten: the decoder never panics, only returns
        /// frames that re-encode, and keeps decoding frames that were not touched.
        #[test]
        fn mutated_streams_never_panic(
            frames in prop::collection::vec(arb_frame(), 1..8),
            edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
            cuts in cuts(),
        ) {
            let mut bytes = Vec::new();
            for f in &frames {
                f.encode_into(&mut bytes).expect("valid frame encodes");
            }
            for (at, v) in &edits {
                let i = at.index(bytes.len());
                bytes[i] = *v;
            }
            let (got, _) = decode_all_cuts(&bytes, &cuts);
            for f in got {
                prop_assert!(f.encode().is_ok());
            }
        }
    }

    fn decode_all_cuts(bytes: &[u8], cuts: &[usize]) -> (Vec<Frame>, Vec<TbdError>) {
        decode_chunked(&mut TbdDecoder::new(), bytes, cuts)
    }

    // ---- corruption, resync and limits ----------------------------------------------------------

    #[test]
    fn every_bit_of_a_configure_frame_is_protected() {
        let hit = enc(&Frame::new(2, Message::Configure(configure())));
        let next = Frame::new(3, Message::Stop);
        for bit in 0..hit.len() * 8 {
            let mut bad = hit.clone();
            bad[bit / 8] ^= 1 << (bit % 8);
            let bytes = [bad, enc(&next)].concat();
            let (got, errors) = decode_all(&bytes);
            assert_eq!(got, vec![next.clone()], "bit {bit}");
            assert!(!errors.is_empty(), "bit {bit}");
        }
    }

    #[test]
    fn a_bad_header_crc_is_a_crc_error_and_skips_one_byte() {
        let mut bytes = enc(&Frame::new(1, Message::Identify));
        bytes[8] ^= 0x01; // seq
        let mut dec = TbdDecoder::new();
        dec.push(&bytes);
        let first = dec.next_frame().expect("an error").expect_err("corrupt");
        assert_eq!(first.kind(), "crc");
        assert!(matches!(first, TbdError::HeaderCrc { .. }));
        assert_eq!(dec.buffered(), bytes.len() - 1);
        assert_eq!(
            dec.next_frame().expect("an error").expect_err("garbage"),
            TbdError::BadMagic {
                skipped: bytes.len() - 1
            }
        );
        assert!(dec.next_frame().is_none());
        assert_eq!(dec.stats().skipped_bytes, bytes.len() as u64);
    }

    #[test]
    fn a_bad_frame_crc_names_the_frame() {
        let mut bytes = enc(&Frame::new(9, Message::Histogram(histogram())));
        let last = bytes.len() - 5;
        bytes[last] ^= 0x80;
        let (got, errors) = decode_all(&bytes);
        assert!(got.is_empty());
        assert!(matches!(
            errors[0],
            TbdError::FrameCrc {
                frame_type: 0x84,
                seq: 9,
                ..
            }
        ));
    }

    #[test]
    fn a_split_magic_is_kept_until_it_completes() {
        let bytes = enc(&Frame::new(1, Message::Stop));
        let mut dec = TbdDecoder::new();
        dec.push(b"xx");
        assert_eq!(
            dec.next_frame(),
            Some(Err(TbdError::BadMagic { skipped: 2 }))
        );
        dec.push(&bytes[..3]);
        assert!(dec.next_frame().is_none());
        assert_eq!(dec.buffered(), 3);
        dec.push(&bytes[3..]);
        assert_eq!(dec.next_frame(), Some(Ok(Frame::new(1, Message::Stop))));
    }

    #[test]
    fn finish_reports_a_cut_frame() {
        let bytes = enc(&Frame::new(3, Message::Histogram(histogram())));
        let mut dec = TbdDecoder::new();
        dec.push(&bytes[..30]);
        assert!(dec.next_frame().is_none());
        assert_eq!(
            dec.finish(),
            Err(TbdError::Truncated {
                have: 30,
                need: bytes.len()
            })
        );
        assert_eq!(dec.buffered(), 0);
        dec.push(&bytes[..5]);
        assert!(dec.next_frame().is_none());
        let e = dec.finish().expect_err("cut header");
        assert_eq!(e, TbdError::Truncated { have: 5, need: 20 });
        assert_eq!(e.kind(), "truncated");
        assert_eq!(dec.finish(), Ok(()));
    }

    #[test]
    fn an_oversized_length_is_refused_before_its_bytes_arrive() {
        // A header announcing 1 MiB: refused from its 20 bytes alone, then the stream resyncs.
        let mut header = MAGIC.to_vec();
        header.extend_from_slice(&[VERSION, 0x84, 0, 0]);
        header.extend_from_slice(&7u32.to_le_bytes());
        header.extend_from_slice(&(1u32 << 20).to_le_bytes());
        let crc = crc32(&header);
        header.extend_from_slice(&crc.to_le_bytes());
        let good = Frame::new(8, Message::Stop);
        let bytes = [header, enc(&good)].concat();
        let (got, errors) = decode_all(&bytes);
        assert_eq!(got, vec![good]);
        assert_eq!(errors[0].kind(), "too-large");
    }

    #[test]
    fn a_lower_cap_refuses_big_histograms() {
        let h = Frame::new(1, Message::Histogram(histogram()));
        let mut dec = TbdDecoder::with_max_payload(40);
        let (got, errors) = decode_chunked(&mut dec, &enc(&h), &[]);
        assert!(got.is_empty());
        assert_eq!(errors[0], TbdError::TooLarge { len: 56, max: 40 });
        let mut dec = TbdDecoder::with_max_payload(56);
        let (got, _) = decode_chunked(&mut dec, &enc(&h), &[]);
        assert_eq!(got, vec![h]);
    }

    #[test]
    fn the_largest_histogram_round_trips_over_usb_packets() {
        let mut h = histogram();
        h.counts = (0..MAX_BINS)
            .map(|i| i.wrapping_mul(2_654_435_761))
            .collect();
        let frame = Frame::new(77, Message::Histogram(h.clone()));
        let bytes = enc(&frame);
        assert_eq!(bytes.len(), MAX_FRAME_LEN);
        let cuts: Vec<usize> = (512..bytes.len()).step_by(512).collect();
        let (got, errors) = decode_all_cuts(&bytes, &cuts);
        assert!(errors.is_empty());
        assert_eq!(got, vec![frame]);
        h.counts.push(0);
        let e = Frame::new(78, Message::Histogram(h))
            .encode()
            .expect_err("one bin too many");
        assert_eq!(e.kind(), "invalid-field");
    }

    #[test]
    fn a_huge_push_does_not_pin_memory() {
        let mut dec = TbdDecoder::new();
        dec.push(&vec![0u8; 3 * MAX_FRAME_LEN]);
        while dec.next_frame().is_some() {}
        assert_eq!(dec.buffered(), 0);
        assert!(dec.buf.capacity() <= MAX_FRAME_LEN);
    }

    // ---- content rules -------------------------------------------------------------------------

    #[test]
    fn configure_rules_hold_on_both_ends() {
        let cases = [
            (
                Configure {
                    bins: 0,
                    ..configure()
                },
                "bins",
            ),
            (
                Configure {
                    bins: MAX_BINS + 1,
                    ..configure()
                },
                "bins",
            ),
            (
                Configure {
                    bin_width_ps: 0,
                    ..configure()
                },
                "bin_width_ps",
            ),
            (
                Configure {
                    dwell_ns: 0,
                    ..configure()
                },
                "dwell_ns",
            ),
            (
                Configure {
                    clock: PatternClock::ExternalRising,
                    ..configure()
                },
                "dwell_ns",
            ),
        ];
        for (c, field) in cases {
            let e = Frame::new(5, Message::Configure(c))
                .encode()
                .expect_err("refused");
            assert!(
                matches!(e, TbdError::InvalidField { field: f, .. } if f == field),
                "{e}"
            );
            // The same content with good CRCs is refused by the decoder, and the stream goes on.
            let mut payload = Vec::new();
            put_payload(&mut payload, &Message::Configure(c));
            let bytes = [
                raw_frame(VERSION, 0x02, 5, &payload),
                enc(&Frame::new(6, Message::Stop)),
            ]
            .concat();
            let (got, errors) = decode_all(&bytes);
            assert_eq!(got, vec![Frame::new(6, Message::Stop)]);
            assert_eq!(errors.len(), 1);
            assert!(
                matches!(errors[0], TbdError::InvalidField { field: f, seq: 5, frame_type: 0x02, .. } if f == field)
            );
            assert_eq!(
                errors[0].nack_reply(),
                Some(Nack {
                    command_seq: 5,
                    command: 0x02,
                    code: NackCode::Malformed,
                    detail: 0
                })
            );
        }
        let mut payload = Vec::new();
        put_payload(&mut payload, &Message::Configure(configure()));
        payload[20] = 9; // unknown clock
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x02, 1, &payload));
        assert!(matches!(
            errors[0],
            TbdError::InvalidField { field: "clock", .. }
        ));
    }

    #[test]
    fn histogram_counts_must_match_the_bin_count() {
        let mut payload = Vec::new();
        put_payload(&mut payload, &Message::Histogram(histogram()));
        payload[12] = 5; // bins = 5, but 4 counts follow
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x84, 1, &payload));
        assert!(matches!(
            errors[0],
            TbdError::InvalidField {
                field: "counts",
                ..
            }
        ));
        payload[12] = 0;
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x84, 1, &payload));
        assert!(matches!(
            errors[0],
            TbdError::InvalidField { field: "bins", .. }
        ));
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x84, 1, &payload[..39]));
        assert!(matches!(
            errors[0],
            TbdError::InvalidField {
                field: "payload_len",
                ..
            }
        ));
    }

    #[test]
    fn the_dropped_flag_and_count_agree() {
        let mut h = histogram();
        h.dropped = 3;
        let e = Frame::new(1, Message::Histogram(h.clone()))
            .encode()
            .expect_err("no flag");
        assert!(matches!(
            e,
            TbdError::InvalidField {
                field: "dropped",
                ..
            }
        ));
        h.flags.set(HistogramFlags::DROPPED, true);
        let f = Frame::new(1, Message::Histogram(h.clone()));
        assert_eq!(decode_all(&enc(&f)).0, vec![f]);
        h.dropped = 0;
        assert!(Frame::new(1, Message::Histogram(h)).encode().is_err());
    }

    #[test]
    fn unknown_flag_bits_are_kept() {
        let mut h = histogram();
        h.flags = HistogramFlags::from_bits(0x8000_0001);
        let f = Frame::new(1, Message::Histogram(h));
        let got = decode_all(&enc(&f)).0;
        let Message::Histogram(back) = &got[0].message else {
            panic!("not a histogram");
        };
        assert!(back.flags.contains(HistogramFlags::OVERFLOW));
        assert_eq!(back.flags.bits(), 0x8000_0001);
    }

    #[test]
    fn identity_strings_are_bounded_and_utf8() {
        let id = Identity {
            max_bins: 16,
            min_bin_width_ps: 10,
            max_bin_width_ps: 10,
            firmware: FirmwareVersion::default(),
            vendor: "x".repeat(65),
            model: String::new(),
            serial: String::new(),
        };
        let e = Frame::new(1, Message::Identity(id.clone()))
            .encode()
            .expect_err("too long");
        assert!(matches!(
            e,
            TbdError::InvalidField {
                field: "vendor",
                ..
            }
        ));
        let ok = Identity {
            vendor: "é".repeat(32),
            ..id
        };
        let f = Frame::new(1, Message::Identity(ok.clone()));
        assert_eq!(decode_all(&enc(&f)).0, vec![f]);
        let mut payload = Vec::new();
        put_payload(&mut payload, &Message::Identity(ok));
        payload[17] = 0xFF; // first byte of the vendor string
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x83, 1, &payload));
        assert!(matches!(
            errors[0],
            TbdError::InvalidField {
                field: "vendor",
                problem: "is not UTF-8",
                ..
            }
        ));
        payload.push(0);
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x83, 1, &payload));
        assert!(matches!(errors[0], TbdError::InvalidField { .. }));
    }

    #[test]
    fn status_fault_code_matches_the_state() {
        let s = Status {
            state: DeviceState::Fault,
            reason: StatusReason::Fault,
            fault: FaultCode::None,
            buffered: 0,
            next_pattern: 0,
            dropped_total: 0,
        };
        assert!(Frame::new(1, Message::Status(s)).encode().is_err());
        let s = Status {
            fault: FaultCode::SyncLost,
            ..s
        };
        assert!(Frame::new(1, Message::Status(s)).encode().is_ok());
        let s = Status {
            state: DeviceState::Running,
            ..s
        };
        assert!(Frame::new(1, Message::Status(s)).encode().is_err());
    }

    #[test]
    fn other_codes_must_be_unknown_ones() {
        let n = Nack {
            command_seq: 1,
            command: 2,
            code: NackCode::Other(4),
            detail: 0,
        };
        assert!(Frame::new(1, Message::Nack(n)).encode().is_err());
        let n = Nack {
            code: NackCode::Other(200),
            ..n
        };
        let f = Frame::new(1, Message::Nack(n));
        assert_eq!(decode_all(&enc(&f)).0, vec![f]);
        assert_eq!(NackCode::from_code(0), None);
        let mut payload = Vec::new();
        put_payload(&mut payload, &Message::Nack(n));
        payload[5] = 0;
        let (_, errors) = decode_all(&raw_frame(VERSION, 0x82, 1, &payload));
        assert!(matches!(
            errors[0],
            TbdError::InvalidField { field: "code", .. }
        ));
    }

    #[test]
    fn reserved_bytes_are_ignored_on_receipt() {
        let mut bytes = Vec::new();
        let mut payload = Vec::new();
        put_payload(&mut payload, &Message::Configure(configure()));
        payload[21..24].copy_from_slice(&[1, 2, 3]);
        bytes.extend(raw_frame(VERSION, 0x02, 4, &payload));
        let mut frame = raw_frame(VERSION, 0x04, 5, &[]);
        frame[6] = 0xAA; // header reserved bytes: rebuild the CRCs around them
        let hcrc = crc32(&frame[..16]);
        frame[16..20].copy_from_slice(&hcrc.to_le_bytes());
        let fcrc = crc32(&frame[..20]);
        frame[20..24].copy_from_slice(&fcrc.to_le_bytes());
        bytes.extend(frame);
        let (got, errors) = decode_all(&bytes);
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(
            got,
            vec![
                Frame::new(4, Message::Configure(configure())),
                Frame::new(5, Message::Stop)
            ]
        );
    }

    #[test]
    fn unknown_types_and_versions_are_skipped_whole() {
        let next = Frame::new(9, Message::Stop);
        let bytes = [
            raw_frame(VERSION, 0x07, 3, &[1, 2, 3, 4, 5]),
            // A version-2 frame whose payload holds a whole valid v1 frame: skipping it whole
            // must not decode the embedded one.
            raw_frame(2, 0x84, 4, &enc(&Frame::new(100, Message::Identify))),
            enc(&next),
        ]
        .concat();
        let (got, errors) = decode_all(&bytes);
        assert_eq!(got, vec![next]);
        assert_eq!(
            errors,
            vec![
                TbdError::UnknownFrameType {
                    frame_type: 0x07,
                    seq: 3
                },
                TbdError::UnsupportedVersion {
                    version: 2,
                    frame_type: 0x84,
                    seq: 4
                },
            ]
        );
        assert_eq!(errors[0].kind(), "unknown-type");
        assert_eq!(errors[1].kind(), "unsupported-version");
        assert_eq!(
            errors[0].nack_reply().map(|n| n.code),
            Some(NackCode::UnknownCommand)
        );
        assert_eq!(
            errors[1].nack_reply(),
            Some(Nack {
                command_seq: 4,
                command: 0x84,
                code: NackCode::UnsupportedVersion,
                detail: 1
            })
        );
        assert_eq!(TbdError::BadMagic { skipped: 1 }.nack_reply(), None);
    }

    #[test]
    fn wrong_payload_lengths_are_refused() {
        for (ft, len) in [
            (0x01u8, 1usize),
            (0x02, 23),
            (0x03, 17),
            (0x04, 4),
            (0x05, 7),
            (0x81, 9),
            (0x82, 11),
            (0x85, 25),
        ] {
            let (_, errors) = decode_all(&raw_frame(VERSION, ft, 1, &vec![0; len]));
            assert!(
                matches!(
                    errors[0],
                    TbdError::InvalidField {
                        field: "payload_len",
                        ..
                    }
                ),
                "type {ft:#04x}: {:?}",
                errors
            );
        }
    }

    // ---- replies, sequence numbers and continuity -----------------------------------------------

    #[test]
    fn replies_map_to_results() {
        let ack = Message::Ack(Ack {
            command_seq: 4,
            command: 0x03,
        });
        assert_eq!(ack.reply_to(4), Some(Ok(())));
        assert_eq!(ack.reply_to(5), None);
        let nack = Message::Nack(Nack {
            command_seq: 4,
            command: 0x03,
            code: NackCode::Busy,
            detail: 0,
        });
        let e = nack.reply_to(4).expect("a reply").expect_err("refused");
        assert_eq!(e.kind(), "nack-busy");
        assert!(e.to_string().contains("nack-busy"));
        assert_eq!(Message::Histogram(histogram()).reply_to(4), None);
        for code in 1..=u8::MAX {
            let c = NackCode::from_code(code).expect("non-zero");
            assert_eq!(c.code(), code);
            assert!(c.kind().starts_with("nack-"));
        }
    }

    #[test]
    fn the_encoder_numbers_frames() {
        let mut e = TbdEncoder::starting_at(u32::MAX);
        let (s0, b0) = e.encode(&Message::Identify).expect("encodes");
        assert_eq!(s0, u32::MAX);
        let bad = Message::Configure(Configure {
            bins: 0,
            ..configure()
        });
        assert!(e.encode(&bad).is_err());
        let mut out = b0.clone();
        let s1 = e.encode_into(&Message::Stop, &mut out).expect("encodes");
        assert_eq!(s1, 0);
        assert_eq!(e.next_seq(), 1);
        let (got, _) = decode_all(&out);
        assert_eq!(
            got.iter().map(|f| f.seq).collect::<Vec<_>>(),
            vec![u32::MAX, 0]
        );
        assert_eq!(frames_missed(got[0].seq, got[1].seq), 0);
        assert_eq!(frames_missed(10, 13), 2);
        assert_eq!(TbdEncoder::new().next_seq(), 0);
    }

    #[test]
    fn encode_into_leaves_the_buffer_alone_on_error() {
        let mut out = vec![1, 2, 3];
        let bad = Frame::new(
            1,
            Message::Configure(Configure {
                bins: 0,
                ..configure()
            }),
        );
        assert!(bad.encode_into(&mut out).is_err());
        assert_eq!(out, vec![1, 2, 3]);
        let n = Frame::new(1, Message::Stop)
            .encode_into(&mut out)
            .expect("encodes");
        assert_eq!(n, 24);
        assert_eq!(out.len(), 27);
    }

    #[test]
    fn sequence_checks_tell_reported_from_unexplained_gaps() {
        let mut h = histogram();
        assert_eq!(check_sequence(7, &h), Ok(()));
        let gap = check_sequence(5, &h).expect_err("two missing");
        assert_eq!(gap.missing(), Some(2));
        assert!(!gap.is_reported());
        h.dropped = 2;
        h.flags.set(HistogramFlags::DROPPED, true);
        let gap = check_sequence(5, &h).expect_err("two dropped");
        assert!(gap.is_reported());
        let gap = check_sequence(7, &h).expect_err("drop without a gap");
        assert_eq!(gap.missing(), Some(0));
        assert!(!gap.is_reported());
        h.dropped = 0;
        let gap = check_sequence(9, &h).expect_err("went backwards");
        assert_eq!(gap.missing(), None);
        assert!(!gap.is_reported());
        assert!(gap.to_string().contains("expected pattern 9"));
        h.pattern_index = u64::MAX;
        h.dropped = u32::MAX;
        assert!(check_sequence(0, &h).expect_err("huge").is_reported());
    }

    #[test]
    fn frame_types_know_their_direction() {
        for code in 0..=u8::MAX {
            if let Some(t) = FrameType::from_code(code) {
                assert_eq!(t.code(), code);
                assert_eq!(t.from_device(), code >= 0x80);
            }
        }
        assert_eq!(MAX_FRAME_LEN, 262_208);
    }

    #[test]
    fn stats_count_frames_errors_and_skips() {
        let bytes = [b"noise".to_vec(), enc(&Frame::new(1, Message::Stop))].concat();
        let mut dec = TbdDecoder::default();
        decode_chunked(&mut dec, &bytes, &[2]);
        assert_eq!(
            dec.stats(),
            DecoderStats {
                frames: 1,
                errors: 2,
                skipped_bytes: 5
            }
        );
    }
}
