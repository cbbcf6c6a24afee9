//! `compensate`: a-frame gyro and accelerometer increments to compensated b-frame increments
//! (methods.md 10.5): `C_b^a` inverted, the dithered-mode calibration, the rate-biased
//! residuals, the accelerometer errors and the lever arm.
//!
//! Per row `k` (`dt = 1 / sample_rate_hz`, the nominal step):
//! 1. `dtheta_b' = (C_b^a)^-1 dtheta_a` (general 3x3 inverse of the nominal geometry).
//! 2. `dtheta_1 = A_md (dtheta_b' - eps_md dt)`, then `dtheta_b = A_rb (dtheta_1 - eps_rb dt)`,
//!    each `A = M^-1 K^-1` exactly ([`Calibration::gyro_compensation`]).
//! 3. Accelerometers (errors in the a-frame, like the simulator):
//!    `dv_b = (C_b^a)^-1 E^-1 (dv_a - bias dt)` with `E = I + diag(sf) + misalignments`.
//! 4. Lever arm `r` (b-frame): the specific force at `r` carries `w_dot x r + w x (w x r)`.
//!    With `w_k = dtheta_b,k / dt` (the row's mean rate, Earth rate included) and the rate at
//!    a row boundary the mean of the two neighbouring rows (the first and last boundaries take
//!    their row's rate), `dv_k -= (w_end - w_start) x r + (w_k x (w_k x r)) dt`.
//!    Approximations: the within-row variation of `w` in the centripetal term (second order:
//!    `|w_dot dt|^2 |r| / 12`), the boundary rate taken as the neighbours' mean, and the Earth
//!    rate inside `w` (the simulator's truth has the table rate there plus the Coriolis
//!    `2 w_ie x (w_pb x r)`): the difference `(w_pb x w_ie) x r` averages out over whole
//!    revolutions and leaves at most about `2 |w_ie| |r|` in a velocity sum (1.5e-5 m/s at 10 cm).
//!    Gaps in the record are not seen: every row is taken as one nominal step.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column, sample_rate};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::unit_in;
use crate::io::common::is_unset;
use crate::kernels::simulate::geometry::mat_vec;
use crate::turntable::calibration::{Calibration, inverse3, table_schema_errors};
use crate::units::Kind;

/// 1 micro-g in m/s^2 (standard gravity 9.80665, as the simulator).
const MICRO_G: f64 = 9.806_65e-6;
const ARCSEC_RAD: f64 = std::f64::consts::PI / 180.0 / 3600.0;

/// Output gyro columns (b-frame angle increments, rad).
pub const DTHETA: [&str; 3] = ["dtheta_x", "dtheta_y", "dtheta_z"];
/// Output accelerometer columns (b-frame velocity increments, m/s).
pub const DV: [&str; 3] = ["dv_x", "dv_y", "dv_z"];

/// A calibration source: a file path (or `"input"` for `residual`), or an inline table.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum Source {
    Path(String),
    Inline(serde_json::Map<String, serde_json::Value>),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompensateParams {
    #[serde(default = "default_gyros")]
    pub columns: Vec<String>,
    #[serde(default = "default_accs")]
    pub acc_columns: Vec<String>,
    #[serde(default)]
    pub accelerometers: Option<bool>,
    #[serde(default = "default_tilt")]
    pub tilt_deg: f64,
    #[serde(default = "default_azimuths")]
    pub azimuths_deg: Vec<f64>,
    #[serde(default)]
    pub dithered: Option<Source>,
    #[serde(default)]
    pub residual: Option<Source>,
    #[serde(default)]
    pub acc_bias_ug: [f64; 3],
    #[serde(default)]
    pub acc_sf_ppm: [f64; 3],
    #[serde(default)]
    pub acc_misalignment_arcsec: [f64; 6],
    #[serde(default)]
    pub lever_arm_m: [f64; 3],
}

fn default_gyros() -> Vec<String> {
    ["gyro_x", "gyro_y", "gyro_z"].map(String::from).to_vec()
}
fn default_accs() -> Vec<String> {
    ["acc_x", "acc_y", "acc_z"].map(String::from).to_vec()
}
fn default_tilt() -> f64 {
    (1.0 / 3f64.sqrt()).acos().to_degrees()
}
fn default_azimuths() -> Vec<f64> {
    vec![0.0, 120.0, 240.0]
}

