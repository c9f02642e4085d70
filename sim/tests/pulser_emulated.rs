//! The real serial pulser drivers against the byte-level pulser emulators (written from the
//! manuals, not from the driver's encoder), through a real pseudo-terminal, in both dialects:
//! start-up safety, the instrument's own "would emit" state after every step and every fault,
//! emission only while armed, every trigger source, and every serial fault at a chosen pattern.

use std::time::Duration;

use r3dcgi_drivers::pulser_serial::protocol::{Dialect, Identity};
use r3dcgi_drivers::pulser_serial::{default_baud, SerialPulser};
use r3dcgi_drivers::{
    BinSettings, ErrorKind, Projection, Pulser, PulserError, PulserSettings, TriggerSource,
};
use r3dcgi_sim::emulated::{EmulatedRig, EmulatedRigOptions, PulserModel};
use r3dcgi_sim::emulators::pulser::{EmulatorHandle, PulserEmulator};
use r3dcgi_sim::faults::{Fault, FaultPlan, Injection};
use r3dcgi_sim::physics::ForwardModel;
use r3dcgi_sim::scene::Scene;
use r3dcgi_sim::{SimTiming, SimWorld};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const BNC: Dialect = Dialect::Bnc575 { echo: false };
const BNC_ECHO: Dialect = Dialect::Bnc575 { echo: true };
const DG: Dialect = Dialect::Dg645;
const DIALECTS: [Dialect; 3] = [BNC, BNC_ECHO, DG];

/// Reply deadline of the driver under test: ample for a local pseudo-terminal.
const T: Duration = Duration::from_millis(300);
/// Upper bound on any one scenario, so a regression fails instead of hanging CI.
const SCENARIO: Duration = Duration::from_secs(20);
const BURST: u32 = 10;

fn world() -> SimWorld {
    let scene = Scene::builtin("pentagram").expect("scene");
    let model = ForwardModel::new(
        &scene,
        &Default::default(),
        Projection::fit_field(25.0),
        &[],
        BinSettings {
            bin_width_s: 100e-12,
            bins: 1024,
            offset_s: 0.0,
        },
    )
    .expect("model");
    SimWorld::new(model, 1, SimTiming::Fast)
}

fn settings() -> PulserSettings {
    PulserSettings {
        period_s: 1e-4,
        pulses_per_trigger: BURST,
        trigger: TriggerSource::Software,
        width_s: 1e-8,
        delay_s: 0.0,
    }
}

async fn connect(emu: &EmulatorHandle, dialect: Dialect) -> Result<SerialPulser, PulserError> {
    SerialPulser::connect(&emu.selector(), dialect, default_baud(dialect), T).await
}

async fn scenario<F: std::future::Future<Output = ()>>(f: F) {
    tokio::time::timeout(SCENARIO, f)
        .await
        .expect("scenario finished in time");
}

