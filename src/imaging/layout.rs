//! Sampling layouts: the retina-like layout (Cartesian fovea + P rings x Q sectors) and the
//! traditional Cartesian grid, each mapped onto the DMD's mirrors.
//!
//! Geometry follows the corrected form of the paper's Eq. 8: with `s = sin(pi/Q)` the growth factor is `eps = (1 + s)/(1 - s)` — the paper prints
//! `sin(pi/2)`, which divides by zero — ring `p` (1-based) has centre radius `r1 eps^(p-1)` with
//! `r1 = r0/(1 - s)` and spans `[r0 eps^(p-1), r0 eps^p)`, and the log-polar coordinate is
//! `ln r1 + (p-1) ln eps` (the paper prints `+ p - 1`).

use r3dcgi_drivers::{MirrorSet, Projection, DMD_COLS, DMD_ROWS};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Default fovea pitch: 0.5 mm cells give about 630 fovea cells in the 7.11 mm fovea of the
/// paper's 25 mm layouts, close to the paper's (not derivable) 593-621.
pub const DEFAULT_FOVEA_PITCH_MM: f64 = 0.5;
/// Default field radius of a Cartesian layout (the paper's comparisons use 25 mm).
pub const DEFAULT_CARTESIAN_RADIUS_MM: f64 = 25.0;
/// Upper bound on rings and on sectors: far beyond what the DMD can resolve, low enough that a
/// typo cannot ask for billions of cells.
pub const MAX_RINGS_OR_SECTORS: u32 = 4096;

/// A layout parameter that is wrong, named so the user knows what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid layout parameter `{parameter}`: {message}")]
pub struct LayoutError {
    /// The parameter at fault, spelled as in the JSON spec.
    pub parameter: String,
    /// What is wrong with it.
    pub message: String,
}

impl LayoutError {
    fn new(parameter: &str, message: impl Into<String>) -> Self {
        Self {
            parameter: parameter.to_owned(),
            message: message.into(),
        }
    }

    /// Machine-readable class of the error.
    pub fn kind(&self) -> &'static str {
        "invalid-layout"
    }
}

/// A layout as the user gives it (CLI flags, the run spec, `spec.json`).
// The schema attributes state the bounds `Layout::new` holds each field to: `cols` and `rows`
// at most the DMD's 768 mirror rows (the square field must fit the DMD's short side, one mirror
// per cell at least), rings and sectors `MAX_RINGS_OR_SECTORS`. Relations between fields stay
// the server's to check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum LayoutSpec {
    /// Retina-like: any three of the first four fields; the fourth follows.
    Retina {
        /// Rings P of the periphery.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(minimum = 1, maximum = 4096)]
        rings: Option<u32>,
        /// Sectors Q per ring.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(minimum = 3, maximum = 4096)]
        sectors: Option<u32>,
        /// Fovea radius r0 in mm.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(exclusive_minimum = 0)]
        fovea_radius_mm: Option<f64>,
        /// Outer radius of the last ring in mm.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(exclusive_minimum = 0)]
        max_radius_mm: Option<f64>,
        /// Pitch of the square fovea cells in mm (default 0.5).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(exclusive_minimum = 0)]
        fovea_pitch_mm: Option<f64>,
        /// Projection magnification; default fits the field to the DMD.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(exclusive_minimum = 0)]
        mm_per_mirror: Option<f64>,
        /// Cells are drawn on groups of 4 mirror rows (every row of a group belongs to the
        /// same cells), so frames load with the D4100's LOAD4. Absent: on when every cell
        /// keeps at least one mirror that way, else off; the resolved spec records the choice.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        snap_rows_to_4: Option<bool>,
    },
    /// Traditional `cols x rows` grid over the square around the field.
    Cartesian {
        /// Columns.
        #[schema(minimum = 1, maximum = 768)]
        cols: u32,
        /// Rows.
        #[schema(minimum = 1, maximum = 768)]
        rows: u32,
        /// Radius of the field the grid covers, in mm (the grid's half side).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(exclusive_minimum = 0)]
        max_radius_mm: Option<f64>,
        /// Projection magnification; default fits the field to the DMD.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        #[schema(exclusive_minimum = 0)]
        mm_per_mirror: Option<f64>,
        /// Cells are drawn on groups of 4 mirror rows (every row of a group belongs to the
        /// same cells), so frames load with the D4100's LOAD4. Absent: on when every cell
        /// keeps at least one mirror that way, else off; the resolved spec records the choice.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        snap_rows_to_4: Option<bool>,
    },
}

/// Where a cell sits in its layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "zone", rename_all = "lowercase")]
pub enum CellPlace {
    /// A square fovea cell; `col`, `row` count pitches from the axis (x right, y up).
    Fovea {
        /// Column index, cell spans `[col d, (col+1) d)` in x.
        col: i32,
        /// Row index, cell spans `[row d, (row+1) d)` in y.
        row: i32,
    },
    /// A peripheral cell, ring and sector 0-based.
    Periphery {
        /// Ring, 0 next to the fovea.
        ring: u32,
        /// Sector, counter-clockwise from +x.
        sector: u32,
    },
    /// A cell of a Cartesian layout, row 0 at the top.
    Grid {
        /// Column, 0 on the left.
        col: u32,
        /// Row, 0 at the top.
        row: u32,
    },
}

/// One cell: the mirrors that always switch together.
#[derive(Debug, Clone)]
pub struct Cell {
    /// Where the cell is in the layout.
    pub place: CellPlace,
    /// Its mirrors.
    pub mirrors: MirrorSet,
    /// Target-plane area covered by its mirrors, mm^2.
    pub area_mm2: f64,
    /// Centroid of its mirrors' centres, mm.
    pub centroid_mm: [f64; 2],
}

