//! Fault injection for the emulators (and one for the simulated devices): what goes wrong, and
//! at which pattern.
//!
//! Each emulator counts its own per-pattern operations (the D4100 its frame uploads, the pulser
//! its triggers, the detector its histograms) and asks the plan whether a fault is due. A fault
//! fires once, except an unplug, which lasts: a device that is gone stays gone.

use std::str::FromStr;
use std::sync::{Arc, Mutex};

/// A fault an emulator can produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Fault {
    /// The D4100 disappears from the bus (every later transfer fails with "no device").
    UsbDisconnect,
    /// One USB transfer never completes.
    UsbTimeout,
    /// One USB transfer is answered with a stall.
    UsbStall,
    /// The pulser does not answer one command.
    SerialTimeout,
    /// The pulser answers one command with garbage.
    SerialGarbled,
    /// The pulser answers one command with half a line.
    SerialPartial,
    /// The pulser reports an instrument error (`?n` on the BNC 575, an `LERR?` code on the DG645).
    PulserError,
    /// The serial adapter of the pulser disappears.
    SerialDisconnect,
    /// One detector frame arrives with a bad CRC.
    FrameCrc,
    /// One detector frame is lost.
    FrameDrop,
    /// The detector saturates on one pattern.
    FrameSaturate,
    /// The detector does not send one frame.
    FrameTimeout,
    /// The simulated detector panics while reading one pattern: a stand-in for a bug, so the
    /// daemon's panic path (rig made safe, stored histograms kept) can be exercised. Simulated
    /// backend only.
    EnginePanic,
    /// The simulated pulser does not complete one disarm: it answers with the timeout a serial
    /// driver reports when the unit's reply never comes, and the outputs stay as they were.
    /// Simulated backend only; the pattern is the number of bursts fired so far.
    DisarmTimeout,
    /// The simulated DMD does not complete one park (a timeout, mirrors unchanged). Simulated
    /// backend only; the pattern is the number of bursts fired so far.
    ParkTimeout,
    /// The simulated detector does not complete one configure (a timeout, axis unchanged).
    /// Simulated backend only; the pattern is the number of bursts fired so far.
    ConfigureTimeout,
}

impl Fault {
    /// Every fault with its command-line name.
    pub const ALL: [(Fault, &'static str); 16] = [
        (Fault::UsbDisconnect, "usb-disconnect"),
        (Fault::UsbTimeout, "usb-timeout"),
        (Fault::UsbStall, "usb-stall"),
        (Fault::SerialTimeout, "serial-timeout"),
        (Fault::SerialGarbled, "serial-garbled"),
        (Fault::SerialPartial, "serial-partial"),
        (Fault::PulserError, "pulser-error"),
        (Fault::SerialDisconnect, "serial-disconnect"),
        (Fault::FrameCrc, "frame-crc"),
        (Fault::FrameDrop, "frame-drop"),
        (Fault::FrameSaturate, "frame-saturate"),
        (Fault::FrameTimeout, "frame-timeout"),
        (Fault::EnginePanic, "engine-panic"),
        (Fault::DisarmTimeout, "disarm-timeout"),
        (Fault::ParkTimeout, "park-timeout"),
        (Fault::ConfigureTimeout, "configure-timeout"),
    ];

    /// Names the detector faults had before the detector protocol was named: the faults were
    /// `tbd-*` then. Labs may still have them in scripts, run requests or stored run specs, so
    /// they are still read; only the names in [`Fault::ALL`] are ever written.
    pub const OLD_NAMES: [(Fault, &'static str); 4] = [
        (Fault::FrameCrc, "tbd-crc"),
        (Fault::FrameDrop, "tbd-drop"),
        (Fault::FrameSaturate, "tbd-saturate"),
        (Fault::FrameTimeout, "tbd-timeout"),
    ];

    /// The fault a command-line name stands for: a current name, or one of the
    /// [`Fault::OLD_NAMES`].
    pub fn from_name(name: &str) -> Option<Fault> {
        Self::ALL
            .iter()
            .chain(Self::OLD_NAMES.iter())
            .find(|(_, n)| *n == name)
            .map(|(f, _)| *f)
    }

    /// The command-line name.
    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(f, _)| *f == self)
            .map_or("unknown", |(_, n)| n)
    }

    /// Whether the fault acts on the simulated devices (the others act on the emulators).
    pub fn acts_on_simulated_devices(self) -> bool {
        matches!(
            self,
            Fault::EnginePanic
                | Fault::DisarmTimeout
                | Fault::ParkTimeout
                | Fault::ConfigureTimeout
        )
    }

    /// Whether the fault lasts once it has happened.
    pub fn is_permanent(self) -> bool {
        matches!(self, Fault::UsbDisconnect | Fault::SerialDisconnect)
    }
}

/// One fault at one pattern, as given on the command line: `usb-disconnect@50`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Injection {
    /// The fault.
    pub fault: Fault,
    /// The 0-based pattern at which it happens.
    pub at_pattern: u64,
}