#[tokio::test]
async fn a_session_emits_only_while_armed() {
    scenario(async {
        for dialect in DIALECTS {
            let world = world();
            let emu = PulserEmulator::spawn(dialect, Some(world.clone()), FaultPlan::none())
                .expect("emulator");
            assert!(emu.would_emit(), "{dialect:?}: the unit starts running");
            let mut p = connect(&emu, dialect).await.expect("connect");
            assert!(
                !emu.would_emit() && !emu.is_armed(),
                "{dialect:?}: connecting stopped the unit: {}",
                emu.emission_reason()
            );
            assert!(!p.is_armed());
            assert_eq!(p.identity(), Some(emu.identity()));
            assert_eq!(p.describe().identity, emu.identity().to_line());

            p.configure(&settings()).await.expect("configure");
            let sent = emu.lines();
            assert!(matches!(p.fire().await, Err(PulserError::NotArmed)));
            assert_eq!(emu.lines(), sent, "a refused fire sends nothing");
            assert!(!emu.would_emit(), "{dialect:?}: configured, not armed");
            p.arm().await.expect("arm");
            assert!(p.is_armed());
            // The BNC 575 on `TRIG` also fires on trigger-input edges (the wired rig has them);
            // the DG645 on single shot fires only on `*TRG`.
            assert_eq!(emu.would_emit(), dialect != DG, "{}", emu.emission_reason());
            assert_eq!(emu.is_armed(), dialect != DG);

            for n in 1..=3u64 {
                p.fire().await.expect("fire");
                assert_eq!(world.pulses_emitted(), n * u64::from(BURST), "{dialect:?}");
            }
            assert_eq!(emu.triggers(), 3);
            assert_eq!(emu.bursts(), 3);

            p.disarm().await.expect("disarm");
            assert!(!emu.would_emit() && !emu.is_armed() && !p.is_armed());
            let sent = emu.lines();
            assert!(matches!(p.fire().await, Err(PulserError::NotArmed)));
            assert_eq!(emu.lines(), sent);
            assert_eq!(emu.triggers(), 3, "no trigger reached the unit");
            assert_eq!(world.pulses_emitted(), 3 * u64::from(BURST));
            p.disarm().await.expect("disarm is idempotent");
            assert_eq!(p.retries(), 0, "{dialect:?}: a clean line needs no retry");
            emu.shutdown().await;
        }
    })
    .await;
}

#[tokio::test]
async fn a_bnc_driver_without_echo_tolerates_an_echoing_unit() {
    scenario(async {
        let world = world();
        let emu = PulserEmulator::spawn(BNC_ECHO, Some(world.clone()), FaultPlan::none())
            .expect("emulator");
        let mut p = connect(&emu, BNC).await.expect("connect");
        p.configure(&settings()).await.expect("configure");
        p.arm().await.expect("arm");
        p.fire().await.expect("fire");
        p.disarm().await.expect("disarm");
        assert_eq!(world.pulses_emitted(), u64::from(BURST));
    })
    .await;
}

#[tokio::test]
async fn the_wrong_instrument_is_refused_and_not_touched() {
    scenario(async {
        for (dialect, stranger) in [(BNC, DG), (DG, BNC)] {
            let emu = PulserEmulator::new(stranger)
                .with_identity(PulserEmulator::default_identity(stranger))
                .start()
                .expect("emulator");
            let err = connect(&emu, dialect).await.expect_err("wrong instrument");
            assert_eq!(err.kind(), ErrorKind::Device, "{err}");
            assert!(err.to_string().contains(dialect.name()), "{err}");
            // Only the identity probe (and, for a DG645 driver, the line after it if any) went
            // out; the stranger was not switched by foreign commands.
            assert!(emu.would_emit(), "{dialect:?}");
            assert!(emu.lines() <= 1, "{dialect:?}: {} lines", emu.lines());
            emu.shutdown().await;
        }
        let emu = PulserEmulator::new(BNC)
            .with_identity(Identity {
                manufacturer: "Acme".into(),
                model: "PG-1".into(),
                serial: String::new(),
                firmware: String::new(),
            })
            .start()
            .expect("emulator");
        let err = connect(&emu, BNC).await.expect_err("not a BNC");
        assert!(err.to_string().contains("not a BNC 575"), "{err}");
    })
    .await;
}

#[tokio::test]
async fn instrument_range_errors_reach_the_caller_typed() {
    scenario(async {
        for dialect in DIALECTS {
            let emu =
                PulserEmulator::spawn(dialect, None, FaultPlan::none()).expect("emulator");
            let mut p = connect(&emu, dialect).await.expect("connect");
            // 50 ns passes the generic checks but is below both units' 100 ns minimum.
            let fast = PulserSettings {
                period_s: 5e-8,
                width_s: 1e-8,
                ..settings()
            };
            let err = p.configure(&fast).await.expect_err("too fast");
            assert!(
                matches!(&err, PulserError::InvalidSetting { setting, .. } if setting == "period_s"),
                "{dialect:?}: {err}"
            );
            assert!(
                matches!(p.arm().await, Err(PulserError::InvalidSetting { .. })),
                "a failed configuration cannot be armed"
            );
            p.configure(&settings()).await.expect("a valid configuration");
            p.arm().await.expect("arm");
            p.disarm().await.expect("disarm");
            emu.shutdown().await;
        }
    })
    .await;
}

