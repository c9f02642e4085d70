//! Opening the real devices from their selectors, shared by the daemon's device manager
//! ([`crate::daemon::hardware`]) and the bring-up commands of the `r3dcgi` binary, so that a lab
//! that brings a device up with `r3dcgi dmd|pulser|detector` opens it exactly as a run will.
//!
//! Everything here checks a selector before anything is opened, so a typo is reported once with
//! the expected form instead of failing every connect attempt.

use std::time::Duration;

use r3dcgi_drivers::d4100::protocol::usb::{PID_LOADER, PID_RUNNING, VID};
use r3dcgi_drivers::d4100::{D4100Options, D4100};
use r3dcgi_drivers::histogram_frame::{self, HistogramFrameDetector};
use r3dcgi_drivers::pulser_serial::protocol::Dialect;
use r3dcgi_drivers::pulser_serial::{default_baud, SerialPulser};
use r3dcgi_drivers::serial::SerialSelector;
use r3dcgi_drivers::tttr::{TttrOptions, TttrSource};
use r3dcgi_drivers::{BucketDetector, DetectorError, DmdError, PulserError};

use crate::daemon::config::{DetectorSource, DeviceSelector};

/// Reply deadline of the pulser driver. The instruments answer within tens of milliseconds
/// (a DG645 `*IDN?` at 9600 baud is the slowest, about 60 ms); the margin absorbs a loaded host.
pub const PULSER_REPLY_TIMEOUT: Duration = Duration::from_millis(500);

/// Reply deadline of the histogram-frame detector driver for one command (the driver adds a
/// histogram's transmit time on top); twice what the protocol asks a device to meet.
pub const DETECTOR_REPLY_TIMEOUT: Duration = Duration::from_millis(500);

/// The D4100 driver's own connect deadline: inside the device manager's connect deadline (with
/// room for the driver's reply grace), so a slow board fails with the driver's message rather
/// than a bare timeout.
pub const DMD_CONNECT_BUDGET: Duration = Duration::from_secs(9);

/// Model names shown in the status, per role and pulser dialect.
pub const DMD_MODEL: &str = "D4100";
/// The BNC 575's model name in statuses.
pub const BNC575_MODEL: &str = "BNC 575";
/// The DG645's model name in statuses.
pub const DG645_MODEL: &str = "DG645";
/// The histogram-frame detector's model name in statuses.
pub const HISTOGRAM_FRAME_MODEL: &str = "histogram-frame detector";
/// A TTTR (PicoQuant PTU) detector's model name in statuses.
pub const TTTR_MODEL: &str = "TTTR stream (PTU)";

/// Prefix of a detector selector that names a PicoQuant TTTR (PTU) source instead of a serial
/// port: `tttr:FILE`, `tttr:/dev/stdin` (a pipe) or `tttr:tcp://HOST:PORT`.
pub const TTTR_PREFIX: &str = "tttr:";

/// The D4100's serial number from a `usb:0451:af33[:SERIAL]` selector (0451:af32, the board
/// before its firmware is loaded, names the same board and is accepted too).
pub fn dmd_serial(selector: &str) -> Result<Option<String>, String> {
    let parsed: SerialSelector = selector.parse()?;
    match parsed {
        SerialSelector::Usb { vid, pid, serial }
            if vid == VID && (pid == PID_RUNNING || pid == PID_LOADER) =>
        {
            Ok(serial)
        }
        SerialSelector::Usb { vid, pid, .. } => Err(format!(
            "`{selector}` names USB device {vid:04x}:{pid:04x}, but the D4100 is \
             {VID:04x}:{PID_RUNNING:04x} ({VID:04x}:{PID_LOADER:04x} before its firmware is \
             loaded): expected usb:{VID:04x}:{PID_RUNNING:04x}[:SERIAL]"
        )),
        SerialSelector::Path(_) => Err(format!(
            "`{selector}` is a path, but the D4100 is on USB: expected \
             usb:{VID:04x}:{PID_RUNNING:04x}[:SERIAL]"
        )),
    }
}

/// The driver options of the D4100 under the manager: the driver's defaults, with a connect
/// deadline inside the manager's.
pub fn dmd_options() -> D4100Options {
    D4100Options {
        connect_timeout: DMD_CONNECT_BUDGET,
        ..D4100Options::default()
    }
}

/// Opens the D4100 named by a `usb:0451:af33[:SERIAL]` selector through libusb.
pub async fn open_dmd(serial: Option<String>) -> Result<D4100, DmdError> {
    D4100::open_usb(serial, dmd_options()).await
}

