//! `simulate`: a source stage producing a recording (methods.md section 9) and its truth.

use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc, StageError,
    StagePlan, Table, TypedFactory,
};

use crate::io::recording::{recording_schema, recording_table, truth_schema, truth_table};
use crate::kernels::simulate::{SimParams, simulate};

/// Parameter docs: (name, type, unit, doc). The defaults come from `SimParams::default()`.
const PARAMS: &[(&str, &str, &str, &str)] = &[
    (
        "seed",
        "integer",
        "",
        "seed of every random draw; same seed, same recording",
    ),
    ("duration_s", "float", "s", "record length"),
    ("sample_rate_hz", "float", "Hz", "IMU sample rate"),
    ("latitude_deg", "float", "deg", "site latitude"),
    ("height_m", "float", "m", "site height (gravity only)"),
    (
        "mode",
        "\"dithered\" | \"rate_biased\"",
        "",
        "gyro mode: metadata and the mode's defaults (ARW, harmonics, ripple, trend)",
    ),
    (
        "description",
        "string",
        "",
        "file description; empty = generated",
    ),
    (
        "pulse_weight_arcsec",
        "[float; 3]",
        "arcsec",
        "angle of one pulse per gyro",
    ),
    (
        "arw_deg_rth",
        "[float; 3]",
        "deg/sqrt(h)",
        "angle random walk per gyro (default: 0.0010 dithered, 0.00033 rate-biased)",
    ),
    (
        "bias_deg_h",
        "[float; 3]",
        "deg/h",
        "constant bias per gyro",
    ),
    (
        "bias_instability_deg_h",
        "[float; 3]",
        "deg/h",
        "bias instability per gyro",
    ),
    (
        "bias_instability_tau_s",
        "float",
        "s",
        "Gauss-Markov correlation time",
    ),
    (
        "bias_instability_model",
        "\"gauss_markov\" | \"flicker\"",
        "",
        "bias-instability process",
    ),
    (
        "rrw_deg_h_rth",
        "[float; 3]",
        "deg/h/sqrt(h)",
        "rate random walk per gyro",
    ),
    (
        "temperature_trend",
        "bool",
        "",
        "temperature rise and bias trend (default: on for rate-biased, off for dithered)",
    ),
    (
        "trend_amplitude_deg_h",
        "[float; 3]",
        "deg/h",
        "exponential part of the bias trend",
    ),
    (
        "trend_slope_deg_h",
        "[float; 3]",
        "deg/h",
        "linear part of the bias trend over the run",
    ),
    (
        "temperature_start_degc",
        "float",
        "degC",
        "temperature at t = 0",
    ),
    ("temperature_rise_degc", "float", "degC", "temperature rise"),
    ("thermal_tau_s", "float", "s", "thermal time constant"),
    (
        "harmonics",
        "[{ k, amplitude_deg_h = [3], phase_rad = [3] }]",
        "deg/h",
        "periodic errors amp*sin(k theta + phase) (default: none dithered; k = 1..12, 0.1/k deg/h rate-biased)",
    ),
    (
        "rate_ripple",
        "[{ k, rho, phase_rad }]",
        "",
        "turntable rate ripple (default: none dithered; rho_1 = 2e-5, rho_2 = 1e-5 rate-biased)",
    ),
    (
        "sf_error_ppm",
        "[float; 3]",
        "ppm",
        "b'-frame scale-factor errors",
    ),
    (
        "misalignment_arcsec",
        "[float; 5]",
        "arcsec",
        "b'-frame misalignments g_xz, g_yx, g_yz, g_zx, g_zy",
    ),
    (
        "bprime_bias_deg_h",
        "[float; 3]",
        "deg/h",
        "b'-frame biases",
    ),
    (
        "gyro_sf_error_ppm",
        "[float; 3]",
        "ppm",
        "real-gyro scale-factor errors k_i, on top of the b' errors",
    ),
    (
        "mount_tilt_arcsec",
        "[float; 2]",
        "arcsec",
        "rigid tilt of the IMU against the rotation axis, about x_b then y_b (1\" about y_b: gyro x about -6.9 ppm, the b-frame z virtual gyro only to second order)",
    ),
    (
        "lock_in_deg_s",
        "float",
        "deg/s",
        "lock-in rate: scale factor sqrt(1 - (lock_in / input rate)^2) of each gyro above the mode switch; rate-biased mode only (the dither removes it); the turntable presets use 0.05",
    ),
    (
        "rate_bias_threshold_deg_s",
        "float",
        "deg/s",
        "mode switch: a gyro is rate-biased (lock-in, run scatter) while its input rate is at least this, dithered below",
    ),
    (
        "sf_run_scatter_ppm",
        "[float; 2]",
        "ppm",
        "run-to-run scale-factor scatter [a, b]: sigma_run = a + b (30 deg/s / rate)^2, a new offset per gyro each time the inner axis starts from rest; rate-biased mode only; the turntable presets use [0.5, 2.5]",
    ),
    (
        "sf_drift_ppm",
        "float",
        "ppm",
        "thermal scale-factor drift of every gyro, linear over the record",
    ),
    (
        "rest_s",
        "float",
        "s",
        "rest at the start before any motion (whole samples; 0 = the first ramp starts at t = 0)",
    ),
    (
        "max_accel_deg_s2",
        "float",
        "deg/s^2",
        "table acceleration of the ramps (mean acceleration of a trapezoidal ramp): a ramp lasts the rate change over it, rounded up to whole samples",
    ),
    (
        "spin_up_s",
        "float",
        "s",
        "duration of the inner axis's first ramp, from rest to its first non-zero rate (whole samples); later ramps keep max_accel_deg_s2; 0 = a rate step, with rest_s = 0 the table is at speed from the first row and before it",
    ),
    (
        "ramp_shape",
        "\"uniform\" | \"trapezoidal\"",
        "",
        "ramps of both axes: uniform = constant acceleration; trapezoidal = jerk-limited, the acceleration rising linearly over the first third (a staircase of up to 10 constant steps on sample boundaries), holding 1.5 x the mean, falling over the last third; same duration and end rate",
    ),
    ("inner_start_deg", "float", "deg", "inner angle at t = 0"),
    (
        "inner_rate_deg_s",
        "float",
        "deg/s",
        "unidirectional inner rate after rest and spin-up; 0 = at rest",
    ),
    (
        "inner_schedule",
        "[{ rate_deg_s, duration_s }]",
        "",
        "inner-axis rate schedule after the rest (overrides inner_rate_deg_s): each entry ramps to its rate, then holds it for duration_s; rate 0 = a pause, a negative rate = a reversal; the last rate holds to the end",
    ),
    (
        "outer_angle_deg",
        "float",
        "deg",
        "outer angle (lock angle); 0 = inner axis vertical",
    ),
    (
        "outer_schedule",
        "[{ rate_deg_s, duration_s }]",
        "",
        "outer-axis rate schedule; empty = locked",
    ),
    (
        "delay_s",
        "float",
        "s",
        "turntable record lag: the angle of row n is the angle at time[n] - delay",
    ),
    (
        "encoder_resolution_deg",
        "float",
        "deg",
        "reported angles are rounded to it",
    ),
    ("encoder_noise_deg", "float", "deg", "white encoder noise"),
    (
        "encoder_error_arcsec",
        "[float; 2]",
        "arcsec",
        "encoder accuracy: amplitudes of a once- and a twice-per-revolution error of both axes' reported angles (random phases)",
    ),
    (
        "axis_nonorthogonality_arcsec",
        "float",
        "arcsec",
        "inner axis tilted from perpendicular to the outer axis (about the outer gimbal's y axis)",
    ),
    (
        "wobble_arcsec",
        "float",
        "arcsec",
        "wobble of the inner axis in the outer gimbal frame (random phase)",
    ),
    (
        "wobble_harmonic",
        "integer",
        "",
        "harmonic of the inner angle at which the wobble cones; 1 is a constant tilt of the axis in the body",
    ),
    (
        "lever_arm_m",
        "[float; 3]",
        "m",
        "accelerometers' offset from the axes' intersection, b-frame (tangential, centripetal and Coriolis terms)",
    ),
    (
        "table_jitter_arcsec",
        "float",
        "arcsec",
        "turntable angle jitter, a real inner-axis motion the gyros and the encoder both see: rms of a first-order Gauss-Markov angle over the whole record, rest included (sampled exactly at the sample instants, linear between); 0 = off",
    ),
    (
        "table_jitter_tau_s",
        "float",
        "s",
        "correlation time of the table jitter",
    ),
    (
        "dither_scramble",
        "bool",
        "",
        "the dither scrambles the gyro counters: every reading at an independent uniform fraction of a pulse (a dither of many pulses sampled at incommensurate phases, stripped in whole pulses), so the quantisation error is white, as in a dithered RLG; false = a plain counter, whose error at a steady rate follows the angle",
    ),
    ("accelerometers", "bool", "", "write acc_x/y/z columns"),
    (
        "acc_vrw_ug_rthz",
        "float",
        "ug/sqrt(Hz)",
        "velocity random walk",
    ),
    (
        "acc_quantum_m_s",
        "float",
        "m/s",
        "accelerometer velocity quantum",
    ),
    ("acc_bias_ug", "[float; 3]", "ug", "accelerometer biases"),
    (
        "acc_sf_error_ppm",
        "[float; 3]",
        "ppm",
        "accelerometer scale-factor errors (a-frame)",
    ),
    (
        "acc_misalignment_arcsec",
        "[float; 6]",
        "arcsec",
        "accelerometer misalignments xy, xz, yx, yz, zx, zy (a-frame, sensitivity of axis i to axis j)",
    ),
    (
        "dropped_rows",
        "[integer]",
        "",
        "rows removed from the output (lost samples)",
    ),
    (
        "drop_rate_per_hour",
        "float",
        "1/h",
        "random lost samples per hour",
    ),
];

