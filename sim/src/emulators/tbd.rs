//! A byte-level emulator of the time-resolved bucket detector (TBD) on a pseudo-terminal.
//!
//! The real driver ([`r3dcgi_drivers::tbd::TbdDetector`]) opens the emulator's pseudo-terminal
//! path exactly as it would open the histogrammer's USB-UART, so everything between the driver's
//! frames and the device's answers runs for real: framing, CRCs, sequence numbers, refusals and
//! deadlines. Both sides share the sans-IO reference implementation of the protocol
//! ([`protocol`](r3dcgi_drivers::tbd::protocol)).
//!
//! What is modelled: the device states (idle, configured, running) and which commands each
//! accepts, with the protocol's refusal codes; the host pattern clock (Open/Close). The photons
//! are the [`SimWorld`]'s: Open calls [`SimWorld::detector_begin`] and Close
//! [`SimWorld::detector_end`], so whatever the world's laser emitted at its mirrors in between
//! (fired by whichever pulser) is what the histogram holds, bit for bit. The histogrammer was
//! "built" for the world's time axis: its Identity advertises the world's bin count as
//! `max_bins`, and a Configure with any other bin count, bin width or offset is refused with
//! the matching code. External trigger inputs and the internal timer are not modelled: a run
//! with another clock is accepted but produces no histograms.
//!
//! One extension of the written protocol, which the driver relies on: the device keeps the
//! histogram of the last closed pattern, and a repeated Close of that pattern (while no other
//! is open) sends it again, then the Ack. A host whose histogram was damaged on the link can so
//! ask for it once more without losing the pattern.
//!
//! Faults come from a [`FaultPlan`], at the pattern named by the Close command, and are decided
//! at the first Close of that pattern:
//!
//! | fault | what the device does |
//! | --- | --- |
//! | `tbd-crc` | The histogram goes out with a damaged frame CRC, on the first send **and** on the resend (so [`CRC_FAULT_SENDS`] = 2 sends): a driver that resends once still fails, and the fault shows as a clear run failure rather than being healed silently. A third Close would get a good copy. |
//! | `tbd-drop` | The histogram frame is not sent, but its sequence number is used up, so the host sees a gap at the Ack that follows. |
//! | `tbd-saturate` | The histogram carries the SATURATED flag, its counts clamped at [`SATURATE_CLIP`]. |
//! | `tbd-timeout` | Nothing at all is sent for that Close (the device has still closed the pattern and keeps its histogram). |

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use r3dcgi_drivers::pulser_serial::{SerialPort, SerialStream};
use r3dcgi_drivers::serial::SerialSelector;
use r3dcgi_drivers::tbd::configure_message;
use r3dcgi_drivers::tbd::protocol::{
    Ack, Configure, DeviceState, FaultCode, FirmwareVersion, Frame, HistogramFlags, Identity,
    Message, Nack, NackCode, PatternClock, Start, Status, StatusReason, TbdDecoder, TbdEncoder,
    MAX_BINS,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;

use crate::devices::SimWorld;
use crate::faults::{Fault, FaultPlan};

/// The faults this emulator acts on; the others belong to the DMD and pulser emulators.
pub const TBD_FAULTS: [Fault; 4] = [
    Fault::TbdCrc,
    Fault::TbdDrop,
    Fault::TbdSaturate,
    Fault::TbdTimeout,
];

/// How many sends of a `tbd-crc` pattern's histogram are damaged: the first and the one resend
/// a driver is allowed, so the injected fault fails the pattern visibly.
pub const CRC_FAULT_SENDS: u8 = 2;

/// The count at which a `tbd-saturate` histogram is clamped: low enough that the clamp shows in
/// any lit pattern's counts.
pub const SATURATE_CLIP: u32 = 2;

/// Largest bin width the emulated histogrammer claims, in ps (its resolution is 1 ps): the
/// protocol's 1 ms bound on the host's side.
pub const MAX_BIN_WIDTH_PS: u32 = 1_000_000_000;

/// Longest an answer may wait to be written. A host that stops reading must not stall the
/// emulator forever; a real device would drop the output too.
const WRITE_DEADLINE: Duration = Duration::from_secs(1);

/// Largest command payload (Configure) with room to spare: longer frames are refused from the
/// header alone, as the protocol allows a receiver to.
const MAX_COMMAND_PAYLOAD: u32 = 64;

/// What a test observes from outside, kept in step by the emulator.
#[derive(Debug, Clone, Default)]
struct Observed {
    commands: u64,
    histograms_sent: u64,
    corrupted_sent: u64,
    nacks: u64,
    faults: Vec<(u64, Fault)>,
    running: bool,
}

type Shared = Arc<Mutex<Observed>>;

fn lock(shared: &Shared) -> MutexGuard<'_, Observed> {
    // A panic while holding the lock leaves plain counters behind; carry on with them.
    shared.lock().unwrap_or_else(|p| p.into_inner())
}