#[derive(Debug, Clone)]
enum Geometry {
    Retina {
        rings: u32,
        sectors: u32,
        r0: f64,
        r_max: f64,
        eps: f64,
        pitch: f64,
        /// Fovea grid half-width in cells, and the dense map (col, row) -> cell index.
        half: i32,
        fovea_index: Vec<Option<u32>>,
    },
    Cartesian {
        cols: u32,
        rows: u32,
        radius: f64,
    },
}

/// A resolved layout with every cell's mirror set.
#[derive(Debug, Clone)]
pub struct Layout {
    geometry: Geometry,
    projection: Projection,
    cells: Vec<Cell>,
    fovea_cells: usize,
    /// Cells are assigned per group of 4 mirror rows (see [`LayoutSpec`]'s `snap_rows_to_4`).
    snap_rows_to_4: bool,
}

/// The facts of a layout, as `r3dcgi layout --json` prints them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayoutSummary {
    /// `retina` or `cartesian`.
    pub kind: &'static str,
    /// Rings (retina) or null.
    pub rings: Option<u32>,
    /// Sectors (retina) or null.
    pub sectors: Option<u32>,
    /// Columns (cartesian) or null.
    pub cols: Option<u32>,
    /// Rows (cartesian) or null.
    pub rows: Option<u32>,
    /// Fovea radius (retina) or null.
    pub r0_mm: Option<f64>,
    /// Outer radius of the field.
    pub max_radius_mm: f64,
    /// Ring growth factor (retina) or null.
    pub eps: Option<f64>,
    /// Fovea pitch (retina) or null.
    pub fovea_pitch_mm: Option<f64>,
    /// Projection magnification.
    pub mm_per_mirror: f64,
    /// Cells in the fovea (0 for cartesian).
    pub fovea_cells: usize,
    /// Cells in the periphery (P*Q; 0 for cartesian).
    pub periphery_cells: usize,
    /// All cells.
    pub total_cells: usize,
    /// Fewest mirrors in a cell.
    pub mirrors_per_cell_min: u32,
    /// Most mirrors in a cell.
    pub mirrors_per_cell_max: u32,
    /// Mirrors used by the layout.
    pub mirrors_total: u64,
}

fn finite_positive(parameter: &str, v: f64) -> Result<f64, LayoutError> {
    if !v.is_finite() {
        return Err(LayoutError::new(
            parameter,
            format!("must be a finite number, got {v}"),
        ));
    }
    if v <= 0.0 {
        return Err(LayoutError::new(parameter, format!("must be > 0, got {v}")));
    }
    Ok(v)
}

fn describe_place(place: CellPlace) -> String {
    match place {
        CellPlace::Fovea { col, row } => format!("fovea cell (col {col}, row {row})"),
        CellPlace::Periphery { ring, sector } => format!("cell ring {ring} sector {sector}"),
        CellPlace::Grid { col, row } => format!("grid cell (col {col}, row {row})"),
    }
}

/// Growth factor of the rings for `q` sectors.
pub fn growth_factor(sectors: u32) -> f64 {
    let s = (PI / f64::from(sectors)).sin();
    (1.0 + s) / (1.0 - s)
}

impl LayoutSpec {
    /// The retina spec of the paper's comparisons: `rings x sectors` inside `max_radius_mm`.
    pub fn retina(rings: u32, sectors: u32, max_radius_mm: f64) -> Self {
        LayoutSpec::Retina {
            rings: Some(rings),
            sectors: Some(sectors),
            fovea_radius_mm: None,
            max_radius_mm: Some(max_radius_mm),
            fovea_pitch_mm: None,
            mm_per_mirror: None,
            snap_rows_to_4: None,
        }
    }

    /// A `cols x rows` Cartesian spec over a field of `max_radius_mm`.
    pub fn cartesian(cols: u32, rows: u32, max_radius_mm: f64) -> Self {
        LayoutSpec::Cartesian {
            cols,
            rows,
            max_radius_mm: Some(max_radius_mm),
            mm_per_mirror: None,
            snap_rows_to_4: None,
        }
    }

    /// Resolves the spec and maps it onto the DMD.
    pub fn build(&self) -> Result<Layout, LayoutError> {
        Layout::new(self)
    }
}

