//! The PTU reader against two real HydraHarp V2 T3 files. The expected numbers come from the
//! table in the shared data README, which was produced by independent decoders, so these tests
//! catch layout or overflow-accounting mistakes that synthetic round trips cannot.

use std::collections::BTreeMap;
use std::path::PathBuf;

use r3dcgi_firmware_protocols::ptu::{
    decode, histogram_file, summarize, Event, Header, HistogramConfig, Histogrammer, RecordType,
    TagValue,
};

fn fixture(name: &str) -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/ptu")
        .join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// The header stores the resolutions at full precision; the table rounds them.
fn assert_close(actual: f64, table: f64) {
    assert!(
        ((actual - table) / table).abs() < 1e-6,
        "{actual} is not {table}"
    );
}

#[test]
fn hydraharp_v2_t3_matches_the_table() {
    let file = fixture("hydraharp_v2_t3.ptu");
    assert_eq!(file.len(), 431_196);
    let header = Header::parse(&file).expect("header parses");
    assert_eq!(header.version, "1.0.00");
    assert_eq!(header.data_offset, 5800);
    assert_eq!(header.record_type(), Ok(RecordType::HydraHarpV2T3));
    assert_eq!(header.number_of_records(), Ok(106_349));
    assert_eq!(
        header.tag("HW_Type").and_then(|t| t.value.as_str()),
        Some("HydraHarp")
    );

    let s = summarize(&file).expect("summarises");
    assert_eq!(s.record_type_code, 0x0101_0304);
    assert_eq!(s.record_type, "HydraHarp V2 T3");
    assert_eq!(s.data_offset, 5800);
    assert_eq!(s.header_records, Some(106_349));
    assert_eq!(s.counts.records, 106_349);
    assert_eq!(s.trailing_bytes, 0);
    assert_eq!(
        s.counts.photons_per_channel,
        BTreeMap::from([(0, 45_012), (1, 32_871)])
    );
    assert_eq!(s.counts.photons, 77_883);
    assert_eq!(s.counts.overflow_records, 28_466);
    assert_eq!(s.counts.overflows, 48_827);
    assert!(s.counts.markers_per_mask.is_empty());
    assert_eq!(s.counts.syncs, 0);
    assert_eq!(s.counts.invalid_records, 0);
    assert_eq!(s.counts.last_photon_time, Some(49_999_358));
    let global = s
        .global_resolution_s
        .expect("has MeasDesc_GlobalResolution");
    let res = s.resolution_s.expect("has MeasDesc_Resolution");
    assert_close(global, 2.000016e-07);
    assert_close(res, 6.4e-11);
    assert_eq!(global, header.global_resolution().expect("float"));
    assert_eq!(res, header.resolution().expect("float"));
}

#[test]
fn hydraharp_v2_t3_markers_matches_the_table() {
    let file = fixture("hydraharp_v2_t3_markers.ptu");
    assert_eq!(file.len(), 426_072);
    let header = Header::parse(&file).expect("header parses");
    assert_eq!(header.data_offset, 6968);
    assert_eq!(
        header.tag("ImgHdr_PixX").map(|t| &t.value),
        Some(&TagValue::Int(50))
    );
    assert_eq!(
        header.tag("ImgHdr_LineStart").map(|t| &t.value),
        Some(&TagValue::Int(3))
    );

    let s = summarize(&file).expect("summarises");
    assert_eq!(s.record_type_code, 0x0101_0304);
    assert_eq!(s.data_offset, 6968);
    assert_eq!(s.counts.records, 104_776);
    assert_eq!(s.header_records, Some(104_776));
    assert_eq!(
        s.counts.photons_per_channel,
        BTreeMap::from([(0, 52_833), (1, 20_954)])
    );
    assert_eq!(s.counts.photons, 73_787);
    assert_eq!(s.counts.overflow_records, 30_889);
    assert_eq!(s.counts.overflows, 412_333);
    assert_eq!(
        s.counts.markers_per_mask,
        BTreeMap::from([(4, 50), (8, 50)])
    );
    assert_eq!(s.counts.invalid_records, 0);
    assert_eq!(s.counts.last_photon_time, Some(422_229_850));
    assert_close(s.global_resolution_s.expect("present"), 2.5000025e-08);
    assert_close(s.resolution_s.expect("present"), 1.6e-11);
}

