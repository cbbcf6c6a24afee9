//! `fine_align` on simulated records whose attitude is known (the turntable's angles give
//! `C_b^n = R_x(beta) R_z(theta)`, so the base heading is 0).

use super::fine_align::factory;
use crate::kernels::strapdown::tests::noise_free;
use crate::signal::test_stage::run_stage;
use crate::three_step::test_support::prepared;
use sagnac_engine::Table;

/// The distance of a heading (deg) from North, in (-180, 180].
fn off_north(h: f64) -> f64 {
    let d = h.rem_euclid(360.0);
    if d > 180.0 { d - 360.0 } else { d }
}

/// `coarse_align` over the first 120 s of `input`, then `fine_align` from its result: the
/// coarse row and the filter's output.
fn coarse_then_fine(input: &Table, fine_params: &str) -> (Table, Table) {
    let (mut coarse, _) = run_stage(
        &super::coarse_align::factory(),
        "duration_s = 120.0",
        std::slice::from_ref(input),
    )
    .unwrap();
    let coarse = coarse.remove(0);
    let (mut out, _) =
        run_stage(&factory(), fine_params, &[input.clone(), coarse.clone()]).unwrap();
    (coarse, out.remove(0))
}

#[test]
fn from_a_heading_half_a_degree_off_the_base_heading_comes_back_inside_its_std() {
    // The alignment preset, every error off, 10 min; the filter starts 0.5 deg off.
    let input = prepared(&noise_free("alignment", 600.0), true, &[]);
    let params = "arw_deg_rth = 0.001\ninitial_attitude = { roll_deg = 0.0, pitch_deg = 0.0, heading_deg = 0.5 }";
    let (out, w) = run_stage(&factory(), params, std::slice::from_ref(&input)).unwrap();
    let out = &out[0];
    let base = out.f64_values("base_heading").unwrap();
    let std = out.f64_values("heading_std").unwrap();
    let time = out.f64_values("time").unwrap();
    assert!(w.is_empty(), "{w:?}");
    assert_eq!(base.len(), 600, "one row a second");
    assert!((time[0] - 1.0).abs() < 1e-9, "{}", time[0]);
    // The std only shrinks, from the prior's 1 deg to Eq. 19's at 10 min (0.012 deg).
    assert!(std.windows(2).all(|w| w[1] <= w[0] + 1e-15));
    let last = base.len() - 1;
    eprintln!(
        "base heading {:.2e} deg at 10 min, std {:.2e} deg",
        off_north(base[last]),
        std[last]
    );
    assert!(off_north(base[last]).abs() < 3.0 * std[last]);
    assert!(std[last] < 0.02 && std[last] > 0.005, "{}", std[last]);
}

#[test]
fn the_coarse_alignment_hands_over_its_attitude_and_its_time() {
    let input = prepared(&noise_free("alignment", 300.0), true, &[]);
    let (coarse, out) = coarse_then_fine(&input, "arw_deg_rth = 0.001");
    let time = out.f64_values("time").unwrap();
    let base = out.f64_values("base_heading").unwrap();
    // It starts after the coarse window and holds the coarse heading, exact on these data
    // but for the inner angle it is read against: sync leaves microseconds of delay, 1e-4 deg
    // at 60 deg/s (measured: 2e-5 deg at a few rows near reversals, 1e-7 elsewhere).
    assert!((time[0] - 121.0).abs() < 1e-6, "{}", time[0]);
    assert!(base.iter().all(|b| off_north(*b).abs() < 1e-4), "{base:?}");
    let elapsed = out.f64_values("elapsed").unwrap();
    assert!((elapsed[0] - 1.0).abs() < 1e-9, "{}", elapsed[0]);
    // With the coarse attitude at the window's start, the filter uses the whole record: its
    // alignment time is the time since the record's start.
    let (mut start, _) = run_stage(
        &super::coarse_align::factory(),
        "duration_s = 120.0\nat = \"start\"",
        std::slice::from_ref(&input),
    )
    .unwrap();
    let (mut out, _) = run_stage(
        &factory(),
        "arw_deg_rth = 0.001",
        &[input.clone(), start.remove(0)],
    )
    .unwrap();
    let out = out.remove(0);
    let time = out.f64_values("time").unwrap();
    let elapsed = out.f64_values("elapsed").unwrap();
    let first = input.f64_values("time").unwrap()[0];
    assert!((elapsed[0] - 1.0).abs() < 1e-9, "{}", elapsed[0]);
    assert!(
        (time[0] - (first + 1.0 - 1.0 / 200.0)).abs() < 1e-6,
        "{}",
        time[0]
    );
    let base = out.f64_values("base_heading").unwrap();
    assert!(base.iter().all(|b| off_north(*b).abs() < 1e-4), "{base:?}");
    // Bad input: neither a coarse input nor an initial attitude, or both.
    let e = run_stage(
        &factory(),
        "arw_deg_rth = 0.001",
        std::slice::from_ref(&input),
    )
    .unwrap_err();
    assert!(e.contains("no coarse attitude"), "{e}");
    let e = run_stage(
        &factory(),
        "arw_deg_rth = 0.001\ninitial_attitude = { roll_deg = 0.0, pitch_deg = 0.0, heading_deg = 0.0 }",
        &[input.clone(), coarse],
    )
    .unwrap_err();
    assert!(e.contains("give one"), "{e}");
    let e = run_stage(
        &factory(),
        "arw_deg_rth = -1.0\noutput_rate_hz = 3.0\ncolumns = [\"a\", \"b\"]",
        &[input],
    )
    .unwrap_err();
    assert!(
        e.contains("arw_deg_rth") && e.contains("output_rate_hz") && e.contains("columns"),
        "{e}"
    );
}

