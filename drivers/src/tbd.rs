//! The real driver of the time-resolved bucket detector ("TBD"): an FPGA or MCU histogrammer
//! that speaks our own TBD histogram-frame protocol over a serial line or USB bulk endpoints.
//!
//! Everything about the bytes lives in the sans-IO module [`protocol`] (the reference encoder
//! and decoder, specified in the firmware-protocols README); this file only moves frames and
//! keeps time. The detector runs with the *host* pattern clock, which maps one to one onto the
//! engine's brackets:
//!
//! | trait call | frames |
//! | --- | --- |
//! | connect | Identify → Identity + Ack |
//! | [`BucketDetector::configure`] | Stop → Ack, Configure{clock = host} → Ack, Start → Ack |
//! | [`BucketDetector::begin_pattern`] | Open(m) → Ack |
//! | [`BucketDetector::end_pattern`] | Close(m) → Histogram(m) + Ack |
//!
//! Every exchange has a deadline, and the driver checks the device's frame counter on every
//! frame: a frame missing with no corruption to explain it is a protocol error that names the
//! gap, never silently lost data. A histogram that was damaged on the link (bad CRC) is the one
//! case the driver repairs: the device keeps the last closed pattern's histogram and sends it
//! again on a repeated Close of that pattern, so one resend is tried before giving up.
//!
//! After a timeout or a protocol error the driver no longer trusts the device's run state; the
//! next `begin_pattern` sends Stop (always safe to repeat) and restarts the run at the pattern
//! asked for, as the protocol's recovery rule prescribes, instead of a blind Open.

use std::fmt;
use std::time::Duration;

use async_trait::async_trait;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::Instant;
use tokio_serial::SerialStream;

use crate::describe::{DeviceInfo, DeviceRole, Setting};
use crate::detector::{BinSettings, BucketDetector, DetectorError, Histogram};
use crate::serial::SerialSelector;

/// The sans-IO TBD protocol, re-exported so that the byte-level emulator and its tests encode
/// and decode with exactly the code this driver uses, without a dependency of their own.
pub use r3dcgi_firmware_protocols::tbd as protocol;

use protocol::{
    frames_missed, Configure, Frame, FrameType, HistogramFlags, Identity, Message, Nack, NackCode,
    PatternClock, PatternCommand, Start, Status, TbdDecoder, TbdEncoder, TbdError, MAX_BINS,
};

/// Reply deadline for one command. The protocol lets a device take 100 ms and tells the host to
/// wait 250 ms (plus the transmit time of a histogram, which the driver adds on its own).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(250);

/// Baud rate for a serial TBD: the rate the protocol's throughput figures assume (about 70
/// histograms of 1 024 bins per second), and the highest that common USB-UART bridges run
/// reliably.
pub const DEFAULT_BAUD: u32 = 3_000_000;

/// Bytes read from the link at once: a 1 024-bin histogram frame fits in one read.
const READ_CHUNK: usize = 8192;

/// Histograms kept from one exchange; one Close should bring exactly one, so anything beyond a
/// couple is only counted (a babbling device cannot make the driver allocate without bound).
const MAX_HISTOGRAMS_KEPT: usize = 2;

/// A jump of the device's frame counter beyond this is reported as a restart rather than as a
/// number of lost frames, which no real link would lose.
const RESTART_JUMP: u32 = 1 << 20;

/// The exact Configure frame the driver sends for `bins`, so the emulator (and any other
/// device-side code) can compare a host's request against its own time axis with the very same
/// rounding. Times are whole picoseconds on the wire; settings that are not (to a part in a
/// million) are refused rather than silently rounded.
pub fn configure_message(bins: &BinSettings) -> Result<Configure, DetectorError> {
    bins.validate()?;
    let bin_width_ps = whole_ps(bins.bin_width_s, "bin_width_s")?;
    let bin_width_ps = u32::try_from(bin_width_ps).map_err(|_| DetectorError::InvalidSetting {
        setting: "bin_width_s".into(),
        message: format!(
            "{} s is wider than the protocol's 4.29 ms",
            bins.bin_width_s
        ),
    })?;
    if bin_width_ps == 0 {
        return Err(DetectorError::InvalidSetting {
            setting: "bin_width_s".into(),
            message: format!(
                "{} s is below the protocol's 1 ps resolution",
                bins.bin_width_s
            ),
        });
    }
    if bins.bins > MAX_BINS {
        return Err(DetectorError::InvalidSetting {
            setting: "bins".into(),
            message: format!(
                "{} bins exceed the TBD protocol's limit of {MAX_BINS}",
                bins.bins
            ),
        });
    }
    Ok(Configure {
        bin_width_ps,
        bins: bins.bins,
        offset_ps: whole_ps(bins.offset_s, "offset_s")?,
        clock: PatternClock::Host,
        dwell_ns: 0,
    })
}

/// Seconds to whole picoseconds, refusing what does not fit or is not whole.
fn whole_ps(seconds: f64, setting: &str) -> Result<u64, DetectorError> {
    let ps = seconds * 1e12;
    let rounded = ps.round();
    // 2^64 as f64: anything at or above it does not fit a u64.
    if !(0.0..18_446_744_073_709_551_616.0).contains(&rounded) {
        return Err(DetectorError::InvalidSetting {
            setting: setting.into(),
            message: format!("{seconds} s does not fit the protocol's picosecond field"),
        });
    }
    if (ps - rounded).abs() > 1e-6 * rounded.max(1.0) {
        return Err(DetectorError::InvalidSetting {
            setting: setting.into(),
            message: format!("{seconds} s is not a whole number of picoseconds"),
        });
    }
    Ok(rounded as u64)
}

/// How one exchange broke down, before it becomes a [`DetectorError`]: the resend decision
/// needs the finer split (a timeout after corruption is worth a resend, a plain one is not).
#[derive(Debug)]
enum Wire {
    /// The reply did not arrive before the deadline; `corrupted` if a damaged frame was seen.
    Timeout { corrupted: bool },
    /// End of file or an I/O error: the link is gone.
    Closed(String),
    /// The device refused the command.
    Refused(Nack),
    /// The frames made no sense for the command.
    Protocol(String),
}