fn resolve_retina(
    rings: Option<u32>,
    sectors: Option<u32>,
    r0: Option<f64>,
    r_max: Option<f64>,
) -> Result<(u32, u32, f64, f64), LayoutError> {
    let given = [
        rings.is_some(),
        sectors.is_some(),
        r0.is_some(),
        r_max.is_some(),
    ]
    .iter()
    .filter(|g| **g)
    .count();
    if given < 3 {
        return Err(LayoutError::new(
            "rings",
            "give three of rings, sectors, fovea_radius_mm, max_radius_mm (the fourth follows)",
        ));
    }
    if let Some(q) = sectors {
        if q < 3 {
            return Err(LayoutError::new(
                "sectors",
                format!("must be at least 3, got {q}"),
            ));
        }
        if q > MAX_RINGS_OR_SECTORS {
            return Err(LayoutError::new(
                "sectors",
                format!("must be at most {MAX_RINGS_OR_SECTORS}, got {q}"),
            ));
        }
    }
    if let Some(p) = rings {
        if p == 0 {
            return Err(LayoutError::new("rings", "must be at least 1, got 0"));
        }
        if p > MAX_RINGS_OR_SECTORS {
            return Err(LayoutError::new(
                "rings",
                format!("must be at most {MAX_RINGS_OR_SECTORS}, got {p}"),
            ));
        }
    }
    let r0 = r0
        .map(|v| finite_positive("fovea_radius_mm", v))
        .transpose()?;
    let r_max = r_max
        .map(|v| finite_positive("max_radius_mm", v))
        .transpose()?;
    if let (Some(a), Some(b)) = (r0, r_max) {
        if b <= a {
            return Err(LayoutError::new(
                "max_radius_mm",
                format!("must be larger than fovea_radius_mm ({a}), got {b}"),
            ));
        }
    }
    match (rings, sectors, r0, r_max) {
        (Some(p), Some(q), Some(r0), Some(r_max)) => {
            let expected = r0 * growth_factor(q).powi(p as i32);
            if ((expected - r_max) / r_max).abs() > 1e-6 {
                return Err(LayoutError::new(
                    "max_radius_mm",
                    format!("{p} rings x {q} sectors from r0 = {r0} mm end at {expected:.6} mm, not {r_max}; give only three of the four"),
                ));
            }
            Ok((p, q, r0, expected))
        }
        (Some(p), Some(q), Some(r0), None) => Ok((p, q, r0, r0 * growth_factor(q).powi(p as i32))),
        (Some(p), Some(q), None, Some(r_max)) => {
            Ok((p, q, r_max / growth_factor(q).powi(p as i32), r_max))
        }
        (None, Some(q), Some(r0), Some(r_max)) => {
            let p = ((r_max / r0).ln() / growth_factor(q).ln() + 1e-9).floor();
            if p < 1.0 {
                return Err(LayoutError::new(
                    "max_radius_mm",
                    format!("{r_max} mm leaves no room for one ring of {q} sectors outside r0 = {r0} mm (needs {:.4} mm)", r0 * growth_factor(q)),
                ));
            }
            let p = (p as u32).min(MAX_RINGS_OR_SECTORS);
            // The last whole ring ends at r0 eps^P; that is the layout's true outer radius.
            Ok((p, q, r0, r0 * growth_factor(q).powi(p as i32)))
        }
        (Some(p), None, Some(r0), Some(r_max)) => {
            let eps = (r_max / r0).powf(1.0 / f64::from(p));
            let s = (eps - 1.0) / (eps + 1.0);
            let q = (PI / s.asin()).round();
            if !(3.0..=f64::from(MAX_RINGS_OR_SECTORS)).contains(&q) {
                return Err(LayoutError::new(
                    "rings",
                    format!("{p} rings between {r0} and {r_max} mm need {q} sectors, outside 3..={MAX_RINGS_OR_SECTORS}"),
                ));
            }
            let q = q as u32;
            // Sectors are whole, so the outer radius moves to where the rounded Q puts it.
            Ok((p, q, r0, r0 * growth_factor(q).powi(p as i32)))
        }
        _ => Err(LayoutError::new(
            "rings",
            "give three of rings, sectors, fovea_radius_mm, max_radius_mm (the fourth follows)",
        )),
    }
}

impl Layout {
    /// Resolves `spec` and computes every cell's mirror set.
    pub fn new(spec: &LayoutSpec) -> Result<Self, LayoutError> {
        let (geometry, field_radius, mm_per_mirror) = match *spec {
            LayoutSpec::Retina {
                rings,
                sectors,
                fovea_radius_mm,
                max_radius_mm,
                fovea_pitch_mm,
                mm_per_mirror,
                snap_rows_to_4: _,
            } => {
                let (p, q, r0, r_max) =
                    resolve_retina(rings, sectors, fovea_radius_mm, max_radius_mm)?;
                let pitch = finite_positive(
                    "fovea_pitch_mm",
                    fovea_pitch_mm.unwrap_or(DEFAULT_FOVEA_PITCH_MM),
                )?;
                if pitch > 2.0 * r0 {
                    return Err(LayoutError::new(
                        "fovea_pitch_mm",
                        format!(
                            "{pitch} mm is wider than the fovea (diameter {:.4} mm)",
                            2.0 * r0
                        ),
                    ));
                }
                // Saturating: a pitch far finer than the fovea (refused below, as finer than a
                // mirror) must not overflow on the way there.
                let half = ((r0 / pitch).ceil() as i32).saturating_add(1);
                let geometry = Geometry::Retina {
                    rings: p,
                    sectors: q,
                    r0,
                    r_max,
                    eps: growth_factor(q),
                    pitch,
                    half,
                    fovea_index: Vec::new(),
                };
                (geometry, r_max, mm_per_mirror)
            }
            LayoutSpec::Cartesian {
                cols,
                rows,
                max_radius_mm,
                mm_per_mirror,
                snap_rows_to_4: _,
            } => {
                for (name, v) in [("cols", cols), ("rows", rows)] {
                    if v == 0 || v > MAX_RINGS_OR_SECTORS {
                        return Err(LayoutError::new(
                            name,
                            format!("must be in 1..={MAX_RINGS_OR_SECTORS}, got {v}"),
                        ));
                    }
                }
                let radius = finite_positive(
                    "max_radius_mm",
                    max_radius_mm.unwrap_or(DEFAULT_CARTESIAN_RADIUS_MM),
                )?;
                // The grid fills the square around the field; its corners must fit as well.
                (
                    Geometry::Cartesian { cols, rows, radius },
                    radius * std::f64::consts::SQRT_2,
                    mm_per_mirror,
                )
            }
        };
        let projection = match mm_per_mirror {
            Some(v) => Projection {
                mm_per_mirror: finite_positive("mm_per_mirror", v)?,
            },
            None => match geometry {
                Geometry::Cartesian { radius, .. } => Projection::fit_field(radius),
                _ => Projection::fit_field(field_radius),
            },
        };
        let half_extent = match geometry {
            Geometry::Cartesian { radius, .. } => radius,
            _ => field_radius,
        };
        let half_rows = DMD_ROWS as f64 / 2.0 * projection.mm_per_mirror;
        let half_cols = DMD_COLS as f64 / 2.0 * projection.mm_per_mirror;
        if half_extent > half_rows.min(half_cols) {
            return Err(LayoutError::new(
                "mm_per_mirror",
                format!(
                    "the field (half-width {half_extent:.4} mm) does not fit the DMD at {} mm per mirror (half-height {half_rows:.4} mm); use at least {:.6} mm per mirror",
                    projection.mm_per_mirror,
                    half_extent / (DMD_ROWS as f64 / 2.0)
                ),
            ));
        }
        // Cells finer than the mirrors could never all hold one; refusing them here also keeps a
        // typo from allocating millions of empty cells.
        let m = projection.mm_per_mirror;
        match geometry {
            Geometry::Retina {
                rings,
                sectors,
                pitch,
                ..
            } => {
                if pitch < m {
                    return Err(LayoutError::new(
                        "fovea_pitch_mm",
                        format!(
                            "{pitch} mm is finer than one DMD mirror ({m:.6} mm on the target)"
                        ),
                    ));
                }
                let field_mirrors = PI * (field_radius / m).powi(2);
                if f64::from(rings) * f64::from(sectors) > field_mirrors {
                    return Err(LayoutError::new(
                        "sectors",
                        format!("{rings} x {sectors} peripheral cells exceed the {field_mirrors:.0} mirrors of the field"),
                    ));
                }
            }
            Geometry::Cartesian { cols, rows, radius } => {
                let across = 2.0 * radius / m;
                for (name, v) in [("cols", cols), ("rows", rows)] {
                    if f64::from(v) > across {
                        return Err(LayoutError::new(
                            name,
                            format!(
                                "{v} cells across exceed the {across:.0} mirrors across the field"
                            ),
                        ));
                    }
                }
            }
        }
        let snap = match *spec {
            LayoutSpec::Retina { snap_rows_to_4, .. }
            | LayoutSpec::Cartesian { snap_rows_to_4, .. } => snap_rows_to_4,
        };
        let mut layout = Layout {
            geometry,
            projection,
            cells: Vec::new(),
            fovea_cells: 0,
            snap_rows_to_4: snap.unwrap_or(true),
        };
        match (layout.build_cells(), snap) {
            (Ok(()), _) => Ok(layout),
            // On by default only where the layout allows it: a cell left without a mirror by
            // the coarser rows turns the default off, while an explicit request fails.
            (Err(_), None) => {
                layout.snap_rows_to_4 = false;
                layout.build_cells()?;
                Ok(layout)
            }
            (Err(e), Some(_)) => Err(e),
        }
    }