pub fn factory() -> TypedFactory<CompensateParams> {
    let doc = StageDoc {
        kind: "compensate".into(),
        summary: "Compensated b-frame increments (methods.md 10.5): the a-frame gyro increments to b' with the exact inverse of C_b^a, then the dithered-mode calibration and the rate-biased residuals (each dtheta = M^-1 K^-1 (dtheta - eps dt), exact), the accelerometers' bias, scale factors and misalignments (a-frame, exact inverse) and the lever arm (w_dot x r + w x (w x r), with w per row from the compensated gyros). The gyro and accelerometer columns are replaced by dtheta_x, dtheta_y, dtheta_z (rad) and dv_x, dv_y, dv_z (m/s), b-frame increments per row; the other columns and the metadata pass unchanged.".into(),
        params: vec![
            ParamDoc::optional("columns", "[string]", "[\"gyro_x\", \"gyro_y\", \"gyro_z\"]", "the three gyro columns (Float64 angle increments per row in any angle unit, or rates in any rate unit times 1/sample_rate_hz), in the order of `azimuths_deg`"),
            ParamDoc::optional("acc_columns", "[string]", "[\"acc_x\", \"acc_y\", \"acc_z\"]", "the three accelerometer columns (Float64 velocity increments per row, a-frame)"),
            ParamDoc::optional("accelerometers", "bool", "true if the accelerometer columns are present", "compensate the accelerometers too"),
            ParamDoc::optional("tilt_deg", "float", "54.7356", "tilt of each sensor axis from z_b (rows of C_b^a: sin t cos a, sin t sin a, cos t)").unit("deg"),
            ParamDoc::optional("azimuths_deg", "[float]", "[0, 120, 240]", "azimuth of each sensor axis about z_b").unit("deg"),
            ParamDoc::optional("dithered", "table | string", "none (identity)", "the dithered-mode calibration: an inline table { dK_x = 9.0, gamma_xz = 3.0, eps_z = 0.01, ... } in ppm, arcsec, deg/h, or a TOML/JSON file (relative to the working directory; a flat table, rows of parameter, value, unit, or a summary.json whose `estimate` result has them); missing parameters are 0; \"none\" is the identity"),
            ParamDoc::optional("residual", "table | string", "none (identity)", "the rate-biased residuals, applied after `dithered`: like `dithered` (\"none\" too), or \"input\" for the second input"),
            ParamDoc::optional("acc_bias_ug", "[float]", "[0, 0, 0]", "accelerometer biases per a-frame axis, removed").unit("ug"),
            ParamDoc::optional("acc_sf_ppm", "[float]", "[0, 0, 0]", "accelerometer scale-factor errors per a-frame axis, removed with the exact inverse").unit("ppm"),
            ParamDoc::optional("acc_misalignment_arcsec", "[float]", "[0, 0, 0, 0, 0, 0]", "accelerometer misalignments (a-frame, sensitivity of axis i to axis j) ordered xy, xz, yx, yz, zx, zy, removed with the exact inverse").unit("arcsec"),
            ParamDoc::optional("lever_arm_m", "[float]", "[0, 0, 0]", "accelerometer reference point from the rotation centre, b-frame; its tangential and centripetal specific force is removed").unit("m"),
        ],
        inputs: vec![
            PortDoc::new("in", "a recording after `scale`: the gyro columns as angles or rates, optionally the accelerometer columns"),
            PortDoc::new("residual", "optional, with residual = \"input\": a table of rows parameter (Utf8), value (Float64), unit (Utf8)"),
        ],
        optional_inputs: 1,
        outputs: vec![PortDoc::new("main", "the input with dtheta_x, dtheta_y, dtheta_z (rad) in place of the gyro columns and dv_x, dv_y, dv_z (m/s) in place of the accelerometer columns: compensated b-frame increments per row")],
        example: "[stages.comp]\ntype = \"compensate\"\ninputs = [\"rad\"]\nparams = { dithered = \"dithered.toml\", residual = { dK_x = 9.0, gamma_xz = 3.0, eps_z = 0.02 } }\n".into(),
    };
    TypedFactory::new(doc, |p: CompensateParams, ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.columns.len() != 3 {
            errors.push(ParamError::new("columns", "needs the three gyro columns"));
        }
        if p.acc_columns.len() != 3 {
            errors.push(ParamError::new(
                "acc_columns",
                "needs the three accelerometer columns",
            ));
        }
        if p.azimuths_deg.len() != 3 {
            errors.push(ParamError::new(
                "azimuths_deg",
                "needs three azimuths, one per sensor axis",
            ));
        }
        if !(p.tilt_deg.is_finite() && p.tilt_deg > 0.0 && p.tilt_deg < 90.0) {
            errors.push(ParamError::new("tilt_deg", "must be in (0, 90) degrees"));
        }
        for (name, v) in [
            ("acc_bias_ug", &p.acc_bias_ug[..]),
            ("acc_sf_ppm", &p.acc_sf_ppm[..]),
            ("acc_misalignment_arcsec", &p.acc_misalignment_arcsec[..]),
            ("lever_arm_m", &p.lever_arm_m[..]),
        ] {
            if v.iter().any(|x| !x.is_finite()) {
                errors.push(ParamError::new(name, "values must be finite"));
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        let geometry = c_b_a(p.tilt_deg, &p.azimuths_deg);
        let Some(c_inv) = inverse3(&geometry) else {
            return Err(vec![ParamError::new(
                "azimuths_deg",
                "the sensor axes are coplanar: C_b^a is singular",
            )]);
        };
        let m = p.acc_misalignment_arcsec.map(|x| x * ARCSEC_RAD);
        let k = p.acc_sf_ppm.map(|x| x * 1e-6);
        let e = [
            [1.0 + k[0], m[0], m[1]],
            [m[2], 1.0 + k[1], m[3]],
            [m[4], m[5], 1.0 + k[2]],
        ];
        let Some(acc_inv) = inverse3(&e) else {
            return Err(vec![ParamError::new(
                "acc_misalignment_arcsec",
                "the accelerometer error matrix is singular",
            )]);
        };
        let load = |s: &Option<Source>| -> Cal {
            match s {
                None => Cal::Fixed(Ok(Calibration::default())),
                // A recipe's default for an optional calibration file (`--set` replaces it).
                Some(Source::Path(path)) if path == "none" => {
                    Cal::Fixed(Ok(Calibration::default()))
                }
                // Validating without `--set`: the file is not known yet.
                Some(Source::Path(path)) if ctx.offline && is_unset(path) => {
                    Cal::Fixed(Ok(Calibration::default()))
                }
                Some(Source::Path(path)) if path == "input" => Cal::Input,
                // Relative to the working directory, as `read`'s path and `--input`: the
                // file usually comes from the command line (`--set calibration=FILE`).
                Some(Source::Path(path)) => Cal::Fixed(Calibration::from_file(Path::new(path))),
                Some(Source::Inline(map)) => Cal::Fixed(Calibration::from_flat(map)),
            }
        };
        let dithered = load(&p.dithered);
        let residual = load(&p.residual);
        Ok(Box::new(Compensate {
            c_inv,
            acc_inv,
            dithered,
            residual,
            params: p,
        }) as Box<dyn Stage>)
    })
}

/// `C_b^a`: rows are the sensor axes in b, `(sin t cos a, sin t sin a, cos t)`.
pub fn c_b_a(tilt_deg: f64, azimuths_deg: &[f64]) -> [[f64; 3]; 3] {
    let t = tilt_deg.to_radians();
    std::array::from_fn(|i| {
        let a = azimuths_deg[i].to_radians();
        [t.sin() * a.cos(), t.sin() * a.sin(), t.cos()]
    })
}

/// A calibration: given (parsed at creation, its errors reported at planning) or the input.
#[derive(Debug)]
enum Cal {
    Fixed(Result<Calibration, Vec<String>>),
    Input,
}

#[derive(Debug)]
pub struct Compensate {
    params: CompensateParams,
    /// `(C_b^a)^-1`.
    c_inv: [[f64; 3]; 3],
    /// `E^-1` of the accelerometers.
    acc_inv: [[f64; 3]; 3],
    dithered: Cal,
    residual: Cal,
}

/// What planning found: per gyro column its factor to rad per row, per accelerometer
/// column (when used) its factor to m/s, and the step.
struct Layout {
    gyro_factor: [f64; 3],
    acc_factor: Option<[f64; 3]>,
    dt: f64,
    out: SchemaRef,
}

impl Compensate {
    fn uses_acc(&self, schema: &Schema) -> bool {
        self.params.accelerometers.unwrap_or_else(|| {
            self.params
                .acc_columns
                .iter()
                .all(|c| schema.field_with_name(c).is_ok())
        })
    }

    fn layout(&self, inputs: &[SchemaRef]) -> Result<Layout, PlanError> {
        let schema = &inputs[0];
        let mut errors = Vec::new();
        let fs = sample_rate(schema).filter(|f| f.is_finite() && *f > 0.0);
        let dt = fs.map_or(f64::NAN, |f| 1.0 / f);
        let mut need_dt = false;
        let mut gyro_factor = [f64::NAN; 3];
        for (i, c) in self.params.columns.iter().enumerate() {
            let param = format!("columns[{i}]");
            match require_column(schema, c, &[DataType::Float64], Some(&param)) {
                Ok(f) => match unit_in(f, &[Kind::Angle, Kind::Rate], &param) {
                    Ok(u) if u.kind == Kind::Rate => {
                        need_dt = true;
                        gyro_factor[i] = u.si * dt;
                    }
                    Ok(u) => gyro_factor[i] = u.si,
                    Err(e) => errors.push(e),
                },
                Err(e) => errors.push(e),
            }
        }
        let uses_acc = self.uses_acc(schema);
        let mut acc_factor = None;
        if uses_acc {
            let mut k = [f64::NAN; 3];
            for (i, c) in self.params.acc_columns.iter().enumerate() {
                let param = format!("acc_columns[{i}]");
                match require_column(schema, c, &[DataType::Float64], Some(&param)) {
                    Ok(f) => match unit_in(f, &[Kind::Velocity], &param) {
                        Ok(u) => k[i] = u.si,
                        Err(e) => errors.push(e),
                    },
                    Err(e) => errors.push(e),
                }
            }
            acc_factor = Some(k);
            need_dt |= self.params.acc_bias_ug != [0.0; 3];
        }
        need_dt |= self.params.lever_arm_m != [0.0; 3] && uses_acc;
        for (name, cal) in [("dithered", &self.dithered), ("residual", &self.residual)] {
            match cal {
                Cal::Fixed(Ok(c)) => need_dt |= c.eps_deg_h != [0.0; 3],
                Cal::Fixed(Err(es)) => {
                    for e in es {
                        errors.push(PlanError::invalid(format!("{name}: {e}")).at_param(Some(name)));
                    }
                }
                Cal::Input if name == "dithered" => errors.push(
                    PlanError::invalid(
                        "dithered = \"input\" is not supported: the second input is the residual; give a file or a table",
                    )
                    .at_param(Some("dithered")),
                ),
                Cal::Input => need_dt = true,
            }
        }
        let wants_input = matches!(self.residual, Cal::Input);
        match (wants_input, inputs.len()) {
            (true, 1) => errors.push(
                PlanError::invalid(
                    "residual = \"input\" needs a second input: a table of parameter, value, unit rows",
                )
                .at_param(Some("residual")),
            ),
            (true, _) => {
                for e in table_schema_errors(&inputs[1]) {
                    errors.push(PlanError::invalid(format!("residual input: {e}")));
                }
            }
            (false, n) if n > 1 => errors.push(
                PlanError::invalid("a second input is only read with residual = \"input\"")
                    .at_param(Some("residual")),
            ),
            _ => {}
        }
        if need_dt && fs.is_none() {
            errors.push(PlanError::invalid(
                "the step is needed (rates, biases or the lever arm) but the input has no sample rate (schema metadata `sample_rate_hz`)",
            ));
        }
        // Output names must not collide with columns that pass through.
        let replaced: Vec<&String> = self
            .params
            .columns
            .iter()
            .chain(self.params.acc_columns.iter().filter(|_| uses_acc))
            .collect();
        let new_names: Vec<&str> = DTHETA
            .iter()
            .chain(DV.iter().filter(|_| uses_acc))
            .copied()
            .collect();
        for f in schema.fields() {
            if new_names.contains(&f.name().as_str()) && !replaced.contains(&f.name()) {
                errors.push(PlanError::invalid(format!(
                    "the input already has a column `{}`, which this stage writes",
                    f.name()
                )));
            }
        }
        PlanError::collect(errors)?;
        let (mut gi, mut ai) = (0, 0);
        let fields: Vec<Field> = schema
            .fields()
            .iter()
            .map(|f| {
                if self.params.columns.contains(f.name()) {
                    gi += 1;
                    field(DTHETA[gi - 1], DataType::Float64, Some("rad"))
                } else if uses_acc && self.params.acc_columns.contains(f.name()) {
                    ai += 1;
                    field(DV[ai - 1], DataType::Float64, Some("m/s"))
                } else {
                    f.as_ref().clone()
                }
            })
            .collect();
        Ok(Layout {
            gyro_factor,
            acc_factor,
            dt,
            out: Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone())),
        })
    }
}

