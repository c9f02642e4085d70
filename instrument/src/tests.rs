use super::*;
use proptest::prelude::*;

fn parse(text: &str) -> Result<Instrument, InstrumentError> {
    Instrument::from_json_str(text, "test")
}

fn err(text: &str) -> InstrumentError {
    parse(text).expect_err("instrument should be rejected")
}

/// An instrument with every field away from its default.
fn unusual() -> Instrument {
    Instrument {
        laser: Laser {
            pulse_energy_j: 3.5e-8,
            wavelength_m: 905e-9,
            pulse_sigma_s: 0.4e-9,
            waist_mm: 18.75,
            center_mm: [3.0, -1.25],
        },
        receiver: Receiver {
            aperture_diameter_mm: 50.8,
        },
        detector: Detector {
            efficiency: 0.14,
            dark_count_rate_hz: 250.0,
            ambient_rate_hz: 0.0,
            jitter_sigma_ps: 35.0,
            saturation_counts_per_bin: 65535,
        },
        time_offset_s: 0.4e-9,
    }
}

#[test]
fn the_json_form_round_trips() {
    for inst in [Instrument::default(), unusual()] {
        let text = serde_json::to_string_pretty(&inst.to_json()).expect("json");
        let back = parse(&text).expect("reparse");
        // Time offsets go through ns and back: equal to rounding.
        assert!((back.time_offset_s - inst.time_offset_s).abs() < 1e-24);
        let back = Instrument {
            time_offset_s: inst.time_offset_s,
            ..back
        };
        assert_eq!(back, inst);
        // The serde form is the same JSON.
        let via_serde: Instrument =
            serde_json::from_value(serde_json::to_value(inst).expect("ser")).expect("de");
        assert_eq!(via_serde.laser, inst.laser);
        assert_eq!(via_serde.detector, inst.detector);
    }
    assert_eq!(
        unusual().to_json()["laser"]["center_mm"],
        json!([3.0, -1.25])
    );
    assert!((unusual().to_json()["time_offset_ns"].as_f64().expect("ns") - 0.4).abs() < 1e-12);
}

#[test]
fn every_field_is_optional_and_defaults_as_before() {
    let d = parse("{}").expect("empty");
    assert_eq!(d, Instrument::default());
    assert_eq!(d.laser.pulse_energy_j, 1e-9);
    assert_eq!(d.laser.wavelength_m, 1550e-9);
    assert_eq!(d.laser.pulse_sigma_s, 1e-9);
    assert_eq!(d.laser.waist_mm, 25.0);
    assert_eq!(d.laser.center_mm, [0.0, 0.0]);
    assert_eq!(d.receiver.aperture_diameter_mm, 25.4);
    assert_eq!(d.detector.efficiency, 0.2);
    assert_eq!(d.detector.dark_count_rate_hz, 1000.0);
    assert_eq!(d.detector.ambient_rate_hz, 1e5);
    assert_eq!(d.detector.jitter_sigma_ps, 50.0);
    assert_eq!(d.detector.saturation_counts_per_bin, 1_000_000);
    assert_eq!(d.time_offset_s, 0.0);
    let partial = parse(
        r#"{"laser": {"waist_mm": 18.75, "center_mm": [3, 0]}, "time_offset_ns": 0.4,
            "detector": {"saturation_counts_per_bin": 1e3}, "receiver": {}}"#,
    )
    .expect("partial");
    assert_eq!(partial.laser.waist_mm, 18.75);
    assert_eq!(partial.laser.center_mm, [3.0, 0.0]);
    assert_eq!(partial.laser.pulse_energy_j, 1e-9);
    assert!((partial.time_offset_s - 0.4e-9).abs() < 1e-22);
    assert_eq!(partial.detector.saturation_counts_per_bin, 1000);
    assert_eq!(partial.detector.efficiency, 0.2);
    assert_eq!(partial.receiver, Receiver::default());
    let negative = parse(r#"{"time_offset_ns": -2.5}"#).expect("a negative delay");
    assert!((negative.time_offset_s + 2.5e-9).abs() < 1e-22);
}

