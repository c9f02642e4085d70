//! The serial command languages of the two pulse/delay generators that can fire the laser: the
//! Berkeley Nucleonics BNC 575 and the Stanford Research Systems DG645.
//!
//! Both speak ASCII lines, but they behave quite differently, and these differences are why the
//! code is split this way:
//!
//! * **BNC 575.** Commands form a SCPI-like tree, e.g. `:PULSE0:PER 0.0001` for the system timer
//!   (`PULSE0`, T0) or `:PULSE1:WIDT 1e-8` for channel A, plus IEEE-488.2 star commands (`*IDN?`,
//!   `*RST`, `*TRG`). Keywords may be written in full or in their short form, in any case. A
//!   query is the set form with `?` appended. Lines end in CR LF in both directions. The unit
//!   answers **every** line: `ok` for an accepted setting, the value for a query, or `?n` for an
//!   error (n = 1..9). On the serial and USB ports it can also echo each command line back first,
//!   so one command may bring two lines.
//! * **DG645.** Commands are four-letter mnemonics with comma-separated parameters, e.g.
//!   `DLAY 2,0,1e-3` (channel A = T0 + 1 ms), with `?` after the mnemonic for a query
//!   (`DLAY? 2`). The host ends a line with LF, and the unit ends its answers with CR LF. Settings
//!   are **silent**: the unit only speaks when asked a question. An error goes into a queue that
//!   `LERR?` pops one code at a time (0 when it is empty). So the only way to confirm a setting is
//!   to ask `LERR?` after it.
//!
//! Laser output: channel A of the BNC (`PULSE1`) and output AB of the DG645 (the edge of A is the
//! delay; the edge of B, which the DG645 measures from A, is the width). One burst of
//! `pulses_per_trigger` pulses, spaced by the period, goes out for each trigger.
//!
//! Shape (after probe-rs): [`PulserCommand`] is one wire line. [`Dialect::encode`] gives its exact
//! bytes, and [`Dialect::parse_reply`] reads the one reply line it brings. [`LineDecoder`] frames
//! incoming bytes, and [`ReplyReader`] pairs replies with commands and skips echoes. Higher-level
//! sequences ([`Dialect::configure_commands`], [`Dialect::arm_commands`], ...) are plain lists of
//! such commands, so a driver runs the same loop for each line: send, read (or ask `LERR?`),
//! read back and compare ([`Dialect::confirms`]). The emulator side
//! ([`Dialect::parse_command`], [`Dialect::encode_reply`], [`Dialect::encode_echo`]) is the
//! inverse, so the simulator and the driver share one definition of the wire format.
//!
//! Nothing here does I/O, and no input makes it panic or allocate without bound: lines are capped
//! at [`MAX_LINE_LEN`] bytes, and at most [`MAX_QUEUED_LINES`] unread lines are kept.

use std::collections::VecDeque;
use std::fmt;

use serde::{Deserialize, Serialize};

/// Longest reply or command line accepted, in bytes, without its terminator. Both instruments'
/// longest answers (`*IDN?`) are well under 100 characters, so anything longer means the framing
/// is lost, and buffering it further would only let a babbling port eat memory.
pub const MAX_LINE_LEN: usize = 256;

/// Complete lines the decoder keeps until they are read. This is a bound against a peer that
/// floods short lines. A well-behaved exchange never has more than two (an echo and a reply).
pub const MAX_QUEUED_LINES: usize = 32;

/// Largest time magnitude that is encoded, in seconds. Both units top out below this (BNC 575
/// period: 5000 s; DG645 delays: 2000 s). Beyond it, twelve decimal places would claim more
/// precision than an `f64` holds.
pub const MAX_SECONDS: f64 = 1.0e4;

/// Largest trigger-threshold magnitude that is encoded, in volts. It is far above either unit's
/// range (15 V and 3.5 V), so it only keeps absurd values off the wire.
pub const MAX_VOLTS: f64 = 100.0;

/// Decimal places used for times on the wire: 1 ps steps, finer than either instrument resolves
/// (DG645: 5 ps). The host therefore never rounds a value the instrument could still honour.
const TIME_DECIMALS: usize = 12;

/// Decimal places used for trigger thresholds: 10 mV, which is both units' step.
const VOLT_DECIMALS: usize = 2;

/// Shortest internal trigger interval that is encoded, in seconds (a 1 GHz rate). The DG645 stops
/// at 10 MHz, so this bound only keeps the rate's decimal form short.
const MIN_TRIGGER_INTERVAL_S: f64 = 1.0e-9;

/// Characters of an offending line kept in an error message.
const SNIPPET_CHARS: usize = 64;

// ------------------------------------------------------------------------------------------------
// Command model
// ------------------------------------------------------------------------------------------------

/// What starts a burst. It matches the driver-level choice, so one setting maps onto either
/// instrument.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TriggerSource {
    /// Free-running on the instrument's own rate generator while armed.
    Internal,
    /// Each `*TRG` ([`PulserCommand::Fire`]) starts one burst. On the BNC 575 this is the same
    /// wire state as [`TriggerSource::External`], so a pulse on its trigger input would fire too.
    /// Keep that input unconnected when only software triggers are wanted.
    Software,
    /// The external trigger input.
    External,
}

/// Which edge of the external trigger input counts. Only the BNC 575 has a separate command for
/// it (on the DG645 the edge is part of the trigger-source code, and this model uses the rising
/// one there).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Edge {
    /// Low-to-high transition.
    Rising,
    /// High-to-low transition.
    Falling,
}

/// One line sent to a pulser. It is shared by both dialects so that the driver logic (settings,
/// read-backs, retries) is written once. A variant that a dialect cannot express is refused by
/// [`Dialect::encode`] with [`PulserProtocolError::Unsupported`] rather than approximated.
///
/// Times are in seconds and counts are plain numbers. "Laser output" means BNC channel A or DG645
/// output AB.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "command", content = "value")]
pub enum PulserCommand {
    /// `*IDN?`: who is on the port. Sent first, to probe the baud rate and the dialect.
    Identify,
    /// `*RST`: factory defaults, which gives a known starting point regardless of what the front
    /// panel left behind.
    Reset,
    /// `*CLS` (DG645 only): empties the error queue, so the next `LERR?` refers to our own commands.
    ClearErrors,
    /// `LERR?` (DG645 only): pops the oldest queued error. It is the only confirmation a DG645
    /// setting gets.
    QueryLastError,
    /// Spacing of the pulses inside a burst (BNC: the system timer period, which is also the
    /// free-running period; DG645: the burst period `BURP`).
    SetPeriod(f64),
    /// Reads back [`PulserCommand::SetPeriod`].
    QueryPeriod,
    /// Time between internal triggers (DG645 only, sent as the rate `TRAT` = 1/interval). It only
    /// matters for [`TriggerSource::Internal`] without burst mode. The BNC uses its period for this.
    SetTriggerInterval(f64),
    /// Reads back [`PulserCommand::SetTriggerInterval`].
    QueryTriggerInterval,
    /// Width of the laser output pulse.
    SetWidth(f64),
    /// Reads back [`PulserCommand::SetWidth`].
    QueryWidth,
    /// Delay of the laser output pulse from the start of each period (from T0).
    SetDelay(f64),
    /// Reads back [`PulserCommand::SetDelay`].
    QueryDelay,
    /// Burst mode (N pulses per trigger) on, or continuous/normal mode.
    SetBurstMode(bool),
    /// Reads back [`PulserCommand::SetBurstMode`].
    QueryBurstMode,
    /// Pulses per trigger in burst mode (BNC `BCO`, DG645 `BURC`).
    SetPulsesPerTrigger(u32),
    /// Reads back [`PulserCommand::SetPulsesPerTrigger`].
    QueryPulsesPerTrigger,
    /// What starts a burst.
    SetTriggerSource(TriggerSource),
    /// Reads back [`PulserCommand::SetTriggerSource`].
    QueryTriggerSource,
    /// Threshold of the external trigger input, in volts.
    SetTriggerLevel(f64),
    /// Reads back [`PulserCommand::SetTriggerLevel`].
    QueryTriggerLevel,
    /// Active edge of the external trigger input (BNC 575 only).
    SetTriggerEdge(Edge),
    /// Reads back [`PulserCommand::SetTriggerEdge`].
    QueryTriggerEdge,
    /// Enable of the laser output channel itself (BNC 575 only; the DG645 has no per-output
    /// switch). Arming a BNC needs both this and [`PulserCommand::SetArmed`].
    SetOutputEnabled(bool),
    /// Reads back [`PulserCommand::SetOutputEnabled`].
    QueryOutputEnabled,
    /// Global arm (BNC: the run flag `:PULSE0:STATE`; DG645: `INHB 0` to arm, `INHB 1` to block
    /// all triggers). Light can only leave while this is on.
    SetArmed(bool),
    /// Reads back [`PulserCommand::SetArmed`].
    QueryArmed,
    /// `*TRG`: one software trigger, i.e. one burst of laser pulses.
    Fire,
}

impl PulserCommand {
    /// A short stable name for logs and error messages (the values stay out of it, so messages
    /// group well).
    pub fn name(&self) -> &'static str {
        use PulserCommand::*;
        match self {
            Identify => "identify",
            Reset => "reset",
            ClearErrors => "clear-errors",
            QueryLastError => "query-last-error",
            SetPeriod(_) => "set-period",
            QueryPeriod => "query-period",
            SetTriggerInterval(_) => "set-trigger-interval",
            QueryTriggerInterval => "query-trigger-interval",
            SetWidth(_) => "set-width",
            QueryWidth => "query-width",
            SetDelay(_) => "set-delay",
            QueryDelay => "query-delay",
            SetBurstMode(_) => "set-burst-mode",
            QueryBurstMode => "query-burst-mode",
            SetPulsesPerTrigger(_) => "set-pulses-per-trigger",
            QueryPulsesPerTrigger => "query-pulses-per-trigger",
            SetTriggerSource(_) => "set-trigger-source",
            QueryTriggerSource => "query-trigger-source",
            SetTriggerLevel(_) => "set-trigger-level",
            QueryTriggerLevel => "query-trigger-level",
            SetTriggerEdge(_) => "set-trigger-edge",
            QueryTriggerEdge => "query-trigger-edge",
            SetOutputEnabled(_) => "set-output-enabled",
            QueryOutputEnabled => "query-output-enabled",
            SetArmed(_) => "set-armed",
            QueryArmed => "query-armed",
            Fire => "fire",
        }
    }

    /// Whether the instrument answers with data. This decides whether a silent DG645 will say
    /// anything at all.
    pub fn is_query(&self) -> bool {
        use PulserCommand::*;
        matches!(
            self,
            Identify
                | QueryLastError
                | QueryPeriod
                | QueryTriggerInterval
                | QueryWidth
                | QueryDelay
                | QueryBurstMode
                | QueryPulsesPerTrigger
                | QueryTriggerSource
                | QueryTriggerLevel
                | QueryTriggerEdge
                | QueryOutputEnabled
                | QueryArmed
        )
    }

    /// Whether sending the line twice leaves the instrument as sending it once did. The driver may
    /// only resend such a line after a lost reply (for example a timeout where the command may or
    /// may not have arrived). Not idempotent:
    /// * [`PulserCommand::Fire`]: a second burst is a second dose of laser light.
    /// * [`PulserCommand::QueryLastError`]: every `LERR?` pops the queue, so a resend would lose the
    ///   error the first one fetched.
    /// * `SetArmed(true)`: on a BNC 575 in burst mode with the internal trigger, arming itself
    ///   emits a burst and then clears the run flag, so a resend would emit again. Disarming stays
    ///   idempotent, which the make-safe path depends on.
    pub fn is_idempotent(&self) -> bool {
        !matches!(
            self,
            PulserCommand::Fire | PulserCommand::QueryLastError | PulserCommand::SetArmed(true)
        )
    }

    /// The query that reads this setting back, so that the driver can check every setting it
    /// made instead of trusting an `ok`. `None` for queries and actions.
    pub fn readback(&self) -> Option<PulserCommand> {
        use PulserCommand::*;
        Some(match self {
            SetPeriod(_) => QueryPeriod,
            SetTriggerInterval(_) => QueryTriggerInterval,
            SetWidth(_) => QueryWidth,
            SetDelay(_) => QueryDelay,
            SetBurstMode(_) => QueryBurstMode,
            SetPulsesPerTrigger(_) => QueryPulsesPerTrigger,
            SetTriggerSource(_) => QueryTriggerSource,
            SetTriggerLevel(_) => QueryTriggerLevel,
            SetTriggerEdge(_) => QueryTriggerEdge,
            SetOutputEnabled(_) => QueryOutputEnabled,
            SetArmed(_) => QueryArmed,
            _ => return None,
        })
    }

    /// The value a faithful instrument reports when this setting is read back. The emulator
    /// answers read-backs with it, and tests use it to check that the two sides agree.
    pub fn set_value(&self) -> Option<Value> {
        use PulserCommand::*;
        Some(match *self {
            SetPeriod(t) | SetTriggerInterval(t) | SetWidth(t) | SetDelay(t) => Value::Seconds(t),
            SetBurstMode(b) | SetOutputEnabled(b) | SetArmed(b) => Value::Flag(b),
            SetPulsesPerTrigger(n) => Value::Count(n),
            SetTriggerSource(s) => Value::Trigger(s),
            SetTriggerLevel(v) => Value::Volts(v),
            SetTriggerEdge(e) => Value::Edge(e),
            _ => return None,
        })
    }
}

/// The settings of one run in the units the rig thinks in. [`Dialect::configure_commands`] turns
/// them into the dialect's list of single-line commands.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PulserSetup {
    /// Pulse spacing inside a burst (and the free-running period with the internal trigger), s.
    pub period_s: f64,
    /// Laser trigger pulse width, s.
    pub width_s: f64,
    /// Delay of the laser pulse from T0, s.
    pub delay_s: f64,
    /// Pulses per trigger (ignored with the internal trigger, which free-runs).
    pub pulses_per_trigger: u32,
    /// What starts a burst.
    pub trigger: TriggerSource,
    /// Active edge of the external input (used only with [`TriggerSource::External`]).
    pub external_edge: Edge,
    /// Threshold of the external input in volts; `None` keeps the instrument's value.
    pub trigger_level_v: Option<f64>,
}

// ------------------------------------------------------------------------------------------------
// Replies
// ------------------------------------------------------------------------------------------------

/// A decoded query answer. Values are typed according to the query that asked, so the driver
/// compares numbers, not strings in two vendors' number formats.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "type", content = "value")]
pub enum Value {
    /// A time in seconds.
    Seconds(f64),
    /// A voltage in volts.
    Volts(f64),
    /// A count.
    Count(u32),
    /// An on/off setting (burst mode, output enable, armed).
    Flag(bool),
    /// A trigger source. The BNC 575 reads back `TRIG` for both software and external, and this
    /// model reports that as [`TriggerSource::Software`].
    Trigger(TriggerSource),
    /// An external-trigger edge.
    Edge(Edge),
}

/// The four fields of an IEEE-488.2 `*IDN?` answer. They are kept verbatim, because the
/// run record should show exactly what the unit said.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Identity {
    /// First field, e.g. `Stanford Research Systems` or `BNC`.
    pub manufacturer: String,
    /// Second field, e.g. `DG645` or `575-4`.
    pub model: String,
    /// Third field (may be empty), e.g. `s/n001776`.
    pub serial: String,
    /// Fourth field and anything after it (may be empty), e.g. `ver1.14.10E`.
    pub firmware: String,
}

