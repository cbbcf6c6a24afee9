//! Pipeline files: TOML text to a raw pipeline, with a byte span kept for every key and value.
//!
//! Nothing here knows what a stage does. The file is checked for shape (known top-level keys,
//! `type`/`inputs`/`params` per stage), `${name}` references are substituted from `--set` and
//! `[vars]`, and every problem is collected before returning, so one `validate` shows them all.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};

use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::diagnostic::{Diagnostic, Diagnostics, SourceFile, did_you_mean};
use crate::fan_in::{FanIn, OnFailure};
use crate::repeat::{self, Carry, MAX_TIMES, Pass, RepeatGroup};

/// The newest pipeline file version this engine reads.
pub const PIPELINE_VERSION: i64 = 1;

/// `[settings]` of a pipeline.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Settings {
    /// Worker threads; 0 means one per core.
    pub threads: usize,
    /// Rows per Arrow record batch for tables that stages build.
    pub batch_rows: usize,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            threads: 0,
            batch_rows: 65_536,
        }
    }
}

/// An edge: `id` (the stage's first port) or `id.port`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputRef {
    pub stage: String,
    pub port: Option<String>,
    pub span: Range<usize>,
}

impl InputRef {
    pub(crate) fn parse(text: &str, span: Range<usize>) -> Self {
        match text.split_once('.') {
            Some((stage, port)) => Self {
                stage: stage.to_owned(),
                port: Some(port.to_owned()),
                span,
            },
            None => Self {
                stage: text.to_owned(),
                port: None,
                span,
            },
        }
    }
}

/// A stage's `params` table after substitution, with the span of every value by path
/// (`columns`, `columns[1]`, `rename.gyro_x`).
#[derive(Debug, Clone, Default)]
pub struct StageParams {
    pub table: toml::Table,
    spans: HashMap<String, Range<usize>>,
    /// Span of the whole `params` table (or of the stage header when there is none).
    pub span: Range<usize>,
}

impl StageParams {
    /// Span of the value at `path`, or of the closest enclosing value that has one.
    pub fn span_of(&self, path: &str) -> Range<usize> {
        let mut p = path;
        loop {
            if let Some(s) = self.spans.get(p) {
                return s.clone();
            }
            match p.rfind(['.', '[']) {
                Some(i) => p = &p[..i],
                None => return self.span.clone(),
            }
        }
    }

    /// Span of a top-level key (the key text itself), for "unknown parameter" errors.
    pub fn key_span(&self, key: &str) -> Range<usize> {
        self.spans
            .get(&format!("{key}#key"))
            .cloned()
            .unwrap_or_else(|| self.span_of(key))
    }

    /// Names of the top-level keys.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.table.keys().map(String::as_str)
    }

    /// Builds parameters from a plain table (no spans), e.g. for stages created in code.
    pub fn from_table(table: toml::Table) -> Self {
        Self {
            table,
            spans: HashMap::new(),
            span: 0..0,
        }
    }
}

/// One `[stages.<id>]` entry.
#[derive(Debug, Clone)]
pub struct StageConfig {
    pub id: String,
    pub id_span: Range<usize>,
    pub kind: String,
    pub kind_span: Range<usize>,
    pub inputs: Vec<InputRef>,
    pub params: StageParams,
    /// Set on the instances a `[repeat]` unrolled (see [`crate::repeat`]).
    pub pass: Option<Pass>,
}

/// A parsed pipeline file.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    pub source: SourceFile,
    pub description: Option<String>,
    pub settings: Settings,
    pub stages: Vec<StageConfig>,
    /// `[results] keep = [...]`, each with its span.
    pub keep: Vec<InputRef>,
    /// `[plugins] paths = [...]`, resolved relative to the pipeline file.
    pub plugins: Vec<(PathBuf, Range<usize>)>,
    /// Variables referenced but given no value (only when unset variables are allowed).
    pub unset_vars: Vec<String>,
    /// `[fan_in]`: stages run once per input file, the rest once over all of them.
    pub fan_in: Option<FanIn>,
}

impl PipelineConfig {
    pub fn stage(&self, id: &str) -> Option<&StageConfig> {
        self.stages.iter().find(|s| s.id == id)
    }
}

