//! Scene descriptions for the simulator: which reflecting targets stand where in the target
//! plane. A scene file may also carry the laser, receiver and detector sections of an
//! instrument (kept for compatibility; the simulator then takes them as the rig's instrument),
//! but the instrument itself is [`Instrument`], not part of the scene.
//!
//! Coordinates are target-plane millimetres with x to the right and y up, origin on the optical
//! axis; angles are degrees, counter-clockwise positive. Scenes come from a small JSON format
//! (checked strictly, so a typo in a hand-written file is reported by its dotted path instead of
//! being silently ignored) or from a few built-ins that reproduce the paper's experiments.

use std::io::Read;
use std::path::{Path, PathBuf};

use r3dcgi_instrument::json::{check_keys, join, short, type_name, wrong_type, FieldError};
use serde_json::{json, Map, Value};

pub use r3dcgi_instrument::{Detector, Instrument, InstrumentError, Laser, Receiver};

/// Largest accepted picture side, so a hostile or mistaken PNG header cannot make us allocate
/// gigabytes before anything is decoded.
const MAX_IMAGE_SIDE: u32 = 8192;
/// Most targets a scene may hold; beyond this the per-pattern rendering cost gets silly.
const MAX_TARGETS: usize = 64;
/// The image path under which the embedded photograph is recorded and recognised.
const CAMERAMAN_SOURCE: &str = "builtin:cameraman";
/// The embedded photograph (provenance in `assets/README.md`).
const CAMERAMAN_PNG: &[u8] =
    include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/cameraman.png"));
/// Keys every target may carry, whatever its shape.
const COMMON_TARGET_KEYS: [&str; 6] = [
    "shape",
    "center_mm",
    "distance_m",
    "reflectivity",
    "rotation_deg",
    "scale",
];
/// Shape names in the order they are listed in error messages.
const SHAPE_NAMES: &str = "pentagram, circle, triangle, rectangle, image";

/// Everything that can go wrong while building a scene, in one enum so that callers can report
/// a stable machine-readable [`SceneError::kind`] next to the human message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SceneError {
    /// The text is not JSON (or not a JSON object); the parser's line/column is in the message.
    #[error("scene is not valid JSON: {message}")]
    Parse {
        /// What the parser complained about, with line and column when it knows them.
        message: String,
    },
    /// A key the format does not define, most often a typo that would otherwise be ignored.
    #[error("unknown field `{field}`")]
    UnknownField {
        /// Dotted path of the offending key, e.g. `targets[2].radus_mm`.
        field: String,
    },
    /// A value of the wrong type or outside its physically sensible range.
    #[error("invalid value for `{field}`: {message}")]
    InvalidValue {
        /// Dotted path of the value, e.g. `targets[0].reflectivity`.
        field: String,
        /// What was wrong and what would be accepted.
        message: String,
    },
    /// A value the scene cannot do without.
    #[error("missing required field `{field}`")]
    MissingField {
        /// Dotted path of the absent key.
        field: String,
    },
    /// An image target's picture could not be decoded or is unusable.
    #[error("cannot use image `{path}`: {message}")]
    Image {
        /// The image path (or built-in name) as resolved.
        path: String,
        /// Why decoding failed.
        message: String,
    },
    /// A file could not be read at all.
    #[error("cannot read `{path}`: {message}")]
    Io {
        /// The file that failed.
        path: String,
        /// The operating system's reason.
        message: String,
    },
    /// [`Scene::builtin`] was asked for a name it does not know.
    #[error("unknown built-in scene `{name}` (built-ins are: {})", Scene::BUILTIN_NAMES.join(", "))]
    UnknownBuiltin {
        /// The name that was asked for.
        name: String,
    },
}

impl SceneError {
    /// Short stable tag for scripts and logs, independent of the message wording.
    pub fn kind(&self) -> &'static str {
        match self {
            SceneError::Parse { .. } => "parse",
            SceneError::UnknownField { .. } => "unknown-field",
            SceneError::InvalidValue { .. } => "invalid-value",
            SceneError::MissingField { .. } => "missing-field",
            SceneError::Image { .. } => "image",
            SceneError::Io { .. } => "io",
            SceneError::UnknownBuiltin { .. } => "unknown-builtin",
        }
    }
}

impl FieldError for SceneError {
    fn unknown_field(field: String) -> Self {
        SceneError::UnknownField { field }
    }
    fn invalid_value(field: String, message: String) -> Self {
        SceneError::InvalidValue { field, message }
    }
}

impl From<InstrumentError> for SceneError {
    /// The instrument's fields sit at the same dotted paths in a scene file.
    fn from(e: InstrumentError) -> Self {
        match e {
            InstrumentError::Parse { message, .. } => SceneError::Parse { message },
            InstrumentError::UnknownField { field } => SceneError::UnknownField { field },
            InstrumentError::InvalidValue { field, message } => {
                SceneError::InvalidValue { field, message }
            }
            InstrumentError::Io { path, message } => SceneError::Io { path, message },
        }
    }
}

/// Outline of a target before rotation, scaling and translation, centred on its own origin.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Regular five-pointed star, one tip along +y; the paper's most detailed test object.
    Pentagram {
        /// Centre-to-tip radius.
        radius_mm: f64,
    },
    /// Filled disc.
    Circle {
        /// Disc radius.
        radius_mm: f64,
    },
    /// Equilateral triangle with its centroid at the centre and one vertex along +y.
    Triangle {
        /// Edge length.
        side_mm: f64,
    },
    /// Axis-aligned (before rotation) filled rectangle.
    Rectangle {
        /// Extent along x.
        width_mm: f64,
        /// Extent along y.
        height_mm: f64,
    },
    /// Grey picture used as a spatially varying reflectance map.
    Image {
        /// Extent of the picture along x.
        width_mm: f64,
        /// Extent of the picture along y.
        height_mm: f64,
        /// The reflectance samples.
        image: GreyImage,
        /// Optional mask limiting which part of the picture reflects.
        clip: ImageClip,
    },
}

/// Mask applied to an image target, so a rectangular photo can fill a circular field of view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageClip {
    /// The whole rectangle reflects.
    None,
    /// Only points inside the ellipse inscribed in the width x height rectangle reflect.
    Ellipse,
}

/// A decoded grey picture, kept as linear floats so sampling never has to know the file format.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Row-major samples in [0, 1]; row 0 is the TOP of the picture.
    pub pixels: Vec<f32>,
    /// Where the picture came from (a path or `builtin:cameraman`), so a scene can be written back.
    pub source: String,
}

impl GreyImage {
    /// Decodes a PNG held in memory (how the embedded photograph is loaded); `source` is only
    /// recorded, for error messages and for writing the scene back out.
    pub fn from_png_bytes(bytes: &[u8], source: &str) -> Result<Self, SceneError> {
        decode_png(bytes, source)
    }

    /// Decodes a PNG file, streaming it so that the size check happens before a large file is read.
    pub fn from_png_file(path: &Path) -> Result<Self, SceneError> {
        let source = path.display().to_string();
        let file = std::fs::File::open(path).map_err(|e| SceneError::Io {
            path: source.clone(),
            message: e.to_string(),
        })?;
        decode_png(std::io::BufReader::new(file), &source)
    }

