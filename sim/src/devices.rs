//! Simulated DMD, pulser and detector sharing one simulated world.
//!
//! The three devices see the same state the real ones share through light: the DMD's mirrors
//! decide what the scene returns, the pulser decides when light leaves the laser, and the
//! detector records what comes back. Nothing is emitted unless the pulser is armed and fired.

use crate::physics::{ForwardModel, Illumination};
use async_trait::async_trait;
use r3dcgi_drivers::{
    BinSettings, BucketDetector, DetectorError, DeviceInfo, DeviceRole, Dmd, DmdError, DmdFrame,
    EmissionStatus, Histogram, PatternSequenceCapability, Pulser, PulserError, PulserSettings, Rig,
    SequenceKey, Setting, TriggerSource,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

/// Writes pattern `m`'s cells, bit-packed (bit `c % 64` of word `c / 64`), into the slice given.
pub type PatternGenerator = Arc<dyn Fn(u64, &mut [u64]) + Send + Sync>;

/// A run's pattern sequence held by the simulated DMD itself, as a DLP controller holds a
/// pre-stored sequence: each mirror reset shows the next pattern, and parking rewinds to the
/// first. The engine then need not draw and upload a 1024 x 768 frame per pattern only for the
/// simulation to read the cells back out of it.
///
/// The key names the sequence (family, seed, cells); the simulated DMD offers it through the
/// typed [`Dmd::pattern_sequence`] capability, and an engine uses the sequence only when that
/// key is the one its own plan would produce, uploading frames otherwise.
#[derive(Clone)]
pub struct PatternSequence {
    key: SequenceKey,
    cells: usize,
    generate: PatternGenerator,
}

impl std::fmt::Debug for PatternSequence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PatternSequence")
            .field("key", &self.key)
            .field("cells", &self.cells)
            .finish_non_exhaustive()
    }
}

impl PatternSequence {
    /// The sequence `key` over `cells` cells, pattern `m` written by `generate`.
    pub fn new(key: SequenceKey, cells: usize, generate: PatternGenerator) -> Self {
        Self {
            key,
            cells,
            generate,
        }
    }

    /// Which sequence this is.
    pub fn key(&self) -> &SequenceKey {
        &self.key
    }

    /// Cells per pattern.
    pub fn cells(&self) -> usize {
        self.cells
    }
}

/// Errors of setting up a simulated world.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WorldError {
    /// A pattern sequence whose patterns do not cover the cells the physics was built for.
    #[error("the pattern sequence has {sequence} cells, the forward model {model}")]
    SequenceCells {
        /// Cells of the sequence.
        sequence: usize,
        /// Cells of the forward model.
        model: usize,
    },
}

impl WorldError {
    /// Machine-readable class.
    pub fn kind(&self) -> &'static str {
        match self {
            WorldError::SequenceCells { .. } => "sequence-cells",
        }
    }
}

/// Whether simulated devices take the time real ones take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimTiming {
    /// As fast as the CPU allows (tests, batch simulation).
    #[default]
    Fast,
    /// Upload, mirror reset, pulse bursts and read-out take their hardware durations.
    Realistic,
}

/// Time one frame takes over the D4100's USB 2.0 link (about 98 kB of bulk data plus a few dozen
/// control transfers), used with realistic timing.
pub const REALISTIC_FRAME_UPLOAD: Duration = Duration::from_millis(5);
/// Global mirror reset of the DLP7000.
pub const REALISTIC_MIRROR_RESET: Duration = Duration::from_micros(45);
/// Histogram read-out of a detector.
pub const REALISTIC_READOUT: Duration = Duration::from_micros(500);

#[derive(Debug)]
struct World {
    model: ForwardModel,
    loaded: Option<DmdFrame>,
    shown: Option<Illumination>,
    parked: bool,
    armed: bool,
    settings: Option<PulserSettings>,
    acquiring: Option<Acquisition>,
    noise_seed: u64,
    pulses_emitted: u64,
    /// Bursts fired so far: the pattern index of the simulated devices' injected faults.
    bursts: u64,
    sequence: Option<PatternSequence>,
    /// The sequence pattern the next mirror reset shows.
    cursor: u64,
    /// A frame was uploaded since the last park: mirror resets show it, not the sequence.
    frame_mode: bool,
    /// Reused for the sequence's patterns, so a reset allocates nothing.
    bits: Vec<u64>,
    /// The counts buffer of the last acquisition read, reused by the next one.
    spare_counts: Vec<u64>,
}