/// What arrived while waiting for one command's Ack.
#[derive(Debug, Default)]
struct Exchange {
    histograms: Vec<protocol::Histogram>,
    surplus_histograms: usize,
    identity: Option<Identity>,
    /// A frame was lost to corruption (bad CRC, a cut-off frame) during the exchange.
    corrupted: bool,
    /// The first gap in the device's frame counter that no corruption explains.
    gap: Option<String>,
    /// A histogram frame whose CRCs were good but whose content broke a rule.
    malformed: Option<String>,
    /// The last decode error, for messages.
    last_error: Option<String>,
}

/// Why one Close exchange gave no histogram.
enum CloseFailure {
    /// The histogram (or the Ack) was damaged on the link: worth one resend.
    Corrupted(String),
    /// Anything else, final.
    Other(Wire),
}

fn io_reason(e: &std::io::Error) -> String {
    match e.raw_os_error() {
        Some(5) => format!("input/output error, the link was closed or unplugged ({e})"),
        Some(6) | Some(19) => format!("the device is gone ({e})"),
        _ => e.to_string(),
    }
}

/// A TBD histogrammer on a serial port (or, for tests and bridges, on any byte stream).
///
/// The stream is generic so that the exact code that drives the hardware runs against an
/// in-memory duplex in unit tests and against the byte-level emulator on a pseudo-terminal.
pub struct TbdDetector<S = SerialStream>
where
    S: AsyncRead + AsyncWrite + Unpin + Send,
{
    stream: S,
    encoder: TbdEncoder,
    decoder: TbdDecoder,
    buf: Box<[u8]>,
    timeout: Duration,
    /// Link speed in bytes per second when known (a serial line), to add transmit times.
    bytes_per_s: Option<u32>,
    label: String,
    identity: Identity,
    /// The settings and the frame they were sent as, once a configure succeeded.
    config: Option<(BinSettings, Configure)>,
    /// A Start was acknowledged and no Stop since.
    running: bool,
    /// The run's next pattern index, as the device counts it.
    next_pattern: u64,
    /// The pattern the device has open.
    open: Option<u64>,
    /// The device's run state is unknown (after a timeout or a protocol error).
    desync: bool,
    disconnected: Option<String>,
    last_device_seq: Option<u32>,
    corrupted_since_frame: bool,
    last_status: Option<Status>,
    crc_errors: u64,
    retries: u64,
}

impl<S> fmt::Debug for TbdDetector<S>
where
    S: AsyncRead + AsyncWrite + Unpin + Send,
{
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TbdDetector")
            .field("label", &self.label)
            .field("identity", &self.identity)
            .field("config", &self.config)
            .field("running", &self.running)
            .field("next_pattern", &self.next_pattern)
            .field("open", &self.open)
            .field("desync", &self.desync)
            .field("disconnected", &self.disconnected)
            .finish_non_exhaustive()
    }
}

impl TbdDetector<SerialStream> {
    /// Opens the port (8N1, no flow control) and identifies the device, so that a wrong port or
    /// a dead device fails at start-up rather than at the first pattern. A port that cannot be
    /// opened is reported as [`DetectorError::Disconnected`].
    pub async fn connect(
        selector: &SerialSelector,
        baud: u32,
        timeout: Duration,
    ) -> Result<Self, DetectorError> {
        let stream = selector
            .open(baud)
            .map_err(|e| DetectorError::Disconnected(format!("cannot open {selector}: {e}")))?;
        Self::start(stream, timeout, selector.to_string(), Some(baud / 10)).await
    }
}

