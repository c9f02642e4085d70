//! PicoQuant PTU files (TTTR mode): the tagged header, the 32-bit event records of every
//! PicoQuant record family, summary statistics and per-pattern micro-time histograms.
//!
//! The rig reads photon arrival times from a PicoQuant TCSPC board. The board (or SymPhoTime)
//! stores them as PTU: a 16-byte preamble, a list of typed tags ending with `Header_End`, then a
//! stream of little-endian 32-bit records. Records carry only a short time field; longer times
//! are rebuilt by adding up "overflow" records, whose meaning differs between record types.
//! DMD pattern changes arrive as marker records on the same time base, which is what lets
//! [`Histogrammer`] cut the stream into one decay histogram per projected pattern.
//!
//! Everything here is sans-IO: it works on byte slices and on chunks pushed by the caller, so
//! the same code serves files, pipes and TCP streams, and can be fuzzed.
//!
//! Times are integers, never seconds: T3 times count sync periods
//! (`MeasDesc_GlobalResolution`), T2 times count `MeasDesc_GlobalResolution` units, and T3 micro
//! times (`dtime`) count `MeasDesc_Resolution` bins. Accumulated times saturate at `u64::MAX`
//! instead of wrapping, which only hostile input can reach.

use std::collections::BTreeMap;

use serde::Serialize;

/// The first six bytes of a PTU file; the PicoQuant demo readers compare only these, so a file
/// whose 7th and 8th magic bytes are not NUL is still accepted.
pub const MAGIC: &[u8; 6] = b"PQTTTR";
/// The format version the encoder writes; readers accept any version string.
pub const FORMAT_VERSION: &str = "1.0.00";
/// Header bytes a parse will look at before giving up, so that a stream reader waiting for
/// `Header_End` cannot be made to buffer without bound. Real headers are a few kilobytes.
pub const MAX_HEADER_BYTES: usize = 64 << 20;
/// Tags a header may hold, for the same reason as [`MAX_HEADER_BYTES`].
pub const MAX_TAGS: usize = 1 << 16;
/// Largest histogram length accepted, so a typo in a bin count cannot exhaust memory.
pub const MAX_BINS: usize = 1 << 20;
/// Largest number of patterns a histogram run may produce; the marker count comes from the
/// input, so it must be capped.
pub const MAX_PATTERNS: usize = 10_000_000;
/// Largest `patterns x bins` product (1 GiB of `u32` counters), the real memory bound.
pub const MAX_HISTOGRAM_CELLS: usize = 1 << 28;
/// Largest record count one encoder call may produce; long gaps in single-overflow formats
/// would otherwise expand into unbounded runs of overflow records.
pub const MAX_ENCODED_RECORDS: usize = 1 << 24;

/// Name of the tag holding the record type code.
pub const TAG_RECORD_TYPE: &str = "TTResultFormat_TTTRRecType";
/// Name of the tag holding the record count the acquisition software wrote.
pub const TAG_NUMBER_OF_RECORDS: &str = "TTResult_NumberOfRecords";
/// Name of the tag holding the T2 time unit / T3 sync period, in seconds.
pub const TAG_GLOBAL_RESOLUTION: &str = "MeasDesc_GlobalResolution";
/// Name of the tag holding the T3 micro-time bin width, in seconds.
pub const TAG_RESOLUTION: &str = "MeasDesc_Resolution";
/// Name of the tag that terminates the header; records follow its value field.
pub const TAG_HEADER_END: &str = "Header_End";

const PREAMBLE_LEN: usize = 16;
const IDENT_LEN: usize = 32;
const TAG_HEAD_LEN: usize = 48;

/// Tag type codes as stored in the header, kept in one place because the encoder and the
/// parser must agree on them.
pub mod type_code {
    /// No value; used for grouping and for `Header_End`.
    pub const EMPTY8: u32 = 0xFFFF_0008;
    /// Boolean stored in 8 bytes.
    pub const BOOL8: u32 = 0x0000_0008;
    /// Signed 64-bit integer.
    pub const INT8: u32 = 0x1000_0008;
    /// 64-bit set of flags.
    pub const BITSET64: u32 = 0x1100_0008;
    /// Colour value stored in 8 bytes.
    pub const COLOR8: u32 = 0x1200_0008;
    /// IEEE 754 double.
    pub const FLOAT8: u32 = 0x2000_0008;
    /// Double holding days since 1899-12-30.
    pub const TDATETIME: u32 = 0x2100_0008;
    /// Array of doubles; the value field is the payload length in bytes.
    pub const FLOAT8_ARRAY: u32 = 0x2001_FFFF;
    /// 8-bit string with terminating NUL; the value field is the payload length.
    pub const ANSI_STRING: u32 = 0x4001_FFFF;
    /// UTF-16LE string with terminating NUL; the value field is the payload length.
    pub const WIDE_STRING: u32 = 0x4002_FFFF;
    /// Opaque bytes; the value field is the payload length.
    pub const BINARY_BLOB: u32 = 0xFFFF_FFFF;
}

/// Everything that can go wrong reading or writing PTU data. Each variant says where, so a
/// corrupted acquisition can be diagnosed from the message alone.
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum PtuError {
    /// The data does not start with `PQTTTR`, so it is not a TTTR file at all.
    #[error("not a PicoQuant TTTR file: magic {found:?}, expected \"PQTTTR\"")]
    BadMagic {
        /// The leading bytes found, lossily decoded.
        found: String,
    },
    /// The input ends inside a structure; with a stream, more bytes may fix it.
    #[error("input ends inside the structure starting at byte {offset}")]
    Truncated {
        /// Byte offset where the incomplete structure starts.
        offset: u64,
    },
    /// A tag cannot be decoded.
    #[error("bad tag at byte {offset}: {message}")]
    BadTag {
        /// Byte offset of the tag head.
        offset: u64,
        /// What is wrong with it.
        message: String,
    },
    /// A tag exists but holds a different type than its meaning requires.
    #[error("tag {name} should be {expected}")]
    TagType {
        /// Tag name.
        name: String,
        /// What was expected.
        expected: &'static str,
    },
    /// A tag needed to interpret the data is absent.
    #[error("required tag {0} is missing")]
    MissingTag(String),
    /// The record type code names no layout this module knows.
    #[error("unsupported TTTR record type 0x{0:08x}")]
    UnsupportedRecordType(u32),
    /// A size derived from input or configuration exceeds a fixed cap.
    #[error("{what} would be {requested}, above the limit of {limit}")]
    TooLarge {
        /// What was being sized.
        what: &'static str,
        /// The size asked for.
        requested: u64,
        /// The cap.
        limit: u64,
    },
    /// A caller-supplied value (configuration, event to encode) is not representable.
    #[error("invalid input: {0}")]
    InvalidInput(String),
}

impl PtuError {
    /// A stable, machine-readable error class for JSON output and exit codes.
    pub fn kind(&self) -> &'static str {
        match self {
            PtuError::BadMagic { .. } => "bad-magic",
            PtuError::Truncated { .. } => "truncated",
            PtuError::BadTag { .. } => "bad-tag",
            PtuError::TagType { .. } => "tag-type",
            PtuError::MissingTag(_) => "missing-tag",
            PtuError::UnsupportedRecordType(_) => "unsupported-record-type",
            PtuError::TooLarge { .. } => "too-large",
            PtuError::InvalidInput(_) => "invalid-input",
        }
    }
}

fn to_u64(n: usize) -> u64 {
    u64::try_from(n).unwrap_or(u64::MAX)
}

// ------------------------------------------------------------------------------------------
// Header
// ------------------------------------------------------------------------------------------

/// The value of one header tag, one variant per stored type code, so nothing in a header is
/// lost even when this crate has no use for it.
#[derive(Debug, Clone, PartialEq)]
pub enum TagValue {
    /// `Empty8`: a grouping tag without value (its 8 value bytes are ignored).
    Empty,
    /// `Bool8`.
    Bool(bool),
    /// `Int8`.
    Int(i64),
    /// `BitSet64`.
    BitSet(u64),
    /// `Color8`, kept as the raw 64-bit value because its colour encoding varies by writer.
    Color(u64),
    /// `Float8`.
    Float(f64),
    /// `TDateTime`: days since 1899-12-30, fraction = time of day.
    DateTime(f64),
    /// `Float8Array`.
    FloatArray(Vec<f64>),
    /// `AnsiString`, up to its first NUL. Bytes map one-to-one to U+0000..U+00FF (Latin-1),
    /// which never fails and matches the Windows code page writers use for ASCII and accents.
    AnsiString(String),
    /// `WideString` (UTF-16LE) up to its first NUL; invalid surrogates become U+FFFD.
    WideString(String),
    /// `BinaryBlob`, verbatim.
    Blob(Vec<u8>),
}

impl TagValue {
    /// The type code this value is stored under, so the encoder and tests can name it.
    pub fn type_code(&self) -> u32 {
        match self {
            TagValue::Empty => type_code::EMPTY8,
            TagValue::Bool(_) => type_code::BOOL8,
            TagValue::Int(_) => type_code::INT8,
            TagValue::BitSet(_) => type_code::BITSET64,
            TagValue::Color(_) => type_code::COLOR8,
            TagValue::Float(_) => type_code::FLOAT8,
            TagValue::DateTime(_) => type_code::TDATETIME,
            TagValue::FloatArray(_) => type_code::FLOAT8_ARRAY,
            TagValue::AnsiString(_) => type_code::ANSI_STRING,
            TagValue::WideString(_) => type_code::WIDE_STRING,
            TagValue::Blob(_) => type_code::BINARY_BLOB,
        }
    }

    /// The integer, if this is an `Int8`; lets callers read counts without matching.
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            TagValue::Int(v) => Some(*v),
            _ => None,
        }
    }

    /// The double, if this is a `Float8` or `TDateTime`; lets callers read physical values
    /// without matching.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            TagValue::Float(v) | TagValue::DateTime(v) => Some(*v),
            _ => None,
        }
    }

    /// The text, if this is either string type, because writers use both for the same tags.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            TagValue::AnsiString(s) | TagValue::WideString(s) => Some(s),
            _ => None,
        }
    }
}

/// One header entry. Array-valued settings are spread over several tags with the same name and
/// increasing `index`, which is why the index is kept.
#[derive(Debug, Clone, PartialEq)]
pub struct Tag {
    /// Identifier (at most 31 ASCII bytes on disk).
    pub name: String,
    /// Array index, or -1 for a scalar.
    pub index: i32,
    /// The decoded value.
    pub value: TagValue,
}

impl Tag {
    /// A scalar tag (index -1), the common case, spelled briefly.
    pub fn scalar(name: &str, value: TagValue) -> Self {
        Self {
            name: name.to_owned(),
            index: -1,
            value,
        }
    }
}

/// A parsed PTU header: the version, the tags in file order (without `Header_End`) and where
/// the records start.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    /// Format version string from the preamble, NULs stripped.
    pub version: String,
    /// Tags in file order, `Header_End` excluded. Array tags may be out of index order in real
    /// files, so no order is imposed.
    pub tags: Vec<Tag>,
    /// Offset of the first record: the first byte after `Header_End`'s value field.
    pub data_offset: usize,
}

fn latin1(bytes: &[u8]) -> String {
    bytes
        .iter()
        .take_while(|&&b| b != 0)
        .map(|&b| char::from(b))
        .collect()
}

fn read_u64(bytes: &[u8], at: usize) -> Option<u64> {
    let b = bytes.get(at..at.checked_add(8)?)?;
    let mut a = [0u8; 8];
    a.copy_from_slice(b);
    Some(u64::from_le_bytes(a))
}

