//! The real serial pulser drivers against the byte-level pulser emulator, through a real
//! pseudo-terminal, in both dialects: start-up safety, emission only while armed, and every
//! serial fault at a chosen pattern.

use std::time::Duration;

use r3dcgi_drivers::pulser_serial::protocol::{Dialect, Identity};
use r3dcgi_drivers::pulser_serial::{default_baud, SerialPulser};
use r3dcgi_drivers::{
    BinSettings, ErrorKind, Projection, Pulser, PulserError, PulserSettings, TriggerSource,
};
use r3dcgi_sim::emulators::pulser::{EmulatorHandle, PulserEmulator};
use r3dcgi_sim::faults::{Fault, FaultPlan, Injection};
use r3dcgi_sim::physics::ForwardModel;
use r3dcgi_sim::scene::Scene;
use r3dcgi_sim::{SimTiming, SimWorld};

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
            assert!(emu.is_armed(), "{dialect:?}: the unit starts live");
            let mut p = connect(&emu, dialect).await.expect("connect");
            assert!(
                !emu.is_armed(),
                "{dialect:?}: connecting disabled the outputs"
            );
            assert!(!p.is_armed());
            assert_eq!(p.identity(), Some(emu.identity()));
            assert_eq!(p.describe().identity, emu.identity().to_line());

            p.configure(&settings()).await.expect("configure");
            let sent = emu.lines();
            assert!(matches!(p.fire().await, Err(PulserError::NotArmed)));
            assert_eq!(emu.lines(), sent, "a refused fire sends nothing");
            p.arm().await.expect("arm");
            assert!(emu.is_armed() && p.is_armed());

            for n in 1..=3u64 {
                p.fire().await.expect("fire");
                assert_eq!(world.pulses_emitted(), n * u64::from(BURST), "{dialect:?}");
            }
            assert_eq!(emu.triggers(), 3);
            assert_eq!(emu.bursts(), 3);

            p.disarm().await.expect("disarm");
            assert!(!emu.is_armed() && !p.is_armed());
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
            // out; the stranger's outputs were not switched by foreign commands.
            assert!(emu.is_armed(), "{dialect:?}");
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