    /// A layout read from a stored `spec.json`: a spec written before the row snapping existed
    /// has no `snap_rows_to_4`, and its cells were assigned per mirror row, so absent means
    /// off there (a new spec always records the choice). Keeps old run folders reproducible.
    pub fn as_stored(spec: LayoutSpec) -> LayoutSpec {
        match spec {
            LayoutSpec::Retina {
                rings,
                sectors,
                fovea_radius_mm,
                max_radius_mm,
                fovea_pitch_mm,
                mm_per_mirror,
                snap_rows_to_4,
            } => LayoutSpec::Retina {
                rings,
                sectors,
                fovea_radius_mm,
                max_radius_mm,
                fovea_pitch_mm,
                mm_per_mirror,
                snap_rows_to_4: Some(snap_rows_to_4.unwrap_or(false)),
            },
            LayoutSpec::Cartesian {
                cols,
                rows,
                max_radius_mm,
                mm_per_mirror,
                snap_rows_to_4,
            } => LayoutSpec::Cartesian {
                cols,
                rows,
                max_radius_mm,
                mm_per_mirror,
                snap_rows_to_4: Some(snap_rows_to_4.unwrap_or(false)),
            },
        }
    }

    /// Whether cells are assigned per group of 4 mirror rows, so every frame of this layout
    /// repeats each group's row and loads with the D4100's LOAD4.
    pub fn snaps_rows_to_4(&self) -> bool {
        self.snap_rows_to_4
    }

    fn build_cells(&mut self) -> Result<(), LayoutError> {
        // Cell places first (so indices are fixed), then one raster scan assigns mirrors.
        let mut places = Vec::new();
        match &mut self.geometry {
            Geometry::Retina {
                rings,
                sectors,
                r0,
                pitch,
                half,
                fovea_index,
                ..
            } => {
                let n = (2 * *half) as usize;
                *fovea_index = vec![None; n * n];
                // Row-major from the top-left, like an image.
                for row in (-*half..*half).rev() {
                    for col in -*half..*half {
                        let cx = (f64::from(col) + 0.5) * *pitch;
                        let cy = (f64::from(row) + 0.5) * *pitch;
                        if cx.hypot(cy) <= *r0 {
                            let slot = (row + *half) as usize * n + (col + *half) as usize;
                            fovea_index[slot] = Some(places.len() as u32);
                            places.push(CellPlace::Fovea { col, row });
                        }
                    }
                }
                self.fovea_cells = places.len();
                for ring in 0..*rings {
                    for sector in 0..*sectors {
                        places.push(CellPlace::Periphery { ring, sector });
                    }
                }
            }
            Geometry::Cartesian { cols, rows, .. } => {
                for row in 0..*rows {
                    for col in 0..*cols {
                        places.push(CellPlace::Grid { col, row });
                    }
                }
            }
        }
        let mut mirrors: Vec<MirrorSet> = vec![MirrorSet::new(); places.len()];
        let mut sums = vec![[0.0f64; 2]; places.len()];
        let reach = self.outer_radius_mm() * std::f64::consts::SQRT_2;
        let mut rows = self.projection.rows_within(reach);
        if self.snap_rows_to_4 {
            // Whole groups, so that every row of a group is looked at.
            rows = rows.start / 4 * 4..(rows.end.div_ceil(4) * 4).min(DMD_ROWS);
        }
        let cols = self.projection.cols_within(reach);
        for r in rows {
            // With snapping, a mirror's cell is the cell of its row group's centre line (between
            // the group's second and third rows); its centroid stays its own position.
            let y_cell = if self.snap_rows_to_4 {
                (DMD_ROWS as f64 / 2.0 - (r / 4 * 4) as f64 - 2.0) * self.projection.mm_per_mirror
            } else {
                self.projection.mirror_center_mm(r, 0).1
            };
            for c in cols.clone() {
                let (x, y) = self.projection.mirror_center_mm(r, c);
                if let Some(i) = self.cell_at_mm(x, y_cell) {
                    mirrors[i].push_mirror(r as u16, c as u16);
                    sums[i][0] += x;
                    sums[i][1] += y;
                }
            }
        }
        let area = self.projection.mirror_area_mm2();
        let mut cells = Vec::with_capacity(places.len());
        for ((place, set), sum) in places.into_iter().zip(mirrors).zip(sums) {
            if set.is_empty() {
                let parameter = match (&self.geometry, place) {
                    (Geometry::Retina { .. }, CellPlace::Fovea { .. }) => "fovea_pitch_mm",
                    (Geometry::Retina { .. }, _) => "sectors",
                    _ => "cols",
                };
                return Err(LayoutError::new(
                    parameter,
                    format!("{} holds no DMD mirror at {} mm per mirror; use fewer, larger cells or a finer projection", describe_place(place), self.projection.mm_per_mirror),
                ));
            }
            let n = f64::from(set.count());
            cells.push(Cell {
                place,
                area_mm2: n * area,
                centroid_mm: [sum[0] / n, sum[1] / n],
                mirrors: set,
            });
        }
        self.cells = cells;
        Ok(())
    }