impl Header {
    /// Parses the preamble and tags from the start of a file (or of a stream's first bytes).
    ///
    /// A stream reader can call this on a growing buffer: [`PtuError::Truncated`] means "not
    /// yet", any other error means the data is not a usable PTU header.
    pub fn parse(bytes: &[u8]) -> Result<Header, PtuError> {
        let head = &bytes[..bytes.len().min(MAGIC.len())];
        if head != &MAGIC[..head.len()] {
            let shown = &bytes[..bytes.len().min(8)];
            return Err(PtuError::BadMagic {
                found: String::from_utf8_lossy(shown).into_owned(),
            });
        }
        let Some(preamble) = bytes.get(..PREAMBLE_LEN) else {
            return Err(PtuError::Truncated { offset: 0 });
        };
        let version = latin1(&preamble[8..16]);
        let mut tags = Vec::new();
        let mut offset = PREAMBLE_LEN;
        loop {
            let (tag, next) = parse_tag(bytes, offset)?;
            if tag.name == TAG_HEADER_END {
                return Ok(Header {
                    version,
                    tags,
                    data_offset: next,
                });
            }
            if tags.len() >= MAX_TAGS {
                return Err(PtuError::TooLarge {
                    what: "header tag count",
                    requested: to_u64(tags.len()) + 1,
                    limit: to_u64(MAX_TAGS),
                });
            }
            tags.push(tag);
            offset = next;
        }
    }

    /// The first tag with this name, whatever its index; scalar settings are looked up this way
    /// because writers are not consistent about using index -1.
    pub fn tag(&self, name: &str) -> Option<&Tag> {
        self.tags.iter().find(|t| t.name == name)
    }

    /// The tag with this name and array index.
    pub fn tag_at(&self, name: &str, index: i32) -> Option<&Tag> {
        self.tags
            .iter()
            .find(|t| t.name == name && t.index == index)
    }

    fn int(&self, name: &str) -> Result<i64, PtuError> {
        let tag = self
            .tag(name)
            .ok_or_else(|| PtuError::MissingTag(name.to_owned()))?;
        tag.value.as_i64().ok_or_else(|| PtuError::TagType {
            name: name.to_owned(),
            expected: "Int8",
        })
    }

    fn float(&self, name: &str) -> Result<f64, PtuError> {
        let tag = self
            .tag(name)
            .ok_or_else(|| PtuError::MissingTag(name.to_owned()))?;
        match tag.value {
            TagValue::Float(v) => Ok(v),
            _ => Err(PtuError::TagType {
                name: name.to_owned(),
                expected: "Float8",
            }),
        }
    }

    /// The raw `TTResultFormat_TTTRRecType` code, for reporting files this crate cannot decode.
    pub fn record_type_code(&self) -> Result<u32, PtuError> {
        let v = self.int(TAG_RECORD_TYPE)?;
        u32::try_from(v).map_err(|_| PtuError::TagType {
            name: TAG_RECORD_TYPE.to_owned(),
            expected: "Int8 in 0..=0xFFFFFFFF",
        })
    }

    /// The record layout of the data, which decides how every record is read.
    pub fn record_type(&self) -> Result<RecordType, PtuError> {
        RecordType::from_code(self.record_type_code()?)
    }

    /// `TTResult_NumberOfRecords` as written by the acquisition software; it can disagree with
    /// the file length if the acquisition was cut short.
    pub fn number_of_records(&self) -> Result<u64, PtuError> {
        let v = self.int(TAG_NUMBER_OF_RECORDS)?;
        u64::try_from(v).map_err(|_| PtuError::TagType {
            name: TAG_NUMBER_OF_RECORDS.to_owned(),
            expected: "non-negative Int8",
        })
    }

    /// `MeasDesc_GlobalResolution` in seconds: the unit of T2 times and the sync period of T3.
    pub fn global_resolution(&self) -> Result<f64, PtuError> {
        self.float(TAG_GLOBAL_RESOLUTION)
    }

    /// `MeasDesc_Resolution` in seconds: the width of one T3 `dtime` bin.
    pub fn resolution(&self) -> Result<f64, PtuError> {
        self.float(TAG_RESOLUTION)
    }
}

/// Parses the tag starting at `offset`; returns it and the offset after it.
fn parse_tag(bytes: &[u8], offset: usize) -> Result<(Tag, usize), PtuError> {
    let off64 = to_u64(offset);
    let bad = |message: String| PtuError::BadTag {
        offset: off64,
        message,
    };
    let head_end = offset + TAG_HEAD_LEN;
    if head_end > MAX_HEADER_BYTES {
        return Err(PtuError::TooLarge {
            what: "header length in bytes",
            requested: to_u64(head_end),
            limit: to_u64(MAX_HEADER_BYTES),
        });
    }
    let Some(head) = bytes.get(offset..head_end) else {
        return Err(PtuError::Truncated { offset: off64 });
    };
    let ident = &head[..IDENT_LEN];
    let name_len = ident.iter().position(|&b| b == 0).unwrap_or(IDENT_LEN);
    let name = String::from_utf8_lossy(&ident[..name_len]).into_owned();
    let index = i32::from_le_bytes([head[32], head[33], head[34], head[35]]);
    let code = u32::from_le_bytes([head[36], head[37], head[38], head[39]]);
    let raw = u64::from_le_bytes([
        head[40], head[41], head[42], head[43], head[44], head[45], head[46], head[47],
    ]);
    let scalar = |value| {
        Ok((
            Tag {
                name: name.clone(),
                index,
                value,
            },
            head_end,
        ))
    };
    match code {
        type_code::EMPTY8 => return scalar(TagValue::Empty),
        type_code::BOOL8 => return scalar(TagValue::Bool(raw != 0)),
        type_code::INT8 => return scalar(TagValue::Int(raw as i64)),
        type_code::BITSET64 => return scalar(TagValue::BitSet(raw)),
        type_code::COLOR8 => return scalar(TagValue::Color(raw)),
        type_code::FLOAT8 => return scalar(TagValue::Float(f64::from_bits(raw))),
        type_code::TDATETIME => return scalar(TagValue::DateTime(f64::from_bits(raw))),
        type_code::FLOAT8_ARRAY
        | type_code::ANSI_STRING
        | type_code::WIDE_STRING
        | type_code::BINARY_BLOB => {}
        other => {
            return Err(bad(format!(
                "tag {name:?} has unknown type code 0x{other:08x}"
            )))
        }
    }
    if (raw as i64) < 0 {
        return Err(bad(format!(
            "tag {name:?} has a negative payload length {}",
            raw as i64
        )));
    }
    let end = usize::try_from(raw)
        .ok()
        .and_then(|len| head_end.checked_add(len))
        .filter(|&end| end <= MAX_HEADER_BYTES)
        .ok_or(PtuError::TooLarge {
            what: "header length in bytes",
            requested: to_u64(head_end).saturating_add(raw),
            limit: to_u64(MAX_HEADER_BYTES),
        })?;
    let Some(payload) = bytes.get(head_end..end) else {
        return Err(PtuError::Truncated { offset: off64 });
    };
    let value = match code {
        type_code::FLOAT8_ARRAY => {
            if payload.len() % 8 != 0 {
                return Err(bad(format!(
                    "Float8Array {name:?} has {} bytes, not a multiple of 8",
                    payload.len()
                )));
            }
            TagValue::FloatArray(
                (0..payload.len() / 8)
                    .filter_map(|i| read_u64(payload, i * 8))
                    .map(f64::from_bits)
                    .collect(),
            )
        }
        type_code::ANSI_STRING => TagValue::AnsiString(latin1(payload)),
        type_code::WIDE_STRING => {
            let units: Vec<u16> = payload
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .take_while(|&u| u != 0)
                .collect();
            TagValue::WideString(String::from_utf16_lossy(&units))
        }
        _ => TagValue::Blob(payload.to_vec()),
    };
    Ok((Tag { name, index, value }, end))
}

// ------------------------------------------------------------------------------------------
// Record types and decoding
// ------------------------------------------------------------------------------------------

/// The record layouts PicoQuant devices write (`TTResultFormat_TTTRRecType`). The variant
/// decides field widths, overflow period and how an overflow record is counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum RecordType {
    /// PicoHarp 300, T2 (0x00010203).
    PicoHarpT2,
    /// PicoHarp 300, T3 (0x00010303).
    PicoHarpT3,
    /// HydraHarp 400 firmware V1, T2 (0x00010204).
    HydraHarpV1T2,
    /// HydraHarp 400 firmware V1, T3 (0x00010304).
    HydraHarpV1T3,
    /// HydraHarp 400 firmware V2, T2 (0x01010204).
    HydraHarpV2T2,
    /// HydraHarp 400 firmware V2, T3 (0x01010304).
    HydraHarpV2T3,
    /// TimeHarp 260 NANO, T2 (0x00010205).
    TimeHarp260NT2,
    /// TimeHarp 260 NANO, T3 (0x00010305).
    TimeHarp260NT3,
    /// TimeHarp 260 PICO, T2 (0x00010206).
    TimeHarp260PT2,
    /// TimeHarp 260 PICO, T3 (0x00010306).
    TimeHarp260PT3,
    /// Generic layout (MultiHarp, PicoHarp 330), T2 (0x00010207).
    GenericT2,
    /// Generic layout (MultiHarp, PicoHarp 330), T3 (0x00010307).
    GenericT3,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Family {
    PicoT2,
    PicoT3,
    HydraT2,
    HydraT3,
}

impl RecordType {
    /// Every supported record type, so tests and tools can iterate over them.
    pub const ALL: [RecordType; 12] = [
        RecordType::PicoHarpT2,
        RecordType::PicoHarpT3,
        RecordType::HydraHarpV1T2,
        RecordType::HydraHarpV1T3,
        RecordType::HydraHarpV2T2,
        RecordType::HydraHarpV2T3,
        RecordType::TimeHarp260NT2,
        RecordType::TimeHarp260NT3,
        RecordType::TimeHarp260PT2,
        RecordType::TimeHarp260PT3,
        RecordType::GenericT2,
        RecordType::GenericT3,
    ];

    /// Maps a header code to a layout; unknown codes are an error rather than a guess because
    /// a wrong layout silently produces plausible-looking garbage.
    pub fn from_code(code: u32) -> Result<Self, PtuError> {
        Self::ALL
            .into_iter()
            .find(|rt| rt.code() == code)
            .ok_or(PtuError::UnsupportedRecordType(code))
    }

    /// The header code, for writing files and reporting.
    pub fn code(self) -> u32 {
        match self {
            RecordType::PicoHarpT2 => 0x0001_0203,
            RecordType::PicoHarpT3 => 0x0001_0303,
            RecordType::HydraHarpV1T2 => 0x0001_0204,
            RecordType::HydraHarpV1T3 => 0x0001_0304,
            RecordType::HydraHarpV2T2 => 0x0101_0204,
            RecordType::HydraHarpV2T3 => 0x0101_0304,
            RecordType::TimeHarp260NT2 => 0x0001_0205,
            RecordType::TimeHarp260NT3 => 0x0001_0305,
            RecordType::TimeHarp260PT2 => 0x0001_0206,
            RecordType::TimeHarp260PT3 => 0x0001_0306,
            RecordType::GenericT2 => 0x0001_0207,
            RecordType::GenericT3 => 0x0001_0307,
        }
    }