#[derive(Debug)]
struct Acquisition {
    pattern: u64,
    /// Unclipped sums of the bursts; the limit applies when the histogram is read.
    counts: Vec<u64>,
}

/// Something wired to the laser trigger: called at the start of every burst, before its
/// returns are counted (e.g. the D4100's external-reset input, GPIO_A0).
pub type BurstHook = Arc<dyn Fn() + Send + Sync>;

/// The hooks of one world, shared by its clones.
#[derive(Clone, Default)]
struct BurstHooks(Arc<Mutex<Vec<BurstHook>>>);

impl std::fmt::Debug for BurstHooks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.lock().map_or(0, |h| h.len());
        write!(f, "BurstHooks({n})")
    }
}

/// The shared world of one simulated rig.
#[derive(Debug, Clone)]
pub struct SimWorld {
    inner: Arc<Mutex<World>>,
    timing: SimTiming,
    faults: crate::faults::FaultPlan,
    burst_hooks: BurstHooks,
}

impl SimWorld {
    /// A world for `model`; detector noise for pattern `m` comes from stream `m` of `noise_seed`,
    /// so a pattern's counts do not depend on what ran before it.
    pub fn new(model: ForwardModel, noise_seed: u64, timing: SimTiming) -> Self {
        Self {
            inner: Arc::new(Mutex::new(World {
                model,
                loaded: None,
                shown: None,
                parked: true,
                armed: false,
                settings: None,
                acquiring: None,
                noise_seed,
                pulses_emitted: 0,
                bursts: 0,
                sequence: None,
                cursor: 0,
                frame_mode: false,
                bits: Vec::new(),
                spare_counts: Vec::new(),
            })),
            timing,
            faults: crate::faults::FaultPlan::none(),
            burst_hooks: BurstHooks::default(),
        }
    }

    /// Wires `hook` to the laser trigger: it runs at the start of every burst, before the
    /// burst's returns are counted, so a DMD whose mirror reset is triggered by the same
    /// edge shows its new pattern to the whole burst.
    pub fn on_burst_start(&self, hook: BurstHook) {
        self.burst_hooks
            .0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(hook);
    }

    /// The same world with faults for the simulated devices (those for which
    /// [`Fault::acts_on_simulated_devices`](crate::faults::Fault::acts_on_simulated_devices)
    /// holds; the emulators take their own plan).
    pub fn with_faults(mut self, faults: crate::faults::FaultPlan) -> Self {
        self.faults = faults;
        self
    }

    /// The same world with the run's pattern sequence stored in its simulated DMD (see
    /// [`PatternSequence`]); refused when the sequence's cells are not the model's.
    pub fn with_pattern_sequence(self, sequence: PatternSequence) -> Result<Self, WorldError> {
        {
            let mut w = self.lock();
            let model = w.model.cell_count();
            if sequence.cells != model {
                return Err(WorldError::SequenceCells {
                    sequence: sequence.cells,
                    model,
                });
            }
            w.bits = vec![0; model.div_ceil(64)];
            w.sequence = Some(sequence);
            w.cursor = 0;
        }
        Ok(self)
    }

    /// Whether `fault` is due now, counting patterns as the bursts fired so far.
    fn injected(&self, fault: crate::faults::Fault) -> bool {
        let bursts = self.lock().bursts;
        self.faults.due(&[fault], bursts).is_some()
    }

    fn lock(&self) -> MutexGuard<'_, World> {
        // A panic while holding the lock leaves plain data behind; carry on with it.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A rig whose three devices share this world.
    pub fn rig(&self) -> Rig {
        Rig {
            dmd: Box::new(SimDmd {
                world: self.clone(),
            }),
            pulser: Box::new(SimPulser {
                world: self.clone(),
            }),
            detector: Box::new(SimDetector {
                world: self.clone(),
            }),
        }
    }

    /// Total laser pulses emitted so far (for safety tests: nothing is emitted while disarmed).
    pub fn pulses_emitted(&self) -> u64 {
        self.lock().pulses_emitted
    }

    /// Whether the simulated laser could emit now.
    pub fn is_armed(&self) -> bool {
        self.lock().armed
    }

    /// Whether the simulated mirrors are parked.
    pub fn is_parked(&self) -> bool {
        self.lock().parked
    }