    fn outer_radius_mm(&self) -> f64 {
        match self.geometry {
            Geometry::Retina { r_max, .. } => r_max,
            Geometry::Cartesian { radius, .. } => radius,
        }
    }

    /// The cell that target-plane point (x, y) mm falls in, or `None` outside the layout.
    pub fn cell_at_mm(&self, x: f64, y: f64) -> Option<usize> {
        match &self.geometry {
            Geometry::Retina {
                rings,
                sectors,
                r0,
                r_max,
                eps,
                pitch,
                half,
                fovea_index,
            } => {
                let r = x.hypot(y);
                if r.is_nan() || r >= *r_max {
                    return None;
                }
                let col = (x / pitch).floor();
                let row = (y / pitch).floor();
                if col >= f64::from(-*half)
                    && col < f64::from(*half)
                    && row >= f64::from(-*half)
                    && row < f64::from(*half)
                {
                    let n = (2 * *half) as usize;
                    let slot = (row as i32 + *half) as usize * n + (col as i32 + *half) as usize;
                    if let Some(Some(i)) = fovea_index.get(slot) {
                        return Some(*i as usize);
                    }
                }
                // Points inside r0 but in a grid square whose centre is outside the fovea disc
                // join ring 0, so every point of the field belongs to exactly one cell.
                let ring = if r <= *r0 {
                    0.0
                } else {
                    ((r / r0).ln() / eps.ln()).floor()
                };
                let ring = (ring.max(0.0) as u32).min(rings - 1);
                let theta = y.atan2(x).rem_euclid(2.0 * PI);
                let sector =
                    ((theta * f64::from(*sectors) / (2.0 * PI)).floor() as u32).min(sectors - 1);
                Some(self.fovea_cells + (ring * sectors + sector) as usize)
            }
            Geometry::Cartesian { cols, rows, radius } => {
                if !(x.abs() < *radius && y.abs() < *radius) {
                    return None;
                }
                let col = (((x + radius) / (2.0 * radius)) * f64::from(*cols)).floor() as u32;
                let row = (((radius - y) / (2.0 * radius)) * f64::from(*rows)).floor() as u32;
                Some((row.min(rows - 1) * cols + col.min(cols - 1)) as usize)
            }
        }
    }

    /// Every cell, in index order: fovea cells (row-major from the top left), then the periphery
    /// ring by ring (sector fastest); for a Cartesian layout row-major from the top left.
    pub fn cells(&self) -> &[Cell] {
        &self.cells
    }

    /// Every cell's mirrors, in index order (what code outside the imaging core, such as the
    /// simulator's truth sampling, takes instead of the layout).
    pub fn mirror_sets(&self) -> impl ExactSizeIterator<Item = &MirrorSet> + '_ {
        self.cells.iter().map(|c| &c.mirrors)
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether the layout has no cell (never true for a built layout).
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The projection the layout was mapped with.
    pub fn projection(&self) -> Projection {
        self.projection
    }

    /// Radius of the field the layout covers (retina: outer edge of the last ring; Cartesian:
    /// half the side of its square).
    pub fn field_radius_mm(&self) -> f64 {
        self.outer_radius_mm()
    }

    /// Rings and sectors of a retina layout, `None` for Cartesian.
    pub fn rings_sectors(&self) -> Option<(u32, u32)> {
        match self.geometry {
            Geometry::Retina { rings, sectors, .. } => Some((rings, sectors)),
            Geometry::Cartesian { .. } => None,
        }
    }

    /// Index of the first peripheral cell (the number of fovea cells).
    pub fn fovea_cells(&self) -> usize {
        self.fovea_cells
    }

    /// Growth factor of the rings (retina only).
    pub fn eps(&self) -> Option<f64> {
        match self.geometry {
            Geometry::Retina { eps, .. } => Some(eps),
            Geometry::Cartesian { .. } => None,
        }
    }

    /// Log-polar coordinate `xi_p = ln r1 + (p - 1) ln eps` of ring `p` (1-based), the corrected
    /// form of the paper's Eq. 8 (which prints `+ p - 1`). `None` for Cartesian layouts.
    pub fn log_polar_xi(&self, ring_1_based: u32) -> Option<f64> {
        match self.geometry {
            Geometry::Retina {
                r0, eps, sectors, ..
            } => {
                let s = (PI / f64::from(sectors)).sin();
                let r1 = r0 / (1.0 - s);
                Some(r1.ln() + f64::from(ring_1_based.saturating_sub(1)) * eps.ln())
            }
            Geometry::Cartesian { .. } => None,
        }
    }

