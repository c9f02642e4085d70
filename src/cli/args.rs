//! Flags and values shared by several commands: the layout flags and the value enums.

use clap::{Args, ValueEnum};
use r3dcgi::imaging::layout::{LayoutSpec, DEFAULT_CARTESIAN_RADIUS_MM};
use r3dcgi::imaging::patterns::PatternFamily;
use r3dcgi::imaging::recon::Method;
use r3dcgi::run;

/// `--layout`: which sampling layout family.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum LayoutKind {
    Retina,
    Cartesian,
}

/// `--method`: the reconstruction method.
#[derive(Clone, Copy, ValueEnum)]
pub enum MethodArg {
    Gi,
    Dgi,
    Cgls,
    Tv,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Gi => Method::Gi,
            MethodArg::Dgi => Method::Dgi,
            MethodArg::Cgls => Method::Cgls,
            MethodArg::Tv => Method::Tv,
        }
    }
}

/// `--cgls-stop`: how `cgls` ends its iteration.
#[derive(Clone, Copy, ValueEnum)]
pub enum CglsStopArg {
    Discrepancy,
    Converged,
}

impl From<CglsStopArg> for run::CglsStop {
    fn from(s: CglsStopArg) -> Self {
        match s {
            CglsStopArg::Discrepancy => run::CglsStop::Discrepancy,
            CglsStopArg::Converged => run::CglsStop::Converged,
        }
    }
}

/// `--backend`: which devices a run is measured through.
#[derive(Clone, Copy, ValueEnum)]
pub enum BackendArg {
    Sim,
    Emulated,
}

/// `--sim-timing`: how fast the simulated devices answer.
#[derive(Clone, Copy, ValueEnum)]
pub enum TimingArg {
    Fast,
    Realistic,
}

/// `--patterns`: which patterns the DMD projects.
#[derive(Clone, Copy, ValueEnum)]
pub enum PatternsArg {
    Bernoulli,
    Complementary,
    Hadamard,
}

impl From<PatternsArg> for PatternFamily {
    fn from(p: PatternsArg) -> Self {
        match p {
            PatternsArg::Bernoulli => PatternFamily::Bernoulli,
            PatternsArg::Complementary => PatternFamily::Complementary,
            PatternsArg::Hadamard => PatternFamily::Hadamard,
        }
    }
}

/// The layout flags every command that builds a layout takes.
#[derive(Args, Clone)]
pub struct LayoutArgs {
    /// Layout family.
    #[arg(long, value_enum, default_value = "retina")]
    pub layout: LayoutKind,
    /// Rings P (retina).
    #[arg(long)]
    pub rings: Option<u32>,
    /// Sectors Q per ring (retina).
    #[arg(long)]
    pub sectors: Option<u32>,
    /// Fovea radius r0 in mm (retina).
    #[arg(long)]
    pub fovea_radius_mm: Option<f64>,
    /// Field radius in mm (retina: outer edge of the last ring; cartesian: half the grid side).
    #[arg(long)]
    pub max_radius_mm: Option<f64>,
    /// Fovea cell pitch in mm (retina; default 0.5).
    #[arg(long)]
    pub fovea_pitch_mm: Option<f64>,
    /// Projection magnification, target-plane mm per DMD mirror (default: fit the field).
    #[arg(long)]
    pub mm_per_mirror: Option<f64>,
    /// Columns (cartesian).
    #[arg(long)]
    pub cols: Option<u32>,
    /// Rows (cartesian).
    #[arg(long)]
    pub rows: Option<u32>,
    /// Snap cell boundaries to groups of 4 mirror rows, so patterns load with the D4100's
    /// LOAD4 (a quarter of the USB bytes); default: on when every cell keeps a mirror.
    #[arg(long)]
    pub snap_rows_to_4: Option<bool>,
}

impl LayoutArgs {
    /// The spec, with defaults filled in until three of the four retina parameters are known
    /// (sectors 40, then rings 8, then the field radius `default_radius`).
    pub fn spec(&self, default_radius: f64) -> anyhow::Result<LayoutSpec> {
        match self.layout {
            LayoutKind::Retina => {
                if self.cols.is_some() || self.rows.is_some() {
                    anyhow::bail!("--cols/--rows belong to --layout cartesian");
                }
                let mut rings = self.rings;
                let mut sectors = self.sectors;
                let mut r_max = self.max_radius_mm;
                let count = |r: &Option<u32>, s: &Option<u32>, m: &Option<f64>| {
                    usize::from(r.is_some())
                        + usize::from(s.is_some())
                        + usize::from(self.fovea_radius_mm.is_some())
                        + usize::from(m.is_some())
                };
                if count(&rings, &sectors, &r_max) < 3 && sectors.is_none() {
                    sectors = Some(40);
                }
                if count(&rings, &sectors, &r_max) < 3 && rings.is_none() {
                    rings = Some(8);
                }
                if count(&rings, &sectors, &r_max) < 3 && r_max.is_none() {
                    r_max = Some(default_radius);
                }
                Ok(LayoutSpec::Retina {
                    rings,
                    sectors,
                    fovea_radius_mm: self.fovea_radius_mm,
                    max_radius_mm: r_max,
                    fovea_pitch_mm: self.fovea_pitch_mm,
                    mm_per_mirror: self.mm_per_mirror,
                    snap_rows_to_4: self.snap_rows_to_4,
                })
            }
            LayoutKind::Cartesian => {
                if self.rings.is_some()
                    || self.sectors.is_some()
                    || self.fovea_radius_mm.is_some()
                    || self.fovea_pitch_mm.is_some()
                {
                    anyhow::bail!("--rings/--sectors/--fovea-radius-mm/--fovea-pitch-mm belong to --layout retina");
                }
                Ok(LayoutSpec::Cartesian {
                    cols: self.cols.unwrap_or(64),
                    rows: self.rows.unwrap_or(64),
                    max_radius_mm: Some(self.max_radius_mm.unwrap_or(default_radius)),
                    mm_per_mirror: self.mm_per_mirror,
                    snap_rows_to_4: self.snap_rows_to_4,
                })
            }
        }
    }
}

/// Field radius a built-in scene is meant for (the paper's four targets need 40 mm).
pub fn default_radius(scene: &str) -> f64 {
    if scene == "paper" {
        40.0
    } else {
        DEFAULT_CARTESIAN_RADIUS_MM
    }
}