impl Identity {
    /// Splits a `*IDN?` line. At least the manufacturer and the model must be present, because
    /// a line without them is more likely a stray reply than an identity.
    pub fn parse(line: &str) -> Option<Identity> {
        let mut fields = line.trim().splitn(4, ',').map(str::trim);
        let manufacturer = fields.next().unwrap_or_default();
        let model = fields.next().unwrap_or_default();
        if manufacturer.is_empty() || model.is_empty() {
            return None;
        }
        Some(Identity {
            manufacturer: manufacturer.to_owned(),
            model: model.to_owned(),
            serial: fields.next().unwrap_or_default().to_owned(),
            firmware: fields.next().unwrap_or_default().to_owned(),
        })
    }

    /// The identity as one `*IDN?` line without terminator. Non-printable characters are
    /// replaced, so an emulator's configured identity cannot break the framing.
    pub fn to_line(&self) -> String {
        let clean = |s: &str| -> String {
            s.chars()
                .take(MAX_LINE_LEN / 4)
                .map(|c| if is_line_char(c) { c } else { '?' })
                .collect()
        };
        format!(
            "{},{},{},{}",
            clean(&self.manufacturer),
            clean(&self.model),
            clean(&self.serial),
            clean(&self.firmware)
        )
    }
}

/// One decoded reply line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "reply", content = "value")]
pub enum Reply {
    /// The command was accepted: BNC `ok`, or a DG645 `LERR?` answering 0 (no queued error).
    Ok,
    /// A query's value.
    Value(Value),
    /// The answer to `*IDN?`.
    Identity(Identity),
}

// ------------------------------------------------------------------------------------------------
// Errors
// ------------------------------------------------------------------------------------------------

/// Classes of failure the driver reacts to. The names match the device error kinds of the driver
/// crate, so the mapping there is one line per variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PulserErrorKind {
    /// A value was refused or is out of range: change the setting, don't retry.
    InvalidSetting,
    /// The bytes made no sense (syntax, unknown command, garbled or unexpected reply): resync the
    /// line, then maybe retry.
    Protocol,
    /// The instrument reports a fault of its own (self-test, calibration, recall).
    Device,
    /// Not allowed in the instrument's present state, or a reply is still outstanding.
    State,
    /// The dialect has no way to express the command.
    Unsupported,
}

impl PulserErrorKind {
    /// The kebab-case name used in logs and API problem types.
    pub fn as_str(self) -> &'static str {
        match self {
            PulserErrorKind::InvalidSetting => "invalid-setting",
            PulserErrorKind::Protocol => "protocol",
            PulserErrorKind::Device => "device",
            PulserErrorKind::State => "state",
            PulserErrorKind::Unsupported => "unsupported",
        }
    }
}

impl fmt::Display for PulserErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A BNC 575 `?n` reply. Each code is a variant, so a driver can match on the cause instead of
/// on a number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BncError {
    /// `?1`
    IncorrectPrefix,
    /// `?2`
    MissingKeyword,
    /// `?3`
    InvalidKeyword,
    /// `?4`
    MissingParameter,
    /// `?5`
    InvalidParameter,
    /// `?6`
    QueryOnly,
    /// `?7`
    NoQueryForm,
    /// `?8`
    UnavailableInState,
    /// `?9` (documented for the 577; the 575 drivers list only 1-8).
    OutOfBounds,
    /// A code no source lists. It is kept rather than rejected, because newer firmware may add
    /// codes.
    Unknown(u32),
}

impl BncError {
    /// Maps the number after `?`. Every number maps to something, because the instrument
    /// is the authority on what it reports.
    pub fn from_code(code: u32) -> BncError {
        use BncError::*;
        match code {
            1 => IncorrectPrefix,
            2 => MissingKeyword,
            3 => InvalidKeyword,
            4 => MissingParameter,
            5 => InvalidParameter,
            6 => QueryOnly,
            7 => NoQueryForm,
            8 => UnavailableInState,
            9 => OutOfBounds,
            other => Unknown(other),
        }
    }

    /// The number the instrument sends after `?`, also what the emulator must send back.
    pub fn code(self) -> u32 {
        use BncError::*;
        match self {
            IncorrectPrefix => 1,
            MissingKeyword => 2,
            InvalidKeyword => 3,
            MissingParameter => 4,
            InvalidParameter => 5,
            QueryOnly => 6,
            NoQueryForm => 7,
            UnavailableInState => 8,
            OutOfBounds => 9,
            Unknown(c) => c,
        }
    }

    /// (short name, meaning), both in our own words, for logs.
    pub fn describe(self) -> (&'static str, &'static str) {
        use BncError::*;
        match self {
            IncorrectPrefix => (
                "incorrect-prefix",
                "the line began with neither ':' nor '*'",
            ),
            MissingKeyword => (
                "missing-keyword",
                "a command keyword was expected but absent",
            ),
            InvalidKeyword => ("invalid-keyword", "a keyword is not one the unit knows"),
            MissingParameter => (
                "missing-parameter",
                "the command needs a parameter and got none",
            ),
            InvalidParameter => (
                "invalid-parameter",
                "the parameter is not a value the command accepts",
            ),
            QueryOnly => (
                "query-only",
                "the command exists only as a query (append '?')",
            ),
            NoQueryForm => ("no-query-form", "the command cannot be queried"),
            UnavailableInState => (
                "unavailable-in-state",
                "the command is not accepted in the unit's present state",
            ),
            OutOfBounds => (
                "out-of-bounds",
                "the parameter is outside what the module supports",
            ),
            Unknown(_) => ("unknown", "a code none of our sources documents"),
        }
    }

    /// How the driver should react.
    pub fn kind(self) -> PulserErrorKind {
        use BncError::*;
        match self {
            IncorrectPrefix | MissingKeyword | InvalidKeyword | MissingParameter | QueryOnly
            | NoQueryForm => PulserErrorKind::Protocol,
            InvalidParameter | OutOfBounds => PulserErrorKind::InvalidSetting,
            UnavailableInState => PulserErrorKind::State,
            Unknown(_) => PulserErrorKind::Device,
        }
    }
}

/// A DG645 error-queue code as `LERR?` returns it. Each documented code is a variant, so a
/// driver can match on the cause. The numbered self-test and calibration steps (40-91) share one
/// variant, because the driver's reaction is the same for all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dg645Error {
    /// 10
    IllegalValue,
    /// 11
    IllegalMode,
    /// 12
    IllegalDelay,
    /// 13
    IllegalLink,
    /// 14
    RecallFailed,
    /// 15
    NotAllowed,
    /// 16
    SelfTestFailed,
    /// 17
    AutoCalibrationFailed,
    /// 30
    LostData,
    /// 32
    NoListener,
    /// 40-91: one step of the self-test or calibration failed (the code names the step).
    DiagnosticFailure(u32),
    /// 110
    IllegalCommand,
    /// 111
    UndefinedCommand,
    /// 112
    IllegalQuery,
    /// 113
    IllegalSet,
    /// 114
    NullParameter,
    /// 115
    ExtraParameters,
    /// 116
    MissingParameters,
    /// 117
    ParameterOverflow,
    /// 118
    InvalidFloat,
    /// 120
    InvalidInteger,
    /// 121
    IntegerOverflow,
    /// 122
    InvalidHex,
    /// 126
    SyntaxError,
    /// 170
    CommunicationError,
    /// 171
    OverRun,
    /// 254
    TooManyErrors,
    /// A non-zero code no source lists. It is kept so that nothing the unit says is lost.
    Unknown(u32),
}

impl Dg645Error {
    /// Maps a `LERR?` code. `None` for 0, which means the queue is empty.
    pub fn from_code(code: u32) -> Option<Dg645Error> {
        use Dg645Error::*;
        Some(match code {
            0 => return None,
            10 => IllegalValue,
            11 => IllegalMode,
            12 => IllegalDelay,
            13 => IllegalLink,
            14 => RecallFailed,
            15 => NotAllowed,
            16 => SelfTestFailed,
            17 => AutoCalibrationFailed,
            30 => LostData,
            32 => NoListener,
            40..=91 => DiagnosticFailure(code),
            110 => IllegalCommand,
            111 => UndefinedCommand,
            112 => IllegalQuery,
            113 => IllegalSet,
            114 => NullParameter,
            115 => ExtraParameters,
            116 => MissingParameters,
            117 => ParameterOverflow,
            118 => InvalidFloat,
            120 => InvalidInteger,
            121 => IntegerOverflow,
            122 => InvalidHex,
            126 => SyntaxError,
            170 => CommunicationError,
            171 => OverRun,
            254 => TooManyErrors,
            other => Unknown(other),
        })
    }

    /// The queue code, also what the emulator must answer to `LERR?`.
    pub fn code(self) -> u32 {
        use Dg645Error::*;
        match self {
            IllegalValue => 10,
            IllegalMode => 11,
            IllegalDelay => 12,
            IllegalLink => 13,
            RecallFailed => 14,
            NotAllowed => 15,
            SelfTestFailed => 16,
            AutoCalibrationFailed => 17,
            LostData => 30,
            NoListener => 32,
            DiagnosticFailure(c) => c,
            IllegalCommand => 110,
            UndefinedCommand => 111,
            IllegalQuery => 112,
            IllegalSet => 113,
            NullParameter => 114,
            ExtraParameters => 115,
            MissingParameters => 116,
            ParameterOverflow => 117,
            InvalidFloat => 118,
            InvalidInteger => 120,
            IntegerOverflow => 121,
            InvalidHex => 122,
            SyntaxError => 126,
            CommunicationError => 170,
            OverRun => 171,
            TooManyErrors => 254,
            Unknown(c) => c,
        }
    }

    /// (short name, meaning), both in our own words, for logs.
    pub fn describe(self) -> (&'static str, &'static str) {
        use Dg645Error::*;
        match self {
            IllegalValue => ("illegal-value", "a parameter is outside its allowed range"),
            IllegalMode => (
                "illegal-mode",
                "the value is not allowed in the present mode",
            ),
            IllegalDelay => ("illegal-delay", "the requested delay cannot be set"),
            IllegalLink => (
                "illegal-link",
                "the channel reference would form an invalid link",
            ),
            RecallFailed => ("recall-failed", "stored settings could not be recalled"),
            NotAllowed => ("not-allowed", "the action is not permitted right now"),
            SelfTestFailed => ("self-test-failed", "the instrument failed its self-test"),
            AutoCalibrationFailed => (
                "auto-calibration-failed",
                "the automatic calibration did not complete",
            ),
            LostData => ("lost-data", "output was lost before the host read it"),
            NoListener => (
                "no-listener",
                "the unit had an answer but no one was reading",
            ),
            DiagnosticFailure(_) => (
                "diagnostic-failure",
                "one internal self-test or calibration step failed",
            ),
            IllegalCommand => ("illegal-command", "the command is not valid here"),
            UndefinedCommand => ("undefined-command", "no such command"),
            IllegalQuery => ("illegal-query", "the command has no query form"),
            IllegalSet => ("illegal-set", "the command can only be queried"),
            NullParameter => ("null-parameter", "a parameter was empty"),
            ExtraParameters => ("extra-parameters", "more parameters than the command takes"),
            MissingParameters => (
                "missing-parameters",
                "fewer parameters than the command needs",
            ),
            ParameterOverflow => (
                "parameter-overflow",
                "a parameter was too long for the input buffer",
            ),
            InvalidFloat => ("invalid-float", "a parameter is not a valid number"),
            InvalidInteger => ("invalid-integer", "a parameter is not a valid integer"),
            IntegerOverflow => ("integer-overflow", "an integer parameter is too large"),
            InvalidHex => ("invalid-hex", "a parameter is not valid hexadecimal"),
            SyntaxError => ("syntax-error", "the line could not be parsed"),
            CommunicationError => (
                "communication-error",
                "the interface reported a transmission fault",
            ),
            OverRun => (
                "over-run",
                "input arrived faster than the unit could take it",
            ),
            TooManyErrors => (
                "too-many-errors",
                "the error queue overflowed and earlier errors were lost",
            ),
            Unknown(_) => ("unknown", "a code none of our sources documents"),
        }
    }

    /// How the driver should react.
    pub fn kind(self) -> PulserErrorKind {
        use Dg645Error::*;
        match self {
            IllegalValue | IllegalDelay | IllegalLink | IntegerOverflow => {
                PulserErrorKind::InvalidSetting
            }
            IllegalMode | NotAllowed => PulserErrorKind::State,
            RecallFailed
            | SelfTestFailed
            | AutoCalibrationFailed
            | DiagnosticFailure(_)
            | Unknown(_) => PulserErrorKind::Device,
            LostData | NoListener | IllegalCommand | UndefinedCommand | IllegalQuery
            | IllegalSet | NullParameter | ExtraParameters | MissingParameters
            | ParameterOverflow | InvalidFloat | InvalidInteger | InvalidHex | SyntaxError
            | CommunicationError | OverRun | TooManyErrors => PulserErrorKind::Protocol,
        }
    }
}

/// An error the instrument itself reported, tagged with the dialect, because the same number
/// means different things on the two units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "dialect", content = "error")]
pub enum InstrumentError {
    /// A BNC 575 `?n`.
    Bnc575(BncError),
    /// A DG645 `LERR?` code.
    Dg645(Dg645Error),
}

impl InstrumentError {
    /// The instrument's own number, for the run record and for the emulator's answer.
    pub fn code(self) -> u32 {
        match self {
            InstrumentError::Bnc575(e) => e.code(),
            InstrumentError::Dg645(e) => e.code(),
        }
    }

    /// Short name of the cause.
    pub fn name(self) -> &'static str {
        match self {
            InstrumentError::Bnc575(e) => e.describe().0,
            InstrumentError::Dg645(e) => e.describe().0,
        }
    }

    /// One-sentence meaning of the cause.
    pub fn meaning(self) -> &'static str {
        match self {
            InstrumentError::Bnc575(e) => e.describe().1,
            InstrumentError::Dg645(e) => e.describe().1,
        }
    }

    /// How the driver should react.
    pub fn kind(self) -> PulserErrorKind {
        match self {
            InstrumentError::Bnc575(e) => e.kind(),
            InstrumentError::Dg645(e) => e.kind(),
        }
    }
}

impl fmt::Display for InstrumentError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            InstrumentError::Bnc575(_) => write!(
                f,
                "BNC 575 error ?{} ({}): {}",
                self.code(),
                self.name(),
                self.meaning()
            ),
            InstrumentError::Dg645(_) => write!(
                f,
                "DG645 error {} ({}): {}",
                self.code(),
                self.name(),
                self.meaning()
            ),
        }
    }
}

impl std::error::Error for InstrumentError {}

/// Everything that can go wrong between a [`PulserCommand`] and its decoded [`Reply`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PulserProtocolError {
    /// The instrument answered with an error of its own.
    #[error("{0}")]
    Instrument(#[from] InstrumentError),
    /// A value cannot be put on the wire (not finite, out of the encodable range, zero count).
    #[error("{setting} = {value} cannot be sent: {reason}")]
    InvalidValue {
        /// Which setting.
        setting: &'static str,
        /// The offending value, as text.
        value: String,
        /// Why not.
        reason: &'static str,
    },
    /// The dialect has no wire form for the command.
    #[error("the {dialect} has no form of {command}: {reason}")]
    Unsupported {
        /// Dialect name.
        dialect: &'static str,
        /// Command name.
        command: &'static str,
        /// Why, and what to use instead.
        reason: &'static str,
    },
    /// A line arrived, but it is not a valid answer to the command that was sent.
    #[error("unexpected reply to {command} (expected {expected}): {line:?}")]
    UnexpectedReply {
        /// Command name.
        command: &'static str,
        /// What would have been acceptable.
        expected: &'static str,
        /// The start of the offending line.
        line: String,
    },
    /// A line arrived while no answer was expected (e.g. a late reply to an abandoned command).
    #[error("line received while no reply was expected: {line:?}")]
    Unsolicited {
        /// The start of the offending line.
        line: String,
    },
    /// A line exceeded [`MAX_LINE_LEN`]; its bytes up to the next terminator are discarded.
    #[error("reply line longer than {limit} bytes")]
    LineTooLong {
        /// The limit in force.
        limit: usize,
    },
    /// More than [`MAX_QUEUED_LINES`] complete lines piled up unread, so newer ones were
    /// dropped.
    #[error("more than {limit} unread lines; later lines were dropped")]
    TooManyLines {
        /// The limit in force.
        limit: usize,
    },
    /// A line held bytes that are not printable ASCII (line noise, wrong baud rate).
    #[error("line of {len} bytes holds non-printable or non-ASCII bytes (wrong baud rate?)")]
    NotText {
        /// Length of the line in bytes.
        len: usize,
    },
    /// A new command was started before the previous one's reply was read or abandoned.
    #[error("reply to {command} is still outstanding")]
    ReplyPending {
        /// The command still waiting.
        command: &'static str,
    },
}