impl Stage for Compensate {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(inputs)?;
        let mut columns = self.params.columns.clone();
        if layout.acc_factor.is_some() {
            columns.extend(self.params.acc_columns.iter().cloned());
        }
        let mut plan = StagePlan::new(vec![layout.out]).needs(vec![
            Needs::Columns {
                columns,
                passthrough: true,
            },
            Needs::All,
        ]);
        if self.params.lever_arm_m != [0.0; 3] && layout.acc_factor.is_some() {
            // The boundary rates use the neighbouring rows.
            plan = plan.whole_series();
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], _ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let layout = self
            .layout(&schemas)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let input = &inputs[0];
        let dt = layout.dt;
        let fixed = |c: &Cal| match c {
            Cal::Fixed(Ok(c)) => Ok(*c),
            _ => Err(StageError::Internal(
                "calibration checked at planning".into(),
            )),
        };
        let dithered = fixed(&self.dithered)?;
        let residual = match &self.residual {
            Cal::Input => Calibration::from_table(&inputs[1])
                .map_err(|e| StageError::data(format!("residual input: {}", e.join("; "))))?,
            c @ Cal::Fixed(_) => fixed(c)?,
        };
        let (a_md, eps_md) = dithered.gyro_compensation();
        let (a_rb, eps_rb) = residual.gyro_compensation();