/// The open pattern: its index and the laser pulses emitted before it opened.
#[derive(Debug, Clone, Copy)]
struct OpenPattern {
    pattern: u64,
    pulses_at_open: u64,
}

/// The last closed pattern's histogram, kept for a repeated Close.
#[derive(Debug, Clone)]
struct Stored {
    histogram: r3dcgi_drivers::tbd::protocol::Histogram,
    /// Sends still to be damaged (`tbd-crc`).
    bad_sends: u8,
}

/// The emulated histogrammer. It is driven byte chunk by byte chunk and does no I/O, so tests
/// can exercise it without a pseudo-terminal; [`TbdEmulator::start`] serves it on one.
#[derive(Debug)]
pub struct TbdEmulator {
    world: SimWorld,
    faults: FaultPlan,
    identity: Identity,
    decoder: TbdDecoder,
    encoder: TbdEncoder,
    state: DeviceState,
    config: Option<Configure>,
    /// Next pattern index of the run, and how many histograms are still to come (0 = no end).
    next_pattern: u64,
    remaining: u64,
    open: Option<OpenPattern>,
    last: Option<Stored>,
    shared: Shared,
}

impl TbdEmulator {
    /// An emulator whose histograms come from `world`, with the faults of `faults`, served on a
    /// fresh pseudo-terminal at once; the common case in one call.
    pub fn spawn(world: SimWorld, faults: FaultPlan) -> Result<TbdEmulatorHandle, String> {
        Self::new(world, faults).start()
    }

    /// An idle emulator (not configured, frame counter at 0, as after power-up).
    pub fn new(world: SimWorld, faults: FaultPlan) -> Self {
        let bins = world.bins();
        let identity = Identity {
            max_bins: bins.bins.clamp(1, MAX_BINS),
            min_bin_width_ps: 1,
            max_bin_width_ps: MAX_BIN_WIDTH_PS,
            firmware: FirmwareVersion {
                major: 1,
                minor: 0,
                patch: 0,
            },
            vendor: "r3dcgi".into(),
            model: "TBD emulator".into(),
            serial: "emu-tbd-0".into(),
        };
        Self {
            world,
            faults,
            identity,
            decoder: TbdDecoder::with_max_payload(MAX_COMMAND_PAYLOAD),
            encoder: TbdEncoder::new(),
            state: DeviceState::Idle,
            config: None,
            next_pattern: 0,
            remaining: 0,
            open: None,
            last: None,
            shared: Shared::default(),
        }
    }

    /// The Identity the emulator answers with, to compare with what a driver recorded.
    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// Takes bytes from the host and appends the device's answers to `out`.
    pub fn feed(&mut self, bytes: &[u8], out: &mut Vec<u8>) {
        self.decoder.push(bytes);
        while let Some(r) = self.decoder.next_frame() {
            match r {
                Ok(frame) => self.handle(frame, out),
                // Corruption gets no answer (its seq cannot be trusted); a well-formed frame the
                // device cannot take gets the Nack the protocol prescribes.
                Err(e) => {
                    if let Some(nack) = e.nack_reply() {
                        self.send(Message::Nack(nack), out);
                        lock(&self.shared).nacks += 1;
                    }
                }
            }
        }
    }

