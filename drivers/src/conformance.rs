//! One conformance suite for the device traits: the rules every backend of [`Dmd`], [`Pulser`]
//! and [`BucketDetector`] must keep, checked through the trait alone.
//!
//! There is one function per trait ([`check_dmd`], [`check_pulser`], [`check_detector`]) and
//! one for a device that never answers ([`check_silent`]). Each backend's tests call the same
//! functions on their own devices: the simulated ones, the real drivers on the emulators, and
//! (with the `hardware-tests` feature) the real instruments. A rule that holds for one backend
//! and not for another is then a failing test, not a surprise on the rig.
//!
//! The rules:
//! - **state**: a DMD refuses to show before anything was loaded, a pulser refuses to fire
//!   before it is armed, a detector refuses to return a histogram for a pattern it was not
//!   acquiring; each refusal has the kind [`ErrorKind::State`] and changes nothing.
//! - **idempotent safety**: [`Dmd::park`] and [`Pulser::disarm`] succeed twice in a row and
//!   leave the device safe (the pulser reports it cannot emit); configuring twice with the same
//!   settings succeeds.
//! - **deadlines**: every call returns within the deadline given to the suite; a call to a
//!   device that never answers ends within its deadline with [`ErrorKind::Timeout`].
//! - **error kinds**: a setting out of range is [`ErrorKind::InvalidSetting`] (before anything
//!   reaches the device), arming an unconfigured pulser or reconfiguring an armed one is
//!   [`ErrorKind::InvalidSetting`] naming the setting that is missing or in the way.
//!
//! The checks expect a device as it is after opening: nothing loaded, nothing configured. A
//! check that would make a real laser emit runs only when the caller allows emission.

use crate::describe::DeviceRole;
use crate::detector::{BinSettings, BucketDetector, DetectorError};
use crate::dmd::{Dmd, DmdError};
use crate::error::ErrorKind;
use crate::pulser::{Pulser, PulserError, PulserSettings};
use r3dcgi_firmware_protocols::DmdFrame;
use std::future::Future;
use std::time::Duration;

/// A rule a device broke.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{device} breaks `{rule}`: {detail}")]
pub struct Violation {
    /// The device's role.
    pub device: DeviceRole,
    /// The rule, as named in the module documentation (e.g. `show-before-load`).
    pub rule: &'static str,
    /// What happened instead.
    pub detail: String,
}

/// The rules a device passed, in the order checked, so a caller can see that a check ran and
/// was not skipped.
pub type Passed = Vec<&'static str>;

fn violation(device: DeviceRole, rule: &'static str, detail: impl Into<String>) -> Violation {
    Violation {
        device,
        rule,
        detail: detail.into(),
    }
}

/// Runs `fut` under `deadline`: a device that does not answer in time breaks `rule`.
async fn within<T>(
    device: DeviceRole,
    rule: &'static str,
    operation: &str,
    deadline: Duration,
    fut: impl Future<Output = T>,
) -> Result<T, Violation> {
    tokio::time::timeout(deadline, fut).await.map_err(|_| {
        violation(
            device,
            rule,
            format!(
                "{operation} did not return within {:.3} s",
                deadline.as_secs_f64()
            ),
        )
    })
}

/// `result` must be a success.
fn ok<T, E: std::fmt::Display>(
    device: DeviceRole,
    rule: &'static str,
    operation: &str,
    result: Result<T, E>,
) -> Result<T, Violation> {
    result.map_err(|e| violation(device, rule, format!("{operation} failed: {e}")))
}

/// `result` must be a refusal of kind `want`.
fn refused<T, E: std::fmt::Display>(
    device: DeviceRole,
    rule: &'static str,
    operation: &str,
    result: Result<T, E>,
    kind_of: impl Fn(&E) -> ErrorKind,
    want: ErrorKind,
) -> Result<(), Violation> {
    match result {
        Ok(_) => Err(violation(
            device,
            rule,
            format!("{operation} was accepted; expected a `{want}` refusal"),
        )),
        Err(e) if kind_of(&e) == want => Ok(()),
        Err(e) => Err(violation(
            device,
            rule,
            format!(
                "{operation} was refused with kind `{}` ({e}); expected `{want}`",
                kind_of(&e)
            ),
        )),
    }
}