impl PulserProtocolError {
    /// How the driver should react.
    pub fn kind(&self) -> PulserErrorKind {
        use PulserProtocolError::*;
        match self {
            Instrument(e) => e.kind(),
            InvalidValue { .. } => PulserErrorKind::InvalidSetting,
            Unsupported { .. } => PulserErrorKind::Unsupported,
            UnexpectedReply { .. }
            | Unsolicited { .. }
            | LineTooLong { .. }
            | TooManyLines { .. }
            | NotText { .. } => PulserErrorKind::Protocol,
            ReplyPending { .. } => PulserErrorKind::State,
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Dialects
// ------------------------------------------------------------------------------------------------

/// Which command language is spoken on the port.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dialect {
    /// BNC 575 family. `echo` says whether the unit echoes each command line (serial/USB only).
    /// The host side tolerates one echoed line either way, because echo may be on or off at
    /// connect time. The flag makes the emulator echo, and it documents the configuration.
    Bnc575 {
        /// Whether the unit echoes command lines.
        echo: bool,
    },
    /// SRS DG645.
    Dg645,
}

/// Which sign a time may have, for encode-time checks.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Sign {
    Positive,
    Any,
}

/// The settable quantities of the model, which let the parsers share one set/query table.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Setting {
    Period,
    TriggerInterval,
    Width,
    Delay,
    BurstMode,
    Count,
    TriggerSource,
    Level,
    Edge,
    OutputEnabled,
    Armed,
}

impl Setting {
    fn query(self) -> PulserCommand {
        use PulserCommand::*;
        match self {
            Setting::Period => QueryPeriod,
            Setting::TriggerInterval => QueryTriggerInterval,
            Setting::Width => QueryWidth,
            Setting::Delay => QueryDelay,
            Setting::BurstMode => QueryBurstMode,
            Setting::Count => QueryPulsesPerTrigger,
            Setting::TriggerSource => QueryTriggerSource,
            Setting::Level => QueryTriggerLevel,
            Setting::Edge => QueryTriggerEdge,
            Setting::OutputEnabled => QueryOutputEnabled,
            Setting::Armed => QueryArmed,
        }
    }
}

impl Dialect {
    /// Human name, used in messages.
    pub fn name(&self) -> &'static str {
        match self {
            Dialect::Bnc575 { .. } => "BNC 575",
            Dialect::Dg645 => "DG645",
        }
    }

    /// The instrument's time step, used as the tolerance when a read-back is compared with what
    /// was set. DG645: 5 ps. BNC 575: 5 ns, the coarsest figure any source assumes (unverified,
    /// so the check may be looser than the hardware).
    pub fn time_resolution_s(&self) -> f64 {
        match self {
            Dialect::Bnc575 { .. } => 5.0e-9,
            Dialect::Dg645 => 5.0e-12,
        }
    }

    /// The line terminator this host sends: BNC requires CR LF, DG645 takes LF.
    pub fn command_terminator(&self) -> &'static [u8] {
        match self {
            Dialect::Bnc575 { .. } => b"\r\n",
            Dialect::Dg645 => b"\n",
        }
    }

    fn unsupported(&self, cmd: &PulserCommand, reason: &'static str) -> PulserProtocolError {
        PulserProtocolError::Unsupported {
            dialect: self.name(),
            command: cmd.name(),
            reason,
        }
    }

    /// The exact bytes for one command, terminator included. Values that cannot be represented
    /// faithfully (NaN, infinities, beyond [`MAX_SECONDS`], a zero count, a period that rounds to
    /// 0 ps) are refused here, before they can reach the instrument.
    pub fn encode(&self, cmd: &PulserCommand) -> Result<Vec<u8>, PulserProtocolError> {
        let mut text = match self {
            Dialect::Bnc575 { .. } => self.encode_bnc(cmd)?,
            Dialect::Dg645 => self.encode_dg645(cmd)?,
        };
        text.push_str(match self {
            Dialect::Bnc575 { .. } => "\r\n",
            Dialect::Dg645 => "\n",
        });
        Ok(text.into_bytes())
    }

    fn encode_bnc(&self, cmd: &PulserCommand) -> Result<String, PulserProtocolError> {
        use PulserCommand::*;
        let on_off = |b: bool| if b { "ON" } else { "OFF" };
        Ok(match *cmd {
            Identify => "*IDN?".to_owned(),
            Reset => "*RST".to_owned(),
            ClearErrors | QueryLastError => {
                return Err(self.unsupported(
                    cmd,
                    "the BNC 575 reports every error inline as ?n and keeps no error queue",
                ))
            }
            SetPeriod(t) => format!(":PULSE0:PER {}", seconds_arg("period", t, Sign::Positive)?),
            QueryPeriod => ":PULSE0:PER?".to_owned(),
            SetTriggerInterval(_) | QueryTriggerInterval => {
                return Err(self.unsupported(
                    cmd,
                    "the BNC 575's internal repetition period is its system period (set-period)",
                ))
            }
            SetWidth(t) => format!(":PULSE1:WIDT {}", seconds_arg("width", t, Sign::Positive)?),
            QueryWidth => ":PULSE1:WIDT?".to_owned(),
            SetDelay(t) => format!(":PULSE1:DELAY {}", seconds_arg("delay", t, Sign::Any)?),
            QueryDelay => ":PULSE1:DELAY?".to_owned(),
            SetBurstMode(b) => format!(":PULSE0:MODE {}", if b { "BURS" } else { "NORM" }),
            QueryBurstMode => ":PULSE0:MODE?".to_owned(),
            SetPulsesPerTrigger(n) => format!(":PULSE0:BCO {}", count_arg(n)?),
            QueryPulsesPerTrigger => ":PULSE0:BCO?".to_owned(),
            SetTriggerSource(s) => format!(":PULSE0:TRIG:MODE {}", bnc_trigger_word(s)),
            QueryTriggerSource => ":PULSE0:TRIG:MODE?".to_owned(),
            SetTriggerLevel(v) => format!(":PULSE0:TRIG:LEV {}", volts_arg(v)?),
            QueryTriggerLevel => ":PULSE0:TRIG:LEV?".to_owned(),
            SetTriggerEdge(e) => format!(":PULSE0:TRIG:EDGE {}", bnc_edge_word(e)),
            QueryTriggerEdge => ":PULSE0:TRIG:EDGE?".to_owned(),
            SetOutputEnabled(b) => format!(":PULSE1:STATE {}", on_off(b)),
            QueryOutputEnabled => ":PULSE1:STATE?".to_owned(),
            SetArmed(b) => format!(":PULSE0:STATE {}", on_off(b)),
            QueryArmed => ":PULSE0:STATE?".to_owned(),
            Fire => "*TRG".to_owned(),
        })
    }

    fn encode_dg645(&self, cmd: &PulserCommand) -> Result<String, PulserProtocolError> {
        use PulserCommand::*;
        let bit = |b: bool| if b { "1" } else { "0" };
        Ok(match *cmd {
            Identify => "*IDN?".to_owned(),
            Reset => "*RST".to_owned(),
            ClearErrors => "*CLS".to_owned(),
            QueryLastError => "LERR?".to_owned(),
            SetPeriod(t) => format!("BURP {}", seconds_arg("period", t, Sign::Positive)?),
            QueryPeriod => "BURP?".to_owned(),
            SetTriggerInterval(t) => format!("TRAT {}", rate_arg(t)?),
            QueryTriggerInterval => "TRAT?".to_owned(),
            SetWidth(t) => format!("DLAY 3,2,{}", seconds_arg("width", t, Sign::Positive)?),
            QueryWidth => "DLAY? 3".to_owned(),
            SetDelay(t) => format!("DLAY 2,0,{}", seconds_arg("delay", t, Sign::Any)?),
            QueryDelay => "DLAY? 2".to_owned(),
            SetBurstMode(b) => format!("BURM {}", bit(b)),
            QueryBurstMode => "BURM?".to_owned(),
            SetPulsesPerTrigger(n) => format!("BURC {}", count_arg(n)?),
            QueryPulsesPerTrigger => "BURC?".to_owned(),
            SetTriggerSource(s) => format!("TSRC {}", dg645_trigger_code(s)),
            QueryTriggerSource => "TSRC?".to_owned(),
            SetTriggerLevel(v) => format!("TLVL {}", volts_arg(v)?),
            QueryTriggerLevel => "TLVL?".to_owned(),
            SetTriggerEdge(_) | QueryTriggerEdge => {
                return Err(self.unsupported(
                    cmd,
                    "the DG645 folds the edge into its trigger-source code; this model uses the \
                     rising edge (TSRC 1)",
                ))
            }
            SetOutputEnabled(_) | QueryOutputEnabled => {
                return Err(self.unsupported(
                    cmd,
                    "the DG645 has no per-output switch; set-armed maps to its inhibit (INHB)",
                ))
            }
            SetArmed(b) => format!("INHB {}", if b { "0" } else { "1" }),
            QueryArmed => "INHB?".to_owned(),
            Fire => "*TRG".to_owned(),
        })
    }

    /// Whether the instrument sends any line in answer to `cmd`. The BNC 575 answers everything;
    /// the DG645 answers only queries.
    pub fn expects_reply(&self, cmd: &PulserCommand) -> bool {
        match self {
            Dialect::Bnc575 { .. } => true,
            Dialect::Dg645 => cmd.is_query(),
        }
    }

    /// What to send after `cmd` to learn whether it was accepted: `LERR?` after every silent
    /// DG645 command, nothing for the BNC 575, whose reply already says.
    pub fn confirm_command(&self, cmd: &PulserCommand) -> Option<PulserCommand> {
        if self.expects_reply(cmd) {
            None
        } else {
            Some(PulserCommand::QueryLastError)
        }
    }

    /// Whether `line` is the instrument echoing `cmd` back rather than answering it. The text may
    /// differ from what was sent (short forms, case, digits) and still count, as long as it
    /// names the same command and values. BNC replies never begin with `:` or `*`, so nothing
    /// that is one can be mistaken for the other. Always false for the DG645, which does not echo.
    pub fn is_echo(&self, cmd: &PulserCommand, line: &str) -> bool {
        if matches!(self, Dialect::Dg645) {
            return false;
        }
        let t = line.trim();
        if !(t.starts_with(':') || t.starts_with('*')) {
            return false;
        }
        match self.parse_command(t) {
            Ok(parsed) => self.equivalent(&parsed, cmd),
            Err(_) => false,
        }
    }

    /// Decodes the one reply line to `cmd` (without terminator, echo already skipped).
    /// Instrument errors come back as [`PulserProtocolError::Instrument`]. This includes a DG645
    /// `LERR?` answer other than 0, so after a silent set, `Ok(Reply::Ok)` from the `LERR?` means
    /// the set was accepted.
    pub fn parse_reply(
        &self,
        cmd: &PulserCommand,
        line: &str,
    ) -> Result<Reply, PulserProtocolError> {
        if line.len() > MAX_LINE_LEN {
            return Err(PulserProtocolError::LineTooLong {
                limit: MAX_LINE_LEN,
            });
        }
        let t = line.trim();
        match self {
            Dialect::Bnc575 { .. } => parse_bnc_reply(cmd, t),
            Dialect::Dg645 => parse_dg645_reply(cmd, t),
        }
    }

    /// The representative of `cmd` among the commands that produce the same bytes. On the BNC
    /// 575, software and external triggering are one wire state (`TRIG`), and this model
    /// represents it as software.
    pub fn canonical(&self, cmd: &PulserCommand) -> PulserCommand {
        match (self, cmd) {
            (Dialect::Bnc575 { .. }, PulserCommand::SetTriggerSource(TriggerSource::External)) => {
                PulserCommand::SetTriggerSource(TriggerSource::Software)
            }
            _ => *cmd,
        }
    }

    /// Whether two commands put the same thing on the wire, with values equal to within the
    /// formatting resolution (1 ps, 5 mV, 12 significant digits of a rate). Echo detection and
    /// the round-trip tests rely on it.
    pub fn equivalent(&self, a: &PulserCommand, b: &PulserCommand) -> bool {
        use PulserCommand::*;
        let (a, b) = (self.canonical(a), self.canonical(b));
        match (a, b) {
            (SetPeriod(x), SetPeriod(y))
            | (SetWidth(x), SetWidth(y))
            | (SetDelay(x), SetDelay(y)) => {
                close(x, y, 0.5e-12 + 8.0 * f64::EPSILON * x.abs().max(y.abs()))
            }
            (SetTriggerInterval(x), SetTriggerInterval(y)) => {
                close(x, y, 1.0e-10 * x.abs().max(y.abs()))
            }
            (SetTriggerLevel(x), SetTriggerLevel(y)) => close(x, y, 0.005 + 1.0e-9),
            _ => a == b,
        }
    }

    /// Whether `reply` (the answer to `set.readback()`) shows that `set` took effect, with the
    /// instrument's own rounding allowed for. It is false for any reply that is not a value of the
    /// right type.
    pub fn confirms(&self, set: &PulserCommand, reply: &Reply) -> bool {
        use PulserCommand::*;
        let Reply::Value(v) = reply else {
            return false;
        };
        let res = self.time_resolution_s();
        match (self.canonical(set), *v) {
            (SetPeriod(x), Value::Seconds(y))
            | (SetWidth(x), Value::Seconds(y))
            | (SetDelay(x), Value::Seconds(y)) => close(x, y, res * 1.001),
            (SetTriggerInterval(x), Value::Seconds(y)) => {
                // TRAT is set and read as a rate, with 1 uHz steps, so it is compared as a rate.
                x > 0.0 && y > 0.0 && close(1.0 / x, 1.0 / y, 1.0e-6 + 1.0e-9 / x)
            }
            (SetTriggerLevel(x), Value::Volts(y)) => close(x, y, 0.01 + 1.0e-9),
            (SetPulsesPerTrigger(n), Value::Count(m)) => n == m,
            (SetBurstMode(a), Value::Flag(b))
            | (SetOutputEnabled(a), Value::Flag(b))
            | (SetArmed(a), Value::Flag(b)) => a == b,
            (SetTriggerSource(a), Value::Trigger(b)) => {
                self.canonical(&SetTriggerSource(a)) == self.canonical(&SetTriggerSource(b))
            }
            (SetTriggerEdge(a), Value::Edge(b)) => a == b,
            _ => false,
        }
    }

    /// Whether an identity belongs to an instrument that speaks this dialect. This lets a probe
    /// with `*IDN?` tell a wrongly configured port from a working one. BNC: manufacturer `BNC`,
    /// `Berkeley Nucleonics` or `Quantum Composers`/`QC` (same command family). DG645:
    /// manufacturer `Stanford Research Systems` and model `DG645`.
    pub fn recognises(&self, id: &Identity) -> bool {
        let maker = id.manufacturer.to_ascii_uppercase();
        match self {
            Dialect::Bnc575 { .. } => {
                maker.contains("BNC")
                    || maker.contains("BERKELEY")
                    || maker.contains("QUANTUM COMPOSERS")
                    || maker == "QC"
            }
            Dialect::Dg645 => {
                maker.contains("STANFORD") && id.model.to_ascii_uppercase().contains("DG645")
            }
        }
    }

    /// What to send right after opening the port: the identity probe, and on the DG645 a
    /// `*CLS`, so that the error queue only holds errors from our own commands.
    pub fn connect_commands(&self) -> Vec<PulserCommand> {
        match self {
            Dialect::Bnc575 { .. } => vec![PulserCommand::Identify],
            Dialect::Dg645 => vec![PulserCommand::Identify, PulserCommand::ClearErrors],
        }
    }

    /// The ordered set commands that apply `setup`. Each is one line with a read-back. Every
    /// line is encoded once here, so a value the wire cannot carry fails before anything is sent.
    /// The pulser must already be disarmed.
    pub fn configure_commands(
        &self,
        setup: &PulserSetup,
    ) -> Result<Vec<PulserCommand>, PulserProtocolError> {
        use PulserCommand::*;
        let mut out = Vec::with_capacity(10);
        match setup.trigger {
            TriggerSource::Internal => {
                out.push(SetBurstMode(false));
                match self {
                    Dialect::Bnc575 { .. } => out.push(SetPeriod(setup.period_s)),
                    Dialect::Dg645 => out.push(SetTriggerInterval(setup.period_s)),
                }
            }
            TriggerSource::Software | TriggerSource::External => {
                out.push(SetBurstMode(true));
                out.push(SetPulsesPerTrigger(setup.pulses_per_trigger));
                out.push(SetPeriod(setup.period_s));
            }
        }
        out.push(SetDelay(setup.delay_s));
        out.push(SetWidth(setup.width_s));
        out.push(SetTriggerSource(setup.trigger));
        if setup.trigger == TriggerSource::External {
            match (self, setup.external_edge) {
                (Dialect::Bnc575 { .. }, edge) => out.push(SetTriggerEdge(edge)),
                (Dialect::Dg645, Edge::Rising) => {}
                (Dialect::Dg645, Edge::Falling) => {
                    return Err(self.unsupported(
                        &SetTriggerEdge(Edge::Falling),
                        "this model drives the DG645's external input on the rising edge only",
                    ))
                }
            }
            if let Some(level) = setup.trigger_level_v {
                out.push(SetTriggerLevel(level));
            }
        }
        for cmd in &out {
            self.encode(cmd)?;
        }
        Ok(out)
    }

    /// The commands that let light out, in order. The BNC needs its laser channel enabled before
    /// the run flag; the DG645 only lifts its trigger inhibit.
    pub fn arm_commands(&self) -> Vec<PulserCommand> {
        match self {
            Dialect::Bnc575 { .. } => vec![
                PulserCommand::SetOutputEnabled(true),
                PulserCommand::SetArmed(true),
            ],
            Dialect::Dg645 => vec![PulserCommand::SetArmed(true)],
        }
    }

    /// The commands that stop light, in order. Stopping the run first ends emission with the
    /// first line sent; turning the channel off afterwards is a second, independent barrier. All
    /// of them are idempotent, so make-safe can resend them freely.
    pub fn disarm_commands(&self) -> Vec<PulserCommand> {
        match self {
            Dialect::Bnc575 { .. } => vec![
                PulserCommand::SetArmed(false),
                PulserCommand::SetOutputEnabled(false),
            ],
            Dialect::Dg645 => vec![PulserCommand::SetArmed(false)],
        }
    }

    // --------------------------------------------------------------------------------------------
    // Emulator side
    // --------------------------------------------------------------------------------------------

    /// Decodes a line that a host sent (terminator removed): the inverse of [`Dialect::encode`],
    /// for the emulator. It accepts the forms the instrument accepts (BNC: long or short keywords
    /// in any case; numbers with or without exponent). The error is the one the instrument
    /// would report (`?n`, or the code the DG645 queues). Only the subset this model uses is
    /// understood; any other valid command is reported as an unknown keyword or command.
    /// Values are checked for syntax only; range checks belong to the emulated instrument.
    pub fn parse_command(&self, line: &str) -> Result<PulserCommand, InstrumentError> {
        match self {
            Dialect::Bnc575 { .. } => parse_bnc_command(line).map_err(InstrumentError::Bnc575),
            Dialect::Dg645 => parse_dg645_command(line).map_err(InstrumentError::Dg645),
        }
    }

    /// The echo of a received line, as the BNC 575 sends it when echo is on (empty otherwise).
    /// The emulator sends it before [`Dialect::encode_reply`].
    pub fn encode_echo(&self, received_line: &str) -> Vec<u8> {
        match self {
            Dialect::Bnc575 { echo: true } => {
                let mut out: Vec<u8> = received_line
                    .bytes()
                    .take(MAX_LINE_LEN)
                    .filter(|b| *b != b'\r' && *b != b'\n')
                    .collect();
                out.extend_from_slice(b"\r\n");
                out
            }
            _ => Vec::new(),
        }
    }

    /// What the instrument answers to `cmd` (`None` when the line could not be parsed), given the
    /// emulator's outcome:
    /// * BNC 575: always one line, `ok`, the value, the identity or `?n`.
    /// * DG645: nothing for a set or an unparsed line (the emulator queues the error itself);
    ///   for `LERR?`, the outcome's code, or `0` for `Ok`; for other queries, the value, or
    ///   nothing on error (the DG645 stays silent and queues the error).
    ///
    /// Replies end in CR LF on both units.
    pub fn encode_reply(
        &self,
        cmd: Option<&PulserCommand>,
        outcome: &Result<Reply, InstrumentError>,
    ) -> Vec<u8> {
        let body = match self {
            Dialect::Bnc575 { .. } => match outcome {
                Err(e) => format!("?{}", e.code()),
                Ok(Reply::Ok) => "ok".to_owned(),
                Ok(Reply::Value(v)) => bnc_value_text(cmd, v),
                Ok(Reply::Identity(id)) => id.to_line(),
            },
            Dialect::Dg645 => {
                let Some(cmd) = cmd else {
                    return Vec::new();
                };
                if !cmd.is_query() {
                    return Vec::new();
                }
                match (cmd, outcome) {
                    (PulserCommand::QueryLastError, Ok(_)) => "0".to_owned(),
                    (PulserCommand::QueryLastError, Err(e)) => e.code().to_string(),
                    (_, Err(_)) | (_, Ok(Reply::Ok)) => return Vec::new(),
                    (_, Ok(Reply::Value(v))) => dg645_value_text(cmd, v),
                    (_, Ok(Reply::Identity(id))) => id.to_line(),
                }
            }
        };
        let mut out = body.into_bytes();
        out.extend_from_slice(b"\r\n");
        out
    }
}

