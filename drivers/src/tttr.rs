//! A bucket detector fed by a PicoQuant T3 TTTR stream (PTU format): a file, a pipe or a TCP
//! connection from the acquisition PC.
//!
//! The TCSPC board records every photon with its micro time, and the DMD's pattern trigger is
//! wired to one of its marker inputs, so the stream itself says where each pattern starts.
//! [`TttrSource`] cuts the stream at those markers and bins each segment's micro times into one
//! histogram per pattern, which is what the acquisition engine expects from any
//! [`BucketDetector`].
//!
//! # Timing model
//!
//! Pattern `m` starts at the `m`-th start marker (counting from 0) and is complete once the
//! next start marker arrives, an optional end marker arrives
//! ([`TttrOptions::end_marker_mask`]), or the stream ends. [`BucketDetector::end_pattern`]
//! therefore reads ahead until that boundary or its deadline. With start markers only, pattern
//! `m` can only be finished by the DMD moving on to pattern `m + 1`: that works when the DMD
//! runs its sequence on its own (or when replaying a recorded file), but an engine that shows
//! pattern `m + 1` only after `end_pattern(m)` returns needs an end marker, or every pattern
//! would time out.
//!
//! Photons before the first start marker (and, with an end marker, between an end and the next
//! start) belong to no pattern; they are counted in [`TttrStats`] and reported by
//! [`BucketDetector::describe`], never silently lost.
//!
//! # Bounds
//!
//! The header is read incrementally and capped ([`TttrOptions::max_header_bytes`]); records are
//! read in fixed 64 KiB chunks; only a bounded number of completed histograms is kept
//! ([`TttrOptions::buffered_patterns`], further capped at [`MAX_BUFFERED_CELLS`] counters), so
//! a stream of any length and any marker rate runs in bounded memory. Every read has a
//! deadline. Reads are cancel safe: if the caller drops an `end_pattern` future (an outer
//! timeout), no byte is lost and the next call continues where it stopped.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::path::Path;
use std::time::Duration;

use async_trait::async_trait;
use r3dcgi_firmware_protocols::ptu::{
    self, Decoder, Event, Header, HistogramConfig, Histogrammer, PtuError, RecordType,
};
use serde::Serialize;
use tokio::io::{AsyncRead, AsyncReadExt};
use tokio::time::Instant;

use crate::describe::{DeviceInfo, DeviceRole, Setting};
use crate::detector::{BinSettings, BucketDetector, DetectorError, Histogram};

/// Read deadline used by [`TttrOptions::new`]: long enough for a slow pattern on a live stream,
/// short enough that a dead acquisition PC is noticed.
pub const DEFAULT_READ_DEADLINE: Duration = Duration::from_secs(5);
/// Longest read deadline accepted, so that a deadline computation can never overflow the clock.
pub const MAX_READ_DEADLINE: Duration = Duration::from_secs(24 * 3600);
/// Header size cap used by [`TttrOptions::new`]; real headers are a few kilobytes, and the cap
/// keeps a stream that never sends `Header_End` from being buffered without bound.
pub const DEFAULT_MAX_HEADER_BYTES: usize = 4 << 20;
/// Completed histograms kept by default, so an engine a little behind the stream still finds
/// its patterns.
pub const DEFAULT_BUFFERED_PATTERNS: usize = 1024;
/// Largest number of completed histograms that may be requested, whatever the bin count.
pub const MAX_BUFFERED_PATTERNS: usize = 1 << 16;
/// Largest number of counters (patterns x bins) kept in the buffer of completed histograms
/// (64 MiB), so that wide histograms shrink the buffer instead of exhausting memory.
pub const MAX_BUFFERED_CELLS: usize = 1 << 24;
/// Per-read deadline of [`histograms_from_file`]; only a hung (network) file system reaches it.
pub const FILE_READ_DEADLINE: Duration = Duration::from_secs(60);
/// Largest histogram offset accepted by [`BucketDetector::configure`]; a micro time is always
/// below one sync period, which is far shorter.
pub const MAX_OFFSET_S: f64 = 1.0;

/// Bytes asked for per read; bounds the memory a single read can take.
const READ_CHUNK: usize = 64 << 10;

/// How a [`TttrSource`] cuts the stream into patterns, and how long it waits for data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TttrOptions {
    /// Marker bits (1..=15, bit `i` for marker input `i + 1`) that start the next pattern; the
    /// DMD's pattern trigger is wired to one of them.
    pub marker_mask: u8,
    /// Marker bits that end the current pattern before the next one starts (0: none). Must not
    /// overlap `marker_mask`. Photons between an end and the next start are counted, not binned.
    pub end_marker_mask: u8,
    /// Detector channels to bin, bit `c` for stored channel `c` (0-based on HydraHarp-family
    /// boards); photons on other channels are counted and dropped.
    pub channels: u64,
    /// How long one operation (opening, reading the header, one `end_pattern`) may wait for
    /// data before failing with a timeout.
    pub read_deadline: Duration,
    /// Header bytes read before giving up on finding `Header_End`.
    pub max_header_bytes: usize,
    /// Completed histograms kept for patterns the engine has not asked for yet or asks for
    /// again (at least 1, at most [`MAX_BUFFERED_PATTERNS`]).
    pub buffered_patterns: usize,
}

impl TttrOptions {
    /// Options with every channel, no end marker and the default deadline and caps, because the
    /// start marker is the only choice that depends on the wiring.
    pub fn new(marker_mask: u8) -> Self {
        Self {
            marker_mask,
            end_marker_mask: 0,
            channels: ptu::ALL_CHANNELS,
            read_deadline: DEFAULT_READ_DEADLINE,
            max_header_bytes: DEFAULT_MAX_HEADER_BYTES,
            buffered_patterns: DEFAULT_BUFFERED_PATTERNS,
        }
    }