/// Port, dialect and baud rate of the configured pulser, checked up front so that a typo is
/// reported once instead of failing every connect attempt.
pub fn pulser_plan(sel: &DeviceSelector) -> Result<(SerialSelector, Dialect, u32), String> {
    let port: SerialSelector = sel.selector.parse()?;
    let dialect = match sel.model.as_deref() {
        None | Some("bnc575") => Dialect::Bnc575 { echo: false },
        Some("dg645") => Dialect::Dg645,
        Some(other) => {
            return Err(format!(
                "unknown pulser model `{other}`: expected bnc575 or dg645"
            ))
        }
    };
    let baud = serial_baud(sel.baud, default_baud(dialect))?;
    Ok((port, dialect, baud))
}

/// The model name for the status; an unknown model is reported by [`pulser_plan`].
pub fn pulser_model(sel: &DeviceSelector) -> &'static str {
    match sel.model.as_deref() {
        Some("dg645") => DG645_MODEL,
        _ => BNC575_MODEL,
    }
}

/// Connects the serial pulser driver to the port of a [`pulser_plan`].
pub async fn open_pulser(
    port: &SerialSelector,
    dialect: Dialect,
    baud: u32,
) -> Result<SerialPulser, PulserError> {
    SerialPulser::connect(port, dialect, baud, PULSER_REPLY_TIMEOUT).await
}

/// Port and baud rate of the configured histogram-frame detector, checked up front.
pub fn detector_plan(sel: &DeviceSelector) -> Result<(SerialSelector, u32), String> {
    let port: SerialSelector = sel.selector.parse()?;
    let baud = serial_baud(sel.baud, histogram_frame::DEFAULT_BAUD)?;
    Ok((port, baud))
}

/// Connects the histogram-frame detector driver to the port of a [`detector_plan`].
pub async fn open_detector(
    port: &SerialSelector,
    baud: u32,
) -> Result<HistogramFrameDetector, DetectorError> {
    HistogramFrameDetector::connect(port, baud, DETECTOR_REPLY_TIMEOUT).await
}

/// The configured detector's data source: `[devices.detector]` read and checked (see
/// [`DeviceSelector::detector_source`]), with the histogram-frame detector's line speed
/// resolved to its factory rate when none is configured.
pub fn configured_detector(sel: &DeviceSelector) -> Result<DetectorSource, String> {
    let source = sel
        .detector_source("devices.detector")
        .map_err(|e| e.to_string())?;
    Ok(match source {
        DetectorSource::HistogramFrame { port, baud } => DetectorSource::HistogramFrame {
            port,
            baud: Some(serial_baud(baud, histogram_frame::DEFAULT_BAUD)?),
        },
        tttr @ DetectorSource::Tttr { .. } => tttr,
    })
}

/// The model name of a configured detector, for statuses.
pub fn detector_model(source: &DetectorSource) -> &'static str {
    match source {
        DetectorSource::HistogramFrame { .. } => HISTOGRAM_FRAME_MODEL,
        DetectorSource::Tttr { .. } => TTTR_MODEL,
    }
}

/// Opens a configured detector: the histogram-frame driver on its port, or the TTTR source
/// (file, pipe or TCP stream) with the configured stream options.
pub async fn open_configured_detector(
    source: &DetectorSource,
) -> Result<Box<dyn BucketDetector>, DetectorError> {
    match source {
        DetectorSource::HistogramFrame { port, baud } => {
            let baud = baud.unwrap_or(histogram_frame::DEFAULT_BAUD);
            Ok(Box::new(open_detector(port, baud).await?))
        }
        DetectorSource::Tttr { source, options } => {
            Ok(Box::new(TttrSource::open(source, options.clone()).await?))
        }
    }
}

/// The TTTR source named by a `tttr:...` detector selector, or `None` for a serial selector.
/// An empty source is refused, so `tttr:` alone does not open the current directory.
pub fn tttr_spec(selector: &str) -> Result<Option<&str>, String> {
    match selector.strip_prefix(TTTR_PREFIX) {
        None => Ok(None),
        Some("") => Err(format!(
            "`{selector}` names no TTTR source: expected {TTTR_PREFIX}FILE, \
             {TTTR_PREFIX}/dev/stdin or {TTTR_PREFIX}tcp://HOST:PORT"
        )),
        Some(spec) => Ok(Some(spec)),
    }
}

/// Opens a TTTR source (PTU file, pipe or TCP stream) cut into patterns at `marker_mask`.
pub async fn open_tttr(spec: &str, marker_mask: u8) -> Result<TttrSource, DetectorError> {
    TttrSource::open(spec, TttrOptions::new(marker_mask)).await
}

/// The configured rate, else the instrument's factory one; zero is refused because the port
/// would open and then never talk.
pub fn serial_baud(configured: Option<u32>, default: u32) -> Result<u32, String> {
    match configured {
        Some(0) => Err("baud must be positive".into()),
        Some(b) => Ok(b),
        None => Ok(default),
    }
}

/// Name of the lock file, in the daemon's data directory, that whoever drives the real rig
/// holds: `r3dcgi serve` on the hardware backend for as long as it runs, `r3dcgi acquire` on
/// hardware for its one run. One lock for the whole rig rather than one per device, because a
/// run needs all three devices and a half-shared rig (the DMD with one process, the pulser with
/// another) could emit with nobody owning the make-safe.
pub const RIG_LOCK_FILE: &str = "rig.lock";