    /// Bilinear interpolation between pixel centres, in pixel units with (0, 0) at the centre of
    /// the top-left pixel; positions beyond the outermost centres take the edge value.
    fn bilinear(&self, col: f64, row: f64) -> f64 {
        let complete = self
            .width
            .checked_mul(self.height)
            .is_some_and(|n| n > 0 && self.pixels.len() >= n);
        if !complete || !col.is_finite() || !row.is_finite() {
            return 0.0;
        }
        let (w, h) = (self.width, self.height);
        let col = col.clamp(0.0, (w - 1) as f64);
        let row = row.clamp(0.0, (h - 1) as f64);
        let (c0, r0) = (col.floor() as usize, row.floor() as usize);
        let (fc, fr) = (col - c0 as f64, row - r0 as f64);
        let (c1, r1) = ((c0 + 1).min(w - 1), (r0 + 1).min(h - 1));
        let at = |r: usize, c: usize| f64::from(self.pixels.get(r * w + c).copied().unwrap_or(0.0));
        let top = at(r0, c0) * (1.0 - fc) + at(r0, c1) * fc;
        let bottom = at(r1, c0) * (1.0 - fc) + at(r1, c1) * fc;
        top * (1.0 - fr) + bottom * fr
    }
}

/// Shared decoder for bytes and files: expands palette and low bit depths, keeps 16-bit
/// precision, and reduces colour to luminance since the simulated detector is monochrome.
fn decode_png<R: Read>(input: R, source: &str) -> Result<GreyImage, SceneError> {
    let fail = |message: String| SceneError::Image {
        path: source.to_string(),
        message,
    };
    let mut decoder = png::Decoder::new(input);
    decoder.set_transformations(png::Transformations::EXPAND);
    let info = decoder
        .read_header_info()
        .map_err(|e| fail(format!("not a readable PNG: {e}")))?;
    let (width, height) = (info.width, info.height);
    if width == 0 || height == 0 {
        return Err(fail(format!("image is empty ({width} x {height} pixels)")));
    }
    if width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(fail(format!(
            "image is {width} x {height} pixels; at most {MAX_IMAGE_SIDE} x {MAX_IMAGE_SIDE} is accepted"
        )));
    }
    let mut reader = decoder
        .read_info()
        .map_err(|e| fail(format!("not a readable PNG: {e}")))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| fail(format!("PNG data is corrupt: {e}")))?;
    let bytes_per_sample = match frame.bit_depth {
        png::BitDepth::Eight => 1,
        png::BitDepth::Sixteen => 2,
        other => return Err(fail(format!("unsupported bit depth {other:?}"))),
    };
    let colour = match frame.color_type {
        png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha => false,
        png::ColorType::Rgb | png::ColorType::Rgba => true,
        png::ColorType::Indexed => return Err(fail("palette was not expanded".to_string())),
    };
    let (w, h) = (frame.width as usize, frame.height as usize);
    let pixel_bytes = frame.color_type.samples() * bytes_per_sample;
    let mut pixels = Vec::with_capacity(w * h);
    for line in buf.chunks(frame.line_size.max(1)).take(h) {
        let Some(line) = line.get(..w * pixel_bytes) else {
            break;
        };
        for px in line.chunks_exact(pixel_bytes) {
            let mut s = [0.0f64; 4];
            let samples = px.chunks_exact(bytes_per_sample).map(|b| match b {
                [v] => f64::from(*v) / 255.0,
                [hi, lo] => f64::from(u16::from_be_bytes([*hi, *lo])) / 65535.0,
                _ => 0.0,
            });
            for (slot, v) in s.iter_mut().zip(samples) {
                *slot = v;
            }
            let grey = if colour {
                0.2126 * s[0] + 0.7152 * s[1] + 0.0722 * s[2]
            } else {
                s[0]
            };
            pixels.push(grey.clamp(0.0, 1.0) as f32);
        }
    }
    if pixels.len() != w * h {
        return Err(fail("PNG frame is truncated".to_string()));
    }
    Ok(GreyImage {
        width: w,
        height: h,
        pixels,
        source: source.to_string(),
    })
}

/// One reflecting object of the scene at a single range.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// The outline (or picture) in the target's own frame.
    pub shape: Shape,
    /// Where the shape's centre sits in the target plane.
    pub center_mm: [f64; 2],
    /// Range from the rig; decides the photon time of flight.
    pub distance_m: f64,
    /// Overall reflectance multiplier in [0, 1].
    pub reflectivity: f64,
    /// Counter-clockwise rotation about the centre.
    pub rotation_deg: f64,
    /// Uniform magnification applied to the shape's sizes.
    pub scale: f64,
}

impl Target {
    /// Reflectivity (0..=1 after multiplying by `reflectivity`) at a target-plane point; 0 outside
    /// the shape. Boundary points count as inside.
    pub fn reflectivity_at(&self, x_mm: f64, y_mm: f64) -> f64 {
        let [x, y] = self.to_local(x_mm, y_mm);
        let value = match &self.shape {
            Shape::Pentagram { radius_mm } => solid(inside_pentagram(x, y, *radius_mm)),
            Shape::Circle { radius_mm } => solid(x * x + y * y <= radius_mm * radius_mm),
            Shape::Triangle { side_mm } => solid(inside_triangle(x, y, *side_mm)),
            Shape::Rectangle {
                width_mm,
                height_mm,
            } => solid(x.abs() <= width_mm / 2.0 && y.abs() <= height_mm / 2.0),
            Shape::Image {
                width_mm,
                height_mm,
                image,
                clip,
            } => {
                let (hw, hh) = (width_mm / 2.0, height_mm / 2.0);
                let in_rect = x.abs() <= hw && y.abs() <= hh;
                let in_clip = match clip {
                    ImageClip::None => true,
                    ImageClip::Ellipse => (x / hw).powi(2) + (y / hh).powi(2) <= 1.0,
                };
                if in_rect && in_clip {
                    let col = (x + hw) / width_mm * image.width as f64 - 0.5;
                    let row = (hh - y) / height_mm * image.height as f64 - 0.5;
                    image.bilinear(col, row)
                } else {
                    0.0
                }
            }
        };
        value * self.reflectivity
    }

    /// Axis-aligned bounding box [xmin, ymin, xmax, ymax] in mm of the rotated, scaled shape (for
    /// culling).
    pub fn bounding_box_mm(&self) -> [f64; 4] {
        let [cx, cy] = self.center_mm;
        match self.outline() {
            Outline::Ellipse(a, b) => {
                let (s, c) = self.rotation_deg.to_radians().sin_cos();
                let hx = (a * c).hypot(b * s);
                let hy = (a * s).hypot(b * c);
                [cx - hx, cy - hy, cx + hx, cy + hy]
            }
            Outline::Polygon(vertices) => {
                let inf = f64::INFINITY;
                vertices.iter().fold([inf, inf, -inf, -inf], |b, &[x, y]| {
                    [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)]
                })
            }
        }
    }

    /// Largest distance from the origin (optical axis) of any point of the shape (for the "fully
    /// inside the field" check).
    pub fn max_radius_from_axis_mm(&self) -> f64 {
        match self.outline() {
            Outline::Ellipse(a, b) => ellipse_max_radius(self.center_mm, a, b, self.rotation_deg),
            // Distance from a point is convex, so over a polygon it peaks at a vertex.
            Outline::Polygon(vertices) => vertices
                .iter()
                .map(|[x, y]| x.hypot(*y))
                .fold(0.0, f64::max),
        }
    }

    /// Maps a target-plane point into the unrotated, unscaled frame of the shape.
    fn to_local(&self, x_mm: f64, y_mm: f64) -> [f64; 2] {
        let (dx, dy) = (x_mm - self.center_mm[0], y_mm - self.center_mm[1]);
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        [
            (c * dx + s * dy) / self.scale,
            (c * dy - s * dx) / self.scale,
        ]
    }

    /// The extent of the placed shape, in the two forms the geometry queries can handle exactly.
    fn outline(&self) -> Outline {
        let k = self.scale;
        let local: Vec<[f64; 2]> = match &self.shape {
            Shape::Circle { radius_mm: r } => return Outline::Ellipse(r * k, r * k),
            Shape::Image {
                width_mm: w,
                height_mm: h,
                clip: ImageClip::Ellipse,
                ..
            } => return Outline::Ellipse(w / 2.0 * k, h / 2.0 * k),
            // A star's notches lie inside the hull of its tips, so the tips suffice.
            Shape::Pentagram { radius_mm } => regular_vertices(5, *radius_mm),
            Shape::Triangle { side_mm } => regular_vertices(3, side_mm / 3f64.sqrt()),
            Shape::Rectangle {
                width_mm: w,
                height_mm: h,
            }
            | Shape::Image {
                width_mm: w,
                height_mm: h,
                ..
            } => {
                let (hw, hh) = (w / 2.0, h / 2.0);
                vec![[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]]
            }
        };
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        let [cx, cy] = self.center_mm;
        let world = local
            .into_iter()
            .map(|[x, y]| [cx + k * (c * x - s * y), cy + k * (s * x + c * y)]);
        Outline::Polygon(world.collect())
    }
}