    /// The time axis the world's physics was built for.
    pub fn bins(&self) -> BinSettings {
        self.lock().model.bins()
    }

    /// The mirrors now show `frame`: called at each mirror reset by whichever DMD drives this
    /// world (the simulated one, or the byte-level emulator whose mirror memory this is).
    pub fn mirrors_show(&self, frame: &DmdFrame) {
        let mut w = self.lock();
        let ill = w.model.illuminate_frame(frame);
        w.shown = Some(ill);
        w.parked = false;
    }

    /// The mirrors are parked: no light is steered onto the scene. A stored pattern sequence
    /// rewinds to its first pattern.
    pub fn mirrors_park(&self) {
        let mut w = self.lock();
        w.parked = true;
        w.shown = None;
        w.cursor = 0;
        w.frame_mode = false;
    }

    /// A mirror reset of the simulated DMD: the next pattern of the stored sequence, unless a
    /// frame was uploaded since the last park.
    fn dmd_reset(&self) -> Result<(), DmdError> {
        let mut guard = self.lock();
        let w = &mut *guard;
        let ill = match (&w.sequence, w.frame_mode) {
            (Some(seq), false) => {
                (seq.generate)(w.cursor, &mut w.bits);
                w.cursor += 1;
                w.model.illuminate_cells(&w.bits)
            }
            _ => {
                let frame = w.loaded.as_ref().ok_or(DmdError::NothingLoaded)?;
                w.model.illuminate_frame(frame)
            }
        };
        w.shown = Some(ill);
        w.parked = false;
        Ok(())
    }

    /// The laser emits `pulses` pulses now. Only a pulser whose outputs are enabled calls this;
    /// the returns land in the open detector acquisition, if any.
    pub fn laser_emit(&self, pulses: u32) {
        // The trigger edge comes first; the hooks may call back into the world (a mirror
        // reset shows a new frame), so they run without the world's lock held.
        let hooks: Vec<BurstHook> = self
            .burst_hooks
            .0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        for hook in &hooks {
            hook();
        }
        let mut guard = self.lock();
        let w = &mut *guard;
        w.pulses_emitted += u64::from(pulses);
        w.bursts += 1;
        if let (Some(ill), Some(a)) = (&w.shown, w.acquiring.as_mut()) {
            // Noise of pattern m comes from stream m alone, so every backend that fires the same
            // pulses at the same mirrors records the same counts.
            let mut rng = ChaCha8Rng::seed_from_u64(w.noise_seed);
            rng.set_stream(a.pattern);
            w.model
                .sample_histogram_into(ill, pulses, &mut rng, &mut a.counts);
        }
    }

    /// The open pattern `pattern` integrates `sync_periods` pulse periods with the laser off:
    /// background counts only (dark + ambient), drawn from the same noise stream a bright frame
    /// of that pattern would use. `false` when that pattern is not being acquired.
    pub fn detector_dark(&self, pattern: u64, sync_periods: u32) -> bool {
        let mut guard = self.lock();
        let w = &mut *guard;
        let dark = w.model.illuminate_cells(&[]);
        match w.acquiring.as_mut() {
            Some(a) if a.pattern == pattern => {
                let mut rng = ChaCha8Rng::seed_from_u64(w.noise_seed);
                rng.set_stream(a.pattern);
                w.model
                    .sample_histogram_into(&dark, sync_periods, &mut rng, &mut a.counts);
                true
            }
            _ => false,
        }
    }

    /// The detector starts integrating pattern `pattern` (any open acquisition is discarded).
    pub fn detector_begin(&self, pattern: u64) {
        let mut w = self.lock();
        let n = w.model.bins().bins as usize;
        let mut counts = std::mem::take(&mut w.spare_counts);
        counts.clear();
        counts.resize(n, 0);
        w.acquiring = Some(Acquisition { pattern, counts });
    }

    /// The detector closes pattern `pattern` and returns its histogram, clipped at the
    /// saturation limit; `None` when that pattern is not being acquired.
    pub fn detector_end(&self, pattern: u64) -> Option<Histogram> {
        let mut w = self.lock();
        let cap = w.model.instrument().detector.saturation_counts_per_bin;
        match w.acquiring.take() {
            Some(a) if a.pattern == pattern => {
                let (counts, saturated) = crate::physics::clip_at_saturation(&a.counts, cap);
                w.spare_counts = a.counts;
                Some(Histogram {
                    pattern,
                    counts,
                    saturated,
                })
            }
            other => {
                w.acquiring = other;
                None
            }
        }
    }

