//! A calibration of the gyro b'-frame error parameters (methods.md 1.2): scale-factor errors
//! `dK_x, dK_y, dK_z` (ppm), misalignments `gamma_xz, gamma_yx, gamma_yz, gamma_zx, gamma_zy`
//! (arcsec) and biases `eps_x, eps_y, eps_z` (deg/h), with their parsing from an inline table,
//! a TOML or JSON file or an Arrow table of `parameter, value, unit` rows, and the exact
//! compensation `dtheta_b = M^-1 K^-1 (dtheta_b' - eps dt)`.
//!
//! Missing parameters are 0. Units: `dK` in `ppm` only; `gamma` in any angle unit and `eps`
//! in any rate unit that [`Unit::parse`] knows. An inline table or a flat file table holds
//! values in the canonical units (ppm, arcsec, deg/h).

use std::collections::BTreeMap;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::DataType;
use sagnac_engine::Table;
use sagnac_engine::diagnostic::did_you_mean;
use serde_json::Value;

use crate::units::{Kind, Unit};

/// 1 arcsec in rad.
const ARCSEC_RAD: f64 = std::f64::consts::PI / 180.0 / 3600.0;
/// 1 deg/h in rad/s.
const DEG_H_RAD_S: f64 = std::f64::consts::PI / 180.0 / 3600.0;

/// The parameter names, in the order `dK (3), gamma (5), eps (3)`.
pub const PARAMETERS: [&str; 11] = [
    "dK_x", "dK_y", "dK_z", "gamma_xz", "gamma_yx", "gamma_yz", "gamma_zx", "gamma_zy", "eps_x",
    "eps_y", "eps_z",
];

/// Canonical unit of each parameter, by its index in [`PARAMETERS`].
pub fn canonical_unit(i: usize) -> &'static str {
    match i {
        0..=2 => "ppm",
        3..=7 => "arcsec",
        _ => "deg/h",
    }
}

/// The gyro b' parameters in their canonical units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Calibration {
    /// `(dK_x, dK_y, dK_z)`, ppm.
    pub dk_ppm: [f64; 3],
    /// `(gamma_xz, gamma_yx, gamma_yz, gamma_zx, gamma_zy)`, arcsec.
    pub gamma_arcsec: [f64; 5],
    /// `(eps_x, eps_y, eps_z)`, deg/h.
    pub eps_deg_h: [f64; 3],
}

/// One `parameter, value, unit` row; `unit = None` means the canonical unit.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub parameter: String,
    pub value: f64,
    pub unit: Option<String>,
}

