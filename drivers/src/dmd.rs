//! The digital micromirror device and the projection that maps its mirrors onto the target plane.

use crate::describe::DeviceInfo;
use crate::error::ErrorKind;
use async_trait::async_trait;
use r3dcgi_firmware_protocols::{DmdFrame, DMD_COLS, DMD_ROWS};
use serde::{Deserialize, Serialize};

/// Mirror pitch of the DLP7000.
pub const MIRROR_PITCH_UM: f64 = 13.68;

/// Errors of a DMD backend.
#[derive(Debug, Clone, thiserror::Error)]
pub enum DmdError {
    /// The DMD is not reachable.
    #[error("DMD disconnected: {0}")]
    Disconnected(String),
    /// A transfer or a mirror reset did not complete in time.
    #[error("DMD timed out during {operation}")]
    Timeout {
        /// What was under way.
        operation: String,
    },
    /// The controller reported a fault or an unexpected register value.
    #[error("DMD device error: {0}")]
    Device(String),
    /// A switch to the loaded frame was asked before any frame was loaded.
    #[error("DMD has no loaded frame to show")]
    NothingLoaded,
}

impl DmdError {
    /// The class of the failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            DmdError::Disconnected(_) => ErrorKind::Disconnected,
            DmdError::Timeout { .. } => ErrorKind::Timeout,
            DmdError::Device(_) => ErrorKind::Device,
            DmdError::NothingLoaded => ErrorKind::State,
        }
    }
}

/// Which pattern sequence a DMD holds: the family's name, the seed and the cells per pattern.
/// Two sequences with the same key show the same patterns in the same order.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SequenceKey {
    /// The pattern family, by the name the run spec uses (e.g. `bernoulli`).
    pub family: String,
    /// The pattern seed.
    pub seed: u64,
    /// Cells per pattern.
    pub cells: usize,
}

impl std::fmt::Display for SequenceKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/seed {}/{} cells", self.family, self.seed, self.cells)
    }
}

/// The optional capability of a DMD that holds a run's pattern sequence itself, as a DLP
/// controller holds a pre-stored sequence: after a [`Dmd::park`] the m-th mirror reset
/// ([`Dmd::show_loaded`]) shows pattern m of the sequence, and no frame need be uploaded.
/// A [`Dmd::load_frame`] takes over until the next park, so an engine whose plan is another
/// sequence just uploads its frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatternSequenceCapability {
    /// The sequence held.
    pub key: SequenceKey,
}

/// A DMD: frames are loaded into its memory, then a mirror reset makes the mirrors show them.
///
/// Loading and showing are separate because the real device double-buffers: frame m+1 can be
/// uploaded while the mirrors still show frame m.
#[async_trait]
pub trait Dmd: Send {
    /// Model, identity and settings.
    fn describe(&self) -> DeviceInfo;
    /// Uploads a frame into the device's memory without changing the mirrors.
    async fn load_frame(&mut self, frame: &DmdFrame) -> Result<(), DmdError>;
    /// Switches every mirror to the loaded frame (a global mirror reset).
    async fn show_loaded(&mut self) -> Result<(), DmdError>;
    /// Parks the mirrors (flat, no light steered onto the target). Idempotent.
    async fn park(&mut self) -> Result<(), DmdError>;
    /// Whether the mirrors switch on the pulser's trigger (a DMD wired for external reset):
    /// then the engine calls [`stage_show`](Dmd::stage_show) before firing, the burst start
    /// switches the mirrors, and [`confirm_shown`](Dmd::confirm_shown) afterwards tells
    /// whether it did.
    fn switches_on_trigger(&self) -> bool {
        false
    }
    /// Prepares the switch to the loaded frame so that the next trigger performs it, and
    /// returns without waiting. DMDs that switch by software switch at once.
    async fn stage_show(&mut self) -> Result<(), DmdError> {
        self.show_loaded().await
    }
    /// Waits (bounded) until a staged switch has happened; an error means the mirrors may
    /// still show the previous frame, so whatever was measured since the stage is not valid.
    async fn confirm_shown(&mut self) -> Result<(), DmdError> {
        Ok(())
    }
    /// The pattern sequence this DMD holds, if it has that capability (see
    /// [`PatternSequenceCapability`]). Real DMDs driven frame by frame have none.
    fn pattern_sequence(&self) -> Option<PatternSequenceCapability> {
        None
    }
}

