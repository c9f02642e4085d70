//! A byte-level emulator of the two pulse/delay generators, the BNC 575 and the DG645, on a
//! pseudo-terminal.
//!
//! The real serial driver opens the emulator's pseudo-terminal path exactly as it would open
//! `/dev/ttyUSB0`, so everything between the driver's bytes and the instrument's answers runs for
//! real: framing, echo, silence, error codes, timeouts. Both sides share one wire definition (the
//! sans-IO [`protocol`](r3dcgi_drivers::pulser_serial::protocol) module): the emulator decodes with [`Dialect::parse_command`] and answers
//! with [`Dialect::encode_echo`] and [`Dialect::encode_reply`], which are the inverses of what
//! the driver encodes and parses.
//!
//! What is modelled: the settings the driver uses (period, trigger interval, width, delay, burst
//! mode and count, trigger source, level and edge, channel enable, run/inhibit), each checked
//! against the instrument's range with the instrument's own error code; the BNC's answer to every
//! line (and its optional echo); the DG645's silence on settings and its error queue read by
//! `LERR?`. A software trigger (`*TRG`) while the outputs are live makes the attached
//! [`SimWorld`]'s laser emit one burst; nothing else ever emits (free-running internal triggers
//! are not modelled).
//!
//! Faults come from a [`FaultPlan`]. The emulator's pattern index is the number of software
//! triggers received before the current one, and a fault due at pattern `k` hits the `k`-th
//! trigger: the laser does not fire for it, and its answer (on the DG645, the answer to the
//! `LERR?` that follows it) is swallowed, garbled, cut in half, replaced by an error code, or the
//! port is closed.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use r3dcgi_drivers::pulser_serial::protocol::{
    BncError, Dg645Error, Dialect, Edge, Identity, InstrumentError, LineDecoder, PulserCommand,
    PulserProtocolError, Reply, TriggerSource, Value,
};
use r3dcgi_drivers::pulser_serial::{SerialPort, SerialStream};
use r3dcgi_drivers::serial::SerialSelector;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;

use crate::devices::SimWorld;
use crate::faults::{Fault, FaultPlan};

/// The faults this emulator acts on; the others belong to the DMD and detector emulators.
pub const SERIAL_FAULTS: [Fault; 5] = [
    Fault::SerialTimeout,
    Fault::SerialGarbled,
    Fault::SerialPartial,
    Fault::PulserError,
    Fault::SerialDisconnect,
];

/// Longest an answer may wait to be written. A host that stops reading must not stall the
/// emulator forever; a real instrument would drop the output too.
const WRITE_DEADLINE: Duration = Duration::from_secs(1);

/// Error-queue depth of the DG645; a further error replaces the last with "too many errors".
const DG645_QUEUE: usize = 20;

/// Tolerance of range checks on parsed decimal values, far below either instrument's step.
const EPS: f64 = 1.0e-15;

/// What a host observes from outside, kept in step by the emulator task after each line.
#[derive(Debug, Clone, Default)]
struct Observed {
    armed: bool,
    triggers: u64,
    bursts: u64,
    pulses: u64,
    lines: u64,
    faults: Vec<(u64, Fault)>,
    disconnected: bool,
    running: bool,
}

type Shared = Arc<Mutex<Observed>>;

fn lock(shared: &Shared) -> MutexGuard<'_, Observed> {
    // A panic while holding the lock leaves plain counters behind; carry on with them.
    shared.lock().unwrap_or_else(|p| p.into_inner())
}

/// How to start an emulated pulser: the dialect plus optional world, fault plan, identity and
/// fault error code. The builder form keeps [`PulserEmulator::spawn`] short for the common case.
#[derive(Debug, Clone)]
pub struct PulserEmulator {
    dialect: Dialect,
    world: Option<SimWorld>,
    faults: FaultPlan,
    identity: Identity,
    fault_code: Option<u32>,
}

impl PulserEmulator {
    /// An emulator of `dialect`'s instrument with its default identity, no world and no faults.
    pub fn new(dialect: Dialect) -> Self {
        Self {
            dialect,
            world: None,
            faults: FaultPlan::none(),
            identity: Self::default_identity(dialect),
            fault_code: None,
        }
    }

    /// Starts an emulator in the common configuration: see [`PulserEmulator::start`].
    pub fn spawn(
        dialect: Dialect,
        world: Option<SimWorld>,
        faults: FaultPlan,
    ) -> Result<EmulatorHandle, String> {
        let mut e = Self::new(dialect).with_faults(faults);
        e.world = world;
        e.start()
    }

    /// Attaches the simulated world whose laser the emulated instrument fires.
    pub fn with_world(mut self, world: SimWorld) -> Self {
        self.world = Some(world);
        self
    }

    /// Sets the faults to inject (pattern = software triggers received so far).
    pub fn with_faults(mut self, faults: FaultPlan) -> Self {
        self.faults = faults;
        self
    }

