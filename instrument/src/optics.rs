//! The nominal optics: pulse photons, the Gaussian beam, the Lambertian return and the Gaussian
//! return in time (the corrected forms of the paper's Eqs. 2-7). The simulator builds its world
//! from these and the reconstruction's nominal flat field divides by them, so both live here,
//! outside either of them.

use std::f64::consts::PI;

/// Planck constant, J s.
pub const PLANCK_J_S: f64 = 6.626_070_15e-34;
/// Speed of light in vacuum, m/s.
pub const SPEED_OF_LIGHT_M_S: f64 = 299_792_458.0;

/// Photons in one pulse of energy `energy_j` at `wavelength_m`: `E lambda / (h c)`.
pub fn photons_per_pulse(energy_j: f64, wavelength_m: f64) -> f64 {
    energy_j * wavelength_m / (PLANCK_J_S * SPEED_OF_LIGHT_M_S)
}

/// Gaussian beam radius at distance `distance_m`, in mm.
///
/// The paper's `W(L_n)` in Eq. 4 is dimensionally wrong (it puts `c t_n / 2pi W0` in the square
/// root); this is the corrected Gaussian-beam form `W0 sqrt(1 + (lambda L / (pi W0^2))^2)`.
pub fn beam_radius_mm(waist_mm: f64, wavelength_m: f64, distance_m: f64) -> f64 {
    let w0_m = waist_mm * 1e-3;
    let z = wavelength_m * distance_m / (PI * w0_m * w0_m);
    waist_mm * (1.0 + z * z).sqrt()
}

/// Fraction of the beam's power per mm^2 at radius `r_mm`: `2/(pi W^2) exp(-2 r^2/W^2)`.
pub fn beam_density_per_mm2(r_mm: f64, w_mm: f64) -> f64 {
    2.0 / (PI * w_mm * w_mm) * (-2.0 * r_mm * r_mm / (w_mm * w_mm)).exp()
}

/// Fraction of light on a Lambertian target of unit reflectivity at `distance_m` that reaches a
/// receiver of diameter `aperture_mm`: `A_rx / (pi L^2)`.
pub fn lambertian_return(aperture_mm: f64, distance_m: f64) -> f64 {
    let r_m = aperture_mm * 0.5e-3;
    PI * r_m * r_m / (PI * distance_m * distance_m)
}

/// Round-trip time to `distance_m`, s.
pub fn round_trip_s(distance_m: f64) -> f64 {
    2.0 * distance_m / SPEED_OF_LIGHT_M_S
}

/// Fraction of a Gaussian (mean `t0_s`, std `sigma_s`) inside `[a_s, b_s)`.
pub fn gaussian_fraction(t0_s: f64, sigma_s: f64, a_s: f64, b_s: f64) -> f64 {
    if sigma_s <= 0.0 {
        return if t0_s >= a_s && t0_s < b_s { 1.0 } else { 0.0 };
    }
    let k = 1.0 / (sigma_s * std::f64::consts::SQRT_2);
    0.5 * (libm::erf((b_s - t0_s) * k) - libm::erf((a_s - t0_s) * k))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_distances_make_diffraction_negligible() {
        let w = beam_radius_mm(25.0, 1550e-9, 9.0);
        assert!((w - 25.0).abs() / 25.0 < 1e-4);
        // At the Rayleigh range the radius grows by sqrt(2).
        let zr = PI * 0.025f64.powi(2) / 1550e-9;
        assert!((beam_radius_mm(25.0, 1550e-9, zr) / 25.0 - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn beam_density_integrates_to_one() {
        let w = 25.0;
        let dr = 0.01;
        let total: f64 = (0..20_000)
            .map(|i| (i as f64 + 0.5) * dr)
            .map(|r| beam_density_per_mm2(r, w) * 2.0 * PI * r * dr)
            .sum();
        assert!((total - 1.0).abs() < 1e-6, "{total}");
    }

    #[test]
    fn photon_count_of_the_paper_pulse() {
        let n = photons_per_pulse(1e-9, 1550e-9);
        assert!((n - 7.803e9).abs() / n < 1e-3, "{n}");
    }

    #[test]
    fn gaussian_fractions_sum_to_one() {
        let s: f64 = (-100..100)
            .map(|i| gaussian_fraction(0.0, 1.0, i as f64 * 0.1, (i + 1) as f64 * 0.1))
            .sum();
        assert!((s - 1.0).abs() < 1e-12);
        assert_eq!(gaussian_fraction(1.0, 0.0, 0.5, 1.5), 1.0);
        assert_eq!(gaussian_fraction(2.0, 0.0, 0.5, 1.5), 0.0);
    }

    #[test]
    fn a_lens_at_one_metre_catches_its_area_over_pi() {
        // 25.4 mm lens: area 5.067e-4 m^2; over pi m^2 at 1 m.
        let f = lambertian_return(25.4, 1.0);
        assert!((f - 0.0127f64.powi(2)).abs() < 1e-15);
        assert!((lambertian_return(25.4, 2.0) * 4.0 - f).abs() < 1e-15);
        assert!((round_trip_s(1.5) - 1.000_692_285_6e-8).abs() < 1e-17);
    }
}