    async fn pause(&self, d: Duration) {
        if self.timing == SimTiming::Realistic {
            tokio::time::sleep(d).await;
        }
    }
}

/// The simulated DMD.
#[derive(Debug)]
pub struct SimDmd {
    world: SimWorld,
}

#[async_trait]
impl Dmd for SimDmd {
    fn describe(&self) -> DeviceInfo {
        let w = self.world.lock();
        let settings = vec![
            Setting::plain("parked", w.parked),
            Setting::plain("frame_loaded", w.loaded.is_some()),
        ];
        DeviceInfo {
            role: DeviceRole::Dmd,
            backend: "sim".into(),
            model: "simulated DLP7000 (1024 x 768, 13.68 um)".into(),
            identity: "sim-dmd-0".into(),
            settings,
        }
    }

    async fn load_frame(&mut self, frame: &DmdFrame) -> Result<(), DmdError> {
        self.world.pause(REALISTIC_FRAME_UPLOAD).await;
        let mut w = self.world.lock();
        w.loaded = Some(frame.clone());
        w.frame_mode = true;
        Ok(())
    }

    async fn show_loaded(&mut self) -> Result<(), DmdError> {
        self.world.pause(REALISTIC_MIRROR_RESET).await;
        self.world.dmd_reset()
    }

    async fn park(&mut self) -> Result<(), DmdError> {
        if self.world.injected(crate::faults::Fault::ParkTimeout) {
            return Err(DmdError::Timeout {
                operation: "park".into(),
            });
        }
        self.world.mirrors_park();
        Ok(())
    }

    fn pattern_sequence(&self) -> Option<PatternSequenceCapability> {
        self.world
            .lock()
            .sequence
            .as_ref()
            .map(|seq| PatternSequenceCapability {
                key: seq.key.clone(),
            })
    }
}

/// The simulated pulse generator and laser.
#[derive(Debug)]
pub struct SimPulser {
    world: SimWorld,
}

#[async_trait]
impl Pulser for SimPulser {
    fn describe(&self) -> DeviceInfo {
        let w = self.world.lock();
        let mut settings = vec![Setting::plain("armed", w.armed)];
        if let Some(s) = w.settings {
            settings.push(Setting::with_unit("period", s.period_s, "s"));
            settings.push(Setting::plain("pulses_per_trigger", s.pulses_per_trigger));
            settings.push(Setting::plain(
                "trigger",
                format!("{:?}", s.trigger).to_lowercase(),
            ));
            settings.push(Setting::with_unit("width", s.width_s, "s"));
            settings.push(Setting::with_unit("delay", s.delay_s, "s"));
        }
        DeviceInfo {
            role: DeviceRole::Pulser,
            backend: "sim".into(),
            model: "simulated pulse generator and 1550 nm pulsed laser".into(),
            identity: "sim-pulser-0".into(),
            settings,
        }
    }

    async fn configure(&mut self, settings: &PulserSettings) -> Result<(), PulserError> {
        settings.validate()?;
        if settings.trigger != TriggerSource::Software {
            return Err(PulserError::InvalidSetting {
                setting: "trigger".into(),
                message: "the simulated pulser fires on software triggers only".into(),
            });
        }
        let mut w = self.world.lock();
        if w.armed {
            return Err(PulserError::InvalidSetting {
                setting: "armed".into(),
                message: "disarm before changing settings".into(),
            });
        }
        w.settings = Some(*settings);
        Ok(())
    }

    async fn arm(&mut self) -> Result<(), PulserError> {
        let mut w = self.world.lock();
        if w.settings.is_none() {
            return Err(PulserError::InvalidSetting {
                setting: "period_s".into(),
                message: "configure the pulser before arming it".into(),
            });
        }
        w.armed = true;
        Ok(())
    }

    async fn disarm(&mut self) -> Result<(), PulserError> {
        if self.world.injected(crate::faults::Fault::DisarmTimeout) {
            return Err(PulserError::Timeout {
                operation: "disarm".into(),
            });
        }
        self.world.lock().armed = false;
        Ok(())
    }

