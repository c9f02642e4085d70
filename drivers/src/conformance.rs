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

/// One rule being checked on one device: whom a failure names, and how long each call may take.
#[derive(Debug, Clone, Copy)]
struct Rule {
    device: DeviceRole,
    name: &'static str,
    deadline: Duration,
}

impl Rule {
    fn new(device: DeviceRole, name: &'static str, deadline: Duration) -> Self {
        Self {
            device,
            name,
            deadline,
        }
    }

    fn broken(&self, detail: impl Into<String>) -> Violation {
        violation(self.device, self.name, detail)
    }

    /// `call` (named `operation` if it hangs, `what` if it fails) must succeed in time.
    async fn succeeds<T, E: std::fmt::Display>(
        &self,
        operation: &str,
        what: &str,
        call: impl Future<Output = Result<T, E>>,
    ) -> Result<T, Violation> {
        let r = within(self.device, self.name, operation, self.deadline, call).await?;
        ok(self.device, self.name, what, r)
    }

    /// `call` (named `operation` if it hangs, `what` otherwise) must be refused in time, with
    /// the kind `want`.
    async fn refuses<T, E: std::fmt::Display>(
        &self,
        operation: &str,
        what: &str,
        call: impl Future<Output = Result<T, E>>,
        kind_of: impl Fn(&E) -> ErrorKind,
        want: ErrorKind,
    ) -> Result<(), Violation> {
        let r = within(self.device, self.name, operation, self.deadline, call).await?;
        refused(self.device, self.name, what, r, kind_of, want)
    }
}

/// The device must describe itself in the role it is checked in.
fn describe_role(device: DeviceRole, described: DeviceRole) -> Result<&'static str, Violation> {
    let rule = "describe-role";
    if described != device {
        return Err(violation(
            device,
            rule,
            format!("describes itself as {described}"),
        ));
    }
    Ok(rule)
}

