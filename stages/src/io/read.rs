//! `read`: a recording (Parquet or CSV, recording format v1) as a table.
//!
//! Planning opens only the file's footer (Parquet) or its first rows (CSV). Running decodes
//! only the columns downstream stages read (Parquet row groups in parallel), then checks the
//! time column (finite, strictly increasing, gaps) and every float column (finite, no nulls):
//! a reader reports what is wrong with a log, it never bridges it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::{BufReader, Read};
use std::path::PathBuf;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::compute::{cast, concat};
use arrow::csv::reader::Format as CsvFormat;
use arrow::datatypes::{DataType, Field, Float32Type, Float64Type, Schema, SchemaRef};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use rayon::prelude::*;
use sagnac_engine::owned_column::fixed_width;
use sagnac_engine::schema::{NUMERIC, SAMPLE_RATE_KEY, UNIT_KEY, format_rate};
use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc, StageError,
    StageFactory, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::common::{extension, is_unset, show};
use super::input_file::{ChunkSource, Chunks, InputFile};
use super::parquet_columns::{WholeColumnsError, decode_whole_columns};

/// Rows of the time column used to estimate (or check) the sample rate.
const RATE_PROBE_ROWS: usize = 4096;
/// Rows of a CSV file used to infer its column types.
const CSV_INFER_ROWS: usize = 1000;
/// A step longer than this many nominal steps is a gap.
const GAP_FACTOR: f64 = 1.5;
/// Gap positions listed in a warning or error.
const GAPS_SHOWN: usize = 5;
/// Sample rate assumed when validating without an input file.
const OFFLINE_RATE_HZ: f64 = 200.0;

/// The columns of recording format v1 with their types and units.
const V1_COLUMNS: &[(&str, DataType, &str)] = &[
    ("time", DataType::Float64, "s"),
    ("gyro_x", DataType::Int64, "pulse"),
    ("gyro_y", DataType::Int64, "pulse"),
    ("gyro_z", DataType::Int64, "pulse"),
    ("acc_x", DataType::Float64, "m/s"),
    ("acc_y", DataType::Float64, "m/s"),
    ("acc_z", DataType::Float64, "m/s"),
    ("inner_angle", DataType::Float64, "deg"),
    ("outer_angle", DataType::Float64, "deg"),
    ("temperature", DataType::Float64, "degC"),
];

fn v1_unit(name: &str) -> Option<&'static str> {
    V1_COLUMNS
        .iter()
        .find(|(n, _, _)| *n == name)
        .map(|(_, _, u)| *u)
}

/// File format of a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReadFormat {
    /// By extension (`.parquet`, `.parq`, `.pq`, `.csv`, `.txt`); otherwise by content.
    #[default]
    Auto,
    Parquet,
    Csv,
}

/// What a gap in the time column does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnGap {
    #[default]
    Warn,
    Error,
}

/// A metadata value as written in TOML: text, or a number/boolean taken as its text.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum MetaValue {
    Text(String),
    Integer(i64),
    Float(f64),
    Bool(bool),
}

impl MetaValue {
    fn text(&self) -> String {
        match self {
            Self::Text(s) => s.clone(),
            Self::Integer(i) => i.to_string(),
            Self::Float(x) => x.to_string(),
            Self::Bool(b) => b.to_string(),
        }
    }
}

fn default_time() -> String {
    "time".to_owned()
}

/// Parameters of `read`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReadParams {
    pub path: String,
    #[serde(default)]
    pub format: ReadFormat,
    /// File column name -> pipeline name.
    #[serde(default)]
    pub rename: BTreeMap<String, String>,
    pub sample_rate_hz: Option<f64>,
    /// Pipeline column name -> unit.
    #[serde(default)]
    pub units: BTreeMap<String, String>,
    #[serde(default)]
    pub metadata: BTreeMap<String, MetaValue>,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default)]
    pub on_gap: OnGap,
    pub columns: Option<Vec<String>>,
}

/// The `read` stage.
#[derive(Debug)]
pub struct ReadStage {
    params: ReadParams,
    path: PathBuf,
    /// Where `path` is: on disk or in an object store.
    input: InputFile,
    /// Validating without the input file: plan the default schema, open nothing.
    offline_default: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Parquet,
    Csv,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RateFrom {
    Param,
    Metadata,
    Estimated,
}

/// A resolved source: what the file holds and how it maps to the output.
struct Source {
    kind: Kind,
    /// The file's schema (CSV: as inferred, with the time column as Float64).
    file_schema: SchemaRef,
    /// For each output field, the index of its file column.
    file_index: Vec<usize>,
    schema: SchemaRef,
    time: usize,
    rate: f64,
    rate_from: RateFrom,
    parquet: Option<ArrowReaderMetadata>,
    warnings: Vec<String>,
}

pub fn doc() -> StageDoc {
    StageDoc {
        kind: "read".into(),
        summary: "Reads a recording (Parquet or CSV, recording format v1) as a table. Planning opens only the \
                  footer (CSV: the first rows); running decodes only the columns downstream stages use \
                  (only the columns downstream stages read are decoded), checks that time is finite and \
                  strictly increasing, reports gaps, and refuses non-finite or missing values. Rows in \
                  messages count data rows from 0 (CSV: line = row + 2)."
            .into(),
        params: vec![
            ParamDoc::required("path", "string", "The recording file (usually \"${input}\")."),
            ParamDoc::optional(
                "format",
                "\"auto\" | \"parquet\" | \"csv\"",
                "\"auto\"",
                "File format; auto goes by the extension (.parquet/.parq/.pq, .csv/.txt), else by content.",
            ),
            ParamDoc::optional(
                "rename",
                "{ file_column = \"name\" }",
                "{}",
                "Renames file columns to the names the pipeline uses, e.g. { GyroX = \"gyro_x\" }.",
            ),
            ParamDoc::optional(
                "sample_rate_hz",
                "float",
                "file metadata `sample_rate_hz`, else estimated",
                "Sample rate override. Without it and without file metadata, the rate is estimated from the \
                 median time step of the first rows (with a warning).",
            )
            .unit("Hz"),
            ParamDoc::optional(
                "units",
                "{ column = \"unit\" }",
                "{}",
                "Units of columns (names after rename), for CSV or to fix a file. Recording-format v1 columns \
                 without a unit get their v1 unit, with a warning. The time column must be in s.",
            ),
            ParamDoc::optional(
                "metadata",
                "{ key = \"value\" }",
                "{}",
                "File metadata (pulse_weight_arcsec, mode, latitude_deg, description, ...), merged over the \
                 file's own.",
            ),
            ParamDoc::optional("time", "string", "\"time\"", "Name of the time column (after rename), in s."),
            ParamDoc::optional(
                "on_gap",
                "\"warn\" | \"error\"",
                "\"warn\"",
                "A gap (a step longer than 1.5 sample periods) is a warning giving the count, the samples \
                 lost and the first positions, or an error at the first gap.",
            ),
            ParamDoc::optional(
                "columns",
                "[string]",
                "all columns",
                "Columns to keep (names after rename; the time column is always kept). Whatever is kept, \
                 only the columns downstream stages use are decoded.",
            ),
        ],
        inputs: vec![],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "The recording: renamed columns with units, the sample rate and the file metadata in the schema.",
        )],
        example: "[stages.raw]\ntype = \"read\"\nparams = { path = \"${input}\", rename = { GyroX = \"gyro_x\" }, \
                  metadata = { pulse_weight_arcsec = \"1.2\" } }\n"
            .into(),
    }
}

/// Schema metadata key set when a schema was assumed (validation without an input file): its
/// file metadata is unknown rather than missing.
pub const ASSUMED_SCHEMA_KEY: &str = "sagnac_assumed_schema";