/// Default texts of the optional parameters whose `None` is not a mode default.
const NONE_DEFAULTS: &[(&str, &str)] = &[("spin_up_s", "none (from max_accel_deg_s2)")];

fn param_docs() -> Vec<ParamDoc> {
    let defaults = toml::Table::try_from(SimParams::default()).unwrap_or_default();
    PARAMS
        .iter()
        .map(|(name, ty, unit, doc)| {
            let default = defaults.get(*name).map_or_else(
                || {
                    NONE_DEFAULTS
                        .iter()
                        .find(|(n, _)| n == name)
                        .map_or("mode default", |(_, d)| d)
                        .to_owned()
                },
                ToString::to_string,
            );
            let p = ParamDoc::optional(name, ty, &default, doc);
            if unit.is_empty() { p } else { p.unit(unit) }
        })
        .collect()
}

pub fn factory() -> TypedFactory<SimParams> {
    let doc = StageDoc {
        kind: "simulate".into(),
        summary: "Simulated RLG turntable recording (three tilted gyros, pulses, turntable angles) with its truth.".into(),
        params: param_docs(),
        inputs: vec![],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("main", "the recording, in the recording format (time, gyro_x/y/z pulses, acc, angles, temperature)"),
            PortDoc::new("truth", "one row per gyro with the injected values; all of them as JSON in schema metadata `truth_json`"),
        ],
        example: "[stages.sim]\ntype = \"simulate\"\nparams = { seed = 1, duration_s = 7200, mode = \"dithered\" }\n".into(),
    };
    TypedFactory::new(doc, |p: SimParams, _ctx: &CreateCtx| {
        // Run the parameter checks now, on a one-sample record, so a bad value is a plan error.
        if let Err(e) = simulate(&one_sample(&p)) {
            return Err(vec![ParamError::new("", e.to_string())]);
        }
        Ok(Box::new(Simulate { params: p }) as Box<dyn Stage>)
    })
}

