//! `[fan_in]`: one pipeline over many input files, whose per-file stages run once per file and
//! whose other stages run once over all of them.
//!
//! ```toml
//! [fan_in]
//! per_file = ["read", "prepare", "estimate"]  # run once per input file, files in parallel
//! source_column = "source"                    # the default
//! on_failure = "continue"                     # or "stop" (the default)
//! agree = ["sample_rate_hz"]                  # metadata every file must give one value
//! ```
//!
//! A stage outside `per_file` that reads a per-file stage sees one table: that stage's output
//! in every file, in input order, with a first column `source` holding the file's stem (made
//! unique as result directories are). A per-file output nothing else reads is a result the
//! same way, one table over all files.
//!
//! The pipeline is split into two ordinary pipelines, so graph building, planning and
//! execution know nothing of a fan-in: the per-file part (planned once per file, against that
//! file) and the gathering part, in which every per-file stage it reads is replaced by a
//! source stage ([`crate::gather`]) that yields the gathered table. Every file is planned before
//! any is run, so a file that does not fit the others is an error before a byte is read.

use std::collections::BTreeSet;
use std::ops::Range;

use crate::config::{InputRef, PipelineConfig, StageConfig};
use crate::diagnostic::Diagnostic;

/// The `[fan_in]` table.
#[derive(Debug, Clone)]
pub struct FanIn {
    /// Span of the table, for errors about it as a whole.
    pub span: Range<usize>,
    /// Stage ids (or stage ids of a `[repeat]` group) run once per input file.
    pub per_file: Vec<(String, Range<usize>)>,
    /// Name of the column holding each row's file stem in gathered tables.
    pub source_column: String,
    pub on_failure: OnFailure,
    /// Schema metadata keys that must have one value across the files, in every per-file
    /// output that carries them.
    pub agree: Vec<(String, Range<usize>)>,
}

/// What a file that fails does to the others.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnFailure {
    /// Nothing more is started and the run fails, naming the file; nothing is written.
    Stop,
    /// The other files go on; the gathering stages see the files that succeeded, and the
    /// failed ones are reported by name.
    Continue,
}

impl FanIn {
    /// Whether a stage runs once per file (a `[repeat]` pass by the id written in the file).
    pub fn is_per_file(&self, stage: &StageConfig) -> bool {
        let written = stage.pass.as_ref().map_or(&stage.id, |p| &p.stage);
        self.per_file.iter().any(|(id, _)| id == written)
    }
}

/// The stand-in text for `${input}` when a pipeline is checked for gathering stages that
/// use it (they run once over all files, so it has no single value there).
pub const INPUT_PROBE: &str = "\u{1}sagnac-fan-in-input\u{1}";

/// Checks `[fan_in]` against the stages; every problem at once. `probe` is the pipeline
/// loaded with `${input}` set to [`INPUT_PROBE`].
pub fn check(config: &PipelineConfig, probe: &PipelineConfig) -> Vec<Diagnostic> {
    let Some(fan_in) = &config.fan_in else {
        return Vec::new();
    };
    let src = &config.source;
    let mut errors = Vec::new();
    let written: BTreeSet<&str> = config
        .stages
        .iter()
        .map(|s| s.pass.as_ref().map_or(s.id.as_str(), |p| p.stage.as_str()))
        .collect();
    if fan_in.per_file.is_empty() {
        errors.push(
            Diagnostic::new("`[fan_in] per_file` lists no stage")
                .at(src, fan_in.span.clone())
                .note("name the stages run once per input file, from `read` on"),
        );
    }
    for (id, span) in &fan_in.per_file {
        if !written.contains(id.as_str()) {
            let mut d = Diagnostic::new(format!("`[fan_in] per_file` names unknown stage `{id}`"))
                .at(src, span.clone());
            if let Some(s) = crate::diagnostic::did_you_mean(id, written.iter().copied()) {
                d = d.label(format!("did you mean `{s}`?"));
            }
            errors.push(d);
        }
    }
    for stage in &config.stages {
        if !fan_in.is_per_file(stage) {
            continue;
        }
        for input in &stage.inputs {
            let from = config.stage(&input.stage);
            if from.is_some_and(|f| !fan_in.is_per_file(f)) {
                errors.push(
                    Diagnostic::new(format!(
                        "per-file stage `{}` reads `{}`, which runs once over all input files",
                        stage.id, input.stage
                    ))
                    .at(src, input.span.clone())
                    .label(format!("list `{}` in `[fan_in] per_file` too", input.stage)),
                );
            }
        }
    }
    for (stage, probed) in config.stages.iter().zip(&probe.stages) {
        if !fan_in.is_per_file(stage) && mentions(&toml::Value::Table(probed.params.table.clone()))
        {
            errors.push(
                Diagnostic::new(format!(
                    "stage `{}` runs once over all input files, so `${{input}}` has no single value in it",
                    stage.id
                ))
                .at(src, stage.params.span.clone())
                .note("only the stages in `[fan_in] per_file` see one input file"),
            );
        }
    }
    if fan_in.source_column.contains(['.', '$']) {
        errors.push(
            Diagnostic::new(format!(
                "`[fan_in] source_column` `{}` may not contain `.` or `$`",
                fan_in.source_column
            ))
            .at(src, fan_in.span.clone()),
        );
    }
    errors
}