/// How `${name}` references without a value are treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UnsetVars {
    /// An error (running).
    #[default]
    Error,
    /// Left as the literal text and listed in [`PipelineConfig::unset_vars`] (validating
    /// without an input file).
    Keep,
}

/// Reads and parses a pipeline file.
pub fn load_pipeline(
    path: &Path,
    overrides: &[(String, String)],
    unset: UnsetVars,
) -> Result<PipelineConfig, Diagnostics> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        Diagnostics(vec![Diagnostic::new(format!(
            "cannot read pipeline file {}: {e}",
            path.display()
        ))])
    })?;
    parse_pipeline(&SourceFile::new(path, text), overrides, unset)
}

const TOP_KEYS: &[&str] = &[
    "version",
    "description",
    "settings",
    "vars",
    "stages",
    "results",
    "plugins",
    "repeat",
    "fan_in",
];
const FAN_IN_KEYS: &[&str] = &["per_file", "source_column", "on_failure", "agree"];
const REPEAT_KEYS: &[&str] = &["times", "stages", "carry"];
const STAGE_KEYS: &[&str] = &["type", "inputs", "params"];
const SETTINGS_KEYS: &[&str] = &["threads", "batch_rows"];

struct Parser<'a> {
    source: &'a SourceFile,
    errors: Vec<Diagnostic>,
    vars: BTreeMap<String, toml::Value>,
    unset: UnsetVars,
    unset_seen: Vec<String>,
}

/// Parses pipeline text. `overrides` are `--set name=value` pairs; they win over `[vars]`.
pub fn parse_pipeline(
    source: &SourceFile,
    overrides: &[(String, String)],
    unset: UnsetVars,
) -> Result<PipelineConfig, Diagnostics> {
    let source = source.clone();
    let text = source.text.clone();
    let (root, parse_errors) = DeTable::parse_recoverable(&text);
    if !parse_errors.is_empty() {
        return Err(Diagnostics(
            parse_errors
                .iter()
                .map(|e| {
                    let d = Diagnostic::new(format!("invalid TOML: {}", e.message().trim()));
                    match e.span() {
                        Some(span) => d.at(&source, span),
                        None => d.note(format!("in {}", source.path.display())),
                    }
                })
                .collect(),
        ));
    }
    let root = root.into_inner();
    let mut p = Parser {
        source: &source,
        errors: Vec::new(),
        vars: BTreeMap::new(),
        unset,
        unset_seen: Vec::new(),
    };

    for (key, _) in &root {
        if !TOP_KEYS.contains(&key.get_ref().as_ref()) {
            p.unknown_key(key, TOP_KEYS, "top-level key");
        }
    }

    match root.get("version") {
        None => {
            p.errors.push(
                Diagnostic::new("missing `version`")
                    .at(&source, 0..0)
                    .note(format!(
                        "add `version = {PIPELINE_VERSION}` at the top of the file"
                    )),
            );
        }
        Some(v) => match v.get_ref() {
            DeValue::Integer(i) if i.as_str() == PIPELINE_VERSION.to_string() => {}
            _ => p.errors.push(
                Diagnostic::new("unsupported pipeline `version`")
                    .at(&source, v.span())
                    .label(format!("this engine reads version {PIPELINE_VERSION}")),
            ),
        },
    }
    let description = root.get("description").and_then(|v| match v.get_ref() {
        DeValue::String(s) => Some(s.to_string()),
        _ => {
            p.errors
                .push(Diagnostic::new("`description` must be a string").at(&source, v.span()));
            None
        }
    });

    // Variables: [vars] defaults, then --set overrides.
    if let Some(vars) = root.get("vars") {
        match vars.get_ref() {
            DeValue::Table(t) => {
                for (k, v) in t {
                    if let Some(value) = p.plain_value(v) {
                        p.vars.insert(k.get_ref().to_string(), value);
                    }
                }
            }
            _ => p
                .errors
                .push(Diagnostic::new("`vars` must be a table").at(&source, vars.span())),
        }
    }
    for (k, v) in overrides {
        p.vars.insert(k.clone(), value_from_text(v));
    }

    let settings = root
        .get("settings")
        .map_or_else(Settings::default, |s| p.settings(s));

    let mut stages: Vec<StageConfig> = Vec::new();
    match root.get("stages") {
        None => p.errors.push(
            Diagnostic::new("the pipeline has no `[stages.<id>]` tables")
                .at(&source, 0..0)
                .note("a pipeline needs at least one stage"),
        ),
        Some(v) => match v.get_ref() {
            DeValue::Table(t) => {
                for (id, body) in t {
                    if let Some(stage) = p.stage(id, body) {
                        stages.push(stage);
                    }
                }
            }
            _ => p
                .errors
                .push(Diagnostic::new("`stages` must be a table").at(&source, v.span())),
        },
    }

    let groups = root.get("repeat").map(|r| p.repeat(r)).unwrap_or_default();
    if !groups.is_empty() && p.errors.is_empty() {
        match repeat::expand(stages, &groups, &source) {
            Ok(expanded) => stages = expanded,
            Err(errs) => {
                p.errors.extend(errs);
                stages = Vec::new();
            }
        }
    }

    let keep = root
        .get("results")
        .map(|r| p.results(r))
        .unwrap_or_default();
    let plugins = root
        .get("plugins")
        .map(|r| p.plugins(r))
        .unwrap_or_default();
    let fan_in = root.get("fan_in").and_then(|f| p.fan_in(f));

    if p.errors.is_empty() {
        Ok(PipelineConfig {
            source: source.clone(),
            description,
            settings,
            stages,
            keep,
            plugins,
            unset_vars: p.unset_seen,
            fan_in,
        })
    } else {
        Err(Diagnostics(p.errors))
    }
}