    /// Overrides the `*IDN?` answer, e.g. to show that a driver refuses the wrong instrument.
    pub fn with_identity(mut self, identity: Identity) -> Self {
        self.identity = identity;
        self
    }

    /// The instrument error code a `pulser-error` fault reports: the `n` of a BNC `?n`, or the
    /// DG645 `LERR?` code. Defaults: BNC `?8` (unavailable in the present state), DG645 `15`
    /// (not allowed). A DG645 code of 0 would mean "no error", so it keeps the default.
    pub fn with_fault_code(mut self, code: u32) -> Self {
        self.fault_code = Some(code);
        self
    }

    /// The identity the emulated instrument reports unless told otherwise: recognisably an
    /// emulator, but accepted by the dialect's identity check.
    pub fn default_identity(dialect: Dialect) -> Identity {
        match dialect {
            Dialect::Bnc575 { .. } => Identity {
                manufacturer: "BNC".into(),
                model: "575-4".into(),
                serial: "emulated-0001".into(),
                firmware: "r3dcgi-emulator".into(),
            },
            Dialect::Dg645 => Identity {
                manufacturer: "Stanford Research Systems".into(),
                model: "DG645".into(),
                serial: "s/n000000".into(),
                firmware: "r3dcgi-emulator".into(),
            },
        }
    }

    /// Creates a pseudo-terminal pair, keeps the master, and serves it from a tokio task; the
    /// slave's path is in the returned handle for the driver to open. It needs a running tokio
    /// runtime, and fails once the plan's `serial-disconnect` has happened: a gone adapter stays
    /// gone.
    pub fn start(self) -> Result<EmulatorHandle, String> {
        let rt = tokio::runtime::Handle::try_current()
            .map_err(|_| "the pulser emulator needs a running tokio runtime".to_owned())?;
        if self.faults.gone(&[Fault::SerialDisconnect]) {
            return Err("the pulser's serial adapter is gone (serial-disconnect happened)".into());
        }
        let _in_runtime = rt.enter();
        let (master, slave) = SerialStream::pair()
            .map_err(|e| format!("cannot create a pseudo-terminal for the pulser: {e}"))?;
        let path = slave
            .name()
            .ok_or_else(|| "the pulser's pseudo-terminal has no path".to_owned())?;
        let shared: Shared = Arc::new(Mutex::new(Observed {
            running: true,
            ..Observed::default()
        }));
        let fault_error = fault_error(self.dialect, self.fault_code);
        let identity = self.identity.clone();
        let instrument = Instrument::new(
            self.dialect,
            self.identity,
            self.world,
            self.faults,
            fault_error,
            shared.clone(),
        );
        let (stop_tx, stop_rx) = oneshot::channel();
        let task = rt.spawn(serve(master, slave, instrument, stop_rx));
        Ok(EmulatorHandle {
            path,
            dialect: self.dialect,
            identity,
            shared,
            stop: Some(stop_tx),
            task: Some(task),
        })
    }
}

fn fault_error(dialect: Dialect, code: Option<u32>) -> InstrumentError {
    match dialect {
        Dialect::Bnc575 { .. } => {
            InstrumentError::Bnc575(code.map_or(BncError::UnavailableInState, BncError::from_code))
        }
        Dialect::Dg645 => InstrumentError::Dg645(
            code.and_then(Dg645Error::from_code)
                .unwrap_or(Dg645Error::NotAllowed),
        ),
    }
}