    /// Creates a pseudo-terminal pair, keeps the master, and serves it from a tokio task; the
    /// slave's path is in the returned handle for the driver to open. It needs a running tokio
    /// runtime.
    pub fn start(self) -> Result<TbdEmulatorHandle, String> {
        let rt = tokio::runtime::Handle::try_current()
            .map_err(|_| "the TBD emulator needs a running tokio runtime".to_owned())?;
        let _in_runtime = rt.enter();
        let (master, slave) = SerialStream::pair()
            .map_err(|e| format!("cannot create a pseudo-terminal for the TBD: {e}"))?;
        let path = slave
            .name()
            .ok_or_else(|| "the TBD's pseudo-terminal has no path".to_owned())?;
        let shared = self.shared.clone();
        lock(&shared).running = true;
        let identity = self.identity.clone();
        let (stop_tx, stop_rx) = oneshot::channel();
        let task = rt.spawn(serve(master, slave, self, stop_rx));
        Ok(TbdEmulatorHandle {
            path,
            identity,
            shared,
            stop: Some(stop_tx),
            task: Some(task),
        })
    }

    fn send(&mut self, message: Message, out: &mut Vec<u8>) {
        // Every message built here is valid; should one not be, it is left out rather than
        // sent half-made, and the host's checks report the hole.
        let _ = self.encoder.encode_into(&message, out);
    }

    fn nack(&mut self, frame: &Frame, code: NackCode, detail: u32, out: &mut Vec<u8>) {
        let nack = Nack {
            command_seq: frame.seq,
            command: frame.message.frame_type().code(),
            code,
            detail,
        };
        self.send(Message::Nack(nack), out);
        lock(&self.shared).nacks += 1;
    }

    fn ack(&mut self, frame: &Frame, out: &mut Vec<u8>) {
        let ack = Ack {
            command_seq: frame.seq,
            command: frame.message.frame_type().code(),
        };
        self.send(Message::Ack(ack), out);
    }

    fn handle(&mut self, frame: Frame, out: &mut Vec<u8>) {
        lock(&self.shared).commands += 1;
        match &frame.message {
            Message::Identify => {
                self.send(Message::Identity(self.identity.clone()), out);
                self.ack(&frame, out);
            }
            Message::Configure(c) => {
                let c = *c;
                self.configure(&frame, c, out);
            }
            Message::Start(s) => {
                let s = *s;
                self.start_run(&frame, s, out);
            }
            Message::Stop => {
                if self.state == DeviceState::Running {
                    self.state = DeviceState::Configured;
                }
                // An open pattern is thrown away: its acquisition is simply never closed.
                self.open = None;
                self.ack(&frame, out);
            }
            Message::Open(p) => {
                let p = p.pattern;
                self.open_pattern(&frame, p, out);
            }
            Message::Close(p) => {
                let p = p.pattern;
                self.close_pattern(&frame, p, out);
            }
            // Device-side types sent to the device.
            Message::Ack(_)
            | Message::Nack(_)
            | Message::Identity(_)
            | Message::Histogram(_)
            | Message::Status(_) => self.nack(&frame, NackCode::UnknownCommand, 0, out),
        }
    }