    /// Checks every option, naming the first bad one; the sources check again when opened, so
    /// a config can be refused before anything is opened.
    pub fn validate(&self) -> Result<(), DetectorError> {
        let bad = |setting: &str, message: String| {
            Err(DetectorError::InvalidSetting {
                setting: setting.to_owned(),
                message,
            })
        };
        if !(1..=15).contains(&self.marker_mask) {
            return bad(
                "marker_mask",
                format!(
                    "must select marker inputs as a mask in 1..=15, got {}",
                    self.marker_mask
                ),
            );
        }
        if self.end_marker_mask > 15 || self.end_marker_mask & self.marker_mask != 0 {
            return bad(
                "end_marker_mask",
                format!(
                    "must be a mask in 0..=15 sharing no bit with marker_mask {}, got {}",
                    self.marker_mask, self.end_marker_mask
                ),
            );
        }
        if self.channels == 0 {
            return bad(
                "channel_mask",
                "selects no channel, so nothing would ever be counted".into(),
            );
        }
        if self.read_deadline.is_zero() || self.read_deadline > MAX_READ_DEADLINE {
            return bad(
                "read_deadline",
                format!(
                    "must be in (0, {}] s, got {} s",
                    MAX_READ_DEADLINE.as_secs(),
                    self.read_deadline.as_secs_f64()
                ),
            );
        }
        if !(64..=ptu::MAX_HEADER_BYTES).contains(&self.max_header_bytes) {
            return bad(
                "max_header_bytes",
                format!(
                    "must be in 64..={}, got {}",
                    ptu::MAX_HEADER_BYTES,
                    self.max_header_bytes
                ),
            );
        }
        if !(1..=MAX_BUFFERED_PATTERNS).contains(&self.buffered_patterns) {
            return bad(
                "buffered_patterns",
                format!(
                    "must be in 1..={MAX_BUFFERED_PATTERNS}, got {}",
                    self.buffered_patterns
                ),
            );
        }
        Ok(())
    }
}

/// Where every record and photon of a stream went, so that the numbers always add up and a
/// miswired marker or channel shows up as a large drop count instead of dim histograms.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct TttrStats {
    /// Records decoded, of every kind.
    pub records: u64,
    /// Patterns started (start markers seen).
    pub patterns: u64,
    /// Photons counted into some bin.
    pub photons_binned: u64,
    /// Photons on selected channels before the first start marker.
    pub dropped_before_first_marker: u64,
    /// Photons on selected channels after an end marker and before the next start marker.
    pub dropped_between_patterns: u64,
    /// Photons on selected channels whose micro time is outside the bin window.
    pub dropped_outside_window: u64,
    /// Photons on channels not selected.
    pub dropped_other_channels: u64,
    /// Overflow records (time-base wraps), reported to show the time base was followed.
    pub overflow_records: u64,
    /// Records no device writes; non-zero means corruption or a wrong record type.
    pub invalid_records: u64,
}

/// A histogram time axis in the integer units the binning uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Axis {
    bin_width_ps: u64,
    bins: usize,
    offset_ps: i64,
}

impl Axis {
    /// The board's native axis (one bin per micro-time step, the whole micro-time range), used
    /// until the engine configures one.
    fn native(record_type: RecordType, resolution_s: f64) -> Self {
        let width = (resolution_s * 1e12).round().max(1.0);
        Self {
            // `as` saturates; an absurd resolution is refused by `check_axis` anyway.
            bin_width_ps: width as u64,
            bins: if record_type == RecordType::PicoHarpT3 {
                1 << 12
            } else {
                1 << 15
            },
            offset_ps: 0,
        }
    }

    fn config(&self, marker_mask: u8, channels: u64, resolution_s: f64) -> HistogramConfig {
        let mut c = HistogramConfig::new(marker_mask, self.bin_width_ps, self.bins, resolution_s);
        c.offset_ps = self.offset_ps;
        c.channels = channels;
        c
    }

    fn settings(&self) -> BinSettings {
        BinSettings {
            bin_width_s: self.bin_width_ps as f64 * 1e-12,
            bins: u32::try_from(self.bins).unwrap_or(u32::MAX),
            offset_s: self.offset_ps as f64 * 1e-12,
        }
    }
}

/// Asks the reference histogrammer whether it accepts this axis for this stream, so that this
/// driver refuses exactly what `ptu` refuses.
fn check_axis(
    record_type: RecordType,
    resolution_s: f64,
    marker_mask: u8,
    channels: u64,
    axis: &Axis,
) -> Result<(), PtuError> {
    Histogrammer::new(
        record_type,
        &axis.config(marker_mask, channels, resolution_s),
    )
    .map(|_| ())
}

/// Converts seconds to whole picoseconds, refusing values that are not (within float noise) a
/// whole number, because silently rounding would shift every bin edge.
fn whole_ps(setting: &str, seconds: f64) -> Result<u64, DetectorError> {
    let ps = seconds * 1e12;
    let rounded = ps.round();
    if !ps.is_finite() || ps < 0.0 || (ps - rounded).abs() > 1e-6 * rounded.max(1.0) {
        return Err(DetectorError::InvalidSetting {
            setting: setting.to_owned(),
            message: format!(
                "must be a whole number of picoseconds (the TTTR binning unit), got {ps} ps"
            ),
        });
    }
    // Callers bound `seconds` well below u64::MAX picoseconds; `as` saturates regardless.
    Ok(rounded as u64)
}

/// One pattern's counters while it accumulates, and after it is complete.
#[derive(Debug, Clone, PartialEq, Eq)]
struct PatternCounts {
    index: u64,
    counts: Vec<u32>,
    saturated: bool,
}

/// The sans-IO core: decodes record chunks and bins photons into the current pattern, handing
/// each completed pattern to a sink.
#[derive(Debug, Clone)]
struct Binner {
    decoder: Decoder,
    data_offset: u64,
    start_mask: u8,
    end_mask: u8,
    channels: u64,
    resolution_fs: i128,
    width_fs: i128,
    offset_fs: i128,
    bins: usize,
    current: Option<PatternCounts>,
    stats: TttrStats,
}

