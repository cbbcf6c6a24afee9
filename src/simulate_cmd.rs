//! `sagnac simulate`: a simulated recording written to Parquet (truth in the file metadata)
//! or CSV (truth beside it as JSON).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use sagnac_engine::config::value_from_text;
use sagnac_engine::diagnostic::did_you_mean;
use sagnac_stages::io::recording::recording_table;
use sagnac_stages::kernels::simulate::{PRESETS, SimParams, preset, simulate};

/// File metadata key holding the truth JSON in a simulated Parquet recording.
pub const TRUTH_KEY: &str = "truth";

/// Applies `--set` overrides to parameters.
pub fn with_sets(params: &SimParams, sets: &[(String, String)]) -> Result<SimParams, String> {
    let mut table = toml::Table::try_from(params).map_err(|e| e.to_string())?;
    let known: Vec<String> = serde_json::to_value(SimParams::default())
        .ok()
        .and_then(|v| v.as_object().map(|o| o.keys().cloned().collect()))
        .unwrap_or_default();
    for (k, v) in sets {
        if !known.iter().any(|n| n == k) {
            let hint = did_you_mean(k, known.iter().map(String::as_str)).map_or_else(
                || "`sagnac stages simulate` lists them".to_owned(),
                |s| format!("did you mean `{s}`?"),
            );
            return Err(format!("unknown simulator parameter `{k}`: {hint}"));
        }
        table.insert(k.clone(), value_from_text(v));
    }
    toml::Value::Table(table)
        .try_into::<SimParams>()
        .map_err(|e| format!("invalid simulator parameter: {}", e.to_string().trim()))
}

/// Simulates and writes the recording; returns the truth.
pub fn write_recording(
    params: &SimParams,
    out: &Path,
) -> Result<sagnac_stages::kernels::simulate::Truth, String> {
    let rec = simulate(params).map_err(|e| e.to_string())?;
    let (table, truth) = recording_table(rec, 65_536).map_err(|e| e.to_string())?;
    let truth_json = serde_json::to_string(&truth).map_err(|e| e.to_string())?;
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    }
    let tmp = tmp_path(out);
    let result = match ext {
        "parquet" => {
            let schema =
                sagnac_engine::schema::with_metadata(table.schema(), TRUTH_KEY, &truth_json);
            let table = table.with_schema(schema).map_err(|e| e.to_string())?;
            sagnac_engine::output::write_parquet(&tmp, &table)
        }
        "csv" => write_csv(&tmp, &table).and_then(|()| {
            let side = out.with_extension("truth.json");
            std::fs::write(&side, &truth_json).map_err(|e| format!("{}: {e}", side.display()))
        }),
        _ => Err(format!(
            "{}: the output must end in .parquet or .csv",
            out.display()
        )),
    };
    match result
        .and_then(|()| std::fs::rename(&tmp, out).map_err(|e| format!("{}: {e}", out.display())))
    {
        Ok(()) => Ok(truth),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

fn tmp_path(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map_or_else(|| "out".into(), |n| n.to_string_lossy().to_string());
    out.with_file_name(format!(".{name}.sagnac-tmp-{}", std::process::id()))
}

fn write_csv(path: &Path, table: &sagnac_engine::Table) -> Result<(), String> {
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut w = arrow::csv::WriterBuilder::new()
        .with_header(true)
        .build(file);
    for b in table.batches() {
        w.write(b).map_err(|e| e.to_string())?;
    }
    Ok(())
}

pub fn run(preset_name: &str, sets: &[(String, String)], out: &Path) -> ExitCode {
    let Some(base) = preset(preset_name) else {
        let hint = did_you_mean(preset_name, PRESETS.iter().copied()).map_or_else(
            || format!("presets: {}", PRESETS.join(", ")),
            |s| format!("did you mean `{s}`?"),
        );
        eprintln!("error: unknown preset `{preset_name}`: {hint}");
        return ExitCode::from(2);
    };
    let params = match with_sets(&base, sets) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    match write_recording(&params, out) {
        Ok(truth) => {
            eprintln!(
                "wrote {} rows ({} s at {} Hz, {}) to {}",
                truth.rows_written,
                params.duration_s,
                params.sample_rate_hz,
                truth.mode.as_str(),
                out.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sagnac_stages::kernels::simulate::{Mode, RampShape};

    #[test]
    fn lab_rate_biased_is_the_issue_17_headline_case() {
        let p = preset("lab_rate_biased").unwrap();
        assert!(PRESETS.contains(&"lab_rate_biased"));
        assert_eq!(
            (p.mode, p.duration_s, p.sample_rate_hz),
            (Mode::RateBiased, 7200.0, 200.0)
        );
        assert_eq!(p.pulse_weight_arcsec, [1.6; 3]);
        assert_eq!(p.arw_deg_rth, Some([0.001; 3]));
        assert_eq!((p.delay_s, p.rest_s, p.spin_up_s), (0.003, 2.0, Some(8.0)));
        assert_eq!(p.ramp_shape, RampShape::Uniform);
        assert_eq!((p.inner_start_deg, p.inner_rate_deg_s), (174.0, 60.0));
        assert_eq!(p.bias_instability_deg_h, [0.0; 3]);
        // Mode defaults otherwise: harmonics, ripple and the temperature trend on.
        assert_eq!(
            (&p.harmonics, &p.rate_ripple, p.temperature_trend),
            (&None, &None, None)
        );
        // The spin-up ends at 10 s at 60 deg/s (7.5 deg/s^2).
        let short = SimParams {
            duration_s: 12.0,
            ..p
        };
        let truth = simulate(&short).unwrap().truth;
        let ramp = truth.inner_profile[1];
        assert_eq!((ramp.start_row, ramp.t_end_s), (400, 10.0));
        assert!((ramp.accel_deg_s2 - 7.5).abs() < 1e-12);
        assert!(truth.temperature_trend && truth.harmonics.len() == 9);
    }

    #[test]
    fn sets_reach_the_motion_parameters() {
        let base = preset("rate_biased").unwrap();
        let sets: Vec<(String, String)> = [
            ("spin_up_s", "8"),
            ("ramp_shape", "trapezoidal"),
            ("table_jitter_arcsec", "2"),
            ("table_jitter_tau_s", "0.02"),
            (
                "inner_schedule",
                "[{ rate_deg_s = 60, duration_s = 100 }, { rate_deg_s = 0, duration_s = 10 }]",
            ),
        ]
        .iter()
        .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
        .collect();
        let p = with_sets(&base, &sets).unwrap();
        assert_eq!(p.spin_up_s, Some(8.0));
        assert_eq!(p.ramp_shape, RampShape::Trapezoidal);
        assert_eq!((p.table_jitter_arcsec, p.table_jitter_tau_s), (2.0, 0.02));
        assert_eq!(p.inner_schedule.len(), 2);
        let bad = with_sets(&base, &[("ramp_shape".to_owned(), "smooth".to_owned())]).unwrap_err();
        assert!(
            bad.contains("smooth") && bad.contains("trapezoidal"),
            "{bad}"
        );
        let typo = with_sets(&base, &[("spin_up".to_owned(), "8".to_owned())]).unwrap_err();
        assert!(typo.contains("did you mean `spin_up_s`?"), "{typo}");
    }
}