/// Checks a freshly opened DMD: nothing can be shown before a load (unless it holds a pattern
/// sequence, which a park rewinds and a show then plays), loading, showing and parking work
/// within `deadline` each, and parking twice is fine.
pub async fn check_dmd(dmd: &mut dyn Dmd, deadline: Duration) -> Result<Passed, Violation> {
    const ROLE: DeviceRole = DeviceRole::Dmd;
    let kind = |e: &DmdError| e.kind();
    let mut passed = vec![describe_role(ROLE, dmd.describe().role)?];

    let rule = Rule::new(ROLE, "show-before-load", deadline);
    let shown = within(ROLE, rule.name, "show_loaded", deadline, dmd.show_loaded()).await?;
    if dmd.pattern_sequence().is_some() {
        // The capability's promise: a show without any upload plays the stored sequence.
        ok(ROLE, rule.name, "show_loaded of the stored sequence", shown)?;
    } else {
        refused(
            ROLE,
            rule.name,
            "show_loaded before any load_frame",
            shown,
            kind,
            ErrorKind::State,
        )?;
    }
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "park-idempotent", deadline);
    for n in ["first park", "second park"] {
        rule.succeeds(n, n, dmd.park()).await?;
    }
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "load-show-park", deadline);
    let frame = DmdFrame::dark();
    rule.succeeds("load_frame", "load_frame", dmd.load_frame(&frame))
        .await?;
    rule.succeeds(
        "show_loaded",
        "show_loaded after load_frame",
        dmd.show_loaded(),
    )
    .await?;
    rule.succeeds("park", "park after show", dmd.park()).await?;
    rule.succeeds("park", "second park after show", dmd.park())
        .await?;
    passed.push(rule.name);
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
    let mut passed = vec![describe_role(ROLE, pulser.describe().role)?];

    let rule = Rule::new(ROLE, "disarm-idempotent", d);
    for n in ["first disarm", "second disarm"] {
        rule.succeeds(n, n, pulser.disarm()).await?;
    }
    if pulser.is_armed() {
        return Err(rule.broken("still armed after two disarms"));
    }
    let status = rule
        .succeeds(
            "emission_status",
            "emission_status",
            pulser.emission_status(),
        )
        .await?;
    if status.can_emit {
        return Err(rule.broken(format!(
            "reports it can emit after disarm: {}",
            status.reason
        )));
    }
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "fire-before-arm", d);
    rule.refuses(
        "fire",
        "fire while disarmed",
        pulser.fire(),
        kind,
        ErrorKind::State,
    )
    .await?;
    passed.push(rule.name);

    if checks.allow_emission {
        // Refused by the driver before anything is sent; only checked where a driver bug
        // could not put light on a target.
        let rule = Rule::new(ROLE, "arm-before-configure", d);
        let refusal = rule
            .refuses(
                "arm",
                "arm before configure",
                pulser.arm(),
                kind,
                ErrorKind::InvalidSetting,
            )
            .await;
        if refusal.is_err() {
            let _ = tokio::time::timeout(d, pulser.disarm()).await;
        }
        refusal?;
        passed.push(rule.name);
    }

    let rule = Rule::new(ROLE, "invalid-setting", d);
    let bad = PulserSettings {
        pulses_per_trigger: 0,
        ..checks.settings
    };
    rule.refuses(
        "configure",
        "configure with 0 pulses per trigger",
        pulser.configure(&bad),
        kind,
        ErrorKind::InvalidSetting,
    )
    .await?;
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "configure-idempotent", d);
    for n in ["first configure", "second configure"] {
        rule.succeeds(n, n, pulser.configure(&checks.settings))
            .await?;
    }
    passed.push(rule.name);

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
    let rule = Rule::new(DeviceRole::Pulser, "arm-fire-disarm", checks.deadline);
    rule.succeeds("arm", "arm after configure", pulser.arm())
        .await?;
    if !pulser.is_armed() {
        return Err(rule.broken("not armed after arm"));
    }
    rule.refuses(
        "configure",
        "configure while armed",
        pulser.configure(&checks.settings),
        kind,
        ErrorKind::InvalidSetting,
    )
    .await?;
    rule.succeeds("fire", "fire while armed", pulser.fire())
        .await?;
    for n in ["disarm after fire", "second disarm after fire"] {
        rule.succeeds(n, n, pulser.disarm()).await?;
    }
    rule.refuses(
        "fire",
        "fire after disarm",
        pulser.fire(),
        kind,
        ErrorKind::State,
    )
    .await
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
    let mut passed = vec![describe_role(ROLE, detector.describe().role)?];

    let rule = Rule::new(ROLE, "invalid-setting", d);
    let bad = BinSettings { bins: 0, ..*bins };
    rule.refuses(
        "configure",
        "configure with 0 bins",
        detector.configure(&bad),
        kind,
        ErrorKind::InvalidSetting,
    )
    .await?;
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "configure-idempotent", d);
    for n in ["first configure", "second configure"] {
        rule.succeeds(n, n, detector.configure(bins)).await?;
    }
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "read-before-begin", d);
    rule.refuses(
        "end_pattern",
        "end_pattern(0) before begin_pattern",
        detector.end_pattern(0),
        kind,
        ErrorKind::State,
    )
    .await?;
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "begin-end", d);
    rule.succeeds(
        "begin_pattern",
        "begin_pattern(0)",
        detector.begin_pattern(0),
    )
    .await?;
    let h = rule
        .succeeds("end_pattern", "end_pattern(0)", detector.end_pattern(0))
        .await?;
    if h.pattern != 0 || h.counts.len() != bins.bins as usize {
        return Err(rule.broken(format!(
            "histogram of pattern {} with {} bins; expected pattern 0 with {}",
            h.pattern,
            h.counts.len(),
            bins.bins
        )));
    }
    passed.push(rule.name);

    let rule = Rule::new(ROLE, "read-other-pattern", d);
    rule.succeeds(
        "begin_pattern",
        "begin_pattern(1)",
        detector.begin_pattern(1),
    )
    .await?;
    rule.refuses(
        "end_pattern",
        "end_pattern(2) while acquiring pattern 1",
        detector.end_pattern(2),
        kind,
        ErrorKind::State,
    )
    .await?;
    // The refusal changed nothing: pattern 1 is still there to read.
    rule.succeeds(
        "end_pattern",
        "end_pattern(1) after the refusal",
        detector.end_pattern(1),
    )
    .await?;
    passed.push(rule.name);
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
    Rule::new(device, "silent-device-times-out", deadline)
        .refuses(
            operation,
            &format!("{operation} on a device that does not answer"),
            call,
            kind_of,
            ErrorKind::Timeout,
        )
        .await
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