/// One case per line: error kind, the field named, text the message must contain, the JSON.
const ERROR_CASES: &str = r#"
    unknown-field | colour                      | `colour`           | {"colour": 1}
    unknown-field | laser.power_w               | `laser.power_w`    | {"laser": {"power_w": 1}}
    unknown-field | receiver.focal_mm           | receiver           | {"receiver": {"focal_mm": 50}}
    unknown-field | detector.gain               | detector.gain      | {"detector": {"gain": 2}}
    invalid-value | laser.pulse_energy_j        | (0, 1] J, got 0    | {"laser": {"pulse_energy_j": 0}}
    invalid-value | laser.pulse_energy_j        | got -1e-9          | {"laser": {"pulse_energy_j": -1e-9}}
    invalid-value | laser.pulse_energy_j        | a number           | {"laser": {"pulse_energy_j": "1nJ"}}
    invalid-value | laser.wavelength_m          | [1e-7, 1e-4] m     | {"laser": {"wavelength_m": 0}}
    invalid-value | laser.wavelength_m          | [1e-7, 1e-4] m     | {"laser": {"wavelength_m": 1550}}
    invalid-value | laser.pulse_sigma_s         | (0, 1e-6] s        | {"laser": {"pulse_sigma_s": 0}}
    invalid-value | laser.waist_mm              | (0, 10000] mm      | {"laser": {"waist_mm": 0}}
    invalid-value | laser.waist_mm              | (0, 10000] mm      | {"laser": {"waist_mm": -25}}
    invalid-value | laser.center_mm             | array of 2         | {"laser": {"center_mm": [1]}}
    invalid-value | laser.center_mm             | array of 2         | {"laser": {"center_mm": 3}}
    invalid-value | laser.center_mm[1]          | a number           | {"laser": {"center_mm": [1, "a"]}}
    invalid-value | laser.center_mm[0]          | mm                 | {"laser": {"center_mm": [1e9, 0]}}
    invalid-value | receiver.aperture_diameter_mm | (0, 10000] mm    | {"receiver": {"aperture_diameter_mm": 0}}
    invalid-value | detector.efficiency         | (0, 1]             | {"detector": {"efficiency": 0}}
    invalid-value | detector.efficiency         | (0, 1]             | {"detector": {"efficiency": 1.2}}
    invalid-value | detector.dark_count_rate_hz | [0, 1e12] Hz       | {"detector": {"dark_count_rate_hz": -1}}
    invalid-value | detector.ambient_rate_hz    | [0, 1e12] Hz       | {"detector": {"ambient_rate_hz": -0.5}}
    invalid-value | detector.ambient_rate_hz    | [0, 1e12] Hz       | {"detector": {"ambient_rate_hz": 1e13}}
    invalid-value | detector.jitter_sigma_ps    | [0, 1e6] ps        | {"detector": {"jitter_sigma_ps": -3}}
    invalid-value | detector.saturation_counts_per_bin | integer     | {"detector": {"saturation_counts_per_bin": 2.5}}
    invalid-value | detector.saturation_counts_per_bin | [1,         | {"detector": {"saturation_counts_per_bin": 0}}
    invalid-value | detector.saturation_counts_per_bin | [1,         | {"detector": {"saturation_counts_per_bin": 1e10}}
    invalid-value | time_offset_ns              | ns                 | {"time_offset_ns": 1e7}
    invalid-value | time_offset_ns              | a number           | {"time_offset_ns": null}
    invalid-value | detector                    | an object          | {"detector": 3}
    invalid-value | laser                       | an object          | {"laser": [1]}
"#;

#[test]
fn every_bad_field_is_named_with_its_unit_and_range() {
    for line in ERROR_CASES.lines().filter(|l| !l.trim().is_empty()) {
        let cols: Vec<&str> = line.splitn(4, '|').map(str::trim).collect();
        let [kind, field, needle, text] = cols[..] else {
            panic!("bad case line {line}");
        };
        let e = err(text);
        assert_eq!(e.kind(), kind, "{text} -> {e}");
        assert_eq!(e.field(), Some(field), "{text} -> {e}");
        let message = e.to_string();
        assert!(message.contains(field), "{text} -> {message}");
        assert!(message.contains(needle), "{text} -> {message}");
    }
}

#[test]
fn text_that_is_not_an_instrument_is_a_parse_error_naming_the_source() {
    for text in ["", "[1, 2]", "{\"laser\": ", "3"] {
        let e = Instrument::from_json_str(text, "bench.json").expect_err("not an object");
        assert_eq!(e.kind(), "parse", "{text}");
        assert!(e.to_string().contains("bench.json"), "{e}");
        assert_eq!(e.field(), None);
    }
    let e = Instrument::from_json_value(&json!("x")).expect_err("a string");
    assert_eq!(e.kind(), "invalid-value");
}

#[test]
fn files_are_read_and_missing_ones_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("rig.json");
    std::fs::write(&path, unusual().to_json().to_string()).expect("write");
    let back = Instrument::from_file(&path).expect("file");
    assert_eq!(back.laser, unusual().laser);
    let gone = dir.path().join("gone.json");
    let e = Instrument::from_file(&gone).expect_err("no file");
    assert_eq!(e.kind(), "io");
    assert!(e.to_string().contains("gone.json"), "{e}");
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"laser": {"waist": 3}}"#).expect("write");
    let e = Instrument::from_file(&bad).expect_err("typo");
    assert_eq!(e.field(), Some("laser.waist"));
}