        let g: Vec<Vec<f64>> = self
            .params
            .columns
            .iter()
            .map(|c| input.f64_values(c))
            .collect::<Result<_, _>>()?;
        let n = input.num_rows();
        let mut theta = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        for k in 0..n {
            let a = std::array::from_fn(|i| g[i][k] * layout.gyro_factor[i]);
            let bp = mat_vec(&self.c_inv, a);
            let t1 = mat_vec(&a_md, std::array::from_fn(|i| bp[i] - eps_md[i] * dt));
            let b = mat_vec(&a_rb, std::array::from_fn(|i| t1[i] - eps_rb[i] * dt));
            for i in 0..3 {
                theta[i][k] = b[i];
            }
        }
        drop(g);

        let dv = match layout.acc_factor {
            None => None,
            Some(kf) => {
                let acc: Vec<Vec<f64>> = self
                    .params
                    .acc_columns
                    .iter()
                    .map(|c| input.f64_values(c))
                    .collect::<Result<_, _>>()?;
                let bias = self.params.acc_bias_ug.map(|b| b * MICRO_G);
                let r = self.params.lever_arm_m;
                let lever = r != [0.0; 3];
                let w = |k: usize| -> [f64; 3] { std::array::from_fn(|i| theta[i][k] / dt) };
                let mut out = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
                for k in 0..n {
                    let a: [f64; 3] = std::array::from_fn(|i| acc[i][k] * kf[i] - bias[i] * dt);
                    let mut v = mat_vec(&self.c_inv, mat_vec(&self.acc_inv, a));
                    if lever {
                        let wk = w(k);
                        let mean = |a: [f64; 3], b: [f64; 3]| -> [f64; 3] {
                            std::array::from_fn(|i| 0.5 * (a[i] + b[i]))
                        };
                        let start = if k == 0 { wk } else { mean(w(k - 1), wk) };
                        let end = if k + 1 == n { wk } else { mean(wk, w(k + 1)) };
                        let dw: [f64; 3] = std::array::from_fn(|i| end[i] - start[i]);
                        let tangential = cross(dw, r);
                        let centripetal = cross(wk, cross(wk, r));
                        for i in 0..3 {
                            v[i] -= tangential[i] + centripetal[i] * dt;
                        }
                    }
                    for i in 0..3 {
                        out[i][k] = v[i];
                    }
                }
                Some(out)
            }
        };

