//! The `Stage` trait every built-in and plugin stage implements, and what it tells the engine.

use std::collections::BTreeSet;
use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use arrow::datatypes::SchemaRef;

use crate::error::{PlanError, StageError};
use crate::table::Table;

/// Which columns of one input a stage reads, so that readers project only those.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Needs {
    /// Every column (the default, always correct).
    #[default]
    All,
    /// These columns, plus (when `passthrough`) whatever downstream stages need of the
    /// stage's outputs that it hands on unchanged from this input.
    Columns {
        columns: Vec<String>,
        passthrough: bool,
    },
}

/// A stage's answer to planning: one schema per output port, in the order of its doc's ports.
#[derive(Debug, Clone, Default)]
pub struct StagePlan {
    pub outputs: Vec<SchemaRef>,
    /// Per input; missing entries mean [`Needs::All`].
    pub needs: Vec<Needs>,
    /// True when the stage needs the whole series at once (detrend, Allan, RLS) rather than
    /// working batch by batch.
    pub whole_series: bool,
    /// Things the user should know that are not errors.
    pub warnings: Vec<String>,
}

impl StagePlan {
    pub fn new(outputs: Vec<SchemaRef>) -> Self {
        Self {
            outputs,
            ..Self::default()
        }
    }

    #[must_use]
    pub fn needs(mut self, needs: Vec<Needs>) -> Self {
        self.needs = needs;
        self
    }

    #[must_use]
    pub fn whole_series(mut self) -> Self {
        self.whole_series = true;
        self
    }

    #[must_use]
    pub fn warn(mut self, warning: impl Into<String>) -> Self {
        self.warnings.push(warning.into());
        self
    }
}

/// A typed processing step.
pub trait Stage: Send + Sync + Debug {
    /// Checks the input schemas and describes every output; reads no data.
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError>;
    /// Does the work on the input tables; returns one table per output port, each with exactly
    /// the schema the plan gave for that port.
    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError>;
    /// [`Stage::run`] on tables of its own: the engine calls this, and moves in each input
    /// this stage is the last to read (otherwise a clone sharing the buffers). A stage that
    /// makes new columns of the size of old ones may override it to write them into the old
    /// buffers ([`crate::owned_column`]), which it can do only for buffers no one else holds,
    /// and must check. The default borrows them for [`Stage::run`].
    fn run_owned(&self, inputs: Vec<Table>, ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        self.run(&inputs, ctx)
    }
}

/// What a stage may use while running.
#[derive(Debug)]
pub struct ExecCtx<'a> {
    pub stage_id: &'a str,
    pub batch_rows: usize,
    /// Per output port: the columns downstream stages read (`None` = all).
    pub demand: Vec<Option<BTreeSet<String>>>,
    /// Files given as inputs of this run; no stage may write to them.
    pub protected: &'a [PathBuf],
    pub(crate) warnings: &'a Mutex<Vec<String>>,
    pub(crate) notes: &'a Mutex<Vec<String>>,
    pub(crate) staged: &'a Mutex<Vec<(PathBuf, PathBuf)>>,
    /// The run's result directory (a staging directory renamed into place when the run
    /// succeeds); `None` outside a pipeline run.
    pub(crate) result_dir: Option<&'a Path>,
    /// Names handed out by [`ExecCtx::result_file`] in this run, to refuse duplicates.
    pub(crate) result_files: &'a Mutex<BTreeSet<String>>,
}

/// Where the warnings, notes, staged files and result-file names of an [`ExecCtx`] are
/// collected.
#[derive(Debug, Default)]
pub struct CtxSinks {
    warnings: Mutex<Vec<String>>,
    notes: Mutex<Vec<String>>,
    staged: Mutex<Vec<(PathBuf, PathBuf)>>,
    result_files: Mutex<BTreeSet<String>>,
}

impl CtxSinks {
    /// The warnings recorded so far.
    pub fn warnings(&self) -> Vec<String> {
        self.warnings.lock().expect("warnings lock").clone()
    }