/// What the bounding-box and radius queries need to know about a placed shape.
enum Outline {
    /// Scaled semi-axes along the shape's own x and y (rotation still to apply).
    Ellipse(f64, f64),
    /// Target-plane vertices whose convex hull contains the shape.
    Polygon(Vec<[f64; 2]>),
}

/// Solid shapes reflect uniformly, so inside/outside is all there is.
fn solid(inside: bool) -> f64 {
    if inside {
        1.0
    } else {
        0.0
    }
}

/// `n` points at `radius`, the first along +y, spaced evenly counter-clockwise.
fn regular_vertices(n: usize, radius: f64) -> Vec<[f64; 2]> {
    (0..n)
        .map(|k| {
            let angle = std::f64::consts::FRAC_PI_2 + std::f64::consts::TAU * k as f64 / n as f64;
            let (s, c) = angle.sin_cos();
            [radius * c, radius * s]
        })
        .collect()
}

/// Star polygon {5/2} test, exploiting its ten-fold mirror symmetry: fold the point's angle into
/// the wedge between a tip (angle 0 from +y) and the neighbouring notch (36 degrees), then
/// compare against the single edge that bounds that wedge.
fn inside_pentagram(x: f64, y: f64, radius: f64) -> bool {
    let rho = x.hypot(y);
    let wedge = 36f64.to_radians();
    let mut phi = x.atan2(y).abs() % (2.0 * wedge);
    if phi > wedge {
        phi = 2.0 * wedge - phi;
    }
    let inner = radius * 72f64.to_radians().cos() / wedge.cos();
    let (qx, qy) = (rho * phi.sin(), rho * phi.cos());
    let (vx, vy) = (inner * wedge.sin(), inner * wedge.cos());
    // Edge from the tip (0, radius) to the notch (vx, vy); the centre lies on its negative side.
    let cross = vx * (qy - radius) - (vy - radius) * qx;
    cross <= 0.0
}

/// Equilateral triangle with centroid at the origin and a vertex along +y: inside when the point
/// is within the inradius of all three edges.
fn inside_triangle(x: f64, y: f64, side: f64) -> bool {
    let inradius = side / (2.0 * 3f64.sqrt());
    let (c30, s30) = (3f64.sqrt() / 2.0, 0.5);
    -y <= inradius && c30 * x + s30 * y <= inradius && -c30 * x + s30 * y <= inradius
}

/// Farthest point of a (rotated, translated) ellipse from the origin. A circle has a closed form;
/// otherwise a dense sweep of the parameter is refined by a ternary search around the best sample.
fn ellipse_max_radius(center: [f64; 2], a: f64, b: f64, rotation_deg: f64) -> f64 {
    if a == b {
        return center[0].hypot(center[1]) + a;
    }
    let (s, c) = rotation_deg.to_radians().sin_cos();
    let dist = |t: f64| {
        let (st, ct) = t.sin_cos();
        let (lx, ly) = (a * ct, b * st);
        (center[0] + c * lx - s * ly).hypot(center[1] + s * lx + c * ly)
    };
    const SAMPLES: usize = 720;
    let step = std::f64::consts::TAU / SAMPLES as f64;
    let (mut best_t, mut best) = (0.0, dist(0.0));
    for i in 1..SAMPLES {
        let t = i as f64 * step;
        let d = dist(t);
        if d > best {
            (best_t, best) = (t, d);
        }
    }
    let (mut lo, mut hi) = (best_t - step, best_t + step);
    for _ in 0..60 {
        let (m1, m2) = (lo + (hi - lo) / 3.0, hi - (hi - lo) / 3.0);
        if dist(m1) < dist(m2) {
            lo = m1;
        } else {
            hi = m2;
        }
    }
    best.max(dist((lo + hi) / 2.0))
}

/// What stands in front of the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Label for reports: the built-in name or the file stem.
    pub name: String,
    /// The reflecting objects, 1 to 64 of them.
    pub targets: Vec<Target>,
    /// The instrument sections the scene file carried (`laser`, `receiver`, `detector`,
    /// `time_offset_ns`), `None` when it had none: a simulator without another instrument to go
    /// by uses these.
    pub instrument: Option<Instrument>,
}

impl Scene {
    /// Names accepted by [`Scene::builtin`], also used in error messages.
    pub const BUILTIN_NAMES: &'static [&'static str] =
        &["paper", "pentagram", "cameraman", "white-panel"];

    /// Parses the JSON scene format; image `path`s are relative to `base_dir` (absolute paths
    /// and `builtin:cameraman` are also accepted).
    pub fn from_json_str(json: &str, base_dir: &Path, name: &str) -> Result<Scene, SceneError> {
        let root: Value = serde_json::from_str(json).map_err(|e| SceneError::Parse {
            message: e.to_string(),
        })?;
        let Value::Object(root) = root else {
            return Err(SceneError::Parse {
                message: format!("expected a JSON object, found {}", type_name(&root)),
            });
        };
        let mut allowed = vec!["targets"];
        allowed.extend(r3dcgi_instrument::TOP_LEVEL_KEYS);
        check_keys::<SceneError>(&root, "", &allowed)?;
        let list = match root.get("targets") {
            None => return Err(missing("targets")),
            Some(Value::Array(list)) => list,
            Some(other) => return Err(wrong_type("targets", "an array of targets", other)),
        };
        if list.is_empty() || list.len() > MAX_TARGETS {
            return Err(SceneError::InvalidValue {
                field: "targets".to_string(),
                message: format!("must hold 1 to {MAX_TARGETS} targets, found {}", list.len()),
            });
        }
        let targets = list
            .iter()
            .enumerate()
            .map(|(i, v)| parse_target(v, &format!("targets[{i}]"), base_dir))
            .collect::<Result<Vec<_>, _>>()?;
        let has_instrument = r3dcgi_instrument::TOP_LEVEL_KEYS
            .iter()
            .any(|k| root.contains_key(*k));
        let instrument = if has_instrument {
            Some(Instrument::from_sections(&root).map_err(SceneError::from)?)
        } else {
            None
        };
        Ok(Scene {
            name: name.to_string(),
            targets,
            instrument,
        })
    }

    /// Reads a scene file; the scene is named after the file stem and images are looked up next
    /// to the file.
    pub fn from_file(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|e| SceneError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let base_dir = path.parent().unwrap_or(Path::new(""));
        let name = path
            .file_stem()
            .map_or_else(|| "scene".to_string(), |s| s.to_string_lossy().into_owned());
        Scene::from_json_str(&text, base_dir, &name)
    }

    /// The paper's scenes, available without any file so demos and tests are self-contained.
    pub fn builtin(name: &str) -> Result<Scene, SceneError> {
        let targets = match name {
            "paper" => vec![
                solid_target(Shape::Pentagram { radius_mm: 7.3 }, [-17.0, 17.0], 6.0, 0.7),
                solid_target(Shape::Circle { radius_mm: 10.0 }, [17.0, 17.0], 7.0, 0.6),
                solid_target(Shape::Triangle { side_mm: 20.0 }, [-17.0, -17.0], 8.0, 0.5),
                solid_target(
                    Shape::Rectangle {
                        width_mm: 20.0,
                        height_mm: 20.0,
                    },
                    [17.0, -17.0],
                    9.0,
                    0.4,
                ),
            ],
            "pentagram" => vec![Target {
                scale: 2.0,
                ..solid_target(Shape::Pentagram { radius_mm: 7.3 }, [0.0, 0.0], 6.0, 0.7)
            }],
            "cameraman" => {
                let image = GreyImage::from_png_bytes(CAMERAMAN_PNG, CAMERAMAN_SOURCE)?;
                let shape = Shape::Image {
                    width_mm: 50.0,
                    height_mm: 50.0,
                    image,
                    clip: ImageClip::Ellipse,
                };
                vec![solid_target(shape, [0.0, 0.0], 7.0, 1.0)]
            }
            "white-panel" => vec![white_panel_target(
                WHITE_PANEL_DISTANCE_M,
                WHITE_PANEL_REFLECTIVITY,
                WHITE_PANEL_HALF_SIZE_MM,
            )],
            _ => {
                return Err(SceneError::UnknownBuiltin {
                    name: name.to_string(),
                })
            }
        };
        Ok(Scene {
            name: name.to_string(),
            targets,
            instrument: None,
        })
    }

    /// "paper"|"pentagram"|"cameraman" -> builtin, anything else -> a file path (so a file with a
    /// built-in's name must be given with a directory, e.g. `./paper`).
    pub fn load(name_or_path: &str) -> Result<Scene, SceneError> {
        if Scene::BUILTIN_NAMES.contains(&name_or_path) {
            Scene::builtin(name_or_path)
        } else {
            Scene::from_file(Path::new(name_or_path))
        }
    }

    /// Serialise back to the JSON file format (all fields explicit, images by their source
    /// string) so a run's spec.json can record the exact scene; the instrument sections are
    /// written only when the scene has them.
    pub fn to_json(&self) -> Value {
        let mut out = Map::new();
        out.insert(
            "targets".into(),
            Value::Array(self.targets.iter().map(target_to_json).collect()),
        );
        if let Some(Value::Object(sections)) = self.instrument.as_ref().map(Instrument::to_json) {
            out.extend(sections);
        }
        Value::Object(out)
    }

    /// The scene's own instrument, or the default one when the scene has none.
    pub fn instrument_or_default(&self) -> Instrument {
        self.instrument.unwrap_or_default()
    }

    /// Distinct target distances, ascending (one time-of-flight peak each).
    pub fn distances_m(&self) -> Vec<f64> {
        let mut d: Vec<f64> = self.targets.iter().map(|t| t.distance_m).collect();
        d.sort_by(f64::total_cmp);
        d.dedup();
        d
    }
}