    fn configure(&mut self, frame: &Frame, c: Configure, out: &mut Vec<u8>) {
        if self.state == DeviceState::Running {
            return self.nack(frame, NackCode::Busy, 0, out);
        }
        // The world's time axis, rounded exactly as the driver rounds a request.
        let built = configure_message(&self.world.bins()).ok();
        let max_bins = self.identity.max_bins;
        if c.bins > max_bins || built.is_none_or(|b| b.bins != c.bins) {
            return self.nack(frame, NackCode::BinsOutOfRange, max_bins, out);
        }
        if c.bin_width_ps > MAX_BIN_WIDTH_PS
            || built.is_none_or(|b| b.bin_width_ps != c.bin_width_ps)
        {
            return self.nack(
                frame,
                NackCode::BinWidthOutOfRange,
                self.identity.min_bin_width_ps,
                out,
            );
        }
        if built.is_none_or(|b| b.offset_ps != c.offset_ps) {
            let largest_ns = built.map_or(0, |b| b.offset_ps / 1000);
            let detail = u32::try_from(largest_ns).unwrap_or(u32::MAX);
            return self.nack(frame, NackCode::OffsetOutOfRange, detail, out);
        }
        self.config = Some(c);
        self.state = DeviceState::Configured;
        self.last = None;
        self.ack(frame, out);
    }

    fn start_run(&mut self, frame: &Frame, s: Start, out: &mut Vec<u8>) {
        match self.state {
            DeviceState::Idle => self.nack(frame, NackCode::NotConfigured, 0, out),
            DeviceState::Running => self.nack(frame, NackCode::Busy, 0, out),
            DeviceState::Fault => self.nack(frame, NackCode::Fault, 0, out),
            DeviceState::Configured => {
                self.state = DeviceState::Running;
                self.next_pattern = s.first_pattern;
                self.remaining = s.pattern_count;
                self.open = None;
                self.last = None;
                self.ack(frame, out);
            }
        }
    }

    fn host_clocked(&self) -> bool {
        self.state == DeviceState::Running
            && self.config.is_some_and(|c| c.clock == PatternClock::Host)
    }

    fn open_pattern(&mut self, frame: &Frame, pattern: u64, out: &mut Vec<u8>) {
        if !self.host_clocked() || self.open.is_some() {
            return self.nack(frame, NackCode::WrongState, 0, out);
        }
        if pattern != self.next_pattern {
            let detail = self.next_pattern as u32; // low 32 bits, as the protocol says
            return self.nack(frame, NackCode::WrongPattern, detail, out);
        }
        self.world.detector_begin(pattern);
        self.open = Some(OpenPattern {
            pattern,
            pulses_at_open: self.world.pulses_emitted(),
        });
        self.ack(frame, out);
    }

    fn close_pattern(&mut self, frame: &Frame, pattern: u64, out: &mut Vec<u8>) {
        let Some(open) = self.open else {
            // A repeated Close of the pattern just closed: send its histogram again.
            if self
                .last
                .as_ref()
                .is_some_and(|s| s.histogram.pattern_index == pattern)
            {
                self.send_stored(out);
                return self.ack(frame, out);
            }
            return self.nack(frame, NackCode::WrongState, 0, out);
        };
        if !self.host_clocked() {
            return self.nack(frame, NackCode::WrongState, 0, out);
        }
        if open.pattern != pattern {
            return self.nack(frame, NackCode::WrongPattern, open.pattern as u32, out);
        }
        self.open = None;
        self.next_pattern = pattern.saturating_add(1);
        let Some((h, config)) = self.world.detector_end(pattern).zip(self.config) else {
            // Another detector on the same world took the acquisition over.
            return self.nack(frame, NackCode::WrongState, 0, out);
        };
        let pulses = self
            .world
            .pulses_emitted()
            .saturating_sub(open.pulses_at_open);
        let mut flags = HistogramFlags::empty();
        flags.set(HistogramFlags::SATURATED, h.saturated);
        let mut stored = Stored {
            histogram: r3dcgi_drivers::tbd::protocol::Histogram {
                pattern_index: pattern,
                bin_width_ps: config.bin_width_ps,
                offset_ps: config.offset_ps,
                flags,
                dropped: 0,
                sync_count: u32::try_from(pulses).unwrap_or(u32::MAX),
                counts: h.counts,
            },
            bad_sends: 0,
        };
        let fault = self.faults.due(&TBD_FAULTS, pattern);
        if let Some(f) = fault {
            lock(&self.shared).faults.push((pattern, f));
        }
        match fault {
            Some(Fault::TbdSaturate) => {
                let hist = &mut stored.histogram;
                hist.flags.set(HistogramFlags::SATURATED, true);
                for c in &mut hist.counts {
                    *c = (*c).min(SATURATE_CLIP);
                }
            }
            Some(Fault::TbdCrc) => stored.bad_sends = CRC_FAULT_SENDS,
            _ => {}
        }
        self.last = Some(stored);
        match fault {
            Some(Fault::TbdTimeout) => return,
            Some(Fault::TbdDrop) => {
                // Lost on the way out: the frame counter moves on all the same.
                let mut discard = Vec::new();
                if let Some(s) = &self.last {
                    let _ = self
                        .encoder
                        .encode_into(&Message::Histogram(s.histogram.clone()), &mut discard);
                }
            }
            _ => self.send_stored(out),
        }
        self.ack(frame, out);
        if self.remaining > 0 {
            self.remaining -= 1;
            if self.remaining == 0 {
                self.state = DeviceState::Configured;
                let status = Status {
                    state: DeviceState::Configured,
                    reason: StatusReason::RunComplete,
                    fault: FaultCode::None,
                    buffered: 0,
                    next_pattern: self.next_pattern,
                    dropped_total: 0,
                };
                self.send(Message::Status(status), out);
            }
        }
    }