    /// The notes recorded so far.
    pub fn notes(&self) -> Vec<String> {
        self.notes.lock().expect("notes lock").clone()
    }

    /// Files staged so far as (temporary path, target).
    pub fn staged(&self) -> Vec<(PathBuf, PathBuf)> {
        self.staged.lock().expect("staged lock").clone()
    }
}

impl<'a> ExecCtx<'a> {
    /// A context for running one stage outside a pipeline (tests, plugin hosts).
    pub fn new(
        stage_id: &'a str,
        batch_rows: usize,
        demand: Vec<Option<BTreeSet<String>>>,
        protected: &'a [PathBuf],
        sinks: &'a CtxSinks,
    ) -> Self {
        Self {
            stage_id,
            batch_rows,
            demand,
            protected,
            warnings: &sinks.warnings,
            notes: &sinks.notes,
            staged: &sinks.staged,
            result_dir: None,
            result_files: &sinks.result_files,
        }
    }

    /// The same context with a result directory, so [`ExecCtx::result_file`] works.
    #[must_use]
    pub fn with_result_dir(mut self, dir: &'a Path) -> Self {
        self.result_dir = Some(dir);
        self
    }
}

impl ExecCtx<'_> {
    /// Records a warning for the run report: something the user should look at (data
    /// dropped, a value not drawn, a fit that may not mean what it seems).
    pub fn warn(&self, message: impl Into<String>) {
        self.record(self.warnings, &message.into());
    }

    /// Records a note for the run report: what the stage did where the recipe left it a
    /// choice (the revolutions a spectrum used, rows a fit left out by design). Notes are
    /// reported apart from warnings, so that a warning keeps meaning that something is off.
    pub fn note(&self, message: impl Into<String>) {
        self.record(self.notes, &message.into());
    }

    /// Adds a message to a report list, prefixed with the stage id as every message is.
    fn record(&self, list: &Mutex<Vec<String>>, message: &str) {
        let msg = format!("{}: {message}", self.stage_id);
        list.lock().expect("report list lock").push(msg);
    }

    /// The columns demanded of all output ports together (`None` = all).
    pub fn demanded_columns(&self) -> Option<BTreeSet<String>> {
        let mut all = BTreeSet::new();
        for d in &self.demand {
            all.extend(d.as_ref()?.iter().cloned());
        }
        Some(all)
    }

    /// A temporary path to write `target` to; the engine renames it into place only if the
    /// whole run succeeds, so a failed run leaves no partial file.
    pub fn stage_file(&self, target: &Path) -> Result<PathBuf, StageError> {
        let target_abs = resolved(target).map_err(|e| StageError::io(target.display(), e))?;
        for p in self.protected {
            if resolved(p).is_ok_and(|a| a == target_abs) {
                return Err(StageError::data(format!(
                    "refusing to overwrite the input file {}",
                    target.display()
                )));
            }
        }
        let name = target
            .file_name()
            .ok_or_else(|| StageError::io(target.display(), "not a file path"))?
            .to_string_lossy();
        let tmp = target.with_file_name(format!(".{name}.sagnac-tmp-{}", std::process::id()));
        self.staged
            .lock()
            .expect("staged lock")
            .push((tmp.clone(), target.to_path_buf()));
        Ok(tmp)
    }
}