pub fn factory() -> impl StageFactory {
    TypedFactory::new(doc(), |params: ReadParams, ctx: &CreateCtx| {
        ReadStage::new(params, ctx).map(|s| Box::new(s) as Box<dyn Stage>)
    })
}

impl ReadStage {
    pub fn new(params: ReadParams, ctx: &CreateCtx) -> Result<Self, Vec<ParamError>> {
        let mut errors = Vec::new();
        if params.path.trim().is_empty() {
            errors.push(ParamError::new("path", "the path is empty"));
        }
        if let Some(r) = params.sample_rate_hz
            && !(r.is_finite() && r > 0.0)
        {
            errors.push(ParamError::new(
                "sample_rate_hz",
                format!("must be a positive number of Hz, got {r}"),
            ));
        }
        if let Some(v) = params.metadata.get(SAMPLE_RATE_KEY)
            && parse_rate(&v.text()).is_none()
        {
            errors.push(ParamError::new(
                format!("metadata.{SAMPLE_RATE_KEY}"),
                format!("`{}` is not a positive number of Hz", v.text()),
            ));
        }
        if params.time.is_empty() {
            errors.push(ParamError::new("time", "the time column name is empty"));
        }
        let mut targets: BTreeMap<&str, &str> = BTreeMap::new();
        for (from, to) in &params.rename {
            if to.is_empty() {
                errors.push(ParamError::new(
                    format!("rename.{from}"),
                    "the new name is empty",
                ));
            } else if let Some(other) = targets.insert(to, from) {
                errors.push(ParamError::new(
                    format!("rename.{from}"),
                    format!("`{other}` and `{from}` are both renamed to `{to}`"),
                ));
            }
        }
        if let Some(cols) = &params.columns {
            let mut seen = BTreeSet::new();
            for (i, c) in cols.iter().enumerate() {
                if !seen.insert(c) {
                    errors.push(ParamError::new(
                        format!("columns[{i}]"),
                        format!("`{c}` is listed twice"),
                    ));
                }
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        let offline_default = ctx.offline && is_unset(&params.path);
        let path = PathBuf::from(&params.path);
        let input = InputFile::new(&path).map_err(|e| vec![ParamError::new("path", e)])?;
        Ok(Self {
            params,
            path,
            input,
            offline_default,
        })
    }

    fn kind(&self) -> Result<Kind, PlanError> {
        match self.params.format {
            ReadFormat::Parquet => return Ok(Kind::Parquet),
            ReadFormat::Csv => return Ok(Kind::Csv),
            ReadFormat::Auto => {}
        }
        match extension(&self.path).as_deref() {
            Some("parquet" | "parq" | "pq") => return Ok(Kind::Parquet),
            Some("csv" | "txt") => return Ok(Kind::Csv),
            _ => {}
        }
        if self.input.starts_with_parquet_magic() {
            Ok(Kind::Parquet)
        } else {
            Err(PlanError::invalid(format!(
                "cannot tell the format of {} from its name or content; set format = \"parquet\" or \"csv\"",
                show(&self.path)
            ))
            .at_param(Some("format")))
        }
    }

    /// The file's bytes from the start (CSV).
    fn stream(&self) -> Result<Box<dyn Read + Send>, PlanError> {
        self.input.stream().map_err(|e| self.cannot_open(&e))
    }

    fn cannot_open(&self, e: &str) -> PlanError {
        // A store's message already names the URL.
        let message = if e.contains(&show(&self.path)) {
            format!("cannot open {e}")
        } else {
            format!("cannot open {}: {e}", show(&self.path))
        };
        PlanError::invalid(message).at_param(Some("path"))
    }

    /// The byte source of the file's pages with the column chunks of `roots` fetched (for a
    /// remote file, in one concurrent batch; already held ones are not fetched again).
    fn demanded_chunks(
        &self,
        md: &ArrowReaderMetadata,
        roots: &[usize],
    ) -> Result<Chunks, StageError> {
        self.input
            .chunks()
            .and_then(|c| c.prefetch(md, roots, None).map(|()| c))
            .map_err(|e| StageError::io(show(&self.path), e))
    }

    /// A reader of the file's Parquet pages of its own.
    fn chunk_reader(&self) -> Result<ChunkSource, PlanError> {
        self.input
            .chunks()
            .and_then(|c| c.reader().map_err(|e| e.to_string()))
            .map_err(|e| self.cannot_open(&e))
    }

    /// Reads the file's schema (and, when needed, the first time steps) and maps it to the output.
    fn resolve(&self) -> Result<Source, PlanError> {
        let kind = self.kind()?;
        let (file_schema, parquet) = match kind {
            Kind::Parquet => {
                let reader = self.chunk_reader()?;
                let md =
                    ArrowReaderMetadata::load(&reader, ArrowReaderOptions::new()).map_err(|e| {
                        PlanError::invalid(format!(
                            "{} is not a readable Parquet file: {e}",
                            show(&self.path)
                        ))
                        .at_param(Some("path"))
                    })?;
                (md.schema().clone(), Some(md))
            }
            Kind::Csv => (self.csv_schema(self.stream()?)?, None),
        };
        let p = &self.params;
        let mut warnings = Vec::new();

        // Rename.
        let file_names: Vec<String> = file_schema
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect();
        let mut names = file_names.clone();
        for (from, to) in &p.rename {
            let Some(i) = file_names.iter().position(|n| n == from) else {
                return Err(PlanError::invalid(format!(
                    "{} has no column `{from}` to rename (columns: {})",
                    show(&self.path),
                    file_names.join(", ")
                ))
                .at_param(Some(&format!("rename.{from}"))));
            };
            names[i].clone_from(to);
        }
        for (from, to) in &p.rename {
            if names.iter().filter(|n| *n == to).count() > 1 {
                return Err(PlanError::invalid(format!(
                    "renaming `{from}` to `{to}` gives two columns named `{to}` in {}",
                    show(&self.path)
                ))
                .at_param(Some(&format!("rename.{from}"))));
            }
        }
        let Some(time_file) = names.iter().position(|n| *n == p.time) else {
            return Err(PlanError::invalid(format!(
                "{} has no time column `{}` (columns: {}); set `time` or `rename`",
                show(&self.path),
                p.time,
                names.join(", ")
            ))
            .at_param(Some("time")));
        };
        let time_type = file_schema.field(time_file).data_type();
        if !(NUMERIC.contains(time_type) || (kind == Kind::Csv && *time_type == DataType::Null)) {
            return Err(PlanError::WrongType {
                column: p.time.clone(),
                found: time_type.to_string(),
                expected: "a number of seconds".into(),
            }
            .at_param(Some("time")));
        }

        // CSV: the time column is parsed as f64; columns without values in the inferred rows as text.
        let file_schema = if kind == Kind::Csv {
            csv_read_schema(&file_schema, time_file)
        } else {
            file_schema
        };

        // Selection.
        let mut keep: Vec<bool> = vec![p.columns.is_none(); names.len()];
        keep[time_file] = true;
        if let Some(cols) = &p.columns {
            for (i, c) in cols.iter().enumerate() {
                let Some(j) = names.iter().position(|n| n == c) else {
                    return Err(PlanError::MissingColumn {
                        column: c.clone(),
                        available: names.clone(),
                    }
                    .at_param(Some(&format!("columns[{i}]"))));
                };
                keep[j] = true;
            }
        }
        for (col, unit) in &p.units {
            if !names.contains(col) {
                return Err(PlanError::MissingColumn {
                    column: col.clone(),
                    available: names.clone(),
                }
                .at_param(Some(&format!("units.{col}"))));
            }
            if *col == p.time && unit != "s" {
                return Err(PlanError::invalid(format!(
                    "the time column `{col}` must be in s, not `{unit}`"
                ))
                .at_param(Some(&format!("units.{col}"))));
            }
        }

        // Fields with units.
        let mut fields = Vec::new();
        let mut file_index = Vec::new();
        let mut assumed = Vec::new();
        let mut time = 0;
        for (j, f) in file_schema.fields().iter().enumerate() {
            if !keep[j] {
                continue;
            }
            let name = &names[j];
            let mut md = f.metadata().clone();
            if let Some(u) = p.units.get(name) {
                md.insert(UNIT_KEY.to_owned(), u.clone());
            } else if !md.contains_key(UNIT_KEY)
                && let Some(u) = v1_unit(name)
            {
                md.insert(UNIT_KEY.to_owned(), u.to_owned());
                assumed.push(format!("{name} [{u}]"));
            }
            let is_time = j == time_file;
            if is_time {
                time = fields.len();
                if let Some(u) = md.get(UNIT_KEY)
                    && u != "s"
                {
                    return Err(PlanError::invalid(format!(
                        "the time column `{name}` of {} is in `{u}`; sagnac needs seconds (convert the file, or \
                         set units = {{ {name} = \"s\" }} if the file's unit is wrong)",
                        show(&self.path)
                    ))
                    .at_param(Some("time")));
                }
                if !md.contains_key(UNIT_KEY) {
                    md.insert(UNIT_KEY, "s");
                }
            }
            let dt = if is_time {
                DataType::Float64
            } else {
                f.data_type().clone()
            };
            fields.push(Field::new(name, dt, false).with_metadata(md));
            file_index.push(j);
        }
        if !assumed.is_empty() {
            warnings.push(format!(
                "{} gives no unit for {}; assumed the recording-format v1 units (set `units` to change)",
                show(&self.path),
                assumed.join(", ")
            ));
        }

        // Metadata and sample rate.
        let mut metadata: HashMap<String, String> = file_schema.metadata().into();
        for (k, v) in &p.metadata {
            metadata.insert(k.clone(), v.text());
        }
        let (rate, rate_from) = if let Some(r) = p.sample_rate_hz {
            (r, RateFrom::Param)
        } else if let Some(text) = metadata.get(SAMPLE_RATE_KEY) {
            let r = parse_rate(text).ok_or_else(|| {
                PlanError::invalid(format!(
                    "{} has metadata {SAMPLE_RATE_KEY} = `{text}`, not a positive number; set `sample_rate_hz`",
                    show(&self.path)
                ))
                .at_param(Some("sample_rate_hz"))
            })?;
            (r, RateFrom::Metadata)
        } else {
            let t = self.time_probe(kind, &file_schema, parquet.as_ref(), time_file)?;
            let step = median_step(&t).ok_or_else(|| {
                PlanError::invalid(format!(
                    "cannot estimate the sample rate of {}: its first {} time values give no positive median \
                     step; set `sample_rate_hz`",
                    show(&self.path),
                    t.len()
                ))
                .at_param(Some("sample_rate_hz"))
            })?;
            let r = round_rate(1.0 / step);
            warnings.push(format!(
                "{} has no {SAMPLE_RATE_KEY} metadata; estimated {} Hz from the median time step of its first {} \
                 rows (set `sample_rate_hz` to be sure)",
                show(&self.path),
                format_rate(r),
                t.len()
            ));
            (r, RateFrom::Estimated)
        };
        metadata.insert(SAMPLE_RATE_KEY.to_owned(), format_rate(rate));

        Ok(Source {
            kind,
            file_schema,
            file_index,
            schema: Arc::new(Schema::new_with_metadata(fields, metadata)),
            time,
            rate,
            rate_from,
            parquet,
            warnings,
        })
    }

    fn csv_schema(&self, file: impl Read) -> Result<SchemaRef, PlanError> {
        let (schema, _) = CsvFormat::default()
            .with_header(true)
            .infer_schema(BufReader::new(file), Some(CSV_INFER_ROWS))
            .map_err(|e| {
                PlanError::invalid(format!("cannot read {} as CSV: {e}", show(&self.path)))
                    .at_param(Some("path"))
            })?;
        Ok(Arc::new(schema))
    }

    /// The first time values of the file, as f64.
    fn time_probe(
        &self,
        kind: Kind,
        file_schema: &SchemaRef,
        parquet: Option<&ArrowReaderMetadata>,
        time_file: usize,
    ) -> Result<Vec<f64>, PlanError> {
        let err = |e: &dyn std::fmt::Display| {
            PlanError::invalid(format!(
                "cannot read the time column of {}: {e}",
                show(&self.path)
            ))
            .at_param(Some("path"))
        };
        let batches: Vec<RecordBatch> = match (kind, parquet) {
            (Kind::Parquet, Some(md)) => {
                // A remote file's first time chunk in one request (the run reads it again,
                // from memory); the probe would otherwise fetch it page by page.
                if md.metadata().num_row_groups() > 0 {
                    self.input
                        .chunks()
                        .and_then(|c| c.prefetch(md, &[time_file], Some(&[0])))
                        .map_err(|e| err(&e))?;
                }
                let mask = ProjectionMask::roots(md.parquet_schema(), [time_file]);
                ParquetRecordBatchReaderBuilder::new_with_metadata(self.chunk_reader()?, md.clone())
                    .with_projection(mask)
                    .with_batch_size(RATE_PROBE_ROWS + 1)
                    .with_limit(RATE_PROBE_ROWS + 1)
                    .build()
                    .map_err(|e| err(&e))?
                    .collect::<Result<_, _>>()
                    .map_err(|e| err(&e))?
            }
            _ => {
                let mut reader = arrow::csv::ReaderBuilder::new(file_schema.clone())
                    .with_header(true)
                    .with_batch_size(RATE_PROBE_ROWS + 1)
                    .with_projection(vec![time_file])
                    .build(self.stream()?)
                    .map_err(|e| err(&e))?;
                reader
                    .next()
                    .transpose()
                    .map_err(|e| err(&e))?
                    .into_iter()
                    .collect()
            }
        };
        let mut out = Vec::new();
        for b in &batches {
            let c = cast(b.column(0), &DataType::Float64).map_err(|e| err(&e))?;
            out.extend(
                c.as_primitive::<Float64Type>()
                    .iter()
                    .map(|v| v.unwrap_or(f64::NAN)),
            );
        }
        out.truncate(RATE_PROBE_ROWS + 1);
        Ok(out)
    }

    /// The recording-format v1 schema, for validation without an input file.
    fn default_plan(&self) -> StagePlan {
        let p = &self.params;
        let mut fields = Vec::new();
        for (name, dt, unit) in V1_COLUMNS {
            let is_time = *name == "time";
            let name = if is_time { p.time.as_str() } else { name };
            if let Some(cols) = &p.columns
                && !is_time
                && !cols.iter().any(|c| c == name)
            {
                continue;
            }
            let unit = p.units.get(name).map_or(*unit, String::as_str);
            fields.push(
                Field::new(name, dt.clone(), false)
                    .with_metadata(HashMap::from([(UNIT_KEY.to_owned(), unit.to_owned())])),
            );
        }
        let mut metadata: HashMap<String, String> = p
            .metadata
            .iter()
            .map(|(k, v)| (k.clone(), v.text()))
            .collect();
        let mut plan_warnings = vec![format!(
            "validation used the recording-format v1 default schema: `{}` is not set",
            p.path
        )];
        let rate = match (
            p.sample_rate_hz,
            metadata.get(SAMPLE_RATE_KEY).and_then(|t| parse_rate(t)),
        ) {
            (Some(r), _) | (None, Some(r)) => r,
            (None, None) => {
                plan_warnings.push(format!(
                    "validation assumed a sample rate of {OFFLINE_RATE_HZ} Hz"
                ));
                OFFLINE_RATE_HZ
            }
        };
        metadata.insert(SAMPLE_RATE_KEY.to_owned(), format_rate(rate));
        // Tells later stages that file metadata (pulse weights, ...) is unknown, not absent.
        metadata.insert(
            ASSUMED_SCHEMA_KEY.to_owned(),
            "recording-format-v1".to_owned(),
        );
        let mut plan = StagePlan::new(vec![Arc::new(Schema::new_with_metadata(fields, metadata))]);
        plan.warnings = plan_warnings;
        plan
    }

    fn decode_parquet(
        &self,
        src: &Source,
        decode: &[usize],
        batch_rows: usize,
    ) -> Result<Vec<RecordBatch>, StageError> {
        let md = src
            .parquet
            .as_ref()
            .ok_or_else(|| StageError::Internal("parquet metadata missing".into()))?;
        let roots: Vec<usize> = decode.iter().map(|&k| src.file_index[k]).collect();
        let chunks = self.demanded_chunks(md, &roots)?;
        let mask = ProjectionMask::roots(md.parquet_schema(), roots);
        let groups = md.metadata().num_row_groups();
        let per_group: Vec<Vec<RecordBatch>> = (0..groups)
            .into_par_iter()
            .map(|g| -> Result<Vec<RecordBatch>, StageError> {
                // Each row group has its own reader: clones of one file handle share a cursor.
                let file = chunks
                    .reader()
                    .map_err(|e| StageError::io(show(&self.path), e))?;
                ParquetRecordBatchReaderBuilder::new_with_metadata(file, md.clone())
                    .with_projection(mask.clone())
                    .with_row_groups(vec![g])
                    .with_batch_size(batch_rows)
                    .build()
                    .and_then(|r| r.collect::<Result<Vec<_>, _>>().map_err(Into::into))
                    .map_err(|e| StageError::io(show(&self.path), format!("row group {g}: {e}")))
            })
            .collect::<Result<_, _>>()?;
        Ok(per_group.into_iter().flatten().collect())
    }

    /// The decoded columns (by output index) each in one buffer, when every one of them holds
    /// fixed-width values of its output type and none has a missing value; `None` otherwise
    /// (the batch-by-batch reader then converts them, or reports the missing values).
    fn decode_parquet_whole(
        &self,
        src: &Source,
        decode: &[usize],
        batch_rows: usize,
    ) -> Result<Option<Vec<Vec<ArrayRef>>>, StageError> {
        let md = src
            .parquet
            .as_ref()
            .ok_or_else(|| StageError::Internal("parquet metadata missing".into()))?;
        let types: Vec<DataType> = decode
            .iter()
            .map(|&k| src.schema.field(k).data_type().clone())
            .collect();
        let eligible = decode.iter().zip(&types).all(|(&k, t)| {
            src.file_schema.field(src.file_index[k]).data_type() == t && fixed_width(t).is_some()
        });
        if !eligible {
            return Ok(None);
        }
        let roots: Vec<usize> = decode.iter().map(|&k| src.file_index[k]).collect();
        let chunks = self.demanded_chunks(md, &roots)?;
        match decode_whole_columns(&chunks, md, &roots, &types, batch_rows) {
            Ok(columns) => {
                let mut chunks: Vec<Vec<ArrayRef>> = vec![Vec::new(); src.schema.fields().len()];
                for (&k, c) in decode.iter().zip(columns) {
                    chunks[k].push(c);
                }
                Ok(Some(chunks))
            }
            Err(WholeColumnsError::Nulls) => Ok(None),
            Err(WholeColumnsError::Read(e)) => Err(StageError::io(show(&self.path), e)),
        }
    }

    fn decode_csv(
        &self,
        src: &Source,
        decode: &[usize],
        batch_rows: usize,
    ) -> Result<Vec<RecordBatch>, StageError> {
        let mut projection: Vec<usize> = decode.iter().map(|&k| src.file_index[k]).collect();
        projection.sort_unstable();
        let file = self
            .input
            .stream()
            .map_err(|e| StageError::io(show(&self.path), e))?;
        arrow::csv::ReaderBuilder::new(src.file_schema.clone())
            .with_header(true)
            .with_batch_size(batch_rows)
            .with_projection(projection)
            .build(file)
            .and_then(Iterator::collect)
            .map_err(|e| StageError::io(show(&self.path), e))
    }
}

impl Stage for ReadStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        if !inputs.is_empty() {
            return Err(PlanError::invalid("`read` takes no inputs"));
        }
        if self.offline_default {
            return Ok(self.default_plan());
        }
        let src = self.resolve()?;
        let mut plan = StagePlan::new(vec![src.schema]);
        plan.warnings = src.warnings;
        Ok(plan)
    }