// ------------------------------------------------------------------------------------------------
// Number formatting and parsing
// ------------------------------------------------------------------------------------------------

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Fixed-point text with `decimals` places, never in exponent form, and without a "-0".
fn fixed(x: f64, decimals: usize) -> String {
    let s = format!("{:.*}", decimals, x);
    match s.strip_prefix('-') {
        Some(rest) if rest.bytes().all(|b| b == b'0' || b == b'.') => rest.to_owned(),
        _ => s,
    }
}

/// Like [`fixed`] but with an explicit `+` on non-negative values, the DG645's answer style.
fn signed_fixed(x: f64, decimals: usize) -> String {
    let s = fixed(x, decimals);
    if s.starts_with('-') {
        s
    } else {
        format!("+{s}")
    }
}

fn seconds_arg(setting: &'static str, t: f64, sign: Sign) -> Result<String, PulserProtocolError> {
    let bad = |reason| PulserProtocolError::InvalidValue {
        setting,
        value: format!("{t:e} s"),
        reason,
    };
    if !t.is_finite() {
        return Err(bad("not a finite number"));
    }
    if t.abs() > MAX_SECONDS {
        return Err(bad("more than 10000 s in magnitude"));
    }
    if sign == Sign::Positive && t < 1.0e-12 {
        return Err(bad("must be at least 1 ps"));
    }
    Ok(fixed(t, TIME_DECIMALS))
}

fn volts_arg(v: f64) -> Result<String, PulserProtocolError> {
    let bad = |reason| PulserProtocolError::InvalidValue {
        setting: "trigger level",
        value: format!("{v:e} V"),
        reason,
    };
    if !v.is_finite() {
        return Err(bad("not a finite number"));
    }
    if v.abs() > MAX_VOLTS {
        return Err(bad("more than 100 V in magnitude"));
    }
    Ok(fixed(v, VOLT_DECIMALS))
}

fn count_arg(n: u32) -> Result<String, PulserProtocolError> {
    if n == 0 {
        return Err(PulserProtocolError::InvalidValue {
            setting: "pulses per trigger",
            value: "0".to_owned(),
            reason: "a burst needs at least one pulse",
        });
    }
    Ok(n.to_string())
}

/// A rate in Hz with twelve significant digits and no exponent, for a trigger interval `t`.
fn rate_text(t: f64) -> Option<String> {
    if !(t.is_finite() && (MIN_TRIGGER_INTERVAL_S..=MAX_SECONDS).contains(&t)) {
        return None;
    }
    let hz = 1.0 / t;
    let magnitude = hz.log10().floor() as i32;
    let decimals = (11 - magnitude).clamp(0, 15) as usize;
    Some(fixed(hz, decimals))
}

fn rate_arg(t: f64) -> Result<String, PulserProtocolError> {
    rate_text(t).ok_or_else(|| PulserProtocolError::InvalidValue {
        setting: "trigger interval",
        value: format!("{t:e} s"),
        reason: "must be a finite interval between 1 ns and 10000 s",
    })
}

/// A decimal number as either instrument writes or accepts it: optional sign, digits, optional
/// fraction and exponent. Words such as `inf` or `nan`, which Rust's parser would accept, are
/// rejected.
fn parse_number(s: &str) -> Option<f64> {
    let s = s.trim();
    if s.is_empty()
        || s.len() > 40
        || !s.bytes().any(|b| b.is_ascii_digit())
        || !s
            .bytes()
            .all(|b| b.is_ascii_digit() || matches!(b, b'+' | b'-' | b'.' | b'e' | b'E'))
    {
        return None;
    }
    s.parse::<f64>().ok().filter(|x| x.is_finite())
}

/// Outcome of reading an unsigned integer, keeping "not a number" apart from "too big" because
/// the DG645 reports them differently.
enum IntError {
    Invalid,
    Overflow,
}

fn parse_uint(s: &str) -> Result<u32, IntError> {
    let s = s.trim();
    let digits = s.strip_prefix('+').unwrap_or(s);
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(IntError::Invalid);
    }
    digits.parse::<u32>().map_err(|_| IntError::Overflow)
}

fn snippet(line: &str) -> String {
    line.chars().take(SNIPPET_CHARS).collect()
}

fn is_line_char(c: char) -> bool {
    c == '\t' || (' '..='~').contains(&c)
}

fn unexpected(cmd: &PulserCommand, expected: &'static str, line: &str) -> PulserProtocolError {
    PulserProtocolError::UnexpectedReply {
        command: cmd.name(),
        expected,
        line: snippet(line),
    }
}

// ------------------------------------------------------------------------------------------------
// BNC 575 details
// ------------------------------------------------------------------------------------------------

fn bnc_trigger_word(s: TriggerSource) -> &'static str {
    match s {
        TriggerSource::Internal => "DIS",
        TriggerSource::Software | TriggerSource::External => "TRIG",
    }
}

fn bnc_edge_word(e: Edge) -> &'static str {
    match e {
        Edge::Rising => "RIS",
        Edge::Falling => "FALL",
    }
}

fn word_is(s: &str, short: &str, long: &str) -> bool {
    s.eq_ignore_ascii_case(short) || s.eq_ignore_ascii_case(long)
}

fn bnc_flag(s: &str) -> Option<bool> {
    if word_is(s, "ON", "1") {
        Some(true)
    } else if word_is(s, "OFF", "0") {
        Some(false)
    } else {
        None
    }
}

fn parse_bnc_reply(cmd: &PulserCommand, t: &str) -> Result<Reply, PulserProtocolError> {
    use PulserCommand::*;
    if let Some(rest) = t.strip_prefix('?') {
        return match parse_uint(rest) {
            Ok(code) => Err(InstrumentError::Bnc575(BncError::from_code(code)).into()),
            Err(_) => Err(unexpected(cmd, "an error code after '?'", t)),
        };
    }
    if !cmd.is_query() {
        return if t.eq_ignore_ascii_case("ok") {
            Ok(Reply::Ok)
        } else {
            Err(unexpected(cmd, "ok or ?n", t))
        };
    }
    let value = match cmd {
        Identify => {
            return Identity::parse(t)
                .map(Reply::Identity)
                .ok_or_else(|| unexpected(cmd, "a comma-separated identity", t))
        }
        QueryPeriod | QueryWidth | QueryDelay => parse_number(t)
            .map(Value::Seconds)
            .ok_or_else(|| unexpected(cmd, "a time in seconds", t))?,
        QueryTriggerLevel => parse_number(t)
            .map(Value::Volts)
            .ok_or_else(|| unexpected(cmd, "a level in volts", t))?,
        QueryPulsesPerTrigger => parse_uint(t)
            .map(Value::Count)
            .map_err(|_| unexpected(cmd, "a pulse count", t))?,
        QueryBurstMode => {
            if word_is(t, "BURS", "BURST") {
                Value::Flag(true)
            } else if word_is(t, "NORM", "NORMAL") {
                Value::Flag(false)
            } else {
                return Err(unexpected(
                    cmd,
                    "BURS or NORM (other modes are not modelled)",
                    t,
                ));
            }
        }
        QueryTriggerSource => {
            if word_is(t, "DIS", "DISABLE") {
                Value::Trigger(TriggerSource::Internal)
            } else if word_is(t, "TRIG", "TRIGGER") {
                Value::Trigger(TriggerSource::Software)
            } else {
                return Err(unexpected(
                    cmd,
                    "DIS or TRIG (other modes are not modelled)",
                    t,
                ));
            }
        }
        QueryTriggerEdge => {
            if word_is(t, "RIS", "RISING") {
                Value::Edge(Edge::Rising)
            } else if word_is(t, "FALL", "FALLING") {
                Value::Edge(Edge::Falling)
            } else {
                return Err(unexpected(cmd, "RIS or FALL", t));
            }
        }
        QueryOutputEnabled | QueryArmed => bnc_flag(t)
            .map(Value::Flag)
            .ok_or_else(|| unexpected(cmd, "1 or 0", t))?,
        _ => return Err(unexpected(cmd, "nothing: the BNC 575 has no such query", t)),
    };
    Ok(Reply::Value(value))
}

fn bnc_value_text(cmd: Option<&PulserCommand>, v: &Value) -> String {
    match *v {
        Value::Seconds(t) => fixed(t, TIME_DECIMALS),
        Value::Volts(x) => fixed(x, VOLT_DECIMALS),
        Value::Count(n) => n.to_string(),
        Value::Flag(b) => match cmd {
            Some(PulserCommand::QueryBurstMode) => if b { "BURS" } else { "NORM" }.to_owned(),
            _ => if b { "1" } else { "0" }.to_owned(),
        },
        Value::Trigger(s) => bnc_trigger_word(s).to_owned(),
        Value::Edge(e) => bnc_edge_word(e).to_owned(),
    }
}

