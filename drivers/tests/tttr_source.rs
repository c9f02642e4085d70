//! `TttrSource` against the real HydraHarp marker file (through a path, a TCP stream and a
//! pipe, each compared with a direct `ptu::Histogrammer` run), against stalled, cut and reset
//! streams, and against synthetic streams built with the `ptu` encoder for the edge cases the
//! real file does not have.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use r3dcgi_drivers::tttr::{histograms_from_file, TttrOptions, TttrSource, TttrStats};
use r3dcgi_drivers::{BinSettings, BucketDetector, DetectorError, ErrorKind, Histogram};
use r3dcgi_firmware_protocols::ptu::{
    decode, encode_file, histogram_file, Event, Header, HistogramConfig, PatternHistograms,
    RecordType,
};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpListener;
use tokio::time::Instant;

/// Line-start marker of the real file (bitmask 4).
const LINE_START: u8 = 4;
/// Line-stop marker of the real file (bitmask 8).
const LINE_STOP: u8 = 8;
const RT: RecordType = RecordType::HydraHarpV2T3;

fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../firmware-protocols/tests/fixtures/ptu")
        .join(name)
}

fn markers_path() -> PathBuf {
    fixture_path("hydraharp_v2_t3_markers.ptu")
}

fn markers_file() -> Vec<u8> {
    std::fs::read(markers_path()).expect("fixture readable")
}

/// One bin per 16 ps micro-time step over the whole 15-bit range, as in the firmware test: no
/// photon can fall outside.
fn full_range() -> BinSettings {
    BinSettings {
        bin_width_s: 16e-12,
        bins: 1 << 15,
        offset_s: 0.0,
    }
}

/// Coarser bins behind an offset, so that photons fall outside the window on both sides.
fn windowed() -> BinSettings {
    BinSettings {
        bin_width_s: 64e-12,
        bins: 200,
        offset_s: 1.6e-9,
    }
}

fn options(marker: u8) -> TttrOptions {
    TttrOptions::new(marker)
}

/// A direct `Histogrammer` run over the whole file with the same axis.
fn reference(file: &[u8], bins: &BinSettings, marker: u8, channels: u64) -> PatternHistograms {
    let res = Header::parse(file)
        .expect("header")
        .resolution()
        .expect("res");
    let mut cfg = HistogramConfig::new(
        marker,
        (bins.bin_width_s * 1e12).round() as u64,
        bins.bins as usize,
        res,
    );
    cfg.offset_ps = (bins.offset_s * 1e12).round() as i64;
    cfg.channels = channels;
    histogram_file(file, &cfg).expect("reference histograms")
}

async fn patterns(src: &mut TttrSource, n: u64) -> Vec<Histogram> {
    let mut out = Vec::new();
    for m in 0..n {
        src.begin_pattern(m).await.expect("begin");
        out.push(src.end_pattern(m).await.expect("end"));
    }
    out
}

fn assert_matches(hs: &[Histogram], r: &PatternHistograms) {
    assert_eq!(hs.len(), r.patterns());
    for (i, h) in hs.iter().enumerate() {
        assert_eq!(h.pattern, i as u64);
        assert_eq!(Some(&h.counts[..]), r.pattern(i), "pattern {i}");
        assert!(!h.saturated);
    }
}

fn setting(src: &TttrSource, name: &str) -> serde_json::Value {
    src.describe()
        .settings
        .into_iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no setting {name}"))
        .value
}

fn total(hs: &[Histogram]) -> u64 {
    hs.iter()
        .flat_map(|h| h.counts.iter())
        .map(|&c| u64::from(c))
        .sum()
}

fn assert_stats_match(s: &TttrStats, r: &PatternHistograms) {
    assert_eq!(s.patterns, r.patterns() as u64);
    assert_eq!(s.photons_binned, r.photons_binned);
    assert_eq!(s.dropped_before_first_marker, r.dropped_before_first_marker);
    assert_eq!(s.dropped_outside_window, r.dropped_outside_window);
    assert_eq!(s.dropped_other_channels, r.dropped_other_channels);
    assert_eq!(s.invalid_records, r.invalid_records);
    assert_eq!(s.records, r.records);
    assert_eq!(s.dropped_between_patterns, 0);
}