/// Whether a value holds the `${input}` probe.
fn mentions(v: &toml::Value) -> bool {
    match v {
        toml::Value::String(s) => s.contains(INPUT_PROBE),
        toml::Value::Array(items) => items.iter().any(mentions),
        toml::Value::Table(t) => t.values().any(mentions),
        _ => false,
    }
}

/// The per-file stages' outputs the gathering part reads, as `(stage id, port)`.
fn gathered_reads(config: &PipelineConfig, fan_in: &FanIn) -> Vec<InputRef> {
    let mut out: Vec<InputRef> = Vec::new();
    for stage in config.stages.iter().filter(|s| !fan_in.is_per_file(s)) {
        for input in &stage.inputs {
            let per_file = config
                .stage(&input.stage)
                .is_some_and(|f| fan_in.is_per_file(f));
            if per_file
                && !out
                    .iter()
                    .any(|o| o.stage == input.stage && o.port == input.port)
            {
                out.push(input.clone());
            }
        }
    }
    out
}

/// The per-file part: the per-file stages, with every output the gathering part reads kept as
/// a result (so that it is gathered) besides the results they have anyway.
pub fn per_file_config(config: &PipelineConfig) -> PipelineConfig {
    let fan_in = config.fan_in.as_ref().expect("a fan-in pipeline");
    let mut part = config.clone();
    part.fan_in = None;
    part.stages.retain(|s| fan_in.is_per_file(s));
    part.keep.retain(|k| {
        config
            .stage(&k.stage)
            .is_some_and(|s| fan_in.is_per_file(s))
    });
    part.keep.extend(gathered_reads(config, fan_in));
    part
}

/// Whether output `port` of per-file stage `stage` (whose ports are `port_names`) is a result
/// of the whole pipeline: nothing of the gathering part reads it, or `[results] keep` names it.
pub fn is_whole_result(
    config: &PipelineConfig,
    stage: &str,
    port_names: &[String],
    port: usize,
) -> bool {
    let fan_in = config.fan_in.as_ref().expect("a fan-in pipeline");
    // `id` and `id.<first port>` name the same port.
    let names = |r: &InputRef| {
        r.stage == stage
            && match &r.port {
                None => port == 0,
                Some(p) => port_names.get(port) == Some(p),
            }
    };
    let read = gathered_reads(config, fan_in).iter().any(names);
    let kept = config.keep.iter().any(names);
    !read || kept
}