    /// The fully resolved spec (all four retina parameters, pitch and projection), so the same
    /// layout can be rebuilt from a run's `spec.json`.
    pub fn resolved_spec(&self) -> LayoutSpec {
        match self.geometry {
            Geometry::Retina {
                rings,
                sectors,
                r0,
                pitch,
                ..
            } => LayoutSpec::Retina {
                rings: Some(rings),
                sectors: Some(sectors),
                fovea_radius_mm: Some(r0),
                max_radius_mm: None,
                fovea_pitch_mm: Some(pitch),
                mm_per_mirror: Some(self.projection.mm_per_mirror),
                snap_rows_to_4: Some(self.snap_rows_to_4),
            },
            Geometry::Cartesian { cols, rows, radius } => LayoutSpec::Cartesian {
                cols,
                rows,
                max_radius_mm: Some(radius),
                mm_per_mirror: Some(self.projection.mm_per_mirror),
                snap_rows_to_4: Some(self.snap_rows_to_4),
            },
        }
    }

    /// A name such as `retina_8x40` or `cartesian_64x64`.
    pub fn label(&self) -> String {
        match self.geometry {
            Geometry::Retina { rings, sectors, .. } => format!("retina_{rings}x{sectors}"),
            Geometry::Cartesian { cols, rows, .. } => format!("cartesian_{cols}x{rows}"),
        }
    }

    /// The facts of the layout.
    pub fn summary(&self) -> LayoutSummary {
        let counts = self.cells.iter().map(|c| c.mirrors.count());
        let min = counts.clone().min().unwrap_or(0);
        let max = counts.clone().max().unwrap_or(0);
        let total: u64 = counts.map(u64::from).sum();
        match self.geometry {
            Geometry::Retina {
                rings,
                sectors,
                r0,
                r_max,
                eps,
                pitch,
                ..
            } => LayoutSummary {
                kind: "retina",
                rings: Some(rings),
                sectors: Some(sectors),
                cols: None,
                rows: None,
                r0_mm: Some(r0),
                max_radius_mm: r_max,
                eps: Some(eps),
                fovea_pitch_mm: Some(pitch),
                mm_per_mirror: self.projection.mm_per_mirror,
                fovea_cells: self.fovea_cells,
                periphery_cells: self.cells.len() - self.fovea_cells,
                total_cells: self.cells.len(),
                mirrors_per_cell_min: min,
                mirrors_per_cell_max: max,
                mirrors_total: total,
            },
            Geometry::Cartesian { cols, rows, radius } => LayoutSummary {
                kind: "cartesian",
                rings: None,
                sectors: None,
                cols: Some(cols),
                rows: Some(rows),
                r0_mm: None,
                max_radius_mm: radius,
                eps: None,
                fovea_pitch_mm: None,
                mm_per_mirror: self.projection.mm_per_mirror,
                fovea_cells: 0,
                periphery_cells: 0,
                total_cells: self.cells.len(),
                mirrors_per_cell_min: min,
                mirrors_per_cell_max: max,
                mirrors_total: total,
            },
        }
    }

    /// Cell of each pixel of an `n x n` image covering the square of side `2 x field radius`
    /// (row 0 at the top), sampled at `sub x sub` points per pixel; used to resample cell values
    /// into images.
    pub fn pixel_cover(&self, n: usize, sub: usize) -> PixelCover {
        let r = self.field_radius_mm();
        let step = 2.0 * r / n as f64;
        let mut entries = Vec::with_capacity(n * n * sub * sub);
        for py in 0..n {
            for px in 0..n {
                for sy in 0..sub {
                    for sx in 0..sub {
                        let x = -r + (px as f64 + (sx as f64 + 0.5) / sub as f64) * step;
                        let y = r - (py as f64 + (sy as f64 + 0.5) / sub as f64) * step;
                        entries.push(self.cell_at_mm(x, y).map_or(u32::MAX, |c| c as u32));
                    }
                }
            }
        }
        PixelCover { n, sub, entries }
    }
}

/// Which cell each sub-sample of each image pixel falls in (see [`Layout::pixel_cover`]).
#[derive(Debug, Clone)]
pub struct PixelCover {
    n: usize,
    sub: usize,
    entries: Vec<u32>,
}

impl PixelCover {
    /// Image side in pixels.
    pub fn side(&self) -> usize {
        self.n
    }

    /// Resamples per-cell values into an `n x n` row-major image: each pixel is the mean of its
    /// sub-samples, with points outside the layout counting as zero.
    pub fn resample(&self, cell_values: &[f64]) -> Vec<f64> {
        let per = self.sub * self.sub;
        self.entries
            .chunks(per)
            .map(|samples| {
                let sum: f64 = samples
                    .iter()
                    .map(|&c| cell_values.get(c as usize).copied().unwrap_or(0.0))
                    .sum();
                sum / per as f64
            })
            .collect()
    }