/// Marker-4 segments of the record bytes, straight from the decoder.
fn photons_per_line(data: &[u8]) -> (u64, Vec<u64>) {
    let mut before = 0;
    let mut lines: Vec<u64> = Vec::new();
    for e in decode(RT, data) {
        match e {
            Event::Photon { .. } => match lines.last_mut() {
                Some(n) => *n += 1,
                None => before += 1,
            },
            Event::Marker { mask, .. } if mask & LINE_START != 0 => lines.push(0),
            _ => {}
        }
    }
    (before, lines)
}

fn error_kind<T: std::fmt::Debug>(r: Result<T, DetectorError>) -> (ErrorKind, String) {
    let e = r.expect_err("should fail");
    (e.kind(), e.to_string())
}

async fn from_file_path(bins: &BinSettings) -> (TttrSource, Vec<Histogram>) {
    let mut src = TttrSource::open_file(markers_path(), options(LINE_START))
        .await
        .expect("opens");
    src.configure(bins).await.expect("configures");
    let hs = patterns(&mut src, 50).await;
    (src, hs)
}

#[tokio::test]
async fn real_file_through_the_detector_api_matches_the_histogrammer() {
    let file = markers_file();
    let data_offset = Header::parse(&file).expect("header").data_offset;
    let (before, lines) = photons_per_line(&file[data_offset..]);
    assert_eq!((before, lines.len()), (8, 50));

    let (mut src, hs) = from_file_path(&full_range()).await;
    let r = reference(&file, &full_range(), LINE_START, u64::MAX);
    assert_eq!(r.patterns(), 50);
    assert_matches(&hs, &r);
    for (i, h) in hs.iter().enumerate() {
        let sum: u64 = h.counts.iter().map(|&c| u64::from(c)).sum();
        assert_eq!(sum, lines[i], "line {i}");
        assert_eq!(h.counts.len(), 1 << 15);
    }
    assert_eq!(total(&hs), 73_779);
    let s = src.stats().clone();
    assert_stats_match(&s, &r);
    assert_eq!(s.photons_binned, 73_779);
    assert_eq!(s.dropped_before_first_marker, 8);
    assert_eq!(s.records, 104_776);
    assert_eq!(s.overflow_records, 30_889);

    let info = src.describe();
    assert_eq!(info.backend, "tttr");
    assert_eq!(info.model, "HydraHarp V2 T3");
    assert!(info.identity.ends_with("hydraharp_v2_t3_markers.ptu"));
    let unit = |name: &str| {
        info.settings
            .iter()
            .find(|s| s.name == name)
            .and_then(|s| s.unit.clone())
    };
    assert_eq!(unit("bin_width").as_deref(), Some("s"));
    assert_eq!(unit("offset").as_deref(), Some("s"));
    assert_eq!(unit("resolution").as_deref(), Some("s"));
    assert_eq!(unit("bins"), None);
    assert_eq!(setting(&src, "bins"), 32768);
    assert_eq!(setting(&src, "marker_mask"), 4);
    assert_eq!(setting(&src, "patterns_seen"), 50);
    assert_eq!(setting(&src, "photons_before_first_marker"), 8);
    assert_eq!(setting(&src, "photons_binned"), 73_779);
    assert_eq!(setting(&src, "stream"), "ended");
    let width = setting(&src, "bin_width").as_f64().expect("number");
    assert!((width - 16e-12).abs() < 1e-24);
    let res = setting(&src, "resolution").as_f64().expect("number");
    assert!((res - 1.6e-11).abs() < 1e-17);

    // Patterns already passed come from the buffer, unchanged.
    assert_eq!(src.end_pattern(3).await.expect("buffered"), hs[3]);
    assert_eq!(src.end_pattern(49).await.expect("buffered"), hs[49]);
    // The stream has no pattern 50.
    let (kind, msg) = error_kind(src.end_pattern(50).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(msg.contains("stream ended after 50 patterns"), "{msg}");
    assert_eq!(error_kind(src.begin_pattern(50).await).0, ErrorKind::Device);
}

#[tokio::test]
async fn real_file_with_an_offset_window_matches_the_histogrammer() {
    let file = markers_file();
    let (src, hs) = from_file_path(&windowed()).await;
    let r = reference(&file, &windowed(), LINE_START, u64::MAX);
    assert_matches(&hs, &r);
    assert_stats_match(src.stats(), &r);
    assert!(r.dropped_outside_window > 0, "the window cuts something");
    assert_eq!(
        src.stats().photons_binned + src.stats().dropped_outside_window,
        73_779
    );
    assert_eq!(src.bin_settings().bins, 200);
}

#[tokio::test]
async fn channel_mask_selects_channels() {
    let file = markers_file();
    let mut opts = options(LINE_START);
    opts.channels = 1 << 1;
    let mut src = TttrSource::open_file(markers_path(), opts)
        .await
        .expect("opens");
    src.configure(&full_range()).await.expect("configures");
    let hs = patterns(&mut src, 50).await;
    let r = reference(&file, &full_range(), LINE_START, 1 << 1);
    assert_matches(&hs, &r);
    assert_stats_match(src.stats(), &r);
    let s = src.stats();
    assert_eq!(s.photons_binned + s.dropped_before_first_marker, 20_954);
    assert_eq!(s.dropped_other_channels, 52_833);
}

/// Serves `bytes` to the first client on a loopback port, `chunk` bytes at a time with `delay`
/// between writes, then closes.
async fn serve(bytes: Vec<u8>, chunk: usize, delay: Duration) -> SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
    let addr = listener.local_addr().expect("addr");
    tokio::spawn(async move {
        let Ok((mut sock, _)) = listener.accept().await else {
            return;
        };
        for piece in bytes.chunks(chunk) {
            if sock.write_all(piece).await.is_err() {
                return;
            }
            tokio::time::sleep(delay).await;
        }
        let _ = sock.shutdown().await;
    });
    addr
}