impl<S> TbdDetector<S>
where
    S: AsyncRead + AsyncWrite + Unpin + Send,
{
    /// Connects over an already open stream (a pseudo-terminal, a USB bulk pipe adapter, an
    /// in-memory duplex) with the same identification as [`TbdDetector::connect`]. `label`
    /// names the link in messages and in [`BucketDetector::describe`]. The link speed is
    /// unknown here, so deadlines are `timeout` alone.
    pub async fn with_stream(
        stream: S,
        timeout: Duration,
        label: impl Into<String>,
    ) -> Result<Self, DetectorError> {
        Self::start(stream, timeout, label.into(), None).await
    }

    async fn start(
        stream: S,
        timeout: Duration,
        label: String,
        bytes_per_s: Option<u32>,
    ) -> Result<Self, DetectorError> {
        let mut d = Self {
            stream,
            encoder: TbdEncoder::new(),
            decoder: TbdDecoder::new(),
            buf: vec![0u8; READ_CHUNK].into_boxed_slice(),
            timeout: timeout.max(Duration::from_millis(1)),
            bytes_per_s: bytes_per_s.filter(|&b| b > 0),
            label,
            identity: Identity {
                max_bins: 0,
                min_bin_width_ps: 0,
                max_bin_width_ps: 0,
                firmware: protocol::FirmwareVersion::default(),
                vendor: String::new(),
                model: String::new(),
                serial: String::new(),
            },
            config: None,
            running: false,
            next_pattern: 0,
            open: None,
            desync: true,
            disconnected: None,
            last_device_seq: None,
            corrupted_since_frame: false,
            last_status: None,
            crc_errors: 0,
            retries: 0,
        };
        // Whatever the device sent before (a previous session's frames) is not ours: lenient.
        let ex = match d.request(Message::Identify, d.timeout, false).await {
            Ok(ex) => ex,
            Err(w) => return Err(d.fail("connect", w)),
        };
        match ex.identity {
            Some(id) => d.identity = id,
            None => {
                return Err(DetectorError::Protocol(format!(
                    "{}: the device acknowledged Identify without sending its Identity",
                    d.label
                )))
            }
        }
        Ok(d)
    }

    /// The device's Identity frame as read at connect, kept verbatim for the run record.
    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// Frames that arrived damaged (bad CRC), so that a flaky cable shows in the run record
    /// before it fails a run.
    pub fn crc_errors(&self) -> u64 {
        self.crc_errors
    }

    /// How many histograms were asked for again after corruption, for the same reason as
    /// [`Self::crc_errors`].
    pub fn retries(&self) -> u64 {
        self.retries
    }

    /// The last unprompted Status frame, for diagnosing a device that went into its fault state.
    pub fn last_status(&self) -> Option<&Status> {
        self.last_status.as_ref()
    }

    fn closed(&self) -> Result<(), DetectorError> {
        match &self.disconnected {
            Some(why) => Err(DetectorError::Disconnected(format!(
                "{}: {why}",
                self.label
            ))),
            None => Ok(()),
        }
    }

    /// The most bins the device takes: its own limit, within the protocol's.
    fn max_bins(&self) -> u32 {
        self.identity.max_bins.min(MAX_BINS)
    }

    /// Deadline of an exchange whose reply carries `reply_bytes`: the protocol's host timeout
    /// plus the reply's transmit time when the link speed is known.
    fn wait_for(&self, reply_bytes: usize) -> Duration {
        match self.bytes_per_s {
            Some(rate) => {
                self.timeout + Duration::from_secs_f64(reply_bytes as f64 / f64::from(rate))
            }
            None => self.timeout,
        }
    }

    // ---- error mapping -------------------------------------------------------------------

    fn fail(&mut self, operation: &str, wire: Wire) -> DetectorError {
        match wire {
            Wire::Timeout { .. } => {
                self.lose_step();
                DetectorError::Timeout {
                    operation: operation.to_owned(),
                }
            }
            Wire::Closed(why) => {
                let e = DetectorError::Disconnected(format!("{}: {why}", self.label));
                self.disconnected = Some(why);
                self.lose_step();
                e
            }
            Wire::Refused(nack) => self.refusal(operation, &nack),
            Wire::Protocol(m) => {
                self.lose_step();
                DetectorError::Protocol(format!("{}: {operation}: {m}", self.label))
            }
        }
    }

    /// Forgets the device's run state, so the next pattern restarts the run.
    fn lose_step(&mut self) {
        self.desync = true;
        self.open = None;
    }

    fn refusal(&mut self, operation: &str, nack: &Nack) -> DetectorError {
        let what = format!(
            "{}: {operation}: the device refused command {:#04x} ({})",
            self.label,
            nack.command,
            nack.code.kind()
        );
        let setting = |setting: &str, message: String| DetectorError::InvalidSetting {
            setting: setting.to_owned(),
            message,
        };
        match nack.code {
            NackCode::BinsOutOfRange => setting(
                "bins",
                format!("{what}: the device takes at most {} bins", nack.detail),
            ),
            NackCode::BinWidthOutOfRange => setting(
                "bin_width_s",
                format!(
                    "{what}: not a bin width the device makes (resolution {} ps)",
                    nack.detail
                ),
            ),
            NackCode::OffsetOutOfRange => setting(
                "offset_s",
                format!(
                    "{what}: beyond the device's delay range (at most {} ns)",
                    nack.detail
                ),
            ),
            NackCode::DwellOutOfRange => setting(
                "dwell_ns",
                format!("{what}: the device's largest dwell is {} ns", nack.detail),
            ),
            NackCode::Fault => {
                self.lose_step();
                let code = u8::try_from(nack.detail).unwrap_or(u8::MAX);
                DetectorError::Device(format!(
                    "{what}: the device is in its fault state ({:?})",
                    protocol::FaultCode::from_code(code)
                ))
            }
            NackCode::Other(code) => {
                self.lose_step();
                DetectorError::Device(format!("{what}: unknown refusal code {code}"))
            }
            NackCode::WrongPattern => {
                self.lose_step();
                DetectorError::Protocol(format!(
                    "{what}: the device expected pattern index {} (low 32 bits)",
                    nack.detail
                ))
            }
            NackCode::Malformed
            | NackCode::UnknownCommand
            | NackCode::UnsupportedVersion
            | NackCode::Busy
            | NackCode::NotConfigured
            | NackCode::WrongState => {
                self.lose_step();
                DetectorError::Protocol(format!("{what} (detail {})", nack.detail))
            }
        }
    }

    // ---- byte moving ---------------------------------------------------------------------

    async fn write(&mut self, bytes: &[u8], deadline: Instant) -> Result<(), Wire> {
        let stream = &mut self.stream;
        let io = async move {
            stream.write_all(bytes).await?;
            stream.flush().await
        };
        match tokio::time::timeout_at(deadline, io).await {
            Err(_) => Err(Wire::Timeout { corrupted: false }),
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(Wire::Closed(io_reason(&e))),
        }
    }

    /// Checks the device's frame counter at a frame whose `seq` can be trusted.
    fn track(&mut self, seq: u32, strict: bool, ex: &mut Exchange) {
        if let Some(prev) = self.last_device_seq {
            let missed = frames_missed(prev, seq);
            if missed != 0 && strict && !self.corrupted_since_frame && ex.gap.is_none() {
                ex.gap = Some(if missed >= RESTART_JUMP {
                    format!(
                        "the device's frame counter jumped from {prev} to {seq} (did it restart?)"
                    )
                } else {
                    format!("{missed} device frame(s) lost between seq {prev} and seq {seq}")
                });
            }
        }
        self.last_device_seq = Some(seq);
        self.corrupted_since_frame = false;
    }

    fn note_decode_error(&mut self, e: TbdError, strict: bool, ex: &mut Exchange) {
        match &e {
            TbdError::HeaderCrc { .. }
            | TbdError::FrameCrc { .. }
            | TbdError::TooLarge { .. }
            | TbdError::Truncated { .. } => {
                if matches!(e, TbdError::HeaderCrc { .. } | TbdError::FrameCrc { .. }) {
                    self.crc_errors += 1;
                }
                self.corrupted_since_frame = true;
                ex.corrupted = true;
            }
            // Noise between frames, or the rest of a damaged frame after its first byte.
            TbdError::BadMagic { .. } => {}
            // Skipped whole with good CRCs, so their sequence numbers count.
            TbdError::UnknownFrameType { seq, .. }
            | TbdError::UnsupportedVersion { seq, .. }
            | TbdError::InvalidField { seq, .. } => {
                let seq = *seq;
                if let TbdError::InvalidField { frame_type, .. } = e {
                    if frame_type == FrameType::Histogram.code() {
                        ex.malformed = Some(e.to_string());
                    }
                }
                self.track(seq, strict, ex);
            }
            // The decoder never produces refusals; nothing to do.
            TbdError::Nack { .. } => {}
        }
        ex.last_error = Some(e.to_string());
    }

    /// The next good frame, or why none came before `deadline`.
    async fn next_frame(
        &mut self,
        deadline: Instant,
        strict: bool,
        ex: &mut Exchange,
    ) -> Result<Frame, Wire> {
        loop {
            while let Some(r) = self.decoder.next_frame() {
                match r {
                    Ok(f) if !f.message.frame_type().from_device() => {
                        return Err(Wire::Protocol(format!(
                            "received a host command ({:?}): is the line looped back?",
                            f.message.frame_type()
                        )));
                    }
                    Ok(f) => {
                        self.track(f.seq, strict, ex);
                        return Ok(f);
                    }
                    Err(e) => self.note_decode_error(e, strict, ex),
                }
            }
            // A device that never stops talking must not keep the driver past its deadline.
            if Instant::now() >= deadline {
                return Err(Wire::Timeout {
                    corrupted: ex.corrupted,
                });
            }
            match tokio::time::timeout_at(deadline, self.stream.read(&mut self.buf[..])).await {
                Err(_) => {
                    return Err(Wire::Timeout {
                        corrupted: ex.corrupted,
                    })
                }
                Ok(Ok(0)) => {
                    // Whatever partial frame is left will never be completed.
                    let _ = self.decoder.finish();
                    return Err(Wire::Closed("end of file: the link was closed".into()));
                }
                Ok(Ok(n)) => {
                    let got = self.buf.get(..n).unwrap_or(&[]);
                    self.decoder.push(got);
                }
                Ok(Err(e)) => return Err(Wire::Closed(io_reason(&e))),
            }
        }
    }

    /// Sends `message` and collects what arrives until its Ack (or Nack). With `strict` off
    /// (at connect and while recovering) gaps in the device's frame counter are not errors,
    /// because frames of an abandoned exchange may be in flight.
    async fn request(
        &mut self,
        message: Message,
        wait: Duration,
        strict: bool,
    ) -> Result<Exchange, Wire> {
        self.closed_wire()?;
        let deadline = Instant::now() + wait;
        let command = message.frame_type().code();
        let mut bytes = Vec::new();
        let seq = self
            .encoder
            .encode_into(&message, &mut bytes)
            .map_err(|e| Wire::Protocol(format!("cannot encode {:?}: {e}", message)))?;
        self.write(&bytes, deadline).await?;
        let mut ex = Exchange::default();
        loop {
            let frame = self.next_frame(deadline, strict, &mut ex).await?;
            match frame.message {
                Message::Ack(a) if a.command_seq == seq => {
                    if a.command != command {
                        return Err(Wire::Protocol(format!(
                            "the Ack of seq {seq} names command {:#04x}, but {command:#04x} was sent",
                            a.command
                        )));
                    }
                    return Ok(ex);
                }
                Message::Nack(n) if n.command_seq == seq => return Err(Wire::Refused(n)),
                // Replies to an abandoned command.
                Message::Ack(_) | Message::Nack(_) => {}
                Message::Histogram(h) => {
                    if ex.histograms.len() < MAX_HISTOGRAMS_KEPT {
                        ex.histograms.push(h);
                    } else {
                        ex.surplus_histograms = ex.surplus_histograms.saturating_add(1);
                    }
                }
                Message::Identity(id) => ex.identity = Some(id),
                Message::Status(s) => self.last_status = Some(s),
                // Host commands were refused in next_frame already.
                Message::Identify
                | Message::Configure(_)
                | Message::Start(_)
                | Message::Stop
                | Message::Open(_)
                | Message::Close(_) => {}
            }
        }
    }

    fn closed_wire(&self) -> Result<(), Wire> {
        match &self.disconnected {
            Some(why) => Err(Wire::Closed(why.clone())),
            None => Ok(()),
        }
    }

    /// A strict exchange whose only expected content is the Ack.
    async fn command(&mut self, message: Message, operation: &str) -> Result<(), DetectorError> {
        let wait = self.wait_for(0);
        match self.request(message, wait, true).await {
            Ok(ex) => match ex.gap {
                Some(gap) => Err(self.fail(operation, Wire::Protocol(gap))),
                None => Ok(()),
            },
            Err(w) => Err(self.fail(operation, w)),
        }
    }

    /// Stop (answered in any state, and safe to repeat) and then Start at `first_pattern`: the
    /// way back to a known run state.
    async fn restart(&mut self, first_pattern: u64, operation: &str) -> Result<(), DetectorError> {
        self.running = false;
        self.open = None;
        self.desync = true;
        self.stop(operation).await?;
        self.start_run(first_pattern, operation).await
    }

    /// Stop, answered in every state: it ends a run (throwing an open pattern away) and its Ack
    /// comes after anything still in flight, so stale frames are drained without strictness.
    async fn stop(&mut self, operation: &str) -> Result<(), DetectorError> {
        let wait = self.wait_for(0);
        match self.request(Message::Stop, wait, false).await {
            Ok(_) => Ok(()),
            Err(w) => Err(self.fail(operation, w)),
        }
    }

    /// Start of a host-clocked run whose first pattern is `first_pattern`.
    async fn start_run(
        &mut self,
        first_pattern: u64,
        operation: &str,
    ) -> Result<(), DetectorError> {
        self.command(
            Message::Start(Start {
                first_pattern,
                pattern_count: 0,
            }),
            operation,
        )
        .await?;
        self.running = true;
        self.next_pattern = first_pattern;
        self.desync = false;
        Ok(())
    }

    /// One Close of `pattern` and its histogram.
    async fn close_once(
        &mut self,
        pattern: u64,
        config: &Configure,
    ) -> Result<Histogram, CloseFailure> {
        let reply_bytes = 64usize.saturating_add(4usize.saturating_mul(config.bins as usize));
        let wait = self.wait_for(reply_bytes);
        let ex = match self
            .request(Message::Close(PatternCommand { pattern }), wait, true)
            .await
        {
            Ok(ex) => ex,
            Err(Wire::Timeout { corrupted: true }) => {
                return Err(CloseFailure::Corrupted(format!(
                    "a damaged frame arrived and the Ack of Close never did within {:.3} s",
                    wait.as_secs_f64()
                )))
            }
            Err(w) => return Err(CloseFailure::Other(w)),
        };
        // The device has closed the pattern, whatever arrived.
        self.open = None;
        self.next_pattern = pattern.saturating_add(1);
        let count = ex.histograms.len().saturating_add(ex.surplus_histograms);
        if count > 1 {
            return Err(CloseFailure::Other(Wire::Protocol(format!(
                "the device sent {count} histograms for one Close of pattern {pattern}"
            ))));
        }
        if let Some(gap) = ex.gap {
            return Err(CloseFailure::Other(Wire::Protocol(format!(
                "{gap}; the histogram of pattern {pattern} cannot be trusted to be complete"
            ))));
        }
        let Some(h) = ex.histograms.into_iter().next() else {
            if ex.corrupted {
                return Err(CloseFailure::Corrupted(
                    ex.last_error
                        .unwrap_or_else(|| "a frame arrived damaged".into()),
                ));
            }
            return Err(CloseFailure::Other(Wire::Protocol(match ex.malformed {
                Some(e) => format!("the histogram of pattern {pattern} was malformed: {e}"),
                None => format!(
                    "the device acknowledged Close of pattern {pattern} without sending its histogram"
                ),
            })));
        };
        accept(pattern, config, h).map_err(|m| CloseFailure::Other(Wire::Protocol(m)))
    }
}