fn parse_bnc_command(line: &str) -> Result<PulserCommand, BncError> {
    use PulserCommand::*;
    if line.len() > MAX_LINE_LEN {
        return Err(BncError::InvalidParameter);
    }
    let t = line.trim();
    if t.is_empty() {
        return Err(BncError::MissingKeyword);
    }
    let (header, param) = match t.split_once(|c: char| c.is_ascii_whitespace()) {
        Some((h, p)) => (h, Some(p.trim()).filter(|p| !p.is_empty())),
        None => (t, None),
    };
    let (header, query) = match header.strip_suffix('?') {
        Some(h) => (h, true),
        None => (header, false),
    };
    let no_param = |cmd: PulserCommand| match param {
        None => Ok(cmd),
        Some(_) => Err(BncError::InvalidParameter),
    };

    if let Some(word) = header.strip_prefix('*') {
        let upper = word.to_ascii_uppercase();
        return match (upper.as_str(), query) {
            ("", _) => Err(BncError::MissingKeyword),
            ("IDN", true) => no_param(Identify),
            ("IDN", false) => Err(BncError::QueryOnly),
            ("RST", false) => no_param(Reset),
            ("TRG", false) => no_param(Fire),
            ("RST" | "TRG", true) => Err(BncError::NoQueryForm),
            _ => Err(BncError::InvalidKeyword),
        };
    }
    let Some(path) = header.strip_prefix(':') else {
        return Err(BncError::IncorrectPrefix);
    };
    let mut nodes = path.split(':');
    let first = nodes.next().unwrap_or_default();
    let rest: Vec<&str> = nodes.take(3).collect();
    if first.is_empty() || rest.iter().any(|n| n.is_empty()) {
        return Err(BncError::MissingKeyword);
    }
    let split = first
        .find(|c: char| c.is_ascii_digit())
        .unwrap_or(first.len());
    let (word, digits) = first.split_at(split);
    if !word_is(word, "PULS", "PULSE") {
        return Err(BncError::InvalidKeyword);
    }
    // The model only addresses T0 and channel A explicitly. A missing suffix (meaning the
    // "selected" channel) is refused, so that no command depends on hidden state.
    let channel = match parse_uint(digits) {
        Ok(c) if !digits.starts_with('+') => c,
        _ => return Err(BncError::InvalidKeyword),
    };
    let setting = match (channel, rest.as_slice()) {
        (0, [k]) if word_is(k, "PER", "PERIOD") => Setting::Period,
        (0, [k]) if word_is(k, "MOD", "MODE") => Setting::BurstMode,
        (0, [k]) if k.eq_ignore_ascii_case("BCO") => Setting::Count,
        (0, [k]) if word_is(k, "STAT", "STATE") => Setting::Armed,
        (0, [g, k]) if word_is(g, "TRIG", "TRIGGER") && word_is(k, "MOD", "MODE") => {
            Setting::TriggerSource
        }
        (0, [g, k]) if word_is(g, "TRIG", "TRIGGER") && word_is(k, "LEV", "LEVEL") => {
            Setting::Level
        }
        // Sources disagree between EDGE and LOGic for the edge keyword; the emulator takes both.
        (0, [g, k])
            if word_is(g, "TRIG", "TRIGGER")
                && (word_is(k, "EDG", "EDGE") || word_is(k, "LOG", "LOGIC")) =>
        {
            Setting::Edge
        }
        (1, [k]) if word_is(k, "WIDT", "WIDTH") => Setting::Width,
        (1, [k]) if word_is(k, "DEL", "DELAY") => Setting::Delay,
        (1, [k]) if word_is(k, "STAT", "STATE") => Setting::OutputEnabled,
        _ => return Err(BncError::InvalidKeyword),
    };
    if query {
        return no_param(setting.query());
    }
    let p = param.ok_or(BncError::MissingParameter)?;
    let bad = BncError::InvalidParameter;
    Ok(match setting {
        Setting::Period => SetPeriod(parse_number(p).ok_or(bad)?),
        Setting::Width => SetWidth(parse_number(p).ok_or(bad)?),
        Setting::Delay => SetDelay(parse_number(p).ok_or(bad)?),
        Setting::Level => SetTriggerLevel(parse_number(p).ok_or(bad)?),
        Setting::Count => SetPulsesPerTrigger(parse_uint(p).map_err(|_| bad)?),
        Setting::BurstMode => {
            if word_is(p, "BURS", "BURST") {
                SetBurstMode(true)
            } else if word_is(p, "NORM", "NORMAL") {
                SetBurstMode(false)
            } else {
                return Err(bad);
            }
        }
        Setting::TriggerSource => {
            if word_is(p, "DIS", "DISABLE") {
                SetTriggerSource(TriggerSource::Internal)
            } else if word_is(p, "TRIG", "TRIGGER") {
                SetTriggerSource(TriggerSource::Software)
            } else {
                return Err(bad);
            }
        }
        Setting::Edge => {
            if word_is(p, "RIS", "RISING") {
                SetTriggerEdge(Edge::Rising)
            } else if word_is(p, "FALL", "FALLING") {
                SetTriggerEdge(Edge::Falling)
            } else {
                return Err(bad);
            }
        }
        Setting::OutputEnabled => SetOutputEnabled(bnc_flag(p).ok_or(bad)?),
        Setting::Armed => SetArmed(bnc_flag(p).ok_or(bad)?),
        Setting::TriggerInterval => return Err(BncError::InvalidKeyword),
    })
}

// ------------------------------------------------------------------------------------------------
// DG645 details
// ------------------------------------------------------------------------------------------------

/// DG645 channel numbers used by the model: T0 = 0, A = 2, B = 3.
const DG_T0: u32 = 0;
const DG_A: u32 = 2;
const DG_B: u32 = 3;

fn dg645_trigger_code(s: TriggerSource) -> u32 {
    match s {
        TriggerSource::Internal => 0,
        TriggerSource::External => 1,
        TriggerSource::Software => 5,
    }
}

fn parse_dg645_reply(cmd: &PulserCommand, t: &str) -> Result<Reply, PulserProtocolError> {
    use PulserCommand::*;
    if !cmd.is_query() {
        return Err(unexpected(
            cmd,
            "no answer at all: the DG645 answers only queries",
            t,
        ));
    }
    let seconds = |s: &str| {
        parse_number(s)
            .map(Value::Seconds)
            .ok_or_else(|| unexpected(cmd, "a time in seconds", t))
    };
    let code = || parse_uint(t).map_err(|_| unexpected(cmd, "an integer code", t));
    let value = match cmd {
        Identify => {
            return Identity::parse(t)
                .map(Reply::Identity)
                .ok_or_else(|| unexpected(cmd, "a comma-separated identity", t))
        }
        QueryLastError => {
            return match Dg645Error::from_code(code()?) {
                None => Ok(Reply::Ok),
                Some(e) => Err(InstrumentError::Dg645(e).into()),
            }
        }
        QueryPeriod => seconds(t)?,
        QueryTriggerInterval => match parse_number(t) {
            Some(hz) if hz > 0.0 && (1.0 / hz).is_finite() => Value::Seconds(1.0 / hz),
            _ => return Err(unexpected(cmd, "a positive rate in Hz", t)),
        },
        QueryDelay | QueryWidth => {
            let want = if *cmd == QueryDelay { DG_T0 } else { DG_A };
            let Some((reference, time)) = t.split_once(',') else {
                return Err(unexpected(cmd, "reference,time", t));
            };
            match parse_uint(reference) {
                Ok(r) if r == want => seconds(time)?,
                _ => {
                    return Err(unexpected(
                        cmd,
                        "the reference this model sets (A from T0, B from A)",
                        t,
                    ))
                }
            }
        }
        QueryBurstMode => match code()? {
            0 => Value::Flag(false),
            1 => Value::Flag(true),
            _ => return Err(unexpected(cmd, "0 or 1", t)),
        },
        QueryPulsesPerTrigger => Value::Count(code()?),
        QueryTriggerSource => match code()? {
            0 => Value::Trigger(TriggerSource::Internal),
            1 => Value::Trigger(TriggerSource::External),
            5 => Value::Trigger(TriggerSource::Software),
            _ => {
                return Err(unexpected(
                    cmd,
                    "0, 1 or 5 (other trigger sources are not modelled)",
                    t,
                ))
            }
        },
        QueryTriggerLevel => parse_number(t)
            .map(Value::Volts)
            .ok_or_else(|| unexpected(cmd, "a level in volts", t))?,
        // Any inhibit keeps output AB dark, so all of them read as "not armed".
        QueryArmed => match code()? {
            0 => Value::Flag(true),
            1..=5 => Value::Flag(false),
            _ => return Err(unexpected(cmd, "an inhibit code 0..5", t)),
        },
        _ => return Err(unexpected(cmd, "nothing: the DG645 has no such query", t)),
    };
    Ok(Reply::Value(value))
}

fn dg645_value_text(cmd: &PulserCommand, v: &Value) -> String {
    match (*cmd, *v) {
        (PulserCommand::QueryDelay, Value::Seconds(t)) => {
            format!("{DG_T0},{}", signed_fixed(t, TIME_DECIMALS))
        }
        (PulserCommand::QueryWidth, Value::Seconds(t)) => {
            format!("{DG_A},{}", signed_fixed(t, TIME_DECIMALS))
        }
        (PulserCommand::QueryTriggerInterval, Value::Seconds(t)) => {
            rate_text(t).unwrap_or_else(|| "0".to_owned())
        }
        (_, Value::Seconds(t)) => signed_fixed(t, TIME_DECIMALS),
        (_, Value::Volts(x)) => signed_fixed(x, VOLT_DECIMALS),
        (_, Value::Count(n)) => n.to_string(),
        (PulserCommand::QueryArmed, Value::Flag(b)) => if b { "0" } else { "1" }.to_owned(),
        (_, Value::Flag(b)) => if b { "1" } else { "0" }.to_owned(),
        (_, Value::Trigger(s)) => dg645_trigger_code(s).to_string(),
        (_, Value::Edge(e)) => match e {
            Edge::Rising => "1".to_owned(),
            Edge::Falling => "2".to_owned(),
        },
    }
}

fn parse_dg645_command(line: &str) -> Result<PulserCommand, Dg645Error> {
    use Dg645Error as E;
    use PulserCommand::*;
    if line.len() > MAX_LINE_LEN {
        return Err(E::ParameterOverflow);
    }
    let t = line.trim();
    let head_len = t
        .find(|c: char| !(c.is_ascii_alphabetic() || c == '*'))
        .unwrap_or(t.len());
    let (mnemonic, rest) = t.split_at(head_len);
    if mnemonic.is_empty() {
        return Err(E::SyntaxError);
    }
    let (query, rest) = match rest.strip_prefix('?') {
        Some(r) => (true, r.trim()),
        None => (false, rest.trim()),
    };
    let params: Vec<&str> = if rest.is_empty() {
        Vec::new()
    } else {
        rest.split(',').map(str::trim).collect()
    };
    if params.iter().any(|p| p.is_empty()) {
        return Err(E::NullParameter);
    }
    let arity = |n: usize| -> Result<(), Dg645Error> {
        match params.len().cmp(&n) {
            std::cmp::Ordering::Less => Err(E::MissingParameters),
            std::cmp::Ordering::Greater => Err(E::ExtraParameters),
            std::cmp::Ordering::Equal => Ok(()),
        }
    };
    let int = |i: usize| -> Result<u32, Dg645Error> {
        parse_uint(params.get(i).copied().unwrap_or_default()).map_err(|e| match e {
            IntError::Invalid => E::InvalidInteger,
            IntError::Overflow => E::IntegerOverflow,
        })
    };
    let float = |i: usize| -> Result<f64, Dg645Error> {
        parse_number(params.get(i).copied().unwrap_or_default()).ok_or(E::InvalidFloat)
    };
    // Set-or-query commands that take one value when set and none when queried.
    let simple = |setting: Setting| -> Result<PulserCommand, Dg645Error> {
        if query {
            arity(0)?;
            return Ok(setting.query());
        }
        arity(1)?;
        Ok(match setting {
            Setting::Period => SetPeriod(float(0)?),
            Setting::Level => SetTriggerLevel(float(0)?),
            Setting::Count => SetPulsesPerTrigger(int(0)?),
            Setting::TriggerInterval => {
                let hz = float(0)?;
                let t = 1.0 / hz;
                if hz > 0.0 && t.is_finite() {
                    SetTriggerInterval(t)
                } else {
                    return Err(E::IllegalValue);
                }
            }
            Setting::BurstMode => match int(0)? {
                0 => SetBurstMode(false),
                1 => SetBurstMode(true),
                _ => return Err(E::IllegalValue),
            },
            Setting::TriggerSource => match int(0)? {
                0 => SetTriggerSource(TriggerSource::Internal),
                1 => SetTriggerSource(TriggerSource::External),
                5 => SetTriggerSource(TriggerSource::Software),
                _ => return Err(E::IllegalValue),
            },
            Setting::Armed => match int(0)? {
                0 => SetArmed(true),
                1..=5 => SetArmed(false),
                _ => return Err(E::IllegalValue),
            },
            _ => return Err(E::UndefinedCommand),
        })
    };
    let upper = mnemonic.to_ascii_uppercase();
    match (upper.as_str(), query) {
        ("*IDN", true) => arity(0).map(|_| Identify),
        ("*IDN", false) | ("LERR", false) => Err(E::IllegalSet),
        ("*RST", false) => arity(0).map(|_| Reset),
        ("*CLS", false) => arity(0).map(|_| ClearErrors),
        ("*TRG", false) => arity(0).map(|_| Fire),
        ("*RST" | "*CLS" | "*TRG", true) => Err(E::IllegalQuery),
        ("LERR", true) => arity(0).map(|_| QueryLastError),
        ("BURP", _) => simple(Setting::Period),
        ("TRAT", _) => simple(Setting::TriggerInterval),
        ("BURM", _) => simple(Setting::BurstMode),
        ("BURC", _) => simple(Setting::Count),
        ("TSRC", _) => simple(Setting::TriggerSource),
        ("TLVL", _) => simple(Setting::Level),
        ("INHB", _) => simple(Setting::Armed),
        ("DLAY", true) => {
            arity(1)?;
            match int(0)? {
                DG_A => Ok(QueryDelay),
                DG_B => Ok(QueryWidth),
                _ => Err(E::IllegalValue),
            }
        }
        ("DLAY", false) => {
            arity(3)?;
            let (channel, reference, time) = (int(0)?, int(1)?, float(2)?);
            match (channel, reference) {
                (DG_A, DG_T0) => Ok(SetDelay(time)),
                (DG_B, DG_A) => Ok(SetWidth(time)),
                _ => Err(E::IllegalValue),
            }
        }
        _ => Err(E::UndefinedCommand),
    }
}

// ------------------------------------------------------------------------------------------------
// Framing
// ------------------------------------------------------------------------------------------------

/// Splits incoming bytes into lines. Bytes arrive in arbitrary pieces from a serial port, so a
/// partial line must wait for its terminator, and a port that never sends one must not make the
/// buffer grow. CR and LF both end a line, so CR LF, LF and bare CR framing all work, and empty
/// lines are skipped. A line longer than the cap is reported once, as soon as it passes the
/// cap, and the rest of it up to its terminator is dropped.
#[derive(Debug, Clone)]
pub struct LineDecoder {
    partial: Vec<u8>,
    max_line: usize,
    discarding: bool,
    overflowed: bool,
    ready: VecDeque<Result<String, PulserProtocolError>>,
}

impl Default for LineDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl LineDecoder {
    /// A decoder with the [`MAX_LINE_LEN`] cap.
    pub fn new() -> Self {
        Self::with_max_line(MAX_LINE_LEN)
    }

    /// A decoder with a different line cap, clamped to 1..=4096 so that no setting can make it
    /// unbounded.
    pub fn with_max_line(max_line: usize) -> Self {
        let max_line = max_line.clamp(1, 4096);
        Self {
            partial: Vec::with_capacity(max_line.min(MAX_LINE_LEN)),
            max_line,
            discarding: false,
            overflowed: false,
            ready: VecDeque::new(),
        }
    }