impl Binner {
    /// The axis must have passed [`check_axis`].
    fn new(
        record_type: RecordType,
        resolution_s: f64,
        data_offset: usize,
        start_mask: u8,
        end_mask: u8,
        channels: u64,
        axis: &Axis,
    ) -> Self {
        let mut b = Self {
            decoder: Decoder::new(record_type),
            data_offset: u64::try_from(data_offset).unwrap_or(u64::MAX),
            start_mask,
            end_mask,
            channels,
            // The same integer femtosecond arithmetic as `ptu::Histogrammer`, so both put
            // every photon into the same bin.
            resolution_fs: (resolution_s * 1e15).round() as i128,
            width_fs: 1,
            offset_fs: 0,
            bins: 1,
            current: None,
            stats: TttrStats::default(),
        };
        b.set_axis(axis);
        b
    }

    /// Changes the axis; a pattern in progress restarts from zero counts (its caller must treat
    /// it as unusable, since part of it was binned on the old axis).
    fn set_axis(&mut self, axis: &Axis) {
        self.width_fs = i128::from(axis.bin_width_ps).max(1) * 1000;
        self.offset_fs = i128::from(axis.offset_ps) * 1000;
        self.bins = axis.bins;
        if let Some(p) = &mut self.current {
            p.counts = vec![0; axis.bins];
            p.saturated = false;
        }
    }

    fn current_index(&self) -> Option<u64> {
        self.current.as_ref().map(|p| p.index)
    }

    /// Decodes one chunk (any length; records may straddle chunks).
    fn push<E>(
        &mut self,
        chunk: &[u8],
        sink: &mut impl FnMut(PatternCounts) -> Result<(), E>,
    ) -> Result<(), E> {
        let Binner {
            decoder,
            start_mask,
            end_mask,
            channels,
            resolution_fs,
            width_fs,
            offset_fs,
            bins,
            current,
            stats,
            ..
        } = self;
        decoder.push(chunk, |event| {
            stats.records = stats.records.saturating_add(1);
            match event {
                Event::Photon { channel, dtime, .. } => {
                    if *channels & (1u64 << (channel & 63)) == 0 {
                        stats.dropped_other_channels += 1;
                        return Ok(());
                    }
                    let Some(p) = current.as_mut() else {
                        if stats.patterns == 0 {
                            stats.dropped_before_first_marker += 1;
                        } else {
                            stats.dropped_between_patterns += 1;
                        }
                        return Ok(());
                    };
                    let t = i128::from(dtime) * *resolution_fs - *offset_fs;
                    let bin = if t >= 0 {
                        t.checked_div(*width_fs).unwrap_or(-1)
                    } else {
                        -1
                    };
                    match usize::try_from(bin).ok().and_then(|b| p.counts.get_mut(b)) {
                        Some(cell) => {
                            *cell = cell.saturating_add(1);
                            if *cell == u32::MAX {
                                p.saturated = true;
                            }
                            stats.photons_binned += 1;
                        }
                        None => stats.dropped_outside_window += 1,
                    }
                }
                Event::Marker { mask, .. } => {
                    if mask & *end_mask != 0 {
                        if let Some(p) = current.take() {
                            sink(p)?;
                        }
                    }
                    if mask & *start_mask != 0 {
                        if let Some(p) = current.take() {
                            sink(p)?;
                        }
                        *current = Some(PatternCounts {
                            index: stats.patterns,
                            counts: vec![0; *bins],
                            saturated: false,
                        });
                        stats.patterns = stats.patterns.saturating_add(1);
                    }
                }
                Event::Overflow { .. } => stats.overflow_records += 1,
                Event::Invalid { .. } => stats.invalid_records += 1,
                Event::Sync { .. } => {}
            }
            Ok(())
        })
    }

    /// Ends the stream: the pattern in progress is complete, unless the stream stopped inside a
    /// record (then the error names the absolute byte offset of the cut record).
    fn finish(&mut self) -> Result<Option<PatternCounts>, PtuError> {
        match self.decoder.finish() {
            Ok(()) => Ok(self.current.take()),
            Err(PtuError::Truncated { offset }) => Err(PtuError::Truncated {
                offset: offset.saturating_add(self.data_offset),
            }),
            Err(e) => Err(e),
        }
    }
}

fn deadline_after(d: Duration) -> Instant {
    let now = Instant::now();
    // Deadlines are validated to at most a day, so this cannot fail in practice; failing
    // safe means an immediate timeout rather than a panic.
    now.checked_add(d).unwrap_or(now)
}

fn timeout(operation: &str) -> DetectorError {
    DetectorError::Timeout {
        operation: operation.to_owned(),
    }
}