    /// Sends the stored histogram, damaged if a `tbd-crc` is still owed.
    fn send_stored(&mut self, out: &mut Vec<u8>) {
        let Some(mut stored) = self.last.take() else {
            return;
        };
        let start = out.len();
        self.send(Message::Histogram(stored.histogram.clone()), out);
        let sent = out.len() > start;
        let mut corrupted = false;
        if sent && stored.bad_sends > 0 {
            stored.bad_sends -= 1;
            // Flip bits of the frame CRC: the header stays good, so the host's decoder reads
            // the whole frame and then refuses it.
            if let Some(b) = out.last_mut() {
                *b ^= 0xA5;
                corrupted = true;
            }
        }
        self.last = Some(stored);
        let mut o = lock(&self.shared);
        if sent {
            o.histograms_sent += 1;
        }
        if corrupted {
            o.corrupted_sent += 1;
        }
    }
}

/// A running emulated TBD. Dropping it stops the emulator (and closes its port).
#[derive(Debug)]
pub struct TbdEmulatorHandle {
    path: String,
    identity: Identity,
    shared: Shared,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl TbdEmulatorHandle {
    /// The pseudo-terminal path a driver opens, as it would the histogrammer's USB-UART.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The same path as a selector, ready for the driver's `connect`.
    pub fn selector(&self) -> SerialSelector {
        SerialSelector::Path(self.path.clone())
    }

    /// The Identity the emulator answers with, to compare with what a driver recorded.
    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// Command frames received, for tests that count traffic (a setting refused by the driver
    /// itself never reaches the device).
    pub fn commands(&self) -> u64 {
        lock(&self.shared).commands
    }

    /// Histogram frames sent (resends included, dropped ones not).
    pub fn histograms_sent(&self) -> u64 {
        lock(&self.shared).histograms_sent
    }

    /// Histogram frames sent with a damaged CRC.
    pub fn corrupted_sent(&self) -> u64 {
        lock(&self.shared).corrupted_sent
    }

    /// Refusals sent.
    pub fn nacks(&self) -> u64 {
        lock(&self.shared).nacks
    }

    /// The faults that happened, with the pattern each hit, for the run record.
    pub fn faults_seen(&self) -> Vec<(u64, Fault)> {
        lock(&self.shared).faults.clone()
    }

    /// Whether the serving task is still running.
    pub fn is_running(&self) -> bool {
        lock(&self.shared).running
    }

    /// Stops the emulator and waits (at most a second) for its task to end, so that the port is
    /// closed when this returns.
    pub async fn shutdown(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            let _ = tokio::time::timeout(Duration::from_secs(1), task).await;
        }
    }
}