/// A `--set` value: a TOML literal when it parses as one (`60`, `true`, `[1, 2]`), else text.
pub fn value_from_text(text: &str) -> toml::Value {
    let literal = format!("v = {text}");
    match literal.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(text.to_owned())),
        Err(_) => toml::Value::String(text.to_owned()),
    }
}

impl Parser<'_> {
    fn unknown_key(
        &mut self,
        key: &Spanned<std::borrow::Cow<'_, str>>,
        known: &[&str],
        what: &str,
    ) {
        let name = key.get_ref().as_ref();
        let mut d = Diagnostic::new(format!("unknown {what} `{name}`")).at(self.source, key.span());
        d = match did_you_mean(name, known.iter().copied()) {
            Some(s) => d.label(format!("did you mean `{s}`?")),
            None => d.note(format!("expected one of: {}", known.join(", "))),
        };
        self.errors.push(d);
    }

    fn settings(&mut self, v: &Spanned<DeValue<'_>>) -> Settings {
        let mut s = Settings::default();
        let DeValue::Table(t) = v.get_ref() else {
            self.errors
                .push(Diagnostic::new("`settings` must be a table").at(self.source, v.span()));
            return s;
        };
        for (k, val) in t {
            let name = k.get_ref().as_ref();
            if !SETTINGS_KEYS.contains(&name) {
                self.unknown_key(k, SETTINGS_KEYS, "setting");
                continue;
            }
            let Some(value) = self.substituted(val) else {
                continue;
            };
            let n = value.as_integer().and_then(|i| usize::try_from(i).ok());
            match (name, n) {
                ("threads", Some(n)) => s.threads = n,
                ("batch_rows", Some(n)) if n > 0 => s.batch_rows = n,
                _ => self.errors.push(
                    Diagnostic::new(format!("`{name}` must be a non-negative integer"))
                        .at(self.source, val.span())
                        .label(if name == "batch_rows" {
                            "expected an integer > 0"
                        } else {
                            "expected an integer >= 0 (0 = one thread per core)"
                        }),
                ),
            }
        }
        s
    }

    fn stage(
        &mut self,
        id: &Spanned<std::borrow::Cow<'_, str>>,
        body: &Spanned<DeValue<'_>>,
    ) -> Option<StageConfig> {
        let id_text = id.get_ref().to_string();
        if id_text.is_empty()
            || !id_text
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            self.errors.push(
                Diagnostic::new(format!("invalid stage id `{id_text}`"))
                    .at(self.source, id.span())
                    .label("stage ids use letters, digits, `_` and `-` (a `.` separates the port)"),
            );
            return None;
        }
        let DeValue::Table(t) = body.get_ref() else {
            self.errors.push(
                Diagnostic::new(format!("stage `{id_text}` must be a table"))
                    .at(self.source, body.span()),
            );
            return None;
        };
        for (k, _) in t {
            if !STAGE_KEYS.contains(&k.get_ref().as_ref()) {
                self.unknown_key(k, STAGE_KEYS, &format!("key in stage `{id_text}`"));
            }
        }
        let (kind, kind_span) = match t.get("type") {
            Some(v) => match v.get_ref() {
                DeValue::String(s) => (s.to_string(), v.span()),
                _ => {
                    self.errors.push(
                        Diagnostic::new(format!("`type` of stage `{id_text}` must be a string"))
                            .at(self.source, v.span()),
                    );
                    return None;
                }
            },
            None => {
                self.errors.push(
                    Diagnostic::new(format!("stage `{id_text}` has no `type`"))
                        .at(self.source, id.span())
                        .note("every stage names its type, e.g. `type = \"read\"`"),
                );
                return None;
            }
        };
        let mut inputs = Vec::new();
        if let Some(v) = t.get("inputs") {
            match v.get_ref() {
                DeValue::Array(items) => {
                    for item in items {
                        match item.get_ref() {
                            DeValue::String(s) => inputs.push(InputRef::parse(s, item.span())),
                            _ => self.errors.push(
                                Diagnostic::new("an input must be a string `id` or `id.port`")
                                    .at(self.source, item.span()),
                            ),
                        }
                    }
                }
                _ => self.errors.push(
                    Diagnostic::new(format!(
                        "`inputs` of stage `{id_text}` must be an array of strings"
                    ))
                    .at(self.source, v.span()),
                ),
            }
        }
        let params = match t.get("params") {
            None => StageParams {
                table: toml::Table::new(),
                spans: HashMap::new(),
                span: id.span(),
            },
            Some(v) => {
                let mut spans = HashMap::new();
                let table = match v.get_ref() {
                    DeValue::Table(pt) => {
                        let mut out = toml::Table::new();
                        for (k, val) in pt {
                            let key = k.get_ref().to_string();
                            spans.insert(format!("{key}#key"), k.span());
                            if let Some(value) = self.params_value(val, &key, &mut spans) {
                                out.insert(key, value);
                            }
                        }
                        out
                    }
                    _ => {
                        self.errors.push(
                            Diagnostic::new(format!(
                                "`params` of stage `{id_text}` must be a table"
                            ))
                            .at(self.source, v.span()),
                        );
                        toml::Table::new()
                    }
                };
                StageParams {
                    table,
                    spans,
                    span: v.span(),
                }
            }
        };
        Some(StageConfig {
            id: id_text,
            id_span: id.span(),
            kind,
            kind_span,
            inputs,
            params,
            pass: None,
        })
    }

    /// `[repeat.<name>]` tables (see [`crate::repeat`]).
    fn repeat(&mut self, v: &Spanned<DeValue<'_>>) -> Vec<RepeatGroup> {
        let mut groups = Vec::new();
        let DeValue::Table(t) = v.get_ref() else {
            self.errors.push(
                Diagnostic::new("`repeat` must be a table of `[repeat.<name>]` tables")
                    .at(self.source, v.span()),
            );
            return groups;
        };
        for (name, body) in t {
            let name_text = name.get_ref().to_string();
            let DeValue::Table(body_t) = body.get_ref() else {
                self.errors.push(
                    Diagnostic::new(format!("repeat `{name_text}` must be a table"))
                        .at(self.source, body.span()),
                );
                continue;
            };
            for (k, _) in body_t {
                if !REPEAT_KEYS.contains(&k.get_ref().as_ref()) {
                    self.unknown_key(k, REPEAT_KEYS, &format!("key in repeat `{name_text}`"));
                }
            }
            let times = match body_t.get("times") {
                None => {
                    self.errors.push(
                        Diagnostic::new(format!("repeat `{name_text}` has no `times`"))
                            .at(self.source, name.span())
                            .note("`times = 3` or `times = \"${passes}\"`"),
                    );
                    None
                }
                Some(tv) => match self.substituted(tv) {
                    Some(toml::Value::Integer(n)) if (1..=MAX_TIMES as i64).contains(&n) => {
                        usize::try_from(n).ok()
                    }
                    Some(other) => {
                        self.errors.push(
                            Diagnostic::new(format!(
                                "`times` of repeat `{name_text}` must be an integer from 1 to {MAX_TIMES}, not {other}"
                            ))
                            .at(self.source, tv.span()),
                        );
                        None
                    }
                    None => None,
                },
            };
            let mut stages = Vec::new();
            match body_t.get("stages").map(|sv| (sv, sv.get_ref())) {
                Some((_, DeValue::Array(items))) => {
                    for item in items {
                        match item.get_ref() {
                            DeValue::String(s) => stages.push((s.to_string(), item.span())),
                            _ => self.errors.push(
                                Diagnostic::new("`stages` entries must be stage ids")
                                    .at(self.source, item.span()),
                            ),
                        }
                    }
                }
                Some((sv, _)) => self.errors.push(
                    Diagnostic::new("`stages` must be an array of stage ids")
                        .at(self.source, sv.span()),
                ),
                None => {}
            }
            let mut carry = Vec::new();
            match body_t.get("carry").map(|cv| (cv, cv.get_ref())) {
                Some((_, DeValue::Table(ct))) => {
                    for (cname, cbody) in ct {
                        if let Some(c) = self.carry(&name_text, cname, cbody) {
                            carry.push(c);
                        }
                    }
                }
                Some((cv, _)) => self.errors.push(
                    Diagnostic::new(
                        "`carry` must be a table `{ name = { first = \"id\", then = \"id\" } }`",
                    )
                    .at(self.source, cv.span()),
                ),
                None => {}
            }
            if let Some(times) = times {
                groups.push(RepeatGroup {
                    name: name_text,
                    name_span: name.span(),
                    times,
                    stages,
                    carry,
                });
            }
        }
        groups
    }

    fn carry(
        &mut self,
        group: &str,
        name: &Spanned<std::borrow::Cow<'_, str>>,
        body: &Spanned<DeValue<'_>>,
    ) -> Option<Carry> {
        let name_text = name.get_ref().to_string();
        let shape = || {
            Diagnostic::new(format!(
                "carried name `{name_text}` of repeat `{group}` must be `{{ first = \"id\", then = \"id\" }}`"
            ))
        };
        let DeValue::Table(t) = body.get_ref() else {
            self.errors.push(shape().at(self.source, body.span()));
            return None;
        };
        for (k, _) in t {
            if !["first", "then"].contains(&k.get_ref().as_ref()) {
                self.unknown_key(
                    k,
                    &["first", "then"],
                    &format!("key of carried `{name_text}`"),
                );
            }
        }
        let mut get = |key: &str| match t.get(key) {
            Some(v) => match v.get_ref() {
                DeValue::String(s) => Some(InputRef::parse(s, v.span())),
                _ => {
                    self.errors.push(shape().at(self.source, v.span()));
                    None
                }
            },
            None => {
                self.errors.push(
                    shape()
                        .at(self.source, name.span())
                        .label(format!("no `{key}`")),
                );
                None
            }
        };
        let first = get("first");
        let then = get("then");
        Some(Carry {
            name: name_text,
            span: name.span(),
            first: first?,
            then: then?,
        })
    }

    fn results(&mut self, v: &Spanned<DeValue<'_>>) -> Vec<InputRef> {
        let mut keep = Vec::new();
        let DeValue::Table(t) = v.get_ref() else {
            self.errors
                .push(Diagnostic::new("`results` must be a table").at(self.source, v.span()));
            return keep;
        };
        for (k, val) in t {
            if k.get_ref().as_ref() != "keep" {
                self.unknown_key(k, &["keep"], "key in `[results]`");
                continue;
            }
            match val.get_ref() {
                DeValue::Array(items) => {
                    for item in items {
                        match item.get_ref() {
                            DeValue::String(s) => keep.push(InputRef::parse(s, item.span())),
                            _ => self.errors.push(
                                Diagnostic::new("`keep` entries must be strings `id` or `id.port`")
                                    .at(self.source, item.span()),
                            ),
                        }
                    }
                }
                _ => self.errors.push(
                    Diagnostic::new("`keep` must be an array of strings")
                        .at(self.source, val.span()),
                ),
            }
        }
        keep
    }

    fn plugins(&mut self, v: &Spanned<DeValue<'_>>) -> Vec<(PathBuf, Range<usize>)> {
        let mut out = Vec::new();
        let base = self
            .source
            .path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let DeValue::Table(t) = v.get_ref() else {
            self.errors
                .push(Diagnostic::new("`plugins` must be a table").at(self.source, v.span()));
            return out;
        };
        for (k, val) in t {
            if k.get_ref().as_ref() != "paths" {
                self.unknown_key(k, &["paths"], "key in `[plugins]`");
                continue;
            }
            let DeValue::Array(items) = val.get_ref() else {
                self.errors.push(
                    Diagnostic::new("`paths` must be an array of strings")
                        .at(self.source, val.span()),
                );
                continue;
            };
            for item in items {
                match self.substituted(item) {
                    Some(toml::Value::String(s)) if !s.is_empty() => {
                        out.push((base.join(s), item.span()));
                    }
                    Some(_) => self.errors.push(
                        Diagnostic::new("a plugin path must be a non-empty string")
                            .at(self.source, item.span()),
                    ),
                    None => {}
                }
            }
        }
        out
    }

    /// `[fan_in]` (see [`crate::fan_in`]); what it names is checked against the stages later.
    fn fan_in(&mut self, v: &Spanned<DeValue<'_>>) -> Option<FanIn> {
        let DeValue::Table(t) = v.get_ref() else {
            self.errors
                .push(Diagnostic::new("`fan_in` must be a table").at(self.source, v.span()));
            return None;
        };
        let mut fan_in = FanIn {
            span: v.span(),
            per_file: Vec::new(),
            source_column: "source".to_owned(),
            on_failure: OnFailure::Stop,
            agree: Vec::new(),
        };
        let mut has_per_file = false;
        for (k, val) in t {
            let key = k.get_ref().as_ref();
            if !FAN_IN_KEYS.contains(&key) {
                self.unknown_key(k, FAN_IN_KEYS, "key in `[fan_in]`");
                continue;
            }
            let Some(value) = self.substituted(val) else {
                continue;
            };
            let strings = |value: &toml::Value| -> Option<Vec<String>> {
                value
                    .as_array()?
                    .iter()
                    .map(|x| x.as_str().map(str::to_owned))
                    .collect()
            };
            let item_spans = |val: &Spanned<DeValue<'_>>| -> Vec<Range<usize>> {
                match val.get_ref() {
                    DeValue::Array(items) => items.iter().map(Spanned::span).collect(),
                    _ => Vec::new(),
                }
            };
            match key {
                "per_file" | "agree" => {
                    let Some(list) = strings(&value) else {
                        self.errors.push(
                            Diagnostic::new(format!("`{key}` must be an array of strings"))
                                .at(self.source, val.span()),
                        );
                        continue;
                    };
                    let mut spans = item_spans(val);
                    spans.resize(list.len(), val.span());
                    let named = list.into_iter().zip(spans).collect();
                    if key == "per_file" {
                        has_per_file = true;
                        fan_in.per_file = named;
                    } else {
                        fan_in.agree = named;
                    }
                }
                "source_column" => match value.as_str() {
                    Some(s) if !s.is_empty() => s.clone_into(&mut fan_in.source_column),
                    _ => self.errors.push(
                        Diagnostic::new("`source_column` must be a non-empty string")
                            .at(self.source, val.span()),
                    ),
                },
                _ => match value.as_str() {
                    Some("stop") => fan_in.on_failure = OnFailure::Stop,
                    Some("continue") => fan_in.on_failure = OnFailure::Continue,
                    _ => self.errors.push(
                        Diagnostic::new("`on_failure` must be \"stop\" or \"continue\"")
                            .at(self.source, val.span())
                            .label("\"stop\": a failed file stops the run; \"continue\": the others go on"),
                    ),
                },
            }
        }
        if !has_per_file {
            self.errors.push(
                Diagnostic::new("`[fan_in]` has no `per_file`")
                    .at(self.source, v.span())
                    .note("`per_file = [\"read\", ...]` names the stages run once per input file"),
            );
        }
        Some(fan_in)
    }

    /// A value without substitution (for `[vars]`).
    fn plain_value(&mut self, v: &Spanned<DeValue<'_>>) -> Option<toml::Value> {
        convert(v).map_err(|d| self.errors.push(d)).ok()
    }

    /// A value with `${name}` substituted, no span bookkeeping.
    fn substituted(&mut self, v: &Spanned<DeValue<'_>>) -> Option<toml::Value> {
        let mut spans = HashMap::new();
        self.params_value(v, "", &mut spans)
    }

    fn params_value(
        &mut self,
        v: &Spanned<DeValue<'_>>,
        path: &str,
        spans: &mut HashMap<String, Range<usize>>,
    ) -> Option<toml::Value> {
        spans.insert(path.to_owned(), v.span());
        let value = match v.get_ref() {
            DeValue::String(s) => self.substitute(s, v.span())?,
            DeValue::Array(items) => {
                let mut out = Vec::with_capacity(items.len());
                for (i, item) in items.iter().enumerate() {
                    out.push(self.params_value(item, &format!("{path}[{i}]"), spans)?);
                }
                toml::Value::Array(out)
            }
            DeValue::Table(t) => {
                let mut out = toml::Table::new();
                for (k, item) in t {
                    let key = k.get_ref().to_string();
                    let sub = if path.is_empty() {
                        key.clone()
                    } else {
                        format!("{path}.{key}")
                    };
                    out.insert(key, self.params_value(item, &sub, spans)?);
                }
                toml::Value::Table(out)
            }
            _ => self.plain_value(v)?,
        };
        Some(value)
    }

    /// Substitutes `${name}` in a string. A string that is exactly one reference takes the
    /// variable's value with its type (so `"${rate}"` with `--set rate=60` is the number 60).
    fn substitute(&mut self, s: &str, span: Range<usize>) -> Option<toml::Value> {
        if !s.contains("${") {
            return Some(toml::Value::String(s.to_owned()));
        }
        let mut out = String::new();
        let mut rest = s;
        let mut whole: Option<toml::Value> = None;
        while let Some(start) = rest.find("${") {
            out.push_str(&rest[..start]);
            let Some(end) = rest[start..].find('}') else {
                self.errors.push(
                    Diagnostic::new("unterminated `${` in a string")
                        .at(self.source, span)
                        .label("write `${name}`"),
                );
                return None;
            };
            let name = &rest[start + 2..start + end];
            let is_whole = start == 0 && start + end + 1 == rest.len() && out.is_empty();
            match self.vars.get(name) {
                Some(value) => {
                    if is_whole {
                        whole = Some(value.clone());
                    }
                    match value {
                        toml::Value::String(v) => out.push_str(v),
                        other => out.push_str(&other.to_string()),
                    }
                }
                None if self.unset == UnsetVars::Keep => {
                    if !self.unset_seen.iter().any(|n| n == name) {
                        self.unset_seen.push(name.to_owned());
                    }
                    out.push_str(&rest[start..=start + end]);
                }
                None => {
                    let known: Vec<&str> = self.vars.keys().map(String::as_str).collect();
                    let mut d = Diagnostic::new(format!("variable `{name}` has no value"))
                        .at(self.source, span.clone());
                    d = match did_you_mean(name, known.iter().copied()) {
                        Some(sug) => d.label(format!("did you mean `{sug}`?")),
                        None => d.label(format!("give it with `--set {name}=...` or in `[vars]`")),
                    };
                    self.errors.push(d);
                    return None;
                }
            }
            rest = &rest[start + end + 1..];
        }
        out.push_str(rest);
        Some(whole.unwrap_or(toml::Value::String(out)))
    }
}