        // The new columns, cut like the input's batches.
        let gyro_idx: Vec<usize> = self
            .params
            .columns
            .iter()
            .map(|c| input.schema().index_of(c))
            .collect::<Result<_, _>>()?;
        let mut gyro_pos = gyro_idx.clone();
        gyro_pos.sort_unstable();
        let acc_pos: Vec<usize> = if dv.is_some() {
            let mut v: Vec<usize> = self
                .params
                .acc_columns
                .iter()
                .map(|c| input.schema().index_of(c))
                .collect::<Result<_, _>>()?;
            v.sort_unstable();
            v
        } else {
            Vec::new()
        };
        let mut offset = 0;
        let mut batches = Vec::with_capacity(input.batches().len());
        for b in input.batches() {
            let rows = b.num_rows();
            let mut cols: Vec<ArrayRef> = b.columns().to_vec();
            for (j, &c) in gyro_pos.iter().enumerate() {
                cols[c] = Arc::new(Float64Array::from(theta[j][offset..offset + rows].to_vec()));
            }
            if let Some(dv) = &dv {
                for (j, &c) in acc_pos.iter().enumerate() {
                    cols[c] = Arc::new(Float64Array::from(dv[j][offset..offset + rows].to_vec()));
                }
            }
            offset += rows;
            batches.push(RecordBatch::try_new(layout.out.clone(), cols)?);
        }
        Ok(vec![Table::new(layout.out, batches)?])
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::recording::recording_table;
    use crate::kernels::simulate::geometry::{C_B_A, mat_vec as sim_mat_vec, transpose};
    use crate::kernels::simulate::{SimParams, simulate};
    use crate::signal::test_stage::run_stage;