    fn run(&self, _inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        if self.offline_default {
            return Err(StageError::data(format!(
                "the path `{}` is not set (pass an input file)",
                self.params.path
            )));
        }
        let src = self
            .resolve()
            .map_err(|e| StageError::io(show(&self.path), e))?;
        let batch_rows = ctx.batch_rows.max(1);
        let schema = src.schema.clone();
        let demanded = ctx.demanded_columns();
        let decode: Vec<usize> = (0..schema.fields().len())
            .filter(|&k| {
                k == src.time
                    || demanded
                        .as_ref()
                        .is_none_or(|d| d.contains(schema.field(k).name()))
            })
            .collect();
        // Decoded columns by output index, in chunks that line up across the columns.
        let whole = match src.kind {
            Kind::Parquet => self.decode_parquet_whole(&src, &decode, batch_rows)?,
            Kind::Csv => None,
        };
        let mut chunks = match whole {
            Some(chunks) => chunks,
            None => {
                let raw = match src.kind {
                    Kind::Parquet => self.decode_parquet(&src, &decode, batch_rows)?,
                    Kind::Csv => self.decode_csv(&src, &decode, batch_rows)?,
                };
                by_column(&src, &decode, &raw)?
            }
        };
        // Decoded: a remote file's fetched bytes can go.
        self.input.release();
        let rows: usize = chunks[src.time].iter().map(Array::len).sum();
        if rows == 0 {
            return Err(StageError::data(format!(
                "{}: the file has no data rows",
                show(&self.path)
            )));
        }
        let time = TimeIndex::new(&chunks[src.time], src.kind);
        self.check_time(&src, &time, ctx)?;
        self.check_values(&schema, &decode, &chunks, &time)?;
        drop(time);
        // Every later stage reads the time column whole: one buffer, sliced along the batches,
        // lets each of them borrow it (`Table::f64_column`) instead of joining a copy.
        if chunks[src.time].len() > 1 {
            let refs: Vec<&dyn Array> = chunks[src.time].iter().map(AsRef::as_ref).collect();
            let joined = concat(&refs)?;
            let mut offset = 0;
            for chunk in &mut chunks[src.time] {
                let len = chunk.len();
                *chunk = joined.slice(offset, len);
                offset += len;
            }
        }

        // Only the decoded columns go out: the engine lets a stage omit planned columns that
        // no consumer demanded, so nothing is allocated for them.
        let out_schema = Arc::new(schema.project(&decode)?);
        let mut batches = Vec::new();
        // Every decoded column has its chunks at the same rows as time's.
        // `i` picks the same piece of every decoded column, which an iterator over one
        // column's pieces cannot.
        #[allow(clippy::needless_range_loop)]
        for i in 0..chunks[src.time].len() {
            let columns = decode.iter().map(|&k| chunks[k][i].clone()).collect();
            let batch = RecordBatch::try_new(out_schema.clone(), columns)?;
            let n = batch.num_rows();
            let mut start = 0;
            while start < n {
                let len = batch_rows.min(n - start);
                batches.push(batch.slice(start, len));
                start += len;
            }
        }
        Ok(vec![Table::new(out_schema, batches)?])
    }
}

