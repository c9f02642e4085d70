//! The one error type of the D4100 protocol layer.

/// Everything that can go wrong while encoding a request, decoding a reply or replaying a
/// transfer on the model; the driver and the emulator both branch on [`D4100Error::kind`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum D4100Error {
    /// A row index handed in by the caller lies outside the 768 mirror rows.
    #[error("row {row} is outside the 768 mirror rows")]
    RowOutOfRange {
        /// The offending row.
        row: usize,
    },
    /// A numeric argument (block number, chunk size, field value, ...) is out of range.
    #[error("{what} = {value} is outside {min}..={max}")]
    OutOfRange {
        /// Which argument.
        what: &'static str,
        /// The value offered.
        value: u64,
        /// Smallest allowed value.
        min: u64,
        /// Largest allowed value.
        max: u64,
    },
    /// An argument combination the protocol cannot express.
    #[error("invalid argument: {reason}")]
    InvalidArgument {
        /// Why it was refused.
        reason: &'static str,
    },
    /// The device answered with fewer bytes than the request asks for.
    #[error("reply to request 0x{request:02X} has {actual} bytes, {expected} expected")]
    ShortReply {
        /// bRequest of the request.
        request: u8,
        /// Bytes the reply must have.
        expected: usize,
        /// Bytes received.
        actual: usize,
    },
    /// A reply or register read back a value that cannot be right.
    #[error("{what}: unexpected value 0x{value:X}")]
    UnexpectedValue {
        /// What was being checked.
        what: &'static str,
        /// The value seen.
        value: u32,
    },
    /// A data stage (or a reply) has a length the request does not allow.
    #[error("request 0x{request:02X}: data stage has {actual} bytes, {expected} allowed")]
    DataLength {
        /// bRequest of the request.
        request: u8,
        /// Bytes allowed (or the maximum, for dummy payloads).
        expected: usize,
        /// Bytes present.
        actual: usize,
    },
    /// A request that breaks the USB or D4100 rules in some other way.
    #[error("protocol violation: {reason}")]
    Protocol {
        /// What rule was broken.
        reason: &'static str,
    },
    /// A request the device would STALL: unknown code, standard request, wrong recipient.
    #[error("request 0x{request:02X} with bmRequestType 0x{request_type:02X} is not supported")]
    Unsupported {
        /// bmRequestType of the request.
        request_type: u8,
        /// bRequest of the request.
        request: u8,
    },
    /// A malformed line in a user-supplied Intel HEX firmware image.
    #[error("Intel HEX line {line}: {reason}")]
    IntelHex {
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        reason: &'static str,
    },
}

impl D4100Error {
    /// A stable, machine-readable class name, so callers can decide between "fix the call",
    /// "retry the transfer" and "the device is not what we think" without matching variants.
    pub fn kind(&self) -> &'static str {
        match self {
            D4100Error::RowOutOfRange { .. }
            | D4100Error::OutOfRange { .. }
            | D4100Error::InvalidArgument { .. }
            | D4100Error::IntelHex { .. } => "invalid-argument",
            D4100Error::ShortReply { .. } => "short-reply",
            D4100Error::UnexpectedValue { .. } => "unexpected-value",
            D4100Error::DataLength { .. } | D4100Error::Protocol { .. } => "protocol",
            D4100Error::Unsupported { .. } => "unsupported",
        }
    }
}

/// Checks that a reply to `request` is exactly `expected` bytes long.
pub(crate) fn expect_reply_len(
    request: u8,
    reply: &[u8],
    expected: usize,
) -> Result<(), D4100Error> {
    if reply.len() < expected {
        return Err(D4100Error::ShortReply {
            request,
            expected,
            actual: reply.len(),
        });
    }
    if reply.len() > expected {
        return Err(D4100Error::DataLength {
            request,
            expected,
            actual: reply.len(),
        });
    }
    Ok(())
}

/// Checks that `value` lies in `min..=max`.
pub(crate) fn check_range(
    what: &'static str,
    value: u64,
    min: u64,
    max: u64,
) -> Result<(), D4100Error> {
    if value < min || value > max {
        return Err(D4100Error::OutOfRange {
            what,
            value,
            min,
            max,
        });
    }
    Ok(())
}
