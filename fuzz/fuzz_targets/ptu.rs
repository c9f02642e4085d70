//! Fuzzes the PTU reader: header parsing, record decoding for every record type and the
//! incremental per-pattern histogrammer, which all take untrusted bytes from files and sockets.
#![no_main]

use libfuzzer_sys::fuzz_target;
use r3dcgi_firmware_protocols::ptu::{
    decode, summarize, EventCounts, Header, HistogramConfig, Histogrammer, RecordType,
};

fuzz_target!(|data: &[u8]| {
    // As a file: header, then whatever follows it.
    if let Ok(header) = Header::parse(data) {
        let _ = header.record_type();
        let _ = header.number_of_records();
        let _ = header.global_resolution();
        let _ = header.resolution();
    }
    let _ = summarize(data);

    // As a bare record stream: the first byte picks the layout and the chunking, so split
    // records and every decoder get exercised.
    let Some((&selector, records)) = data.split_first() else {
        return;
    };
    let record_type = RecordType::ALL[usize::from(selector) % RecordType::ALL.len()];
    let mut counts = EventCounts::default();
    for event in decode(record_type, records) {
        counts.add(&event);
    }
    if record_type.is_t3() {
        let mut config = HistogramConfig::new(selector | 1, 1 + u64::from(selector), 64, 16e-12);
        config.offset_ps = i64::from(selector) - 128;
        config.max_patterns = 256;
        if let Ok(mut histogrammer) = Histogrammer::new(record_type, &config) {
            let chunk = 1 + usize::from(selector % 7);
            for part in records.chunks(chunk) {
                if histogrammer.push(part).is_err() {
                    break;
                }
            }
            let _ = histogrammer.finish();
        }
    }
});