/// How target-plane millimetres map onto DMD mirrors.
///
/// The projection optics image the DMD onto the target; `mm_per_mirror` is the size of one mirror
/// on the target plane. The optical axis passes through the centre of the mirror array, and the
/// target-plane y axis points up (towards row 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Projection {
    /// Target-plane millimetres per mirror.
    pub mm_per_mirror: f64,
}

impl Projection {
    /// Mirror rows the default projection leaves free at the top and bottom of the DMD, so that a
    /// field drawn from mirror centres never touches the array's edge.
    pub const DEFAULT_MARGIN_ROWS: f64 = 4.0;

    /// The default projection for a field of radius `field_radius_mm`: the field's diameter spans
    /// all but a few of the 768 mirror rows, which uses the DMD's resolution fully.
    pub fn fit_field(field_radius_mm: f64) -> Self {
        let usable_rows = DMD_ROWS as f64 - 2.0 * Self::DEFAULT_MARGIN_ROWS;
        Self {
            mm_per_mirror: 2.0 * field_radius_mm / usable_rows,
        }
    }

    /// Target-plane centre (x, y) in mm of mirror (row, col).
    pub fn mirror_center_mm(&self, row: usize, col: usize) -> (f64, f64) {
        let x = (col as f64 + 0.5 - DMD_COLS as f64 / 2.0) * self.mm_per_mirror;
        let y = (DMD_ROWS as f64 / 2.0 - row as f64 - 0.5) * self.mm_per_mirror;
        (x, y)
    }

    /// Area of one mirror on the target plane, in mm^2.
    pub fn mirror_area_mm2(&self) -> f64 {
        self.mm_per_mirror * self.mm_per_mirror
    }

    /// The mirror rows whose centres may lie within `radius_mm` of the axis.
    pub fn rows_within(&self, radius_mm: f64) -> std::ops::Range<usize> {
        let half = radius_mm / self.mm_per_mirror + 1.0;
        let mid = DMD_ROWS as f64 / 2.0;
        let lo = (mid - half).floor().max(0.0) as usize;
        let hi = ((mid + half).ceil() as usize).min(DMD_ROWS);
        lo..hi
    }

    /// The mirror columns whose centres may lie within `radius_mm` of the axis.
    pub fn cols_within(&self, radius_mm: f64) -> std::ops::Range<usize> {
        let half = radius_mm / self.mm_per_mirror + 1.0;
        let mid = DMD_COLS as f64 / 2.0;
        let lo = (mid - half).floor().max(0.0) as usize;
        let hi = ((mid + half).ceil() as usize).min(DMD_COLS);
        lo..hi
    }

    /// The largest field radius whose every point lies on the mirror array.
    pub fn max_field_radius_mm(&self) -> f64 {
        DMD_ROWS.min(DMD_COLS) as f64 / 2.0 * self.mm_per_mirror
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_is_between_the_four_central_mirrors() {
        let p = Projection { mm_per_mirror: 0.1 };
        let (x, y) = p.mirror_center_mm(383, 511);
        assert!((x + 0.05).abs() < 1e-12 && (y - 0.05).abs() < 1e-12);
        let (x, y) = p.mirror_center_mm(384, 512);
        assert!((x - 0.05).abs() < 1e-12 && (y + 0.05).abs() < 1e-12);
    }

    #[test]
    fn default_projection_keeps_the_field_inside() {
        let p = Projection::fit_field(25.0);
        assert!(p.max_field_radius_mm() > 25.0);
        assert!(p.rows_within(25.0).start >= 3 && p.rows_within(25.0).end <= 765);
    }
}