    /// Feeds bytes as they arrive.
    pub fn push(&mut self, bytes: &[u8]) {
        for &b in bytes {
            if b == b'\n' || b == b'\r' {
                self.finish_line();
            } else if self.discarding {
                continue;
            } else if self.partial.len() >= self.max_line {
                self.partial.clear();
                self.discarding = true;
                self.enqueue(Err(PulserProtocolError::LineTooLong {
                    limit: self.max_line,
                }));
            } else {
                self.partial.push(b);
            }
        }
    }

    /// The next complete line (without terminator), or an error in its place. `None` while
    /// only a partial line is buffered.
    pub fn next_line(&mut self) -> Option<Result<String, PulserProtocolError>> {
        if self.overflowed {
            self.overflowed = false;
            return Some(Err(PulserProtocolError::TooManyLines {
                limit: MAX_QUEUED_LINES,
            }));
        }
        self.ready.pop_front()
    }

    /// Bytes of the unterminated line held now.
    pub fn partial_len(&self) -> usize {
        self.partial.len()
    }

    /// Drops everything buffered. Used after a timeout, so that a late reply to an abandoned
    /// command is not taken as the answer to the next one.
    pub fn clear(&mut self) {
        self.partial.clear();
        self.discarding = false;
        self.overflowed = false;
        self.ready.clear();
    }

    fn finish_line(&mut self) {
        if self.discarding {
            self.discarding = false;
            self.partial.clear();
            return;
        }
        if self.partial.is_empty() {
            return;
        }
        let bytes = std::mem::take(&mut self.partial);
        let item = if bytes
            .iter()
            .all(|&b| b == b'\t' || (0x20..=0x7e).contains(&b))
        {
            // Printable ASCII is valid UTF-8, so the conversion cannot fail here.
            String::from_utf8(bytes).map_err(|e| PulserProtocolError::NotText {
                len: e.as_bytes().len(),
            })
        } else {
            Err(PulserProtocolError::NotText { len: bytes.len() })
        };
        self.enqueue(item);
    }

    fn enqueue(&mut self, item: Result<String, PulserProtocolError>) {
        if self.ready.len() >= MAX_QUEUED_LINES {
            self.overflowed = true;
        } else {
            self.ready.push_back(item);
        }
    }
}

/// Pairs each command with its reply on one port: it encodes the command, remembers what is
/// outstanding, skips a BNC echo and decodes the answer. This is the whole host-side state of
/// the protocol, kept here so that the async driver only moves bytes and handles timeouts.
#[derive(Debug, Clone)]
pub struct ReplyReader {
    dialect: Dialect,
    lines: LineDecoder,
    pending: Option<Pending>,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    command: PulserCommand,
    echo_skipped: bool,
}

impl ReplyReader {
    /// A reader for one port speaking `dialect`.
    pub fn new(dialect: Dialect) -> Self {
        Self {
            dialect,
            lines: LineDecoder::new(),
            pending: None,
        }
    }

    /// The dialect in use.
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    /// Starts `cmd` and returns the bytes to write. When the dialect expects an answer, the reader
    /// then waits for it. A silent DG645 set leaves nothing pending (send
    /// [`Dialect::confirm_command`] next). It is refused while an earlier reply is still
    /// outstanding, because replies carry no tag and would be mismatched.
    pub fn begin(&mut self, cmd: &PulserCommand) -> Result<Vec<u8>, PulserProtocolError> {
        if let Some(p) = &self.pending {
            return Err(PulserProtocolError::ReplyPending {
                command: p.command.name(),
            });
        }
        let bytes = self.dialect.encode(cmd)?;
        if self.dialect.expects_reply(cmd) {
            self.pending = Some(Pending {
                command: *cmd,
                echo_skipped: false,
            });
        }
        Ok(bytes)
    }

    /// The command whose reply is awaited, if any.
    pub fn pending(&self) -> Option<&PulserCommand> {
        self.pending.as_ref().map(|p| &p.command)
    }

    /// Feeds received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.lines.push(bytes);
    }

    /// The decoded reply to the pending command once its line is complete, `None` while waiting.
    /// A line that arrives with nothing pending is reported as
    /// [`PulserProtocolError::Unsolicited`]. Any error other than that ends the wait, and the
    /// driver then decides whether to resync or to retry.
    pub fn poll(&mut self) -> Option<Result<Reply, PulserProtocolError>> {
        loop {
            let line = match self.lines.next_line()? {
                Ok(line) => line,
                Err(e) => {
                    self.pending = None;
                    return Some(Err(e));
                }
            };
            let Some(p) = self.pending.as_mut() else {
                return Some(Err(PulserProtocolError::Unsolicited {
                    line: snippet(&line),
                }));
            };
            if !p.echo_skipped && self.dialect.is_echo(&p.command, &line) {
                p.echo_skipped = true;
                continue;
            }
            let cmd = p.command;
            self.pending = None;
            return Some(self.dialect.parse_reply(&cmd, &line));
        }
    }

    /// Gives up on the pending reply (after a timeout) and drops any buffered input. A reply that
    /// arrives later still shows up as [`PulserProtocolError::Unsolicited`] if nothing is pending.
    /// After a timeout the driver should resync with an idempotent query before it trusts
    /// another `ok`.
    pub fn abandon(&mut self) {
        self.pending = None;
        self.lines.clear();
    }
}