/// Checks a histogram frame against the pattern closed and the configuration sent.
fn accept(pattern: u64, config: &Configure, h: protocol::Histogram) -> Result<Histogram, String> {
    if let Err(gap) = protocol::check_sequence(pattern, &h) {
        return Err(if h.flags.contains(HistogramFlags::DROPPED) {
            format!(
                "the device dropped {} histogram(s) before this one ({gap})",
                h.dropped
            )
        } else {
            format!("histogram out of sequence: {gap}")
        });
    }
    if h.bin_width_ps != config.bin_width_ps
        || h.offset_ps != config.offset_ps
        || h.bins() != config.bins
    {
        return Err(format!(
            "the histogram of pattern {pattern} has {} bins of {} ps from {} ps, but {} bins of \
             {} ps from {} ps were configured (a stale configuration?)",
            h.bins(),
            h.bin_width_ps,
            h.offset_ps,
            config.bins,
            config.bin_width_ps,
            config.offset_ps
        ));
    }
    // Overflowed counts are garbage, clamped ones lower bounds: either way the reconstruction
    // must leave the pattern out, which is what `saturated` tells it.
    let saturated =
        h.flags.contains(HistogramFlags::SATURATED) || h.flags.contains(HistogramFlags::OVERFLOW);
    Ok(Histogram {
        pattern,
        counts: h.counts,
        saturated,
    })
}