/// Checks a freshly opened DMD: nothing can be shown before a load (unless it holds a pattern
/// sequence, which a park rewinds and a show then plays), loading, showing and parking work
/// within `deadline` each, and parking twice is fine.
pub async fn check_dmd(dmd: &mut dyn Dmd, deadline: Duration) -> Result<Passed, Violation> {
    const ROLE: DeviceRole = DeviceRole::Dmd;
    let kind = |e: &DmdError| e.kind();
    let mut passed = Passed::new();
    let info = dmd.describe();
    if info.role != ROLE {
        return Err(violation(
            ROLE,
            "describe-role",
            format!("describes itself as {}", info.role),
        ));
    }
    passed.push("describe-role");

    let rule = "show-before-load";
    let shown = within(ROLE, rule, "show_loaded", deadline, dmd.show_loaded()).await?;
    if dmd.pattern_sequence().is_some() {
        // The capability's promise: a show without any upload plays the stored sequence.
        ok(ROLE, rule, "show_loaded of the stored sequence", shown)?;
    } else {
        refused(
            ROLE,
            rule,
            "show_loaded before any load_frame",
            shown,
            kind,
            ErrorKind::State,
        )?;
    }
    passed.push(rule);

    let rule = "park-idempotent";
    for n in ["first park", "second park"] {
        let r = within(ROLE, rule, n, deadline, dmd.park()).await?;
        ok(ROLE, rule, n, r)?;
    }
    passed.push(rule);

    let rule = "load-show-park";
    let frame = DmdFrame::dark();
    let r = within(ROLE, rule, "load_frame", deadline, dmd.load_frame(&frame)).await?;
    ok(ROLE, rule, "load_frame", r)?;
    let r = within(ROLE, rule, "show_loaded", deadline, dmd.show_loaded()).await?;
    ok(ROLE, rule, "show_loaded after load_frame", r)?;
    let r = within(ROLE, rule, "park", deadline, dmd.park()).await?;
    ok(ROLE, rule, "park after show", r)?;
    let r = within(ROLE, rule, "park", deadline, dmd.park()).await?;
    ok(ROLE, rule, "second park after show", r)?;
    passed.push(rule);
    Ok(passed)
}

/// What [`check_pulser`] may do with the instrument.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PulserChecks {
    /// Settings the pulser accepts (a software trigger, so that arming alone emits nothing).
    pub settings: PulserSettings,
    /// Whether the suite may arm and fire: on a real rig only with the laser blocked.
    pub allow_emission: bool,
    /// Deadline of every call; a fire's burst must fit in it.
    pub deadline: Duration,
}

/// Checks a freshly opened pulser: disarming twice leaves it unable to emit, a fire before
/// arming is refused as [`ErrorKind::State`], an out-of-range setting is
/// [`ErrorKind::InvalidSetting`], configuring twice is fine, and (with emission allowed) arm,
/// fire and disarm follow the rules, with reconfiguring an armed pulser refused.
pub async fn check_pulser(
    pulser: &mut dyn Pulser,
    checks: &PulserChecks,
) -> Result<Passed, Violation> {
    const ROLE: DeviceRole = DeviceRole::Pulser;
    let kind = |e: &PulserError| e.kind();
    let d = checks.deadline;
    let mut passed = Passed::new();
    let info = pulser.describe();
    if info.role != ROLE {
        return Err(violation(
            ROLE,
            "describe-role",
            format!("describes itself as {}", info.role),
        ));
    }
    passed.push("describe-role");

    let rule = "disarm-idempotent";
    for n in ["first disarm", "second disarm"] {
        let r = within(ROLE, rule, n, d, pulser.disarm()).await?;
        ok(ROLE, rule, n, r)?;
    }
    if pulser.is_armed() {
        return Err(violation(ROLE, rule, "still armed after two disarms"));
    }
    let status = within(ROLE, rule, "emission_status", d, pulser.emission_status()).await?;
    let status = ok(ROLE, rule, "emission_status", status)?;
    if status.can_emit {
        return Err(violation(
            ROLE,
            rule,
            format!("reports it can emit after disarm: {}", status.reason),
        ));
    }
    passed.push(rule);

    let rule = "fire-before-arm";
    let r = within(ROLE, rule, "fire", d, pulser.fire()).await?;
    refused(ROLE, rule, "fire while disarmed", r, kind, ErrorKind::State)?;
    passed.push(rule);

    if checks.allow_emission {
        // Refused by the driver before anything is sent; only checked where a driver bug
        // could not put light on a target.
        let rule = "arm-before-configure";
        let r = within(ROLE, rule, "arm", d, pulser.arm()).await?;
        let refusal = refused(
            ROLE,
            rule,
            "arm before configure",
            r,
            kind,
            ErrorKind::InvalidSetting,
        );
        if refusal.is_err() {
            let _ = tokio::time::timeout(d, pulser.disarm()).await;
        }
        refusal?;
        passed.push(rule);
    }

    let rule = "invalid-setting";
    let bad = PulserSettings {
        pulses_per_trigger: 0,
        ..checks.settings
    };
    let r = within(ROLE, rule, "configure", d, pulser.configure(&bad)).await?;
    refused(
        ROLE,
        rule,
        "configure with 0 pulses per trigger",
        r,
        kind,
        ErrorKind::InvalidSetting,
    )?;
    passed.push(rule);

    let rule = "configure-idempotent";
    for n in ["first configure", "second configure"] {
        let r = within(ROLE, rule, n, d, pulser.configure(&checks.settings)).await?;
        ok(ROLE, rule, n, r)?;
    }
    passed.push(rule);

    if checks.allow_emission {
        let rule = "arm-fire-disarm";
        let outcome = arm_fire_disarm(pulser, checks, kind).await;
        // Whatever happened, the pulser ends disarmed.
        let _ = tokio::time::timeout(d, pulser.disarm()).await;
        outcome?;
        passed.push(rule);
    }
    Ok(passed)
}