/// Distance of the built-in `white-panel`, m.
pub const WHITE_PANEL_DISTANCE_M: f64 = 6.0;
/// Reflectivity of the built-in `white-panel` (a diffuse reflectance standard is about 0.99).
pub const WHITE_PANEL_REFLECTIVITY: f64 = 0.99;
/// Half side of the built-in `white-panel`, mm: far larger than any field the DMD can project
/// (1024 mirrors at a few tenths of a mm), so the panel fills every layout's field.
pub const WHITE_PANEL_HALF_SIZE_MM: f64 = 500.0;

impl Scene {
    /// A flat Lambertian panel of `reflectivity` at `distance_m`, `2 half_size_mm` on a side,
    /// centred on the axis: the calibration target. Out-of-range values are refused naming the
    /// option, so a calibration never runs on a panel that cannot exist.
    pub fn white_panel(
        distance_m: f64,
        reflectivity: f64,
        half_size_mm: f64,
    ) -> Result<Scene, SceneError> {
        let bad = |field: &str, message: String| SceneError::InvalidValue {
            field: field.to_string(),
            message,
        };
        if !(distance_m.is_finite() && distance_m > 0.0) {
            return Err(bad(
                "distance_m",
                format!("must be a positive number of metres, got {distance_m}"),
            ));
        }
        if !(reflectivity.is_finite() && reflectivity > 0.0 && reflectivity <= 1.0) {
            return Err(bad(
                "reflectivity",
                format!("must be in (0, 1], got {reflectivity}"),
            ));
        }
        if !(half_size_mm.is_finite() && half_size_mm > 0.0) {
            return Err(bad(
                "half_size_mm",
                format!("must be a positive number of mm, got {half_size_mm}"),
            ));
        }
        let mut scene = Scene::builtin("white-panel")?;
        scene.targets = vec![white_panel_target(distance_m, reflectivity, half_size_mm)];
        Ok(scene)
    }
}

fn white_panel_target(distance_m: f64, reflectivity: f64, half_size_mm: f64) -> Target {
    let side = 2.0 * half_size_mm;
    solid_target(
        Shape::Rectangle {
            width_mm: side,
            height_mm: side,
        },
        [0.0, 0.0],
        distance_m,
        reflectivity,
    )
}

/// A built-in target with the defaults the paper uses (no rotation, unit scale).
fn solid_target(shape: Shape, center_mm: [f64; 2], distance_m: f64, reflectivity: f64) -> Target {
    Target {
        shape,
        center_mm,
        distance_m,
        reflectivity,
        rotation_deg: 0.0,
        scale: 1.0,
    }
}

fn target_to_json(t: &Target) -> Value {
    let mut v = match &t.shape {
        Shape::Pentagram { radius_mm: r } => json!({"shape": "pentagram", "radius_mm": r}),
        Shape::Circle { radius_mm: r } => json!({"shape": "circle", "radius_mm": r}),
        Shape::Triangle { side_mm: a } => json!({"shape": "triangle", "side_mm": a}),
        Shape::Rectangle {
            width_mm: w,
            height_mm: h,
        } => {
            json!({"shape": "rectangle", "width_mm": w, "height_mm": h})
        }
        Shape::Image {
            width_mm: w,
            height_mm: h,
            image,
            clip,
        } => {
            let clip = match clip {
                ImageClip::None => "none",
                ImageClip::Ellipse => "ellipse",
            };
            json!({"shape": "image", "width_mm": w, "height_mm": h, "path": image.source, "clip": clip})
        }
    };
    if let Value::Object(m) = &mut v {
        m.insert("center_mm".into(), json!(t.center_mm));
        m.insert("distance_m".into(), json!(t.distance_m));
        m.insert("reflectivity".into(), json!(t.reflectivity));
        m.insert("rotation_deg".into(), json!(t.rotation_deg));
        m.insert("scale".into(), json!(t.scale));
    }
    v
}

/// Accepted range of a number, also rendered into the error message.
#[derive(Clone, Copy)]
enum Bounds {
    /// Any finite value.
    Finite,
    /// `lo <= v <= hi`.
    Closed(f64, f64),
    /// `lo < v <= hi`.
    OpenLow(f64, f64),
}

impl Bounds {
    fn contains(self, v: f64) -> bool {
        match self {
            Bounds::Finite => v.is_finite(),
            Bounds::Closed(lo, hi) => lo <= v && v <= hi,
            Bounds::OpenLow(lo, hi) => lo < v && v <= hi,
        }
    }

    fn describe(self) -> String {
        match self {
            Bounds::Finite => "must be a finite number".to_string(),
            Bounds::Closed(lo, hi) => format!("must be in [{}, {}]", short(lo), short(hi)),
            Bounds::OpenLow(lo, hi) => format!("must be in ({}, {}]", short(lo), short(hi)),
        }
    }
}

/// Range shared by every length of a shape.
const SIZE: Bounds = Bounds::OpenLow(0.0, 10_000.0);

fn missing(field: &str) -> SceneError {
    SceneError::MissingField {
        field: field.to_string(),
    }
}

/// A JSON object being read, remembering its dotted path for error messages.
struct Fields<'a> {
    map: &'a Map<String, Value>,
    path: &'a str,
}