impl Drop for TbdEmulatorHandle {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

async fn serve(
    mut master: SerialStream,
    slave: SerialStream,
    mut device: TbdEmulator,
    mut stop: oneshot::Receiver<()>,
) {
    // Holding one slave descriptor keeps the master readable while no host has the port open
    // (a master whose slave side is closed reads as an I/O error on Linux).
    let held_slave = slave;
    let mut buf = vec![0u8; 4096];
    let mut out = Vec::new();
    loop {
        let n = tokio::select! {
            _ = &mut stop => break,
            r = master.read(&mut buf) => match r {
                Ok(n) if n > 0 => n,
                _ => break,
            },
        };
        out.clear();
        device.feed(buf.get(..n).unwrap_or(&[]), &mut out);
        if !out.is_empty() {
            let write = master.write_all(&out);
            tokio::select! {
                _ = &mut stop => break,
                r = tokio::time::timeout(WRITE_DEADLINE, write) => {
                    if let Ok(Err(_)) = r {
                        break;
                    }
                }
            }
        }
    }
    drop(master);
    drop(held_slave);
    lock(&device.shared).running = false;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::devices::SimTiming;
    use crate::faults::Injection;
    use crate::physics::ForwardModel;
    use crate::scene::Scene;
    use r3dcgi_drivers::tbd::protocol::{PatternCommand, TbdError};
    use r3dcgi_drivers::{BinSettings, DmdFrame, Projection};

    fn world() -> SimWorld {
        let scene = Scene::builtin("pentagram").expect("scene");
        let bins = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let model =
            ForwardModel::new(&scene, Projection::fit_field(25.0), &[], bins).expect("model");
        let world = SimWorld::new(model, 3, SimTiming::Fast);
        let mut frame = DmdFrame::dark();
        for r in 364..404 {
            for c in 492..532 {
                frame.set(r, c, true);
            }
        }
        world.mirrors_show(&frame);
        world
    }

    /// A host side for the sans-IO tests: encodes commands, decodes answers.
    struct Host {
        enc: TbdEncoder,
        dec: TbdDecoder,
    }

    impl Host {
        fn new() -> Self {
            Self {
                enc: TbdEncoder::new(),
                dec: TbdDecoder::new(),
            }
        }

        fn ask(&mut self, emu: &mut TbdEmulator, m: Message) -> Vec<Result<Frame, TbdError>> {
            let (_, bytes) = self.enc.encode(&m).expect("encodes");
            let mut out = Vec::new();
            emu.feed(&bytes, &mut out);
            self.dec.push(&out);
            std::iter::from_fn(|| self.dec.next_frame()).collect()
        }
    }

    fn wire() -> Configure {
        configure_message(&BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        })
        .expect("valid")
    }

    fn nack_code(frames: &[Result<Frame, TbdError>]) -> Option<NackCode> {
        frames.iter().find_map(|f| match f {
            Ok(Frame {
                message: Message::Nack(n),
                ..
            }) => Some(n.code),
            _ => None,
        })
    }