/// One fault at pattern `K` (the third trigger): the expected error kind of that fire.
const K: u64 = 2;

async fn fault_case(dialect: Dialect, fault: Fault, code: Option<u32>) -> ErrorKind {
    let world = world();
    let faults = FaultPlan::new(&[Injection {
        fault,
        at_pattern: K,
    }]);
    let mut builder = PulserEmulator::new(dialect)
        .with_world(world.clone())
        .with_faults(faults);
    if let Some(c) = code {
        builder = builder.with_fault_code(c);
    }
    let emu = builder.start().expect("emulator");
    let mut p = connect(&emu, dialect).await.expect("connect");
    p.configure(&settings()).await.expect("configure");
    p.arm().await.expect("arm");
    for _ in 0..K {
        p.fire().await.expect("clean trigger");
    }
    let before = world.pulses_emitted();
    assert_eq!(before, K * u64::from(BURST));
    let err = p.fire().await.expect_err("faulted trigger");
    assert_eq!(
        world.pulses_emitted(),
        before,
        "{dialect:?} {fault:?}: the laser did not fire for the faulted trigger"
    );
    assert_eq!(emu.triggers(), K + 1, "the trigger was sent exactly once");
    assert_eq!(emu.faults_seen(), vec![(K, fault)]);
    // Right after the fault, before any recovery: the unit cannot fire on its own (the BNC on
    // `TRIG` with a wired trigger input is the exception the status reports).
    if dialect == DG {
        assert!(!emu.would_emit(), "{fault:?}: {}", emu.emission_reason());
    }
    if fault == Fault::SerialDisconnect {
        let e = p.disarm().await.expect_err("the port is gone");
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
        assert!(emu.is_disconnected());
        assert!(matches!(p.fire().await, Err(PulserError::Disconnected(_))));
    } else {
        // The line recovers: the next trigger emits, and disarm succeeds.
        p.fire().await.expect("the trigger after the fault");
        assert_eq!(world.pulses_emitted(), before + u64::from(BURST));
        p.disarm().await.expect("disarm after the fault");
        assert!(!emu.is_armed());
        assert!(!emu.would_emit(), "{fault:?}: {}", emu.emission_reason());
    }
    eprintln!(
        "{:?} {:<18} -> {} ({err})",
        dialect,
        fault.name(),
        err.kind()
    );
    err.kind()
}

#[tokio::test]
async fn serial_timeout_fails_the_fire_with_a_timeout() {
    scenario(async {
        for d in DIALECTS {
            assert_eq!(
                fault_case(d, Fault::SerialTimeout, None).await,
                ErrorKind::Timeout
            );
        }
    })
    .await;
}

#[tokio::test]
async fn garbled_and_partial_answers_fail_the_fire_with_protocol_errors() {
    scenario(async {
        for d in DIALECTS {
            assert_eq!(
                fault_case(d, Fault::SerialGarbled, None).await,
                ErrorKind::Protocol
            );
            assert_eq!(
                fault_case(d, Fault::SerialPartial, None).await,
                ErrorKind::Protocol
            );
        }
    })
    .await;
}

#[tokio::test]
async fn instrument_errors_fail_the_fire_by_their_code() {
    scenario(async {
        for d in DIALECTS {
            // Defaults: BNC ?8 / DG645 15, refusals of the unit's present state.
            assert_eq!(
                fault_case(d, Fault::PulserError, None).await,
                ErrorKind::Device
            );
        }
        // An out-of-bounds code (BNC ?9, DG645 10) is a setting problem.
        assert_eq!(
            fault_case(BNC, Fault::PulserError, Some(9)).await,
            ErrorKind::InvalidSetting
        );
        assert_eq!(
            fault_case(DG, Fault::PulserError, Some(10)).await,
            ErrorKind::InvalidSetting
        );
        // A self-test failure (DG645 16) is a device fault.
        assert_eq!(
            fault_case(DG, Fault::PulserError, Some(16)).await,
            ErrorKind::Device
        );
    })
    .await;
}