/// A running emulated pulser. Dropping it stops the emulator (and closes its port).
#[derive(Debug)]
pub struct EmulatorHandle {
    path: String,
    dialect: Dialect,
    identity: Identity,
    shared: Shared,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl EmulatorHandle {
    /// The pseudo-terminal path a driver opens, as it would a USB serial adapter.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The same path as a selector, ready for the driver's `connect`.
    pub fn selector(&self) -> SerialSelector {
        SerialSelector::Path(self.path.clone())
    }

    /// The dialect the emulated instrument speaks.
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    /// The `*IDN?` answer of the emulated instrument, to compare with what a driver recorded.
    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// Whether a software trigger would emit now (BNC: channel enabled and running; DG645: not
    /// inhibited), so tests can check the instrument's state and not only the driver's belief.
    pub fn is_armed(&self) -> bool {
        lock(&self.shared).armed
    }

    /// Software triggers received, including those that emitted nothing; also the next pattern
    /// index for fault injection.
    pub fn triggers(&self) -> u64 {
        lock(&self.shared).triggers
    }

    /// Bursts actually emitted.
    pub fn bursts(&self) -> u64 {
        lock(&self.shared).bursts
    }

    /// Laser pulses actually emitted (counted even without an attached world).
    pub fn pulses(&self) -> u64 {
        lock(&self.shared).pulses
    }

    /// Command lines received, for tests that count traffic.
    pub fn lines(&self) -> u64 {
        lock(&self.shared).lines
    }

    /// The faults that happened, with the pattern each hit, for the run record.
    pub fn faults_seen(&self) -> Vec<(u64, Fault)> {
        lock(&self.shared).faults.clone()
    }

    /// Whether a `serial-disconnect` closed the port.
    pub fn is_disconnected(&self) -> bool {
        lock(&self.shared).disconnected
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

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

async fn serve(
    mut master: SerialStream,
    slave: SerialStream,
    mut instrument: Instrument,
    mut stop: oneshot::Receiver<()>,
) {
    // Holding one slave descriptor keeps the master readable while no host has the port open
    // (a master whose slave side is closed reads as an I/O error on Linux).
    let held_slave = slave;
    let mut decoder = LineDecoder::new();
    let mut buf = [0u8; 512];
    'serve: loop {
        let n = tokio::select! {
            _ = &mut stop => break 'serve,
            r = master.read(&mut buf) => match r {
                Ok(n) if n > 0 => n,
                _ => break 'serve,
            },
        };
        decoder.push(&buf[..n]);
        while let Some(line) = decoder.next_line() {
            let response = instrument.handle(line);
            if response.hang_up {
                lock(&instrument.shared).disconnected = true;
                break 'serve;
            }
            if !response.bytes.is_empty() {
                let write = master.write_all(&response.bytes);
                if let Ok(Err(_)) = tokio::time::timeout(WRITE_DEADLINE, write).await {
                    break 'serve;
                }
            }
        }
    }
    drop(master);
    drop(held_slave);
    lock(&instrument.shared).running = false;
}

/// What one received line makes the instrument do on the wire.
#[derive(Debug, Default, PartialEq)]
struct Response {
    bytes: Vec<u8>,
    hang_up: bool,
}

/// The emulated instrument's state. It is driven line by line and does no I/O, so the unit
/// tests below exercise it without a pseudo-terminal.
struct Instrument {
    dialect: Dialect,
    identity: Identity,
    world: Option<SimWorld>,
    faults: FaultPlan,
    fault_error: InstrumentError,
    shared: Shared,
    /// BNC: T0 period; DG645: burst period (`BURP`).
    period_s: f64,
    /// DG645 internal trigger interval (1 / `TRAT`).
    interval_s: f64,
    width_s: f64,
    delay_s: f64,
    burst: bool,
    count: u32,
    trigger: TriggerSource,
    level_v: f64,
    edge: Edge,
    /// BNC channel A enable (always on for the DG645, which has no such switch).
    output_enabled: bool,
    /// BNC run flag; DG645 "not inhibited".
    run: bool,
    errors: VecDeque<Dg645Error>,
    /// A fault of the last trigger still to be applied to the next answer (DG645: the `LERR?`
    /// after the silent `*TRG`).
    pending_fault: Option<(u64, Fault)>,
    triggers: u64,
}

impl Instrument {
    fn new(
        dialect: Dialect,
        identity: Identity,
        world: Option<SimWorld>,
        faults: FaultPlan,
        fault_error: InstrumentError,
        shared: Shared,
    ) -> Self {
        let mut i = Self {
            dialect,
            identity,
            world,
            faults,
            fault_error,
            shared,
            period_s: 0.0,
            interval_s: 0.0,
            width_s: 0.0,
            delay_s: 0.0,
            burst: false,
            count: 1,
            trigger: TriggerSource::Internal,
            level_v: 0.0,
            edge: Edge::Rising,
            output_enabled: false,
            run: false,
            errors: VecDeque::new(),
            pending_fault: None,
            triggers: 0,
        };
        i.reset();
        // Power-up as a unit left running from its front panel, so that a driver must disarm it.
        i.output_enabled = true;
        i.run = true;
        i.publish();
        i
    }

    fn is_bnc(&self) -> bool {
        matches!(self.dialect, Dialect::Bnc575 { .. })
    }

    /// Factory settings (`*RST`): 1 kHz, 1 us pulses, single pulses, internal trigger, outputs
    /// off.
    fn reset(&mut self) {
        self.period_s = 1.0e-3;
        self.interval_s = 1.0e-3;
        self.width_s = 1.0e-6;
        self.delay_s = 0.0;
        self.burst = false;
        self.count = 1;
        self.trigger = TriggerSource::Internal;
        self.level_v = if self.is_bnc() { 2.5 } else { 1.0 };
        self.edge = Edge::Rising;
        self.output_enabled = !self.is_bnc();
        self.run = false;
    }

    fn live(&self) -> bool {
        if self.is_bnc() {
            self.output_enabled && self.run
        } else {
            self.run
        }
    }

    fn publish(&self) {
        let mut o = lock(&self.shared);
        o.armed = self.live();
        o.triggers = self.triggers;
    }

    fn handle(&mut self, line: Result<String, PulserProtocolError>) -> Response {
        lock(&self.shared).lines += 1;
        let response = match line {
            Ok(line) => self.handle_text(&line),
            Err(e) => self.handle_unreadable(&e),
        };
        self.publish();
        response
    }

    /// A line that is not text or too long: what the units report for line noise.
    fn handle_unreadable(&mut self, e: &PulserProtocolError) -> Response {
        let too_long = matches!(e, PulserProtocolError::LineTooLong { .. });
        match self.dialect {
            Dialect::Bnc575 { .. } => {
                let code = if too_long {
                    BncError::InvalidParameter
                } else {
                    BncError::IncorrectPrefix
                };
                Response {
                    bytes: self
                        .dialect
                        .encode_reply(None, &Err(InstrumentError::Bnc575(code))),
                    hang_up: false,
                }
            }
            Dialect::Dg645 => {
                let code = match e {
                    PulserProtocolError::LineTooLong { .. } => Dg645Error::ParameterOverflow,
                    PulserProtocolError::TooManyLines { .. } => Dg645Error::OverRun,
                    _ => Dg645Error::SyntaxError,
                };
                self.queue(code);
                Response::default()
            }
        }
    }

    fn handle_text(&mut self, line: &str) -> Response {
        let mut bytes = self.dialect.encode_echo(line);
        let cmd = match self.dialect.parse_command(line) {
            Ok(cmd) => cmd,
            Err(e) => {
                if let InstrumentError::Dg645(code) = e {
                    self.queue(code);
                }
                bytes.extend(self.dialect.encode_reply(None, &Err(e)));
                return Response {
                    bytes,
                    hang_up: false,
                };
            }
        };
        let outcome = match cmd {
            PulserCommand::Fire => match self.trigger() {
                Some(outcome) => outcome,
                None => {
                    return Response {
                        bytes: Vec::new(),
                        hang_up: true,
                    }
                }
            },
            PulserCommand::QueryLastError => match self.errors.pop_front() {
                None => Ok(Reply::Ok),
                Some(e) => Err(InstrumentError::Dg645(e)),
            },
            other => self.execute(&other),
        };
        if let (Dialect::Dg645, Err(InstrumentError::Dg645(code))) = (self.dialect, &outcome) {
            if cmd != PulserCommand::QueryLastError {
                self.queue(*code);
            }
        }
        let reply = self.dialect.encode_reply(Some(&cmd), &outcome);
        if reply.is_empty() {
            return Response {
                bytes,
                hang_up: false,
            };
        }
        match self.pending_fault.take() {
            Some((pattern, fault)) => bytes.extend(damage(fault, pattern, &reply)),
            None => bytes.extend(reply),
        }
        Response {
            bytes,
            hang_up: false,
        }
    }

    /// A software trigger. `None` means the port goes away.
    fn trigger(&mut self) -> Option<Result<Reply, InstrumentError>> {
        let pattern = self.triggers;
        self.triggers += 1;
        let fault = self.faults.due(&SERIAL_FAULTS, pattern);
        if let Some(f) = fault {
            lock(&self.shared).faults.push((pattern, f));
        }
        match fault {
            Some(Fault::SerialDisconnect) => None,
            Some(Fault::PulserError) => Some(Err(self.fault_error)),
            Some(f) => {
                self.pending_fault = Some((pattern, f));
                Some(Ok(Reply::Ok))
            }
            None => {
                // `*TRG` fires only in the software-trigger state (on the BNC that is `TRIG`,
                // shared with the external trigger; the DG645 needs single-shot, `TSRC 5`).
                if self.live() && self.trigger == TriggerSource::Software {
                    let pulses = if self.burst { self.count } else { 1 };
                    if let Some(world) = &self.world {
                        world.laser_emit(pulses);
                    }
                    let mut o = lock(&self.shared);
                    o.bursts += 1;
                    o.pulses += u64::from(pulses);
                }
                Some(Ok(Reply::Ok))
            }
        }
    }

    fn queue(&mut self, e: Dg645Error) {
        if self.errors.len() >= DG645_QUEUE {
            self.errors.pop_back();
            self.errors.push_back(Dg645Error::TooManyErrors);
        } else {
            self.errors.push_back(e);
        }
    }

    /// The instrument's range error: `?5` on the BNC (the 575 lists no separate out-of-bounds
    /// code), the given queue code on the DG645.
    fn refuse(&self, dg: Dg645Error) -> InstrumentError {
        match self.dialect {
            Dialect::Bnc575 { .. } => InstrumentError::Bnc575(BncError::InvalidParameter),
            Dialect::Dg645 => InstrumentError::Dg645(dg),
        }
    }

    /// The period a pulse must fit in: the burst period in burst mode (and always on the BNC),
    /// the trigger interval on a free-running DG645.
    fn pulse_period(&self) -> f64 {
        if self.is_bnc() || self.burst {
            self.period_s
        } else {
            self.interval_s
        }
    }

    fn execute(&mut self, cmd: &PulserCommand) -> Result<Reply, InstrumentError> {
        use PulserCommand::*;
        let bnc = self.is_bnc();
        let within = |x: f64, lo: f64, hi: f64| x >= lo - EPS && x <= hi + EPS;
        match *cmd {
            Identify => Ok(Reply::Identity(self.identity.clone())),
            Reset => {
                self.reset();
                Ok(Reply::Ok)
            }
            ClearErrors => {
                self.errors.clear();
                Ok(Reply::Ok)
            }
            SetPeriod(t) => {
                // BNC 575: 100 ns .. 5000 s; DG645 burst period: 100 ns .. 2000 s.
                let max = if bnc { 5000.0 } else { 2000.0 };
                if !(t > 0.0 && within(t, 1.0e-7, max)) {
                    return Err(self.refuse(Dg645Error::IllegalValue));
                }
                self.period_s = t;
                Ok(Reply::Ok)
            }
            SetTriggerInterval(t) => {
                // TRAT 100 uHz .. 10 MHz.
                if !within(t, 1.0e-7, 1.0e4) {
                    return Err(self.refuse(Dg645Error::IllegalValue));
                }
                self.interval_s = t;
                Ok(Reply::Ok)
            }
            SetWidth(t) => {
                if !(t > 0.0 && t < self.pulse_period()) {
                    return Err(self.refuse(Dg645Error::IllegalDelay));
                }
                self.width_s = t;
                Ok(Reply::Ok)
            }
            SetDelay(t) => {
                let ok = if bnc {
                    within(t, -1000.0, 1000.0)
                } else {
                    within(t, 0.0, 2000.0)
                };
                if !ok {
                    return Err(self.refuse(Dg645Error::IllegalDelay));
                }
                self.delay_s = t;
                Ok(Reply::Ok)
            }
            SetBurstMode(b) => {
                self.burst = b;
                Ok(Reply::Ok)
            }
            SetPulsesPerTrigger(n) => {
                let max = if bnc { 1_000_000 } else { u32::MAX };
                if n == 0 || n > max {
                    return Err(self.refuse(Dg645Error::IllegalValue));
                }
                self.count = n;
                Ok(Reply::Ok)
            }
            SetTriggerSource(s) => {
                // The BNC stores software and external triggering as one state (`TRIG`).
                self.trigger = match self.dialect.canonical(&SetTriggerSource(s)) {
                    SetTriggerSource(t) => t,
                    _ => s,
                };
                Ok(Reply::Ok)
            }
            SetTriggerLevel(v) => {
                let ok = if bnc {
                    within(v, 0.2, 15.0)
                } else {
                    within(v, -3.5, 3.5)
                };
                if !ok {
                    return Err(self.refuse(Dg645Error::IllegalValue));
                }
                self.level_v = v;
                Ok(Reply::Ok)
            }
            SetTriggerEdge(e) => {
                self.edge = e;
                Ok(Reply::Ok)
            }
            SetOutputEnabled(b) => {
                self.output_enabled = b;
                Ok(Reply::Ok)
            }
            SetArmed(b) => {
                self.run = b;
                Ok(Reply::Ok)
            }
            QueryPeriod => Ok(Reply::Value(Value::Seconds(self.period_s))),
            QueryTriggerInterval => Ok(Reply::Value(Value::Seconds(self.interval_s))),
            QueryWidth => Ok(Reply::Value(Value::Seconds(self.width_s))),
            QueryDelay => Ok(Reply::Value(Value::Seconds(self.delay_s))),
            QueryBurstMode => Ok(Reply::Value(Value::Flag(self.burst))),
            QueryPulsesPerTrigger => Ok(Reply::Value(Value::Count(self.count))),
            QueryTriggerSource => Ok(Reply::Value(Value::Trigger(self.trigger))),
            QueryTriggerLevel => Ok(Reply::Value(Value::Volts(self.level_v))),
            QueryTriggerEdge => Ok(Reply::Value(Value::Edge(self.edge))),
            QueryOutputEnabled => Ok(Reply::Value(Value::Flag(self.output_enabled))),
            QueryArmed => Ok(Reply::Value(Value::Flag(self.run))),
            // Handled by the caller; listed so that the match stays exhaustive.
            QueryLastError | Fire => Ok(Reply::Ok),
        }
    }
}

/// An answer as a fault leaves it: nothing, line noise, or its first half without terminator.
fn damage(fault: Fault, pattern: u64, reply: &[u8]) -> Vec<u8> {
    match fault {
        Fault::SerialGarbled => {
            // Bytes above 0x7f are never part of either protocol, and no CR or LF sneaks in.
            let mut rng = ChaCha8Rng::seed_from_u64(pattern ^ 0x5eed_5e71_a1b0_0001);
            let n = rng.random_range(4..=16);
            let mut out: Vec<u8> = (0..n).map(|_| rng.random_range(0x80..=0xffu8)).collect();
            out.extend_from_slice(b"\r\n");
            out
        }
        Fault::SerialPartial => {
            let body_len = reply
                .iter()
                .position(|&b| b == b'\r' || b == b'\n')
                .unwrap_or(reply.len());
            let keep = (body_len / 2).max(1).min(body_len);
            reply[..keep].to_vec()
        }
        // Timeout, and anything else that reaches here: the answer never comes.
        _ => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::Injection;

    const BNC: Dialect = Dialect::Bnc575 { echo: false };
    const DG: Dialect = Dialect::Dg645;

    fn instrument(dialect: Dialect, faults: FaultPlan) -> Instrument {
        Instrument::new(
            dialect,
            PulserEmulator::default_identity(dialect),
            None,
            faults,
            fault_error(dialect, None),
            Arc::default(),
        )
    }

    fn plan(spec: &[&str]) -> FaultPlan {
        let injections: Vec<Injection> =
            spec.iter().map(|s| s.parse().expect("injection")).collect();
        FaultPlan::new(&injections)
    }

    fn say(i: &mut Instrument, line: &str) -> Vec<u8> {
        let r = i.handle(Ok(line.to_owned()));
        assert!(!r.hang_up, "{line}");
        r.bytes
    }

    fn text(i: &mut Instrument, line: &str) -> String {
        String::from_utf8_lossy(&say(i, line)).into_owned()
    }

    fn arm_bnc(i: &mut Instrument) {
        for line in [
            ":PULSE0:MODE BURS",
            ":PULSE0:BCO 7",
            ":PULSE0:PER 1e-4",
            ":PULSE1:WIDT 1e-8",
            ":PULSE0:TRIG:MODE TRIG",
            ":PULSE1:STATE ON",
            ":PULSE0:STATE ON",
        ] {
            assert_eq!(text(i, line), "ok\r\n", "{line}");
        }
    }

    fn arm_dg(i: &mut Instrument) {
        for line in [
            "BURM 1",
            "BURC 7",
            "BURP 1e-4",
            "DLAY 3,2,1e-8",
            "TSRC 5",
            "INHB 0",
        ] {
            assert_eq!(text(i, line), "", "{line}");
        }
        assert_eq!(text(i, "LERR?"), "0\r\n");
    }

    #[test]
    fn bnc575_answers_every_line_and_checks_ranges() {
        let mut i = instrument(BNC, FaultPlan::none());
        assert!(i.live(), "powers up running, so a driver must disarm it");
        assert_eq!(
            text(&mut i, "*IDN?"),
            "BNC,575-4,emulated-0001,r3dcgi-emulator\r\n"
        );
        assert_eq!(text(&mut i, ":PULSE0:STATE OFF"), "ok\r\n");
        assert!(!i.live());
        assert_eq!(text(&mut i, ":PULSE0:STATE?"), "0\r\n");
        assert_eq!(text(&mut i, ":PULSE0:PER 1e-4"), "ok\r\n");
        assert_eq!(text(&mut i, ":PULSE0:PER?"), "0.000100000000\r\n");
        for bad in [
            ":PULSE0:BCO 0",
            ":PULSE0:PER 0",
            ":PULSE0:PER -1",
            ":PULSE0:PER 20000",
            ":PULSE1:WIDT 1e-4",
            ":PULSE1:WIDT 0",
            ":PULSE0:TRIG:LEV 40",
        ] {
            assert_eq!(text(&mut i, bad), "?5\r\n", "{bad}");
        }
        assert_eq!(
            text(&mut i, ":PULSE0:PER?"),
            "0.000100000000\r\n",
            "unchanged"
        );
        assert_eq!(text(&mut i, ":PULSE9:FOO 1"), "?3\r\n");
        assert_eq!(text(&mut i, "PULSE0:PER 1"), "?1\r\n");
        assert_eq!(text(&mut i, ":PULSE0:TRIG:MODE TRIG"), "ok\r\n");
        assert_eq!(text(&mut i, ":PULSE0:TRIG:MODE?"), "TRIG\r\n");
        let r = i.handle(Err(PulserProtocolError::NotText { len: 3 }));
        assert_eq!(r.bytes, b"?1\r\n");
    }

    #[test]
    fn bnc575_echoes_when_told_to() {
        let mut i = instrument(Dialect::Bnc575 { echo: true }, FaultPlan::none());
        assert_eq!(
            text(&mut i, ":PULSE0:MODE BURS"),
            ":PULSE0:MODE BURS\r\nok\r\n"
        );
        assert_eq!(text(&mut i, ":PULSE0:MODE?"), ":PULSE0:MODE?\r\nBURS\r\n");
    }

    #[test]
    fn dg645_is_silent_and_queues_its_errors() {
        let mut i = instrument(DG, FaultPlan::none());
        assert!(i.live(), "a DG645 powers up uninhibited");
        assert_eq!(
            text(&mut i, "*IDN?"),
            "Stanford Research Systems,DG645,s/n000000,r3dcgi-emulator\r\n"
        );
        assert_eq!(text(&mut i, "INHB 1"), "");
        assert!(!i.live());
        assert_eq!(text(&mut i, "INHB?"), "1\r\n");
        assert_eq!(text(&mut i, "LERR?"), "0\r\n");
        assert_eq!(text(&mut i, "BURM 1"), "");
        assert_eq!(text(&mut i, "BURP 1e-4"), "");
        for (bad, code) in [
            ("BURC 0", "10"),
            ("BURP 0", "10"),
            ("BURP 5000", "10"),
            ("DLAY 3,2,1e-3", "12"),
            ("DLAY 2,0,-1e-6", "12"),
            ("TLVL 9", "10"),
            ("FOO 1", "111"),
            ("BURC 1.5", "120"),
        ] {
            assert_eq!(text(&mut i, bad), "", "{bad}");
            assert_eq!(text(&mut i, "LERR?"), format!("{code}\r\n"), "{bad}");
        }
        assert_eq!(text(&mut i, "LERR?"), "0\r\n", "queue drained");
        // A query that fails is silent and queues its error.
        assert_eq!(text(&mut i, "DLAY? 7"), "");
        assert_eq!(text(&mut i, "LERR?"), "10\r\n");
        for _ in 0..(DG645_QUEUE + 5) {
            say(&mut i, "FOO");
        }
        let mut codes = Vec::new();
        loop {
            let c = text(&mut i, "LERR?");
            if c == "0\r\n" {
                break;
            }
            codes.push(c);
        }
        assert_eq!(codes.len(), DG645_QUEUE);
        assert_eq!(codes.last().map(String::as_str), Some("254\r\n"));
        assert_eq!(text(&mut i, "*CLS"), "");
        let r = i.handle(Err(PulserProtocolError::LineTooLong { limit: 256 }));
        assert!(r.bytes.is_empty());
        assert_eq!(text(&mut i, "LERR?"), "117\r\n");
    }

    #[test]
    fn only_a_software_trigger_on_live_outputs_emits() {
        let mut i = instrument(BNC, FaultPlan::none());
        say(&mut i, ":PULSE0:STATE OFF");
        assert_eq!(text(&mut i, "*TRG"), "ok\r\n");
        assert_eq!(lock(&i.shared).pulses, 0, "disarmed");
        arm_bnc(&mut i);
        assert_eq!(text(&mut i, "*TRG"), "ok\r\n");
        assert_eq!(lock(&i.shared).pulses, 7);
        say(&mut i, ":PULSE1:STATE OFF");
        say(&mut i, "*TRG");
        assert_eq!(lock(&i.shared).pulses, 7, "channel off");
        say(&mut i, ":PULSE1:STATE ON");
        say(&mut i, ":PULSE0:TRIG:MODE DIS");
        say(&mut i, "*TRG");
        assert_eq!(lock(&i.shared).pulses, 7, "internal trigger ignores *TRG");
        assert_eq!(lock(&i.shared).triggers, 4);
        assert_eq!(lock(&i.shared).bursts, 1);

        let mut d = instrument(DG, FaultPlan::none());
        say(&mut d, "INHB 1");
        say(&mut d, "*TRG");
        assert_eq!(lock(&d.shared).pulses, 0);
        arm_dg(&mut d);
        assert_eq!(text(&mut d, "*TRG"), "");
        assert_eq!(text(&mut d, "LERR?"), "0\r\n");
        assert_eq!(lock(&d.shared).pulses, 7);
        assert!(lock(&d.shared).armed);
        say(&mut d, "TSRC 1");
        say(&mut d, "*TRG");
        assert_eq!(
            lock(&d.shared).pulses,
            7,
            "external trigger: *TRG is ignored"
        );
    }

    #[test]
    fn bnc575_faults_hit_the_trigger_of_their_pattern() {
        for (fault, check) in [
            ("serial-timeout", "timeout"),
            ("serial-garbled", "garbled"),
            ("serial-partial", "partial"),
            ("pulser-error", "error"),
        ] {
            let mut i = instrument(BNC, plan(&[&format!("{fault}@1")]));
            arm_bnc(&mut i);
            assert_eq!(text(&mut i, "*TRG"), "ok\r\n", "pattern 0 is clean");
            let out = say(&mut i, "*TRG");
            match check {
                "timeout" => assert!(out.is_empty()),
                "garbled" => {
                    assert!(out.ends_with(b"\r\n"));
                    let body = &out[..out.len() - 2];
                    assert!(
                        body.len() >= 4 && body.iter().all(|&b| b >= 0x80),
                        "{out:?}"
                    );
                }
                "partial" => assert_eq!(out, b"o"),
                _ => assert_eq!(out, b"?8\r\n"),
            }
            assert_eq!(
                lock(&i.shared).pulses,
                7,
                "{fault}: no emission for the faulted trigger"
            );
            assert_eq!(text(&mut i, "*TRG"), "ok\r\n", "{fault} is one-shot");
            assert_eq!(lock(&i.shared).pulses, 14);
            assert_eq!(lock(&i.shared).faults.len(), 1);
        }
        let mut i = instrument(BNC, plan(&["serial-disconnect@0"]));
        arm_bnc(&mut i);
        assert!(i.handle(Ok("*TRG".into())).hang_up);
        assert_eq!(lock(&i.shared).pulses, 0);
    }

    #[test]
    fn dg645_faults_hit_the_lerr_after_the_trigger() {
        let mut i = instrument(DG, plan(&["serial-garbled@0"]));
        arm_dg(&mut i);
        assert_eq!(text(&mut i, "*TRG"), "");
        let out = say(&mut i, "LERR?");
        assert!(out.ends_with(b"\r\n") && out[0] >= 0x80, "{out:?}");
        assert_eq!(text(&mut i, "LERR?"), "0\r\n", "only one answer is damaged");
        assert_eq!(lock(&i.shared).pulses, 0);

        let mut i = instrument(DG, plan(&["serial-partial@0"]));
        arm_dg(&mut i);
        say(&mut i, "*TRG");
        assert_eq!(say(&mut i, "LERR?"), b"0");

        let mut i = instrument(DG, plan(&["serial-timeout@0"]));
        arm_dg(&mut i);
        say(&mut i, "*TRG");
        assert!(say(&mut i, "LERR?").is_empty());

        let mut i = instrument(DG, plan(&["pulser-error@0"]));
        arm_dg(&mut i);
        say(&mut i, "*TRG");
        assert_eq!(text(&mut i, "LERR?"), "15\r\n");
        assert_eq!(lock(&i.shared).pulses, 0);

        assert_eq!(
            fault_error(DG, Some(16)),
            InstrumentError::Dg645(Dg645Error::SelfTestFailed)
        );
        assert_eq!(
            fault_error(DG, Some(0)),
            InstrumentError::Dg645(Dg645Error::NotAllowed)
        );
        assert_eq!(
            fault_error(BNC, Some(9)),
            InstrumentError::Bnc575(BncError::OutOfBounds)
        );
    }

    #[test]
    fn damage_never_panics_on_short_replies() {
        assert_eq!(damage(Fault::SerialPartial, 0, b"\r\n"), b"");
        assert_eq!(damage(Fault::SerialPartial, 0, b"x"), b"x");
        assert_eq!(damage(Fault::SerialPartial, 0, b"abcd\r\n"), b"ab");
        assert!(damage(Fault::SerialTimeout, 0, b"ok\r\n").is_empty());
        let g = damage(Fault::SerialGarbled, 3, b"ok\r\n");
        assert!(!g[..g.len() - 2].contains(&b'\n') && !g[..g.len() - 2].contains(&b'\r'));
    }

    #[test]
    fn spawning_needs_a_runtime_and_a_present_adapter() {
        let e = PulserEmulator::spawn(BNC, None, FaultPlan::none()).expect_err("no runtime");
        assert!(e.contains("runtime"), "{e}");
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async {
            let faults = plan(&["serial-disconnect@0"]);
            assert_eq!(
                faults.due(&[Fault::SerialDisconnect], 0),
                Some(Fault::SerialDisconnect)
            );
            let e = PulserEmulator::spawn(BNC, None, faults).expect_err("gone");
            assert!(e.contains("gone"), "{e}");
        });
    }

    #[tokio::test]
    async fn the_pseudo_terminal_speaks_the_dialect() {
        let emu = PulserEmulator::new(DG)
            .with_identity(Identity {
                manufacturer: "Stanford Research Systems".into(),
                model: "DG645".into(),
                serial: "s/n4242".into(),
                firmware: "1.0".into(),
            })
            .start()
            .expect("emulator");
        assert!(emu.path().starts_with("/dev/"), "{}", emu.path());
        assert!(emu.is_running() && emu.is_armed());
        let mut port = emu.selector().open(9600).expect("open pty");
        port.write_all(b"INHB 1\n*IDN?\n").await.expect("write");
        let mut got = Vec::new();
        let mut buf = [0u8; 128];
        while !got.ends_with(b"\r\n") {
            let n = tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf))
                .await
                .expect("answer in time")
                .expect("read");
            assert!(n > 0, "emulator hung up");
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, b"Stanford Research Systems,DG645,s/n4242,1.0\r\n");
        assert!(!emu.is_armed());
        assert_eq!(emu.lines(), 2);
        assert_eq!(emu.identity().serial, "s/n4242");
        emu.shutdown().await;
        // The master is closed: the port reads end of file (or fails) instead of hanging.
        let end = tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf))
            .await
            .expect("hang-up seen in time");
        assert!(matches!(end, Ok(0) | Err(_)), "{end:?}");
    }
}