#[test]
fn serde_applies_the_same_checks() {
    let e = serde_json::from_value::<Instrument>(json!({"detector": {"efficiency": 2}}))
        .expect_err("range");
    assert!(e.to_string().contains("detector.efficiency"), "{e}");
    let e = serde_json::from_value::<Instrument>(json!({"lazer": {}})).expect_err("typo");
    assert!(e.to_string().contains("`lazer`"), "{e}");
}

#[test]
fn validate_catches_values_built_in_code() {
    assert!(unusual().validate().is_ok());
    let mut bad = unusual();
    bad.detector.efficiency = f64::NAN;
    assert_eq!(
        bad.validate().expect_err("nan").field(),
        Some("detector.efficiency")
    );
    let mut bad = unusual();
    bad.laser.waist_mm = -1.0;
    assert_eq!(
        bad.validate().expect_err("neg").field(),
        Some("laser.waist_mm")
    );
}

#[test]
fn the_beam_is_centred_where_the_laser_points() {
    let centred = Instrument::default();
    let mut off = centred;
    off.laser.center_mm = [3.0, -2.0];
    let d = 7.0;
    // The off-axis beam at its centre is the centred beam at the axis, and shifted everywhere.
    assert_eq!(
        off.detected_per_mm2(3.0, -2.0, d),
        centred.detected_per_mm2(0.0, 0.0, d)
    );
    for (x, y) in [(10.0, 4.0), (-7.0, 0.5), (0.0, 0.0)] {
        let a = off.detected_per_mm2(x, y, d);
        let b = centred.detected_per_mm2(x - 3.0, y + 2.0, d);
        assert!((a - b).abs() <= 1e-12 * b, "{x},{y}: {a} vs {b}");
    }
    // Radially symmetric about the centre, and the product of the factors of the chain.
    let r = 12.0;
    let w = beam_radius_mm(25.0, 1550e-9, d);
    let want = photons_per_pulse(1e-9, 1550e-9)
        * beam_density_per_mm2(r, w)
        * lambertian_return(25.4, d)
        * 0.2;
    let got = centred.detected_per_mm2(r, 0.0, d);
    assert!((got - want).abs() <= 1e-12 * want, "{got} vs {want}");
    assert!((centred.detected_per_mm2(0.0, r, d) - got).abs() <= 1e-12 * got);
    // 30 % less efficiency is 30 % fewer photons.
    let mut weak = centred;
    weak.detector.efficiency *= 0.7;
    let ratio = weak.detected_per_mm2(5.0, 5.0, d) / centred.detected_per_mm2(5.0, 5.0, d);
    assert!((ratio - 0.7).abs() < 1e-12);
}