    async fn fire(&mut self) -> Result<(), PulserError> {
        let settings = {
            let w = self.world.lock();
            if !w.armed {
                return Err(PulserError::NotArmed);
            }
            w.settings.ok_or(PulserError::NotArmed)?
        };
        self.world.laser_emit(settings.pulses_per_trigger);
        self.world
            .pause(Duration::from_secs_f64(
                settings.period_s * f64::from(settings.pulses_per_trigger),
            ))
            .await;
        Ok(())
    }

    fn is_armed(&self) -> bool {
        self.world.lock().armed
    }

    async fn emission_status(&mut self) -> Result<EmissionStatus, PulserError> {
        // The simulated pulser only fires on software triggers, so being armed is not enough to
        // emit: it never emits without a further `fire`.
        let w = self.world.lock();
        Ok(EmissionStatus {
            can_emit: false,
            reason: if w.armed {
                "armed on the software trigger: emits only when fired".into()
            } else {
                "disarmed".into()
            },
            report: vec![
                ("armed".into(), w.armed.to_string()),
                ("trigger".into(), "software".into()),
            ],
        })
    }
}

/// The simulated time-resolved bucket detector.
#[derive(Debug)]
pub struct SimDetector {
    world: SimWorld,
}

#[async_trait]
impl BucketDetector for SimDetector {
    fn describe(&self) -> DeviceInfo {
        let w = self.world.lock();
        let b = w.model.bins();
        let d = &w.model.instrument().detector;
        DeviceInfo {
            role: DeviceRole::Detector,
            backend: "sim".into(),
            model: "simulated time-resolved bucket detector".into(),
            identity: "sim-detector-0".into(),
            settings: vec![
                Setting::with_unit("bin_width", b.bin_width_s, "s"),
                Setting::plain("bins", b.bins),
                Setting::with_unit("offset", b.offset_s, "s"),
                Setting::plain("efficiency", d.efficiency),
                Setting::with_unit("dark_count_rate", d.dark_count_rate_hz, "Hz"),
                Setting::with_unit("ambient_rate", d.ambient_rate_hz, "Hz"),
                Setting::with_unit("jitter_sigma", d.jitter_sigma_ps * 1e-12, "s"),
                Setting::plain("saturation_counts_per_bin", d.saturation_counts_per_bin),
            ],
        }
    }

    async fn configure(&mut self, bins: &BinSettings) -> Result<(), DetectorError> {
        if self.world.injected(crate::faults::Fault::ConfigureTimeout) {
            return Err(DetectorError::Timeout {
                operation: "configure".into(),
            });
        }
        bins.validate()?;
        let w = self.world.lock();
        // The physics was precomputed for one time axis; a different one would silently
        // mismatch, so it is refused.
        if *bins != w.model.bins() {
            return Err(DetectorError::InvalidSetting {
                setting: "bins".into(),
                message: format!(
                    "the simulated detector was built for {:?}, not {:?}",
                    w.model.bins(),
                    bins
                ),
            });
        }
        Ok(())
    }

    async fn begin_pattern(&mut self, pattern: u64) -> Result<(), DetectorError> {
        self.world.detector_begin(pattern);
        Ok(())
    }

    async fn end_pattern(&mut self, pattern: u64) -> Result<Histogram, DetectorError> {
        if self
            .world
            .faults
            .due(&[crate::faults::Fault::EnginePanic], pattern)
            .is_some()
        {
            panic!("injected fault engine-panic at pattern {pattern}");
        }
        self.world.pause(REALISTIC_READOUT).await;
        self.world
            .detector_end(pattern)
            .ok_or(DetectorError::NotAcquiring { pattern })
    }