impl FromStr for Injection {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (name, at) = s
            .split_once('@')
            .ok_or_else(|| format!("`{s}`: expected FAULT@PATTERN, e.g. usb-disconnect@50"))?;
        let fault = Fault::from_name(name).ok_or_else(|| {
            let names: Vec<&str> = Fault::ALL.iter().map(|(_, n)| *n).collect();
            format!("unknown fault `{name}`; one of {}", names.join(", "))
        })?;
        let at_pattern = at
            .parse()
            .map_err(|_| format!("`{s}`: pattern `{at}` is not a whole number"))?;
        Ok(Injection { fault, at_pattern })
    }
}

impl std::fmt::Display for Injection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}@{}", self.fault.name(), self.at_pattern)
    }
}

/// The faults planned for one run, shared by the emulators.
#[derive(Debug, Clone, Default)]
pub struct FaultPlan {
    inner: Arc<Mutex<Vec<(Injection, bool)>>>,
}

impl FaultPlan {
    /// A plan with these injections.
    pub fn new(injections: &[Injection]) -> Self {
        Self {
            inner: Arc::new(Mutex::new(injections.iter().map(|&i| (i, false)).collect())),
        }
    }

    /// A plan with no fault.
    pub fn none() -> Self {
        Self::default()
    }

    /// Whether one of `faults` is due at `pattern`: a one-shot fault is due at its pattern only
    /// and is then used up; a permanent one is due from its pattern on.
    pub fn due(&self, faults: &[Fault], pattern: u64) -> Option<Fault> {
        let mut list = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        for (inj, fired) in list.iter_mut() {
            if !faults.contains(&inj.fault) {
                continue;
            }
            if inj.fault.is_permanent() && pattern >= inj.at_pattern {
                *fired = true;
                return Some(inj.fault);
            }
            if !*fired && pattern == inj.at_pattern {
                *fired = true;
                return Some(inj.fault);
            }
        }
        None
    }

    /// Whether a permanent fault among `faults` has already happened (a gone device stays gone,
    /// whatever pattern is asked about).
    pub fn gone(&self, faults: &[Fault]) -> bool {
        let list = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        list.iter()
            .any(|(inj, fired)| *fired && inj.fault.is_permanent() && faults.contains(&inj.fault))
    }

    /// The injections of the plan.
    pub fn injections(&self) -> Vec<Injection> {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(i, _)| *i)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn injections_parse_and_fire_once() {
        let i: Injection = "frame-crc@20".parse().expect("valid");
        assert_eq!(
            i,
            Injection {
                fault: Fault::FrameCrc,
                at_pattern: 20
            }
        );
        assert_eq!(i.to_string(), "frame-crc@20");
        assert!("frame-crc".parse::<Injection>().is_err());
        assert!("bogus@1"
            .parse::<Injection>()
            .expect_err("unknown")
            .contains("usb-disconnect"));
        assert!("frame-crc@x".parse::<Injection>().is_err());
        let plan = FaultPlan::new(&[i, "usb-disconnect@5".parse().expect("valid")]);
        assert_eq!(plan.due(&[Fault::FrameCrc], 19), None);
        assert_eq!(plan.due(&[Fault::FrameCrc], 20), Some(Fault::FrameCrc));
        assert_eq!(plan.due(&[Fault::FrameCrc], 20), None, "one-shot");
        assert_eq!(plan.due(&[Fault::UsbDisconnect], 4), None);
        assert!(!plan.gone(&[Fault::UsbDisconnect]));
        assert_eq!(
            plan.due(&[Fault::UsbDisconnect], 5),
            Some(Fault::UsbDisconnect)
        );
        assert_eq!(
            plan.due(&[Fault::UsbDisconnect], 9),
            Some(Fault::UsbDisconnect),
            "permanent"
        );
        assert!(plan.gone(&[Fault::UsbDisconnect]));
    }

    #[test]
    fn old_detector_fault_names_are_read_and_the_new_ones_written() {
        let expected = [
            ("tbd-crc@3", Fault::FrameCrc, "frame-crc@3"),
            ("tbd-drop@3", Fault::FrameDrop, "frame-drop@3"),
            ("tbd-saturate@3", Fault::FrameSaturate, "frame-saturate@3"),
            ("tbd-timeout@3", Fault::FrameTimeout, "frame-timeout@3"),
        ];
        for (old, fault, new) in expected {
            let from_old: Injection = old.parse().expect("old name still accepted");
            assert_eq!(from_old.fault, fault, "{old}");
            assert_eq!(from_old.at_pattern, 3, "{old}");
            assert_eq!(from_old.to_string(), new, "written with the new name");
            let from_new: Injection = new.parse().expect("new name");
            assert_eq!(from_new, from_old, "{old} and {new} mean the same fault");
        }
        // The old names are aliases only: no fault is written under one, and none is offered in
        // the list an unknown name gets.
        for (fault, old) in Fault::OLD_NAMES {
            assert_ne!(fault.name(), old);
        }
        let listed = "bogus@1".parse::<Injection>().expect_err("unknown");
        assert!(listed.contains("frame-crc"), "{listed}");
        assert!(!listed.contains("tbd-"), "{listed}");
    }
}