impl<'a> Fields<'a> {
    /// Checks that `value` is an object holding only `allowed` keys.
    fn new(value: &'a Value, path: &'a str, allowed: &[&str]) -> Result<Self, SceneError> {
        let Value::Object(map) = value else {
            return Err(wrong_type(path, "an object", value));
        };
        check_keys::<SceneError>(map, path, allowed)?;
        Ok(Fields { map, path })
    }

    /// A number within `bounds`; absent keys take `default`, or are an error without one.
    fn number(&self, key: &str, default: Option<f64>, bounds: Bounds) -> Result<f64, SceneError> {
        let field = join(self.path, key);
        let v = match (self.map.get(key), default) {
            (None, Some(d)) => return Ok(d),
            (None, None) => return Err(missing(&field)),
            (Some(v), _) => v,
        };
        let Some(x) = v.as_f64() else {
            return Err(wrong_type(&field, "a number", v));
        };
        if x.is_finite() && bounds.contains(x) {
            Ok(x)
        } else {
            Err(SceneError::InvalidValue {
                message: format!("{}, got {x}", bounds.describe()),
                field,
            })
        }
    }

    /// An optional string value.
    fn string(&self, key: &str) -> Result<Option<&'a str>, SceneError> {
        match self.map.get(key) {
            None => Ok(None),
            Some(Value::String(s)) => Ok(Some(s)),
            Some(other) => Err(wrong_type(&join(self.path, key), "a string", other)),
        }
    }
}

fn parse_target(value: &Value, path: &str, base_dir: &Path) -> Result<Target, SceneError> {
    let Value::Object(map) = value else {
        return Err(wrong_type(path, "a target object", value));
    };
    let shape_field = join(path, "shape");
    let shape_name = match map.get("shape") {
        None => return Err(missing(&shape_field)),
        Some(Value::String(s)) => s.as_str(),
        Some(other) => return Err(wrong_type(&shape_field, "a shape name", other)),
    };
    let extra: &[&str] = match shape_name {
        "pentagram" | "circle" => &["radius_mm"],
        "triangle" => &["side_mm"],
        "rectangle" => &["width_mm", "height_mm"],
        "image" => &["width_mm", "height_mm", "path", "clip"],
        other => {
            return Err(SceneError::InvalidValue {
                field: shape_field,
                message: format!("unknown shape `{other}`; expected one of {SHAPE_NAMES}"),
            })
        }
    };
    let allowed: Vec<&str> = COMMON_TARGET_KEYS.iter().chain(extra).copied().collect();
    let f = Fields::new(value, path, &allowed)?;
    let shape = match shape_name {
        "pentagram" => Shape::Pentagram {
            radius_mm: f.number("radius_mm", None, SIZE)?,
        },
        "circle" => Shape::Circle {
            radius_mm: f.number("radius_mm", None, SIZE)?,
        },
        "triangle" => Shape::Triangle {
            side_mm: f.number("side_mm", None, SIZE)?,
        },
        "rectangle" => Shape::Rectangle {
            width_mm: f.number("width_mm", None, SIZE)?,
            height_mm: f.number("height_mm", None, SIZE)?,
        },
        _ => parse_image_shape(&f, base_dir)?,
    };
    Ok(Target {
        shape,
        center_mm: parse_center(&f)?,
        distance_m: f.number("distance_m", None, Bounds::OpenLow(0.0, 10_000.0))?,
        reflectivity: f.number("reflectivity", Some(1.0), Bounds::Closed(0.0, 1.0))?,
        rotation_deg: f.number("rotation_deg", Some(0.0), Bounds::Finite)?,
        scale: f.number("scale", Some(1.0), Bounds::OpenLow(0.0, 100.0))?,
    })
}

fn parse_image_shape(f: &Fields<'_>, base_dir: &Path) -> Result<Shape, SceneError> {
    let width_mm = f.number("width_mm", None, SIZE)?;
    let height_mm = f.number("height_mm", None, SIZE)?;
    let path_field = join(f.path, "path");
    let path = f.string("path")?.ok_or_else(|| missing(&path_field))?;
    if path.is_empty() {
        return Err(SceneError::InvalidValue {
            field: path_field,
            message: "must name a PNG file".to_string(),
        });
    }
    let clip = match f.string("clip")? {
        None | Some("none") => ImageClip::None,
        Some("ellipse") => ImageClip::Ellipse,
        Some(other) => {
            return Err(SceneError::InvalidValue {
                field: join(f.path, "clip"),
                message: format!("unknown clip `{other}`; expected \"none\" or \"ellipse\""),
            })
        }
    };
    Ok(Shape::Image {
        width_mm,
        height_mm,
        image: load_image(path, base_dir)?,
        clip,
    })
}

/// Resolves an image path: the embedded photograph by name, otherwise a file relative to the
/// scene's directory. File paths are made absolute so a scene written back out by
/// [`Scene::to_json`] still finds its picture when read from somewhere else.
fn load_image(path: &str, base_dir: &Path) -> Result<GreyImage, SceneError> {
    if path == CAMERAMAN_SOURCE {
        return GreyImage::from_png_bytes(CAMERAMAN_PNG, CAMERAMAN_SOURCE);
    }
    if path.starts_with("builtin:") {
        return Err(SceneError::Image {
            path: path.to_string(),
            message: format!("no such built-in image; the only one is {CAMERAMAN_SOURCE}"),
        });
    }
    let p = Path::new(path);
    let joined: PathBuf = if p.is_absolute() {
        p.to_path_buf()
    } else {
        base_dir.join(p)
    };
    let resolved = std::path::absolute(&joined).unwrap_or(joined);
    GreyImage::from_png_file(&resolved)
}