#[test]
#[ignore = "80 simulated 40-min records: run in release (`cargo test --release -- --ignored`)"]
fn over_40_seeds_the_heading_after_40_min_is_covered_by_its_std_and_the_std_follows_eq_19() {
    // The alignment preset with white gyro noise (ARW), the accelerometers' VRW and 1" pulses,
    // every other error off, at rest (the inner axis still) and turning (+-20 revolutions at
    // 60 deg/s): coarse alignment over 120 s, then the filter to 40 min. The base heading's
    // error against its std, and the std against N / (W_ie cos L sqrt(T)).
    use crate::kernels::simulate::geometry::EARTH_RATE_RAD_S;
    let n_arw = 0.001;
    for turning in [false, true] {
        let (mut inside, mut z2, mut ratio) = (0u32, 0.0, 0.0);
        let seeds = 40u32;
        for seed in 0..seeds {
            let mut p = noise_free("alignment", 2405.0);
            p.seed = 500 + u64::from(seed);
            p.arw_deg_rth = Some([n_arw; 3]);
            p.pulse_weight_arcsec = [1.0; 3];
            p.acc_vrw_ug_rthz = 5.0;
            if !turning {
                p.inner_schedule = Vec::new();
                p.inner_rate_deg_s = 0.0;
            }
            // At rest the table's delay is unobservable and does not matter: no sync.
            let input = prepared(&p, turning, &[]);
            let (_, out) = coarse_then_fine(&input, &format!("arw_deg_rth = {n_arw}"));
            let base = out.f64_values("base_heading").unwrap();
            let std = out.f64_values("heading_std").unwrap();
            let time = out.f64_values("time").unwrap();
            let last = base.len() - 1;
            let z = off_north(base[last]) / std[last];
            z2 += z * z;
            inside += u32::from(z.abs() <= 3.0);
            let t_h = (time[last] - 120.0) / 3600.0;
            // N (deg/sqrt(h)) / (W_ie (deg/h) cos L sqrt(T (h))) is in rad.
            let formula = (n_arw
                / (EARTH_RATE_RAD_S.to_degrees()
                    * 3600.0
                    * 39.98f64.to_radians().cos()
                    * t_h.sqrt()))
            .to_degrees();
            ratio += std[last] / formula / f64::from(seeds);
        }
        let rms_z = (z2 / f64::from(seeds)).sqrt();
        eprintln!(
            "{}: inside 3 std in {inside} of {seeds}, rms z {rms_z:.2}, std / formula {ratio:.3}",
            if turning { "turning" } else { "at rest" }
        );
        assert!(f64::from(inside) >= 0.95 * f64::from(seeds), "{inside}");
        assert!((ratio - 1.0).abs() < 0.15, "{ratio}");
    }
}
