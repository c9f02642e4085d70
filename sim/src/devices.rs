//! Simulated DMD, pulser and detector sharing one simulated world.
//!
//! The three devices see the same state the real ones share through light: the DMD's mirrors
//! decide what the scene returns, the pulser decides when light leaves the laser, and the
//! detector records what comes back. Nothing is emitted unless the pulser is armed and fired.

use crate::physics::{ForwardModel, Illumination};
use async_trait::async_trait;
use r3dcgi_drivers::{
    BinSettings, BucketDetector, DetectorError, DeviceInfo, DeviceRole, Dmd, DmdError, DmdFrame,
    Histogram, Pulser, PulserError, PulserSettings, Rig, Setting, TriggerSource,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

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
}

#[derive(Debug)]
struct Acquisition {
    pattern: u64,
    counts: Vec<u64>,
    saturated: bool,
}

/// The shared world of one simulated rig.
#[derive(Debug, Clone)]
pub struct SimWorld {
    inner: Arc<Mutex<World>>,
    timing: SimTiming,
    faults: crate::faults::FaultPlan,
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
            })),
            timing,
            faults: crate::faults::FaultPlan::none(),
        }
    }

    /// The same world with faults for the simulated devices (only
    /// [`Fault::EnginePanic`](crate::faults::Fault::EnginePanic) acts on them; the emulators take
    /// their own plan).
    pub fn with_faults(mut self, faults: crate::faults::FaultPlan) -> Self {
        self.faults = faults;
        self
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

    /// The mirrors are parked: no light is steered onto the scene.
    pub fn mirrors_park(&self) {
        let mut w = self.lock();
        w.parked = true;
        w.shown = None;
    }

    /// The laser emits `pulses` pulses now. Only a pulser whose outputs are enabled calls this;
    /// the returns land in the open detector acquisition, if any.
    pub fn laser_emit(&self, pulses: u32) {
        let mut w = self.lock();
        w.pulses_emitted += u64::from(pulses);
        let seed = w.noise_seed;
        if let (Some(ill), Some(pattern)) =
            (w.shown.clone(), w.acquiring.as_ref().map(|a| a.pattern))
        {
            // Noise of pattern m comes from stream m alone, so every backend that fires the same
            // pulses at the same mirrors records the same counts.
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(pattern);
            let (counts, saturated) = w.model.sample_histogram(&ill, pulses, &mut rng);
            if let Some(a) = w.acquiring.as_mut() {
                for (dst, c) in a.counts.iter_mut().zip(counts) {
                    *dst += u64::from(c);
                }
                a.saturated |= saturated;
            }
        }
    }

    /// The detector starts integrating pattern `pattern` (any open acquisition is discarded).
    pub fn detector_begin(&self, pattern: u64) {
        let mut w = self.lock();
        let n = w.model.bins().bins as usize;
        w.acquiring = Some(Acquisition {
            pattern,
            counts: vec![0; n],
            saturated: false,
        });
    }

    /// The detector closes pattern `pattern` and returns its histogram, clipped at the
    /// saturation limit; `None` when that pattern is not being acquired.
    pub fn detector_end(&self, pattern: u64) -> Option<Histogram> {
        let mut w = self.lock();
        let cap = w.model.scene().detector.saturation_counts_per_bin;
        match w.acquiring.take() {
            Some(a) if a.pattern == pattern => {
                let mut saturated = a.saturated;
                let counts = a
                    .counts
                    .into_iter()
                    .map(|c| {
                        if c >= u64::from(cap) {
                            saturated = true;
                            cap
                        } else {
                            c as u32
                        }
                    })
                    .collect();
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
        DeviceInfo {
            role: DeviceRole::Dmd,
            backend: "sim".into(),
            model: "simulated DLP7000 (1024 x 768, 13.68 um)".into(),
            identity: "sim-dmd-0".into(),
            settings: vec![
                Setting::plain("parked", w.parked),
                Setting::plain("frame_loaded", w.loaded.is_some()),
            ],
        }
    }

    async fn load_frame(&mut self, frame: &DmdFrame) -> Result<(), DmdError> {
        self.world.pause(REALISTIC_FRAME_UPLOAD).await;
        self.world.lock().loaded = Some(frame.clone());
        Ok(())
    }

    async fn show_loaded(&mut self) -> Result<(), DmdError> {
        self.world.pause(REALISTIC_MIRROR_RESET).await;
        let frame = self
            .world
            .lock()
            .loaded
            .clone()
            .ok_or(DmdError::NothingLoaded)?;
        self.world.mirrors_show(&frame);
        Ok(())
    }

    async fn park(&mut self) -> Result<(), DmdError> {
        self.world.mirrors_park();
        Ok(())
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
        let d = &w.model.scene().detector;
        DeviceInfo {
            role: DeviceRole::Detector,
            backend: "sim".into(),
            model: "simulated time-resolved bucket detector".into(),
            identity: "sim-tbd-0".into(),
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
        let model = ForwardModel::new(&scene, projection, &cells, bins).expect("model");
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