#[test]
fn return_timing_follows_the_pulse_the_jitter_and_the_offset() {
    let mut i = Instrument::default();
    // 1 ns pulse and 50 ps jitter in quadrature.
    assert!((i.return_sigma_s() - (1e-18f64 + 2.5e-21).sqrt()).abs() < 1e-24);
    i.detector.jitter_sigma_ps = 0.0;
    assert_eq!(i.return_sigma_s(), 1e-9);
    assert_eq!(i.return_time_s(6.0), round_trip_s(6.0));
    i.time_offset_s = 0.4e-9;
    assert!((i.return_time_s(6.0) - round_trip_s(6.0) - 0.4e-9).abs() < 1e-20);
    assert_eq!(i.background_rate_hz(), 1000.0 + 1e5);
}

/// Scalars biased towards plausible values, so generated documents often get past the first
/// checks.
fn leaf() -> impl Strategy<Value = Value> {
    prop_oneof![
        4 => (-1e3..1e3f64).prop_map(|f| json!(f)),
        2 => (1e-12..1e-6f64).prop_map(|f| json!(f)),
        1 => any::<i64>().prop_map(|i| json!(i)),
        1 => prop_oneof![Just(1e300), Just(-1e-300), Just(0.0)].prop_map(|f| json!(f)),
        1 => Just(Value::Null),
        1 => any::<bool>().prop_map(Value::Bool),
        1 => "[a-z_]{0,8}".prop_map(Value::String),
    ]
}

fn section(keys: &'static [&'static str]) -> impl Strategy<Value = Value> {
    let value = leaf().prop_recursive(2, 8, 3, |inner| {
        prop::collection::vec(inner, 0..3).prop_map(Value::Array)
    });
    prop::collection::btree_map(prop::sample::select(keys), value, 0..6)
        .prop_map(|m| Value::Object(m.into_iter().map(|(k, v)| (k.to_string(), v)).collect()))
}

const LASER_FUZZ_KEYS: &[&str] = &[
    "pulse_energy_j",
    "wavelength_m",
    "pulse_sigma_s",
    "waist_mm",
    "center_mm",
    "bogus",
];
const DETECTOR_FUZZ_KEYS: &[&str] = &[
    "efficiency",
    "dark_count_rate_hz",
    "ambient_rate_hz",
    "jitter_sigma_ps",
    "saturation_counts_per_bin",
];

proptest! {
    #[test]
    fn arbitrary_text_never_panics(s in "\\PC*", t in "[\\[\\]{}\":,0-9a-z_. -]{0,80}") {
        let _ = parse(&s);
        let _ = parse(&t);
    }

    #[test]
    fn arbitrary_documents_never_panic_and_accepted_ones_validate(
        laser in section(LASER_FUZZ_KEYS),
        receiver in section(&["aperture_diameter_mm"]),
        detector in section(DETECTOR_FUZZ_KEYS),
        offset in leaf(),
        with_offset in any::<bool>(),
        x in -100.0..100.0f64,
    ) {
        let mut doc = json!({"laser": laser, "receiver": receiver, "detector": detector});
        if with_offset {
            doc["time_offset_ns"] = offset;
        }
        match parse(&doc.to_string()) {
            Ok(inst) => {
                prop_assert!(inst.validate().is_ok());
                let v = inst.detected_per_mm2(x, -x, 5.0);
                prop_assert!(v.is_finite() && v >= 0.0);
                prop_assert!(inst.return_sigma_s() > 0.0);
            }
            Err(e) => prop_assert!(e.field().is_some() || e.kind() == "parse"),
        }
    }
}