    /// A human-readable name for reports.
    pub fn name(self) -> &'static str {
        match self {
            RecordType::PicoHarpT2 => "PicoHarp T2",
            RecordType::PicoHarpT3 => "PicoHarp T3",
            RecordType::HydraHarpV1T2 => "HydraHarp V1 T2",
            RecordType::HydraHarpV1T3 => "HydraHarp V1 T3",
            RecordType::HydraHarpV2T2 => "HydraHarp V2 T2",
            RecordType::HydraHarpV2T3 => "HydraHarp V2 T3",
            RecordType::TimeHarp260NT2 => "TimeHarp 260N T2",
            RecordType::TimeHarp260NT3 => "TimeHarp 260N T3",
            RecordType::TimeHarp260PT2 => "TimeHarp 260P T2",
            RecordType::TimeHarp260PT3 => "TimeHarp 260P T3",
            RecordType::GenericT2 => "Generic T2",
            RecordType::GenericT3 => "Generic T3",
        }
    }

    /// Whether records carry a micro time (T3); only those can be histogrammed per pattern.
    pub fn is_t3(self) -> bool {
        matches!(self.family(), Family::PicoT3 | Family::HydraT3)
    }

    /// Time units (sync periods for T3) added by one overflow.
    pub fn overflow_period(self) -> u64 {
        match self {
            RecordType::PicoHarpT2 => 210_698_240,
            RecordType::PicoHarpT3 => 65_536,
            RecordType::HydraHarpV1T2 => 33_552_000,
            _ if self.is_t3() => 1024,
            _ => 33_554_432,
        }
    }

    fn family(self) -> Family {
        match self {
            RecordType::PicoHarpT2 => Family::PicoT2,
            RecordType::PicoHarpT3 => Family::PicoT3,
            RecordType::HydraHarpV1T2
            | RecordType::HydraHarpV2T2
            | RecordType::TimeHarp260NT2
            | RecordType::TimeHarp260PT2
            | RecordType::GenericT2 => Family::HydraT2,
            _ => Family::HydraT3,
        }
    }

    /// Whether an overflow record always means exactly one overflow (PicoHarp, HydraHarp V1)
    /// instead of carrying a count.
    fn single_overflow(self) -> bool {
        matches!(
            self,
            RecordType::PicoHarpT2
                | RecordType::PicoHarpT3
                | RecordType::HydraHarpV1T2
                | RecordType::HydraHarpV1T3
        )
    }

    /// Width of the record's time field in bits.
    fn time_bits(self) -> u32 {
        match self.family() {
            Family::PicoT2 => 28,
            Family::PicoT3 => 16,
            Family::HydraT2 => 25,
            Family::HydraT3 => 10,
        }
    }

    /// Largest overflow count one record can carry.
    fn max_overflow_count(self) -> u32 {
        if self.single_overflow() {
            1
        } else {
            (1u32 << self.time_bits()) - 1
        }
    }
}

/// One decoded record. Times are absolute (overflow-corrected) integers; see the module docs
/// for their units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A detected photon.
    Photon {
        /// Input channel as stored: 0-based on HydraHarp-family boards, 1-4 in PicoHarp T3.
        channel: u8,
        /// Arrival time: sync periods for T3, `MeasDesc_GlobalResolution` units for T2.
        time: u64,
        /// Micro time in `MeasDesc_Resolution` bins (T3); always 0 in T2.
        dtime: u16,
    },
    /// An external TTL marker, e.g. a DMD pattern change.
    Marker {
        /// Bitmask of the marker inputs that fired (1..=15).
        mask: u8,
        /// Time in the same units as photons. PicoHarp T2 stores the mask in the low 4 bits of
        /// the time field, so there those bits read as zero.
        time: u64,
    },
    /// A sync pulse recorded as an event (HydraHarp-family T2 only).
    Sync {
        /// Time in `MeasDesc_GlobalResolution` units.
        time: u64,
    },
    /// The time field wrapped `count` times; later times include it.
    Overflow {
        /// Number of overflow periods this record adds.
        count: u32,
    },
    /// A record no device writes (e.g. a special record with an undefined channel). It does not
    /// change the time base; it is reported so that corruption is counted, not hidden.
    Invalid {
        /// The raw record.
        word: u32,
    },
}

/// Stateful record decoder: it owns the overflow accumulator, and for streams it keeps a record
/// that was split across two chunks.
#[derive(Debug, Clone)]
pub struct Decoder {
    record_type: RecordType,
    base: u64,
    pending: [u8; 4],
    pending_len: usize,
    bytes_seen: u64,
}

impl Decoder {
    /// A decoder at time zero, as at the start of a file.
    pub fn new(record_type: RecordType) -> Self {
        Self {
            record_type,
            base: 0,
            pending: [0; 4],
            pending_len: 0,
            bytes_seen: 0,
        }
    }

    /// The layout this decoder reads.
    pub fn record_type(&self) -> RecordType {
        self.record_type
    }

    /// The accumulated overflow time; an event's absolute time is this plus its time field.
    pub fn time_base(&self) -> u64 {
        self.base
    }

    fn overflow(&mut self, count: u32) -> Event {
        let add = self
            .record_type
            .overflow_period()
            .saturating_mul(u64::from(count));
        self.base = self.base.saturating_add(add);
        Event::Overflow { count }
    }

    /// Decodes one record, updating the overflow accumulator.
    pub fn decode_word(&mut self, word: u32) -> Event {
        let rt = self.record_type;
        match rt.family() {
            Family::PicoT3 => {
                let nsync = u64::from(word & 0xFFFF);
                let dtime = ((word >> 16) & 0x0FFF) as u16;
                let channel = (word >> 28) as u8;
                if channel != 15 {
                    return Event::Photon {
                        channel,
                        time: self.base.saturating_add(nsync),
                        dtime,
                    };
                }
                match dtime {
                    0 => self.overflow(1),
                    1..=15 => Event::Marker {
                        mask: dtime as u8,
                        time: self.base.saturating_add(nsync),
                    },
                    _ => Event::Invalid { word },
                }
            }
            Family::PicoT2 => {
                let tag = word & 0x0FFF_FFFF;
                let channel = (word >> 28) as u8;
                if channel != 15 {
                    return Event::Photon {
                        channel,
                        time: self.base.saturating_add(u64::from(tag)),
                        dtime: 0,
                    };
                }
                match (tag & 0xF) as u8 {
                    0 => self.overflow(1),
                    mask => Event::Marker {
                        mask,
                        time: self.base.saturating_add(u64::from(tag & !0xF)),
                    },
                }
            }
            Family::HydraT3 | Family::HydraT2 => {
                let t3 = rt.family() == Family::HydraT3;
                let field_mask = (1u32 << rt.time_bits()) - 1;
                let field = word & field_mask;
                let channel = ((word >> 25) & 0x3F) as u8;
                let special = word >> 31 == 1;
                let time = self.base.saturating_add(u64::from(field));
                if !special {
                    let dtime = if t3 {
                        ((word >> 10) & 0x7FFF) as u16
                    } else {
                        0
                    };
                    return Event::Photon {
                        channel,
                        time,
                        dtime,
                    };
                }
                match channel {
                    63 => {
                        let count = if rt.single_overflow() || field == 0 {
                            1
                        } else {
                            field
                        };
                        self.overflow(count)
                    }
                    1..=15 => Event::Marker {
                        mask: channel,
                        time,
                    },
                    0 if !t3 => Event::Sync { time },
                    _ => Event::Invalid { word },
                }
            }
        }
    }

    /// Decodes a chunk of a record stream of any length, calling `sink` for each event in
    /// order. A record split across chunks is completed on the next call, so chunks can come
    /// straight from a pipe or socket. If `sink` fails, decoding stops and the error is
    /// returned; the decoder should then be discarded.
    pub fn push<E>(
        &mut self,
        chunk: &[u8],
        mut sink: impl FnMut(Event) -> Result<(), E>,
    ) -> Result<(), E> {
        self.bytes_seen = self.bytes_seen.saturating_add(to_u64(chunk.len()));
        let mut rest = chunk;
        if self.pending_len > 0 {
            let take = (4 - self.pending_len).min(rest.len());
            self.pending[self.pending_len..self.pending_len + take].copy_from_slice(&rest[..take]);
            self.pending_len += take;
            rest = &rest[take..];
            if self.pending_len < 4 {
                return Ok(());
            }
            self.pending_len = 0;
            let event = self.decode_word(u32::from_le_bytes(self.pending));
            sink(event)?;
        }
        let mut words = rest.chunks_exact(4);
        for w in &mut words {
            let event = self.decode_word(u32::from_le_bytes([w[0], w[1], w[2], w[3]]));
            sink(event)?;
        }
        let tail = words.remainder();
        self.pending[..tail.len()].copy_from_slice(tail);
        self.pending_len = tail.len();
        Ok(())
    }

    /// Bytes of an incomplete record held back for the next [`Decoder::push`].
    pub fn pending_bytes(&self) -> usize {
        self.pending_len
    }

    /// Checks that the stream ended on a record boundary; a leftover fragment means the data
    /// offset was wrong or the stream was cut.
    pub fn finish(&self) -> Result<(), PtuError> {
        if self.pending_len == 0 {
            Ok(())
        } else {
            Err(PtuError::Truncated {
                offset: self.bytes_seen - to_u64(self.pending_len),
            })
        }
    }
}

/// Iterator over the events of a complete in-memory record stream (see [`decode`]).
#[derive(Debug, Clone)]
pub struct Events<'a> {
    decoder: Decoder,
    words: std::slice::ChunksExact<'a, u8>,
}

/// Decodes a buffer of records from time zero, e.g. a whole file's data section. Bytes after
/// the last whole record are not decoded; [`Events::remainder`] shows them.
pub fn decode(record_type: RecordType, records: &[u8]) -> Events<'_> {
    Events {
        decoder: Decoder::new(record_type),
        words: records.chunks_exact(4),
    }
}

impl<'a> Events<'a> {
    /// Trailing bytes that do not form a whole record.
    pub fn remainder(&self) -> &'a [u8] {
        self.words.remainder()
    }

    /// The overflow accumulator after the events yielded so far.
    pub fn time_base(&self) -> u64 {
        self.decoder.time_base()
    }
}

impl Iterator for Events<'_> {
    type Item = Event;

    fn next(&mut self) -> Option<Event> {
        let w = self.words.next()?;
        Some(
            self.decoder
                .decode_word(u32::from_le_bytes([w[0], w[1], w[2], w[3]])),
        )
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.words.size_hint()
    }
}

impl ExactSizeIterator for Events<'_> {}

// ------------------------------------------------------------------------------------------
// Summary statistics
// ------------------------------------------------------------------------------------------

/// Running counts over an event stream, the numbers `ptu info` reports and that tests compare
/// with independent decoders.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct EventCounts {
    /// Records seen, of every kind.
    pub records: u64,
    /// Photons seen.
    pub photons: u64,
    /// Photons per stored channel number.
    pub photons_per_channel: BTreeMap<u8, u64>,
    /// Overflow records seen.
    pub overflow_records: u64,
    /// Overflow periods those records add up to.
    pub overflows: u64,
    /// Marker records per bitmask.
    pub markers_per_mask: BTreeMap<u8, u64>,
    /// Sync event records (HydraHarp-family T2).
    pub syncs: u64,
    /// Records no device writes.
    pub invalid_records: u64,
    /// Time of the last photon (sync periods for T3).
    pub last_photon_time: Option<u64>,
}

impl EventCounts {
    /// Adds one event, so counts can be kept while streaming.
    pub fn add(&mut self, event: &Event) {
        self.records += 1;
        match *event {
            Event::Photon { channel, time, .. } => {
                self.photons += 1;
                *self.photons_per_channel.entry(channel).or_insert(0) += 1;
                self.last_photon_time = Some(time);
            }
            Event::Marker { mask, .. } => *self.markers_per_mask.entry(mask).or_insert(0) += 1,
            Event::Sync { .. } => self.syncs += 1,
            Event::Overflow { count } => {
                self.overflow_records += 1;
                self.overflows += u64::from(count);
            }
            Event::Invalid { .. } => self.invalid_records += 1,
        }
    }
}

