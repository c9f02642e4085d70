//! Finding the devices the drivers can use: the D4100 on USB and serial ports for the pulsers,
//! each with the reason it cannot be opened when it cannot.

use serde::Serialize;

/// USB vendor id of Texas Instruments.
pub const TI_VENDOR_ID: u16 = 0x0451;
/// The D4100's FX2 before its firmware is loaded.
pub const D4100_PID_BOOTLOADER: u16 = 0xAF32;
/// The D4100 with its firmware running.
pub const D4100_PID_RUNNING: u16 = 0xAF33;

/// One device found on this machine.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FoundDevice {
    /// `usb` or `serial`.
    pub bus: &'static str,
    /// What r3dcgi would use it as (`dmd` for a D4100; `serial-port` for a port that may hold a
    /// pulser: which one answers is known only after `*IDN?`).
    pub candidate: &'static str,
    /// USB bus/address (`usb 3-7`) or the serial port path.
    pub location: String,
    /// USB vendor id, if known.
    pub vid: Option<u16>,
    /// USB product id, if known.
    pub pid: Option<u16>,
    /// USB serial number, if known.
    pub serial_number: Option<String>,
    /// Product or manufacturer strings, if known.
    pub description: Option<String>,
    /// Whether the device could be opened now.
    pub usable: bool,
    /// Why it cannot be opened (permissions, in use, needs firmware), if it cannot.
    pub reason: Option<String>,
}

/// Lists D4100s on USB and every serial port, trying to open each so that the reason a device is
/// unusable is known before a run needs it.
pub fn list_devices() -> Vec<FoundDevice> {
    let mut out = list_usb();
    out.extend(list_serial());
    out
}

fn list_usb() -> Vec<FoundDevice> {
    // An explicit context: the global one panics when libusb cannot start (no USB on a
    // container or CI machine), and a missing bus is a finding to report, not a crash.
    let devices = match rusb::Context::new().and_then(|ctx| rusb::UsbContext::devices(&ctx)) {
        Ok(d) => d,
        Err(e) => {
            return vec![FoundDevice {
                bus: "usb",
                candidate: "dmd",
                location: "usb".into(),
                vid: None,
                pid: None,
                serial_number: None,
                description: None,
                usable: false,
                reason: Some(format!(
                    "cannot enumerate USB devices (is /dev/bus/usb present?): {e}"
                )),
            }]
        }
    };
    let mut out = Vec::new();
    for dev in devices.iter() {
        let Ok(desc) = dev.device_descriptor() else {
            continue;
        };
        if desc.vendor_id() != TI_VENDOR_ID
            || !matches!(desc.product_id(), D4100_PID_BOOTLOADER | D4100_PID_RUNNING)
        {
            continue;
        }
        let location = format!("usb {}-{}", dev.bus_number(), dev.address());
        let (usable, reason, serial_number) = match dev.open() {
            Ok(handle) => {
                let serial = handle.read_serial_number_string_ascii(&desc).ok();
                if desc.product_id() == D4100_PID_BOOTLOADER {
                    (false, Some("FX2 without firmware (0451:af32): give the firmware file so the driver can load it".to_owned()), serial)
                } else {
                    (true, None, serial)
                }
            }
            Err(e) => (false, Some(usb_open_reason(e)), None),
        };
        out.push(FoundDevice {
            bus: "usb",
            candidate: "dmd",
            location,
            vid: Some(desc.vendor_id()),
            pid: Some(desc.product_id()),
            serial_number,
            description: Some("DLP Discovery 4100".into()),
            usable,
            reason,
        });
    }
    out
}

/// Why libusb refused to open a device, in words an operator can act on.
pub fn usb_open_reason(e: rusb::Error) -> String {
    match e {
        rusb::Error::Access => "permission denied: install deploy/99-r3dcgi.rules (0451:af32/af33) and add the user to its group".into(),
        rusb::Error::Busy => "in use by another program or driver".into(),
        rusb::Error::NoDevice => "unplugged while being opened".into(),
        other => format!("cannot open: {other}"),
    }
}

fn list_serial() -> Vec<FoundDevice> {
    let ports = match tokio_serial::available_ports() {
        Ok(p) => p,
        Err(e) => {
            return vec![FoundDevice {
                bus: "serial",
                candidate: "serial-port",
                location: "serial".into(),
                vid: None,
                pid: None,
                serial_number: None,
                description: None,
                usable: false,
                reason: Some(format!("cannot enumerate serial ports: {e}")),
            }]
        }
    };
    ports
        .into_iter()
        .map(|p| {
            let (vid, pid, serial_number, description) = match &p.port_type {
                tokio_serial::SerialPortType::UsbPort(u) => (
                    Some(u.vid),
                    Some(u.pid),
                    u.serial_number.clone(),
                    u.product.clone().or_else(|| u.manufacturer.clone()),
                ),
                _ => (None, None, None, None),
            };
            // Opening (exclusively) and closing again tells permission and in-use problems apart
            // from a port that is merely idle.
            let probe = tokio_serial::new(&p.port_name, 9600)
                .timeout(std::time::Duration::from_millis(50))
                .open();
            let (usable, reason) = match probe {
                Ok(_) => (true, None),
                Err(e) => (false, Some(serial_open_reason(&e))),
            };
            FoundDevice {
                bus: "serial",
                candidate: "serial-port",
                location: p.port_name,
                vid,
                pid,
                serial_number,
                description,
                usable,
                reason,
            }
        })
        .collect()
}

/// Why a serial port could not be opened, in words an operator can act on.
pub fn serial_open_reason(e: &tokio_serial::Error) -> String {
    match e.kind() {
        tokio_serial::ErrorKind::NoDevice => format!("in use or unplugged: {e}"),
        tokio_serial::ErrorKind::Io(std::io::ErrorKind::PermissionDenied) => {
            "permission denied: add the user to the dialout group or install the udev rules".into()
        }
        _ => format!("cannot open: {e}"),
    }
}