/// Decoded batches as columns by output index, batch by batch (zero-copy; converted where the
/// file's type is not the output's).
fn by_column(
    src: &Source,
    decode: &[usize],
    raw: &[RecordBatch],
) -> Result<Vec<Vec<ArrayRef>>, StageError> {
    let file_names: Vec<&String> = src.file_schema.fields().iter().map(|f| f.name()).collect();
    let mut chunks: Vec<Vec<ArrayRef>> = vec![Vec::new(); src.schema.fields().len()];
    for b in raw {
        for &k in decode {
            let name = file_names[src.file_index[k]];
            let col = b
                .column_by_name(name)
                .ok_or_else(|| StageError::Internal(format!("decoded batch lacks `{name}`")))?;
            let col = if col.data_type() == src.schema.field(k).data_type() {
                col.clone()
            } else {
                cast(col, src.schema.field(k).data_type())?
            };
            chunks[k].push(col);
        }
    }
    Ok(chunks)
}

/// The time column as chunks of f64 with row offsets, for checks and messages.
struct TimeIndex<'a> {
    chunks: Vec<&'a [f64]>,
    nulls: Vec<Option<&'a arrow::buffer::NullBuffer>>,
    starts: Vec<usize>,
    csv: bool,
}

impl<'a> TimeIndex<'a> {
    fn new(columns: &'a [ArrayRef], kind: Kind) -> Self {
        let mut chunks = Vec::new();
        let mut nulls = Vec::new();
        let mut starts = Vec::new();
        let mut start = 0;
        for c in columns {
            let a = c.as_primitive::<Float64Type>();
            chunks.push(a.values().as_ref());
            nulls.push(a.nulls());
            starts.push(start);
            start += a.len();
        }
        Self {
            chunks,
            nulls,
            starts,
            csv: kind == Kind::Csv,
        }
    }