/// What a PTU file holds, in a shape that serialises directly to the `ptu info --json` output.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Record type name.
    pub record_type: &'static str,
    /// Record type code from the header.
    pub record_type_code: u32,
    /// Format version string.
    pub version: String,
    /// Offset of the first record.
    pub data_offset: u64,
    /// `MeasDesc_GlobalResolution` in seconds, if present.
    pub global_resolution_s: Option<f64>,
    /// `MeasDesc_Resolution` in seconds, if present.
    pub resolution_s: Option<f64>,
    /// `TTResult_NumberOfRecords` from the header, if present, to compare with `counts.records`.
    pub header_records: Option<u64>,
    /// Counts over all whole records after the header.
    pub counts: EventCounts,
    /// Bytes after the last whole record (0 in a sound file).
    pub trailing_bytes: u64,
}

/// Parses a whole PTU file and counts its records. Every whole record after the header is
/// decoded, whatever `TTResult_NumberOfRecords` says, so a file whose header was not updated
/// is still fully reported.
pub fn summarize(file: &[u8]) -> Result<Summary, PtuError> {
    let header = Header::parse(file)?;
    let record_type = header.record_type()?;
    let data = file.get(header.data_offset..).unwrap_or_default();
    let mut counts = EventCounts::default();
    let mut events = decode(record_type, data);
    for event in &mut events {
        counts.add(&event);
    }
    Ok(Summary {
        record_type: record_type.name(),
        record_type_code: record_type.code(),
        version: header.version.clone(),
        data_offset: to_u64(header.data_offset),
        global_resolution_s: header.global_resolution().ok(),
        resolution_s: header.resolution().ok(),
        header_records: header.number_of_records().ok(),
        counts,
        trailing_bytes: to_u64(events.remainder().len()),
    })
}

// ------------------------------------------------------------------------------------------
// Per-pattern histograms
// ------------------------------------------------------------------------------------------

/// Bit `c` selects stored channel `c` in [`HistogramConfig::channels`].
pub const ALL_CHANNELS: u64 = u64::MAX;

/// How to cut a T3 stream into per-pattern micro-time histograms.
#[derive(Debug, Clone, PartialEq)]
pub struct HistogramConfig {
    /// A marker record with any of these bits set starts the next pattern.
    pub marker_mask: u8,
    /// Histogram bin width in picoseconds.
    pub bin_width_ps: u64,
    /// Bins per pattern (1..=[`MAX_BINS`]).
    pub bins: usize,
    /// Micro time of the first bin's left edge, in picoseconds.
    pub offset_ps: i64,
    /// Channels to use, bit `c` for stored channel `c`.
    pub channels: u64,
    /// `MeasDesc_Resolution` in seconds, to turn `dtime` into picoseconds.
    pub resolution_s: f64,
    /// Patterns allowed before [`PtuError::TooLarge`] (at most [`MAX_PATTERNS`]).
    pub max_patterns: usize,
}

impl HistogramConfig {
    /// A configuration using all channels, no offset and the default pattern cap.
    pub fn new(marker_mask: u8, bin_width_ps: u64, bins: usize, resolution_s: f64) -> Self {
        Self {
            marker_mask,
            bin_width_ps,
            bins,
            offset_ps: 0,
            channels: ALL_CHANNELS,
            resolution_s,
            max_patterns: MAX_PATTERNS,
        }
    }
}

/// The histograms of a run, one row of `bins` counters per pattern, plus where every photon
/// that did not land in a bin went, so the numbers always add up.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PatternHistograms {
    /// Bins per pattern.
    pub bins: usize,
    /// Row-major `patterns x bins` counters (saturating at `u32::MAX`).
    pub counts: Vec<u32>,
    /// Time of each pattern-start marker (sync periods).
    pub pattern_starts: Vec<u64>,
    /// Photons counted into some bin.
    pub photons_binned: u64,
    /// Photons on selected channels that arrived before the first pattern marker.
    pub dropped_before_first_marker: u64,
    /// Photons on selected channels whose micro time is outside the bin window.
    pub dropped_outside_window: u64,
    /// Photons on channels not selected.
    pub dropped_other_channels: u64,
    /// Records no device writes.
    pub invalid_records: u64,
    /// Records processed.
    pub records: u64,
}

impl PatternHistograms {
    /// Number of patterns (pattern-start markers seen).
    pub fn patterns(&self) -> usize {
        self.pattern_starts.len()
    }

    /// The histogram of pattern `i`.
    pub fn pattern(&self, i: usize) -> Option<&[u32]> {
        let start = i.checked_mul(self.bins)?;
        self.counts.get(start..start.checked_add(self.bins)?)
    }

    /// One `Vec` per pattern, for callers that prefer nested data over the flat layout.
    pub fn to_nested(&self) -> Vec<Vec<u32>> {
        if self.bins == 0 {
            return Vec::new();
        }
        self.counts.chunks(self.bins).map(<[u32]>::to_vec).collect()
    }
}

/// Incremental per-pattern histogrammer: feed record bytes as they arrive with
/// [`Histogrammer::push`] and collect the result with [`Histogrammer::finish`].
#[derive(Debug, Clone)]
pub struct Histogrammer {
    decoder: Decoder,
    marker_mask: u8,
    channels: u64,
    max_patterns: usize,
    resolution_fs: i128,
    width_fs: i128,
    offset_fs: i128,
    out: PatternHistograms,
    failed: Option<PtuError>,
}

impl Histogrammer {
    /// Checks the configuration against the record type and the caps.
    pub fn new(record_type: RecordType, config: &HistogramConfig) -> Result<Self, PtuError> {
        if !record_type.is_t3() {
            return Err(PtuError::InvalidInput(format!(
                "{} records have no micro time to histogram",
                record_type.name()
            )));
        }
        if config.marker_mask == 0 {
            return Err(PtuError::InvalidInput(
                "marker mask 0 would never start a pattern".into(),
            ));
        }
        if config.bin_width_ps == 0 {
            return Err(PtuError::InvalidInput("bin width must be positive".into()));
        }
        if config.bins == 0 || config.bins > MAX_BINS {
            return Err(PtuError::TooLarge {
                what: "bins per pattern (and it must be at least 1)",
                requested: to_u64(config.bins),
                limit: to_u64(MAX_BINS),
            });
        }
        if config.max_patterns > MAX_PATTERNS {
            return Err(PtuError::TooLarge {
                what: "pattern cap",
                requested: to_u64(config.max_patterns),
                limit: to_u64(MAX_PATTERNS),
            });
        }
        let res = config.resolution_s;
        // Work in integer femtoseconds: a float resolution like 6.4e-11 s is not exact, and
        // flooring dtime * 63.99999 / 64 would move photons into the neighbouring bin.
        if !(0.5e-15..=1.0).contains(&res) {
            return Err(PtuError::InvalidInput(format!(
                "resolution {res} s is not a positive time between 1 fs and 1 s"
            )));
        }
        let resolution_fs = (res * 1e15).round() as i128;
        Ok(Self {
            decoder: Decoder::new(record_type),
            marker_mask: config.marker_mask,
            channels: config.channels,
            max_patterns: config.max_patterns,
            resolution_fs,
            width_fs: i128::from(config.bin_width_ps) * 1000,
            offset_fs: i128::from(config.offset_ps) * 1000,
            out: PatternHistograms {
                bins: config.bins,
                ..PatternHistograms::default()
            },
            failed: None,
        })
    }

    /// Feeds the next chunk of record bytes; chunk boundaries may fall inside a record. After
    /// an error every later call returns the same error.
    pub fn push(&mut self, chunk: &[u8]) -> Result<(), PtuError> {
        if let Some(e) = &self.failed {
            return Err(e.clone());
        }
        let out = &mut self.out;
        let (mask, channels, max_patterns) = (self.marker_mask, self.channels, self.max_patterns);
        let (res, width, offset) = (self.resolution_fs, self.width_fs, self.offset_fs);
        let result = self.decoder.push(chunk, |event| {
            out.records += 1;
            match event {
                Event::Photon { channel, dtime, .. } => {
                    if channels & (1u64 << (channel & 63)) == 0 {
                        out.dropped_other_channels += 1;
                    } else if out.pattern_starts.is_empty() {
                        out.dropped_before_first_marker += 1;
                    } else {
                        let t = i128::from(dtime) * res - offset;
                        let bin = if t >= 0 { t / width } else { -1 };
                        match usize::try_from(bin).ok().filter(|&b| b < out.bins) {
                            Some(b) => {
                                let row = out.counts.len() - out.bins;
                                let cell = &mut out.counts[row + b];
                                *cell = cell.saturating_add(1);
                                out.photons_binned += 1;
                            }
                            None => out.dropped_outside_window += 1,
                        }
                    }
                }
                Event::Marker { mask: m, time } if m & mask != 0 => {
                    let n = out.pattern_starts.len() + 1;
                    if n > max_patterns {
                        return Err(PtuError::TooLarge {
                            what: "pattern count",
                            requested: to_u64(n),
                            limit: to_u64(max_patterns),
                        });
                    }
                    let cells = n.saturating_mul(out.bins);
                    if cells > MAX_HISTOGRAM_CELLS {
                        return Err(PtuError::TooLarge {
                            what: "histogram cells (patterns x bins)",
                            requested: to_u64(cells),
                            limit: to_u64(MAX_HISTOGRAM_CELLS),
                        });
                    }
                    out.counts.resize(cells, 0);
                    out.pattern_starts.push(time);
                }
                Event::Invalid { .. } => out.invalid_records += 1,
                Event::Marker { .. } | Event::Overflow { .. } | Event::Sync { .. } => {}
            }
            Ok(())
        });
        if let Err(e) = &result {
            self.failed = Some(e.clone());
        }
        result
    }

    /// Patterns started so far, for progress reports.
    pub fn patterns(&self) -> usize {
        self.out.patterns()
    }

    /// Ends the run; fails if the stream stopped inside a record.
    pub fn finish(self) -> Result<PatternHistograms, PtuError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        self.decoder.finish()?;
        Ok(self.out)
    }
}

/// Histograms a whole in-memory PTU file, taking the record type from its header.
pub fn histogram_file(
    file: &[u8],
    config: &HistogramConfig,
) -> Result<PatternHistograms, PtuError> {
    let header = Header::parse(file)?;
    let mut h = Histogrammer::new(header.record_type()?, config)?;
    h.push(file.get(header.data_offset..).unwrap_or_default())?;
    h.finish()
}

// ------------------------------------------------------------------------------------------
// Encoding
// ------------------------------------------------------------------------------------------

/// Writes events as records of one layout, inserting overflow records whenever an event's time
/// no longer fits the time field. Used to make synthetic files and by device emulators.
#[derive(Debug, Clone)]
pub struct RecordEncoder {
    record_type: RecordType,
    base: u64,
    last_time: u64,
}

impl RecordEncoder {
    /// An encoder at time zero.
    pub fn new(record_type: RecordType) -> Self {
        Self {
            record_type,
            base: 0,
            last_time: 0,
        }
    }

    fn invalid(&self, what: String) -> PtuError {
        PtuError::InvalidInput(format!("{}: {what}", self.record_type.name()))
    }

    fn push_overflow(&mut self, count: u32, out: &mut Vec<u8>) {
        let rt = self.record_type;
        let word = match rt.family() {
            Family::PicoT3 | Family::PicoT2 => 0xF000_0000,
            Family::HydraT2 | Family::HydraT3 => 0xFE00_0000 | count,
        };
        out.extend_from_slice(&u32::to_le_bytes(word));
        self.base = self
            .base
            .saturating_add(rt.overflow_period().saturating_mul(u64::from(count)));
    }