#[tokio::test]
async fn tcp_stream_in_small_chunks_equals_the_file() {
    let (_, from_file) = from_file_path(&full_range()).await;
    let addr = serve(markers_file(), 1499, Duration::from_millis(1)).await;
    let mut src = TttrSource::open(&format!("tcp://{addr}"), options(LINE_START))
        .await
        .expect("connects and reads the header");
    assert_eq!(src.describe().identity, format!("tcp://{addr}"));
    assert_eq!(src.record_type(), RT);
    src.configure(&full_range()).await.expect("configures");
    let hs = patterns(&mut src, 50).await;
    assert_eq!(hs, from_file);
    assert_eq!(src.stats().dropped_before_first_marker, 8);
    let (kind, msg) = error_kind(src.end_pattern(50).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(msg.contains("stream ended after 50 patterns"), "{msg}");
}

#[tokio::test]
async fn duplex_pipe_with_a_dribbled_header_and_cancelled_reads_equals_the_file() {
    let (_, from_file) = from_file_path(&windowed()).await;
    let file = markers_file();
    let (mut tx, rx) = tokio::io::duplex(4096);
    let writer = tokio::spawn(async move {
        let (head, records) = file.split_at(7000);
        for piece in head.chunks(7).chain(records.chunks(777)) {
            if tx.write_all(piece).await.is_err() {
                return;
            }
            tokio::task::yield_now().await;
        }
    });
    let mut src = TttrSource::from_reader(rx, "pipe", options(LINE_START))
        .await
        .expect("header arrives");
    assert_eq!(src.describe().identity, "pipe");
    src.configure(&windowed()).await.expect("configures");
    let mut hs = Vec::new();
    for m in 0..50 {
        // An outer timeout that drops the call mid-read must not lose any byte.
        let _ = tokio::time::timeout(Duration::from_micros(20), src.end_pattern(m)).await;
        src.begin_pattern(m).await.expect("begin");
        hs.push(src.end_pattern(m).await.expect("end"));
    }
    assert_eq!(hs, from_file);
    writer.await.expect("writer finished");
}

/// The data offset and the record count of the real file.
fn layout(file: &[u8]) -> (usize, usize) {
    let off = Header::parse(file).expect("header").data_offset;
    (off, (file.len() - off) / 4)
}

/// Patterns started in the first `records` records.
fn markers_in(file: &[u8], records: usize) -> usize {
    let (off, _) = layout(file);
    decode(RT, &file[off..off + 4 * records])
        .filter(|e| matches!(e, Event::Marker { mask, .. } if mask & LINE_START != 0))
        .count()
}

#[tokio::test]
async fn a_stalled_stream_times_out_and_resumes() {
    let file = markers_file();
    let (off, records) = layout(&file);
    let half = off + 4 * (records / 2);
    let k = markers_in(&file, records / 2);
    assert!(k > 3 && k < 50, "{k} patterns start in the first half");
    let r = reference(&file, &full_range(), LINE_START, u64::MAX);

    let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
    let addr = listener.local_addr().expect("addr");
    let (release, stalled) = tokio::sync::oneshot::channel::<()>();
    let sent = file[..half].to_vec();
    tokio::spawn(async move {
        let Ok((mut sock, _)) = listener.accept().await else {
            return;
        };
        if sock.write_all(&sent).await.is_err() {
            return;
        }
        // Stall with the connection open until the test lets go (or gives up).
        let _ = tokio::time::timeout(Duration::from_secs(20), stalled).await;
    });

    let mut opts = options(LINE_START);
    opts.read_deadline = Duration::from_millis(200);
    let mut src = TttrSource::connect(&addr.to_string(), opts)
        .await
        .expect("connects");
    src.configure(&full_range()).await.expect("configures");
    let h0 = src.end_pattern(0).await.expect("early pattern");
    assert_eq!(Some(&h0.counts[..]), r.pattern(0));

    for _ in 0..2 {
        let started = Instant::now();
        let e = src.end_pattern(49).await.expect_err("stalled");
        let waited = started.elapsed();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(
            matches!(&e, DetectorError::Timeout { operation } if operation == "end_pattern"),
            "{e}"
        );
        assert!(
            waited >= Duration::from_millis(150) && waited < Duration::from_secs(3),
            "{waited:?}"
        );
    }
    assert_eq!(setting(&src, "stream"), "open");
    // Everything completed before the stall is still served.
    for m in 0..k - 1 {
        let h = src.end_pattern(m as u64).await.expect("complete pattern");
        assert_eq!(Some(&h.counts[..]), r.pattern(m), "pattern {m}");
    }

    // The server now closes on a record boundary: the pattern in progress is complete.
    drop(release);
    let last = src.end_pattern(k as u64 - 1).await.expect("last pattern");
    let prefix = reference(&file[..half], &full_range(), LINE_START, u64::MAX);
    assert_eq!(prefix.patterns(), k);
    assert_eq!(Some(&last.counts[..]), prefix.pattern(k - 1));
    let (kind, msg) = error_kind(src.end_pattern(49).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(
        msg.contains(&format!("stream ended after {k} patterns")),
        "{msg}"
    );
}

#[tokio::test]
async fn a_connection_closed_inside_a_record_serves_the_completed_patterns() {
    let file = markers_file();
    let (off, records) = layout(&file);
    let n = records / 3;
    let cut = off + 4 * n + 2;
    let k = markers_in(&file, n);
    let r = reference(&file, &full_range(), LINE_START, u64::MAX);
    let addr = serve(file[..cut].to_vec(), 4096, Duration::ZERO).await;
    let mut src = TttrSource::connect(&addr.to_string(), options(LINE_START))
        .await
        .expect("connects");
    src.configure(&full_range()).await.expect("configures");
    // Ask for a late pattern first: the whole stream is read before the answer.
    let (kind, msg) = error_kind(src.end_pattern(49).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(
        msg.contains(&format!("stream ended after {k} patterns")),
        "{msg}"
    );
    for m in 0..k - 1 {
        let h = src.end_pattern(m as u64).await.expect("completed pattern");
        assert_eq!(Some(&h.counts[..]), r.pattern(m), "pattern {m}");
    }
    let (kind, msg) = error_kind(src.end_pattern(k as u64 - 1).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("incomplete"), "{msg}");
    assert!(
        msg.contains(&format!("byte {}", off + 4 * n)),
        "names the cut record: {msg}"
    );
    assert_eq!(setting(&src, "stream"), "truncated");
}

#[tokio::test]
async fn a_reset_connection_is_a_disconnect() {
    let file = markers_file();
    let (off, records) = layout(&file);
    let part = file[..off + 4 * (records / 3)].to_vec();
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
    let addr = listener.local_addr().expect("addr");
    let (go, reset) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        let Ok((mut sock, _)) = listener.accept().await else {
            return;
        };
        if sock.write_all(&part).await.is_err() {
            return;
        }
        let _ = tokio::time::timeout(Duration::from_secs(20), reset).await;
        // Zero linger: closing sends RST, not FIN.
        let _ = sock.set_zero_linger();
        drop(sock);
    });
    let mut src = TttrSource::connect(&addr.to_string(), options(LINE_START))
        .await
        .expect("connects");
    src.configure(&full_range()).await.expect("configures");
    let h0 = src.end_pattern(0).await.expect("pattern 0");
    let _ = go.send(());
    let (kind, msg) = error_kind(src.end_pattern(49).await);
    assert_eq!(kind, ErrorKind::Disconnected, "{msg}");
    assert!(msg.contains("tcp://"), "{msg}");
    assert_eq!(src.end_pattern(0).await.expect("still buffered"), h0);
    assert_eq!(setting(&src, "stream"), "broken");
}

// ---- synthetic streams ------------------------------------------------------------------

const RES: f64 = 1e-12;

async fn synthetic(events: &[Event], opts: TttrOptions) -> TttrSource {
    let file = encode_file(RT, 1e-7, RES, events).expect("encodes");
    TttrSource::from_reader(std::io::Cursor::new(file), "memory", opts)
        .await
        .expect("opens")
}

fn photon(channel: u8, time: u64, dtime: u16) -> Event {
    Event::Photon {
        channel,
        time,
        dtime,
    }
}

fn marker(mask: u8, time: u64) -> Event {
    Event::Marker { mask, time }
}

/// 4 ps bins from 8 ps: the window is [8, 24) ps of micro time.
fn small_axis() -> BinSettings {
    BinSettings {
        bin_width_s: 4e-12,
        bins: 4,
        offset_s: 8e-12,
    }
}

fn edge_case_events() -> Vec<Event> {
    vec![
        photon(0, 0, 10), // before the first marker
        marker(4, 5),     // pattern 0
        photon(0, 5, 8),  // bin 0
        photon(0, 6, 23), // bin 3
        photon(0, 6, 24), // past the window
        photon(0, 6, 7),  // before the window
        photon(2, 7, 10), // channel not selected
        Event::Overflow { count: 3 },
        photon(1, 3 * 1024 + 1, 12), // bin 1, after the explicit overflow
        marker(4, 5_000_000),        // pattern 1, after many implicit overflows: no photons
        marker(4, 5_000_001),        // pattern 2
        marker(8, 5_000_002),        // another marker input
        photon(0, 9_000_000_000, 20), // bin 3, after a long gap
        marker(4, 9_000_000_001),    // pattern 3: empty, ended by the end of the stream
    ]
}

#[tokio::test]
async fn synthetic_edge_cases() {
    let events = edge_case_events();
    let mut opts = options(4);
    opts.channels = 0b11;
    let mut src = synthetic(&events, opts).await;
    src.configure(&small_axis()).await.expect("configures");
    let hs = patterns(&mut src, 4).await;
    let counts: Vec<Vec<u32>> = hs.iter().map(|h| h.counts.clone()).collect();
    assert_eq!(
        counts,
        vec![
            vec![1, 1, 0, 1],
            vec![0, 0, 0, 0],
            vec![0, 0, 0, 1],
            vec![0, 0, 0, 0]
        ]
    );
    let s = src.stats().clone();
    assert_eq!(s.patterns, 4);
    assert_eq!(s.photons_binned, 4);
    assert_eq!(s.dropped_before_first_marker, 1);
    assert_eq!(s.dropped_outside_window, 2);
    assert_eq!(s.dropped_other_channels, 1);
    assert!(s.overflow_records > 1, "{}", s.overflow_records);
    let file = encode_file(RT, 1e-7, RES, &events).expect("encodes");
    let r = reference(&file, &small_axis(), 4, 0b11);
    assert_matches(&hs, &r);
    assert_stats_match(&s, &r);
    assert_eq!(setting(&src, "photons_outside_window"), 2);
    assert_eq!(setting(&src, "photons_other_channels"), 1);
    let (kind, msg) = error_kind(src.end_pattern(4).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(msg.contains("stream ended after 4 patterns"), "{msg}");
}

#[tokio::test]
async fn end_marker_closes_a_pattern_early() {
    let mut opts = options(4);
    opts.channels = 0b11;
    opts.end_marker_mask = 8;
    let mut src = synthetic(&edge_case_events(), opts).await;
    src.configure(&small_axis()).await.expect("configures");
    let hs = patterns(&mut src, 4).await;
    assert_eq!(hs[0].counts, vec![1, 1, 0, 1]);
    // Pattern 2 ends at the marker-8 record; the photon after it belongs to no pattern.
    assert_eq!(hs[2].counts, vec![0, 0, 0, 0]);
    assert_eq!(src.stats().dropped_between_patterns, 1);
    assert_eq!(setting(&src, "photons_between_patterns"), 1);
    assert_eq!(src.stats().photons_binned, 3);
}

#[tokio::test]
async fn end_marker_on_the_real_file_keeps_only_the_lines() {
    let file = markers_file();
    let (off, _) = layout(&file);
    // Independent count of the photons between each start and its stop.
    let mut inside: Vec<u64> = Vec::new();
    let mut open = false;
    for e in decode(RT, &file[off..]) {
        match e {
            Event::Marker { mask, .. } if mask & LINE_START != 0 => {
                inside.push(0);
                open = true;
            }
            Event::Marker { mask, .. } if mask & LINE_STOP != 0 => open = false,
            Event::Photon { .. } if open => {
                if let Some(n) = inside.last_mut() {
                    *n += 1;
                }
            }
            _ => {}
        }
    }
    let mut opts = options(LINE_START);
    opts.end_marker_mask = LINE_STOP;
    let mut src = TttrSource::open_file(markers_path(), opts)
        .await
        .expect("opens");
    src.configure(&full_range()).await.expect("configures");
    let hs = patterns(&mut src, 50).await;
    for (i, h) in hs.iter().enumerate() {
        let sum: u64 = h.counts.iter().map(|&c| u64::from(c)).sum();
        assert_eq!(sum, inside[i], "line {i}");
    }
    let s = src.stats();
    assert_eq!(s.photons_binned, inside.iter().sum::<u64>());
    assert_eq!(s.photons_binned + s.dropped_between_patterns, 73_779);
}

#[tokio::test]
async fn no_markers_means_no_patterns() {
    let events: Vec<Event> = (0..10).map(|t| photon(0, t, 5)).collect();
    let mut src = synthetic(&events, options(1)).await;
    src.configure(&small_axis()).await.expect("configures");
    src.begin_pattern(0)
        .await
        .expect("not known to be missing yet");
    let (kind, msg) = error_kind(src.end_pattern(0).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(msg.contains("stream ended after 0 patterns"), "{msg}");
    assert_eq!(setting(&src, "photons_before_first_marker"), 10);
    assert_eq!(setting(&src, "patterns_seen"), 0);
    assert!(src.stream_ended());
    // Once the end is known, begin_pattern refuses too.
    assert_eq!(error_kind(src.begin_pattern(0).await).0, ErrorKind::Device);
}

#[tokio::test]
async fn old_patterns_are_evicted_from_a_bounded_buffer() {
    let mut events = Vec::new();
    for m in 0..10u16 {
        events.push(marker(1, u64::from(m) * 10));
        events.push(photon(0, u64::from(m) * 10 + 1, m));
    }
    let mut opts = options(1);
    opts.buffered_patterns = 4;
    let mut src = synthetic(&events, opts).await;
    src.configure(&BinSettings {
        bin_width_s: 1e-12,
        bins: 10,
        offset_s: 0.0,
    })
    .await
    .expect("configures");
    let h9 = src.end_pattern(9).await.expect("last pattern");
    assert_eq!(h9.counts[9], 1);
    for m in 6..10u64 {
        let h = src.end_pattern(m).await.expect("buffered");
        assert_eq!(h.pattern, m);
        assert_eq!(h.counts[m as usize], 1);
    }
    for m in [0u64, 5] {
        let (kind, msg) = error_kind(src.end_pattern(m).await);
        assert_eq!(kind, ErrorKind::Device);
        assert!(msg.contains("no longer buffered"), "{msg}");
        assert!(src.begin_pattern(m).await.is_err());
    }
    assert_eq!(setting(&src, "buffered_patterns"), 4);
}

#[tokio::test]
async fn settings_the_histogrammer_refuses_are_refused() {
    let mut src = synthetic(&edge_case_events(), options(4)).await;
    let before = src.bin_settings();
    let cases = [
        (
            BinSettings {
                bins: (1 << 20) + 1,
                ..small_axis()
            },
            "bins",
        ),
        (
            BinSettings {
                bins: 0,
                ..small_axis()
            },
            "bins",
        ),
        (
            BinSettings {
                bin_width_s: 1.5e-12,
                ..small_axis()
            },
            "bin_width_s",
        ),
        (
            BinSettings {
                bin_width_s: 0.0,
                ..small_axis()
            },
            "bin_width_s",
        ),
        (
            BinSettings {
                bin_width_s: f64::NAN,
                ..small_axis()
            },
            "bin_width_s",
        ),
        (
            BinSettings {
                offset_s: 2.0,
                ..small_axis()
            },
            "offset_s",
        ),
        (
            BinSettings {
                offset_s: 0.5e-12,
                ..small_axis()
            },
            "offset_s",
        ),
        (
            BinSettings {
                offset_s: -1e-12,
                ..small_axis()
            },
            "offset_s",
        ),
    ];
    for (bins, name) in cases {
        match src.configure(&bins).await {
            Err(DetectorError::InvalidSetting { setting, message }) => {
                assert_eq!(setting, name, "{bins:?}: {message}");
            }
            other => panic!("{bins:?} gave {other:?}"),
        }
    }
    assert_eq!(
        src.bin_settings(),
        before,
        "a refused setting changes nothing"
    );
    // The largest accepted histogram.
    src.configure(&BinSettings {
        bin_width_s: 1e-12,
        bins: 1 << 20,
        offset_s: 0.0,
    })
    .await
    .expect("2^20 bins are allowed");
    assert_eq!(setting(&src, "buffered_patterns"), 16);
}

#[tokio::test]
async fn the_native_axis_is_used_until_configure() {
    let mut src = synthetic(&edge_case_events(), options(4)).await;
    let b = src.bin_settings();
    assert_eq!(b.bins, 1 << 15);
    assert!((b.bin_width_s - 1e-12).abs() < 1e-24);
    let h = src.end_pattern(0).await.expect("pattern 0");
    assert_eq!(h.counts.len(), 1 << 15);
    assert_eq!(h.counts[8] + h.counts[23] + h.counts[24] + h.counts[7], 4);
}

#[tokio::test]
async fn corrupt_and_unusable_streams_are_protocol_errors() {
    let open = |bytes: Vec<u8>, opts: TttrOptions| async move {
        TttrSource::from_reader(std::io::Cursor::new(bytes), "memory", opts).await
    };
    let (kind, msg) = error_kind(open(b"PQHISTO\0 not tttr at all".to_vec(), options(4)).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("magic"), "{msg}");

    let file = markers_file();
    let (kind, msg) = error_kind(open(file[..3000].to_vec(), options(4)).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("inside the PTU header"), "{msg}");

    let mut small = options(4);
    small.max_header_bytes = 4096;
    let (kind, msg) = error_kind(open(file.clone(), small).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("header size cap"), "{msg}");

    let t2 = encode_file(RecordType::HydraHarpV2T2, 1e-12, 1e-12, &[marker(1, 0)]).expect("t2");
    let (kind, msg) = error_kind(open(t2, options(1)).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("no micro time"), "{msg}");

    // A record that decodes as nothing any device writes is counted, not fatal.
    let events = [marker(1, 0), Event::Invalid { word: 0x8000_0000 }];
    let mut src = synthetic(&events, options(1)).await;
    src.end_pattern(0).await.expect("pattern 0");
    assert_eq!(src.stats().invalid_records, 1);
    assert_eq!(setting(&src, "invalid_records"), 1);

    // A stream cut inside a record: completed patterns are fine, the cut one is not.
    let mut cut = encode_file(RT, 1e-7, RES, &edge_case_events()).expect("encodes");
    cut.truncate(cut.len() - 3);
    let mut src = open(cut, options(4)).await.expect("header is whole");
    // The cut record is pattern 3's marker, so pattern 2 is the one left open.
    for m in 0..2 {
        src.end_pattern(m).await.expect("complete pattern");
    }
    let (kind, msg) = error_kind(src.end_pattern(2).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("pattern 2 is incomplete"), "{msg}");
    let (kind, msg) = error_kind(src.end_pattern(3).await);
    assert_eq!(kind, ErrorKind::Device);
    assert!(msg.contains("stream ended after 3 patterns"), "{msg}");
}

#[tokio::test]
async fn unreachable_sources_are_disconnects() {
    let missing = std::env::temp_dir().join(format!("r3dcgi-tttr-missing-{}", std::process::id()));
    let (kind, _) = error_kind(TttrSource::open_file(&missing, options(4)).await);
    assert_eq!(kind, ErrorKind::Disconnected);

    let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
    let addr = listener.local_addr().expect("addr");
    drop(listener);
    let (kind, _) = error_kind(TttrSource::connect(&addr.to_string(), options(4)).await);
    assert_eq!(kind, ErrorKind::Disconnected);

    // A server that accepts but never sends a header.
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
    let addr = listener.local_addr().expect("addr");
    tokio::spawn(async move {
        if let Ok((sock, _)) = listener.accept().await {
            tokio::time::sleep(Duration::from_secs(20)).await;
            drop(sock);
        }
    });
    let mut opts = options(4);
    opts.read_deadline = Duration::from_millis(200);
    let (kind, _) = error_kind(TttrSource::connect(&addr.to_string(), opts).await);
    assert_eq!(kind, ErrorKind::Timeout);

    let (kind, _) = error_kind(TttrSource::open_file(markers_path(), options(0)).await);
    assert_eq!(kind, ErrorKind::InvalidSetting);
}

// ---- histograms_from_file ---------------------------------------------------------------

/// A temporary file removed on drop, unique per test and process.
struct TempFile(PathBuf);

impl TempFile {
    fn new(tag: &str, bytes: &[u8]) -> Self {
        let path = std::env::temp_dir().join(format!(
            "r3dcgi-tttr-{tag}-{}-{:?}.ptu",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::write(&path, bytes).expect("temp file written");
        Self(path)
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[tokio::test]
async fn histograms_from_file_equals_histogram_file() {
    let file = markers_file();
    let res = Header::parse(&file)
        .expect("header")
        .resolution()
        .expect("res");
    for (width, bins, offset) in [
        (16u64, 1usize << 15, 0i64),
        (64, 200, 1600),
        (32, 100, -320),
    ] {
        let (flat, m, stats) =
            histograms_from_file(markers_path(), LINE_START, width, bins, offset)
                .await
                .expect("histograms");
        let mut cfg = HistogramConfig::new(LINE_START, width, bins, res);
        cfg.offset_ps = offset;
        let r = histogram_file(&file, &cfg).expect("reference");
        assert_eq!(m, 50);
        assert_eq!(flat, r.counts, "{width} ps x {bins} from {offset} ps");
        assert_stats_match(&stats, &r);
    }
    let (flat, m, stats) = histograms_from_file(markers_path(), LINE_START, 16, 1 << 15, 0)
        .await
        .expect("histograms");
    assert_eq!(flat.len(), 50 << 15);
    assert_eq!(m, 50);
    assert_eq!(stats.photons_binned, 73_779);
    assert_eq!(stats.dropped_before_first_marker, 8);

    // The same through the detector API.
    let (_, hs) = from_file_path(&full_range()).await;
    let api: Vec<u32> = hs.into_iter().flat_map(|h| h.counts).collect();
    assert_eq!(api, flat);
}

#[tokio::test]
async fn histograms_from_file_edge_cases() {
    // The file without markers: no patterns, every photon counted as dropped.
    let (flat, m, stats) =
        histograms_from_file(fixture_path("hydraharp_v2_t3.ptu"), LINE_START, 64, 128, 0)
            .await
            .expect("histograms");
    assert_eq!((flat.len(), m), (0, 0));
    assert_eq!(stats.dropped_before_first_marker, 77_883);
    assert_eq!(stats.records, 106_349);

    let mut cut = encode_file(RT, 1e-7, RES, &edge_case_events()).expect("encodes");
    cut.truncate(cut.len() - 1);
    let tmp = TempFile::new("cut", &cut);
    let (kind, msg) = error_kind(histograms_from_file(&tmp.0, 4, 4, 4, 8).await);
    assert_eq!(kind, ErrorKind::Protocol);
    assert!(msg.contains("input ends inside"), "{msg}");

    let whole = encode_file(RT, 1e-7, RES, &edge_case_events()).expect("encodes");
    let tmp = TempFile::new("whole", &whole);
    let (flat, m, stats) = histograms_from_file(&tmp.0, 4, 4, 4, 8)
        .await
        .expect("histograms");
    assert_eq!(m, 4);
    assert_eq!(flat, vec![2, 1, 0, 1, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0]);
    // Every channel is used here, so the channel-2 photon (micro time 10 ps) is binned.
    assert_eq!(stats.dropped_other_channels, 0);
    assert_eq!(stats.photons_binned, 5);

    for (mask, width, bins, name) in [
        (0u8, 4u64, 4usize, "marker_mask"),
        (4, 0, 4, "bin_width_ps"),
        (4, 4, 0, "bins"),
        (4, 4, (1 << 20) + 1, "bins"),
    ] {
        match histograms_from_file(&tmp.0, mask, width, bins, 0).await {
            Err(DetectorError::InvalidSetting { setting, .. }) => assert_eq!(setting, name),
            other => panic!("{name}: {other:?}"),
        }
    }
    let (kind, _) =
        error_kind(histograms_from_file(tmp.0.with_extension("none"), 4, 4, 4, 0).await);
    assert_eq!(kind, ErrorKind::Disconnected);
}