/// The gathering part, or `None` when every stage runs per file: the other stages, and for
/// every per-file stage they read a stage of type `kind_of(id)` without inputs or params in its
/// place, under the same id.
pub fn gather_config(
    config: &PipelineConfig,
    kind_of: impl Fn(&str) -> String,
) -> Option<PipelineConfig> {
    let fan_in = config.fan_in.as_ref().expect("a fan-in pipeline");
    let mut part = config.clone();
    part.fan_in = None;
    part.stages.retain(|s| !fan_in.is_per_file(s));
    if part.stages.is_empty() {
        return None;
    }
    part.keep.retain(|k| {
        config
            .stage(&k.stage)
            .is_some_and(|s| !fan_in.is_per_file(s))
    });
    let mut stand_ins: Vec<String> = Vec::new();
    for r in gathered_reads(config, fan_in) {
        if !stand_ins.contains(&r.stage) {
            stand_ins.push(r.stage);
        }
    }
    let mut stages: Vec<StageConfig> = stand_ins
        .iter()
        .map(|id| {
            let original = config.stage(id).expect("a read stage exists");
            StageConfig {
                id: id.clone(),
                id_span: original.id_span.clone(),
                kind: kind_of(id),
                kind_span: original.kind_span.clone(),
                inputs: Vec::new(),
                params: {
                    let mut p = crate::config::StageParams::from_table(toml::Table::new());
                    p.span = original.params.span.clone();
                    p
                },
                pass: None,
            }
        })
        .collect();
    stages.append(&mut part.stages);
    part.stages = stages;
    Some(part)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{UnsetVars, parse_pipeline};
    use crate::diagnostic::SourceFile;

    const TEXT: &str = r#"
version = 1
[fan_in]
per_file = ["read", "fit"]
on_failure = "continue"
agree = ["rate"]

[stages.read]
type = "read"
params = { path = "${input}" }

[stages.fit]
type = "fit"
inputs = ["read"]

[stages.side]
type = "side"
inputs = ["read"]

[stages.spread]
type = "spread"
inputs = ["fit", "fit.extra"]
"#;

    fn parse(text: &str, input: &str) -> Result<PipelineConfig, String> {
        parse_pipeline(
            &SourceFile::new("p.toml", text),
            &[("input".into(), input.into())],
            UnsetVars::Error,
        )
        .map_err(|d| d.to_string())
    }

    #[test]
    fn the_table_is_parsed() {
        let c = parse(TEXT, "a.parquet").unwrap();
        let f = c.fan_in.as_ref().unwrap();
        assert_eq!(
            f.per_file.iter().map(|p| p.0.as_str()).collect::<Vec<_>>(),
            ["read", "fit"]
        );
        assert_eq!(f.on_failure, OnFailure::Continue);
        assert_eq!(f.source_column, "source");
        assert_eq!(f.agree[0].0, "rate");
    }

    #[test]
    fn a_per_file_stage_reading_a_once_stage_is_an_error() {
        let text = TEXT.replace(r#"["read", "fit"]"#, r#"["read", "fitt", "side"]"#);
        let c = parse(&text, "a.parquet").unwrap();
        let errors: Vec<String> = check(&c, &parse(&text, INPUT_PROBE).unwrap())
            .iter()
            .map(|d| d.message.clone())
            .collect();
        assert!(
            errors.iter().any(|e| e.contains("unknown stage `fitt`")),
            "{errors:?}"
        );
        // `fit` is no longer per file: `spread` is fine, but `fit` reads per-file `read`,
        // which is allowed; a per-file stage reading a once stage is not.
        let text = TEXT.replace(r#"["read", "fit"]"#, r#"["read", "spread"]"#);
        let c = parse(&text, "a.parquet").unwrap();
        let errors: Vec<String> = check(&c, &parse(&text, INPUT_PROBE).unwrap())
            .iter()
            .map(|d| d.message.clone())
            .collect();
        assert!(
            errors
                .iter()
                .any(|e| e.contains("per-file stage `spread` reads `fit`")),
            "{errors:?}"
        );
    }

    #[test]
    fn input_in_a_gathering_stage_is_an_error() {
        let text = TEXT.replace(
            "inputs = [\"fit\", \"fit.extra\"]",
            "inputs = [\"fit\", \"fit.extra\"]\nparams = { label = \"from ${input}\" }",
        );
        let c = parse(&text, "a.parquet").unwrap();
        let errors = check(&c, &parse(&text, INPUT_PROBE).unwrap());
        assert_eq!(errors.len(), 1, "{errors:?}");
        assert!(errors[0].message.contains("stage `spread` runs once"));
        assert!(
            check(
                &parse(TEXT, "a").unwrap(),
                &parse(TEXT, INPUT_PROBE).unwrap()
            )
            .is_empty()
        );
    }

    #[test]
    fn the_pipeline_splits_into_a_per_file_and_a_gathering_part() {
        let c = parse(TEXT, "a.parquet").unwrap();
        let per_file = per_file_config(&c);
        let ids: Vec<&str> = per_file.stages.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(ids, ["read", "fit"]);
        let kept: Vec<(String, Option<String>)> = per_file
            .keep
            .iter()
            .map(|k| (k.stage.clone(), k.port.clone()))
            .collect();
        assert_eq!(
            kept,
            [
                ("read".into(), None),
                ("fit".into(), None),
                ("fit".into(), Some("extra".into()))
            ]
        );
        let gather = gather_config(&c, |id| format!("gathered {id}")).unwrap();
        let ids: Vec<(&str, &str)> = gather
            .stages
            .iter()
            .map(|s| (s.id.as_str(), s.kind.as_str()))
            .collect();
        assert_eq!(
            ids,
            [
                ("read", "gathered read"),
                ("fit", "gathered fit"),
                ("side", "side"),
                ("spread", "spread")
            ]
        );
        let ports = ["main".to_owned(), "extra".to_owned(), "other".to_owned()];
        assert!(!is_whole_result(&c, "fit", &ports, 0));
        assert!(!is_whole_result(&c, "fit", &ports, 1));
        assert!(!is_whole_result(&c, "read", &ports, 0));
        assert!(is_whole_result(&c, "fit", &ports, 2));
        // The first port named explicitly is the first port.
        let text = TEXT.replace(
            r#"inputs = ["fit", "fit.extra"]"#,
            r#"inputs = ["fit.main"]"#,
        );
        let c = parse(&text, "a.parquet").unwrap();
        assert!(!is_whole_result(&c, "fit", &ports, 0));
        assert!(is_whole_result(&c, "fit", &ports, 1));
    }
}