// ------------------------------------------------------------------------------------------------
// Tests
// ------------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use PulserCommand::*;

    const BNC: Dialect = Dialect::Bnc575 { echo: false };
    const BNC_ECHO: Dialect = Dialect::Bnc575 { echo: true };
    const DG: Dialect = Dialect::Dg645;

    fn text(d: Dialect, c: PulserCommand) -> String {
        String::from_utf8(d.encode(&c).expect("encodable")).expect("ascii")
    }

    /// The last parameter of a command line (where a number would be).
    fn last_param(line: &str) -> &str {
        match line.trim_end().rsplit_once([' ', ',']) {
            Some((_, p)) => p,
            None => "",
        }
    }

    fn lines(bytes: &[u8]) -> Vec<Result<String, PulserProtocolError>> {
        let mut dec = LineDecoder::new();
        dec.push(bytes);
        std::iter::from_fn(|| dec.next_line()).collect()
    }

    #[test]
    fn bnc_exact_bytes() {
        assert_eq!(text(BNC, Identify), "*IDN?\r\n");
        assert_eq!(text(BNC, Reset), "*RST\r\n");
        assert_eq!(text(BNC, Fire), "*TRG\r\n");
        assert_eq!(text(BNC, SetPeriod(1e-4)), ":PULSE0:PER 0.000100000000\r\n");
        assert_eq!(text(BNC, QueryPeriod), ":PULSE0:PER?\r\n");
        assert_eq!(text(BNC, SetWidth(1e-8)), ":PULSE1:WIDT 0.000000010000\r\n");
        assert_eq!(text(BNC, QueryWidth), ":PULSE1:WIDT?\r\n");
        assert_eq!(text(BNC, SetDelay(0.0)), ":PULSE1:DELAY 0.000000000000\r\n");
        assert_eq!(text(BNC, SetBurstMode(true)), ":PULSE0:MODE BURS\r\n");
        assert_eq!(text(BNC, SetBurstMode(false)), ":PULSE0:MODE NORM\r\n");
        assert_eq!(text(BNC, SetPulsesPerTrigger(1000)), ":PULSE0:BCO 1000\r\n");
        assert_eq!(
            text(BNC, SetTriggerSource(TriggerSource::Software)),
            ":PULSE0:TRIG:MODE TRIG\r\n"
        );
        assert_eq!(
            text(BNC, SetTriggerSource(TriggerSource::Internal)),
            ":PULSE0:TRIG:MODE DIS\r\n"
        );
        assert_eq!(text(BNC, SetTriggerLevel(2.5)), ":PULSE0:TRIG:LEV 2.50\r\n");
        assert_eq!(
            text(BNC, SetTriggerEdge(Edge::Falling)),
            ":PULSE0:TRIG:EDGE FALL\r\n"
        );
        assert_eq!(text(BNC, SetOutputEnabled(true)), ":PULSE1:STATE ON\r\n");
        assert_eq!(text(BNC, SetArmed(true)), ":PULSE0:STATE ON\r\n");
        assert_eq!(text(BNC, SetArmed(false)), ":PULSE0:STATE OFF\r\n");
        assert_eq!(text(BNC, QueryArmed), ":PULSE0:STATE?\r\n");
        // Echo does not change what the host sends.
        assert_eq!(text(BNC_ECHO, SetPeriod(1e-4)), text(BNC, SetPeriod(1e-4)));
    }

    #[test]
    fn dg645_exact_bytes() {
        assert_eq!(text(DG, Identify), "*IDN?\n");
        assert_eq!(text(DG, ClearErrors), "*CLS\n");
        assert_eq!(text(DG, QueryLastError), "LERR?\n");
        assert_eq!(text(DG, Fire), "*TRG\n");
        assert_eq!(text(DG, SetDelay(1e-3)), "DLAY 2,0,0.001000000000\n");
        assert_eq!(text(DG, QueryDelay), "DLAY? 2\n");
        assert_eq!(text(DG, SetWidth(1e-8)), "DLAY 3,2,0.000000010000\n");
        assert_eq!(text(DG, QueryWidth), "DLAY? 3\n");
        assert_eq!(text(DG, SetPeriod(1e-4)), "BURP 0.000100000000\n");
        assert_eq!(text(DG, SetBurstMode(true)), "BURM 1\n");
        assert_eq!(text(DG, SetPulsesPerTrigger(10)), "BURC 10\n");
        assert_eq!(
            text(DG, SetTriggerSource(TriggerSource::Software)),
            "TSRC 5\n"
        );
        assert_eq!(
            text(DG, SetTriggerSource(TriggerSource::Internal)),
            "TSRC 0\n"
        );
        assert_eq!(
            text(DG, SetTriggerSource(TriggerSource::External)),
            "TSRC 1\n"
        );
        assert_eq!(text(DG, SetTriggerLevel(-1.25)), "TLVL -1.25\n");
        assert_eq!(text(DG, SetTriggerInterval(1e-3)), "TRAT 1000.00000000\n");
        assert_eq!(text(DG, SetArmed(true)), "INHB 0\n");
        assert_eq!(text(DG, SetArmed(false)), "INHB 1\n");
    }

    #[test]
    fn numbers_never_use_exponents_and_keep_picoseconds() {
        assert_eq!(
            text(BNC, SetPeriod(1e-12)),
            ":PULSE0:PER 0.000000000001\r\n"
        );
        assert_eq!(
            text(BNC, SetPeriod(5000.0)),
            ":PULSE0:PER 5000.000000000000\r\n"
        );
        assert_eq!(
            text(DG, SetDelay(123.456_789_012_345)),
            "DLAY 2,0,123.456789012345\n"
        );
        assert_eq!(text(DG, SetDelay(-0.0)), "DLAY 2,0,0.000000000000\n");
        assert_eq!(text(DG, SetDelay(-2e-9)), "DLAY 2,0,-0.000000002000\n");
        assert_eq!(
            text(DG, SetTriggerInterval(1e4)),
            "TRAT 0.000100000000000\n"
        );
        assert_eq!(text(DG, SetTriggerInterval(1e-7)), "TRAT 10000000.0000\n");
        for d in [BNC, DG] {
            for c in [SetPeriod(3.3e-11), SetWidth(7e-10), SetDelay(9999.5)] {
                let s = text(d, c);
                assert!(!last_param(&s).contains(['e', 'E']), "{s}");
            }
        }
    }

    #[test]
    fn unencodable_values_are_refused() {
        for d in [BNC, DG] {
            for c in [
                SetPeriod(f64::NAN),
                SetPeriod(f64::INFINITY),
                SetPeriod(0.0),
                SetPeriod(-1e-6),
                SetWidth(0.0),
                SetDelay(2e4),
                SetDelay(f64::NEG_INFINITY),
                SetPulsesPerTrigger(0),
                SetTriggerLevel(f64::NAN),
                SetTriggerLevel(1e3),
            ] {
                let e = d.encode(&c).expect_err("must be refused");
                assert_eq!(e.kind(), PulserErrorKind::InvalidSetting, "{c:?} {e}");
            }
        }
        let e = DG
            .encode(&SetTriggerInterval(0.0))
            .expect_err("zero interval");
        assert_eq!(e.kind(), PulserErrorKind::InvalidSetting);
    }

    #[test]
    fn dialect_gaps_are_unsupported_not_approximated() {
        for c in [
            ClearErrors,
            QueryLastError,
            SetTriggerInterval(1e-3),
            QueryTriggerInterval,
        ] {
            let e = BNC.encode(&c).expect_err("BNC gap");
            assert_eq!(e.kind(), PulserErrorKind::Unsupported);
        }
        for c in [
            SetTriggerEdge(Edge::Rising),
            QueryTriggerEdge,
            SetOutputEnabled(true),
            QueryOutputEnabled,
        ] {
            let e = DG.encode(&c).expect_err("DG645 gap");
            assert_eq!(e.kind(), PulserErrorKind::Unsupported);
        }
    }

    #[test]
    fn bnc_replies() {
        assert_eq!(BNC.parse_reply(&SetPeriod(1e-4), "ok"), Ok(Reply::Ok));
        assert_eq!(BNC.parse_reply(&Fire, " OK "), Ok(Reply::Ok));
        assert_eq!(
            BNC.parse_reply(&QueryWidth, "0.000120000"),
            Ok(Reply::Value(Value::Seconds(0.000_12)))
        );
        assert_eq!(
            BNC.parse_reply(&QueryPulsesPerTrigger, "250"),
            Ok(Reply::Value(Value::Count(250)))
        );
        assert_eq!(
            BNC.parse_reply(&QueryArmed, "1"),
            Ok(Reply::Value(Value::Flag(true)))
        );
        assert_eq!(
            BNC.parse_reply(&QueryBurstMode, "BURS"),
            Ok(Reply::Value(Value::Flag(true)))
        );
        assert_eq!(
            BNC.parse_reply(&QueryTriggerSource, "TRIG"),
            Ok(Reply::Value(Value::Trigger(TriggerSource::Software)))
        );
        assert_eq!(
            BNC.parse_reply(&QueryTriggerEdge, "FALL"),
            Ok(Reply::Value(Value::Edge(Edge::Falling)))
        );
        // A set answered with a value, a query answered with ok, modes outside the model.
        for (c, l) in [
            (SetPeriod(1e-4), "0.0001"),
            (QueryPeriod, "ok"),
            (QueryBurstMode, "DCYC"),
            (QueryTriggerSource, "DUAL"),
            (QueryArmed, "maybe"),
            (QueryWidth, "inf"),
            (QueryWidth, "nan"),
            (QueryPeriod, "?x"),
        ] {
            let e = BNC.parse_reply(&c, l).expect_err(l);
            assert_eq!(e.kind(), PulserErrorKind::Protocol, "{l}: {e}");
        }
    }

    #[test]
    fn bnc_error_codes_map_to_typed_variants() {
        let expect = [
            (1, BncError::IncorrectPrefix, PulserErrorKind::Protocol),
            (2, BncError::MissingKeyword, PulserErrorKind::Protocol),
            (3, BncError::InvalidKeyword, PulserErrorKind::Protocol),
            (4, BncError::MissingParameter, PulserErrorKind::Protocol),
            (
                5,
                BncError::InvalidParameter,
                PulserErrorKind::InvalidSetting,
            ),
            (6, BncError::QueryOnly, PulserErrorKind::Protocol),
            (7, BncError::NoQueryForm, PulserErrorKind::Protocol),
            (8, BncError::UnavailableInState, PulserErrorKind::State),
            (9, BncError::OutOfBounds, PulserErrorKind::InvalidSetting),
            (42, BncError::Unknown(42), PulserErrorKind::Device),
        ];
        for (code, variant, kind) in expect {
            assert_eq!(BncError::from_code(code), variant);
            assert_eq!(variant.code(), code);
            let reply = BNC.parse_reply(&SetWidth(1e-8), &format!("?{code}"));
            let err = reply.expect_err("error reply");
            assert_eq!(
                err,
                PulserProtocolError::Instrument(InstrumentError::Bnc575(variant))
            );
            assert_eq!(err.kind(), kind);
            // Queries get ?n too.
            assert!(BNC.parse_reply(&QueryWidth, &format!("?{code}")).is_err());
        }
        let shown = InstrumentError::Bnc575(BncError::InvalidParameter).to_string();
        assert!(
            shown.contains("?5") && shown.contains("invalid-parameter"),
            "{shown}"
        );
    }

    #[test]
    fn dg645_error_codes_map_to_typed_variants() {
        use Dg645Error as E;
        let listed = [
            (10, E::IllegalValue, PulserErrorKind::InvalidSetting),
            (11, E::IllegalMode, PulserErrorKind::State),
            (12, E::IllegalDelay, PulserErrorKind::InvalidSetting),
            (13, E::IllegalLink, PulserErrorKind::InvalidSetting),
            (14, E::RecallFailed, PulserErrorKind::Device),
            (15, E::NotAllowed, PulserErrorKind::State),
            (16, E::SelfTestFailed, PulserErrorKind::Device),
            (17, E::AutoCalibrationFailed, PulserErrorKind::Device),
            (30, E::LostData, PulserErrorKind::Protocol),
            (32, E::NoListener, PulserErrorKind::Protocol),
            (40, E::DiagnosticFailure(40), PulserErrorKind::Device),
            (91, E::DiagnosticFailure(91), PulserErrorKind::Device),
            (110, E::IllegalCommand, PulserErrorKind::Protocol),
            (111, E::UndefinedCommand, PulserErrorKind::Protocol),
            (112, E::IllegalQuery, PulserErrorKind::Protocol),
            (113, E::IllegalSet, PulserErrorKind::Protocol),
            (114, E::NullParameter, PulserErrorKind::Protocol),
            (115, E::ExtraParameters, PulserErrorKind::Protocol),
            (116, E::MissingParameters, PulserErrorKind::Protocol),
            (117, E::ParameterOverflow, PulserErrorKind::Protocol),
            (118, E::InvalidFloat, PulserErrorKind::Protocol),
            (120, E::InvalidInteger, PulserErrorKind::Protocol),
            (121, E::IntegerOverflow, PulserErrorKind::InvalidSetting),
            (122, E::InvalidHex, PulserErrorKind::Protocol),
            (126, E::SyntaxError, PulserErrorKind::Protocol),
            (170, E::CommunicationError, PulserErrorKind::Protocol),
            (171, E::OverRun, PulserErrorKind::Protocol),
            (254, E::TooManyErrors, PulserErrorKind::Protocol),
            (999, E::Unknown(999), PulserErrorKind::Device),
            (92, E::Unknown(92), PulserErrorKind::Device),
        ];
        for (code, variant, kind) in listed {
            assert_eq!(E::from_code(code), Some(variant));
            assert_eq!(variant.code(), code);
            assert_eq!(variant.kind(), kind);
            let err = DG
                .parse_reply(&QueryLastError, &code.to_string())
                .expect_err("non-zero LERR");
            assert_eq!(
                err,
                PulserProtocolError::Instrument(InstrumentError::Dg645(variant))
            );
            assert_eq!(err.kind(), kind);
        }
        assert_eq!(E::from_code(0), None);
        assert_eq!(DG.parse_reply(&QueryLastError, "0"), Ok(Reply::Ok));
        assert!(DG.parse_reply(&QueryLastError, "-3").is_err());
    }

    #[test]
    fn dg645_sets_are_silent_and_confirmed_by_lerr() {
        for c in [SetPeriod(1e-4), SetArmed(false), Fire, Reset, ClearErrors] {
            assert!(!DG.expects_reply(&c));
            assert_eq!(DG.confirm_command(&c), Some(QueryLastError));
            // Any line after a silent set is out of place.
            let e = DG.parse_reply(&c, "0").expect_err("silent");
            assert_eq!(e.kind(), PulserErrorKind::Protocol);
        }
        for c in [QueryPeriod, Identify, QueryLastError] {
            assert!(DG.expects_reply(&c));
            assert_eq!(DG.confirm_command(&c), None);
        }
        for c in [SetPeriod(1e-4), Fire, QueryArmed] {
            assert!(BNC.expects_reply(&c));
            assert_eq!(BNC.confirm_command(&c), None);
        }
    }

    #[test]
    fn dg645_delay_readback_checks_the_reference() {
        assert_eq!(
            DG.parse_reply(&QueryDelay, "0,+0.001000000000"),
            Ok(Reply::Value(Value::Seconds(0.001)))
        );
        assert_eq!(
            DG.parse_reply(&QueryWidth, "2,+0.000000010000"),
            Ok(Reply::Value(Value::Seconds(1e-8)))
        );
        assert!(DG.parse_reply(&QueryWidth, "0,+0.000000010000").is_err());
        assert!(DG.parse_reply(&QueryDelay, "0.001").is_err());
        assert_eq!(
            DG.parse_reply(&QueryTriggerInterval, "1000.0"),
            Ok(Reply::Value(Value::Seconds(1e-3)))
        );
        assert!(DG.parse_reply(&QueryTriggerInterval, "0").is_err());
        assert_eq!(
            DG.parse_reply(&QueryArmed, "3"),
            Ok(Reply::Value(Value::Flag(false)))
        );
        assert!(DG.parse_reply(&QueryTriggerSource, "2").is_err());
    }

    #[test]
    fn identity_answers() {
        let dg = DG
            .parse_reply(
                &Identify,
                "Stanford Research Systems,DG645,s/n001776,ver1.14.10E",
            )
            .expect("identity");
        let Reply::Identity(id) = dg else {
            panic!("not an identity: {dg:?}")
        };
        assert_eq!(id.manufacturer, "Stanford Research Systems");
        assert_eq!(id.model, "DG645");
        assert_eq!(id.serial, "s/n001776");
        assert_eq!(id.firmware, "ver1.14.10E");
        assert!(DG.recognises(&id));
        assert!(!BNC.recognises(&id));

        let Ok(Reply::Identity(bnc)) = BNC.parse_reply(&Identify, "BNC,575-4,31415,4.1.0-2.0.11")
        else {
            panic!("BNC identity")
        };
        assert_eq!(bnc.model, "575-4");
        assert_eq!(bnc.firmware, "4.1.0-2.0.11");
        assert!(BNC.recognises(&bnc));
        assert!(!DG.recognises(&bnc));

        // Short identities keep empty fields; extra fields stay in the firmware field.
        let Ok(Reply::Identity(short)) = BNC.parse_reply(&Identify, "BNC,577") else {
            panic!("short identity")
        };
        assert_eq!((short.serial.as_str(), short.firmware.as_str()), ("", ""));
        let Ok(Reply::Identity(long)) = DG.parse_reply(&Identify, "A,B,C,D,E") else {
            panic!("long identity")
        };
        assert_eq!(long.firmware, "D,E");

        for bad in ["hello", ",DG645", "", "ok"] {
            assert!(DG.parse_reply(&Identify, bad).is_err(), "{bad}");
        }
        assert!(matches!(
            BNC.parse_reply(&Identify, "?3"),
            Err(PulserProtocolError::Instrument(_))
        ));
    }

    #[test]
    fn decoder_keeps_partial_lines_until_terminated() {
        let mut dec = LineDecoder::new();
        dec.push(b"o");
        assert!(dec.next_line().is_none());
        dec.push(b"k");
        assert!(dec.next_line().is_none());
        assert_eq!(dec.partial_len(), 2);
        dec.push(b"\r");
        assert_eq!(dec.next_line(), Some(Ok("ok".to_owned())));
        dec.push(b"\n0.0001");
        assert!(dec.next_line().is_none(), "LF after CR is not a line");
        dec.push(b"00\r\n?5\n");
        assert_eq!(dec.next_line(), Some(Ok("0.000100".to_owned())));
        assert_eq!(dec.next_line(), Some(Ok("?5".to_owned())));
        assert_eq!(dec.next_line(), None);
    }

    #[test]
    fn decoder_reports_overlong_and_non_text_lines() {
        let mut long = vec![b'7'; MAX_LINE_LEN + 50];
        long.extend_from_slice(b"\r\nok\r\n");
        let got = lines(&long);
        assert_eq!(
            got,
            vec![
                Err(PulserProtocolError::LineTooLong {
                    limit: MAX_LINE_LEN
                }),
                Ok("ok".to_owned())
            ]
        );
        // The error appears as soon as the cap is passed, before any terminator.
        let mut dec = LineDecoder::with_max_line(8);
        dec.push(b"123456789");
        assert!(matches!(
            dec.next_line(),
            Some(Err(PulserProtocolError::LineTooLong { limit: 8 }))
        ));
        dec.push(b"still the same line");
        assert!(dec.next_line().is_none());
        dec.push(b"\nok\n");
        assert_eq!(dec.next_line(), Some(Ok("ok".to_owned())));

        let got = lines(&[0xff, b'o', b'k', b'\n', 0x00, b'\n', b'o', b'k', b'\n']);
        assert_eq!(
            got,
            vec![
                Err(PulserProtocolError::NotText { len: 3 }),
                Err(PulserProtocolError::NotText { len: 1 }),
                Ok("ok".to_owned())
            ]
        );
    }

    #[test]
    fn decoder_bounds_unread_lines() {
        let mut dec = LineDecoder::new();
        for _ in 0..(MAX_QUEUED_LINES * 3) {
            dec.push(b"ok\r\n");
        }
        assert_eq!(
            dec.next_line(),
            Some(Err(PulserProtocolError::TooManyLines {
                limit: MAX_QUEUED_LINES
            }))
        );
        let rest: Vec<_> = std::iter::from_fn(|| dec.next_line()).collect();
        assert_eq!(rest.len(), MAX_QUEUED_LINES);
    }

    #[test]
    fn reader_skips_the_bnc_echo() {
        for d in [BNC_ECHO, BNC] {
            let mut r = ReplyReader::new(d);
            let cmd = SetPeriod(1e-4);
            let bytes = r.begin(&cmd).expect("encode");
            let sent = String::from_utf8(bytes.clone()).expect("ascii");
            r.push(&bytes); // the echo is exactly what was sent
            assert!(r.poll().is_none());
            r.push(b"ok\r\n");
            assert_eq!(r.poll(), Some(Ok(Reply::Ok)), "{sent}");
            assert!(r.poll().is_none());
            assert!(r.pending().is_none());
        }
        // An echo in another spelling of the same command is recognised too.
        let mut r = ReplyReader::new(BNC_ECHO);
        r.begin(&SetPeriod(1e-4)).expect("encode");
        r.push(b":puls0:per 1E-4\r\nok\r\n");
        assert_eq!(r.poll(), Some(Ok(Reply::Ok)));
        // A query with echo: the value follows the echoed line.
        let mut r = ReplyReader::new(BNC_ECHO);
        r.begin(&Identify).expect("encode");
        r.push(b"*IDN?\r\nBNC,575-8,1234,3.0\r\n");
        let Some(Ok(Reply::Identity(id))) = r.poll() else {
            panic!("identity after echo")
        };
        assert_eq!(id.model, "575-8");
        // Only one echo is skipped; a second copy is a protocol error.
        let mut r = ReplyReader::new(BNC_ECHO);
        r.begin(&Fire).expect("encode");
        r.push(b"*TRG\r\n*TRG\r\n");
        let e = r.poll().expect("reply").expect_err("double echo");
        assert_eq!(e.kind(), PulserErrorKind::Protocol);
        // An echo of another command is not skipped.
        let mut r = ReplyReader::new(BNC_ECHO);
        r.begin(&SetWidth(1e-8)).expect("encode");
        r.push(b":PULSE0:PER 0.0001\r\n");
        assert!(matches!(
            r.poll(),
            Some(Err(PulserProtocolError::UnexpectedReply { .. }))
        ));
    }

    #[test]
    fn reader_tracks_what_is_outstanding() {
        let mut r = ReplyReader::new(BNC);
        r.begin(&QueryPeriod).expect("encode");
        let e = r.begin(&QueryWidth).expect_err("still waiting");
        assert_eq!(e.kind(), PulserErrorKind::State);
        r.push(b"0.0001");
        assert!(r.poll().is_none());
        r.abandon();
        r.push(b"\r\nok\r\n");
        assert!(matches!(
            r.poll(),
            Some(Err(PulserProtocolError::Unsolicited { .. }))
        ));

        // A DG645 set leaves nothing pending; its LERR? does.
        let mut r = ReplyReader::new(DG);
        let b = r.begin(&SetPulsesPerTrigger(10)).expect("encode");
        assert_eq!(b, b"BURC 10\n");
        assert!(r.pending().is_none());
        r.begin(&QueryLastError).expect("encode");
        r.push(b"10\r\n");
        let e = r.poll().expect("reply").expect_err("queued error");
        assert_eq!(e.kind(), PulserErrorKind::InvalidSetting);
        // An over-long line ends the wait with an error.
        r.begin(&QueryPeriod).expect("encode");
        r.push(&[b'1'; MAX_LINE_LEN + 1]);
        assert!(matches!(
            r.poll(),
            Some(Err(PulserProtocolError::LineTooLong { .. }))
        ));
        assert!(r.pending().is_none());
    }

    #[test]
    fn idempotence() {
        for c in [
            Identify,
            Reset,
            ClearErrors,
            SetPeriod(1e-4),
            QueryPeriod,
            SetArmed(false),
            SetOutputEnabled(true),
            SetTriggerSource(TriggerSource::Software),
        ] {
            assert!(c.is_idempotent(), "{c:?}");
        }
        for c in [Fire, QueryLastError, SetArmed(true)] {
            assert!(!c.is_idempotent(), "{c:?}");
        }
        for d in [BNC, DG] {
            assert!(d.disarm_commands().iter().all(PulserCommand::is_idempotent));
        }
    }

    #[test]
    fn bnc_command_parsing_and_its_error_codes() {
        let ok = [
            (":PULSE0:PER 0.000100000000", SetPeriod(1e-4)),
            (":puls0:per 1e-4", SetPeriod(1e-4)),
            (":PULSE0:PERIOD   +1.0E-04 ", SetPeriod(1e-4)),
            (":PULS1:WIDTH 10e-9", SetWidth(1e-8)),
            (":PULSE1:DEL -2.5e-9", SetDelay(-2.5e-9)),
            (":PULSE0:MOD BURST", SetBurstMode(true)),
            (":PULSE0:BCO 7", SetPulsesPerTrigger(7)),
            (
                ":PULSE0:TRIG:MOD DIS",
                SetTriggerSource(TriggerSource::Internal),
            ),
            (":PULSE0:TRIG:LOG RIS", SetTriggerEdge(Edge::Rising)),
            (":PULSE0:TRIGGER:LEVEL 2.5", SetTriggerLevel(2.5)),
            (":PULSE0:STATE 1", SetArmed(true)),
            (":PULSE1:STAT off", SetOutputEnabled(false)),
            (":PULSE1:STATE?", QueryOutputEnabled),
            ("*idn?", Identify),
            ("*TRG", Fire),
        ];
        for (line, want) in ok {
            assert_eq!(BNC.parse_command(line), Ok(want), "{line}");
        }
        let bad = [
            ("PULSE0:PER 1", BncError::IncorrectPrefix),
            ("", BncError::MissingKeyword),
            (":PULSE0:", BncError::MissingKeyword),
            (":PULSE0::PER 1", BncError::MissingKeyword),
            (":PULSE0:FOO 1", BncError::InvalidKeyword),
            (":PULSE0:PERI 1", BncError::InvalidKeyword),
            (":PULSE:PER 1", BncError::InvalidKeyword),
            (":PULSE2:WIDT 1e-8", BncError::InvalidKeyword),
            ("*CLS", BncError::InvalidKeyword),
            (":PULSE0:PER", BncError::MissingParameter),
            (":PULSE0:PER abc", BncError::InvalidParameter),
            (":PULSE0:PER 1,2", BncError::InvalidParameter),
            (":PULSE0:MODE SING", BncError::InvalidParameter),
            (":PULSE0:PER? 1", BncError::InvalidParameter),
            ("*IDN", BncError::QueryOnly),
            ("*TRG?", BncError::NoQueryForm),
            ("*RST?", BncError::NoQueryForm),
        ];
        for (line, want) in bad {
            assert_eq!(
                BNC.parse_command(line),
                Err(InstrumentError::Bnc575(want)),
                "{line:?}"
            );
        }
    }

    #[test]
    fn dg645_command_parsing_and_its_error_codes() {
        use Dg645Error as E;
        let ok = [
            ("DLAY 2,0,1e-3", SetDelay(1e-3)),
            ("dlay 3, 2, +0.000000010000", SetWidth(1e-8)),
            ("DLAY?2", QueryDelay),
            ("DLAY? 3", QueryWidth),
            ("BURC 10", SetPulsesPerTrigger(10)),
            ("BURM?", QueryBurstMode),
            ("TSRC 5", SetTriggerSource(TriggerSource::Software)),
            ("TRAT 1000", SetTriggerInterval(1e-3)),
            ("INHB 3", SetArmed(false)),
            ("INHB 0", SetArmed(true)),
            ("LERR?", QueryLastError),
            ("*CLS", ClearErrors),
        ];
        for (line, want) in ok {
            assert_eq!(DG.parse_command(line), Ok(want), "{line}");
        }
        let bad = [
            ("FOO 1", E::UndefinedCommand),
            ("LAMP 1,2.5", E::UndefinedCommand),
            ("12", E::SyntaxError),
            ("", E::SyntaxError),
            ("BURC", E::MissingParameters),
            ("DLAY 2,0", E::MissingParameters),
            ("BURC 1,2", E::ExtraParameters),
            ("BURC? 1", E::ExtraParameters),
            ("DLAY 2,,1", E::NullParameter),
            ("BURP x", E::InvalidFloat),
            ("BURC 1.5", E::InvalidInteger),
            ("BURC 99999999999", E::IntegerOverflow),
            ("*TRG?", E::IllegalQuery),
            ("LERR 3", E::IllegalSet),
            ("*IDN", E::IllegalSet),
            ("TSRC 9", E::IllegalValue),
            ("TSRC 2", E::IllegalValue),
            ("DLAY 4,0,1e-6", E::IllegalValue),
            ("DLAY? 7", E::IllegalValue),
            ("TRAT 0", E::IllegalValue),
        ];
        for (line, want) in bad {
            assert_eq!(
                DG.parse_command(line),
                Err(InstrumentError::Dg645(want)),
                "{line:?}"
            );
        }
        let huge = "BURC ".to_owned() + &"1".repeat(MAX_LINE_LEN);
        assert_eq!(
            DG.parse_command(&huge),
            Err(InstrumentError::Dg645(E::ParameterOverflow))
        );
    }

    #[test]
    fn emulator_replies() {
        let ok: Result<Reply, InstrumentError> = Ok(Reply::Ok);
        assert_eq!(BNC.encode_reply(Some(&SetPeriod(1e-4)), &ok), b"ok\r\n");
        assert_eq!(
            BNC.encode_reply(
                None,
                &Err(InstrumentError::Bnc575(BncError::InvalidKeyword))
            ),
            b"?3\r\n"
        );
        assert_eq!(
            BNC.encode_reply(Some(&QueryBurstMode), &Ok(Reply::Value(Value::Flag(true)))),
            b"BURS\r\n"
        );
        assert_eq!(
            BNC_ECHO.encode_echo(":PULSE0:PER 1e-4"),
            b":PULSE0:PER 1e-4\r\n"
        );
        assert!(BNC.encode_echo(":PULSE0:PER 1e-4").is_empty());
        assert!(DG.encode_echo("BURC 1").is_empty());

        assert!(DG.encode_reply(Some(&SetPeriod(1e-4)), &ok).is_empty());
        assert!(DG.encode_reply(None, &ok).is_empty());
        assert!(DG
            .encode_reply(
                Some(&QueryPeriod),
                &Err(InstrumentError::Dg645(Dg645Error::NotAllowed))
            )
            .is_empty());
        assert_eq!(DG.encode_reply(Some(&QueryLastError), &ok), b"0\r\n");
        assert_eq!(
            DG.encode_reply(
                Some(&QueryLastError),
                &Err(InstrumentError::Dg645(Dg645Error::IllegalValue))
            ),
            b"10\r\n"
        );
        assert_eq!(
            DG.encode_reply(Some(&QueryDelay), &Ok(Reply::Value(Value::Seconds(1e-7)))),
            b"0,+0.000000100000\r\n"
        );
        let id = Identity {
            manufacturer: "Stanford Research Systems".into(),
            model: "DG645".into(),
            serial: "s/n001776".into(),
            firmware: "ver1.14.10E\r\n".into(),
        };
        assert_eq!(
            DG.encode_reply(Some(&Identify), &Ok(Reply::Identity(id))),
            b"Stanford Research Systems,DG645,s/n001776,ver1.14.10E??\r\n"
        );
    }

    #[test]
    fn configure_sequences() {
        let setup = PulserSetup {
            period_s: 1e-4,
            width_s: 1e-8,
            delay_s: 0.0,
            pulses_per_trigger: 100,
            trigger: TriggerSource::Software,
            external_edge: Edge::Rising,
            trigger_level_v: None,
        };
        let want = vec![
            SetBurstMode(true),
            SetPulsesPerTrigger(100),
            SetPeriod(1e-4),
            SetDelay(0.0),
            SetWidth(1e-8),
            SetTriggerSource(TriggerSource::Software),
        ];
        assert_eq!(BNC.configure_commands(&setup), Ok(want.clone()));
        assert_eq!(DG.configure_commands(&setup), Ok(want));

        let external = PulserSetup {
            trigger: TriggerSource::External,
            external_edge: Edge::Falling,
            trigger_level_v: Some(1.5),
            ..setup
        };
        let bnc = BNC.configure_commands(&external).expect("BNC external");
        assert!(bnc.contains(&SetTriggerEdge(Edge::Falling)));
        assert!(bnc.contains(&SetTriggerLevel(1.5)));
        let e = DG.configure_commands(&external).expect_err("DG645 falling");
        assert_eq!(e.kind(), PulserErrorKind::Unsupported);

        let internal = PulserSetup {
            trigger: TriggerSource::Internal,
            ..setup
        };
        let dg = DG.configure_commands(&internal).expect("DG645 internal");
        assert_eq!(&dg[..2], &[SetBurstMode(false), SetTriggerInterval(1e-4)]);
        let bnc = BNC.configure_commands(&internal).expect("BNC internal");
        assert_eq!(&bnc[..2], &[SetBurstMode(false), SetPeriod(1e-4)]);

        let bad = PulserSetup {
            period_s: f64::NAN,
            ..setup
        };
        assert_eq!(
            BNC.configure_commands(&bad).map_err(|e| e.kind()),
            Err(PulserErrorKind::InvalidSetting)
        );
        for d in [BNC, DG] {
            for c in d.connect_commands().iter().chain(&d.arm_commands()) {
                d.encode(c).expect("plan commands are encodable");
            }
        }
    }

    #[test]
    fn readback_confirmation_allows_instrument_rounding() {
        assert!(BNC.confirms(&SetWidth(1e-8), &Reply::Value(Value::Seconds(1.0004e-8))));
        assert!(!BNC.confirms(&SetWidth(1e-8), &Reply::Value(Value::Seconds(2e-8))));
        assert!(DG.confirms(&SetDelay(1e-6), &Reply::Value(Value::Seconds(1e-6 + 4e-12))));
        assert!(!DG.confirms(&SetDelay(1e-6), &Reply::Value(Value::Seconds(1e-6 + 1e-9))));
        assert!(BNC.confirms(
            &SetTriggerSource(TriggerSource::External),
            &Reply::Value(Value::Trigger(TriggerSource::Software))
        ));
        assert!(!DG.confirms(
            &SetTriggerSource(TriggerSource::External),
            &Reply::Value(Value::Trigger(TriggerSource::Software))
        ));
        assert!(!DG.confirms(&SetArmed(false), &Reply::Ok));
        assert!(!DG.confirms(&SetArmed(false), &Reply::Value(Value::Count(0))));
    }

    // ---- property tests ------------------------------------------------------------------

    fn log_time(min_exp: i32) -> impl Strategy<Value = f64> {
        (1.0f64..10.0, min_exp..4).prop_map(|(m, e)| m * 10f64.powi(e))
    }

    fn arb_trigger() -> impl Strategy<Value = TriggerSource> {
        prop_oneof![
            Just(TriggerSource::Internal),
            Just(TriggerSource::Software),
            Just(TriggerSource::External)
        ]
    }

    fn arb_edge() -> impl Strategy<Value = Edge> {
        prop_oneof![Just(Edge::Rising), Just(Edge::Falling)]
    }

    fn arb_set() -> impl Strategy<Value = PulserCommand> {
        prop_oneof![
            log_time(-12).prop_map(SetPeriod),
            log_time(-9).prop_map(SetTriggerInterval),
            log_time(-12).prop_map(SetWidth),
            (log_time(-12), any::<bool>()).prop_map(|(t, neg)| SetDelay(if neg { -t } else { t })),
            (-1e4f64..1e4).prop_map(SetDelay),
            any::<bool>().prop_map(SetBurstMode),
            (1u32..).prop_map(SetPulsesPerTrigger),
            arb_trigger().prop_map(SetTriggerSource),
            (-100.0f64..100.0).prop_map(SetTriggerLevel),
            arb_edge().prop_map(SetTriggerEdge),
        ]
    }

    fn arb_other() -> impl Strategy<Value = PulserCommand> {
        prop_oneof![
            any::<bool>().prop_map(SetOutputEnabled),
            any::<bool>().prop_map(SetArmed),
            Just(Identify),
            Just(Reset),
            Just(ClearErrors),
            Just(QueryLastError),
            Just(Fire),
        ]
    }

    const QUERIES: [PulserCommand; 11] = [
        QueryPeriod,
        QueryTriggerInterval,
        QueryWidth,
        QueryDelay,
        QueryBurstMode,
        QueryPulsesPerTrigger,
        QueryTriggerSource,
        QueryTriggerLevel,
        QueryTriggerEdge,
        QueryOutputEnabled,
        QueryArmed,
    ];

    fn arb_command() -> impl Strategy<Value = PulserCommand> {
        prop_oneof![
            4 => arb_set(),
            2 => arb_other(),
            2 => proptest::sample::select(QUERIES.to_vec()),
        ]
    }

    const DIALECTS: [Dialect; 3] = [BNC, BNC_ECHO, DG];

    fn all_commands() -> Vec<PulserCommand> {
        let mut v = QUERIES.to_vec();
        v.extend([
            Identify,
            Reset,
            ClearErrors,
            QueryLastError,
            Fire,
            SetPeriod(1e-4),
            SetArmed(true),
        ]);
        v
    }

    proptest! {
        #[test]
        fn encode_then_parse_command_round_trips(c in arb_command()) {
            for d in DIALECTS {
                match d.encode(&c) {
                    Ok(bytes) => {
                        let term = d.command_terminator();
                        prop_assert!(bytes.ends_with(term));
                        let line = std::str::from_utf8(&bytes[..bytes.len() - term.len()])
                            .expect("ascii");
                        prop_assert!(line.len() <= MAX_LINE_LEN);
                        prop_assert!(!last_param(line).contains(['e', 'E']), "{}", line);
                        let back = d.parse_command(line);
                        prop_assert!(
                            matches!(back, Ok(ref p) if d.equivalent(p, &c)),
                            "{:?} -> {:?} -> {:?}", c, line, back
                        );
                        // The host recognises its own line as an echo on the BNC.
                        prop_assert_eq!(d.is_echo(&c, line), d != DG);
                    }
                    Err(e) => prop_assert_eq!(e.kind(), PulserErrorKind::Unsupported),
                }
            }
        }

        #[test]
        fn emulator_readback_confirms_the_setting(c in arb_set(), echo_first in any::<bool>()) {
            for d in DIALECTS {
                let Ok(sent) = d.encode(&c) else { continue };
                let query = c.readback().expect("sets have read-backs");
                let value = c.set_value().expect("sets have values");
                let mut reader = ReplyReader::new(d);
                // The set itself.
                reader.begin(&c).expect("encodable");
                if d.expects_reply(&c) {
                    if echo_first && d != DG {
                        reader.push(&sent);
                    }
                    reader.push(&d.encode_reply(Some(&c), &Ok(Reply::Ok)));
                    prop_assert_eq!(reader.poll(), Some(Ok(Reply::Ok)));
                }
                // Its read-back.
                let q = reader.begin(&query).expect("query encodable");
                if echo_first && d != DG {
                    reader.push(&q);
                }
                reader.push(&d.encode_reply(Some(&query), &Ok(Reply::Value(value))));
                let reply = reader.poll().expect("complete line").expect("valid value");
                prop_assert!(d.confirms(&c, &reply), "{:?} read back as {:?}", c, reply);
                prop_assert!(reader.poll().is_none());
            }
        }

        #[test]
        fn decoder_and_parsers_never_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..600),
            cut in 0usize..600,
        ) {
            let mut dec = LineDecoder::new();
            let cut = cut.min(bytes.len());
            dec.push(&bytes[..cut]);
            dec.push(&bytes[cut..]);
            let cmds = all_commands();
            while let Some(item) = dec.next_line() {
                if let Ok(line) = item {
                    prop_assert!(line.len() <= MAX_LINE_LEN);
                    for d in DIALECTS {
                        for c in &cmds {
                            let _ = d.parse_reply(c, &line);
                            let _ = d.is_echo(c, &line);
                        }
                        let _ = d.parse_command(&line);
                    }
                }
            }
            prop_assert!(dec.partial_len() <= MAX_LINE_LEN);
            for d in DIALECTS {
                let mut r = ReplyReader::new(d);
                let _ = r.begin(&QueryPeriod);
                r.push(&bytes);
                for _ in 0..(MAX_QUEUED_LINES + 2) {
                    let _ = r.poll();
                }
            }
        }

        #[test]
        fn parsers_never_panic_on_arbitrary_text(s in "\\PC{0,300}") {
            for d in DIALECTS {
                for c in all_commands() {
                    let _ = d.parse_reply(&c, &s);
                }
                let _ = d.parse_command(&s);
                let _ = Identity::parse(&s);
            }
        }

        #[test]
        fn parsers_never_panic_on_near_miss_commands(
            s in "[:*]?[A-Za-z]{0,6}[0-9]{0,2}(:[A-Za-z]{0,6}){0,3}[?]? ?[-+0-9.eE, ]{0,20}"
        ) {
            for d in DIALECTS {
                if let Ok(c) = d.parse_command(&s) {
                    // Whatever parses is printable again in some form.
                    let _ = d.encode(&c);
                    let _ = d.encode_reply(Some(&c), &Ok(Reply::Ok));
                }
            }
        }
    }
}