    /// Cell index of the centre-most sub-sample of every pixel (`None` outside the layout).
    pub fn center_cells(&self) -> Vec<Option<usize>> {
        let per = self.sub * self.sub;
        let mid = (self.sub / 2) * self.sub + self.sub / 2;
        self.entries
            .chunks(per)
            .map(|s| (s[mid] != u32::MAX).then_some(s[mid] as usize))
            .collect()
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_fovea_pitch_far_finer_than_the_fovea_is_refused_not_an_overflow() {
        // Found by schemathesis: r0 / pitch beyond i32 overflowed the fovea's half width.
        let spec: super::LayoutSpec = serde_json::from_value(serde_json::json!({
            "kind": "retina", "rings": 418, "sectors": 414, "max_radius_mm": 1e7,
            "fovea_pitch_mm": 1.1754943508222875e-38
        }))
        .expect("spec");
        let e = spec.build().expect_err("refused");
        assert_eq!(e.parameter, "fovea_pitch_mm", "{e:?}");
    }

    #[test]
    fn a_stored_spec_without_the_snap_field_means_off() {
        let old: LayoutSpec =
            serde_json::from_str(r#"{"kind": "cartesian", "cols": 16, "rows": 16}"#).expect("spec");
        let stored = Layout::as_stored(old.clone());
        assert!(!Layout::new(&stored).expect("layout").snaps_rows_to_4());
        assert!(
            Layout::new(&old).expect("layout").snaps_rows_to_4(),
            "new runs: on"
        );
        let explicit: LayoutSpec = serde_json::from_str(
            r#"{"kind": "cartesian", "cols": 16, "rows": 16, "snap_rows_to_4": true}"#,
        )
        .expect("spec");
        assert!(Layout::new(&Layout::as_stored(explicit))
            .expect("layout")
            .snaps_rows_to_4());
    }

    use super::*;

    fn retina(p: u32, q: u32, rmax: f64) -> Layout {
        LayoutSpec::retina(p, q, rmax)
            .build()
            .expect("valid layout")
    }

    #[test]
    fn paper_layouts_share_the_fovea_radius() {
        for (p, q) in [(8, 40), (12, 60), (16, 80)] {
            let l = retina(p, q, 25.0);
            let s = l.summary();
            let r0 = s.r0_mm.expect("retina");
            assert!((r0 - 7.11).abs() < 0.01, "{p}x{q}: r0 = {r0}");
            assert_eq!(s.periphery_cells, (p * q) as usize);
        }
    }

    #[test]
    fn growth_factor_uses_pi_over_q() {
        let s = (PI / 40.0).sin();
        assert!((growth_factor(40) - (1.0 + s) / (1.0 - s)).abs() < 1e-15);
        assert!((growth_factor(40) - 1.17028).abs() < 1e-5);
    }

    #[test]
    fn every_mirror_in_the_field_is_in_exactly_one_cell() {
        let l = retina(8, 40, 25.0);
        let proj = l.projection();
        let mut owner = vec![u32::MAX; DMD_ROWS * DMD_COLS];
        for (i, c) in l.cells().iter().enumerate() {
            for (r, col) in c.mirrors.mirrors() {
                assert_eq!(owner[r * DMD_COLS + col], u32::MAX, "mirror in two cells");
                owner[r * DMD_COLS + col] = i as u32;
            }
        }
        for r in 0..DMD_ROWS {
            for c in 0..DMD_COLS {
                let (x, mut y) = proj.mirror_center_mm(r, c);
                if l.snaps_rows_to_4() {
                    // Membership is decided on the centre line of the mirror's row group.
                    y = (DMD_ROWS as f64 / 2.0 - (r / 4 * 4) as f64 - 2.0) * proj.mm_per_mirror;
                }
                let inside = x.hypot(y) < l.field_radius_mm();
                assert_eq!(
                    owner[r * DMD_COLS + c] != u32::MAX,
                    inside,
                    "mirror ({r},{c})"
                );
            }
        }
    }

    #[test]
    fn the_fourth_parameter_follows_from_three() {
        let a = retina(8, 40, 25.0);
        let r0 = a.summary().r0_mm.expect("retina");
        let b = LayoutSpec::Retina {
            rings: None,
            sectors: Some(40),
            fovea_radius_mm: Some(r0),
            max_radius_mm: Some(25.0),
            fovea_pitch_mm: None,
            mm_per_mirror: None,
            snap_rows_to_4: None,
        }
        .build()
        .expect("valid");
        assert_eq!(b.rings_sectors(), Some((8, 40)));
        let c = LayoutSpec::Retina {
            rings: Some(8),
            sectors: None,
            fovea_radius_mm: Some(r0),
            max_radius_mm: Some(25.0),
            fovea_pitch_mm: None,
            mm_per_mirror: None,
            snap_rows_to_4: None,
        }
        .build()
        .expect("valid");
        assert_eq!(c.rings_sectors(), Some((8, 40)));
        let d = LayoutSpec::Retina {
            rings: Some(8),
            sectors: Some(40),
            fovea_radius_mm: Some(r0),
            max_radius_mm: None,
            fovea_pitch_mm: None,
            mm_per_mirror: None,
            snap_rows_to_4: None,
        }
        .build()
        .expect("valid");
        assert!((d.field_radius_mm() - 25.0).abs() < 1e-9);
    }

    #[test]
    fn bad_parameters_are_named() {
        let cases: Vec<(LayoutSpec, &str)> = vec![
            (LayoutSpec::retina(8, 2, 25.0), "sectors"),
            (LayoutSpec::retina(0, 40, 25.0), "rings"),
            (LayoutSpec::retina(8, 40, f64::NAN), "max_radius_mm"),
            (LayoutSpec::retina(8, 40, f64::INFINITY), "max_radius_mm"),
            (
                LayoutSpec::Retina {
                    rings: None,
                    sectors: Some(40),
                    fovea_radius_mm: Some(-1.0),
                    max_radius_mm: Some(25.0),
                    fovea_pitch_mm: None,
                    mm_per_mirror: None,
                    snap_rows_to_4: None,
                },
                "fovea_radius_mm",
            ),
            (
                LayoutSpec::Retina {
                    rings: None,
                    sectors: Some(40),
                    fovea_radius_mm: Some(0.0),
                    max_radius_mm: Some(25.0),
                    fovea_pitch_mm: None,
                    mm_per_mirror: None,
                    snap_rows_to_4: None,
                },
                "fovea_radius_mm",
            ),
            (
                LayoutSpec::Retina {
                    rings: None,
                    sectors: Some(40),
                    fovea_radius_mm: Some(30.0),
                    max_radius_mm: Some(25.0),
                    fovea_pitch_mm: None,
                    mm_per_mirror: None,
                    snap_rows_to_4: None,
                },
                "max_radius_mm",
            ),
            (
                LayoutSpec::Retina {
                    rings: Some(8),
                    sectors: Some(40),
                    fovea_radius_mm: None,
                    max_radius_mm: Some(25.0),
                    fovea_pitch_mm: Some(0.001),
                    mm_per_mirror: None,
                    snap_rows_to_4: None,
                },
                "fovea_pitch_mm",
            ),
            (
                LayoutSpec::Retina {
                    rings: Some(8),
                    sectors: Some(40),
                    fovea_radius_mm: None,
                    max_radius_mm: Some(25.0),
                    fovea_pitch_mm: None,
                    mm_per_mirror: Some(0.01),
                    snap_rows_to_4: None,
                },
                "mm_per_mirror",
            ),
            (
                LayoutSpec::Retina {
                    rings: Some(8),
                    sectors: None,
                    fovea_radius_mm: None,
                    max_radius_mm: Some(25.0),
                    fovea_pitch_mm: None,
                    mm_per_mirror: None,
                    snap_rows_to_4: None,
                },
                "rings",
            ),
            (LayoutSpec::retina(8, 4000, 25.0), "sectors"),
            (LayoutSpec::cartesian(0, 64, 25.0), "cols"),
            (LayoutSpec::cartesian(2000, 64, 25.0), "cols"),
        ];
        for (spec, parameter) in cases {
            let err = spec.build().expect_err("must be rejected");
            assert_eq!(err.parameter, parameter, "{spec:?}: {err}");
            assert!(err.to_string().contains(parameter));
        }
    }

    #[test]
    fn cartesian_grid_covers_its_square() {
        let l = LayoutSpec::cartesian(64, 64, 25.0).build().expect("valid");
        assert_eq!(l.len(), 4096);
        let s = l.summary();
        assert!(s.mirrors_per_cell_min >= 1);
        assert_eq!(l.cell_at_mm(-24.9, 24.9), Some(0));
        assert_eq!(l.cell_at_mm(24.9, -24.9), Some(4095));
        assert_eq!(l.cell_at_mm(25.1, 0.0), None);
    }

    #[test]
    fn log_polar_coordinate_grows_by_ln_eps() {
        let l = retina(8, 40, 25.0);
        let a = l.log_polar_xi(1).expect("retina");
        let b = l.log_polar_xi(2).expect("retina");
        assert!((b - a - growth_factor(40).ln()).abs() < 1e-12);
    }

    fn with_snap(spec: &LayoutSpec, snap: Option<bool>) -> LayoutSpec {
        let mut spec = spec.clone();
        match &mut spec {
            LayoutSpec::Retina { snap_rows_to_4, .. }
            | LayoutSpec::Cartesian { snap_rows_to_4, .. } => *snap_rows_to_4 = snap,
        }
        spec
    }

    /// Snapping is on by default, every row group then maps to the same cells (so every frame
    /// loads with LOAD4), the resolved spec records the choice, and the cell shapes change
    /// little; the figures are printed for the record.
    #[test]
    fn snapped_rows_are_the_default_and_change_cells_little() {
        use r3dcgi_drivers::{DmdFrame, DMD_COLS, DMD_ROWS};
        for spec in [
            LayoutSpec::retina(8, 40, 25.0),
            LayoutSpec::cartesian(64, 64, 25.0),
        ] {
            let snapped = Layout::new(&spec).expect("default");
            assert!(snapped.snaps_rows_to_4(), "{spec:?}");
            let resolved = snapped.resolved_spec();
            assert!(matches!(
                resolved,
                LayoutSpec::Retina {
                    snap_rows_to_4: Some(true),
                    ..
                } | LayoutSpec::Cartesian {
                    snap_rows_to_4: Some(true),
                    ..
                }
            ));
            let again = Layout::new(&resolved).expect("resolved");
            assert_eq!(again.summary(), snapped.summary());
            let plain = Layout::new(&with_snap(&spec, Some(false))).expect("unsnapped");
            assert!(!plain.snaps_rows_to_4());
            // Owner of every mirror in both layouts.
            let owners = |l: &Layout| {
                let mut o = vec![u32::MAX; DMD_ROWS * DMD_COLS];
                for (i, c) in l.cells().iter().enumerate() {
                    for (r, col) in c.mirrors.mirrors() {
                        o[r * DMD_COLS + col] = i as u32;
                    }
                }
                o
            };
            let (a, b) = (owners(&plain), owners(&snapped));
            for g in 0..DMD_ROWS / 4 {
                for c in 0..DMD_COLS {
                    let head = b[4 * g * DMD_COLS + c];
                    assert!((1..4).all(|k| b[(4 * g + k) * DMD_COLS + c] == head));
                }
            }
            let used = a
                .iter()
                .zip(&b)
                .filter(|(x, y)| **x != u32::MAX || **y != u32::MAX)
                .count();
            let changed = a.iter().zip(&b).filter(|(x, y)| x != y).count();
            let (sp, ss) = (plain.summary(), snapped.summary());
            let max_area_change = plain
                .cells()
                .iter()
                .zip(snapped.cells())
                .map(|(p, q)| (q.area_mm2 - p.area_mm2).abs() / p.area_mm2)
                .fold(0.0f64, f64::max);
            println!(
                "{}: mirrors whose cell changes {:.4} ({changed} of {used}); mirrors per cell min {} -> {}, max {} -> {}; max relative area change per cell {:.4}",
                snapped.label(),
                changed as f64 / used as f64,
                sp.mirrors_per_cell_min,
                ss.mirrors_per_cell_min,
                sp.mirrors_per_cell_max,
                ss.mirrors_per_cell_max,
                max_area_change
            );
            assert!(changed * 10 < used, "{changed} of {used}");
            // Every frame of the snapped layout repeats each group's row.
            let mut f = DmdFrame::dark();
            for (i, c) in snapped.cells().iter().enumerate() {
                if i % 3 == 0 {
                    f.light_set(&c.mirrors);
                }
            }
            assert!(r3dcgi_drivers::d4100::protocol::quad_replicated(&f));
        }
    }
}