impl Calibration {
    /// The calibration from rows; every problem at once.
    pub fn from_rows(rows: &[Row]) -> Result<Self, Vec<String>> {
        let mut errors = Vec::new();
        let mut values = [0.0; 11];
        let mut seen = [false; 11];
        for r in rows {
            let Some(i) = PARAMETERS.iter().position(|p| *p == r.parameter) else {
                let hint = did_you_mean(&r.parameter, PARAMETERS)
                    .map(|s| format!(" (did you mean `{s}`?)"))
                    .unwrap_or_default();
                errors.push(format!(
                    "unknown parameter `{}`{hint}; known: {}",
                    r.parameter,
                    PARAMETERS.join(", ")
                ));
                continue;
            };
            if seen[i] {
                errors.push(format!("parameter `{}` is given twice", r.parameter));
                continue;
            }
            seen[i] = true;
            if !r.value.is_finite() {
                errors.push(format!(
                    "parameter `{}`: value {} is not finite",
                    r.parameter, r.value
                ));
                continue;
            }
            let unit = r.unit.as_deref().unwrap_or(canonical_unit(i));
            match convert(i, unit) {
                Ok(k) => values[i] = r.value * k,
                Err(m) => errors.push(format!("parameter `{}`: {m}", r.parameter)),
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Self {
            dk_ppm: [values[0], values[1], values[2]],
            gamma_arcsec: [values[3], values[4], values[5], values[6], values[7]],
            eps_deg_h: [values[8], values[9], values[10]],
        })
    }

    /// An inline table or a flat file table `{ dK_x = 9.0, ... }` in the canonical units.
    pub fn from_flat(map: &serde_json::Map<String, Value>) -> Result<Self, Vec<String>> {
        let mut errors = Vec::new();
        let mut rows = Vec::new();
        for (k, v) in map {
            match v.as_f64() {
                Some(x) => rows.push(Row {
                    parameter: k.clone(),
                    value: x,
                    unit: None,
                }),
                None => errors.push(format!(
                    "parameter `{k}`: {v} is not a number (values are in ppm, arcsec, deg/h)"
                )),
            }
        }
        match Self::from_rows(&rows) {
            Ok(c) if errors.is_empty() => Ok(c),
            Ok(_) => Err(errors),
            Err(e) => {
                errors.extend(e);
                Err(errors)
            }
        }
    }

    /// A parsed TOML or JSON document: a flat table, a list of rows (a JSON array, or a table
    /// whose only entry is that list, as TOML's `[[rows]]`), or a sagnac `summary.json` (an
    /// object with `results`, whose `estimate` result, or only result of rows, is taken).
    pub fn from_value(v: &Value) -> Result<Self, Vec<String>> {
        match v {
            Value::Array(rows) => Self::from_rows(&json_rows(rows)?),
            Value::Object(m) if m.contains_key("results") => {
                let Some(results) = m["results"].as_object() else {
                    return Err(vec!["`results` is not an object of result tables".into()]);
                };
                let candidates: Vec<(&String, &Vec<Value>)> = results
                    .iter()
                    .filter_map(|(k, v)| v.as_array().map(|a| (k, a)))
                    .filter(|(_, a)| {
                        !a.is_empty()
                            && a.iter().all(|r| {
                                r.get("parameter").is_some()
                                    && r.get("value").is_some()
                                    && r.get("unit").is_some()
                            })
                    })
                    .collect();
                let chosen = match candidates.iter().find(|(k, _)| k.as_str() == "estimate") {
                    Some(c) => c,
                    None if candidates.len() == 1 => &candidates[0],
                    None => {
                        return Err(vec![format!(
                            "the summary has {} results of parameter rows ({}) and none named `estimate`",
                            candidates.len(),
                            candidates
                                .iter()
                                .map(|(k, _)| format!("`{k}`"))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )]);
                    }
                };
                Self::from_rows(&json_rows(chosen.1)?)
            }
            Value::Object(m) if m.len() == 1 && m.values().all(Value::is_array) => {
                let rows = m.values().next().and_then(Value::as_array).expect("array");
                Self::from_rows(&json_rows(rows)?)
            }
            Value::Object(m) => Self::from_flat(m),
            other => Err(vec![format!(
                "expected a table of parameters or a list of rows, found {other}"
            )]),
        }
    }

    /// A TOML (`.toml`) or JSON (anything else) file; every error names the path.
    pub fn from_file(path: &Path) -> Result<Self, Vec<String>> {
        let at = |m: String| format!("{}: {m}", path.display());
        if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("parquet"))
        {
            return read_parquet(path)
                .map_err(|e| vec![at(e)])
                .and_then(|t| Self::from_table(&t).map_err(|e| e.into_iter().map(at).collect()));
        }
        let text = std::fs::read_to_string(path).map_err(|e| vec![at(e.to_string())])?;
        let is_toml = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("toml"));
        let value: Value = if is_toml {
            let t: toml::Table = toml::from_str(&text).map_err(|e| vec![at(e.to_string())])?;
            serde_json::to_value(t).map_err(|e| vec![at(e.to_string())])?
        } else {
            serde_json::from_str(&text).map_err(|e| vec![at(e.to_string())])?
        };
        Self::from_value(&value).map_err(|e| e.into_iter().map(at).collect())
    }

    /// An Arrow table with Utf8 `parameter` and `unit` and Float64 `value`.
    pub fn from_table(t: &Table) -> Result<Self, Vec<String>> {
        let errors = table_schema_errors(t.schema());
        if !errors.is_empty() {
            return Err(errors);
        }
        let mut rows = Vec::new();
        let mut errors = Vec::new();
        for b in t.batches() {
            let s = b.schema();
            let col = |n: &str| b.column(s.index_of(n).expect("checked"));
            let (p, v, u) = (col("parameter"), col("value"), col("unit"));
            let (p, v, u) = (
                p.as_string::<i32>(),
                v.as_primitive::<arrow::datatypes::Float64Type>(),
                u.as_string::<i32>(),
            );
            for i in 0..b.num_rows() {
                if p.is_null(i) || v.is_null(i) {
                    errors.push(format!("row {} has no parameter or no value", rows.len()));
                    continue;
                }
                rows.push(Row {
                    parameter: p.value(i).to_owned(),
                    value: v.value(i),
                    unit: (!u.is_null(i)).then(|| u.value(i).to_owned()),
                });
            }
        }
        match Self::from_rows(&rows) {
            Ok(c) if errors.is_empty() => Ok(c),
            Ok(_) => Err(errors),
            Err(e) => {
                errors.extend(e);
                Err(errors)
            }
        }
    }

    /// The values in the order of [`PARAMETERS`].
    pub fn values(&self) -> [f64; 11] {
        let (k, g, e) = (self.dk_ppm, self.gamma_arcsec, self.eps_deg_h);
        [
            k[0], k[1], k[2], g[0], g[1], g[2], g[3], g[4], e[0], e[1], e[2],
        ]
    }

    /// The calibration of values in the order of [`PARAMETERS`].
    pub fn from_values(v: [f64; 11]) -> Self {
        Self {
            dk_ppm: [v[0], v[1], v[2]],
            gamma_arcsec: [v[3], v[4], v[5], v[6], v[7]],
            eps_deg_h: [v[8], v[9], v[10]],
        }
    }

    /// True when every parameter is 0 (the identity compensation).
    pub fn is_zero(&self) -> bool {
        *self == Self::default()
    }

    /// `K M` of the forward model `dtheta_b' = K M dtheta_b + eps dt` (methods.md 1.2).
    pub fn km(&self) -> [[f64; 3]; 3] {
        let g = self.gamma_arcsec.map(|x| x * ARCSEC_RAD);
        let m = [[1.0, 0.0, g[0]], [g[1], 1.0, g[2]], [g[3], g[4], 1.0]];
        let mut out = m;
        for (i, row) in out.iter_mut().enumerate() {
            for x in row.iter_mut() {
                *x *= 1.0 + self.dk_ppm[i] * 1e-6;
            }
        }
        out
    }

    /// The exact compensation: `(A, eps)` with `A = M^-1 K^-1` (a general 3x3 inverse) and
    /// `eps` in rad/s, so that `dtheta_b = A (dtheta_b' - eps dt)`.
    pub fn gyro_compensation(&self) -> ([[f64; 3]; 3], [f64; 3]) {
        let a = inverse3(&self.km()).expect("K M is near the identity, so invertible");
        (a, self.eps_deg_h.map(|e| e * DEG_H_RAD_S))
    }
}