fn parse_center(f: &Fields<'_>) -> Result<[f64; 2], SceneError> {
    let field = join(f.path, "center_mm");
    let items = match f.map.get("center_mm") {
        None => return Ok([0.0, 0.0]),
        Some(Value::Array(items)) if items.len() == 2 => items,
        Some(other) => return Err(wrong_type(&field, "an array of 2 numbers", other)),
    };
    let mut out = [0.0; 2];
    for (i, (slot, v)) in out.iter_mut().zip(items).enumerate() {
        match v.as_f64() {
            Some(x) if x.is_finite() => *slot = x,
            _ => return Err(wrong_type(&format!("{field}[{i}]"), "a finite number", v)),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn parse(json: &str) -> Result<Scene, SceneError> {
        Scene::from_json_str(json, Path::new("/nonexistent-scene-dir"), "t")
    }

    fn one(shape: Shape) -> Target {
        solid_target(shape, [0.0, 0.0], 5.0, 0.8)
    }

    fn err(json: &str) -> SceneError {
        parse(json).expect_err("scene should be rejected")
    }

    fn write_png(path: &Path, size: (u32, u32), kind: (png::ColorType, png::BitDepth), d: &[u8]) {
        let file = std::fs::File::create(path).expect("create png");
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), size.0, size.1);
        enc.set_color(kind.0);
        enc.set_depth(kind.1);
        let mut writer = enc.write_header().expect("png header");
        writer.write_image_data(d).expect("png data");
    }

    #[test]
    fn builtins_load_and_paper_layout_fits() {
        for name in Scene::BUILTIN_NAMES {
            let s = Scene::builtin(name).expect("builtin");
            assert_eq!(s.name, *name);
            assert_eq!(s.instrument, None);
        }
        let paper = Scene::load("paper").expect("paper");
        assert_eq!(paper.targets.len(), 4);
        assert_eq!(paper.distances_m(), vec![6.0, 7.0, 8.0, 9.0]);
        for t in &paper.targets {
            assert!(t.max_radius_from_axis_mm() < 40.0);
        }
        for (i, a) in paper.targets.iter().enumerate() {
            for b in &paper.targets[i + 1..] {
                let (p, q) = (a.bounding_box_mm(), b.bounding_box_mm());
                let overlap = p[0] < q[2] && q[0] < p[2] && p[1] < q[3] && q[1] < p[3];
                assert!(!overlap, "{p:?} overlaps {q:?}");
            }
        }
        let star = Scene::builtin("pentagram").expect("pentagram");
        assert!((star.targets[0].max_radius_from_axis_mm() - 14.6).abs() < 1e-9);
        let cam = Scene::builtin("cameraman").expect("cameraman");
        let t = &cam.targets[0];
        assert!((t.max_radius_from_axis_mm() - 25.0).abs() < 1e-9);
        assert_eq!(t.reflectivity_at(24.0, 24.0), 0.0, "corner is clipped away");
        assert!(t.reflectivity_at(0.0, 0.0) > 0.0);
        let Shape::Image { image, .. } = &t.shape else {
            panic!("cameraman must be an image target");
        };
        assert_eq!((image.width, image.height), (512, 512));
    }

    #[test]
    fn unknown_builtin_lists_names() {
        let e = Scene::builtin("lena").expect_err("unknown");
        assert_eq!(e.kind(), "unknown-builtin");
        assert!(e.to_string().contains("paper, pentagram, cameraman"));
    }

    #[test]
    fn solid_shapes_centre_and_far_outside() {
        let shapes = [
            Shape::Pentagram { radius_mm: 7.3 },
            Shape::Circle { radius_mm: 10.0 },
            Shape::Triangle { side_mm: 20.0 },
            Shape::Rectangle {
                width_mm: 20.0,
                height_mm: 10.0,
            },
        ];
        for shape in shapes {
            let t = Target {
                center_mm: [3.0, -4.0],
                ..one(shape)
            };
            assert_eq!(t.reflectivity_at(3.0, -4.0), 0.8);
            assert_eq!(t.reflectivity_at(100.0, 100.0), 0.0);
            assert_eq!(t.reflectivity_at(3.0, -40.0), 0.0);
        }
    }

    #[test]
    fn pentagram_tips_notches_and_rotation() {
        let r = 10.0;
        let t = one(Shape::Pentagram { radius_mm: r });
        let polar = |t: &Target, rho: f64, deg: f64| {
            let (s, c) = deg.to_radians().sin_cos();
            t.reflectivity_at(rho * c, rho * s)
        };
        assert_eq!(t.reflectivity_at(0.0, 0.95 * r), 0.8, "upper tip");
        assert_eq!(t.reflectivity_at(0.0, 1.05 * r), 0.0, "beyond the tip");
        assert_eq!(polar(&t, 0.95 * r, 162.0), 0.8, "next tip");
        assert_eq!(polar(&t, 0.6 * r, 126.0), 0.0, "between two tips");
        assert_eq!(polar(&t, 0.3 * r, 126.0), 0.8, "inner pentagon");
        let notch = r * 72f64.to_radians().cos() / 36f64.to_radians().cos();
        assert_eq!(polar(&t, 0.99 * notch, 198.0), 0.8, "just inside a notch");
        assert_eq!(polar(&t, 1.01 * notch, 198.0), 0.0, "just outside a notch");
        let turned = Target {
            rotation_deg: 36.0,
            ..t.clone()
        };
        assert_eq!(turned.reflectivity_at(0.0, 0.95 * r), 0.0, "notch");
        assert_eq!(turned.reflectivity_at(0.0, 0.3 * r), 0.8);
        assert_eq!(polar(&turned, 0.95 * r, 126.0), 0.8, "tip at 126");
    }

    #[test]
    fn scale_doubles_extent() {
        let t = Target {
            scale: 2.0,
            center_mm: [1.0, 0.0],
            ..one(Shape::Circle { radius_mm: 5.0 })
        };
        assert_eq!(t.reflectivity_at(10.9, 0.0), 0.8);
        assert_eq!(t.reflectivity_at(11.1, 0.0), 0.0);
        let b = t.bounding_box_mm();
        assert!((b[2] - b[0] - 20.0).abs() < 1e-12 && (b[3] - b[1] - 20.0).abs() < 1e-12);
        assert!((t.max_radius_from_axis_mm() - 11.0).abs() < 1e-12);
    }

    #[test]
    fn triangle_points_up_and_boxes_rotate() {
        let side = 12.0;
        let circum = side / 3f64.sqrt();
        let t = one(Shape::Triangle { side_mm: side });
        assert_eq!(t.reflectivity_at(0.0, 0.95 * circum), 0.8);
        assert_eq!(t.reflectivity_at(0.0, -0.95 * circum), 0.0);
        assert_eq!(t.reflectivity_at(0.4 * side, -0.45 * circum), 0.8, "corner");
        let b = t.bounding_box_mm();
        assert!((b[3] - circum).abs() < 1e-12 && (b[1] + circum / 2.0).abs() < 1e-12);
        let square = Target {
            rotation_deg: 45.0,
            ..one(Shape::Rectangle {
                width_mm: 2.0,
                height_mm: 2.0,
            })
        };
        let b = square.bounding_box_mm();
        assert!((b[2] - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(square.reflectivity_at(1.3, 0.0), 0.8, "a rotated corner");
        let ellipse = Target {
            rotation_deg: 90.0,
            center_mm: [0.0, 10.0],
            ..one(Shape::Image {
                width_mm: 8.0,
                height_mm: 2.0,
                image: GreyImage {
                    width: 1,
                    height: 1,
                    pixels: vec![1.0],
                    source: "x".into(),
                },
                clip: ImageClip::Ellipse,
            })
        };
        let b = ellipse.bounding_box_mm();
        assert!((b[0] + 1.0).abs() < 1e-12 && (b[3] - 14.0).abs() < 1e-12);
        assert!((ellipse.max_radius_from_axis_mm() - 14.0).abs() < 1e-9);
    }

    #[test]
    fn image_bilinear_row_zero_on_top() {
        use png::{BitDepth as B, ColorType as G};
        let dir = tempfile::tempdir().expect("tempdir");
        let px = [0u8, 255, 51, 102];
        write_png(
            &dir.path().join("tiny.png"),
            (2, 2),
            (G::Grayscale, B::Eight),
            &px,
        );
        let json = r#"{"targets": [{"shape": "image", "path": "tiny.png", "width_mm": 2,
            "height_mm": 2, "distance_m": 3, "reflectivity": 0.5}]}"#;
        let s = Scene::from_json_str(json, dir.path(), "img").expect("image scene");
        let t = &s.targets[0];
        let near = |x: f64, y: f64, v: f64| (t.reflectivity_at(x, y) - 0.5 * v).abs() < 1e-6;
        assert!(near(-0.5, 0.5, 0.0), "top left");
        assert!(near(0.5, 0.5, 1.0), "top right");
        assert!(near(-0.5, -0.5, 0.2), "bottom left");
        assert!(near(0.5, -0.5, 0.4), "bottom right");
        assert!(near(0.0, 0.0, 0.4), "centre averages all four");
        assert!(near(-0.9, 0.9, 0.0), "edge clamps");
        assert_eq!(t.reflectivity_at(1.1, 0.0), 0.0);
        let back = serde_json::to_string(&s.to_json()).expect("json");
        let again = Scene::from_json_str(&back, Path::new("/elsewhere"), "img").expect("again");
        assert_eq!(again, s);
    }

    #[test]
    fn png_depths_colour_and_size_limits() {
        use png::{BitDepth as B, ColorType as G};
        let dir = tempfile::tempdir().expect("tempdir");
        let p16 = dir.path().join("g16.png");
        write_png(&p16, (1, 1), (G::Grayscale, B::Sixteen), &[0x80, 0x00]);
        let g = GreyImage::from_png_file(&p16).expect("16 bit");
        assert!((f64::from(g.pixels[0]) - 32768.0 / 65535.0).abs() < 1e-6);
        let rgb = dir.path().join("rgb.png");
        write_png(&rgb, (1, 1), (G::Rgba, B::Eight), &[255, 0, 0, 7]);
        let g = GreyImage::from_png_file(&rgb).expect("rgba");
        assert!((f64::from(g.pixels[0]) - 0.2126).abs() < 1e-6);
        let low = dir.path().join("g1.png");
        write_png(&low, (8, 1), (G::Grayscale, B::One), &[0b1010_0000]);
        let g = GreyImage::from_png_file(&low).expect("1 bit");
        assert_eq!(g.pixels, vec![1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let wide = dir.path().join("wide.png");
        write_png(&wide, (9000, 1), (G::Grayscale, B::Eight), &[0; 9000]);
        let e = GreyImage::from_png_file(&wide).expect_err("too wide");
        assert!(e.kind() == "image" && e.to_string().contains("8192"), "{e}");
        let e = GreyImage::from_png_bytes(b"not a png", "junk").expect_err("junk");
        assert_eq!(e.kind(), "image");
    }

    /// One case per line: error kind, text the message must contain, scene JSON. `C` stands for
    /// a valid circle target's fields.
    const ERROR_CASES: &str = r#"
        unknown-field | `colour`                 | {"targets": [{C}], "colour": 1}
        unknown-field | `targets[0].radus_mm`    | {"targets": [{"shape": "pentagram", "radus_mm": 5, "distance_m": 6}]}
        unknown-field | `detector.gain`          | {"targets": [{C}], "detector": {"gain": 2}}
        unknown-field | `targets[0].side_mm`     | {"targets": [{C, "side_mm": 3}]}
        unknown-field | `targets[1].bogus`       | {"targets": [{C}, {C, "bogus": 3}]}
        missing-field | `targets[0].distance_m`  | {"targets": [{"shape": "circle", "radius_mm": 5}]}
        missing-field | `targets[0].radius_mm`   | {"targets": [{"shape": "circle", "distance_m": 5}]}
        missing-field | `targets[0].shape`       | {"targets": [{"distance_m": 5}]}
        missing-field | `targets`                | {"laser": {}}
        invalid-value | `targets[0].reflectivity`| {"targets": [{C, "reflectivity": 1.5}]}
        invalid-value | `targets[0].scale`       | {"targets": [{C, "scale": "abc"}]}
        invalid-value | (0, 10000]               | {"targets": [{C, "radius_mm": -1}]}
        invalid-value | `targets[0].shape`       | {"targets": [{C, "shape": "hexagon"}]}
        invalid-value | `targets[0].center_mm`   | {"targets": [{C, "center_mm": [1]}]}
        invalid-value | `targets[0].center_mm[1]`| {"targets": [{C, "center_mm": [1, "a"]}]}
        invalid-value | integer                  | {"targets": [{C}], "detector": {"saturation_counts_per_bin": 2.5}}
        invalid-value | [1e-7, 1e-4] m, got 0   | {"targets": [{C}], "laser": {"wavelength_m": 0}}
        invalid-value | `receiver`               | {"targets": [{C}], "receiver": 3}
        invalid-value | `targets`                | {"targets": []}
        invalid-value | `targets[0].clip`        | {"targets": [{"shape": "image", "path": "x.png", "clip": "box", "width_mm": 1, "height_mm": 1, "distance_m": 1}]}
        io            | gone.png                 | {"targets": [{"shape": "image", "path": "gone.png", "width_mm": 1, "height_mm": 1, "distance_m": 1}]}
        image         | builtin:nope             | {"targets": [{"shape": "image", "path": "builtin:nope", "width_mm": 1, "height_mm": 1, "distance_m": 1}]}
        parse         | line 1 column            | {"targets": [{"shape": "circle",
        parse         | object                   | [1, 2]
    "#;

    #[test]
    fn every_error_class() {
        let circle = r#""shape": "circle", "radius_mm": 5, "distance_m": 7"#;
        for line in ERROR_CASES.lines().filter(|l| !l.trim().is_empty()) {
            let mut cols = line.splitn(3, '|').map(str::trim);
            let (kind, needle) = (cols.next().expect("kind"), cols.next().expect("needle"));
            let json = cols.next().expect("json").replace('C', circle);
            let e = err(&json);
            assert_eq!(e.kind(), kind, "{json} -> {e}");
            assert!(e.to_string().contains(needle), "{json} -> {e}");
        }
        let e = err(&format!(
            r#"{{"targets": [{{{circle}, "reflectivity": 1.5}}]}}"#
        ));
        let SceneError::InvalidValue { field, message } = e else {
            panic!("expected InvalidValue");
        };
        assert_eq!(field, "targets[0].reflectivity");
        assert!(message.contains("[0, 1]"), "{message}");
        let e = Scene::load("/nonexistent-dir/scene.json").expect_err("no file");
        assert_eq!(e.kind(), "io");
    }

    #[test]
    fn defaults_fill_partial_sections() {
        let s = parse(
            r#"{"targets": [{"shape": "triangle", "side_mm": 4, "distance_m": 2.5}],
                "laser": {"waist_mm": 10}, "detector": {"saturation_counts_per_bin": 1e3}}"#,
        )
        .expect("scene");
        let i = s.instrument.expect("the scene has instrument sections");
        assert_eq!(i.laser.waist_mm, 10.0);
        assert_eq!(i.laser.pulse_energy_j, Laser::default().pulse_energy_j);
        assert_eq!(i.receiver, Receiver::default());
        assert_eq!(i.detector.saturation_counts_per_bin, 1000);
        assert_eq!(i.time_offset_s, 0.0);
        // Without any section there is no instrument; the new keys are read too.
        let bare = parse(r#"{"targets": [{"shape": "circle", "radius_mm": 4, "distance_m": 2}]}"#)
            .expect("bare");
        assert_eq!(bare.instrument, None);
        assert_eq!(bare.instrument_or_default(), Instrument::default());
        assert!(!bare
            .to_json()
            .as_object()
            .expect("object")
            .contains_key("laser"));
        let shifted = parse(
            r#"{"targets": [{"shape": "circle", "radius_mm": 4, "distance_m": 2}],
                "time_offset_ns": 0.4, "laser": {"center_mm": [3, 0]}}"#,
        )
        .expect("shifted");
        let i = shifted.instrument.expect("instrument");
        assert_eq!(i.laser.center_mm, [3.0, 0.0]);
        assert!((i.time_offset_s - 0.4e-9).abs() < 1e-21);
        let again = parse(&shifted.to_json().to_string()).expect("round trip");
        assert_eq!(again.instrument.map(|i| i.laser), Some(i.laser));
        let t = &s.targets[0];
        assert_eq!(
            (t.center_mm, t.reflectivity, t.rotation_deg, t.scale),
            ([0.0, 0.0], 1.0, 0.0, 1.0)
        );
    }

    #[test]
    fn round_trips_and_file_loading() {
        for name in ["paper", "pentagram", "cameraman"] {
            let s = Scene::builtin(name).expect("builtin");
            let text = serde_json::to_string_pretty(&s.to_json()).expect("json");
            let back = Scene::from_json_str(&text, Path::new("."), name).expect("reparse");
            assert_eq!(back, s, "{name}");
        }
        let cam = Scene::builtin("cameraman").expect("cameraman").to_json();
        assert_eq!(cam["targets"][0]["path"], "builtin:cameraman");
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("my-scene.json");
        let mut s = Scene::builtin("paper").expect("paper");
        s.targets[1].rotation_deg = 12.5;
        s.targets[1].distance_m = 6.0;
        std::fs::write(&file, s.to_json().to_string()).expect("write");
        let loaded = Scene::load(&file.display().to_string()).expect("load file");
        assert_eq!(loaded.name, "my-scene");
        assert_eq!(loaded.targets, s.targets);
        assert_eq!(loaded.distances_m(), vec![6.0, 8.0, 9.0]);
    }

    /// Scalars biased towards plausible values, so generated scenes often get deep into parsing.
    fn leaf() -> impl Strategy<Value = Value> {
        let words = [
            "circle",
            "pentagram",
            "triangle",
            "rectangle",
            "image",
            "ellipse",
            "none",
        ];
        let odd_words = ["builtin:cameraman", "builtin:x", "", "abc"];
        prop_oneof![
            6 => (0.01..60.0f64).prop_map(|f| json!(f)),
            3 => prop::sample::select(words.to_vec()).prop_map(|s| json!(s)),
            1 => prop::sample::select(odd_words.to_vec()).prop_map(|s| json!(s)),
            1 => Just(Value::Null),
            1 => any::<bool>().prop_map(Value::Bool),
            1 => any::<i64>().prop_map(|i| json!(i)),
            1 => prop_oneof![-1e4..1e4f64, Just(1e300), Just(-1e-300)].prop_map(|f| json!(f)),
        ]
    }

    /// Objects whose keys come from `keys` and whose values are leaves or short arrays of them.
    fn keyed_object(keys: &'static [&'static str]) -> impl Strategy<Value = Value> {
        let value = leaf().prop_recursive(2, 8, 3, |inner| {
            prop::collection::vec(inner, 0..3).prop_map(Value::Array)
        });
        prop::collection::btree_map(prop::sample::select(keys), value, 0..6)
            .prop_map(|m| Value::Object(m.into_iter().map(|(k, v)| (k.to_string(), v)).collect()))
    }

    const TARGET_KEYS: &[&str] = &[
        "center_mm",
        "reflectivity",
        "rotation_deg",
        "scale",
        "radius_mm",
        "side_mm",
        "width_mm",
        "height_mm",
        "path",
        "clip",
        "bogus",
    ];
    const LASER_KEYS: &[&str] = &[
        "pulse_energy_j",
        "wavelength_m",
        "pulse_sigma_s",
        "waist_mm",
    ];
    const DETECTOR_KEYS: &[&str] = &["jitter_sigma_ps", "saturation_counts_per_bin", "x"];

    /// Any valid shape kind with arbitrary sizes, including an elliptically clipped image.
    fn any_shape() -> impl Strategy<Value = Shape> {
        let size = 0.1..20.0f64;
        prop_oneof![
            size.clone()
                .prop_map(|radius_mm| Shape::Pentagram { radius_mm }),
            size.clone()
                .prop_map(|radius_mm| Shape::Circle { radius_mm }),
            size.clone().prop_map(|side_mm| Shape::Triangle { side_mm }),
            (size.clone(), size.clone()).prop_map(|(width_mm, height_mm)| Shape::Rectangle {
                width_mm,
                height_mm
            }),
            (size.clone(), size, any::<bool>()).prop_map(|(width_mm, height_mm, clipped)| {
                let image = GreyImage {
                    width: 2,
                    height: 1,
                    pixels: vec![0.5, 1.0],
                    source: "synthetic".into(),
                };
                let clip = if clipped {
                    ImageClip::Ellipse
                } else {
                    ImageClip::None
                };
                Shape::Image {
                    width_mm,
                    height_mm,
                    image,
                    clip,
                }
            }),
        ]
    }

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(s in "\\PC*", t in "[\\[\\]{}\":,0-9a-z_. -]{0,80}") {
            let _ = parse(&s);
            let _ = parse(&t);
        }

        #[test]
        fn arbitrary_scene_objects_never_panic(
            mut targets in prop::collection::vec(keyed_object(TARGET_KEYS), 0..4),
            shapes in prop::collection::vec(prop_oneof![
                4 => prop::sample::select(vec!["circle", "pentagram", "triangle", "rectangle", "image"])
                    .prop_map(|s| json!(s)),
                1 => leaf(),
            ], 4),
            distance in leaf(),
            laser in keyed_object(LASER_KEYS),
            detector in keyed_object(DETECTOR_KEYS),
            x in -100.0..100.0f64,
            y in -100.0..100.0f64,
        ) {
            // Every target gets a (usually valid) shape and a distance so that parsing gets past
            // the first checks; the first target's distance is arbitrary.
            for (t, shape) in targets.iter_mut().zip(shapes) {
                if let Value::Object(m) = t {
                    m.insert("shape".into(), shape);
                    m.insert("distance_m".into(), json!(3.5));
                }
            }
            if let Some(Value::Object(m)) = targets.first_mut() {
                m.insert("distance_m".into(), distance);
            }
            let doc = json!({"targets": targets, "laser": laser, "detector": detector});
            if let Ok(scene) = parse(&doc.to_string()) {
                for t in &scene.targets {
                    let v = t.reflectivity_at(x, y);
                    prop_assert!((0.0..=1.0).contains(&v));
                    let _ = (t.bounding_box_mm(), t.max_radius_from_axis_mm());
                }
            }
        }

        #[test]
        fn reflecting_points_lie_inside_box_and_radius(
            shape in any_shape(),
            center in prop::array::uniform2(-30.0..30.0f64),
            rotation_deg in -360.0..360.0f64,
            scale in 0.1..4.0f64,
            offsets in prop::collection::vec(prop::array::uniform2(-50.0..50.0f64), 32),
        ) {
            let t = Target { shape, center_mm: center, distance_m: 5.0, reflectivity: 0.9, rotation_deg, scale };
            let b = t.bounding_box_mm();
            let r = t.max_radius_from_axis_mm();
            for [dx, dy] in offsets {
                let (x, y) = (center[0] + dx / 4.0, center[1] + dy / 4.0);
                let v = t.reflectivity_at(x, y);
                prop_assert!((0.0..=0.9).contains(&v));
                if v > 0.0 {
                    let eps = 1e-9;
                    prop_assert!(b[0] - eps <= x && x <= b[2] + eps && b[1] - eps <= y && y <= b[3] + eps);
                    prop_assert!(x.hypot(y) <= r + eps, "{x},{y} beyond {r}");
                }
            }
        }
    }
}

#[cfg(test)]
mod white_panel_tests {
    use super::*;

    #[test]
    fn the_white_panel_is_one_flat_target_filling_any_field() {
        let s = Scene::load("white-panel").expect("built-in");
        assert_eq!(s.targets.len(), 1);
        let t = &s.targets[0];
        assert_eq!(t.distance_m, WHITE_PANEL_DISTANCE_M);
        assert_eq!(t.reflectivity_at(0.0, 0.0), WHITE_PANEL_REFLECTIVITY);
        // The largest field: all 1024 columns at 1 mm per mirror still lie on the panel.
        assert_eq!(t.reflectivity_at(499.0, -499.0), WHITE_PANEL_REFLECTIVITY);
        let s = Scene::white_panel(4.5, 0.5, 80.0).expect("panel");
        assert_eq!(s.name, "white-panel");
        assert_eq!(s.distances_m(), vec![4.5]);
        assert_eq!(s.targets[0].reflectivity_at(79.0, 79.0), 0.5);
        assert_eq!(s.targets[0].reflectivity_at(81.0, 0.0), 0.0);
    }

    #[test]
    fn impossible_panels_are_refused_naming_the_option() {
        for (d, r, h, field) in [
            (0.0, 0.9, 100.0, "distance_m"),
            (f64::NAN, 0.9, 100.0, "distance_m"),
            (5.0, 0.0, 100.0, "reflectivity"),
            (5.0, 1.5, 100.0, "reflectivity"),
            (5.0, 0.9, -1.0, "half_size_mm"),
        ] {
            match Scene::white_panel(d, r, h) {
                Err(SceneError::InvalidValue { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{d} {r} {h}: {other:?}"),
            }
        }
    }
}