async fn arm_fire_disarm(
    pulser: &mut dyn Pulser,
    checks: &PulserChecks,
    kind: impl Fn(&PulserError) -> ErrorKind + Copy,
) -> Result<(), Violation> {
    const ROLE: DeviceRole = DeviceRole::Pulser;
    let rule = "arm-fire-disarm";
    let d = checks.deadline;
    let r = within(ROLE, rule, "arm", d, pulser.arm()).await?;
    ok(ROLE, rule, "arm after configure", r)?;
    if !pulser.is_armed() {
        return Err(violation(ROLE, rule, "not armed after arm"));
    }
    let r = within(
        ROLE,
        rule,
        "configure",
        d,
        pulser.configure(&checks.settings),
    )
    .await?;
    refused(
        ROLE,
        rule,
        "configure while armed",
        r,
        kind,
        ErrorKind::InvalidSetting,
    )?;
    let r = within(ROLE, rule, "fire", d, pulser.fire()).await?;
    ok(ROLE, rule, "fire while armed", r)?;
    for n in ["disarm after fire", "second disarm after fire"] {
        let r = within(ROLE, rule, n, d, pulser.disarm()).await?;
        ok(ROLE, rule, n, r)?;
    }
    let r = within(ROLE, rule, "fire", d, pulser.fire()).await?;
    refused(ROLE, rule, "fire after disarm", r, kind, ErrorKind::State)
}

/// Checks a freshly opened detector on the time axis `bins` (one it accepts): an axis out of
/// range is [`ErrorKind::InvalidSetting`], configuring twice is fine, a histogram for a pattern
/// that was not begun (or another than the one begun) is refused as [`ErrorKind::State`], and
/// a begun pattern's histogram has the configured bins.
pub async fn check_detector(
    detector: &mut dyn BucketDetector,
    bins: &BinSettings,
    deadline: Duration,
) -> Result<Passed, Violation> {
    const ROLE: DeviceRole = DeviceRole::Detector;
    let kind = |e: &DetectorError| e.kind();
    let d = deadline;
    let mut passed = Passed::new();
    let info = detector.describe();
    if info.role != ROLE {
        return Err(violation(
            ROLE,
            "describe-role",
            format!("describes itself as {}", info.role),
        ));
    }
    passed.push("describe-role");

    let rule = "invalid-setting";
    let bad = BinSettings { bins: 0, ..*bins };
    let r = within(ROLE, rule, "configure", d, detector.configure(&bad)).await?;
    refused(
        ROLE,
        rule,
        "configure with 0 bins",
        r,
        kind,
        ErrorKind::InvalidSetting,
    )?;
    passed.push(rule);

    let rule = "configure-idempotent";
    for n in ["first configure", "second configure"] {
        let r = within(ROLE, rule, n, d, detector.configure(bins)).await?;
        ok(ROLE, rule, n, r)?;
    }
    passed.push(rule);

    let rule = "read-before-begin";
    let r = within(ROLE, rule, "end_pattern", d, detector.end_pattern(0)).await?;
    refused(
        ROLE,
        rule,
        "end_pattern(0) before begin_pattern",
        r,
        kind,
        ErrorKind::State,
    )?;
    passed.push(rule);

    let rule = "begin-end";
    let r = within(ROLE, rule, "begin_pattern", d, detector.begin_pattern(0)).await?;
    ok(ROLE, rule, "begin_pattern(0)", r)?;
    let r = within(ROLE, rule, "end_pattern", d, detector.end_pattern(0)).await?;
    let h = ok(ROLE, rule, "end_pattern(0)", r)?;
    if h.pattern != 0 || h.counts.len() != bins.bins as usize {
        return Err(violation(
            ROLE,
            rule,
            format!(
                "histogram of pattern {} with {} bins; expected pattern 0 with {}",
                h.pattern,
                h.counts.len(),
                bins.bins
            ),
        ));
    }
    passed.push(rule);

    let rule = "read-other-pattern";
    let r = within(ROLE, rule, "begin_pattern", d, detector.begin_pattern(1)).await?;
    ok(ROLE, rule, "begin_pattern(1)", r)?;
    let r = within(ROLE, rule, "end_pattern", d, detector.end_pattern(2)).await?;
    refused(
        ROLE,
        rule,
        "end_pattern(2) while acquiring pattern 1",
        r,
        kind,
        ErrorKind::State,
    )?;
    // The refusal changed nothing: pattern 1 is still there to read.
    let r = within(ROLE, rule, "end_pattern", d, detector.end_pattern(1)).await?;
    ok(ROLE, rule, "end_pattern(1) after the refusal", r)?;
    passed.push(rule);
    Ok(passed)
}

