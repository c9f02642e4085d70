//! Frames per second of the real D4100 driver against the byte-level emulator, with the bytes
//! and transfers of each upload. The emulator has no USB timing, so this bounds the host side
//! (driver, protocol encoding, worker thread) and the emulated row engine, not the wire.
//!
//! `cargo run --release -p r3dcgi-sim --example upload_rate [frames]`

use r3dcgi_drivers::d4100::D4100Options;
use r3dcgi_drivers::{Dmd, DmdFrame};
use r3dcgi_sim::emulators::d4100::{EmulatedD4100, EmulatorOptions};
use std::time::Instant;

/// USB 2.0 high-speed bulk ceiling: 13 packets of 512 bytes per 125 us microframe.
const USB2_BULK_BYTES_PER_S: f64 = 13.0 * 512.0 * 8000.0;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let frames: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(500);
    let board = EmulatedD4100::new(EmulatorOptions::default());
    let mut dmd = board.connect_driver(D4100Options::default()).await?;
    // Alternating random-looking frames over the 760 rows a 25 mm field uses.
    let mut a = DmdFrame::dark();
    let mut b = DmdFrame::dark();
    for r in 4..764 {
        for c in 132..892 {
            let h = (r * 1031 + c * 7919) % 13;
            a.set(r, c, h < 6);
            b.set(r, c, h >= 6);
        }
    }
    let t = Instant::now();
    let mut bytes = 0u64;
    let mut transfers = 0u64;
    for i in 0..frames {
        dmd.load_frame(if i % 2 == 0 { &a } else { &b }).await?;
        dmd.show_loaded().await?;
        if let Some(s) = dmd.wire_stats_last_upload() {
            bytes += s.bulk_bytes as u64;
            transfers += (s.control_transfers + s.bulk_transfers) as u64;
        }
    }
    let secs = t.elapsed().as_secs_f64();
    let per_frame = bytes as f64 / frames as f64;
    println!(
        "frames {frames}, {:.1} frames/s against the emulator",
        frames as f64 / secs
    );
    println!(
        "upload per frame: {per_frame:.0} bulk bytes, {:.1} transfers (+7 control for the reset)",
        transfers as f64 / frames as f64
    );
    println!(
        "USB 2.0 bulk ceiling for that many bytes: {:.0} frames/s",
        USB2_BULK_BYTES_PER_S / per_frame
    );
    Ok(())
}