#[tokio::test]
async fn a_disconnect_fails_the_fire_and_every_later_call() {
    scenario(async {
        for d in DIALECTS {
            assert_eq!(
                fault_case(d, Fault::SerialDisconnect, None).await,
                ErrorKind::Disconnected
            );
        }
    })
    .await;
}

// ---- laser safety: the instrument's own state ------------------------------------------------

const SOURCES: [TriggerSource; 3] = [
    TriggerSource::Software,
    TriggerSource::Internal,
    TriggerSource::External,
];

#[tokio::test]
async fn every_trigger_source_is_silent_until_armed_and_after_disarm() {
    scenario(async {
        for dialect in [BNC, DG] {
            for trigger in SOURCES {
                let emu = PulserEmulator::spawn(dialect, None, FaultPlan::none()).expect("emu");
                let mut p = connect(&emu, dialect).await.expect("connect");
                let what = format!("{dialect:?} {trigger:?}");
                assert!(
                    !emu.would_emit(),
                    "{what} after connect: {}",
                    emu.emission_reason()
                );
                let status = p.emission_status().await.expect("status");
                assert!(!status.can_emit, "{what}: {}", status.reason);
                p.configure(&PulserSettings {
                    trigger,
                    ..settings()
                })
                .await
                .expect("configure");
                assert!(
                    !emu.would_emit(),
                    "{what} configured: {}",
                    emu.emission_reason()
                );
                p.arm().await.expect("arm");
                // Internal runs free; external runs fire on the (present) trigger signal; a
                // software run fires only on `*TRG` on the DG645, while the BNC's software state
                // is its external-trigger state.
                let live = match trigger {
                    TriggerSource::Internal | TriggerSource::External => true,
                    TriggerSource::Software => dialect != DG,
                };
                assert_eq!(
                    emu.would_emit(),
                    live,
                    "{what} armed: {}",
                    emu.emission_reason()
                );
                let status = p.emission_status().await.expect("status");
                assert_eq!(status.can_emit, live, "{what}: {}", status.reason);
                p.disarm().await.expect("disarm");
                assert!(
                    !emu.would_emit(),
                    "{what} disarmed: {}",
                    emu.emission_reason()
                );
                let status = p.emission_status().await.expect("status");
                assert!(!status.can_emit, "{what}: {}", status.reason);
                emu.shutdown().await;
            }
        }
    })
    .await;
}

#[tokio::test]
async fn an_external_run_without_a_trigger_signal_waits() {
    scenario(async {
        for dialect in [BNC, DG] {
            let emu = PulserEmulator::new(dialect)
                .with_external_trigger(false)
                .start()
                .expect("emu");
            let mut p = connect(&emu, dialect).await.expect("connect");
            p.configure(&PulserSettings {
                trigger: TriggerSource::External,
                ..settings()
            })
            .await
            .expect("configure");
            p.arm().await.expect("arm");
            assert!(!emu.would_emit(), "{dialect:?}: {}", emu.emission_reason());
            p.disarm().await.expect("disarm");
        }
    })
    .await;
}