/// The rig's lock (see [`RIG_LOCK_FILE`]), held until dropped. The lock is the operating
/// system's advisory file lock, so a process that dies releases it without leaving a stale
/// file behind to clean up.
#[derive(Debug)]
pub struct RigLock {
    _file: std::fs::File,
    path: std::path::PathBuf,
}

impl RigLock {
    /// The lock file.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

/// Takes the rig's lock in `data_dir` for `holder` (e.g. `r3dcgi serve`), or says who holds it.
/// Never waits: a second process is refused at once, naming the holder the lock file records.
pub fn lock_rig(data_dir: &std::path::Path, holder: &str) -> Result<RigLock, crate::Error> {
    use std::io::{Read as _, Seek as _, Write as _};
    std::fs::create_dir_all(data_dir).map_err(|e| crate::Error::io(data_dir, e))?;
    let path = data_dir.join(RIG_LOCK_FILE);
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| crate::Error::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut who = String::new();
            let _ = file.read_to_string(&mut who);
            let who = who.trim();
            return Err(crate::Error::Rig {
                message: format!(
                    "the rig is in use: {} holds {} (stop it, or send the run to it over its API)",
                    if who.is_empty() {
                        "another process"
                    } else {
                        who
                    },
                    path.display()
                ),
            });
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(crate::Error::io(&path, e)),
    }
    // Record the holder for whoever is refused next; the lock, not this text, is what counts.
    let note = format!("{holder} (pid {})\n", std::process::id());
    let recorded = file
        .set_len(0)
        .and_then(|()| file.rewind())
        .and_then(|()| file.write_all(note.as_bytes()));
    if let Err(e) = recorded {
        tracing::warn!("{}: cannot record the holder: {e}", path.display());
    }
    Ok(RigLock { _file: file, path })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rig_lock_refuses_a_second_holder_and_names_the_first() {
        let dir = tempfile::tempdir().expect("tempdir");
        let first = lock_rig(dir.path(), "r3dcgi serve").expect("first lock");
        let refused = lock_rig(dir.path(), "r3dcgi acquire").expect_err("held");
        let message = refused.to_string();
        assert!(message.contains("r3dcgi serve"), "{message}");
        assert!(message.contains(RIG_LOCK_FILE), "{message}");
        assert_eq!(refused.kind(), "rig-unavailable");
        drop(first);
        lock_rig(dir.path(), "r3dcgi acquire").expect("free again once released");
    }

    #[test]
    fn only_the_d4100_usb_id_is_accepted() {
        assert_eq!(dmd_serial("usb:0451:af33"), Ok(None));
        assert_eq!(dmd_serial("usb:0451:AF33:B1"), Ok(Some("B1".into())));
        assert_eq!(dmd_serial("usb:0451:af32"), Ok(None));
        let wrong = dmd_serial("usb:0403:6001").expect_err("not a D4100");
        assert!(
            wrong.contains("0403:6001") && wrong.contains("0451:af33"),
            "{wrong}"
        );
        assert!(dmd_serial("/dev/ttyUSB0").is_err());
        assert!(dmd_serial("usb:zz").is_err());
    }

    #[test]
    fn pulser_models_pick_dialect_and_baud() {
        let sel = |model: Option<&str>, baud| DeviceSelector {
            selector: "/dev/ttyUSB0".into(),
            baud,
            model: model.map(str::to_owned),
            ..DeviceSelector::default()
        };
        let (_, d, b) = pulser_plan(&sel(None, None)).expect("default");
        assert_eq!((d, b), (Dialect::Bnc575 { echo: false }, 38_400));
        let (_, d, b) = pulser_plan(&sel(Some("dg645"), None)).expect("dg645");
        assert_eq!((d, b), (Dialect::Dg645, 9_600));
        let (_, _, b) = pulser_plan(&sel(Some("dg645"), Some(115_200))).expect("baud");
        assert_eq!(b, 115_200);
        assert!(pulser_plan(&sel(Some("tek"), None)).is_err());
        assert!(pulser_plan(&sel(None, Some(0))).is_err());
        assert_eq!(pulser_model(&sel(Some("dg645"), None)), DG645_MODEL);
    }

    #[test]
    fn tttr_selectors_are_told_from_serial_ones() {
        assert_eq!(tttr_spec("/dev/ttyUSB1"), Ok(None));
        assert_eq!(tttr_spec("usb:0403:6001"), Ok(None));
        assert_eq!(tttr_spec("tttr:run.ptu"), Ok(Some("run.ptu")));
        assert_eq!(
            tttr_spec("tttr:tcp://10.0.0.2:6000"),
            Ok(Some("tcp://10.0.0.2:6000"))
        );
        assert!(tttr_spec("tttr:").is_err());
    }
}