/// Checks that `operation` on a device that never answers ends by itself within `deadline`
/// (the driver's own deadline, not the caller's) with [`ErrorKind::Timeout`].
pub async fn check_silent<T, E: std::fmt::Display>(
    device: DeviceRole,
    operation: &str,
    deadline: Duration,
    call: impl Future<Output = Result<T, E>>,
    kind_of: impl Fn(&E) -> ErrorKind,
) -> Result<(), Violation> {
    let rule = "silent-device-times-out";
    let r = within(device, rule, operation, deadline, call).await?;
    refused(
        device,
        rule,
        &format!("{operation} on a device that does not answer"),
        r,
        kind_of,
        ErrorKind::Timeout,
    )
}

#[cfg(test)]
mod tests {
    //! The suite against deliberately broken devices: a check that cannot fail checks nothing.
    use super::*;
    use crate::describe::DeviceInfo;
    use async_trait::async_trait;

    /// A DMD that shows without anything loaded, or never answers a park.
    struct BrokenDmd {
        hang_on_park: bool,
    }

    #[async_trait]
    impl Dmd for BrokenDmd {
        fn describe(&self) -> DeviceInfo {
            DeviceInfo {
                role: DeviceRole::Dmd,
                backend: "test".into(),
                model: "broken".into(),
                identity: "broken-0".into(),
                settings: Vec::new(),
            }
        }
        async fn load_frame(&mut self, _frame: &DmdFrame) -> Result<(), DmdError> {
            Ok(())
        }
        async fn show_loaded(&mut self) -> Result<(), DmdError> {
            Ok(())
        }
        async fn park(&mut self) -> Result<(), DmdError> {
            if self.hang_on_park {
                std::future::pending::<()>().await;
            }
            Ok(())
        }
    }

    #[tokio::test]
    async fn a_dmd_that_shows_without_a_frame_is_caught() {
        let mut dmd = BrokenDmd {
            hang_on_park: false,
        };
        let v = check_dmd(&mut dmd, Duration::from_secs(1))
            .await
            .expect_err("broken");
        assert_eq!(v.rule, "show-before-load");
        assert!(v.detail.contains("accepted"), "{v}");
    }

    #[tokio::test]
    async fn a_call_that_never_returns_is_caught_by_its_deadline() {
        let v = check_silent(
            DeviceRole::Dmd,
            "park",
            Duration::from_millis(100),
            BrokenDmd { hang_on_park: true }.park(),
            |e: &DmdError| e.kind(),
        )
        .await
        .expect_err("hangs");
        assert_eq!(v.rule, "silent-device-times-out");
        assert!(v.detail.contains("did not return"), "{v}");
        // An answer of the wrong kind is caught too.
        let v = check_silent(
            DeviceRole::Dmd,
            "show_loaded",
            Duration::from_secs(1),
            async { Err::<(), _>(DmdError::NothingLoaded) },
            |e: &DmdError| e.kind(),
        )
        .await
        .expect_err("not a timeout");
        assert!(v.detail.contains("`state`"), "{v}");
    }
}