    /// Emits the overflows needed so that `time` fits the time field; returns its field value.
    fn advance_to(&mut self, time: u64, out: &mut Vec<u8>) -> Result<u32, PtuError> {
        if time < self.last_time || time < self.base {
            return Err(self.invalid(format!(
                "time {time} is before the previous event or overflow (times must not decrease)"
            )));
        }
        let rt = self.record_type;
        let period = rt.overflow_period();
        let mut periods = (time - self.base) / period;
        let per_record = u64::from(rt.max_overflow_count());
        let records = periods.div_ceil(per_record);
        if records > to_u64(MAX_ENCODED_RECORDS) {
            return Err(PtuError::TooLarge {
                what: "overflow records for one time gap",
                requested: records,
                limit: to_u64(MAX_ENCODED_RECORDS),
            });
        }
        while periods > 0 {
            let n = periods.min(per_record);
            self.push_overflow(n as u32, out);
            periods -= n;
        }
        self.last_time = time;
        Ok((time - self.base) as u32)
    }

    /// Appends the records for one event to `out`.
    ///
    /// Photon, marker and sync times must not decrease. An explicit `Overflow` is written as
    /// given (its count must fit one record of this layout, and be 1 where a record always
    /// counts one). An `Invalid` word is written verbatim if it really decodes as invalid.
    pub fn encode(&mut self, event: &Event, out: &mut Vec<u8>) -> Result<(), PtuError> {
        let rt = self.record_type;
        let family = rt.family();
        match *event {
            Event::Photon {
                channel,
                time,
                dtime,
            } => {
                let max_channel = match family {
                    Family::PicoT2 | Family::PicoT3 => 14,
                    _ => 63,
                };
                if channel > max_channel {
                    return Err(self.invalid(format!("photon channel {channel} > {max_channel}")));
                }
                let max_dtime = match family {
                    Family::PicoT3 => 0x0FFF,
                    Family::HydraT3 => 0x7FFF,
                    _ => 0,
                };
                if dtime > max_dtime {
                    return Err(self.invalid(format!("dtime {dtime} > {max_dtime}")));
                }
                let field = self.advance_to(time, out)?;
                let (c, d) = (u32::from(channel), u32::from(dtime));
                let word = match family {
                    Family::PicoT3 => (c << 28) | (d << 16) | field,
                    Family::PicoT2 => (c << 28) | field,
                    Family::HydraT3 => (c << 25) | (d << 10) | field,
                    Family::HydraT2 => (c << 25) | field,
                };
                out.extend_from_slice(&word.to_le_bytes());
            }
            Event::Marker { mask, time } => {
                if !(1..=15).contains(&mask) {
                    return Err(self.invalid(format!("marker mask {mask} is not in 1..=15")));
                }
                let field = self.advance_to(time, out)?;
                let m = u32::from(mask);
                let word = match family {
                    Family::PicoT3 => 0xF000_0000 | (m << 16) | field,
                    Family::PicoT2 => 0xF000_0000 | (field & !0xF) | m,
                    Family::HydraT2 | Family::HydraT3 => 0x8000_0000 | (m << 25) | field,
                };
                out.extend_from_slice(&word.to_le_bytes());
            }
            Event::Sync { time } => {
                if family != Family::HydraT2 {
                    return Err(self.invalid("only HydraHarp-family T2 records syncs".into()));
                }
                let field = self.advance_to(time, out)?;
                out.extend_from_slice(&(0x8000_0000 | field).to_le_bytes());
            }
            Event::Overflow { count } => {
                if count == 0 || count > rt.max_overflow_count() {
                    return Err(self.invalid(format!(
                        "overflow count {count} is not in 1..={}",
                        rt.max_overflow_count()
                    )));
                }
                self.push_overflow(count, out);
            }
            Event::Invalid { word } => {
                let mut probe = Decoder::new(rt);
                if !matches!(probe.decode_word(word), Event::Invalid { .. }) {
                    return Err(self.invalid(format!("0x{word:08x} is a valid record")));
                }
                out.extend_from_slice(&word.to_le_bytes());
            }
        }
        Ok(())
    }
}

/// Encodes a whole event sequence as records from time zero, capped at
/// [`MAX_ENCODED_RECORDS`] records.
pub fn encode_records(record_type: RecordType, events: &[Event]) -> Result<Vec<u8>, PtuError> {
    let mut enc = RecordEncoder::new(record_type);
    let mut out = Vec::new();
    for event in events {
        enc.encode(event, &mut out)?;
        if out.len() / 4 > MAX_ENCODED_RECORDS {
            return Err(PtuError::TooLarge {
                what: "encoded record count",
                requested: to_u64(out.len() / 4),
                limit: to_u64(MAX_ENCODED_RECORDS),
            });
        }
    }
    Ok(out)
}

fn pad8(out: &mut Vec<u8>) {
    while !out.len().is_multiple_of(8) {
        out.push(0);
    }
}

/// Writes a preamble, the given tags and `Header_End`. Variable-length payloads are padded with
/// NULs to a multiple of 8 bytes (as the format documentation asks), so a blob reads back with
/// that padding. Strings are cut at an embedded NUL when read back.
pub fn encode_header(tags: &[Tag]) -> Result<Vec<u8>, PtuError> {
    if tags.iter().any(|t| t.name == TAG_HEADER_END) {
        return Err(PtuError::InvalidInput(
            "Header_End is appended by the encoder; readers would stop at a second one".into(),
        ));
    }
    let mut out = Vec::with_capacity(PREAMBLE_LEN + TAG_HEAD_LEN * (tags.len() + 1));
    out.extend_from_slice(b"PQTTTR\0\0");
    let mut version = [0u8; 8];
    version[..FORMAT_VERSION.len()].copy_from_slice(FORMAT_VERSION.as_bytes());
    out.extend_from_slice(&version);
    for tag in tags {
        write_tag(tag, &mut out)?;
    }
    write_tag(&Tag::scalar(TAG_HEADER_END, TagValue::Empty), &mut out)?;
    Ok(out)
}