/// Line-start marker (bitmask 4, `ImgHdr_LineStart` = 3, i.e. the third marker input).
const LINE_START: u8 = 4;
/// Line-stop marker (bitmask 8).
const LINE_STOP: u8 = 8;

#[test]
fn markers_file_splits_into_fifty_lines() {
    let file = fixture("hydraharp_v2_t3_markers.ptu");
    let header = Header::parse(&file).expect("header parses");
    let resolution = header.resolution().expect("float");
    let data = &file[header.data_offset..];

    // Independent split: photons between consecutive line starts, straight from the events.
    let mut before_first = 0u64;
    let mut per_line: Vec<u64> = Vec::new();
    let mut starts = Vec::new();
    let mut stops = Vec::new();
    for event in decode(RecordType::HydraHarpV2T3, data) {
        match event {
            Event::Photon { .. } => match per_line.last_mut() {
                Some(n) => *n += 1,
                None => before_first += 1,
            },
            Event::Marker { mask, time } if mask == LINE_START => {
                per_line.push(0);
                starts.push(time);
            }
            Event::Marker { mask, time } if mask == LINE_STOP => stops.push(time),
            _ => {}
        }
    }
    assert_eq!(starts.len(), 50);
    assert_eq!(stops.len(), 50);
    // Each line stop falls between its own start and the next line's start.
    for (i, stop) in stops.iter().enumerate() {
        assert!(starts[i] < *stop, "line {i}");
        if let Some(next) = starts.get(i + 1) {
            assert!(stop < next, "line {i}");
        }
    }
    let after_first: u64 = per_line.iter().sum();
    assert_eq!(before_first, 8);
    assert_eq!(after_first, 73_779);
    assert_eq!(before_first + after_first, 73_787);

    // One bin per dtime value (16 ps bins, 16 ps resolution, 2^15 bins = the whole 15-bit
    // dtime range), so no photon can fall outside the window.
    let config = HistogramConfig::new(LINE_START, 16, 1 << 15, resolution);
    let h = histogram_file(&file, &config).expect("histograms");
    assert_eq!(h.patterns(), 50);
    assert_eq!(h.pattern_starts, starts);
    // Marker 4 only starts a segment; the histogrammer has no notion of a stop marker, so the
    // photons recorded during the flyback after a line's marker 8 stay in that line's segment,
    // and the last segment runs to the end of the file. Hence the sum is every photon after
    // the first marker 4 (73779), not only the photons between start and stop markers; the 8
    // photons before the first line start are dropped and counted.
    let sum: u64 = h.counts.iter().map(|&c| u64::from(c)).sum();
    assert_eq!(sum, after_first);
    assert_eq!(h.photons_binned, after_first);
    assert_eq!(h.dropped_before_first_marker, before_first);
    assert_eq!(h.dropped_outside_window, 0);
    assert_eq!(h.dropped_other_channels, 0);
    assert_eq!(h.records, 104_776);
    for (i, &n) in per_line.iter().enumerate() {
        let row = h.pattern(i).expect("pattern exists");
        assert_eq!(
            row.iter().map(|&c| u64::from(c)).sum::<u64>(),
            n,
            "line {i}"
        );
    }

    // Fed in odd-sized chunks, as from a pipe, the result is identical.
    let mut streamed = Histogrammer::new(RecordType::HydraHarpV2T3, &config).expect("valid");
    for chunk in data.chunks(4093) {
        streamed.push(chunk).expect("fits the caps");
    }
    assert_eq!(streamed.finish().expect("ends on a record"), h);

    // Channel selection: only channel 1 photons after the first line start.
    let mut ch1 = config.clone();
    ch1.channels = 1 << 1;
    let h1 = histogram_file(&file, &ch1).expect("histograms");
    assert_eq!(
        h1.photons_binned + h1.dropped_before_first_marker,
        20_954,
        "every channel 1 photon is either binned or before the first line"
    );
    assert_eq!(h1.dropped_other_channels, 52_833);
}