/// Reads from the start of a stream until `Header::parse` stops asking for more bytes; returns
/// the header and the record bytes read past it.
async fn read_header<R: AsyncRead + Unpin + ?Sized>(
    reader: &mut R,
    max_bytes: usize,
    deadline: Instant,
    what: &str,
) -> Result<(Header, Vec<u8>), DetectorError> {
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = vec![0u8; READ_CHUNK];
    loop {
        match Header::parse(&buf) {
            Ok(header) => {
                let rest = buf.get(header.data_offset..).unwrap_or_default().to_vec();
                return Ok((header, rest));
            }
            Err(PtuError::Truncated { .. }) => {}
            Err(e) => return Err(DetectorError::Protocol(format!("{what}: {e}"))),
        }
        if buf.len() >= max_bytes {
            return Err(DetectorError::Protocol(format!(
                "{what}: no Header_End in the first {max_bytes} bytes (the header size cap)"
            )));
        }
        if Instant::now() >= deadline {
            return Err(timeout("read PTU header"));
        }
        let want = (max_bytes - buf.len()).min(chunk.len());
        let n = match tokio::time::timeout_at(deadline, reader.read(&mut chunk[..want])).await {
            Err(_) => return Err(timeout("read PTU header")),
            Ok(Ok(n)) => n,
            Ok(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Ok(Err(e)) => {
                return Err(DetectorError::Disconnected(format!(
                    "{what}: reading the PTU header failed: {e}"
                )))
            }
        };
        if n == 0 {
            let e = Header::parse(&buf)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            return Err(DetectorError::Protocol(format!(
                "{what}: stream ended after {} bytes, inside the PTU header ({e})",
                buf.len()
            )));
        }
        buf.extend_from_slice(chunk.get(..n).unwrap_or_default());
    }
}

/// How the stream stands.
#[derive(Debug, Clone, PartialEq, Eq)]
enum StreamState {
    /// More data may come.
    Open,
    /// The stream ended on a record boundary.
    Ended,
    /// The stream ended inside a record (message from `ptu`).
    Truncated(String),
    /// Reading failed (message from the OS).
    Broken(String),
}

/// What is known about a pattern right now.
enum Lookup {
    Ready(Histogram),
    Failed(DetectorError),
    NeedMore,
}

/// A [`BucketDetector`] that reads a T3 TTTR stream with one start marker per pattern (see the
/// module documentation for the timing model and the bounds).
pub struct TttrSource {
    reader: Box<dyn AsyncRead + Send + Unpin>,
    identity: String,
    header: Header,
    record_type: RecordType,
    resolution_s: f64,
    options: TttrOptions,
    axis: Axis,
    binner: Binner,
    /// Record bytes read together with the header; binned at the first read, so that a
    /// `configure` right after opening applies to every photon.
    unfed: Vec<u8>,
    chunk: Vec<u8>,
    done: VecDeque<PatternCounts>,
    capacity: usize,
    /// Patterns below this index were (partly) binned on an earlier axis.
    first_valid: u64,
    /// The pattern that was in progress when the stream broke or was cut.
    lost: Option<u64>,
    state: StreamState,
}

impl std::fmt::Debug for TttrSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TttrSource")
            .field("identity", &self.identity)
            .field("record_type", &self.record_type)
            .field("axis", &self.axis)
            .field("state", &self.state)
            .field("stats", &self.binner.stats)
            .finish_non_exhaustive()
    }
}

impl TttrSource {
    /// Opens a PTU file (or a FIFO, which reads like one), reading its header so the record
    /// type is known before the engine configures anything.
    pub async fn open_file(
        path: impl AsRef<Path>,
        options: TttrOptions,
    ) -> Result<Self, DetectorError> {
        options.validate()?;
        let path = path.as_ref();
        let identity = path.display().to_string();
        let deadline = deadline_after(options.read_deadline);
        let file = match tokio::time::timeout_at(deadline, tokio::fs::File::open(path)).await {
            Err(_) => return Err(timeout("open")),
            Ok(Err(e)) => {
                return Err(DetectorError::Disconnected(format!(
                    "cannot open {identity}: {e}"
                )))
            }
            Ok(Ok(f)) => f,
        };
        Self::start(Box::new(file), identity, options, deadline).await
    }

    /// Connects to `host:port`, where the acquisition PC streams PTU bytes, header first.
    pub async fn connect(addr: &str, options: TttrOptions) -> Result<Self, DetectorError> {
        options.validate()?;
        let deadline = deadline_after(options.read_deadline);
        let stream =
            match tokio::time::timeout_at(deadline, tokio::net::TcpStream::connect(addr)).await {
                Err(_) => return Err(timeout("connect")),
                Ok(Err(e)) => {
                    return Err(DetectorError::Disconnected(format!(
                        "cannot connect to {addr}: {e}"
                    )))
                }
                Ok(Ok(s)) => s,
            };
        let identity = match stream.peer_addr() {
            Ok(peer) => format!("tcp://{peer}"),
            Err(_) => format!("tcp://{addr}"),
        };
        Self::start(Box::new(stream), identity, options, deadline).await
    }

    /// Reads from any byte stream (a pipe, stdin, an in-memory buffer); `identity` names it in
    /// `describe()` and in error messages.
    pub async fn from_reader<R>(
        reader: R,
        identity: &str,
        options: TttrOptions,
    ) -> Result<Self, DetectorError>
    where
        R: AsyncRead + Send + Unpin + 'static,
    {
        options.validate()?;
        let deadline = deadline_after(options.read_deadline);
        Self::start(Box::new(reader), identity.to_owned(), options, deadline).await
    }

    /// Opens a source named on a command line: `tcp://HOST:PORT`, or a path (a file, a FIFO,
    /// or `/dev/stdin` for a pipe into the process).
    pub async fn open(spec: &str, options: TttrOptions) -> Result<Self, DetectorError> {
        match spec.strip_prefix("tcp://") {
            Some(addr) => Self::connect(addr, options).await,
            None => Self::open_file(spec, options).await,
        }
    }

    async fn start(
        mut reader: Box<dyn AsyncRead + Send + Unpin>,
        identity: String,
        options: TttrOptions,
        deadline: Instant,
    ) -> Result<Self, DetectorError> {
        let (header, unfed) =
            read_header(&mut reader, options.max_header_bytes, deadline, &identity).await?;
        let protocol = |e: PtuError| DetectorError::Protocol(format!("{identity}: {e}"));
        let record_type = header.record_type().map_err(protocol)?;
        let resolution_s = header.resolution().map_err(protocol)?;
        let axis = Axis::native(record_type, resolution_s);
        check_axis(
            record_type,
            resolution_s,
            options.marker_mask,
            options.channels,
            &axis,
        )
        .map_err(protocol)?;
        let binner = Binner::new(
            record_type,
            resolution_s,
            header.data_offset,
            options.marker_mask,
            options.end_marker_mask,
            options.channels,
            &axis,
        );
        let capacity = buffer_capacity(options.buffered_patterns, axis.bins);
        Ok(Self {
            reader,
            identity,
            header,
            record_type,
            resolution_s,
            options,
            axis,
            binner,
            unfed,
            chunk: vec![0; READ_CHUNK],
            done: VecDeque::new(),
            capacity,
            first_valid: 0,
            lost: None,
            state: StreamState::Open,
        })
    }