/// The factor from `unit` to the canonical unit of parameter `i`, or why not.
/// The factor from `unit` to the canonical unit of parameter `i` (of [`PARAMETERS`]).
pub fn convert(i: usize, unit: &str) -> Result<f64, String> {
    let (kind, canonical) = match i {
        0..=2 => {
            return if unit.trim() == "ppm" {
                Ok(1.0)
            } else {
                Err(format!(
                    "unit `{unit}` is not allowed: scale-factor errors are in `ppm`"
                ))
            };
        }
        3..=7 => (Kind::Angle, "arcsec"),
        _ => (Kind::Rate, "deg/h"),
    };
    match Unit::parse(unit) {
        Some(u) if u.kind == kind => Ok(u.si / Unit::parse(canonical).expect("known").si),
        Some(u) => Err(format!(
            "unit `{unit}` is {}, expected {kind} ({})",
            u.kind,
            Unit::names_of(kind).join(", ")
        )),
        None => Err(format!(
            "unknown unit `{unit}`, expected {kind} ({})",
            Unit::names_of(kind).join(", ")
        )),
    }
}

/// JSON rows `{ parameter, value, unit }` (other keys ignored); every problem at once.
fn json_rows(rows: &[Value]) -> Result<Vec<Row>, Vec<String>> {
    let mut out = Vec::new();
    let mut errors = Vec::new();
    for (n, r) in rows.iter().enumerate() {
        let parameter = r.get("parameter").and_then(Value::as_str);
        let value = r.get("value").and_then(Value::as_f64);
        let unit = match r.get("unit") {
            None | Some(Value::Null) => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.clone())),
            Some(other) => Err(other),
        };
        match (parameter, value, unit) {
            (Some(p), Some(v), Ok(u)) => out.push(Row {
                parameter: p.to_owned(),
                value: v,
                unit: u,
            }),
            _ => errors.push(format!(
                "row {n} ({r}) needs a string `parameter`, a number `value` and a string `unit`"
            )),
        }
    }
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(errors)
    }
}