fn write_tag(tag: &Tag, out: &mut Vec<u8>) -> Result<(), PtuError> {
    if tag.name.len() >= IDENT_LEN || !tag.name.is_ascii() || tag.name.contains('\0') {
        return Err(PtuError::InvalidInput(format!(
            "tag name {:?} must be ASCII without NUL and at most 31 bytes",
            tag.name
        )));
    }
    let mut ident = [0u8; IDENT_LEN];
    ident[..tag.name.len()].copy_from_slice(tag.name.as_bytes());
    out.extend_from_slice(&ident);
    out.extend_from_slice(&tag.index.to_le_bytes());
    out.extend_from_slice(&tag.value.type_code().to_le_bytes());
    // Fixed-size types keep their value in the 8-byte value field; the others store the
    // payload length there and the payload after it.
    enum Body {
        Inline(u64),
        Payload(Vec<u8>),
    }
    let body = match &tag.value {
        TagValue::Empty => Body::Inline(0),
        TagValue::Bool(b) => Body::Inline(u64::from(*b)),
        TagValue::Int(v) => Body::Inline(*v as u64),
        TagValue::BitSet(v) | TagValue::Color(v) => Body::Inline(*v),
        TagValue::Float(v) | TagValue::DateTime(v) => Body::Inline(v.to_bits()),
        TagValue::FloatArray(v) => Body::Payload(v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        TagValue::AnsiString(s) => {
            let mut p = Vec::with_capacity(s.len() + 1);
            for c in s.chars() {
                let b = u8::try_from(u32::from(c)).map_err(|_| {
                    PtuError::InvalidInput(format!(
                        "AnsiString tag {:?} holds {c:?}, outside Latin-1",
                        tag.name
                    ))
                })?;
                p.push(b);
            }
            p.push(0);
            Body::Payload(p)
        }
        TagValue::WideString(s) => {
            let mut p: Vec<u8> = s.encode_utf16().flat_map(u16::to_le_bytes).collect();
            p.extend_from_slice(&[0, 0]);
            Body::Payload(p)
        }
        TagValue::Blob(b) => Body::Payload(b.clone()),
    };
    match body {
        Body::Inline(value) => out.extend_from_slice(&value.to_le_bytes()),
        Body::Payload(mut p) => {
            pad8(&mut p);
            out.extend_from_slice(&to_u64(p.len()).to_le_bytes());
            out.extend_from_slice(&p);
        }
    }
    if out.len() > MAX_HEADER_BYTES {
        return Err(PtuError::TooLarge {
            what: "header length in bytes",
            requested: to_u64(out.len()),
            limit: to_u64(MAX_HEADER_BYTES),
        });
    }
    Ok(())
}

/// The tags a reader needs to interpret a synthetic file: mode, record type, record size and
/// count, and both resolutions.
pub fn standard_tags(
    record_type: RecordType,
    global_resolution_s: f64,
    resolution_s: f64,
    records: u64,
) -> Vec<Tag> {
    let mode = if record_type.is_t3() { 3 } else { 2 };
    vec![
        Tag::scalar("Measurement_Mode", TagValue::Int(mode)),
        Tag::scalar(TAG_GLOBAL_RESOLUTION, TagValue::Float(global_resolution_s)),
        Tag::scalar(TAG_RESOLUTION, TagValue::Float(resolution_s)),
        Tag::scalar(
            TAG_NUMBER_OF_RECORDS,
            TagValue::Int(i64::try_from(records).unwrap_or(i64::MAX)),
        ),
        Tag::scalar(
            TAG_RECORD_TYPE,
            TagValue::Int(i64::from(record_type.code())),
        ),
        Tag::scalar("TTResultFormat_BitsPerRecord", TagValue::Int(32)),
    ]
}

/// A complete synthetic PTU file: [`standard_tags`], `Header_End` and the encoded events.
pub fn encode_file(
    record_type: RecordType,
    global_resolution_s: f64,
    resolution_s: f64,
    events: &[Event],
) -> Result<Vec<u8>, PtuError> {
    let records = encode_records(record_type, events)?;
    let tags = standard_tags(
        record_type,
        global_resolution_s,
        resolution_s,
        to_u64(records.len() / 4),
    );
    let mut file = encode_header(&tags)?;
    file.extend_from_slice(&records);
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn preamble() -> Vec<u8> {
        let mut v = b"PQTTTR\0\x001.0.00\0\0".to_vec();
        assert_eq!(v.len(), PREAMBLE_LEN);
        v.shrink_to_fit();
        v
    }

    /// A hand-made tag, independent of the encoder, so parser and encoder are not only checked
    /// against each other.
    fn raw_tag(name: &str, index: i32, code: u32, value: u64, payload: &[u8]) -> Vec<u8> {
        let mut v = vec![0u8; IDENT_LEN];
        v[..name.len()].copy_from_slice(name.as_bytes());
        v.extend_from_slice(&index.to_le_bytes());
        v.extend_from_slice(&code.to_le_bytes());
        v.extend_from_slice(&value.to_le_bytes());
        v.extend_from_slice(payload);
        v
    }

    fn header_end(value: u64) -> Vec<u8> {
        raw_tag(TAG_HEADER_END, -1, type_code::EMPTY8, value, &[])
    }

    fn one_tag(code: u32, value: u64, payload: &[u8]) -> Result<Header, PtuError> {
        let mut v = preamble();
        v.extend(raw_tag("T", 2, code, value, payload));
        v.extend(header_end(0));
        Header::parse(&v)
    }

    fn value_of(code: u32, value: u64, payload: &[u8]) -> TagValue {
        let h = one_tag(code, value, payload).expect("tag parses");
        assert_eq!(h.tags.len(), 1);
        assert_eq!(h.tags[0].name, "T");
        assert_eq!(h.tags[0].index, 2);
        h.tags[0].value.clone()
    }

    #[test]
    fn every_fixed_size_tag_type_decodes() {
        assert_eq!(value_of(type_code::EMPTY8, 77, &[]), TagValue::Empty);
        assert_eq!(value_of(type_code::BOOL8, 0, &[]), TagValue::Bool(false));
        assert_eq!(value_of(type_code::BOOL8, 5, &[]), TagValue::Bool(true));
        assert_eq!(
            value_of(type_code::INT8, (-3i64) as u64, &[]),
            TagValue::Int(-3)
        );
        assert_eq!(
            value_of(type_code::BITSET64, 0x8000_0000_0000_0001, &[]),
            TagValue::BitSet(0x8000_0000_0000_0001)
        );
        assert_eq!(
            value_of(type_code::COLOR8, 0x00FF_8040, &[]),
            TagValue::Color(0x00FF_8040)
        );
        assert_eq!(
            value_of(type_code::FLOAT8, 6.4e-11f64.to_bits(), &[]),
            TagValue::Float(6.4e-11)
        );
        let dt = value_of(type_code::TDATETIME, 45000.25f64.to_bits(), &[]);
        assert_eq!(dt, TagValue::DateTime(45000.25));
        assert_eq!(dt.as_f64(), Some(45000.25));
    }

    #[test]
    fn every_variable_size_tag_type_decodes() {
        let mut floats = Vec::new();
        for x in [1.5f64, -2.0] {
            floats.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(
            value_of(type_code::FLOAT8_ARRAY, 16, &floats),
            TagValue::FloatArray(vec![1.5, -2.0])
        );
        let ansi = b"Hydra\xe9\0\0";
        let v = value_of(type_code::ANSI_STRING, 8, ansi);
        assert_eq!(v, TagValue::AnsiString("Hydra\u{e9}".into()));
        assert_eq!(v.as_str(), Some("Hydra\u{e9}"));
        let wide: Vec<u8> = "µs ok\0\0\0"
            .encode_utf16()
            .flat_map(u16::to_le_bytes)
            .collect();
        assert_eq!(wide.len(), 16);
        assert_eq!(
            value_of(type_code::WIDE_STRING, 16, &wide),
            TagValue::WideString("µs ok".into())
        );
        assert_eq!(
            value_of(type_code::BINARY_BLOB, 8, &[1, 0, 2, 0, 3, 0, 4, 0]),
            TagValue::Blob(vec![1, 0, 2, 0, 3, 0, 4, 0])
        );
        // Zero-length payloads are legal.
        assert_eq!(
            value_of(type_code::ANSI_STRING, 0, &[]),
            TagValue::AnsiString(String::new())
        );
    }

    #[test]
    fn payload_length_is_followed_exactly_even_if_not_a_multiple_of_8() {
        let mut v = preamble();
        v.extend(raw_tag("S", -1, type_code::ANSI_STRING, 3, b"ab\0"));
        v.extend(raw_tag("N", -1, type_code::INT8, 9, &[]));
        v.extend(header_end(0));
        let h = Header::parse(&v).expect("parses");
        assert_eq!(h.tags[0].value, TagValue::AnsiString("ab".into()));
        assert_eq!(h.tags[1].value, TagValue::Int(9));
        assert_eq!(h.data_offset, v.len());
    }

    #[test]
    fn header_end_value_is_ignored_and_marks_the_data_offset() {
        let mut v = preamble();
        v.extend(raw_tag(
            TAG_RECORD_TYPE,
            -1,
            type_code::INT8,
            0x0101_0304,
            &[],
        ));
        v.extend(header_end(0x7c59_fdeb_0000_0000));
        let offset = v.len();
        v.extend_from_slice(&[1, 2, 3, 4]);
        let h = Header::parse(&v).expect("parses");
        assert_eq!(h.data_offset, offset);
        assert_eq!(h.version, "1.0.00");
        assert_eq!(h.tags.len(), 1);
        assert_eq!(h.record_type(), Ok(RecordType::HydraHarpV2T3));
    }

    #[test]
    fn header_errors() {
        let e = Header::parse(b"PQHISTO\0").expect_err("not TTTR");
        assert_eq!(e.kind(), "bad-magic");
        assert_eq!(
            Header::parse(b"PQTT"),
            Err(PtuError::Truncated { offset: 0 })
        );
        assert_eq!(Header::parse(b""), Err(PtuError::Truncated { offset: 0 }));
        // Preamble only: the first tag head is missing.
        assert_eq!(
            Header::parse(&preamble()),
            Err(PtuError::Truncated { offset: 16 })
        );
        // No Header_End.
        let mut v = preamble();
        v.extend(raw_tag("A", -1, type_code::INT8, 1, &[]));
        assert_eq!(Header::parse(&v), Err(PtuError::Truncated { offset: 64 }));
        // Payload cut short.
        let mut v = preamble();
        v.extend(raw_tag("S", -1, type_code::ANSI_STRING, 16, b"short"));
        assert_eq!(Header::parse(&v), Err(PtuError::Truncated { offset: 16 }));
        // Unknown type code (Int8Array is documented but unsupported).
        let e = one_tag(0x1001_FFFF, 0, &[]).expect_err("unsupported type");
        assert!(matches!(e, PtuError::BadTag { offset: 16, .. }), "{e}");
        assert_eq!(e.kind(), "bad-tag");
        // Negative payload length.
        let e = one_tag(type_code::BINARY_BLOB, u64::MAX, &[]).expect_err("negative");
        assert!(matches!(e, PtuError::BadTag { .. }), "{e}");
        // Float array with a partial element.
        let e = one_tag(type_code::FLOAT8_ARRAY, 4, &[0; 4]).expect_err("partial");
        assert!(matches!(e, PtuError::BadTag { .. }), "{e}");
        // A payload length past the header cap is refused before waiting for the bytes.
        let e = one_tag(type_code::BINARY_BLOB, 1 << 40, &[]).expect_err("huge");
        assert_eq!(e.kind(), "too-large");
    }

    #[test]
    fn tag_count_is_capped() {
        let mut v = preamble();
        let tag = raw_tag("X", -1, type_code::EMPTY8, 0, &[]);
        for _ in 0..=MAX_TAGS {
            v.extend_from_slice(&tag);
        }
        v.extend(header_end(0));
        let e = Header::parse(&v).expect_err("too many tags");
        assert_eq!(e.kind(), "too-large");
    }

    #[test]
    fn lookups_report_missing_and_mistyped_tags() {
        let h = Header::parse(
            &encode_header(&[
                Tag::scalar(TAG_RECORD_TYPE, TagValue::Float(1.0)),
                Tag::scalar(TAG_NUMBER_OF_RECORDS, TagValue::Int(-1)),
                Tag::scalar(TAG_GLOBAL_RESOLUTION, TagValue::Int(1)),
            ])
            .expect("encodes"),
        )
        .expect("parses");
        assert_eq!(h.record_type().map_err(|e| e.kind()), Err("tag-type"));
        assert_eq!(h.number_of_records().map_err(|e| e.kind()), Err("tag-type"));
        assert_eq!(h.global_resolution().map_err(|e| e.kind()), Err("tag-type"));
        assert_eq!(
            h.resolution(),
            Err(PtuError::MissingTag(TAG_RESOLUTION.into()))
        );
        let h = Header::parse(
            &encode_header(&[Tag::scalar(TAG_RECORD_TYPE, TagValue::Int(0x0001_0308))])
                .expect("encodes"),
        )
        .expect("parses");
        assert_eq!(
            h.record_type(),
            Err(PtuError::UnsupportedRecordType(0x0001_0308))
        );
        assert_eq!(
            PtuError::UnsupportedRecordType(0).kind(),
            "unsupported-record-type"
        );
        assert_eq!(PtuError::MissingTag(String::new()).kind(), "missing-tag");
    }

    #[test]
    fn tag_at_distinguishes_array_indices() {
        let h = Header::parse(
            &encode_header(&[
                Tag {
                    name: "Rate".into(),
                    index: 1,
                    value: TagValue::Int(40),
                },
                Tag {
                    name: "Rate".into(),
                    index: 0,
                    value: TagValue::Int(0),
                },
            ])
            .expect("encodes"),
        )
        .expect("parses");
        assert_eq!(h.tag("Rate").map(|t| t.index), Some(1));
        assert_eq!(h.tag_at("Rate", 0).and_then(|t| t.value.as_i64()), Some(0));
        assert!(h.tag_at("Rate", 2).is_none());
    }

    #[test]
    fn encode_header_rejects_unwritable_tags() {
        for name in ["", "a_name_that_is_longer_than_31_bytes", "naïve", "a\0b"] {
            if name.is_empty() {
                continue;
            }
            let e = encode_header(&[Tag::scalar(name, TagValue::Empty)]).expect_err(name);
            assert_eq!(e.kind(), "invalid-input");
        }
        let e = encode_header(&[Tag::scalar(TAG_HEADER_END, TagValue::Empty)])
            .expect_err("second Header_End");
        assert_eq!(e.kind(), "invalid-input");
        let e = encode_header(&[Tag::scalar("S", TagValue::AnsiString("€".into()))])
            .expect_err("not latin-1");
        assert_eq!(e.kind(), "invalid-input");
    }

    #[test]
    fn record_type_codes_are_unique_and_round_trip() {
        for rt in RecordType::ALL {
            assert_eq!(RecordType::from_code(rt.code()), Ok(rt));
            assert_eq!(rt.is_t3(), (rt.code() >> 8) & 0xFF == 3, "{}", rt.name());
        }
        assert_eq!(RecordType::HydraHarpV1T2.overflow_period(), 33_552_000);
        assert_eq!(RecordType::HydraHarpV2T2.overflow_period(), 33_554_432);
        assert_eq!(RecordType::PicoHarpT2.overflow_period(), 210_698_240);
        assert_eq!(RecordType::PicoHarpT3.overflow_period(), 65_536);
        assert_eq!(RecordType::GenericT3.overflow_period(), 1024);
    }

    fn words(rt: RecordType, ws: &[u32]) -> Vec<Event> {
        let bytes: Vec<u8> = ws.iter().flat_map(|w| w.to_le_bytes()).collect();
        decode(rt, &bytes).collect()
    }

    #[test]
    fn hydraharp_t3_layout_and_overflow_counting() {
        let photon = (1 << 25) | (100 << 10) | 5;
        let ofl = |n: u32| 0xFE00_0000 | n;
        let marker = 0x8000_0000 | (4 << 25) | 7;
        let ws = [
            photon,
            ofl(0),
            photon,
            ofl(3),
            marker,
            0x8000_0000,
            0xA800_0000,
            photon,
        ];
        let v2 = words(RecordType::HydraHarpV2T3, &ws);
        assert_eq!(
            v2,
            vec![
                Event::Photon {
                    channel: 1,
                    time: 5,
                    dtime: 100
                },
                Event::Overflow { count: 1 },
                Event::Photon {
                    channel: 1,
                    time: 1024 + 5,
                    dtime: 100
                },
                Event::Overflow { count: 3 },
                Event::Marker {
                    mask: 4,
                    time: 4096 + 7
                },
                Event::Invalid { word: 0x8000_0000 },
                Event::Invalid { word: 0xA800_0000 },
                Event::Photon {
                    channel: 1,
                    time: 4096 + 5,
                    dtime: 100
                },
            ]
        );
        // V1: an overflow record is always one overflow, whatever its nsync field says.
        let v1 = words(RecordType::HydraHarpV1T3, &ws);
        assert_eq!(v1[3], Event::Overflow { count: 1 });
        assert_eq!(
            v1[4],
            Event::Marker {
                mask: 4,
                time: 2048 + 7
            }
        );
        // Channel 63 without the special bit is an ordinary photon.
        let top = words(
            RecordType::GenericT3,
            &[(63 << 25) | (0x7FFF << 10) | 0x3FF],
        );
        assert_eq!(
            top,
            vec![Event::Photon {
                channel: 63,
                time: 1023,
                dtime: 0x7FFF
            }]
        );
    }

    #[test]
    fn hydraharp_t2_layout_syncs_and_overflows() {
        let ws = [
            (2 << 25) | 12345,
            0x8000_0000 | 99,
            0xFE00_0000,
            0xFE00_0000 | 2,
            0x8000_0000 | (8 << 25) | 1,
            0x8000_0000 | (16 << 25),
        ];
        let p = 33_554_432u64;
        assert_eq!(
            words(RecordType::HydraHarpV2T2, &ws),
            vec![
                Event::Photon {
                    channel: 2,
                    time: 12345,
                    dtime: 0
                },
                Event::Sync { time: 99 },
                Event::Overflow { count: 1 },
                Event::Overflow { count: 2 },
                Event::Marker {
                    mask: 8,
                    time: 3 * p + 1
                },
                Event::Invalid {
                    word: 0x8000_0000 | (16 << 25)
                },
            ]
        );
        let v1 = words(RecordType::HydraHarpV1T2, &ws);
        assert_eq!(v1[3], Event::Overflow { count: 1 });
        assert_eq!(
            v1[4],
            Event::Marker {
                mask: 8,
                time: 2 * 33_552_000 + 1
            }
        );
    }

    #[test]
    fn picoharp_layouts() {
        let t3 = [
            (2 << 28) | (4095 << 16) | 65535,
            0xF000_0000 | 17,
            0xF000_0000 | (2 << 16) | 9,
            0xF000_0000 | (16 << 16),
            (1 << 28) | 3,
        ];
        assert_eq!(
            words(RecordType::PicoHarpT3, &t3),
            vec![
                Event::Photon {
                    channel: 2,
                    time: 65535,
                    dtime: 4095
                },
                Event::Overflow { count: 1 },
                Event::Marker {
                    mask: 2,
                    time: 65536 + 9
                },
                Event::Invalid {
                    word: 0xF000_0000 | (16 << 16)
                },
                Event::Photon {
                    channel: 1,
                    time: 65536 + 3,
                    dtime: 0
                },
            ]
        );
        let t2 = [
            (1 << 28) | 0x0FFF_FFFF,
            0xF000_0000 | 0x120,
            0xF000_0000 | 0x125,
        ];
        assert_eq!(
            words(RecordType::PicoHarpT2, &t2),
            vec![
                Event::Photon {
                    channel: 1,
                    time: 0x0FFF_FFFF,
                    dtime: 0
                },
                Event::Overflow { count: 1 },
                // The marker's low 4 bits are its mask, not time.
                Event::Marker {
                    mask: 5,
                    time: 210_698_240 + 0x120
                },
            ]
        );
    }

    #[test]
    fn push_handles_records_split_across_chunks() {
        let rt = RecordType::HydraHarpV2T3;
        let events = [
            Event::Photon {
                channel: 0,
                time: 3,
                dtime: 7,
            },
            Event::Marker {
                mask: 1,
                time: 2000,
            },
            Event::Photon {
                channel: 1,
                time: 5000,
                dtime: 9,
            },
        ];
        let bytes = encode_records(rt, &events).expect("encodes");
        let whole: Vec<Event> = decode(rt, &bytes).collect();
        for split_a in 0..=bytes.len() {
            for split_b in split_a..=bytes.len() {
                let mut d = Decoder::new(rt);
                let mut got = Vec::new();
                for part in [
                    &bytes[..split_a],
                    &bytes[split_a..split_b],
                    &bytes[split_b..],
                ] {
                    d.push(part, |e| {
                        got.push(e);
                        Ok::<(), ()>(())
                    })
                    .expect("sink never fails");
                }
                assert_eq!(got, whole);
                assert_eq!(d.finish(), Ok(()));
            }
        }
        let mut d = Decoder::new(rt);
        d.push(&bytes[..6], |_| Ok::<(), ()>(())).expect("ok");
        assert_eq!(d.pending_bytes(), 2);
        assert_eq!(d.finish(), Err(PtuError::Truncated { offset: 4 }));
        let mut it = decode(rt, &bytes[..6]);
        assert_eq!(it.len(), 1);
        assert!(it.next().is_some());
        assert_eq!(it.remainder().len(), 2);
    }

    #[test]
    fn encoder_inserts_overflows() {
        let rt = RecordType::HydraHarpV2T3;
        let bytes = encode_records(
            rt,
            &[Event::Photon {
                channel: 0,
                time: 1024 * 2000 + 3,
                dtime: 0,
            }],
        )
        .expect("encodes");
        let got: Vec<Event> = decode(rt, &bytes).collect();
        assert_eq!(
            got,
            vec![
                Event::Overflow { count: 1023 },
                Event::Overflow { count: 977 },
                Event::Photon {
                    channel: 0,
                    time: 1024 * 2000 + 3,
                    dtime: 0
                },
            ]
        );
        let rt = RecordType::HydraHarpV1T3;
        let bytes = encode_records(
            rt,
            &[Event::Marker {
                mask: 2,
                time: 1024 * 3,
            }],
        )
        .expect("encodes");
        assert_eq!(bytes.len(), 16);
    }

    #[test]
    fn encoder_errors() {
        let e = |rt, evs: &[Event]| encode_records(rt, evs).map(|_| ()).map_err(|e| e.kind());
        let hh = RecordType::HydraHarpV2T3;
        let ph = RecordType::PicoHarpT3;
        let photon = |time| Event::Photon {
            channel: 0,
            time,
            dtime: 0,
        };
        assert_eq!(e(hh, &[photon(5), photon(4)]), Err("invalid-input"));
        assert_eq!(
            e(
                hh,
                &[Event::Photon {
                    channel: 64,
                    time: 0,
                    dtime: 0
                }]
            ),
            Err("invalid-input")
        );
        assert_eq!(
            e(
                ph,
                &[Event::Photon {
                    channel: 15,
                    time: 0,
                    dtime: 0
                }]
            ),
            Err("invalid-input")
        );
        assert_eq!(
            e(
                ph,
                &[Event::Photon {
                    channel: 1,
                    time: 0,
                    dtime: 4096
                }]
            ),
            Err("invalid-input")
        );
        assert_eq!(
            e(
                RecordType::GenericT2,
                &[Event::Photon {
                    channel: 1,
                    time: 0,
                    dtime: 1
                }]
            ),
            Err("invalid-input")
        );
        assert_eq!(
            e(hh, &[Event::Marker { mask: 0, time: 0 }]),
            Err("invalid-input")
        );
        assert_eq!(
            e(hh, &[Event::Marker { mask: 16, time: 0 }]),
            Err("invalid-input")
        );
        assert_eq!(e(hh, &[Event::Sync { time: 0 }]), Err("invalid-input"));
        assert_eq!(e(hh, &[Event::Overflow { count: 0 }]), Err("invalid-input"));
        assert_eq!(
            e(hh, &[Event::Overflow { count: 1024 }]),
            Err("invalid-input")
        );
        assert_eq!(e(ph, &[Event::Overflow { count: 2 }]), Err("invalid-input"));
        assert_eq!(
            e(hh, &[Event::Overflow { count: 1 }, photon(5)]),
            Err("invalid-input")
        );
        assert_eq!(e(hh, &[Event::Invalid { word: 0 }]), Err("invalid-input"));
        assert_eq!(e(hh, &[Event::Invalid { word: 0x8000_0000 }]), Ok(()));
        // A gap that needs more overflow records than the cap allows.
        assert_eq!(e(ph, &[photon(u64::MAX / 2)]), Err("too-large"));
    }

    #[test]
    fn summary_counts_a_synthetic_file() {
        let rt = RecordType::PicoHarpT3;
        let file = encode_file(
            rt,
            1e-7,
            4e-12,
            &[
                Event::Photon {
                    channel: 1,
                    time: 10,
                    dtime: 5,
                },
                Event::Marker {
                    mask: 4,
                    time: 70_000,
                },
                Event::Photon {
                    channel: 2,
                    time: 140_000,
                    dtime: 6,
                },
                Event::Photon {
                    channel: 2,
                    time: 140_001,
                    dtime: 6,
                },
            ],
        )
        .expect("encodes");
        let s = summarize(&file).expect("summarises");
        assert_eq!(s.record_type, "PicoHarp T3");
        assert_eq!(s.record_type_code, 0x0001_0303);
        assert_eq!(s.global_resolution_s, Some(1e-7));
        assert_eq!(s.resolution_s, Some(4e-12));
        assert_eq!(s.header_records, Some(6));
        assert_eq!(s.counts.records, 6);
        assert_eq!(s.counts.photons, 3);
        assert_eq!(
            s.counts.photons_per_channel,
            BTreeMap::from([(1, 1), (2, 2)])
        );
        assert_eq!(s.counts.overflow_records, 2);
        assert_eq!(s.counts.overflows, 2);
        assert_eq!(s.counts.markers_per_mask, BTreeMap::from([(4, 1)]));
        assert_eq!(s.counts.last_photon_time, Some(140_001));
        assert_eq!(s.trailing_bytes, 0);
        let mut cut = file.clone();
        cut.pop();
        assert_eq!(summarize(&cut).map(|s| s.trailing_bytes), Ok(3));
    }

    fn t3_file(events: &[Event]) -> Vec<u8> {
        encode_file(RecordType::HydraHarpV2T3, 1e-7, 16e-12, events).expect("encodes")
    }

    #[test]
    fn histograms_follow_markers_window_and_channels() {
        let p = |channel, time, dtime| Event::Photon {
            channel,
            time,
            dtime,
        };
        let file = t3_file(&[
            p(0, 1, 10),                        // before the first marker
            Event::Marker { mask: 8, time: 2 }, // not a pattern marker
            p(0, 2, 10),                        // still before the first pattern
            Event::Marker { mask: 4, time: 3 }, // pattern 0
            p(0, 3, 0),                         // bin 0 after the offset? no: below offset
            p(0, 3, 2),                         // 32 ps - 16 ps offset = 16 ps -> bin 0
            p(0, 4, 3),                         // 48 - 16 = 32 ps -> bin 1
            p(1, 5, 3),                         // other channel
            p(0, 6, 9),                         // 144 - 16 = 128 ps -> bin 4: outside (4 bins)
            Event::Marker {
                mask: 12,
                time: 5000,
            }, // pattern 1 (mask has bit 4)
            p(0, 5001, 8),                      // 112 ps -> bin 3
            p(0, 5001, 8),
        ]);
        let mut cfg = HistogramConfig::new(4, 32, 4, 16e-12);
        cfg.offset_ps = 16;
        cfg.channels = 1;
        let h = histogram_file(&file, &cfg).expect("histograms");
        assert_eq!(h.patterns(), 2);
        assert_eq!(h.pattern_starts, vec![3, 5000]);
        assert_eq!(h.pattern(0), Some(&[1u32, 1, 0, 0][..]));
        assert_eq!(h.pattern(1), Some(&[0u32, 0, 0, 2][..]));
        assert_eq!(h.pattern(2), None);
        assert_eq!(h.to_nested(), vec![vec![1, 1, 0, 0], vec![0, 0, 0, 2]]);
        assert_eq!(h.dropped_before_first_marker, 2);
        assert_eq!(h.dropped_outside_window, 2);
        assert_eq!(h.dropped_other_channels, 1);
        assert_eq!(h.photons_binned, 4);
    }

    #[test]
    fn histogram_configuration_and_caps() {
        let kind = |rt, cfg: &HistogramConfig| {
            Histogrammer::new(rt, cfg).map(|_| ()).map_err(|e| e.kind())
        };
        let hh = RecordType::HydraHarpV2T3;
        let ok = HistogramConfig::new(1, 16, 16, 16e-12);
        assert_eq!(kind(hh, &ok), Ok(()));
        assert_eq!(kind(RecordType::HydraHarpV2T2, &ok), Err("invalid-input"));
        assert_eq!(
            kind(
                hh,
                &HistogramConfig {
                    marker_mask: 0,
                    ..ok.clone()
                }
            ),
            Err("invalid-input")
        );
        assert_eq!(
            kind(
                hh,
                &HistogramConfig {
                    bin_width_ps: 0,
                    ..ok.clone()
                }
            ),
            Err("invalid-input")
        );
        assert_eq!(
            kind(
                hh,
                &HistogramConfig {
                    bins: 0,
                    ..ok.clone()
                }
            ),
            Err("too-large")
        );
        assert_eq!(
            kind(
                hh,
                &HistogramConfig {
                    bins: MAX_BINS + 1,
                    ..ok.clone()
                }
            ),
            Err("too-large")
        );
        assert_eq!(
            kind(
                hh,
                &HistogramConfig {
                    max_patterns: MAX_PATTERNS + 1,
                    ..ok.clone()
                }
            ),
            Err("too-large")
        );
        for res in [0.0, -1e-12, f64::NAN, f64::INFINITY, 2.0] {
            assert_eq!(
                kind(
                    hh,
                    &HistogramConfig {
                        resolution_s: res,
                        ..ok.clone()
                    }
                ),
                Err("invalid-input")
            );
        }
        // Pattern cap: the third marker fails, and the failure sticks.
        let markers: Vec<Event> = (0..3).map(|t| Event::Marker { mask: 1, time: t }).collect();
        let bytes = encode_records(hh, &markers).expect("encodes");
        let mut h = Histogrammer::new(
            hh,
            &HistogramConfig {
                max_patterns: 2,
                ..ok.clone()
            },
        )
        .expect("valid");
        assert_eq!(h.push(&bytes).map_err(|e| e.kind()), Err("too-large"));
        assert_eq!(h.patterns(), 2);
        assert_eq!(h.push(&[]).map_err(|e| e.kind()), Err("too-large"));
        assert_eq!(h.finish().map_err(|e| e.kind()), Err("too-large"));
        // Cell cap: bins x patterns above MAX_HISTOGRAM_CELLS.
        let mut h = Histogrammer::new(
            hh,
            &HistogramConfig {
                bins: MAX_BINS,
                ..ok.clone()
            },
        )
        .expect("valid");
        let many: Vec<Event> = (0..=(MAX_HISTOGRAM_CELLS / MAX_BINS) as u64)
            .map(|t| Event::Marker { mask: 1, time: t })
            .collect();
        let bytes = encode_records(hh, &many).expect("encodes");
        assert_eq!(h.push(&bytes).map_err(|e| e.kind()), Err("too-large"));
        // A stream that ends inside a record.
        let mut h = Histogrammer::new(hh, &ok).expect("valid");
        h.push(&[1, 2, 3]).expect("partial record is buffered");
        assert_eq!(h.finish(), Err(PtuError::Truncated { offset: 0 }));
    }

    // ---- property tests -------------------------------------------------------------------

    fn max_channel(rt: RecordType) -> u8 {
        match rt.family() {
            Family::PicoT2 | Family::PicoT3 => 14,
            _ => 63,
        }
    }

    fn max_dtime(rt: RecordType) -> u16 {
        match rt.family() {
            Family::PicoT3 => 0x0FFF,
            Family::HydraT3 => 0x7FFF,
            _ => 0,
        }
    }

    /// Turns raw draws into a valid, time-ordered event sequence for `rt`.
    fn make_events(rt: RecordType, raw: &[(u8, u64, u8, u8, u16)]) -> Vec<Event> {
        let period = rt.overflow_period();
        let mut t = 0u64;
        raw.iter()
            .map(|&(sel, gap, kind, a, d)| {
                t += match sel % 4 {
                    0 => gap % 16,
                    1 => gap % (2 * period),
                    2 => gap % (300 * period),
                    _ => 0,
                };
                match kind % 3 {
                    1 => Event::Marker {
                        mask: 1 + a % 15,
                        time: t,
                    },
                    2 if rt.family() == Family::HydraT2 => Event::Sync { time: t },
                    _ => Event::Photon {
                        channel: a % (max_channel(rt) + 1),
                        time: t,
                        dtime: if max_dtime(rt) == 0 {
                            0
                        } else {
                            d % (max_dtime(rt) + 1)
                        },
                    },
                }
            })
            .collect()
    }

    fn record_type() -> impl Strategy<Value = RecordType> {
        (0..RecordType::ALL.len()).prop_map(|i| RecordType::ALL[i])
    }

    proptest! {
        #[test]
        fn header_parse_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let _ = Header::parse(&bytes);
            let _ = summarize(&bytes);
        }

        #[test]
        fn header_parse_never_panics_after_a_valid_preamble(
            tail in proptest::collection::vec(any::<u8>(), 0..600),
        ) {
            let mut v = preamble();
            v.extend(tail);
            let _ = Header::parse(&v);
            let _ = summarize(&v);
        }

        #[test]
        fn mutated_headers_never_panic(
            flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
        ) {
            let mut v = encode_header(&[
                Tag::scalar("S", TagValue::AnsiString("hello".into())),
                Tag::scalar("W", TagValue::WideString("wide".into())),
                Tag::scalar("F", TagValue::FloatArray(vec![1.0, 2.0])),
                Tag::scalar("B", TagValue::Blob(vec![9; 8])),
            ]).expect("encodes");
            for (at, b) in flips {
                let i = at % v.len();
                v[i] ^= b;
            }
            let _ = Header::parse(&v);
        }

        #[test]
        fn decoding_arbitrary_records_never_panics(
            rt in record_type(),
            bytes in proptest::collection::vec(any::<u8>(), 0..2000),
            cut in any::<usize>(),
        ) {
            let mut counts = EventCounts::default();
            for e in decode(rt, &bytes) {
                counts.add(&e);
            }
            prop_assert_eq!(counts.records, (bytes.len() / 4) as u64);
            if rt.is_t3() {
                let mut cfg = HistogramConfig::new(0x5, 7, 64, 3e-12);
                cfg.max_patterns = 50;
                let mut h = Histogrammer::new(rt, &cfg).expect("valid config");
                let cut = cut % (bytes.len() + 1);
                let _ = h.push(&bytes[..cut]);
                let _ = h.push(&bytes[cut..]);
                let _ = h.finish();
            }
        }

        #[test]
        fn encode_decode_round_trip_with_inserted_overflows(
            rt in record_type(),
            raw in proptest::collection::vec(
                (any::<u8>(), any::<u64>(), any::<u8>(), any::<u8>(), any::<u16>()), 0..60),
        ) {
            let events = make_events(rt, &raw);
            let bytes = encode_records(rt, &events).expect("valid events encode");
            let decoded: Vec<Event> = decode(rt, &bytes)
                .filter(|e| !matches!(e, Event::Overflow { .. }))
                .collect();
            let expected: Vec<Event> = events
                .iter()
                .map(|&e| match (rt, e) {
                    // PicoHarp T2 keeps the marker mask in the time field's low 4 bits.
                    (RecordType::PicoHarpT2, Event::Marker { mask, time }) => {
                        Event::Marker { mask, time: time & !0xF }
                    }
                    _ => e,
                })
                .collect();
            prop_assert_eq!(decoded, expected);
        }

        #[test]
        fn explicit_overflows_round_trip_exactly(
            rt in record_type(),
            steps in proptest::collection::vec((any::<bool>(), any::<u32>(), any::<u64>(), any::<u8>()), 0..60),
        ) {
            let period = rt.overflow_period();
            let mut base = 0u64;
            let mut last = 0u64;
            let mut events = Vec::new();
            for (is_ofl, n, rel, a) in steps {
                if is_ofl {
                    let count = 1 + n % rt.max_overflow_count();
                    base += period * u64::from(count);
                    events.push(Event::Overflow { count });
                    continue;
                }
                let mut time = (base + rel % period).max(last);
                let mut marker = a % 2 == 1;
                if marker && rt == RecordType::PicoHarpT2 {
                    // Only multiples of 16 survive the mask-in-time encoding; the base and the
                    // period are multiples of 16, so rounding up stays in the window or hits
                    // its end exactly.
                    time = time.div_ceil(16) * 16;
                    if time >= base + period {
                        time = last.max(base);
                        marker = false;
                    }
                }
                last = time;
                events.push(if marker {
                    Event::Marker { mask: 1 + a % 15, time }
                } else {
                    Event::Photon { channel: a % (max_channel(rt) + 1), time, dtime: 0 }
                });
            }
            let bytes = encode_records(rt, &events).expect("valid events encode");
            prop_assert_eq!(bytes.len(), events.len() * 4);
            let decoded: Vec<Event> = decode(rt, &bytes).collect();
            prop_assert_eq!(decoded, events);
        }

        #[test]
        fn tags_round_trip(
            tags in proptest::collection::vec(tag_strategy(), 0..12),
        ) {
            let bytes = encode_header(&tags).expect("encodes");
            prop_assert_eq!(bytes.len() % 8, 0);
            let h = Header::parse(&bytes).expect("parses");
            prop_assert_eq!(h.data_offset, bytes.len());
            prop_assert_eq!(h.tags, tags);
        }

        #[test]
        fn chunked_histogramming_equals_one_shot(
            raw in proptest::collection::vec(
                (any::<u8>(), any::<u64>(), any::<u8>(), any::<u8>(), any::<u16>()), 0..80),
            cuts in proptest::collection::vec(any::<usize>(), 0..6),
        ) {
            let rt = RecordType::HydraHarpV2T3;
            let bytes = encode_records(rt, &make_events(rt, &raw)).expect("encodes");
            let mut cfg = HistogramConfig::new(0b0110, 500, 80, 16e-12);
            cfg.offset_ps = 1000;
            let mut one = Histogrammer::new(rt, &cfg).expect("valid");
            one.push(&bytes).expect("fits");
            let one = one.finish().expect("whole records");
            let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (bytes.len() + 1)).collect();
            cuts.sort_unstable();
            let mut many = Histogrammer::new(rt, &cfg).expect("valid");
            let mut prev = 0;
            for c in cuts.into_iter().chain(std::iter::once(bytes.len())) {
                many.push(&bytes[prev..c]).expect("fits");
                prev = c;
            }
            let many = many.finish().expect("whole records");
            prop_assert_eq!(&one, &many);
            let photons = decode(rt, &bytes)
                .filter(|e| matches!(e, Event::Photon { .. }))
                .count() as u64;
            prop_assert_eq!(
                one.photons_binned + one.dropped_before_first_marker + one.dropped_outside_window,
                photons
            );
        }
    }

    fn tag_strategy() -> impl Strategy<Value = Tag> {
        let name = "[A-Za-z_][A-Za-z0-9_]{0,30}";
        let latin1 = proptest::collection::vec(1u8..=255, 0..20)
            .prop_map(|b| b.into_iter().map(char::from).collect::<String>());
        let wide = "[^\u{0}]{0,12}";
        let finite = -1e300f64..1e300;
        let value = prop_oneof![
            Just(TagValue::Empty),
            any::<bool>().prop_map(TagValue::Bool),
            any::<i64>().prop_map(TagValue::Int),
            any::<u64>().prop_map(TagValue::BitSet),
            any::<u64>().prop_map(TagValue::Color),
            finite.clone().prop_map(TagValue::Float),
            finite.clone().prop_map(TagValue::DateTime),
            proptest::collection::vec(finite, 0..5).prop_map(TagValue::FloatArray),
            latin1.prop_map(TagValue::AnsiString),
            wide.prop_map(TagValue::WideString),
            proptest::collection::vec(any::<[u8; 8]>(), 0..4)
                .prop_map(|b| TagValue::Blob(b.concat())),
        ];
        (name, -1i32..100, value)
            .prop_filter("Header_End is reserved", |(n, _, _)| n != TAG_HEADER_END)
            .prop_map(|(name, index, value)| Tag { name, index, value })
    }
}