    #[tokio::test]
    async fn the_device_checks_the_time_axis_and_the_pattern_order() {
        let mut emu = TbdEmulator::new(world(), FaultPlan::none());
        let mut host = Host::new();
        let id = host.ask(&mut emu, Message::Identify);
        assert!(
            matches!(&id[0], Ok(Frame { message: Message::Identity(i), .. }) if i.max_bins == 1024)
        );
        assert!(matches!(
            &id[1],
            Ok(Frame {
                message: Message::Ack(_),
                ..
            })
        ));
        let start = Message::Start(Start {
            first_pattern: 0,
            pattern_count: 0,
        });
        assert_eq!(
            nack_code(&host.ask(&mut emu, start.clone())),
            Some(NackCode::NotConfigured)
        );
        let cases = [
            (
                Configure {
                    bins: 512,
                    ..wire()
                },
                NackCode::BinsOutOfRange,
            ),
            (
                Configure {
                    bin_width_ps: 200,
                    ..wire()
                },
                NackCode::BinWidthOutOfRange,
            ),
            (
                Configure {
                    offset_ps: 5,
                    ..wire()
                },
                NackCode::OffsetOutOfRange,
            ),
        ];
        for (c, code) in cases {
            assert_eq!(
                nack_code(&host.ask(&mut emu, Message::Configure(c))),
                Some(code)
            );
        }
        assert_eq!(
            nack_code(&host.ask(&mut emu, Message::Configure(wire()))),
            None
        );
        assert_eq!(nack_code(&host.ask(&mut emu, start.clone())), None);
        assert_eq!(nack_code(&host.ask(&mut emu, start)), Some(NackCode::Busy));
        let open = |p| Message::Open(PatternCommand { pattern: p });
        let close = |p| Message::Close(PatternCommand { pattern: p });
        assert_eq!(
            nack_code(&host.ask(&mut emu, open(1))),
            Some(NackCode::WrongPattern)
        );
        assert_eq!(
            nack_code(&host.ask(&mut emu, close(0))),
            Some(NackCode::WrongState)
        );
        assert_eq!(nack_code(&host.ask(&mut emu, open(0))), None);
        emu.world.laser_emit(10);
        let first = host.ask(&mut emu, close(0));
        let Ok(Frame {
            message: Message::Histogram(h),
            ..
        }) = &first[0]
        else {
            panic!("{first:?}");
        };
        assert_eq!((h.pattern_index, h.sync_count, h.bins()), (0, 10, 1024));
        assert!(h.counts.iter().any(|&c| c > 0));
        // A repeated Close sends the same histogram again; a Close of another pattern does not.
        let again = host.ask(&mut emu, close(0));
        assert!(matches!(&again[0], Ok(Frame { message: Message::Histogram(h2), .. }) if h2 == h));
        assert_eq!(
            nack_code(&host.ask(&mut emu, close(1))),
            Some(NackCode::WrongState)
        );
    }

    #[tokio::test]
    async fn faults_hit_the_named_pattern() {
        let plan = FaultPlan::new(&[
            Injection {
                fault: Fault::TbdCrc,
                at_pattern: 0,
            },
            Injection {
                fault: Fault::TbdDrop,
                at_pattern: 1,
            },
            Injection {
                fault: Fault::TbdTimeout,
                at_pattern: 2,
            },
        ]);
        let mut emu = TbdEmulator::new(world(), plan);
        let mut host = Host::new();
        host.ask(&mut emu, Message::Configure(wire()));
        host.ask(
            &mut emu,
            Message::Start(Start {
                first_pattern: 0,
                pattern_count: 0,
            }),
        );
        let open = |p| Message::Open(PatternCommand { pattern: p });
        let close = |p| Message::Close(PatternCommand { pattern: p });
        host.ask(&mut emu, open(0));
        for _ in 0..CRC_FAULT_SENDS {
            let got = host.ask(&mut emu, close(0));
            assert_eq!(got[0].as_ref().map_err(TbdError::kind).err(), Some("crc"));
        }
        let third = host.ask(&mut emu, close(0));
        assert!(third.iter().any(|f| matches!(
            f,
            Ok(Frame {
                message: Message::Histogram(_),
                ..
            })
        )));
        host.ask(&mut emu, open(1));
        let dropped = host.ask(&mut emu, close(1));
        assert_eq!(dropped.len(), 1, "{dropped:?}");
        let Ok(ack) = &dropped[0] else {
            panic!("{dropped:?}")
        };
        assert!(matches!(ack.message, Message::Ack(_)));
        host.ask(&mut emu, open(2));
        assert!(host.ask(&mut emu, close(2)).is_empty());
        assert_eq!(emu.shared.lock().map(|o| o.faults.len()).unwrap_or(0), 3);
    }

    #[test]
    fn spawning_needs_a_runtime() {
        assert!(TbdEmulator::spawn(world(), FaultPlan::none()).is_err());
    }
}