    const RESIDUAL: &str = "residual = { dK_x = 9.0, dK_y = 7.0, dK_z = 3.5, gamma_xz = 3.0, gamma_yx = -2.0, gamma_yz = 4.0, gamma_zx = -3.0, gamma_zy = 2.0, eps_x = 0.017, eps_y = 0.011, eps_z = 0.020 }";
    const ACC: &str = "acc_bias_ug = [50.0, -30.0, 20.0]\nacc_sf_ppm = [100.0, -80.0, 60.0]\nacc_misalignment_arcsec = [10.0, -5.0, 8.0, -12.0, 6.0, 4.0]";
    const LEVER: [f64; 3] = [0.05, -0.03, 0.02];

    fn quiet() -> SimParams {
        SimParams {
            duration_s: 40.0,
            inner_rate_deg_s: 60.0,
            arw_deg_rth: Some([0.0; 3]),
            bias_deg_h: [0.0; 3],
            bias_instability_deg_h: [0.0; 3],
            rrw_deg_h_rth: [0.0; 3],
            temperature_trend: Some(false),
            harmonics: Some(vec![]),
            rate_ripple: Some(vec![]),
            pulse_weight_arcsec: [1e-5; 3],
            acc_vrw_ug_rthz: 0.0,
            acc_quantum_m_s: 0.0,
            ..SimParams::default()
        }
    }

    fn with_errors() -> SimParams {
        SimParams {
            sf_error_ppm: [9.0, 7.0, 3.5],
            misalignment_arcsec: [3.0, -2.0, 4.0, -3.0, 2.0],
            bprime_bias_deg_h: [0.017, 0.011, 0.020],
            acc_bias_ug: [50.0, -30.0, 20.0],
            acc_sf_error_ppm: [100.0, -80.0, 60.0],
            acc_misalignment_arcsec: [10.0, -5.0, 8.0, -12.0, 6.0, 4.0],
            lever_arm_m: LEVER,
            ..quiet()
        }
    }

    /// The recording after `scale` to rad.
    fn scaled(p: &SimParams) -> Table {
        scaled_to(p, "rad")
    }