/// The same parameters for a one-sample record: checks every value and gives the metadata
/// without simulating hours of data.
fn one_sample(p: &SimParams) -> SimParams {
    let mut probe = p.clone();
    probe.duration_s = 1.0 / p.sample_rate_hz.max(1e-9);
    probe.dropped_rows.clear();
    probe.drop_rate_per_hour = 0.0;
    probe
}

#[derive(Debug)]
pub struct Simulate {
    params: SimParams,
}

impl Stage for Simulate {
    fn plan(&self, _inputs: &[arrow::datatypes::SchemaRef]) -> Result<StagePlan, PlanError> {
        let rec =
            simulate(&one_sample(&self.params)).map_err(|e| PlanError::invalid(e.to_string()))?;
        Ok(StagePlan::new(vec![
            recording_schema(&rec.metadata, self.params.accelerometers),
            truth_schema(),
        ]))
    }

    fn run(&self, _inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let rec = simulate(&self.params).map_err(|e| StageError::data(e.to_string()))?;
        let (table, truth) = recording_table(rec, ctx.batch_rows)?;
        Ok(vec![table, truth_table(&truth)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sim_parameter_is_documented() {
        let defaults = serde_json::to_value(SimParams::default()).unwrap();
        let keys: Vec<&String> = defaults.as_object().unwrap().keys().collect();
        for k in &keys {
            assert!(
                PARAMS.iter().any(|p| p.0 == k.as_str()),
                "undocumented simulate parameter `{k}`"
            );
        }
        assert_eq!(keys.len(), PARAMS.len());
    }

    #[test]
    fn defaults_are_shown_as_written_or_described() {
        let docs = param_docs();
        let get = |n: &str| {
            docs.iter()
                .find(|d| d.name == n)
                .and_then(|d| d.default.clone())
                .unwrap()
        };
        assert_eq!(get("spin_up_s"), "none (from max_accel_deg_s2)");
        assert_eq!(get("arw_deg_rth"), "mode default");
        assert_eq!(get("ramp_shape"), "\"uniform\"");
        assert_eq!(get("table_jitter_arcsec"), "0.0");
        assert_eq!(get("table_jitter_tau_s"), "0.02");
    }
}
