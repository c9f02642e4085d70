//! The emulated histogrammer driven frame by frame, without a pseudo-terminal: its command
//! rules, its time-axis checks and its faults.

use super::*;
use crate::devices::SimTiming;
use crate::faults::Injection;
use crate::physics::ForwardModel;
use crate::scene::Scene;
use r3dcgi_drivers::histogram_frame::protocol::{HistogramFrameError, PatternCommand};
use r3dcgi_drivers::{BinSettings, DmdFrame, Projection};

fn world() -> SimWorld {
    let scene = Scene::builtin("pentagram").expect("scene");
    let bins = BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    };
    let model = ForwardModel::new(
        &scene,
        &Default::default(),
        Projection::fit_field(25.0),
        &[],
        bins,
    )
    .expect("model");
    let world = SimWorld::new(model, 3, SimTiming::Fast);
    let mut frame = DmdFrame::dark();
    for r in 364..404 {
        for c in 492..532 {
            frame.set(r, c, true);
        }
    }
    world.mirrors_show(&frame);
    world
}

/// A host side for the sans-IO tests: encodes commands, decodes answers.
struct Host {
    enc: HistogramFrameEncoder,
    dec: HistogramFrameDecoder,
}

impl Host {
    fn new() -> Self {
        Self {
            enc: HistogramFrameEncoder::new(),
            dec: HistogramFrameDecoder::new(),
        }
    }

    fn ask(
        &mut self,
        emu: &mut HistogramFrameEmulator,
        m: Message,
    ) -> Vec<Result<Frame, HistogramFrameError>> {
        let (_, bytes) = self.enc.encode(&m).expect("encodes");
        let mut out = Vec::new();
        emu.feed(&bytes, &mut out);
        self.dec.push(&out);
        std::iter::from_fn(|| self.dec.next_frame()).collect()
    }
}

fn wire() -> Configure {
    configure_message(&BinSettings {
        bin_width_s: 100e-12,
        bins: 1024,
        offset_s: 0.0,
    })
    .expect("valid")
}

fn nack_code(frames: &[Result<Frame, HistogramFrameError>]) -> Option<NackCode> {
    frames.iter().find_map(|f| match f {
        Ok(Frame {
            message: Message::Nack(n),
            ..
        }) => Some(n.code),
        _ => None,
    })
}

#[tokio::test]
async fn the_device_checks_the_time_axis_and_the_pattern_order() {
    let mut emu = HistogramFrameEmulator::new(world(), FaultPlan::none());
    let mut host = Host::new();
    let id = host.ask(&mut emu, Message::Identify);
    assert!(
        matches!(&id[0], Ok(Frame { message: Message::Identity(i), .. }) if i.max_bins == 1024)
    );
    assert!(matches!(
        &id[1],
        Ok(Frame {
            message: Message::Ack(_),
            ..
        })
    ));
    let start = Message::Start(Start {
        first_pattern: 0,
        pattern_count: 0,
    });
    assert_eq!(
        nack_code(&host.ask(&mut emu, start.clone())),
        Some(NackCode::NotConfigured)
    );
    let cases = [
        (
            Configure {
                bins: 512,
                ..wire()
            },
            NackCode::BinsOutOfRange,
        ),
        (
            Configure {
                bin_width_ps: 200,
                ..wire()
            },
            NackCode::BinWidthOutOfRange,
        ),
        (
            Configure {
                offset_ps: 5,
                ..wire()
            },
            NackCode::OffsetOutOfRange,
        ),
    ];
    for (c, code) in cases {
        assert_eq!(
            nack_code(&host.ask(&mut emu, Message::Configure(c))),
            Some(code)
        );
    }
    assert_eq!(
        nack_code(&host.ask(&mut emu, Message::Configure(wire()))),
        None
    );
    assert_eq!(nack_code(&host.ask(&mut emu, start.clone())), None);
    assert_eq!(nack_code(&host.ask(&mut emu, start)), Some(NackCode::Busy));
    let open = |p| Message::Open(PatternCommand { pattern: p });
    let close = |p| Message::Close(PatternCommand { pattern: p });
    assert_eq!(
        nack_code(&host.ask(&mut emu, open(1))),
        Some(NackCode::WrongPattern)
    );
    assert_eq!(
        nack_code(&host.ask(&mut emu, close(0))),
        Some(NackCode::WrongState)
    );
    assert_eq!(nack_code(&host.ask(&mut emu, open(0))), None);
    emu.world.laser_emit(10);
    let first = host.ask(&mut emu, close(0));
    let Ok(Frame {
        message: Message::Histogram(h),
        ..
    }) = &first[0]
    else {
        panic!("{first:?}");
    };
    assert_eq!((h.pattern_index, h.sync_count, h.bins()), (0, 10, 1024));
    assert!(h.counts.iter().any(|&c| c > 0));
    // A repeated Close sends the same histogram again; a Close of another pattern does not.
    let again = host.ask(&mut emu, close(0));
    assert!(matches!(&again[0], Ok(Frame { message: Message::Histogram(h2), .. }) if h2 == h));
    assert_eq!(
        nack_code(&host.ask(&mut emu, close(1))),
        Some(NackCode::WrongState)
    );
}

#[tokio::test]
async fn faults_hit_the_named_pattern() {
    let plan = FaultPlan::new(&[
        Injection {
            fault: Fault::FrameCrc,
            at_pattern: 0,
        },
        Injection {
            fault: Fault::FrameDrop,
            at_pattern: 1,
        },
        Injection {
            fault: Fault::FrameTimeout,
            at_pattern: 2,
        },
    ]);
    let mut emu = HistogramFrameEmulator::new(world(), plan);
    let mut host = Host::new();
    host.ask(&mut emu, Message::Configure(wire()));
    host.ask(
        &mut emu,
        Message::Start(Start {
            first_pattern: 0,
            pattern_count: 0,
        }),
    );
    let open = |p| Message::Open(PatternCommand { pattern: p });
    let close = |p| Message::Close(PatternCommand { pattern: p });
    host.ask(&mut emu, open(0));
    for _ in 0..CRC_FAULT_SENDS {
        let got = host.ask(&mut emu, close(0));
        assert_eq!(
            got[0].as_ref().map_err(HistogramFrameError::kind).err(),
            Some("crc")
        );
    }
    let third = host.ask(&mut emu, close(0));
    assert!(third.iter().any(|f| matches!(
        f,
        Ok(Frame {
            message: Message::Histogram(_),
            ..
        })
    )));
    host.ask(&mut emu, open(1));
    let dropped = host.ask(&mut emu, close(1));
    assert_eq!(dropped.len(), 1, "{dropped:?}");
    let Ok(ack) = &dropped[0] else {
        panic!("{dropped:?}")
    };
    assert!(matches!(ack.message, Message::Ack(_)));
    host.ask(&mut emu, open(2));
    assert!(host.ask(&mut emu, close(2)).is_empty());
    assert_eq!(emu.shared.lock().map(|o| o.faults.len()).unwrap_or(0), 3);
}

#[test]
fn spawning_needs_a_runtime() {
    assert!(HistogramFrameEmulator::spawn(world(), FaultPlan::none()).is_err());
}