    fn at(&self, row: usize) -> Option<f64> {
        let i = self.starts.partition_point(|&s| s <= row).checked_sub(1)?;
        let local = row - self.starts[i];
        if self.nulls[i].is_some_and(|n| n.is_null(local)) {
            return None;
        }
        self.chunks[i].get(local).copied()
    }

    /// `row 12 (t = 0.06 s)`, with the CSV line when the file is CSV.
    fn describe(&self, row: usize) -> String {
        let line = if self.csv {
            format!(", line {}", row + 2)
        } else {
            String::new()
        };
        match self.at(row) {
            Some(t) => format!("row {row} (t = {t} s{line})"),
            None => format!("row {row} (t missing{line})"),
        }
    }

    fn line(&self, row: usize) -> String {
        if self.csv {
            format!(" (line {})", row + 2)
        } else {
            String::new()
        }
    }
}

struct Gap {
    row: usize,
    from: f64,
    to: f64,
}

impl ReadStage {
    fn check_time(&self, src: &Source, time: &TimeIndex, ctx: &ExecCtx) -> Result<(), StageError> {
        let path = show(&self.path);
        let name = src.schema.field(src.time).name();
        let period = 1.0 / src.rate;
        let limit = GAP_FACTOR * period;
        let mut prev: Option<f64> = None;
        let mut gaps: Vec<Gap> = Vec::new();
        let mut gap_count = 0usize;
        let mut lost = 0f64;
        let mut probe = Vec::with_capacity(RATE_PROBE_ROWS + 1);
        for (ci, chunk) in time.chunks.iter().enumerate() {
            let base = time.starts[ci];
            if let Some(nulls) = time.nulls[ci]
                && let Some(local) = (0..chunk.len()).find(|&i| nulls.is_null(i))
            {
                let row = base + local;
                return Err(StageError::data(format!(
                    "{path}: `{name}` is missing at row {row}{}",
                    time.line(row)
                )));
            }
            for (local, &t) in chunk.iter().enumerate() {
                let row = base + local;
                if !t.is_finite() {
                    return Err(StageError::data(format!(
                        "{path}: `{name}` is {t} at row {row}{}{}",
                        time.line(row),
                        prev.map(|p| format!(", after t = {p} s"))
                            .unwrap_or_default()
                    )));
                }
                if let Some(p) = prev {
                    let step = t - p;
                    if step <= 0.0 {
                        return Err(StageError::data(format!(
                            "{path}: `{name}` does not increase at row {row}{}: t = {t} s after t = {p} s",
                            time.line(row)
                        )));
                    }
                    if probe.len() < RATE_PROBE_ROWS + 1 {
                        probe.push(t);
                    }
                    if step > limit {
                        if self.params.on_gap == OnGap::Error {
                            return Err(StageError::data(format!(
                                "{path}: gap in `{name}` at row {row}{}: t jumps from {p} s to {t} s ({step} s, \
                                 about {} samples lost at {} Hz); on_gap = \"warn\" reads on",
                                time.line(row),
                                ((step / period).round() - 1.0).max(1.0),
                                format_rate(src.rate)
                            )));
                        }
                        gap_count += 1;
                        lost += ((step / period).round() - 1.0).max(1.0);
                        if gaps.len() < GAPS_SHOWN {
                            gaps.push(Gap {
                                row,
                                from: p,
                                to: t,
                            });
                        }
                    }
                } else {
                    probe.push(t);
                }
                prev = Some(t);
            }
        }
        if gap_count > 0 {
            let shown: Vec<String> = gaps
                .iter()
                .map(|g| {
                    format!(
                        "row {}{}: {} s -> {} s",
                        g.row,
                        time.line(g.row),
                        g.from,
                        g.to
                    )
                })
                .collect();
            ctx.warn(format!(
                "{path}: {gap_count} gap{} in `{name}`, about {lost} samples lost at {} Hz; {}{}: {}",
                if gap_count == 1 { "" } else { "s" },
                format_rate(src.rate),
                if gap_count > GAPS_SHOWN { "first " } else { "" },
                if gap_count > GAPS_SHOWN { GAPS_SHOWN } else { gap_count },
                shown.join("; ")
            ));
        }
        if src.rate_from != RateFrom::Estimated
            && let Some(step) = median_step(&probe)
            && (step * src.rate - 1.0).abs() > 0.01
        {
            ctx.warn(format!(
                "{path}: the median time step {step} s ({} Hz) does not match the sample rate {} Hz from {}",
                format_rate(round_rate(1.0 / step)),
                format_rate(src.rate),
                if src.rate_from == RateFrom::Param { "`sample_rate_hz`" } else { "the file metadata" }
            ));
        }
        Ok(())
    }

    /// Non-finite or missing values in decoded numeric columns are errors (never bridged).
    fn check_values(
        &self,
        schema: &Schema,
        decode: &[usize],
        chunks: &[Vec<ArrayRef>],
        time: &TimeIndex,
    ) -> Result<(), StageError> {
        let first_bad: Vec<(usize, usize, String)> = decode
            .par_iter()
            .filter_map(|&k| {
                let field = schema.field(k);
                let numeric = field.data_type().is_numeric();
                let mut base = 0;
                for c in &chunks[k] {
                    let bad = if numeric && c.null_count() > 0 {
                        (0..c.len())
                            .find(|&i| c.is_null(i))
                            .map(|i| (i, "missing".to_owned()))
                    } else {
                        first_non_finite(c.as_ref())
                    };
                    if let Some((i, what)) = bad {
                        return Some((base + i, k, what));
                    }
                    base += c.len();
                }
                None
            })
            .collect();
        match first_bad.into_iter().min_by_key(|(row, k, _)| (*row, *k)) {
            None => Ok(()),
            Some((row, k, what)) => Err(StageError::data(format!(
                "{}: `{}` is {what} at {}; a reader does not bridge bad values (fix or cut the file)",
                show(&self.path),
                schema.field(k).name(),
                time.describe(row)
            ))),
        }
    }
}