    /// The parsed PTU header, for callers that want more than the record type (hardware
    /// type, acquisition settings).
    pub fn header(&self) -> &Header {
        &self.header
    }

    /// The record layout of the stream.
    pub fn record_type(&self) -> RecordType {
        self.record_type
    }

    /// The counts so far, for progress reports and for checking that photons were not lost.
    pub fn stats(&self) -> &TttrStats {
        &self.binner.stats
    }

    /// The time axis in use (the board's native one until `configure` is called).
    pub fn bin_settings(&self) -> BinSettings {
        self.axis.settings()
    }

    /// Whether the stream has ended (cleanly or not); no more patterns can appear.
    pub fn stream_ended(&self) -> bool {
        self.state != StreamState::Open
    }

    fn store(
        done: &mut VecDeque<PatternCounts>,
        capacity: usize,
        first_valid: u64,
        p: PatternCounts,
    ) {
        if p.index < first_valid {
            return;
        }
        done.push_back(p);
        while done.len() > capacity {
            done.pop_front();
        }
    }

    fn feed(&mut self, from_unfed: bool, n: usize) {
        let TttrSource {
            binner,
            chunk,
            unfed,
            done,
            capacity,
            first_valid,
            ..
        } = self;
        let bytes: &[u8] = if from_unfed {
            unfed
        } else {
            chunk.get(..n).unwrap_or_default()
        };
        let Ok(()) = binner.push(bytes, &mut |p| {
            Self::store(done, *capacity, *first_valid, p);
            Ok::<(), Infallible>(())
        });
        if from_unfed {
            *unfed = Vec::new();
        }
    }

    fn end_stream(&mut self, broken: Option<String>) {
        if let Some(message) = broken {
            self.lost = self.binner.current.take().map(|p| p.index);
            self.state = StreamState::Broken(message);
            return;
        }
        match self.binner.finish() {
            Ok(last) => {
                if let Some(p) = last {
                    Self::store(&mut self.done, self.capacity, self.first_valid, p);
                }
                self.state = StreamState::Ended;
            }
            Err(e) => {
                self.lost = self.binner.current.take().map(|p| p.index);
                self.state = StreamState::Truncated(e.to_string());
            }
        }
    }

    /// Reads and bins one chunk, or records the end of the stream.
    async fn read_some(&mut self, deadline: Instant, operation: &str) -> Result<(), DetectorError> {
        if !self.unfed.is_empty() {
            self.feed(true, 0);
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(timeout(operation));
        }
        match tokio::time::timeout_at(deadline, self.reader.read(&mut self.chunk)).await {
            Err(_) => Err(timeout(operation)),
            Ok(Ok(0)) => {
                self.end_stream(None);
                Ok(())
            }
            Ok(Ok(n)) => {
                self.feed(false, n);
                Ok(())
            }
            Ok(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => Ok(()),
            Ok(Err(e)) => {
                self.end_stream(Some(e.to_string()));
                Ok(())
            }
        }
    }

    fn lookup(&self, m: u64) -> Lookup {
        if let Some(p) = self.done.iter().rev().find(|p| p.index == m) {
            return Lookup::Ready(Histogram {
                pattern: m,
                counts: p.counts.clone(),
                saturated: p.saturated,
            });
        }
        let started = self.binner.stats.patterns;
        if m < self.first_valid {
            return Lookup::Failed(DetectorError::Device(format!(
                "pattern {m} was binned before configure changed the time axis; the first \
                 pattern on the current axis is {}",
                self.first_valid
            )));
        }
        let in_progress = self.binner.current_index() == Some(m) || self.lost == Some(m);
        if m < started && !in_progress {
            return Lookup::Failed(DetectorError::Device(format!(
                "pattern {m} is no longer buffered: the stream is at pattern {started} and only \
                 the last {} completed histograms are kept",
                self.capacity
            )));
        }
        match &self.state {
            StreamState::Open => Lookup::NeedMore,
            StreamState::Ended => Lookup::Failed(DetectorError::Device(format!(
                "stream ended after {started} patterns"
            ))),
            StreamState::Truncated(e) if self.lost == Some(m) => {
                Lookup::Failed(DetectorError::Protocol(format!(
                    "{}: pattern {m} is incomplete, the stream was cut: {e}",
                    self.identity
                )))
            }
            StreamState::Truncated(e) => Lookup::Failed(DetectorError::Device(format!(
                "stream ended after {started} patterns (inside a record: {e})"
            ))),
            StreamState::Broken(e) => Lookup::Failed(DetectorError::Disconnected(format!(
                "{}: reading failed after {started} patterns, pattern {m} was not completed: {e}",
                self.identity
            ))),
        }
    }
}

fn buffer_capacity(requested: usize, bins: usize) -> usize {
    requested.min(MAX_BUFFERED_CELLS / bins.max(1)).max(1)
}

#[async_trait]
impl BucketDetector for TttrSource {
    fn describe(&self) -> DeviceInfo {
        let s = &self.binner.stats;
        let b = self.axis.settings();
        let mut settings = vec![
            Setting::with_unit("bin_width", b.bin_width_s, "s"),
            Setting::plain("bins", b.bins),
            Setting::with_unit("offset", b.offset_s, "s"),
            Setting::with_unit("resolution", self.resolution_s, "s"),
        ];
        if let Ok(sync) = self.header.global_resolution() {
            settings.push(Setting::with_unit("sync_period", sync, "s"));
        }
        settings.extend([
            Setting::plain("marker_mask", self.options.marker_mask),
            Setting::plain("end_marker_mask", self.options.end_marker_mask),
            Setting::plain("channel_mask", self.options.channels),
            Setting::with_unit(
                "read_deadline",
                self.options.read_deadline.as_secs_f64(),
                "s",
            ),
            Setting::plain("buffered_patterns", self.capacity),
            Setting::plain("patterns_seen", s.patterns),
            Setting::plain("photons_binned", s.photons_binned),
            Setting::plain("photons_before_first_marker", s.dropped_before_first_marker),
            Setting::plain("photons_between_patterns", s.dropped_between_patterns),
            Setting::plain("photons_outside_window", s.dropped_outside_window),
            Setting::plain("photons_other_channels", s.dropped_other_channels),
            Setting::plain("invalid_records", s.invalid_records),
            Setting::plain("records", s.records),
            Setting::plain(
                "stream",
                match &self.state {
                    StreamState::Open => "open",
                    StreamState::Ended => "ended",
                    StreamState::Truncated(_) => "truncated",
                    StreamState::Broken(_) => "broken",
                },
            ),
        ]);
        DeviceInfo {
            role: DeviceRole::Detector,
            backend: "tttr".into(),
            model: self.record_type.name().into(),
            identity: self.identity.clone(),
            settings,
        }
    }

