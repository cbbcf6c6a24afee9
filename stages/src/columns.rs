//! Checks shared by stages that work on a list of columns.

use arrow::datatypes::{Field, Schema};
use sagnac_engine::PlanError;
use sagnac_engine::schema::{NUMERIC, require_column, unit_of};

use crate::units::{Kind, Unit};

/// The turntable angle a stage reads by default: `sync`'s delay-compensated `table_angle` when
/// the input has it, else the recorded `inner_angle`.
pub fn default_inner_angle(schema: &Schema) -> &'static str {
    if schema.field_with_name("table_angle").is_ok() {
        "table_angle"
    } else {
        "inner_angle"
    }
}

/// Checks that every named column exists and is numeric; all problems at once. `param` is the
/// parameter that lists them (errors point at the offending element).
pub fn numeric_columns<'a>(
    schema: &'a Schema,
    columns: &[String],
    param: &str,
) -> Result<Vec<&'a Field>, PlanError> {
    let mut fields = Vec::new();
    let mut errors = Vec::new();
    if columns.is_empty() {
        errors.push(PlanError::invalid("no columns given").at_param(Some(param)));
    }
    for (i, c) in columns.iter().enumerate() {
        match require_column(schema, c, NUMERIC, Some(&format!("{param}[{i}]"))) {
            Ok(f) => fields.push(f),
            Err(e) => errors.push(e),
        }
    }
    PlanError::collect(errors)?;
    Ok(fields)
}

/// Checks the named columns like [`numeric_columns`] and that they share one unit, which it
/// returns (`None` when they have none); all problems at once in `errors`.
pub fn common_unit(
    schema: &Schema,
    columns: &[String],
    param: &str,
    errors: &mut Vec<PlanError>,
) -> Option<String> {
    match numeric_columns(schema, columns, param) {
        Ok(fields) => {
            let units: Vec<Option<&str>> = fields.iter().map(|f| unit_of(f)).collect();
            if units.windows(2).any(|w| w[0] != w[1]) {
                errors.push(
                    PlanError::invalid(
                        "the columns have different units; scale them to one unit first",
                    )
                    .at_param(Some(param)),
                );
            }
            units.first().copied().flatten().map(str::to_owned)
        }
        Err(e) => {
            errors.push(e);
            None
        }
    }
}

/// The parsed unit of a column, or an error saying what kind was expected.
pub fn unit_in(field: &Field, kinds: &[Kind], param: &str) -> Result<Unit, PlanError> {
    let expected = || {
        kinds
            .iter()
            .map(|k| format!("{k} ({})", Unit::names_of(*k).join(", ")))
            .collect::<Vec<_>>()
            .join(" or ")
    };
    let Some(text) = unit_of(field) else {
        return Err(PlanError::WrongUnit {
            column: field.name().clone(),
            found: "(none)".into(),
            expected: expected(),
        }
        .at_param(Some(param)));
    };
    match Unit::parse(text) {
        Some(u) if kinds.contains(&u.kind) => Ok(u),
        _ => Err(PlanError::WrongUnit {
            column: field.name().clone(),
            found: text.to_owned(),
            expected: expected(),
        }
        .at_param(Some(param))),
    }
}

/// A parameter given as one number or one number per column.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(untagged)]
pub enum PerColumn {
    One(f64),
    Each(Vec<f64>),
}

impl PerColumn {
    /// The value for column `i` of `n`; errors if a list has the wrong length.
    pub fn resolve(&self, n: usize) -> Result<Vec<f64>, String> {
        match self {
            Self::One(x) => Ok(vec![*x; n]),
            Self::Each(v) if v.len() == n => Ok(v.clone()),
            Self::Each(v) => Err(format!("{} values given for {n} columns", v.len())),
        }
    }

    /// Parses schema metadata text: `1.0` or `1.0,1.1,0.9`.
    pub fn parse_text(text: &str) -> Option<Self> {
        let vals: Option<Vec<f64>> = text
            .split(',')
            .map(|t| t.trim().parse::<f64>().ok())
            .collect();
        let vals = vals?;
        match vals.len() {
            0 => None,
            1 => Some(Self::One(vals[0])),
            _ => Some(Self::Each(vals)),
        }
    }
}