/// Converts a spanned TOML value into a plain one (no substitution).
fn convert(v: &Spanned<DeValue<'_>>) -> Result<toml::Value, Diagnostic> {
    Ok(match v.get_ref() {
        DeValue::String(s) => toml::Value::String(s.to_string()),
        DeValue::Integer(i) => {
            let digits = i.as_str().replace('_', "");
            let (neg, body) = match digits.strip_prefix('-') {
                Some(b) => (true, b.to_owned()),
                None => (false, digits.trim_start_matches('+').to_owned()),
            };
            let body = body
                .trim_start_matches("0x")
                .trim_start_matches("0o")
                .trim_start_matches("0b")
                .to_owned();
            let n = i64::from_str_radix(&body, i.radix())
                .map_err(|_| Diagnostic::new("integer out of range"))?;
            toml::Value::Integer(if neg { -n } else { n })
        }
        DeValue::Float(f) => {
            let t = f.as_str().replace('_', "");
            let x = match t.trim_start_matches('+') {
                "inf" => f64::INFINITY,
                "-inf" => f64::NEG_INFINITY,
                "nan" | "-nan" => f64::NAN,
                other => other
                    .parse::<f64>()
                    .map_err(|_| Diagnostic::new(format!("invalid float `{t}`")))?,
            };
            toml::Value::Float(x)
        }
        DeValue::Boolean(b) => toml::Value::Boolean(*b),
        DeValue::Datetime(d) => toml::Value::Datetime(*d),
        DeValue::Array(items) => {
            toml::Value::Array(items.iter().map(convert).collect::<Result<_, _>>()?)
        }
        DeValue::Table(t) => {
            let mut out = toml::Table::new();
            for (k, x) in t {
                out.insert(k.get_ref().to_string(), convert(x)?);
            }
            toml::Value::Table(out)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str, sets: &[(&str, &str)]) -> Result<PipelineConfig, Diagnostics> {
        let sets: Vec<(String, String)> = sets
            .iter()
            .map(|(a, b)| ((*a).to_owned(), (*b).to_owned()))
            .collect();
        parse_pipeline(&SourceFile::new("p.toml", text), &sets, UnsetVars::Error)
    }

    const BASIC: &str = r#"
version = 1
description = "demo"
[settings]
threads = 2
[vars]
input = "a.parquet"
rate = 60
[stages.raw]
type = "read"
params = { path = "${input}", note = "file ${input} at ${rate}" }
[stages.fit]
type = "allan"
inputs = ["raw", "raw.truth"]
[stages.fit.params]
columns = ["gyro_x", "gyro_y"]
rate = "${rate}"
"#;

    #[test]
    fn parses_stages_inputs_and_typed_substitution() {
        let p = parse(BASIC, &[]).unwrap();
        assert_eq!(p.settings.threads, 2);
        assert_eq!(p.stages.len(), 2);
        let raw = &p.stages[0];
        assert_eq!(raw.params.table["path"].as_str(), Some("a.parquet"));
        assert_eq!(
            raw.params.table["note"].as_str(),
            Some("file a.parquet at 60")
        );
        let fit = &p.stages[1];
        assert_eq!(fit.inputs[1].port.as_deref(), Some("truth"));
        assert_eq!(fit.params.table["rate"].as_integer(), Some(60));
        let span = fit.params.span_of("columns[1]");
        assert_eq!(&BASIC[span], "\"gyro_y\"");
    }

    #[test]
    fn set_overrides_vars_and_parses_literals() {
        let p = parse(BASIC, &[("rate", "90.5"), ("input", "b/c.parquet")]).unwrap();
        assert_eq!(p.stages[1].params.table["rate"].as_float(), Some(90.5));
        assert_eq!(
            p.stages[0].params.table["path"].as_str(),
            Some("b/c.parquet")
        );
    }

    #[test]
    fn all_shape_errors_are_reported_at_once() {
        let text = "version = 1\nstagse = 1\n[settings]\nthreds = 1\n[stages.a]\ntype = \"read\"\nparams = { p = \"${nope}\" }\n";
        let err = parse(text, &[]).unwrap_err();
        let all = err.to_string();
        assert_eq!(err.0.len(), 3, "{all}");
        assert!(all.contains("did you mean `stages`?"), "{all}");
        assert!(all.contains("did you mean `threads`?"), "{all}");
        assert!(all.contains("variable `nope` has no value"), "{all}");
        assert_eq!(err.0[0].position().unwrap().1, 2);
    }

    #[test]
    fn toml_syntax_errors_carry_a_position() {
        let err = parse("version = 1\n[stages.a\n", &[]).unwrap_err();
        assert!(err.0[0].position().is_some(), "{err}");
    }

    #[test]
    fn unset_vars_can_be_kept_for_offline_validation() {
        let text = "version = 1\n[stages.a]\ntype = \"read\"\nparams = { path = \"${input}\" }\n";
        let p = parse_pipeline(&SourceFile::new("p.toml", text), &[], UnsetVars::Keep).unwrap();
        assert_eq!(p.unset_vars, vec!["input".to_owned()]);
        assert_eq!(p.stages[0].params.table["path"].as_str(), Some("${input}"));
    }
}