fn first_non_finite(c: &dyn Array) -> Option<(usize, String)> {
    match c.data_type() {
        DataType::Float64 => {
            let a = c.as_primitive::<Float64Type>();
            a.values()
                .iter()
                .enumerate()
                .find(|(i, v)| !v.is_finite() && a.is_valid(*i))
                .map(|(i, v)| (i, v.to_string()))
        }
        DataType::Float32 => {
            let a = c.as_primitive::<Float32Type>();
            a.values()
                .iter()
                .enumerate()
                .find(|(i, v)| !v.is_finite() && a.is_valid(*i))
                .map(|(i, v)| (i, v.to_string()))
        }
        _ => None,
    }
}

fn parse_rate(text: &str) -> Option<f64> {
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|r| r.is_finite() && *r > 0.0)
}

/// Median of the positive-or-not steps of `t`; `None` when it is not a positive finite number.
fn median_step(t: &[f64]) -> Option<f64> {
    let mut steps: Vec<f64> = t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|s| s.is_finite())
        .collect();
    if steps.is_empty() {
        return None;
    }
    let mid = steps.len() / 2;
    let (_, m, _) = steps.select_nth_unstable_by(mid, f64::total_cmp);
    let m = *m;
    (m.is_finite() && m > 0.0).then_some(m)
}

/// A rate estimated from time steps, rounded to 6 significant digits (1/0.005 is 200, not
/// 199.99999999999997).
fn round_rate(r: f64) -> f64 {
    let digits = 6 - r.abs().log10().floor() as i32 - 1;
    let scale = 10f64.powi(digits);
    (r * scale).round() / scale
}

fn csv_read_schema(schema: &SchemaRef, time_file: usize) -> SchemaRef {
    let fields: Vec<Field> = schema
        .fields()
        .iter()
        .enumerate()
        .map(|(j, f)| {
            let f = f.as_ref().clone();
            if j == time_file {
                f.with_data_type(DataType::Float64)
            } else if *f.data_type() == DataType::Null {
                f.with_data_type(DataType::Utf8)
            } else {
                f
            }
        })
        .collect();
    Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
}

#[cfg(test)]
mod tests {
    use std::fmt::Write as _;
    use std::sync::Arc;

    use arrow::array::{AsArray, Float64Array};
    use arrow::datatypes::Int64Type;
    use sagnac_engine::schema::{sample_rate, unit_of};

    use super::super::testutil::{lit, plan, recording, replace, result, run, write_parquet};

    fn read_stage(path: &std::path::Path, extra: &str) -> String {
        format!(
            "[stages.raw]\ntype = \"read\"\nparams = {{ path = {}{extra} }}\n",
            lit(path)
        )
    }

    fn f64s(t: &sagnac_engine::Table, c: &str) -> Vec<f64> {
        t.f64_values(c).unwrap()
    }