/// A whole Parquet file as a table (a calibration is a few rows).
fn read_parquet(path: &Path) -> Result<Table, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| format!("not a readable Parquet file: {e}"))?;
    let schema = builder.schema().clone();
    let reader = builder.build().map_err(|e| e.to_string())?;
    let batches = reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    Table::new(schema, batches).map_err(|e| e.to_string())
}

/// What is wrong with a schema for [`Calibration::from_table`] (empty when nothing).
pub fn table_schema_errors(schema: &arrow::datatypes::Schema) -> Vec<String> {
    let want: BTreeMap<&str, DataType> = [
        ("parameter", DataType::Utf8),
        ("unit", DataType::Utf8),
        ("value", DataType::Float64),
    ]
    .into_iter()
    .collect();
    let mut errors = Vec::new();
    for (name, ty) in want {
        match schema.field_with_name(name) {
            Ok(f) if *f.data_type() == ty => {}
            Ok(f) => errors.push(format!(
                "calibration column `{name}` has type {}, expected {ty}",
                f.data_type()
            )),
            Err(_) => errors.push(format!(
                "a calibration table needs the column `{name}` ({ty}): rows of parameter, value, unit"
            )),
        }
    }
    errors
}

/// The inverse of a general 3x3 matrix (adjugate over determinant); `None` when singular.
pub fn inverse3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |i: usize, j: usize| {
        let (i1, i2) = ((i + 1) % 3, (i + 2) % 3);
        let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
        m[i1][j1] * m[i2][j2] - m[i1][j2] * m[i2][j1]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    if !(det.is_finite() && det.abs() > 1e-300) {
        return None;
    }
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            // Inverse = adjugate / det; the adjugate is the transposed cofactor matrix.
            *x = c(j, i) / det;
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{ArrayRef, Float64Array, StringArray};
    use arrow::datatypes::{Field, Schema};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::kernels::simulate::geometry::{km_matrix, mat_vec};

    fn one_error(r: Result<Calibration, Vec<String>>) -> String {
        r.unwrap_err().join("; ")
    }

    const PAPER: Calibration = Calibration {
        dk_ppm: [9.0, 7.0, 3.5],
        gamma_arcsec: [3.0, -2.0, 4.0, -3.0, 2.0],
        eps_deg_h: [0.017, 0.011, 0.020],
    };

    #[test]
    fn inline_table_in_canonical_units_with_missing_parameters_zero() {
        let v: Value = serde_json::json!({ "dK_x": 9.0, "gamma_xz": 3.0, "eps_z": 0.02 });
        let c = Calibration::from_value(&v).unwrap();
        assert_eq!(c.dk_ppm, [9.0, 0.0, 0.0]);
        assert_eq!(c.gamma_arcsec, [3.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(c.eps_deg_h, [0.0, 0.0, 0.02]);
    }

    #[test]
    fn toml_files_flat_and_as_rows() {
        let dir = tempfile::tempdir().unwrap();
        let flat = dir.path().join("md.toml");
        std::fs::write(
            &flat,
            "dK_x = 9.0\ndK_y = 7\ndK_z = 3.5\ngamma_xz = 3.0\ngamma_yx = -2.0\ngamma_yz = 4.0\ngamma_zx = -3.0\ngamma_zy = 2.0\neps_x = 0.017\neps_y = 0.011\neps_z = 0.020\n",
        )
        .unwrap();
        assert_eq!(Calibration::from_file(&flat).unwrap(), PAPER);
        let rows = dir.path().join("rows.toml");
        std::fs::write(
            &rows,
            "[[rows]]\nparameter = \"gamma_yz\"\nvalue = 0.001\nunit = \"deg\"\n\n[[rows]]\nparameter = \"dK_y\"\nvalue = 2.5\nunit = \"ppm\"\n",
        )
        .unwrap();
        let c = Calibration::from_file(&rows).unwrap();
        assert!((c.gamma_arcsec[2] - 3.6).abs() < 1e-12, "{c:?}");
        assert_eq!(c.dk_ppm, [0.0, 2.5, 0.0]);
        // An unreadable file names its path.
        let missing = dir.path().join("nope.toml");
        let e = one_error(Calibration::from_file(&missing));
        assert!(e.contains("nope.toml"), "{e}");
    }

    #[test]
    fn json_rows_convert_units() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rows.json");
        let rad_s = 0.017 * DEG_H_RAD_S;
        std::fs::write(
            &p,
            format!(
                r#"[{{"parameter": "gamma_zx", "value": -0.05, "unit": "arcmin"}},
                    {{"parameter": "eps_x", "value": {rad_s:e}, "unit": "rad/s"}},
                    {{"parameter": "eps_y", "value": 0.011, "unit": "°/h", "std": 0.001}},
                    {{"parameter": "dK_z", "value": 3.5, "unit": "ppm"}}]"#
            ),
        )
        .unwrap();
        let c = Calibration::from_file(&p).unwrap();
        assert!((c.gamma_arcsec[3] + 3.0).abs() < 1e-12, "{c:?}");
        assert!((c.eps_deg_h[0] - 0.017).abs() < 1e-15, "{c:?}");
        assert!((c.eps_deg_h[1] - 0.011).abs() < 1e-15, "{c:?}");
        assert_eq!(c.dk_ppm, [0.0, 0.0, 3.5]);
    }

    #[test]
    fn summary_json_takes_the_estimate_or_the_only_result_of_rows() {
        let rows = serde_json::json!([
            { "parameter": "dK_x", "value": 9.0, "unit": "ppm", "std": 0.1 },
            { "parameter": "gamma_xz", "value": 3.0, "unit": "arcsec", "std": 0.1 },
        ]);
        let other = serde_json::json!([
            { "parameter": "dK_x", "value": 1.0, "unit": "ppm" },
        ]);
        let s = serde_json::json!({
            "pipeline": "x",
            "results": { "fit": other, "estimate": rows, "series": [{ "t": 1.0 }] }
        });
        let c = Calibration::from_value(&s).unwrap();
        assert_eq!(c.dk_ppm[0], 9.0);
        assert_eq!(c.gamma_arcsec[0], 3.0);
        // Without `estimate`, the only result of rows.
        let s = serde_json::json!({ "results": { "fit": other, "series": [{ "t": 1.0 }] } });
        assert_eq!(Calibration::from_value(&s).unwrap().dk_ppm[0], 1.0);
        // Two candidates and no `estimate`: ambiguous.
        let s = serde_json::json!({ "results": { "a": other, "b": rows } });
        let e = one_error(Calibration::from_value(&s));
        assert!(e.contains("`a`") && e.contains("`b`"), "{e}");
        // Through a file.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("summary.json");
        std::fs::write(
            &p,
            serde_json::json!({ "results": { "estimate": rows } }).to_string(),
        )
        .unwrap();
        assert_eq!(Calibration::from_file(&p).unwrap().dk_ppm[0], 9.0);
    }

    fn arrow_rows(rows: &[(&str, f64, &str)]) -> Table {
        let schema = Arc::new(Schema::new(vec![
            Field::new("parameter", DataType::Utf8, false),
            Field::new("value", DataType::Float64, false),
            Field::new("unit", DataType::Utf8, false),
        ]));
        let p: ArrayRef = Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0)));
        let v: ArrayRef = Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.1)));
        let u: ArrayRef = Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.2)));
        Table::from_columns(schema, &[p, v, u], 2).unwrap()
    }

    #[test]
    fn arrow_table_over_several_batches() {
        let t = arrow_rows(&[
            ("dK_x", 9.0, "ppm"),
            ("gamma_yx", -2.0, "arcsec"),
            ("eps_z", 0.02, "deg/h"),
            ("gamma_zy", 1e-5, "rad"),
        ]);
        assert_eq!(t.batches().len(), 2);
        let c = Calibration::from_table(&t).unwrap();
        assert_eq!(c.dk_ppm[0], 9.0);
        assert_eq!(c.gamma_arcsec[1], -2.0);
        assert_eq!(c.eps_deg_h[2], 0.02);
        assert!((c.gamma_arcsec[4] - 1e-5 / ARCSEC_RAD).abs() < 1e-9);
        // A table without the columns.
        let schema = Arc::new(Schema::new(vec![Field::new("x", DataType::Float64, false)]));
        let x: ArrayRef = Arc::new(Float64Array::from(vec![1.0]));
        let bad = Table::from_columns(schema, &[x], 2).unwrap();
        let e = one_error(Calibration::from_table(&bad));
        assert!(e.contains("`parameter`") && e.contains("`unit`"), "{e}");
    }

    #[test]
    fn bad_rows_are_named_all_at_once() {
        let t = arrow_rows(&[
            ("gama_xz", 1.0, "arcsec"),
            ("eps_x", 1.0, "furlong/s"),
            ("gamma_yz", 1.0, "deg/h"),
            ("dK_x", 1.0, "ppb"),
            ("eps_y", 1.0, "deg/h"),
            ("eps_y", 2.0, "deg/h"),
        ]);
        let e = one_error(Calibration::from_table(&t));
        assert!(e.contains("unknown parameter `gama_xz`"), "{e}");
        assert!(e.contains("did you mean `gamma_xz`"), "{e}");
        assert!(e.contains("`eps_x`: unknown unit `furlong/s`"), "{e}");
        assert!(
            e.contains("`gamma_yz`: unit `deg/h` is an angular rate"),
            "{e}"
        );
        assert!(e.contains("`dK_x`: unit `ppb`"), "{e}");
        assert!(e.contains("`eps_y` is given twice"), "{e}");
        // Inline: a value that is not a number.
        let v = serde_json::json!({ "dK_x": "9", "eps_q": 1.0 });
        let e = one_error(Calibration::from_value(&v));
        assert!(e.contains("`dK_x`") && e.contains("`eps_q`"), "{e}");
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn the_general_inverse_matches_the_identity() {
        let m = [[2.0, 1.0, 0.5], [-1.0, 3.0, 0.25], [0.1, -0.2, 1.5]];
        let inv = inverse3(&m).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let p: f64 = (0..3).map(|k| m[i][k] * inv[k][j]).sum();
                assert!((p - f64::from(u8::from(i == j))).abs() < 1e-14);
            }
        }
        assert!(inverse3(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).is_none());
    }

    /// methods.md 1.6 item 3: the compensation inverts the simulator's forward model exactly
    /// for arcmin-level misalignments and 100 ppm scale-factor errors.
    #[test]
    fn compensation_inverts_the_simulators_forward_model() {
        let c = Calibration {
            dk_ppm: [100.0, -100.0, 80.0],
            gamma_arcsec: [60.0, -120.0, 90.0, -60.0, 150.0],
            eps_deg_h: [0.017, 0.011, 0.020],
        };
        let km = km_matrix(
            c.dk_ppm.map(|x| x * 1e-6),
            c.gamma_arcsec.map(|x| x * ARCSEC_RAD),
        );
        let (a, eps) = c.gyro_compensation();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let dt = 0.005;
        let mut worst: f64 = 0.0;
        let mut first_order_worst: f64 = 0.0;
        for _ in 0..1000 {
            let truth: [f64; 3] = std::array::from_fn(|_| rng.random_range(-0.01..0.01));
            let meas = mat_vec(&km, truth);
            let meas: [f64; 3] = std::array::from_fn(|i| meas[i] + eps[i] * dt);
            let back = mat_vec(&a, std::array::from_fn(|i| meas[i] - eps[i] * dt));
            // The first-order inverse I - E, for contrast: it must be visibly worse.
            let e: [[f64; 3]; 3] = std::array::from_fn(|i| {
                std::array::from_fn(|j| km[i][j] - f64::from(u8::from(i == j)))
            });
            let fo: [[f64; 3]; 3] = std::array::from_fn(|i| {
                std::array::from_fn(|j| f64::from(u8::from(i == j)) - e[i][j])
            });
            let approx = mat_vec(&fo, std::array::from_fn(|i| meas[i] - eps[i] * dt));
            for i in 0..3 {
                worst = worst.max((back[i] - truth[i]).abs());
                first_order_worst = first_order_worst.max((approx[i] - truth[i]).abs());
            }
        }
        eprintln!("exact inverse residual {worst:e} rad, first order {first_order_worst:e} rad");
        assert!(worst < 1e-12, "exact inverse residual {worst:e} rad");
        assert!(first_order_worst > 1e-11, "{first_order_worst:e}");
    }
}