    /// The recording after `scale` to `unit`.
    fn scaled_to(p: &SimParams, unit: &str) -> Table {
        let (t, _) = recording_table(simulate(p).unwrap(), 5000).unwrap();
        let (mut out, _) = run_stage(
            &crate::signal::scale::factory(),
            &format!("columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"]\nto = \"{unit}\""),
            &[t],
        )
        .unwrap();
        out.remove(0)
    }

    /// Ideal b-frame sums straight from the simulator's a-frame output (not through the stage).
    fn ideal_sums(p: &SimParams) -> ([f64; 3], [f64; 3]) {
        let rec = simulate(p).unwrap();
        let s = p.pulse_weight_arcsec[0] * ARCSEC_RAD;
        let ga: [f64; 3] =
            std::array::from_fn(|i| rec.gyro[i].iter().map(|&n| n as f64).sum::<f64>() * s);
        let acc = rec.acc.as_ref().unwrap();
        let va: [f64; 3] = std::array::from_fn(|i| acc[i].iter().sum::<f64>());
        let cab = transpose(&C_B_A);
        (sim_mat_vec(&cab, ga), sim_mat_vec(&cab, va))
    }

    fn sums(t: &Table, names: [&str; 3]) -> [f64; 3] {
        names.map(|c| t.f64_values(c).unwrap().iter().sum())
    }

    fn max_diff(a: [f64; 3], b: [f64; 3]) -> f64 {
        (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max)
    }

    fn compensate(params: &str, inputs: &[Table]) -> Result<Table, String> {
        run_stage(&factory(), params, inputs).map(|(mut t, _)| t.remove(0))
    }

    #[test]
    fn end_to_end_the_simulators_errors_are_removed() {
        let (ideal_theta, ideal_dv) = ideal_sums(&SimParams {
            lever_arm_m: [0.0; 3],
            ..quiet()
        });
        let input = scaled(&with_errors());
        let lever = format!("lever_arm_m = [{}, {}, {}]", LEVER[0], LEVER[1], LEVER[2]);
        let out = compensate(
            &format!("{RESIDUAL}\n{ACC}\n{lever}"),
            std::slice::from_ref(&input),
        )
        .unwrap();
        let theta = sums(&out, DTHETA);
        let dv = sums(&out, DV);
        let dtheta_err = max_diff(theta, ideal_theta);
        let dv_err = max_diff(dv, ideal_dv);
        eprintln!("gyro sum residual {dtheta_err:e} rad, dv sum residual {dv_err:e} m/s");
        // Quantisation: a pulse of 1e-5 arcsec is 4.8e-11 rad.
        assert!(dtheta_err < 2e-10, "{theta:?} vs {ideal_theta:?}");
        // Measured 4.7e-8 m/s on 40 s at 60 deg/s (of 235 m/s along z); the worst case of the
        // lever arm's Earth-rate cross term is 2 |w_ie| |r| ~ 9e-6 m/s at 6 cm.
        assert!(dv_err < 1e-6, "{dv:?} vs {ideal_dv:?}");
        // The schema: time, the other columns, metadata unchanged; new columns in place.
        let names: Vec<&str> = out
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        assert_eq!(
            names,
            [
                "time",
                "dtheta_x",
                "dtheta_y",
                "dtheta_z",
                "dv_x",
                "dv_y",
                "dv_z",
                "inner_angle",
                "outer_angle",
                "temperature"
            ]
        );
        assert_eq!(out.schema().metadata(), input.schema().metadata());
        assert_eq!(
            out.f64_values("time").unwrap(),
            input.f64_values("time").unwrap()
        );
        // Without the residuals, without the accelerometer errors or without the lever arm
        // the sums are visibly off: the test can fail.
        let bare = compensate(&format!("{ACC}\n{lever}"), std::slice::from_ref(&input)).unwrap();
        assert!(max_diff(sums(&bare, DTHETA), ideal_theta) > 1e-4);
        let no_acc = compensate(
            &format!("{RESIDUAL}\n{lever}"),
            std::slice::from_ref(&input),
        )
        .unwrap();
        assert!(max_diff(sums(&no_acc, DV), ideal_dv) > 1e-3);
        let no_lever =
            compensate(&format!("{RESIDUAL}\n{ACC}"), std::slice::from_ref(&input)).unwrap();
        let e = max_diff(sums(&no_lever, DV), ideal_dv);
        assert!(e > 1e-2, "{e}");
    }

    #[test]
    fn rates_files_and_the_second_input_give_the_same_increments() {
        let p = SimParams {
            duration_s: 10.0,
            lever_arm_m: [0.0; 3],
            acc_bias_ug: [0.0; 3],
            acc_sf_error_ppm: [0.0; 3],
            acc_misalignment_arcsec: [0.0; 6],
            ..with_errors()
        };
        let input = scaled(&p);
        let reference = compensate(RESIDUAL, std::slice::from_ref(&input)).unwrap();
        // "none" is the identity, as leaving the calibration out.
        let plain = compensate("", std::slice::from_ref(&input)).unwrap();
        let none = compensate(
            "dithered = \"none\"\nresidual = \"none\"",
            std::slice::from_ref(&input),
        )
        .unwrap();
        for c in DTHETA {
            assert_eq!(plain.f64_values(c).unwrap(), none.f64_values(c).unwrap());
        }
        // The gyros as rates in deg/h.
        let rates = scaled_to(&p, "deg/h");
        let from_rates = compensate(RESIDUAL, &[rates]).unwrap();
        // The residual from a file (JSON rows, other units) and from the second input.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rb.json");
        let rows = [
            ("dK_x", 9.0, "ppm"),
            ("dK_y", 7.0, "ppm"),
            ("dK_z", 3.5, "ppm"),
            ("gamma_xz", 3.0 / 3600.0, "deg"),
            ("gamma_yx", -2.0, "arcsec"),
            ("gamma_yz", 4.0, "arcsec"),
            ("gamma_zx", -3.0, "arcsec"),
            ("gamma_zy", 2.0, "arcsec"),
            ("eps_x", 0.017 / 3600.0, "deg/s"),
            ("eps_y", 0.011, "deg/h"),
            ("eps_z", 0.020, "deg/h"),
        ];
        let json: Vec<serde_json::Value> = rows
            .iter()
            .map(|(p, v, u)| serde_json::json!({ "parameter": p, "value": v, "unit": u }))
            .collect();
        std::fs::write(&path, serde_json::Value::Array(json).to_string()).unwrap();
        let from_file = compensate(
            &format!("residual = {:?}", path.to_str().unwrap()),
            std::slice::from_ref(&input),
        )
        .unwrap();
        let schema = Arc::new(Schema::new(vec![
            Field::new("parameter", DataType::Utf8, false),
            Field::new("value", DataType::Float64, false),
            Field::new("unit", DataType::Utf8, false),
        ]));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(arrow::array::StringArray::from_iter_values(
                rows.iter().map(|r| r.0),
            )),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.1))),
            Arc::new(arrow::array::StringArray::from_iter_values(
                rows.iter().map(|r| r.2),
            )),
        ];
        let table = Table::from_columns(schema, &cols, 100).unwrap();
        let from_input = compensate("residual = \"input\"", &[input.clone(), table]).unwrap();
        // The same calibration split into a dithered part and a residual is not the same
        // (the layers compose), but dithered = all and residual = none is.
        let as_dithered =
            compensate(&RESIDUAL.replacen("residual", "dithered", 1), &[input]).unwrap();
        for c in DTHETA {
            let want = reference.f64_values(c).unwrap();
            for (name, t) in [
                ("rates", &from_rates),
                ("file", &from_file),
                ("input", &from_input),
                ("dithered", &as_dithered),
            ] {
                let got = t.f64_values(c).unwrap();
                let worst = want
                    .iter()
                    .zip(&got)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(worst < 1e-15, "{name} {c}: {worst:e}");
            }
        }
    }

    #[test]
    fn plan_errors_come_all_at_once() {
        let p = SimParams {
            duration_s: 1.0,
            ..quiet()
        };
        let (raw, _) = recording_table(simulate(&p).unwrap(), 1000).unwrap();
        // Pulses are not an angle; a bad inline residual; an unreadable dithered file.
        let e = compensate(
            "residual = { dK_q = 1.0 }\ndithered = \"/nonexistent/md.toml\"",
            std::slice::from_ref(&raw),
        )
        .unwrap_err();
        assert!(e.contains("`gyro_x` has type Int64"), "{e}");
        assert!(e.contains("unknown parameter `dK_q`"), "{e}");
        assert!(e.contains("/nonexistent/md.toml"), "{e}");
        let input = scaled(&p);
        // residual = "input" without a second input, and a second input without it.
        let e = compensate("residual = \"input\"", std::slice::from_ref(&input)).unwrap_err();
        assert!(e.contains("needs a second input"), "{e}");
        let e = compensate("", &[input.clone(), input.clone()]).unwrap_err();
        assert!(e.contains("only read with residual = \"input\""), "{e}");
        // A second input that is not a table of rows.
        let e = compensate("residual = \"input\"", &[input.clone(), input.clone()]).unwrap_err();
        assert!(e.contains("`parameter`"), "{e}");
        // Missing columns, and a wrong accelerometer unit.
        let e = compensate(
            "columns = [\"gyro_x\", \"gyro_y\", \"nope\"]\naccelerometers = true\nacc_columns = [\"acc_x\", \"acc_y\", \"temperature\"]",
            std::slice::from_ref(&input),
        )
        .unwrap_err();
        assert!(e.contains("missing column `nope`"), "{e}");
        assert!(e.contains("`temperature` has unit `degC`"), "{e}");
        // Without accelerometer columns they are skipped by default.
        let t = input.project(&[0, 1, 2, 3]);
        let out = compensate("", &[t]).unwrap();
        assert!(out.schema().field_with_name("dv_x").is_err());
    }
}