    #[test]
    fn parquet_round_trip_keeps_schema_units_rate_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.parquet");
        let rec = recording(40, 200.0);
        write_parquet(&path, &rec, None);
        let out = run(dir.path(), &read_stage(&path, ""), &[]).unwrap();
        let t = result(&out, "raw");
        let s = t.schema();
        let names: Vec<&str> = s.fields().iter().map(|f| f.name().as_str()).collect();
        assert_eq!(names, ["time", "gyro_x", "gyro_y", "gyro_z", "inner_angle"]);
        assert_eq!(unit_of(s.field_with_name("gyro_x").unwrap()), Some("pulse"));
        assert_eq!(unit_of(s.field_with_name("time").unwrap()), Some("s"));
        assert_eq!(sample_rate(s), Some(200.0));
        assert_eq!(
            s.metadata().get("pulse_weight_arcsec").map(String::as_str),
            Some("1.1,1.2,1.3")
        );
        assert_eq!(
            s.metadata().get("mode").map(String::as_str),
            Some("rate_biased")
        );
        assert_eq!(t.num_rows(), 40);
        assert!(
            t.batches().iter().all(|b| b.num_rows() <= 16),
            "batches of at most batch_rows"
        );
        assert_eq!(
            f64s(&t, "gyro_y"),
            (0..40).map(|i| f64::from(200 + 2 * i)).collect::<Vec<_>>()
        );
        assert_eq!(f64s(&t, "time")[39], 39.0 / 200.0);
        assert!(out.warnings.is_empty(), "{:?}", out.warnings);
    }

    #[test]
    fn an_object_in_a_store_reads_as_the_file_on_disk_fetching_only_demanded_chunks() {
        use sagnac_engine::store::{ObjectUrl, bucket, register_store, traffic};

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.parquet");
        write_parquet(&path, &recording(50_000, 200.0), Some(8_000));
        let bytes = std::fs::read(&path).unwrap();
        let url = ObjectUrl::parse("s3://read-stage-test/runs/rec.parquet").unwrap();
        register_store(&url, Arc::new(object_store::memory::InMemory::new()));
        bucket(&url)
            .unwrap()
            .put(&url.key, bytes.clone().into())
            .unwrap();
        let probe = |source: &str| {
            format!(
                "[stages.raw]\ntype = \"read\"\nparams = {{ path = {source:?} }}\n\
                 [stages.p]\ntype = \"probe\"\ninputs = [\"raw\"]\nparams = {{ columns = [\"gyro_y\"] }}\n"
            )
        };
        let local = run(dir.path(), &probe(&path.display().to_string()), &[]).unwrap();
        let before = traffic();
        let remote = run(dir.path(), &probe(&url.to_string()), &[]).unwrap();
        let fetched = traffic().bytes_fetched - before.bytes_fetched;
        assert_eq!(
            result(&remote, "p").batches(),
            result(&local, "p").batches()
        );
        assert_eq!(remote.warnings, local.warnings);

        // The footer's request (the last 64 KiB) plus the chunks of time and gyro_y, each
        // once, although planning and running both open the file.
        let md = parquet::arrow::arrow_reader::ArrowReaderMetadata::load(
            &std::fs::File::open(&path).unwrap(),
            parquet::arrow::arrow_reader::ArrowReaderOptions::new(),
        )
        .unwrap();
        assert_eq!(md.metadata().num_row_groups(), 7);
        let demanded: u64 = super::super::input_file::chunk_ranges(&md, &[0, 2], None)
            .iter()
            .map(|r| r.end - r.start)
            .sum();
        let footer = 65_536.min(bytes.len() as u64);
        assert!(fetched >= demanded, "{fetched} < {demanded}");
        assert!(
            fetched <= demanded + footer,
            "fetched {fetched} of {} bytes; demanded {demanded}",
            bytes.len()
        );
        assert!((fetched as f64) < 0.6 * bytes.len() as f64);
    }

    #[test]
    fn only_demanded_columns_are_decoded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.parquet");
        write_parquet(&path, &recording(30, 100.0), None);
        let stages = format!(
            "{}[stages.p]\ntype = \"probe\"\ninputs = [\"raw\"]\nparams = {{ columns = [\"gyro_y\"] }}\n",
            read_stage(&path, "")
        );
        let out = run(dir.path(), &stages, &[]).unwrap();
        let t = result(&out, "p");
        // Only the demanded column is in the output.
        assert_eq!(t.schema().fields().len(), 1);
        assert_eq!(
            f64s(&t, "gyro_y"),
            (0..30).map(|i| f64::from(200 + 2 * i)).collect::<Vec<_>>()
        );
        // The stage itself, asked for one column, decodes only that one and time.
        let params = sagnac_engine::StageParams::from_table(
            format!("path = {:?}", path.display().to_string())
                .parse()
                .unwrap(),
        );
        let stage = sagnac_engine::StageFactory::create(
            &super::factory(),
            &params,
            &sagnac_engine::CreateCtx::default(),
        )
        .unwrap();
        let planned = stage.plan(&[]).unwrap();
        assert!(planned.outputs[0].fields().len() > 2);
        let sinks = sagnac_engine::stage::CtxSinks::default();
        let demand = vec![Some(std::collections::BTreeSet::from(
            ["gyro_y".to_owned()],
        ))];
        let ctx = sagnac_engine::ExecCtx::new("raw", 1024, demand, &[], &sinks);
        let raw = stage.run(&[], &ctx).unwrap().remove(0);
        let names: Vec<&str> = raw
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        assert_eq!(
            names,
            ["time", "gyro_y"],
            "read decoded only time and the demanded column"
        );
    }

    #[test]
    fn row_groups_are_decoded_in_order_and_rechunked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.parquet");
        write_parquet(&path, &recording(95, 50.0), Some(10));
        let md = parquet::file::reader::FileReader::metadata(
            &parquet::file::reader::SerializedFileReader::new(std::fs::File::open(&path).unwrap())
                .unwrap(),
        )
        .num_row_groups();
        assert_eq!(md, 10);
        let out = run(dir.path(), &read_stage(&path, ""), &[]).unwrap();
        let t = result(&out, "raw");
        assert_eq!(t.num_rows(), 95);
        assert!(t.batches().iter().all(|b| b.num_rows() <= 16));
        assert_eq!(
            f64s(&t, "gyro_x"),
            (0..95).map(|i| f64::from(100 + i)).collect::<Vec<_>>()
        );
        let gx = t.column("gyro_x").unwrap();
        assert_eq!(gx.as_primitive::<Int64Type>().value(94), 194);
        // Each column is decoded into one buffer across the row groups, so that later stages
        // read it whole without a copy.
        assert!(t.f64_column("inner_angle").unwrap().is_borrowed());
        assert!(t.f64_column("time").unwrap().is_borrowed());
    }

    #[test]
    fn rename_columns_and_selection() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lab.parquet");
        let rec = recording(20, 100.0);
        let mut fields: Vec<_> = rec
            .schema()
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        fields[0] = fields[0].clone().with_name("Zeit");
        fields[1] = fields[1].clone().with_name("GyroX");
        let schema =
            arrow::datatypes::Schema::new_with_metadata(fields, rec.schema().metadata().clone());
        let rec =
            arrow::array::RecordBatch::try_new(Arc::new(schema), rec.columns().to_vec()).unwrap();
        write_parquet(&path, &rec, None);
        let extra =
            ", rename = { GyroX = \"gyro_x\", Zeit = \"t\" }, time = \"t\", columns = [\"gyro_x\"]";
        let out = run(dir.path(), &read_stage(&path, extra), &[]).unwrap();
        let t = result(&out, "raw");
        let names: Vec<&str> = t
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        assert_eq!(names, ["t", "gyro_x"]);
        assert_eq!(unit_of(t.schema().field(1)), Some("pulse"));
        assert_eq!(f64s(&t, "gyro_x")[3], 103.0);

        let e = plan(
            dir.path(),
            &read_stage(&path, ", rename = { GyroQ = \"gyro_q\" }"),
            false,
        )
        .unwrap_err();
        assert!(
            e.contains("no column `GyroQ`") && e.contains("lab.parquet"),
            "{e}"
        );
        let e = plan(dir.path(), &read_stage(&path, ""), false).unwrap_err();
        assert!(
            e.contains("no time column `time`") && e.contains("Zeit"),
            "{e}"
        );
        let e = plan(
            dir.path(),
            &read_stage(&path, ", time = \"Zeit\", columns = [\"nope\"]"),
            false,
        )
        .unwrap_err();
        assert!(e.contains("missing column `nope`"), "{e}");
    }

    #[test]
    fn csv_with_units_and_metadata_params() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        let mut text = String::from("time,gyro_x,rate_table,note\n");
        for i in 0..12 {
            writeln!(text, "{},{},{}.5,n{i}", f64::from(i) * 0.1, 7 * i, i).unwrap();
        }
        std::fs::write(&path, text).unwrap();
        let extra = ", units = { rate_table = \"deg/s\" }, metadata = { pulse_weight_arcsec = 1.5, sample_rate_hz = \"10\", mode = \"dithered\" }";
        let out = run(dir.path(), &read_stage(&path, extra), &[]).unwrap();
        let t = result(&out, "raw");
        let s = t.schema();
        assert_eq!(
            s.field_with_name("gyro_x").unwrap().data_type(),
            &arrow::datatypes::DataType::Int64
        );
        assert_eq!(
            s.field_with_name("time").unwrap().data_type(),
            &arrow::datatypes::DataType::Float64
        );
        assert_eq!(
            unit_of(s.field_with_name("rate_table").unwrap()),
            Some("deg/s")
        );
        assert_eq!(unit_of(s.field_with_name("gyro_x").unwrap()), Some("pulse"));
        assert_eq!(unit_of(s.field_with_name("note").unwrap()), None);
        assert_eq!(sample_rate(s), Some(10.0));
        assert_eq!(
            s.metadata().get("pulse_weight_arcsec").map(String::as_str),
            Some("1.5")
        );
        assert_eq!(
            s.metadata().get("mode").map(String::as_str),
            Some("dithered")
        );
        assert_eq!(f64s(&t, "rate_table")[11], 11.5);
        assert_eq!(t.column("note").unwrap().as_string::<i32>().value(2), "n2");
        // The v1 units of `time` and `gyro_x` were assumed, and said so.
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("assumed") && w.contains("gyro_x [pulse]")),
            "{:?}",
            out.warnings
        );
    }

    #[test]
    fn sample_rate_is_estimated_with_a_warning() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        let mut text = String::from("time,gyro_x\n");
        for i in 0..50 {
            writeln!(text, "{},{i}", f64::from(i) * 0.004).unwrap();
        }
        std::fs::write(&path, text).unwrap();
        let planned = plan(dir.path(), &read_stage(&path, ""), false).unwrap();
        assert_eq!(sample_rate(&planned.stages[0].plan.outputs[0]), Some(250.0));
        assert!(
            planned
                .warnings
                .iter()
                .any(|w| w.contains("estimated 250 Hz")),
            "{:?}",
            planned.warnings
        );
        // An override wins and is checked against the time steps.
        let out = run(
            dir.path(),
            &read_stage(&path, ", sample_rate_hz = 100.0"),
            &[],
        )
        .unwrap();
        assert_eq!(sample_rate(result(&out, "raw").schema()), Some(100.0));
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains("does not match the sample rate 100 Hz")),
            "{:?}",
            out.warnings
        );
    }

    fn with_time(path: &std::path::Path, time: Vec<f64>) {
        let n = time.len();
        let rec = replace(
            &recording(n, 100.0),
            "time",
            Arc::new(Float64Array::from(time)),
        );
        write_parquet(path, &rec, Some(7));
    }

    #[test]
    fn gaps_warn_with_counts_or_error_at_the_first() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gappy.parquet");
        // 100 Hz; 3 samples lost after row 9, 1 after row 19.
        let time: Vec<f64> = (0..30)
            .map(|i| {
                f64::from(i) * 0.01
                    + if i >= 10 { 0.03 } else { 0.0 }
                    + if i >= 20 { 0.01 } else { 0.0 }
            })
            .collect();
        with_time(&path, time);
        let out = run(dir.path(), &read_stage(&path, ""), &[]).unwrap();
        assert_eq!(result(&out, "raw").num_rows(), 30, "no data invented");
        let w = out.warnings.join("\n");
        assert!(
            w.contains("2 gaps")
                && w.contains("about 4 samples lost")
                && w.contains("row 10:")
                && w.contains("row 20:"),
            "{w}"
        );
        let e = run(dir.path(), &read_stage(&path, ", on_gap = \"error\""), &[]).unwrap_err();
        assert!(
            e.contains("gap in `time` at row 10")
                && e.contains("from 0.09 s to 0.13 s")
                && e.contains("gappy.parquet"),
            "{e}"
        );
    }

    #[test]
    fn bad_time_and_non_finite_values_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.parquet");
        let mut time: Vec<f64> = (0..20).map(|i| f64::from(i) * 0.01).collect();
        time[12] = time[11];
        with_time(&path, time.clone());
        let e = run(dir.path(), &read_stage(&path, ""), &[]).unwrap_err();
        assert!(
            e.contains("does not increase at row 12") && e.contains("t = 0.11 s"),
            "{e}"
        );
        time[12] = f64::NAN;
        with_time(&path, time);
        let e = run(dir.path(), &read_stage(&path, ""), &[]).unwrap_err();
        assert!(e.contains("`time` is NaN at row 12"), "{e}");

        let mut angle: Vec<f64> = (0..20).map(f64::from).collect();
        angle[5] = f64::INFINITY;
        let rec = replace(
            &recording(20, 100.0),
            "inner_angle",
            Arc::new(Float64Array::from(angle)),
        );
        write_parquet(&path, &rec, None);
        let e = run(dir.path(), &read_stage(&path, ""), &[]).unwrap_err();
        assert!(
            e.contains("`inner_angle` is inf at row 5 (t = 0.05 s)") && e.contains("bad.parquet"),
            "{e}"
        );
        // A missing value in a Parquet column is named like one in a CSV (the file is decoded
        // batch by batch to find it).
        let rec = recording(20, 100.0);
        let k = rec.schema().index_of("inner_angle").unwrap();
        let mut fields = rec.schema().fields().to_vec();
        fields[k] = Arc::new(fields[k].as_ref().clone().with_nullable(true));
        let nullable = Arc::new(arrow::datatypes::Schema::new_with_metadata(
            fields,
            rec.schema().metadata().clone(),
        ));
        let mut cols = rec.columns().to_vec();
        cols[k] = Arc::new(Float64Array::from(
            (0..20)
                .map(|i| (i != 7).then_some(f64::from(i)))
                .collect::<Vec<_>>(),
        ));
        write_parquet(
            &path,
            &arrow::array::RecordBatch::try_new(nullable, cols).unwrap(),
            Some(8),
        );
        let e = run(dir.path(), &read_stage(&path, ""), &[]).unwrap_err();
        assert!(
            e.contains("`inner_angle` is missing at row 7 (t = 0.07 s)"),
            "{e}"
        );
        write_parquet(&path, &rec, None);
        // A column nobody reads is not decoded, so not checked.
        let stages = format!(
            "{}[stages.p]\ntype = \"probe\"\ninputs = [\"raw\"]\nparams = {{ columns = [\"gyro_x\"] }}\n",
            read_stage(&path, "")
        );
        assert!(run(dir.path(), &stages, &[]).is_ok());

        let csv = dir.path().join("missing.csv");
        std::fs::write(&csv, "time,acc_x\n0,1.0\n0.1,\n0.2,3.0\n").unwrap();
        let e = run(dir.path(), &read_stage(&csv, ", sample_rate_hz = 10"), &[]).unwrap_err();
        assert!(
            e.contains("`acc_x` is missing at row 1 (t = 0.1 s, line 3)"),
            "{e}"
        );
    }

    #[test]
    fn unreadable_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.parquet");
        let e = plan(dir.path(), &read_stage(&missing, ""), false).unwrap_err();
        assert!(
            e.contains("cannot open") && e.contains("nope.parquet"),
            "{e}"
        );
        let junk = dir.path().join("junk.parquet");
        std::fs::write(&junk, b"this is not parquet at all").unwrap();
        let e = plan(dir.path(), &read_stage(&junk, ""), false).unwrap_err();
        assert!(
            e.contains("junk.parquet is not a readable Parquet file"),
            "{e}"
        );
        let unknown = dir.path().join("rec.dat");
        std::fs::write(&unknown, b"time\n0\n").unwrap();
        let e = plan(dir.path(), &read_stage(&unknown, ""), false).unwrap_err();
        assert!(e.contains("cannot tell the format"), "{e}");
        // Truncated Parquet (cut short), non-UTF8 CSV, empty CSV, header-only CSV: errors, no panic.
        let good = dir.path().join("good.parquet");
        write_parquet(&good, &recording(50, 100.0), None);
        let bytes = std::fs::read(&good).unwrap();
        let cut = dir.path().join("cut.parquet");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = plan(dir.path(), &read_stage(&cut, ""), false).unwrap_err();
        assert!(e.contains("cut.parquet"), "{e}");
        let latin = dir.path().join("latin.csv");
        std::fs::write(&latin, b"time,temp\xe9rature\n0,1\n0.1,2\n").unwrap();
        let e = plan(dir.path(), &read_stage(&latin, ""), false).unwrap_err();
        assert!(e.contains("latin.csv"), "{e}");
        let empty = dir.path().join("empty.csv");
        std::fs::write(&empty, b"").unwrap();
        let e = plan(dir.path(), &read_stage(&empty, ""), false).unwrap_err();
        assert!(e.contains("no time column"), "{e}");
        let header = dir.path().join("header.csv");
        std::fs::write(&header, b"time,gyro_x\n").unwrap();
        let e = plan(dir.path(), &read_stage(&header, ""), false).unwrap_err();
        assert!(e.contains("cannot estimate the sample rate"), "{e}");
        let e = run(
            dir.path(),
            &read_stage(&header, ", sample_rate_hz = 5"),
            &[],
        )
        .unwrap_err();
        assert!(e.contains("no data rows"), "{e}");
        let ragged = dir.path().join("ragged.csv");
        std::fs::write(&ragged, b"time,gyro_x\n0,1\n0.1,2\n0.2\n").unwrap();
        let e = run(
            dir.path(),
            &read_stage(&ragged, ", sample_rate_hz = 10"),
            &[],
        )
        .unwrap_err();
        assert!(e.contains("ragged.csv"), "{e}");
        let e = plan(
            dir.path(),
            &read_stage(&good, ", sample_rate_hz = -1"),
            false,
        )
        .unwrap_err();
        assert!(e.contains("sample_rate_hz"), "{e}");
    }

    #[test]
    fn offline_validation_plans_the_default_schema() {
        let dir = tempfile::tempdir().unwrap();
        let stages = "[stages.raw]\ntype = \"read\"\nparams = { path = \"${input}\" }\n";
        let planned = plan(dir.path(), stages, true).unwrap();
        let s = &planned.stages[0].plan.outputs[0];
        assert_eq!(s.fields().len(), 10);
        assert_eq!(unit_of(s.field_with_name("gyro_z").unwrap()), Some("pulse"));
        assert_eq!(
            unit_of(s.field_with_name("temperature").unwrap()),
            Some("degC")
        );
        assert_eq!(sample_rate(s), Some(200.0));
        let w = planned.warnings.join("\n");
        assert!(
            w.contains("default schema") && w.contains("assumed a sample rate of 200 Hz"),
            "{w}"
        );
        let stages = "[stages.raw]\ntype = \"read\"\nparams = { path = \"${input}\", sample_rate_hz = 400 }\n";
        let planned = plan(dir.path(), stages, true).unwrap();
        assert_eq!(sample_rate(&planned.stages[0].plan.outputs[0]), Some(400.0));
        assert!(
            !planned
                .warnings
                .join("\n")
                .contains("assumed a sample rate")
        );
    }

    #[test]
    fn rates_round_and_medians_ignore_gaps() {
        assert_eq!(super::round_rate(1.0 / 0.005), 200.0);
        assert_eq!(super::round_rate(1.0 / 0.003), 333.333);
        assert!((super::median_step(&[0.0, 0.01, 0.02, 0.5, 0.51]).unwrap() - 0.01).abs() < 1e-12);
        assert_eq!(super::median_step(&[1.0]), None);
    }
}