    async fn configure(&mut self, bins: &BinSettings) -> Result<(), DetectorError> {
        bins.validate()?;
        let bad = |setting: &str, message: String| DetectorError::InvalidSetting {
            setting: setting.to_owned(),
            message,
        };
        if bins.offset_s > MAX_OFFSET_S {
            return Err(bad(
                "offset_s",
                format!("must be at most {MAX_OFFSET_S} s, got {}", bins.offset_s),
            ));
        }
        let bin_width_ps = whole_ps("bin_width_s", bins.bin_width_s)?;
        if bin_width_ps == 0 {
            return Err(bad(
                "bin_width_s",
                format!("must be at least 1 ps, got {} s", bins.bin_width_s),
            ));
        }
        let offset_ps = whole_ps("offset_s", bins.offset_s)?;
        let axis = Axis {
            bin_width_ps,
            bins: usize::try_from(bins.bins).unwrap_or(usize::MAX),
            offset_ps: i64::try_from(offset_ps).unwrap_or(i64::MAX),
        };
        check_axis(
            self.record_type,
            self.resolution_s,
            self.options.marker_mask,
            self.options.channels,
            &axis,
        )
        .map_err(|e| {
            let setting = if matches!(e, PtuError::TooLarge { .. }) {
                "bins"
            } else {
                "bin_width_s"
            };
            bad(setting, e.to_string())
        })?;
        if axis == self.axis {
            return Ok(());
        }
        self.axis = axis;
        self.binner.set_axis(&axis);
        self.done.clear();
        self.first_valid = self.binner.stats.patterns;
        self.capacity = buffer_capacity(self.options.buffered_patterns, axis.bins);
        Ok(())
    }

    /// Checks that the pattern can still be delivered; the stream, not this call, decides when
    /// it starts.
    async fn begin_pattern(&mut self, pattern: u64) -> Result<(), DetectorError> {
        match self.lookup(pattern) {
            Lookup::Failed(e) => Err(e),
            Lookup::Ready(_) | Lookup::NeedMore => Ok(()),
        }
    }

    /// Reads ahead until the pattern is complete, within one read deadline.
    async fn end_pattern(&mut self, pattern: u64) -> Result<Histogram, DetectorError> {
        let deadline = deadline_after(self.options.read_deadline);
        loop {
            match self.lookup(pattern) {
                Lookup::Ready(h) => return Ok(h),
                Lookup::Failed(e) => return Err(e),
                Lookup::NeedMore => self.read_some(deadline, "end_pattern").await?,
            }
        }
    }
}

/// Collects every completed pattern of a whole file into one flat array, within the same caps
/// as `ptu::histogram_file`.
struct Collector {
    bins: usize,
    flat: Vec<u32>,
    patterns: usize,
}

impl Collector {
    fn add(&mut self, p: PatternCounts) -> Result<(), DetectorError> {
        let n = self.patterns + 1;
        let cells = n.saturating_mul(self.bins);
        let too_large = |what: &'static str, requested: usize, limit: usize| {
            DetectorError::Protocol(
                PtuError::TooLarge {
                    what,
                    requested: u64::try_from(requested).unwrap_or(u64::MAX),
                    limit: u64::try_from(limit).unwrap_or(u64::MAX),
                }
                .to_string(),
            )
        };
        if n > ptu::MAX_PATTERNS {
            return Err(too_large("pattern count", n, ptu::MAX_PATTERNS));
        }
        if cells > ptu::MAX_HISTOGRAM_CELLS {
            return Err(too_large(
                "histogram cells (patterns x bins)",
                cells,
                ptu::MAX_HISTOGRAM_CELLS,
            ));
        }
        self.flat.extend_from_slice(&p.counts);
        self.patterns = n;
        Ok(())
    }
}

