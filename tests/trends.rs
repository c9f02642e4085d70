//! The paper's comparisons on the `pentagram` scene (§3.3 and §4) that the physical model
//! reproduces. Averages over two seeds keep a single unlucky noise draw from deciding a trend.

mod common;

use common::{request, run};
use r3dcgi::imaging::layout::LayoutSpec;

fn mean_snr(layout: &LayoutSpec, sampling_ratio: f64) -> f64 {
    let seeds = [1, 2];
    let total: f64 = seeds
        .iter()
        .map(|&seed| {
            let dir = tempfile::tempdir().expect("tempdir");
            let mut req = request(
                "pentagram",
                layout.clone(),
                sampling_ratio,
                seed,
                dir.path(),
            );
            req.run.pulses_per_pattern = 100;
            let s = run(&req);
            assert_eq!(s.slices.len(), 1, "{:?}", s.slices);
            assert!((s.slices[0].depth_m - 6.0).abs() < 0.02);
            s.slices[0].snr_db.expect("pentagram slice has a truth")
        })
        .sum();
    total / seeds.len() as f64
}

#[test]
fn snr_rises_with_the_sampling_ratio() {
    for layout in [
        LayoutSpec::retina(8, 40, 25.0),
        LayoutSpec::retina(16, 80, 25.0),
    ] {
        let low = mean_snr(&layout, 0.25);
        let mid = mean_snr(&layout, 1.0);
        let high = mean_snr(&layout, 4.0);
        assert!(
            low < mid && mid < high,
            "{layout:?}: {low:.2} {mid:.2} {high:.2} dB"
        );
    }
}

#[test]
fn retina_beats_cartesian_in_snr_and_redundancy() {
    let retina = LayoutSpec::retina(8, 40, 25.0);
    let cartesian = LayoutSpec::cartesian(64, 64, 25.0);
    let r = mean_snr(&retina, 1.0);
    let c = mean_snr(&cartesian, 1.0);
    assert!(r > c + 2.0, "R-3DCGI {r:.2} dB vs T-3DCGI {c:.2} dB");
    let dir = tempfile::tempdir().expect("tempdir");
    let rs = run(&request("pentagram", retina, 0.5, 1, dir.path()));
    let cs = run(&request("pentagram", cartesian, 0.5, 1, dir.path()));
    let (rr, cr) = (&rs.slices[0], &cs.slices[0]);
    let (r_rrr, r_rer) = (rr.rrr.expect("truth"), rr.rer.expect("truth"));
    let (c_rrr, c_rer) = (cr.rrr.expect("truth"), cr.rer.expect("truth"));
    assert!((r_rrr + r_rer - 1.0).abs() < 1e-12 && (c_rrr + c_rer - 1.0).abs() < 1e-12);
    // Paper: 0.14 against 0.82. Ours counts every cell the star touches as effective.
    assert!(
        r_rrr < 0.5 * c_rrr,
        "RRR retina {r_rrr} vs cartesian {c_rrr}"
    );
    assert!(c_rrr > 0.8);
}