    async fn integrate_dark(
        &mut self,
        pattern: u64,
        sync_periods: u32,
        period_s: f64,
    ) -> Result<(), DetectorError> {
        if !self.world.detector_dark(pattern, sync_periods) {
            return Err(DetectorError::NotAcquiring { pattern });
        }
        self.world
            .pause(Duration::from_secs_f64(
                (period_s * f64::from(sync_periods)).clamp(0.0, 3600.0),
            ))
            .await;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Scene;
    use r3dcgi_drivers::{MirrorSet, Projection};

    fn world() -> (SimWorld, Vec<MirrorSet>) {
        let scene = Scene::builtin("pentagram").expect("scene");
        let projection = Projection::fit_field(25.0);
        // Two cells: the central 40 x 40 mirrors (on the star) and a corner block (background).
        let mut centre = MirrorSet::new();
        let mut corner = MirrorSet::new();
        for r in 364..404u16 {
            for c in 492..532u16 {
                centre.push_mirror(r, c);
            }
        }
        for r in 10..20u16 {
            for c in 10..20u16 {
                corner.push_mirror(r, c);
            }
        }
        let cells = vec![centre, corner];
        let bins = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let model = ForwardModel::new(&scene, &Default::default(), projection, &cells, bins)
            .expect("model");
        (SimWorld::new(model, 7, SimTiming::Fast), cells)
    }

    fn settings() -> PulserSettings {
        PulserSettings {
            period_s: 1e-4,
            pulses_per_trigger: 10,
            trigger: TriggerSource::Software,
            width_s: 1e-8,
            delay_s: 0.0,
        }
    }

    #[tokio::test]
    async fn nothing_is_emitted_unless_armed() {
        let (world, cells) = world();
        let mut rig = world.rig();
        let mut frame = DmdFrame::dark();
        frame.light_set(&cells[0]);
        rig.dmd.load_frame(&frame).await.expect("load");
        rig.dmd.show_loaded().await.expect("show");
        rig.detector.begin_pattern(0).await.expect("begin");
        assert!(matches!(
            rig.pulser.fire().await,
            Err(PulserError::NotArmed)
        ));
        assert_eq!(world.pulses_emitted(), 0);
        rig.pulser.configure(&settings()).await.expect("configure");
        rig.pulser.arm().await.expect("arm");
        assert!(
            rig.pulser.configure(&settings()).await.is_err(),
            "settings change while armed"
        );
        rig.pulser.fire().await.expect("fire");
        assert_eq!(world.pulses_emitted(), 10);
        let h = rig.detector.end_pattern(0).await.expect("histogram");
        assert!(h.counts.iter().map(|&c| u64::from(c)).sum::<u64>() > 0);
        let report = rig.make_safe().await;
        assert!(report.laser_disarmed && report.dmd_parked && report.errors.is_empty());
        assert!(!world.is_armed() && world.is_parked());
        // Make-safe is idempotent.
        assert!(rig.make_safe().await.laser_disarmed);
        assert!(matches!(
            rig.pulser.fire().await,
            Err(PulserError::NotArmed)
        ));
    }

    #[tokio::test]
    async fn light_follows_the_mirrors() {
        let (world, cells) = world();
        let mut rig = world.rig();
        rig.pulser.configure(&settings()).await.expect("configure");
        rig.pulser.arm().await.expect("arm");
        let mut total = Vec::new();
        for (m, lit) in [None, Some(1), Some(0)].into_iter().enumerate() {
            let mut frame = DmdFrame::dark();
            if let Some(c) = lit {
                frame.light_set(&cells[c]);
            }
            rig.dmd.load_frame(&frame).await.expect("load");
            rig.dmd.show_loaded().await.expect("show");
            rig.detector.begin_pattern(m as u64).await.expect("begin");
            rig.pulser.fire().await.expect("fire");
            let h = rig.detector.end_pattern(m as u64).await.expect("end");
            total.push(h.counts.iter().map(|&c| u64::from(c)).sum::<u64>());
        }
        // Dark frame and background cell: background counts only; the star's cell returns light.
        assert!(total[0] < 5 && total[1] < 5, "{total:?}");
        assert!(total[2] > 100, "{total:?}");
        // A histogram asked for the wrong pattern is refused, not made up.
        rig.detector.begin_pattern(9).await.expect("begin");
        assert!(matches!(
            rig.detector.end_pattern(8).await,
            Err(DetectorError::NotAcquiring { pattern: 8 })
        ));
    }

    /// Pattern m of the test sequence: cell 0 lit on even m, cell 1 on every third.
    fn test_sequence(cells: usize) -> PatternSequence {
        PatternSequence::new(
            SequenceKey {
                family: "test".into(),
                seed: 0,
                cells,
            },
            cells,
            Arc::new(|m: u64, out: &mut [u64]| {
                out.fill(0);
                if m.is_multiple_of(2) {
                    out[0] |= 1;
                }
                if m.is_multiple_of(3) {
                    out[0] |= 2;
                }
            }),
        )
    }

    #[tokio::test]
    async fn a_stored_sequence_shows_what_its_frames_would() {
        let (world, cells) = world();
        assert_eq!(
            world
                .clone()
                .with_pattern_sequence(test_sequence(3))
                .expect_err("three cells for a two-cell model")
                .kind(),
            "sequence-cells"
        );
        let world = world
            .with_pattern_sequence(test_sequence(2))
            .expect("sequence");
        let mut rig = world.rig();
        let held = rig.dmd.pattern_sequence().map(|c| c.key);
        assert_eq!(held, Some(test_sequence(2).key().clone()));
        assert_eq!(held.map(|k| k.seed), Some(0));
        let frame_of = |m: u64| {
            let mut bits = [0u64];
            (test_sequence(2).generate)(m, &mut bits);
            let mut f = DmdFrame::dark();
            for (c, set) in cells.iter().enumerate() {
                if bits[0] >> c & 1 == 1 {
                    f.light_set(set);
                }
            }
            f
        };
        let shown = |w: &SimWorld| w.lock().shown.clone();
        // Two passes: parking rewinds to the first pattern.
        for _ in 0..2 {
            for m in 0..6u64 {
                rig.dmd.show_loaded().await.expect("show");
                let want = world.lock().model.illuminate_frame(&frame_of(m));
                assert_eq!(shown(&world), Some(want), "pattern {m}");
            }
            rig.dmd.park().await.expect("park");
            assert!(world.is_parked());
        }
        // An uploaded frame wins over the sequence until the next park.
        rig.dmd.load_frame(&frame_of(1)).await.expect("load");
        for _ in 0..2 {
            rig.dmd.show_loaded().await.expect("show");
            let want = world.lock().model.illuminate_frame(&frame_of(1));
            assert_eq!(shown(&world), Some(want));
        }
        rig.dmd.park().await.expect("park");
        rig.dmd.show_loaded().await.expect("show");
        let want = world.lock().model.illuminate_frame(&frame_of(0));
        assert_eq!(shown(&world), Some(want));
        // Without a sequence, nothing to show is still an error.
        let (plain, _) = super::tests::world();
        assert!(matches!(
            plain.rig().dmd.show_loaded().await,
            Err(DmdError::NothingLoaded)
        ));
    }

    #[tokio::test]
    async fn a_histogram_clips_when_read() {
        let scene = Scene::builtin("pentagram").expect("scene");
        let mut instrument = r3dcgi_instrument::Instrument::default();
        instrument.detector.saturation_counts_per_bin = 3;
        let (_, cells) = world();
        let bins = BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        };
        let model = ForwardModel::new(
            &scene,
            &instrument,
            Projection::fit_field(25.0),
            &cells,
            bins,
        )
        .expect("model");
        let world = SimWorld::new(model, 7, SimTiming::Fast);
        let mut frame = DmdFrame::dark();
        frame.light_set(&cells[0]);
        world.mirrors_show(&frame);
        world.detector_begin(4);
        world.laser_emit(100);
        let h = world.detector_end(4).expect("histogram");
        assert!(h.saturated);
        assert_eq!(h.counts.iter().copied().max(), Some(3));
        assert_eq!(h.counts.len(), 1024);
        // The buffer is reused: the next pattern starts from zero.
        world.mirrors_park();
        world.detector_begin(5);
        let dark = world.detector_end(5).expect("histogram");
        assert!(dark.counts.iter().all(|&c| c == 0) && !dark.saturated);
    }

    #[tokio::test]
    async fn a_partly_lit_cell_is_simulated_mirror_by_mirror() {
        let (world, cells) = world();
        let mut dmd = SimDmd {
            world: world.clone(),
        };
        let mut half = DmdFrame::dark();
        for (i, (r, c)) in cells[0].mirrors().enumerate() {
            if i % 2 == 0 {
                half.set(r, c, true);
            }
        }
        let mut full = DmdFrame::dark();
        full.light_set(&cells[0]);
        let (a, b) = {
            let w = world.lock();
            (
                w.model.illuminate_frame(&half).per_target[0],
                w.model.illuminate_frame(&full).per_target[0],
            )
        };
        assert!(a > 0.4 * b && a < 0.6 * b, "half {a} vs full {b}");
        dmd.load_frame(&half).await.expect("load");
        assert!(matches!(
            SimDmd {
                world: world.clone()
            }
            .show_loaded()
            .await,
            Ok(())
        ));
    }
}