/// Histograms a whole PTU file in one pass for `r3dcgi ptu histograms`: returns the
/// `patterns x bins` counts row-major, the pattern count and where every photon went.
///
/// The file is streamed in fixed chunks rather than loaded, so only the result grows with the
/// file; every channel is used, and the binning is exactly `ptu::histogram_file`'s (the offset
/// may be negative here, as there).
pub async fn histograms_from_file(
    path: impl AsRef<Path>,
    marker_mask: u8,
    bin_width_ps: u64,
    bins: usize,
    offset_ps: i64,
) -> Result<(Vec<u32>, usize, TttrStats), DetectorError> {
    let bad = |setting: &str, message: String| DetectorError::InvalidSetting {
        setting: setting.to_owned(),
        message,
    };
    if !(1..=15).contains(&marker_mask) {
        return Err(bad(
            "marker_mask",
            format!("must be a mask in 1..=15, got {marker_mask}"),
        ));
    }
    if bin_width_ps == 0 {
        return Err(bad("bin_width_ps", "must be at least 1 ps".into()));
    }
    if !(1..=ptu::MAX_BINS).contains(&bins) {
        return Err(bad(
            "bins",
            format!("must be in 1..={}, got {bins}", ptu::MAX_BINS),
        ));
    }
    let path = path.as_ref();
    let what = path.display().to_string();
    let mut file = match tokio::time::timeout(FILE_READ_DEADLINE, tokio::fs::File::open(path)).await
    {
        Err(_) => return Err(timeout("open")),
        Ok(Err(e)) => {
            return Err(DetectorError::Disconnected(format!(
                "cannot open {what}: {e}"
            )))
        }
        Ok(Ok(f)) => f,
    };
    let (header, unfed) = read_header(
        &mut file,
        DEFAULT_MAX_HEADER_BYTES,
        deadline_after(FILE_READ_DEADLINE),
        &what,
    )
    .await?;
    let protocol = |e: PtuError| DetectorError::Protocol(format!("{what}: {e}"));
    let record_type = header.record_type().map_err(protocol)?;
    let resolution_s = header.resolution().map_err(protocol)?;
    let axis = Axis {
        bin_width_ps,
        bins,
        offset_ps,
    };
    check_axis(
        record_type,
        resolution_s,
        marker_mask,
        ptu::ALL_CHANNELS,
        &axis,
    )
    .map_err(protocol)?;
    let mut binner = Binner::new(
        record_type,
        resolution_s,
        header.data_offset,
        marker_mask,
        0,
        ptu::ALL_CHANNELS,
        &axis,
    );
    let mut out = Collector {
        bins,
        flat: Vec::new(),
        patterns: 0,
    };
    binner.push(&unfed, &mut |p| out.add(p))?;
    let mut chunk = vec![0u8; READ_CHUNK];
    let mut deadline = deadline_after(FILE_READ_DEADLINE);
    loop {
        if Instant::now() >= deadline {
            return Err(timeout("read PTU records"));
        }
        let n = match tokio::time::timeout_at(deadline, file.read(&mut chunk)).await {
            Err(_) => return Err(timeout("read PTU records")),
            Ok(Ok(n)) => n,
            Ok(Err(e)) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Ok(Err(e)) => {
                return Err(DetectorError::Disconnected(format!(
                    "{what}: reading failed: {e}"
                )))
            }
        };
        if n == 0 {
            break;
        }
        binner.push(chunk.get(..n).unwrap_or_default(), &mut |p| out.add(p))?;
        deadline = deadline_after(FILE_READ_DEADLINE);
    }
    if let Some(last) = binner.finish().map_err(protocol)? {
        out.add(last)?;
    }
    Ok((out.flat, out.patterns, binner.stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use r3dcgi_firmware_protocols::ptu::{encode_file, encode_records};

    const RT: RecordType = RecordType::HydraHarpV2T3;

    fn axis(bin_width_ps: u64, bins: usize, offset_ps: i64) -> Axis {
        Axis {
            bin_width_ps,
            bins,
            offset_ps,
        }
    }

    fn run(binner: &mut Binner, bytes: &[u8]) -> Vec<PatternCounts> {
        let mut out = Vec::new();
        let Ok(()) = binner.push(bytes, &mut |p| {
            out.push(p);
            Ok::<(), Infallible>(())
        });
        out
    }

    #[test]
    fn whole_picoseconds_only() {
        assert_eq!(whole_ps("w", 16e-12).expect("16 ps"), 16);
        assert_eq!(whole_ps("w", 1e-9).expect("1 ns"), 1000);
        assert_eq!(whole_ps("w", 0.0).expect("zero"), 0);
        assert_eq!(whole_ps("w", 1e-3).expect("1 ms"), 1_000_000_000);
        for bad in [1.5e-12, 0.3e-12, f64::NAN, f64::INFINITY, -1e-12] {
            let e = whole_ps("bin_width_s", bad).expect_err("refused");
            assert!(
                matches!(&e, DetectorError::InvalidSetting { setting, .. } if setting == "bin_width_s"),
                "{e}"
            );
        }
    }

    #[test]
    fn native_axis_covers_the_micro_time_range() {
        assert_eq!(Axis::native(RT, 16e-12), axis(16, 1 << 15, 0));
        assert_eq!(
            Axis::native(RecordType::PicoHarpT3, 4e-12),
            axis(4, 1 << 12, 0)
        );
        assert_eq!(Axis::native(RT, 0.2e-12).bin_width_ps, 1);
        // A nonsense resolution yields an axis that the reference histogrammer refuses.
        assert!(check_axis(RT, f64::NAN, 1, u64::MAX, &Axis::native(RT, f64::NAN)).is_err());
    }

    #[test]
    fn start_and_end_markers_cut_patterns() {
        let p = |time, dtime| Event::Photon {
            channel: 0,
            time,
            dtime,
        };
        let bytes = encode_records(
            RT,
            &[
                p(0, 1),
                Event::Marker { mask: 1, time: 1 },
                p(1, 2),
                Event::Marker { mask: 2, time: 2 }, // end
                p(2, 3),
                Event::Marker { mask: 2, time: 3 }, // second end: nothing open
                Event::Marker { mask: 1, time: 4 },
                p(4, 4),
                Event::Marker { mask: 3, time: 5 }, // end and start at once
                p(5, 5),
            ],
        )
        .expect("encodes");
        let mut b = Binner::new(RT, 1e-12, 0, 1, 2, u64::MAX, &axis(1, 8, 0));
        let done = run(&mut b, &bytes);
        assert_eq!(done.len(), 2);
        assert_eq!(done[0].index, 0);
        assert_eq!(done[0].counts, vec![0, 0, 1, 0, 0, 0, 0, 0]);
        assert_eq!(done[1].index, 1);
        assert_eq!(done[1].counts, vec![0, 0, 0, 0, 1, 0, 0, 0]);
        let last = b.finish().expect("whole records").expect("pattern 2 open");
        assert_eq!(last.index, 2);
        assert_eq!(last.counts, vec![0, 0, 0, 0, 0, 1, 0, 0]);
        assert_eq!(b.stats.patterns, 3);
        assert_eq!(b.stats.dropped_before_first_marker, 1);
        assert_eq!(b.stats.dropped_between_patterns, 1);
        assert_eq!(b.stats.photons_binned, 3);
    }

    #[test]
    fn saturation_is_flagged() {
        let bytes = encode_records(
            RT,
            &[
                Event::Marker { mask: 1, time: 0 },
                Event::Photon {
                    channel: 0,
                    time: 0,
                    dtime: 0,
                },
            ],
        )
        .expect("encodes");
        let (marker, photon) = bytes.split_at(4);
        let mut b = Binner::new(RT, 1e-12, 0, 1, 0, u64::MAX, &axis(1, 2, 0));
        assert!(run(&mut b, marker).is_empty());
        if let Some(p) = b.current.as_mut() {
            p.counts[0] = u32::MAX - 2;
        }
        run(&mut b, photon);
        assert!(!b.current.as_ref().is_some_and(|p| p.saturated));
        run(&mut b, photon);
        run(&mut b, photon);
        let last = b.finish().expect("whole").expect("open");
        assert_eq!(last.counts[0], u32::MAX);
        assert!(last.saturated);
    }

    #[test]
    fn truncation_offset_is_absolute() {
        let mut b = Binner::new(RT, 1e-12, 100, 1, 0, u64::MAX, &axis(1, 2, 0));
        run(&mut b, &[0; 10]);
        assert_eq!(b.finish(), Err(PtuError::Truncated { offset: 108 }));
    }

    #[test]
    fn options_are_validated() {
        let kind = |o: TttrOptions| match o.validate() {
            Ok(()) => String::new(),
            Err(DetectorError::InvalidSetting { setting, .. }) => setting,
            Err(e) => format!("unexpected {e}"),
        };
        assert_eq!(kind(TttrOptions::new(4)), "");
        assert_eq!(kind(TttrOptions::new(0)), "marker_mask");
        assert_eq!(kind(TttrOptions::new(16)), "marker_mask");
        let with = |f: fn(&mut TttrOptions)| {
            let mut o = TttrOptions::new(4);
            f(&mut o);
            o
        };
        assert_eq!(kind(with(|o| o.end_marker_mask = 8)), "");
        assert_eq!(kind(with(|o| o.end_marker_mask = 12)), "end_marker_mask");
        assert_eq!(kind(with(|o| o.end_marker_mask = 16)), "end_marker_mask");
        assert_eq!(kind(with(|o| o.channels = 0)), "channel_mask");
        assert_eq!(
            kind(with(|o| o.read_deadline = Duration::ZERO)),
            "read_deadline"
        );
        assert_eq!(
            kind(with(|o| o.read_deadline = Duration::MAX)),
            "read_deadline"
        );
        assert_eq!(kind(with(|o| o.max_header_bytes = 0)), "max_header_bytes");
        assert_eq!(kind(with(|o| o.buffered_patterns = 0)), "buffered_patterns");
        assert_eq!(
            kind(with(|o| o.buffered_patterns = MAX_BUFFERED_PATTERNS + 1)),
            "buffered_patterns"
        );
    }

    #[test]
    fn buffer_shrinks_for_wide_histograms() {
        assert_eq!(buffer_capacity(1024, 1024), 1024);
        assert_eq!(buffer_capacity(1024, 1 << 20), 16);
        assert_eq!(buffer_capacity(1, 1 << 20), 1);
        assert_eq!(buffer_capacity(1024, usize::MAX), 1);
    }

    #[tokio::test]
    async fn configure_after_data_drops_the_stale_patterns() {
        use tokio::io::AsyncWriteExt;
        let marker = |time| Event::Marker { mask: 1, time };
        let photon = |time| Event::Photon {
            channel: 0,
            time,
            dtime: 3,
        };
        let events = [
            marker(0),
            photon(0),
            marker(1),
            photon(1),
            marker(2),
            photon(2),
            marker(3),
        ];
        let file = encode_file(RT, 1e-7, 1e-12, &events).expect("encodes");
        let data_offset = Header::parse(&file).expect("parses").data_offset;
        let (first, rest) = file.split_at(data_offset + 4 * 4);
        let (mut tx, rx) = tokio::io::duplex(1 << 16);
        tx.write_all(first).await.expect("written");
        let mut src = TttrSource::from_reader(rx, "pipe", TttrOptions::new(1))
            .await
            .expect("opens");
        let narrow = BinSettings {
            bin_width_s: 1e-12,
            bins: 4,
            offset_s: 0.0,
        };
        src.configure(&narrow).await.expect("valid");
        let h0 = src.end_pattern(0).await.expect("pattern 0");
        assert_eq!(h0.counts, vec![0, 0, 0, 1]);
        // Same axis again: nothing is dropped.
        src.configure(&narrow).await.expect("valid");
        assert_eq!(src.end_pattern(0).await.expect("still there"), h0);
        // Pattern 1 is in progress: it and pattern 0 become unusable on a new axis.
        let wide = BinSettings {
            bin_width_s: 2e-12,
            bins: 2,
            offset_s: 0.0,
        };
        src.configure(&wide).await.expect("valid");
        tx.write_all(rest).await.expect("written");
        drop(tx);
        for m in [0, 1] {
            let e = src.end_pattern(m).await.expect_err("stale");
            assert!(e.to_string().contains("before configure"), "{e}");
            assert!(src.begin_pattern(m).await.is_err());
        }
        let h2 = src.end_pattern(2).await.expect("pattern 2 on the new axis");
        assert_eq!(h2.counts, vec![0, 1]);
        assert_eq!(src.end_pattern(3).await.expect("last").counts, vec![0, 0]);
        assert_eq!(src.bin_settings().bins, 2);
    }
}