#[async_trait]
impl<S> BucketDetector for TbdDetector<S>
where
    S: AsyncRead + AsyncWrite + Unpin + Send,
{
    fn describe(&self) -> DeviceInfo {
        let id = &self.identity;
        let ps = |v: u64| v as f64 * 1e-12;
        let mut settings = vec![
            Setting::plain("port", self.label.clone()),
            Setting::plain("pattern_clock", "host"),
            Setting::plain("max_bins", id.max_bins),
            Setting::with_unit("min_bin_width", ps(u64::from(id.min_bin_width_ps)), "s"),
            Setting::with_unit("max_bin_width", ps(u64::from(id.max_bin_width_ps)), "s"),
        ];
        if let Some((bins, _)) = &self.config {
            settings.push(Setting::with_unit("bin_width", bins.bin_width_s, "s"));
            settings.push(Setting::plain("bins", bins.bins));
            settings.push(Setting::with_unit("offset", bins.offset_s, "s"));
        }
        settings.push(Setting::plain("crc_errors", self.crc_errors));
        settings.push(Setting::plain("retries", self.retries));
        let model = format!("{} {}", id.vendor, id.model).trim().to_owned();
        DeviceInfo {
            role: DeviceRole::Detector,
            backend: "tbd".into(),
            model: if model.is_empty() {
                "TBD histogrammer".into()
            } else {
                model
            },
            identity: format!(
                "serial {}, firmware {}.{}.{}",
                id.serial, id.firmware.major, id.firmware.minor, id.firmware.patch
            ),
            settings,
        }
    }

    async fn configure(&mut self, bins: &BinSettings) -> Result<(), DetectorError> {
        self.closed()?;
        let wire = configure_message(bins)?;
        let id = &self.identity;
        if wire.bins > self.max_bins() {
            return Err(DetectorError::InvalidSetting {
                setting: "bins".into(),
                message: format!(
                    "{}: {} bins exceed the device's maximum of {}",
                    self.label,
                    wire.bins,
                    self.max_bins()
                ),
            });
        }
        let width_ok = wire.bin_width_ps >= id.min_bin_width_ps
            && wire.bin_width_ps <= id.max_bin_width_ps
            && (id.min_bin_width_ps == 0 || wire.bin_width_ps % id.min_bin_width_ps == 0);
        if !width_ok {
            return Err(DetectorError::InvalidSetting {
                setting: "bin_width_s".into(),
                message: format!(
                    "{}: {} ps is not a multiple of the device's {} ps resolution within {}..={} ps",
                    self.label,
                    wire.bin_width_ps,
                    id.min_bin_width_ps,
                    id.min_bin_width_ps,
                    id.max_bin_width_ps
                ),
            });
        }
        // A run left over from an earlier session (or configure) would refuse Configure as
        // Busy; Stop first, whose Ack also drains anything in flight.
        self.config = None;
        self.running = false;
        self.open = None;
        self.desync = true;
        self.stop("configure").await?;
        self.command(Message::Configure(wire), "configure").await?;
        self.config = Some((*bins, wire));
        self.start_run(0, "configure").await
    }

    async fn begin_pattern(&mut self, pattern: u64) -> Result<(), DetectorError> {
        self.closed()?;
        if self.config.is_none() {
            return Err(DetectorError::InvalidSetting {
                setting: "bins".into(),
                message: format!(
                    "{}: configure the detector before beginning pattern {pattern}",
                    self.label
                ),
            });
        }
        if self.desync || !self.running || self.open.is_some() || self.next_pattern != pattern {
            self.restart(pattern, "begin_pattern").await?;
        }
        self.command(Message::Open(PatternCommand { pattern }), "begin_pattern")
            .await?;
        self.open = Some(pattern);
        Ok(())
    }

    async fn end_pattern(&mut self, pattern: u64) -> Result<Histogram, DetectorError> {
        self.closed()?;
        let Some((_, config)) = self.config else {
            return Err(DetectorError::NotAcquiring { pattern });
        };
        if self.open != Some(pattern) || self.desync {
            return Err(DetectorError::NotAcquiring { pattern });
        }
        let first = match self.close_once(pattern, &config).await {
            Ok(h) => return Ok(h),
            Err(CloseFailure::Other(w)) => return Err(self.fail("end_pattern", w)),
            Err(CloseFailure::Corrupted(why)) => why,
        };
        // The device keeps the last closed histogram and sends it again on a repeated Close.
        self.retries += 1;
        match self.close_once(pattern, &config).await {
            Ok(h) => Ok(h),
            Err(CloseFailure::Corrupted(again)) => Err(self.fail(
                "end_pattern",
                Wire::Protocol(format!(
                    "crc error: the histogram of pattern {pattern} arrived damaged twice \
                     ({first}; on the resend: {again})"
                )),
            )),
            Err(CloseFailure::Other(Wire::Refused(n))) => Err(self.fail(
                "end_pattern",
                Wire::Protocol(format!(
                    "crc error: the histogram of pattern {pattern} arrived damaged ({first}) and \
                     the device refused to send it again ({})",
                    n.code.kind()
                )),
            )),
            Err(CloseFailure::Other(w)) => Err(self.fail("end_pattern", w)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{Ack, FirmwareVersion};
    use std::sync::{Arc, Mutex};
    use tokio::io::DuplexStream;

    const T: Duration = Duration::from_millis(200);

    fn bins() -> BinSettings {
        BinSettings {
            bin_width_s: 100e-12,
            bins: 8,
            offset_s: 0.0,
        }
    }

    /// What the scripted device does wrong, and what it saw.
    #[derive(Debug, Default)]
    struct Script {
        max_bins: u32,
        /// The first this many histogram sends carry a bad frame CRC.
        corrupt_sends: u32,
        /// The histogram of this pattern is not sent, but its sequence number is used up.
        drop_of: Option<u64>,
        /// Close of this pattern gets no answer at all.
        silent_close_of: Option<u64>,
        /// The Ack (not the histogram) of this pattern's first Close is corrupted.
        corrupt_ack_of: Option<u64>,
        /// Configure is refused with this code.
        nack_configure: Option<NackCode>,
        /// Open is refused with this code.
        nack_open: Option<NackCode>,
        /// Flags and drop count put on every histogram.
        flags: HistogramFlags,
        dropped: u32,
        /// Histograms carry this index instead of the closed pattern's.
        index_offset: u64,
        /// The link is closed when this pattern is closed.
        hang_up_at: Option<u64>,
        /// Commands received, in order.
        seen: Vec<Message>,
    }

    fn counts(pattern: u64, n: u32) -> Vec<u32> {
        (0..n).map(|i| pattern as u32 * 100 + i).collect()
    }

    /// A tiny scripted device on the far end of an in-memory duplex.
    fn device(script: Script) -> (DuplexStream, Arc<Mutex<Script>>) {
        let (host, mut dev) = tokio::io::duplex(1 << 20);
        let script = Arc::new(Mutex::new(script));
        let s = script.clone();
        tokio::spawn(async move {
            let mut dec = TbdDecoder::new();
            let mut enc = TbdEncoder::new();
            let mut buf = vec![0u8; 4096];
            let mut config: Option<Configure> = None;
            let mut last: Option<protocol::Histogram> = None;
            loop {
                let n = match dev.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(n) => n,
                };
                dec.push(&buf[..n]);
                let mut out = Vec::new();
                while let Some(r) = dec.next_frame() {
                    let Ok(f) = r else { continue };
                    let mut sc = s.lock().expect("script");
                    sc.seen.push(f.message.clone());
                    let ack = Message::Ack(Ack {
                        command_seq: f.seq,
                        command: f.message.frame_type().code(),
                    });
                    let nack = |code| {
                        Message::Nack(Nack {
                            command_seq: f.seq,
                            command: f.message.frame_type().code(),
                            code,
                            detail: 3,
                        })
                    };
                    match &f.message {
                        Message::Identify => {
                            let id = Identity {
                                max_bins: sc.max_bins,
                                min_bin_width_ps: 10,
                                max_bin_width_ps: 10_000,
                                firmware: FirmwareVersion {
                                    major: 2,
                                    minor: 1,
                                    patch: 7,
                                },
                                vendor: "Acme".into(),
                                model: "TBD-1".into(),
                                serial: "SN42".into(),
                            };
                            enc.encode_into(&Message::Identity(id), &mut out)
                                .expect("id");
                            enc.encode_into(&ack, &mut out).expect("ack");
                        }
                        Message::Configure(c) => {
                            if let Some(code) = sc.nack_configure {
                                enc.encode_into(&nack(code), &mut out).expect("nack");
                            } else {
                                config = Some(*c);
                                enc.encode_into(&ack, &mut out).expect("ack");
                            }
                        }
                        Message::Open(_) if sc.nack_open.is_some() => {
                            let code = sc.nack_open.unwrap_or(NackCode::Busy);
                            enc.encode_into(&nack(code), &mut out).expect("nack");
                        }
                        Message::Close(p) => {
                            let m = p.pattern;
                            if sc.hang_up_at == Some(m) {
                                return;
                            }
                            if sc.silent_close_of == Some(m) {
                                continue;
                            }
                            let c = config.unwrap_or(Configure {
                                bin_width_ps: 1,
                                bins: 1,
                                offset_ps: 0,
                                clock: PatternClock::Host,
                                dwell_ns: 0,
                            });
                            let h = match &last {
                                Some(h) if h.pattern_index == m + sc.index_offset => h.clone(),
                                _ => protocol::Histogram {
                                    pattern_index: m + sc.index_offset,
                                    bin_width_ps: c.bin_width_ps,
                                    offset_ps: c.offset_ps,
                                    flags: sc.flags,
                                    dropped: sc.dropped,
                                    sync_count: 10,
                                    counts: counts(m, c.bins),
                                },
                            };
                            last = Some(h.clone());
                            let start = out.len();
                            enc.encode_into(&Message::Histogram(h), &mut out)
                                .expect("histogram");
                            if sc.drop_of == Some(m) {
                                sc.drop_of = None;
                                out.truncate(start);
                            } else if sc.corrupt_sends > 0 {
                                sc.corrupt_sends -= 1;
                                if let Some(b) = out.last_mut() {
                                    *b ^= 0x5A;
                                }
                            }
                            enc.encode_into(&ack, &mut out).expect("ack");
                            if sc.corrupt_ack_of == Some(m) {
                                sc.corrupt_ack_of = None;
                                if let Some(b) = out.last_mut() {
                                    *b ^= 0x5A;
                                }
                            }
                        }
                        _ => {
                            enc.encode_into(&ack, &mut out).expect("ack");
                        }
                    }
                }
                if dev.write_all(&out).await.is_err() {
                    return;
                }
            }
        });
        (host, script)
    }

    fn script() -> Script {
        Script {
            max_bins: 4096,
            ..Script::default()
        }
    }

    async fn ready(s: Script) -> (TbdDetector<DuplexStream>, Arc<Mutex<Script>>) {
        let (stream, script) = device(s);
        let mut d = TbdDetector::with_stream(stream, T, "duplex")
            .await
            .expect("connects");
        d.configure(&bins()).await.expect("configures");
        (d, script)
    }

    fn seen(s: &Arc<Mutex<Script>>) -> Vec<Message> {
        s.lock().expect("script").seen.clone()
    }

    #[tokio::test]
    async fn connect_configure_begin_end() {
        let (mut d, script) = ready(script()).await;
        assert_eq!(d.identity().serial, "SN42");
        let info = d.describe();
        assert_eq!(info.backend, "tbd");
        assert_eq!(info.model, "Acme TBD-1");
        assert!(info.identity.contains("SN42") && info.identity.contains("2.1.7"));
        let width = info
            .settings
            .iter()
            .find(|s| s.name == "bin_width")
            .expect("bin width");
        assert_eq!(width.unit.as_deref(), Some("s"));
        for m in 0..3 {
            d.begin_pattern(m).await.expect("begin");
            let h = d.end_pattern(m).await.expect("end");
            assert_eq!(h.pattern, m);
            assert_eq!(h.counts, counts(m, 8));
            assert!(!h.saturated);
        }
        let kinds: Vec<FrameType> = seen(&script).iter().map(Message::frame_type).collect();
        assert_eq!(
            kinds[..4],
            [
                FrameType::Identify,
                FrameType::Stop,
                FrameType::Configure,
                FrameType::Start
            ]
        );
        let Some(Message::Configure(c)) = seen(&script).get(2).cloned() else {
            panic!("no configure");
        };
        assert_eq!(c.clock, PatternClock::Host);
        assert_eq!((c.bin_width_ps, c.bins, c.offset_ps), (100, 8, 0));
        // Three patterns in sequence need no restart: Open, Close each.
        assert_eq!(kinds.len(), 4 + 6);
        assert_eq!(d.retries(), 0);
    }

    #[tokio::test]
    async fn saturated_and_overflowed_histograms_are_flagged_but_kept() {
        for flag in [HistogramFlags::SATURATED, HistogramFlags::OVERFLOW] {
            let (mut d, _) = ready(Script {
                flags: flag,
                ..script()
            })
            .await;
            d.begin_pattern(0).await.expect("begin");
            let h = d.end_pattern(0).await.expect("end");
            assert!(h.saturated);
            assert_eq!(h.counts, counts(0, 8));
        }
    }

    #[tokio::test]
    async fn refusals_name_the_setting() {
        let cases = [
            (NackCode::BinsOutOfRange, "bins"),
            (NackCode::BinWidthOutOfRange, "bin_width_s"),
            (NackCode::OffsetOutOfRange, "offset_s"),
        ];
        for (code, name) in cases {
            let (stream, _) = device(Script {
                nack_configure: Some(code),
                ..script()
            });
            let mut d = TbdDetector::with_stream(stream, T, "duplex")
                .await
                .expect("connects");
            match d.configure(&bins()).await {
                Err(DetectorError::InvalidSetting { setting, message }) => {
                    assert_eq!(setting, name);
                    assert!(message.contains(code.kind()), "{message}");
                }
                other => panic!("{code:?}: {other:?}"),
            }
        }
        let (mut d, _) = ready(Script {
            nack_open: Some(NackCode::Fault),
            ..script()
        })
        .await;
        let e = d.begin_pattern(0).await.expect_err("fault");
        assert!(matches!(e, DetectorError::Device(_)), "{e:?}");
        let (mut d, _) = ready(Script {
            nack_open: Some(NackCode::WrongState),
            ..script()
        })
        .await;
        let e = d.begin_pattern(0).await.expect_err("state");
        assert!(matches!(e, DetectorError::Protocol(_)), "{e:?}");
    }

    #[tokio::test]
    async fn settings_beyond_the_device_are_refused_before_sending() {
        let (stream, script) = device(Script {
            max_bins: 16,
            ..script()
        });
        let mut d = TbdDetector::with_stream(stream, T, "duplex")
            .await
            .expect("connects");
        let too_many = BinSettings { bins: 17, ..bins() };
        let e = d.configure(&too_many).await.expect_err("too many");
        assert!(
            matches!(&e, DetectorError::InvalidSetting { setting, .. } if setting == "bins"),
            "{e:?}"
        );
        let protocol_max = BinSettings {
            bins: MAX_BINS + 1,
            ..bins()
        };
        assert!(d.configure(&protocol_max).await.is_err());
        for (width, name) in [(105e-12, "bin_width_s"), (0.5e-12, "bin_width_s")] {
            let e = d
                .configure(&BinSettings {
                    bin_width_s: width,
                    ..bins()
                })
                .await
                .expect_err("width");
            assert!(
                matches!(&e, DetectorError::InvalidSetting { setting, .. } if setting == name),
                "{width}: {e:?}"
            );
        }
        let e = d
            .configure(&BinSettings {
                offset_s: 1.5e-12,
                ..bins()
            })
            .await
            .expect_err("offset");
        assert!(
            matches!(&e, DetectorError::InvalidSetting { setting, .. } if setting == "offset_s")
        );
        assert_eq!(seen(&script), vec![Message::Identify], "nothing was sent");
        // Patterns before a successful configure are refused without a word on the wire.
        assert!(d.begin_pattern(0).await.is_err());
        assert!(matches!(
            d.end_pattern(0).await,
            Err(DetectorError::NotAcquiring { pattern: 0 })
        ));
    }

    #[tokio::test]
    async fn a_corrupted_histogram_is_recovered_by_one_resend() {
        let (mut d, script) = ready(Script {
            corrupt_sends: 1,
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        let h = d.end_pattern(0).await.expect("recovered");
        assert_eq!(h.counts, counts(0, 8));
        assert_eq!((d.retries(), d.crc_errors()), (1, 1));
        let closes = seen(&script)
            .iter()
            .filter(|m| matches!(m, Message::Close(_)))
            .count();
        assert_eq!(closes, 2);
        // The run goes on in step.
        d.begin_pattern(1).await.expect("begin");
        assert_eq!(d.end_pattern(1).await.expect("end").counts, counts(1, 8));
    }

    #[tokio::test]
    async fn a_corrupted_ack_is_recovered_by_one_resend() {
        let (mut d, _) = ready(Script {
            corrupt_ack_of: Some(0),
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        let h = d.end_pattern(0).await.expect("recovered");
        assert_eq!(h.counts, counts(0, 8));
        assert_eq!(d.retries(), 1);
    }

    #[tokio::test]
    async fn corruption_twice_is_a_crc_protocol_error() {
        let (mut d, _) = ready(Script {
            corrupt_sends: 2,
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        match d.end_pattern(0).await {
            Err(DetectorError::Protocol(m)) => assert!(m.contains("crc error"), "{m}"),
            other => panic!("{other:?}"),
        }
        // The next pattern restarts the run and works.
        d.begin_pattern(1).await.expect("begin");
        assert_eq!(d.end_pattern(1).await.expect("end").counts, counts(1, 8));
    }

    #[tokio::test]
    async fn a_lost_frame_is_a_gap() {
        let (mut d, _) = ready(Script {
            drop_of: Some(1),
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        d.end_pattern(0).await.expect("intact");
        d.begin_pattern(1).await.expect("begin");
        match d.end_pattern(1).await {
            Err(DetectorError::Protocol(m)) => {
                assert!(m.contains("1 device frame(s) lost"), "{m}");
                assert!(m.contains("pattern 1"), "{m}");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(d.retries(), 0, "a lost frame is not resent");
    }

    #[tokio::test]
    async fn drops_and_wrong_indices_are_protocol_errors() {
        let mut flags = HistogramFlags::empty();
        flags.set(HistogramFlags::DROPPED, true);
        let (mut d, _) = ready(Script {
            flags,
            dropped: 2,
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        match d.end_pattern(0).await {
            Err(DetectorError::Protocol(m)) => assert!(m.contains("dropped 2"), "{m}"),
            other => panic!("{other:?}"),
        }
        let (mut d, _) = ready(Script {
            index_offset: 1,
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        match d.end_pattern(0).await {
            Err(DetectorError::Protocol(m)) => {
                assert!(m.contains("expected pattern 0, got 1"), "{m}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[tokio::test]
    async fn silence_is_a_timeout_and_the_run_recovers() {
        let (mut d, _) = ready(Script {
            silent_close_of: Some(0),
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        let e = tokio::time::timeout(Duration::from_secs(5), d.end_pattern(0))
            .await
            .expect("the driver keeps its own deadline");
        assert!(
            matches!(&e, Err(DetectorError::Timeout { operation }) if operation == "end_pattern"),
            "{e:?}"
        );
        assert!(matches!(
            d.end_pattern(0).await,
            Err(DetectorError::NotAcquiring { .. })
        ));
        d.begin_pattern(1).await.expect("restarted");
        assert_eq!(d.end_pattern(1).await.expect("end").counts, counts(1, 8));
    }

    #[tokio::test]
    async fn end_of_file_is_a_disconnect_that_lasts() {
        let (mut d, _) = ready(Script {
            hang_up_at: Some(0),
            ..script()
        })
        .await;
        d.begin_pattern(0).await.expect("begin");
        let e = d.end_pattern(0).await.expect_err("gone");
        assert!(matches!(e, DetectorError::Disconnected(_)), "{e:?}");
        assert!(matches!(
            d.begin_pattern(1).await,
            Err(DetectorError::Disconnected(_))
        ));
        assert!(matches!(
            d.configure(&bins()).await,
            Err(DetectorError::Disconnected(_))
        ));
    }

    #[tokio::test]
    async fn a_silent_device_fails_the_connect() {
        let (host, _dev) = tokio::io::duplex(64);
        let e = TbdDetector::with_stream(host, T, "duplex")
            .await
            .expect_err("silent");
        assert!(matches!(&e, DetectorError::Timeout { operation } if operation == "connect"));
    }

    #[test]
    fn the_time_axis_goes_out_in_whole_picoseconds() {
        let c = configure_message(&BinSettings {
            bin_width_s: 250e-12,
            bins: 4,
            offset_s: 1e-6,
        })
        .expect("valid");
        assert_eq!((c.bin_width_ps, c.bins, c.offset_ps), (250, 4, 1_000_000));
        assert_eq!((c.clock, c.dwell_ns), (PatternClock::Host, 0));
        assert!(configure_message(&BinSettings {
            bin_width_s: f64::NAN,
            ..bins()
        })
        .is_err());
        assert!(configure_message(&BinSettings {
            offset_s: 1e10,
            ..bins()
        })
        .is_err());
    }
}