#[tokio::test]
async fn the_old_dg645_disarm_would_have_kept_the_laser_firing() {
    scenario(async {
        // What the driver used to send: configure with the internal trigger, then "disarm" with
        // INHB 1. Sent straight to the emulator, as bytes on its pseudo-terminal.
        let emu = PulserEmulator::spawn(DG, None, FaultPlan::none()).expect("emu");
        let mut port = emu.selector().open(9600).expect("open pty");
        port.write_all(
            b"*CLS\nBURM 0\nTRAT 10000\nDLAY 2,0,0\nDLAY 3,2,1e-8\nTSRC 0\nINHB 1\nLERR?\n",
        )
        .await
        .expect("write");
        let mut got = Vec::new();
        let mut buf = [0u8; 64];
        while !got.ends_with(b"\r\n") {
            let n = tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf))
                .await
                .expect("answer in time")
                .expect("read");
            assert!(n > 0, "emulator hung up");
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, b"0\r\n", "every line was accepted");
        assert!(
            emu.would_emit(),
            "INHB 1 without the rear input asserted stops nothing: {}",
            emu.emission_reason()
        );
        // The new disarm does stop it.
        port.write_all(b"TSRC 5\n").await.expect("write");
        let deadline = tokio::time::Instant::now() + Duration::from_secs(2);
        while emu.would_emit() && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert!(!emu.would_emit(), "{}", emu.emission_reason());
    })
    .await;
}

#[tokio::test]
async fn connecting_a_bnc575_sets_its_baseline() {
    scenario(async {
        let emu = PulserEmulator::spawn(BNC, None, FaultPlan::none()).expect("emu");
        assert_eq!(emu.setting(":PULSE1:POL").as_deref(), Some("INV"));
        let _p = connect(&emu, BNC).await.expect("connect");
        for (name, want) in [
            (":PULSE0:STATE", "0"),
            (":PULSE1:STATE", "0"),
            (":PULSE2:STATE", "0"),
            (":PULSE3:STATE", "0"),
            (":PULSE4:STATE", "0"),
            (":PULSE0:GATE:MODE", "DIS"),
            (":PULSE1:CGATE", "DIS"),
            (":PULSE1:SYNC", "T0"),
            (":PULSE1:MUX", "1"),
            (":PULSE1:CMOD", "NORM"),
            (":PULSE1:POL", "NORM"),
            (":PULSE1:OUTP:MODE", "TTL"),
        ] {
            assert_eq!(emu.setting(name).as_deref(), Some(want), "{name}");
        }
    })
    .await;
}

#[tokio::test]
async fn every_serial_fault_leaves_the_unit_silent_after_make_safe() {
    scenario(async {
        for model in [PulserModel::Bnc575, PulserModel::Dg645] {
            for fault in [
                Fault::SerialTimeout,
                Fault::SerialGarbled,
                Fault::SerialPartial,
                Fault::PulserError,
                Fault::SerialDisconnect,
            ] {
                let world = world();
                let faults = FaultPlan::new(&[Injection {
                    fault,
                    at_pattern: 1,
                }]);
                let mut rig = EmulatedRig::start_with(
                    &world,
                    faults,
                    EmulatedRigOptions {
                        pulser: model,
                        ..EmulatedRigOptions::default()
                    },
                )
                .await
                .expect("rig");
                assert!(!rig.pulser.would_emit(), "{model:?} after connect");
                let mut drivers = rig.take_rig().expect("drivers");
                drivers
                    .pulser
                    .configure(&settings())
                    .await
                    .expect("configure");
                drivers.pulser.arm().await.expect("arm");
                drivers.pulser.fire().await.expect("clean trigger");
                let err = drivers.pulser.fire().await.expect_err("faulted trigger");
                let report = drivers.make_safe().await;
                let what = format!("{model:?} {fault:?} ({err})");
                if fault == Fault::SerialDisconnect {
                    // The port is gone, so make-safe cannot reach the unit and says so. A DG645
                    // on single shot is silent anyway (nothing can send it a `*TRG`); a BNC 575
                    // left on `TRIG` keeps firing on trigger-input edges, which is why a
                    // software-triggered rig must leave that input unwired.
                    assert!(!report.laser_disarmed, "{what}: the port is gone");
                    assert_eq!(
                        rig.pulser.would_emit(),
                        model == PulserModel::Bnc575,
                        "{what}: {}",
                        rig.pulser.emission_reason()
                    );
                } else {
                    assert!(report.laser_disarmed, "{what}: {report:?}");
                    assert!(
                        !rig.pulser.would_emit(),
                        "{what}: {}",
                        rig.pulser.emission_reason()
                    );
                }
            }
        }
    })
    .await;
}