impl ExecCtx<'_> {
    /// The path of a file named `name` in the run's result directory (created if needed), for a
    /// stage that writes a result that is not a table (a plot). The directory is renamed into
    /// place only when the whole run succeeds, so a failed run leaves no partial file.
    ///
    /// Refuses names that are not a plain file name, that could be taken for the engine's own
    /// files (`summary.json`, `*.parquet`, hidden names), and names already handed out in
    /// this run.
    pub fn result_file(&self, name: &str) -> Result<PathBuf, StageError> {
        let Some(dir) = self.result_dir else {
            return Err(StageError::data(format!(
                "cannot write result file `{name}`: stage `{}` runs without a result directory (only a pipeline run has one)",
                self.stage_id
            )));
        };
        let plain = !name.is_empty()
            && !name.starts_with('.')
            && !name.contains(['/', '\\', '\0'])
            && Path::new(name).file_name() == Some(std::ffi::OsStr::new(name));
        if !plain {
            return Err(StageError::data(format!(
                "result file name `{name}` must be a plain file name (no path separators, not hidden, not `..`)"
            )));
        }
        if name == "summary.json" || name.ends_with(".parquet") {
            return Err(StageError::data(format!(
                "result file name `{name}` is reserved for result tables and summary.json"
            )));
        }
        if !self
            .result_files
            .lock()
            .expect("result files lock")
            .insert(name.to_owned())
        {
            return Err(StageError::data(format!(
                "result file `{name}` is written twice in this run; give the stages different file names"
            )));
        }
        std::fs::create_dir_all(dir).map_err(|e| StageError::io(dir.display(), e))?;
        Ok(dir.join(name))
    }
}

/// A path with `..`, `.` and symbolic links resolved as far as it exists (the file itself may not
/// exist yet), so two spellings of one file compare equal.
fn resolved(path: &Path) -> std::io::Result<PathBuf> {
    let abs = std::path::absolute(path)?;
    if let Ok(c) = abs.canonicalize() {
        return Ok(c);
    }
    match (abs.parent(), abs.file_name()) {
        (Some(parent), Some(name)) => Ok(parent
            .canonicalize()
            .unwrap_or_else(|_| parent.to_path_buf())
            .join(name)),
        _ => Ok(abs),
    }
}

/// What a factory may know when it creates a stage.
#[derive(Debug, Clone, Default)]
pub struct CreateCtx {
    /// Validating without input files: source stages must not open files whose path is unset,
    /// and plan against their documented default schema instead.
    pub offline: bool,
    /// Directory of the pipeline file.
    pub pipeline_dir: PathBuf,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_files_are_protected_under_any_spelling() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        let input = dir.path().join("in.parquet");
        std::fs::write(&input, b"data").unwrap();
        let protected = vec![input.clone()];
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("w", 16, vec![], &protected, &sinks);
        for spelling in [
            input.clone(),
            dir.path().join("sub/../in.parquet"),
            dir.path().join("./in.parquet"),
        ] {
            let e = ctx.stage_file(&spelling).unwrap_err();
            assert!(
                e.to_string()
                    .contains("refusing to overwrite the input file"),
                "{e}"
            );
        }
        let tmp = ctx.stage_file(&dir.path().join("sub/out.parquet")).unwrap();
        assert_eq!(
            sinks.staged(),
            vec![(tmp, dir.path().join("sub/out.parquet"))]
        );
    }

    #[test]
    fn result_files_are_plain_unique_names_in_the_result_dir() {
        let dir = tempfile::tempdir().unwrap();
        let results = dir.path().join("results");
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("plot", 16, vec![], &[], &sinks).with_result_dir(&results);
        assert_eq!(
            ctx.result_file("adev.svg").unwrap(),
            results.join("adev.svg")
        );
        assert!(
            results.is_dir(),
            "the result directory is created on demand"
        );
        let twice = ctx.result_file("adev.svg").unwrap_err().to_string();
        assert!(twice.contains("written twice"), "{twice}");
        for bad in [
            "",
            "..",
            ".",
            "../x.svg",
            "sub/x.svg",
            "a\\b.svg",
            ".hidden.svg",
        ] {
            let e = ctx.result_file(bad).unwrap_err().to_string();
            assert!(e.contains("plain file name"), "{bad}: {e}");
        }
        for reserved in ["summary.json", "adev.parquet"] {
            let e = ctx.result_file(reserved).unwrap_err().to_string();
            assert!(e.contains("reserved"), "{reserved}: {e}");
        }
    }

    #[test]
    fn result_files_need_a_pipeline_run() {
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("plot", 16, vec![], &[], &sinks);
        let e = ctx.result_file("adev.svg").unwrap_err().to_string();
        assert!(e.contains("without a result directory"), "{e}");
        assert!(e.contains("`plot`"), "{e}");
    }
}
