//! Runs a planned pipeline on the current rayon pool: stages of equal depth (independent
//! branches) run concurrently; a table carries on only the columns read downstream, and is
//! dropped as soon as its last consumer has run.

use std::collections::{BTreeMap, BTreeSet};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use rayon::prelude::*;

use crate::error::{RunError, StageError};
use crate::plan::{PlannedPipeline, PlannedStage};
use crate::stage::ExecCtx;
use crate::table::Table;

/// What a run produced. Files staged by `write` stages are renamed into place by
/// [`RunOutput::commit_files`] once everything else has succeeded.
#[derive(Debug)]
pub struct RunOutput {
    /// Result tables by name (`id` or `id.port`), in pipeline order.
    pub results: Vec<(String, Table)>,
    pub warnings: Vec<String>,
    /// What stages reported doing where the recipe left them a choice ([`ExecCtx::note`]).
    pub notes: Vec<String>,
    staged: Vec<(PathBuf, PathBuf)>,
}

impl RunOutput {
    /// The output of a run done elsewhere (a shard's stored per-file results), with no files
    /// staged.
    pub fn from_results(
        results: Vec<(String, Table)>,
        warnings: Vec<String>,
        notes: Vec<String>,
    ) -> Self {
        Self {
            results,
            warnings,
            notes,
            staged: Vec::new(),
        }
    }

    /// Moves staged files into place.
    pub fn commit_files(&mut self) -> Result<(), RunError> {
        for (tmp, target) in self.staged.drain(..) {
            std::fs::rename(&tmp, &target).map_err(|e| RunError::Output {
                path: target.display().to_string(),
                message: e.to_string(),
            })?;
        }
        Ok(())
    }

    /// Removes staged files (the run is abandoned).
    pub fn discard_files(&mut self) {
        for (tmp, _) in self.staged.drain(..) {
            let _ = std::fs::remove_file(tmp);
        }
    }
}

impl Drop for RunOutput {
    fn drop(&mut self) {
        self.discard_files();
    }
}

/// Observer of a run's progress (called from worker threads).
pub trait Progress: Sync {
    fn stage_started(&self, _stage: &str) {}
    fn stage_finished(&self, _stage: &str, _seconds: f64) {}
    /// A run failed: the warnings and notes its stages gave before it did (the error itself
    /// is the run's result). They often say why, and would otherwise be lost with the run.
    fn run_failed(&self, _warnings: &[String], _notes: &[String]) {}
}

/// No progress reporting.
#[derive(Debug, Clone, Copy)]
pub struct NoProgress;
impl Progress for NoProgress {}

/// Runs every stage. `protected` are the run's input files, which no stage may write.
/// Stages cannot write result files (plots) in such a run; see [`execute_into`].
pub fn execute(
    p: &PlannedPipeline,
    protected: &[PathBuf],
    batch_rows: usize,
    progress: &dyn Progress,
) -> Result<RunOutput, RunError> {
    execute_into(p, protected, batch_rows, None, progress)
}

/// [`execute`] with the run's result directory, where stages may write result files
/// ([`ExecCtx::result_file`]).
pub fn execute_into(
    p: &PlannedPipeline,
    protected: &[PathBuf],
    batch_rows: usize,
    result_dir: Option<&Path>,
    progress: &dyn Progress,
) -> Result<RunOutput, RunError> {
    let n = p.stages.len();
    let warnings = Mutex::new(p.warnings.clone());
    let notes = Mutex::new(Vec::new());
    let staged = Mutex::new(Vec::new());
    let result_files = Mutex::new(BTreeSet::new());
    // Per stage, its output tables by port once it has run; a port's table is dropped (set to
    // `None`) when its last consumer has run, unless it is a result. Per port, not per stage:
    // `sync` keeps its small `difference` as a result, and its main table (the whole
    // recording) must not live on with it.
    let outputs: Vec<Mutex<Vec<Option<Table>>>> = (0..n).map(|_| Mutex::new(Vec::new())).collect();
    let is_result =
        |node: usize, port: usize| p.results.iter().any(|r| r.node == node && r.port == port);
    let consumers: Vec<Vec<usize>> = (0..n)
        .map(|i| {
            (0..p.stages[i].port_names.len())
                .map(|port| {
                    p.stages
                        .iter()
                        .flat_map(|c| &c.inputs)
                        .filter(|e| e.from == i && e.port == port)
                        .count()
                })
                .collect()
        })
        .collect();
    let mut remaining = consumers.clone();
    let max_depth = p.graph.depth.iter().copied().max().unwrap_or(0);

    let result = (|| -> Result<(), RunError> {
        for level in 0..=max_depth {
            let nodes: Vec<usize> = p
                .graph
                .order
                .iter()
                .copied()
                .filter(|&i| p.graph.depth[i] == level)
                .collect();
            // Per stage of the level and input: whether the stage is the last to read that
            // table (no other stage of this level or a later one reads it, nor a later input
            // of the stage itself, and it is no result), so that it gets the table, not a clone.
            let mut level_reads: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
            for &i in &nodes {
                for e in &p.stages[i].inputs {
                    level_reads.entry((e.from, e.port)).or_default().push(i);
                }
            }
            let mut hand_over: Vec<Vec<bool>> = vec![Vec::new(); n];
            for &i in &nodes {
                let edges = &p.stages[i].inputs;
                hand_over[i] = edges
                    .iter()
                    .enumerate()
                    .map(|(j, e)| {
                        let key = (e.from, e.port);
                        let readers = &level_reads[&key];
                        !is_result(e.from, e.port)
                            && remaining[e.from][e.port] == readers.len()
                            && readers.iter().all(|&r| r == i)
                            && edges[j + 1..].iter().all(|l| (l.from, l.port) != key)
                    })
                    .collect();
            }
            let level_results: Vec<Result<(), RunError>> = nodes
                .par_iter()
                .map(|&i| {
                    let st = &p.stages[i];
                    let inputs: Vec<Table> = st
                        .inputs
                        .iter()
                        .zip(&hand_over[i])
                        .map(|(e, &last)| {
                            let mut slot = outputs[e.from].lock().expect("outputs lock");
                            let table = &mut slot[e.port];
                            if last { table.take() } else { table.clone() }
                                .expect("an input is kept until its last consumer has run")
                        })
                        .collect();
                    let ctx = ExecCtx {
                        stage_id: &st.id,
                        batch_rows,
                        demand: p.demand[i].clone(),
                        protected,
                        warnings: &warnings,
                        notes: &notes,
                        staged: &staged,
                        result_dir,
                        result_files: &result_files,
                    };
                    progress.stage_started(&st.id);
                    let start = std::time::Instant::now();
                    let out = only_demanded(run_stage(st, inputs, &ctx)?, &p.demand[i]);
                    progress.stage_finished(&st.id, start.elapsed().as_secs_f64());
                    let kept = out
                        .into_iter()
                        .enumerate()
                        .map(|(port, t)| {
                            (consumers[i].get(port).is_some_and(|&c| c > 0) || is_result(i, port))
                                .then_some(t)
                        })
                        .collect();
                    *outputs[i].lock().expect("outputs lock") = kept;
                    Ok(())
                })
                .collect();
            for r in level_results {
                r?;
            }
            // Drop tables whose consumers have all run, unless they are results.
            for &i in &nodes {
                for e in &p.stages[i].inputs {
                    remaining[e.from][e.port] -= 1;
                    if remaining[e.from][e.port] == 0 && !is_result(e.from, e.port) {
                        outputs[e.from].lock().expect("outputs lock")[e.port] = None;
                    }
                }
            }
        }
        Ok(())
    })();

    let mut out = RunOutput {
        results: Vec::new(),
        warnings: warnings.into_inner().expect("warnings lock"),
        notes: notes.into_inner().expect("notes lock"),
        staged: staged.into_inner().expect("staged lock"),
    };
    if result.is_err() {
        progress.run_failed(&out.warnings, &out.notes);
    }
    result?;
    for r in &p.results {
        let table = outputs[r.node].lock().expect("outputs lock")[r.port]
            .clone()
            .expect("a result is kept");
        out.results.push((r.name.clone(), table));
    }
    Ok(out)
}

fn run_stage(st: &PlannedStage, inputs: Vec<Table>, ctx: &ExecCtx) -> Result<Vec<Table>, RunError> {
    let outcome = catch_unwind(AssertUnwindSafe(|| st.stage.run_owned(inputs, ctx)));
    let tables = match outcome {
        Ok(Ok(t)) => t,
        Ok(Err(source)) => {
            return Err(RunError::Stage {
                stage: st.id.clone(),
                source,
            });
        }
        Err(panic) => {
            let message = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_owned());
            return Err(RunError::Panic {
                stage: st.id.clone(),
                message,
            });
        }
    };
    conform_to_plan(st, &ctx.demand, tables)
}

/// Each output without the columns no consumer reads (results keep all of theirs). A column
/// a stage hands on untouched would otherwise keep its buffer alive for as long as the table
/// that carries it, however far downstream, so that its memory could not serve the columns
/// later stages make.
fn only_demanded(tables: Vec<Table>, demand: &[Option<BTreeSet<String>>]) -> Vec<Table> {
    tables
        .into_iter()
        .zip(demand)
        .map(|(t, d)| {
            let Some(d) = d else { return t };
            let keep: Vec<usize> = (0..t.schema().fields().len())
                .filter(|&k| d.contains(t.schema().field(k).name()))
                .collect();
            if keep.len() == t.schema().fields().len() {
                return t;
            }
            t.project(&keep)
        })
        .collect()
}

/// Checks a stage's outputs against its plan and gives them the planned field metadata (so
/// units and sample rate are exactly what planning promised downstream stages).
fn conform_to_plan(
    st: &PlannedStage,
    demand: &[Option<BTreeSet<String>>],
    tables: Vec<Table>,
) -> Result<Vec<Table>, RunError> {
    let contract = |message: String| RunError::Contract {
        stage: st.id.clone(),
        message,
    };
    let targets =
        check_outputs(&st.plan.outputs, &st.port_names, demand, &tables).map_err(contract)?;
    tables
        .into_iter()
        .zip(targets)
        .map(|(t, target)| {
            if t.schema() == &target {
                return Ok(t);
            }
            let batches = t
                .batches()
                .iter()
                .map(|b| RecordBatch::try_new(target.clone(), b.columns().to_vec()))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| contract(e.to_string()))?;
            Table::new(target, batches).map_err(|e| contract(e.to_string()))
        })
        .collect()
}

/// Checks outputs against the planned schema of each port and returns the schema each table
/// must carry: the planned one, or its projection on the columns present.
///
/// An output may leave out planned columns that no consumer demanded (a reader projects only
/// what is read), but every demanded column must be there, and every column present must
/// have the planned name and type, in the planned order.
pub fn check_outputs(
    planned: &[SchemaRef],
    port_names: &[String],
    demand: &[Option<BTreeSet<String>>],
    tables: &[Table],
) -> Result<Vec<SchemaRef>, String> {
    if tables.len() != planned.len() {
        return Err(format!(
            "returned {} tables, planned {}",
            tables.len(),
            planned.len()
        ));
    }
    tables
        .iter()
        .zip(planned)
        .enumerate()
        .map(|(port, (t, planned))| {
            let got = t.schema();
            let show = |s: &arrow::datatypes::Schema| {
                s.fields()
                    .iter()
                    .map(|f| format!("{}: {}", f.name(), f.data_type()))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let mismatch = || {
                format!(
                    "output port `{}` has columns [{}], planned [{}]",
                    port_names.get(port).map_or("?", String::as_str),
                    show(got),
                    show(planned)
                )
            };
            let mut indices = Vec::with_capacity(got.fields().len());
            for f in got.fields() {
                match planned.index_of(f.name()) {
                    Ok(i) if planned.field(i).data_type() == f.data_type() => indices.push(i),
                    _ => return Err(mismatch()),
                }
            }
            let complete = indices.len() == planned.fields().len();
            let demanded_present = match demand.get(port).and_then(Option::as_ref) {
                None => complete,
                Some(d) => d.iter().all(|c| got.field_with_name(c).is_ok()),
            };
            if !demanded_present || indices.windows(2).any(|w| w[0] >= w[1]) {
                return Err(mismatch());
            }
            if complete {
                Ok(planned.clone())
            } else {
                Ok(Arc::new(
                    planned.project(&indices).map_err(|e| e.to_string())?,
                ))
            }
        })
        .collect()
}

impl From<(String, StageError)> for RunError {
    fn from((stage, source): (String, StageError)) -> Self {
        RunError::Stage { stage, source }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};

    use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
    use serde::Deserialize;

    use super::*;
    use crate::config::{UnsetVars, parse_pipeline};
    use crate::diagnostic::SourceFile;
    use crate::plan::plan_pipeline;
    use crate::registry::{ParamDoc, PortDoc, Registry, StageDoc, TypedFactory};
    use crate::stage::{CreateCtx, Needs, Stage, StagePlan};
    use crate::table::f64_array;

    /// Source of `n` rows of `x = 0, 1, 2, ...`.
    #[derive(Debug)]
    struct Count {
        n: usize,
    }
    /// Adds 1 to `x`; `lie = true` returns a column the plan did not promise.
    #[derive(Debug)]
    struct AddOne {
        lie: bool,
        running: Arc<AtomicUsize>,
        peak: Arc<AtomicUsize>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct CountParams {
        n: usize,
    }
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct EmptyParams {}
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct AddParams {
        #[serde(default)]
        lie: bool,
    }

    fn schema(name: &str) -> SchemaRef {
        Arc::new(Schema::new(vec![Field::new(
            name,
            DataType::Float64,
            false,
        )]))
    }

    impl Stage for Count {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(StagePlan::new(vec![schema("x")]))
        }
        fn run(&self, _: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            let col = f64_array((0..self.n).map(|i| i as f64).collect());
            Ok(vec![Table::from_columns(
                schema("x"),
                &[col],
                ctx.batch_rows,
            )?])
        }
    }

    /// The plan of a stage that reads `x` and makes `x`.
    fn reads_x() -> StagePlan {
        StagePlan::new(vec![schema("x")]).needs(vec![Needs::Columns {
            columns: vec!["x".into()],
            passthrough: false,
        }])
    }

    impl Stage for AddOne {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(reads_x())
        }
        fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            let now = self.running.fetch_add(1, Ordering::SeqCst) + 1;
            self.peak.fetch_max(now, Ordering::SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(50));
            self.running.fetch_sub(1, Ordering::SeqCst);
            let x = inputs[0].f64_values("x")?;
            let name = if self.lie { "y" } else { "x" };
            let col = f64_array(x.iter().map(|v| v + 1.0).collect());
            Ok(vec![Table::from_columns(
                schema(name),
                &[col],
                ctx.batch_rows,
            )?])
        }
    }

    /// Source of two columns, `x` and `y`.
    #[derive(Debug)]
    struct Pair;
    /// Reads `x` and reports (as a warning) the columns its input has.
    #[derive(Debug)]
    struct Look;

    fn pair_schema() -> SchemaRef {
        Arc::new(Schema::new(vec![
            Field::new("x", DataType::Float64, false),
            Field::new("y", DataType::Float64, false),
        ]))
    }

    impl Stage for Pair {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(StagePlan::new(vec![pair_schema()]))
        }
        fn run(&self, _: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            let cols = [f64_array(vec![1.0, 2.0]), f64_array(vec![3.0, 4.0])];
            Ok(vec![Table::from_columns(
                pair_schema(),
                &cols,
                ctx.batch_rows,
            )?])
        }
    }

    /// The names of a table's columns, comma-separated.
    fn column_names(table: &Table) -> String {
        let names: Vec<&str> = table
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        names.join(",")
    }

    impl Stage for Look {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(reads_x())
        }
        fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            ctx.warn(column_names(&inputs[0]));
            Ok(vec![Table::from_columns(
                schema("x"),
                &[inputs[0].column("x")?],
                ctx.batch_rows,
            )?])
        }
    }

    fn doc(kind: &str, params: Vec<ParamDoc>, inputs: usize) -> StageDoc {
        StageDoc {
            kind: kind.into(),
            summary: String::new(),
            params,
            inputs: (0..inputs)
                .map(|i| PortDoc::new(&format!("in{i}"), ""))
                .collect(),
            optional_inputs: 0,
            outputs: vec![PortDoc::new("main", "")],
            example: String::new(),
        }
    }

    fn registry(peak: &Arc<AtomicUsize>) -> Registry {
        let mut r = Registry::new();
        r.register(TypedFactory::new(
            doc("count", vec![ParamDoc::required("n", "integer", "")], 0),
            |p: CountParams, _: &CreateCtx| Ok(Box::new(Count { n: p.n }) as Box<dyn Stage>),
        ))
        .unwrap();
        r.register(TypedFactory::new(
            doc("pair", vec![], 0),
            |_: EmptyParams, _: &CreateCtx| Ok(Box::new(Pair) as Box<dyn Stage>),
        ))
        .unwrap();
        r.register(TypedFactory::new(
            doc("look", vec![], 1),
            |_: EmptyParams, _: &CreateCtx| Ok(Box::new(Look) as Box<dyn Stage>),
        ))
        .unwrap();
        let running = Arc::new(AtomicUsize::new(0));
        let peak = peak.clone();
        r.register(TypedFactory::new(
            doc(
                "add_one",
                vec![ParamDoc::optional("lie", "bool", "false", "")],
                1,
            ),
            move |p: AddParams, _: &CreateCtx| {
                Ok(Box::new(AddOne {
                    lie: p.lie,
                    running: running.clone(),
                    peak: peak.clone(),
                }) as Box<dyn Stage>)
            },
        ))
        .unwrap();
        r
    }

    /// Plans `text` against `reg` and runs it (batches of 4 rows).
    fn run_with(reg: &Registry, text: &str) -> Result<RunOutput, RunError> {
        let config =
            parse_pipeline(&SourceFile::new("t.toml", text), &[], UnsetVars::Error).unwrap();
        let planned = plan_pipeline(config, reg, &CreateCtx::default()).unwrap();
        execute(&planned, &[], 4, &NoProgress)
    }

    fn run(text: &str, threads: usize) -> (Result<RunOutput, RunError>, usize) {
        let peak = Arc::new(AtomicUsize::new(0));
        let reg = registry(&peak);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let out = pool.install(|| run_with(&reg, text));
        (out, peak.load(Ordering::SeqCst))
    }

    const BRANCHES: &str = "version = 1\n[stages.src]\ntype = \"count\"\nparams = { n = 10 }\n\
        [stages.a]\ntype = \"add_one\"\ninputs = [\"src\"]\n\
        [stages.b]\ntype = \"add_one\"\ninputs = [\"src\"]\n\
        [stages.c]\ntype = \"add_one\"\ninputs = [\"a\"]\n";

    #[test]
    fn unconsumed_outputs_are_results_in_pipeline_order() {
        let (out, _) = run(BRANCHES, 2);
        let out = out.unwrap();
        let names: Vec<&str> = out.results.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["b", "c"]);
        assert_eq!(out.results[1].1.f64_values("x").unwrap()[9], 11.0);
        assert_eq!(
            out.results[0].1.batches().len(),
            3,
            "tables are chunked by batch_rows"
        );
    }

    #[test]
    fn independent_branches_run_concurrently() {
        let (_, peak) = run(BRANCHES, 2);
        assert_eq!(peak, 2, "a and b should overlap on two threads");
        let (_, peak) = run(BRANCHES, 1);
        assert_eq!(peak, 1);
    }

    #[test]
    fn a_table_goes_on_with_only_the_columns_read_downstream_unless_it_is_a_result() {
        let text = "version = 1\n[stages.src]\ntype = \"pair\"\n\
            [stages.look]\ntype = \"look\"\ninputs = [\"src\"]\n";
        let (out, _) = run(text, 1);
        assert_eq!(out.unwrap().warnings, ["look: x"], "`y` is read by no one");
        let kept = format!("{text}[results]\nkeep = [\"src\", \"look\"]\n");
        let (out, _) = run(&kept, 1);
        let out = out.unwrap();
        assert_eq!(out.warnings, ["look: x,y"]);
        let src = &out.results.iter().find(|(n, _)| n == "src").unwrap().1;
        assert_eq!(
            src.f64_values("y").unwrap(),
            [3.0, 4.0],
            "a result keeps every column"
        );
    }

    /// Hands its input on unchanged and makes a side port `rows` (its row count, column `n`);
    /// reports (as a warning) the columns its input has.
    #[derive(Debug)]
    struct Tee;

    impl Stage for Tee {
        fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(
                StagePlan::new(vec![inputs[0].clone(), schema("n")]).needs(vec![Needs::Columns {
                    columns: vec![],
                    passthrough: true,
                }]),
            )
        }
        fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            ctx.warn(column_names(&inputs[0]));
            let n = f64_array(vec![inputs[0].num_rows() as f64]);
            Ok(vec![
                inputs[0].clone(),
                Table::from_columns(schema("n"), &[n], ctx.batch_rows)?,
            ])
        }
    }

    #[test]
    fn a_side_port_kept_as_a_result_does_not_make_a_stage_demand_every_input_column() {
        let peak = Arc::new(AtomicUsize::new(0));
        let mut reg = registry(&peak);
        let mut tee = doc("tee", vec![], 1);
        tee.outputs = vec![PortDoc::new("main", ""), PortDoc::new("rows", "")];
        reg.register(TypedFactory::new(tee, |_: EmptyParams, _: &CreateCtx| {
            Ok(Box::new(Tee) as Box<dyn Stage>)
        }))
        .unwrap();
        let warnings = |text: &str| run_with(&reg, text).unwrap().warnings.clone();
        // `tee.rows` is a result (no one reads it); only `x` is read of what `tee` hands on.
        let text = "version = 1\n[stages.src]\ntype = \"pair\"\n\
            [stages.tee]\ntype = \"tee\"\ninputs = [\"src\"]\n\
            [stages.look]\ntype = \"look\"\ninputs = [\"tee\"]\n";
        assert_eq!(warnings(text), ["tee: x", "look: x"]);
        // Kept whole, `tee.main` needs every column of `src`.
        let kept = format!("{text}[results]\nkeep = [\"tee\", \"look\"]\n");
        assert_eq!(warnings(&kept), ["tee: x,y", "look: x,y"]);
    }

    /// Source with two ports, `main` and `side` (each one column `x`), that keeps a handle on
    /// `main`'s buffer so that a later stage can count who else still holds it.
    #[derive(Debug)]
    struct TwoPorts {
        main: Arc<Mutex<Option<arrow::buffer::Buffer>>>,
    }
    /// Reports (as a warning) how many holders `TwoPorts`' `main` buffer has besides itself.
    #[derive(Debug)]
    struct Holders {
        main: Arc<Mutex<Option<arrow::buffer::Buffer>>>,
    }

    impl Stage for TwoPorts {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(StagePlan::new(vec![schema("x"), schema("x")]))
        }
        fn run(&self, _: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            let main = f64_array((0..8).map(f64::from).collect());
            *self.main.lock().unwrap() = Some(main.to_data().buffers()[0].clone());
            let side = f64_array(vec![0.5]);
            Ok(vec![
                Table::from_columns(schema("x"), &[main], ctx.batch_rows)?,
                Table::from_columns(schema("x"), &[side], ctx.batch_rows)?,
            ])
        }
    }

    impl Stage for Holders {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(reads_x())
        }
        fn run(&self, _: &[Table], _: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            let held = self.main.lock().unwrap().as_ref().unwrap().strong_count() - 1;
            Err(crate::StageError::data(format!("held {held}")))
        }
    }

    #[test]
    fn an_output_port_is_dropped_after_its_last_consumer_though_another_port_is_a_result() {
        let peak = Arc::new(AtomicUsize::new(0));
        let mut reg = registry(&peak);
        let main = Arc::new(Mutex::new(None));
        let (m1, m2) = (main.clone(), main.clone());
        let mut two = doc("two_ports", vec![], 0);
        two.outputs = vec![PortDoc::new("main", ""), PortDoc::new("side", "")];
        reg.register(TypedFactory::new(
            two,
            move |_: EmptyParams, _: &CreateCtx| {
                Ok(Box::new(TwoPorts { main: m1.clone() }) as Box<dyn Stage>)
            },
        ))
        .unwrap();
        reg.register(TypedFactory::new(
            doc("holders", vec![], 1),
            move |_: EmptyParams, _: &CreateCtx| {
                Ok(Box::new(Holders { main: m2.clone() }) as Box<dyn Stage>)
            },
        ))
        .unwrap();
        // `a` reads `src.main` at level 1, `look` counts its holders at level 3.
        let held_with = |keep: &str| {
            let text = format!(
                "version = 1\n[stages.src]\ntype = \"two_ports\"\n\
                 [stages.a]\ntype = \"add_one\"\ninputs = [\"src\"]\n\
                 [stages.a2]\ntype = \"add_one\"\ninputs = [\"a\"]\n\
                 [stages.look]\ntype = \"holders\"\ninputs = [\"a2\"]\n\
                 [results]\nkeep = [{keep}]\n"
            );
            let err = run_with(&reg, &text).unwrap_err().to_string();
            err.rsplit("held ")
                .next()
                .unwrap()
                .trim()
                .parse::<usize>()
                .unwrap()
        };
        assert_eq!(
            held_with("\"src.side\", \"look\""),
            0,
            "`src.main` outlived its last consumer"
        );
        assert!(
            held_with("\"src\", \"src.side\", \"look\"") > 0,
            "a result is kept (and the count sees it)"
        );
    }

    /// Reports (as an error) whether it could take its input's `x` buffer for itself.
    #[derive(Debug)]
    struct Taker;

    impl Stage for Taker {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(reads_x())
        }
        fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            self.run_owned(inputs.to_vec(), ctx)
        }
        fn run_owned(
            &self,
            inputs: Vec<Table>,
            _: &ExecCtx,
        ) -> Result<Vec<Table>, crate::StageError> {
            let mut parts = inputs.into_iter().next().unwrap().into_column_chunks();
            let taken = parts.take("x")?.is_ok();
            Err(crate::StageError::data(format!("taken {taken}")))
        }
    }

    #[test]
    fn the_last_reader_of_a_table_gets_it_and_others_a_clone() {
        let peak = Arc::new(AtomicUsize::new(0));
        let mut reg = registry(&peak);
        reg.register(TypedFactory::new(
            doc("look2", vec![], 2),
            |_: EmptyParams, _: &CreateCtx| Ok(Box::new(Look) as Box<dyn Stage>),
        ))
        .unwrap();
        reg.register(TypedFactory::new(
            doc("taker", vec![], 1),
            |_: EmptyParams, _: &CreateCtx| Ok(Box::new(Taker) as Box<dyn Stage>),
        ))
        .unwrap();
        let taken = |rest: &str| {
            let text = format!(
                "version = 1\n[stages.src]\ntype = \"count\"\nparams = {{ n = 10 }}\n\
                 [stages.t]\ntype = \"taker\"\ninputs = [\"src\"]\n{rest}"
            );
            let err = run_with(&reg, &text).unwrap_err().to_string();
            err.ends_with("taken true")
        };
        assert!(taken(""), "the only reader");
        assert!(
            !taken("[stages.b]\ntype = \"add_one\"\ninputs = [\"src\"]\n"),
            "another reader at the same level"
        );
        assert!(
            !taken(
                "[stages.b]\ntype = \"add_one\"\ninputs = [\"t\"]\n\
                 [stages.c]\ntype = \"look2\"\ninputs = [\"b\", \"src\"]\n"
            ),
            "a later reader"
        );
        assert!(!taken("[results]\nkeep = [\"src\", \"t\"]\n"), "a result");
    }

    #[test]
    fn an_output_that_breaks_the_plan_is_an_internal_error() {
        let text = "version = 1\n[stages.src]\ntype = \"count\"\nparams = { n = 3 }\n\
            [stages.a]\ntype = \"add_one\"\ninputs = [\"src\"]\nparams = { lie = true }\n";
        let (out, _) = run(text, 1);
        let err = out.unwrap_err().to_string();
        assert!(err.contains("internal error in stage `a`"), "{err}");
        assert!(err.contains("planned [x: Float64]"), "{err}");
    }

    #[test]
    fn a_repeat_feeds_each_pass_the_one_before_and_keeps_only_the_last_unless_asked() {
        let text = "version = 1\n[vars]\npasses = 3\n\
            [stages.src]\ntype = \"count\"\nparams = { n = 10 }\n\
            [stages.step]\ntype = \"add_one\"\ninputs = [\"current\"]\n\
            [repeat.pass]\ntimes = \"${passes}\"\nstages = [\"step\"]\n\
            carry = { current = { first = \"src\", then = \"step\" } }\n";
        let (out, _) = run(text, 2);
        let out = out.unwrap();
        let names: Vec<&str> = out.results.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            ["step"],
            "earlier passes are not results by themselves"
        );
        assert_eq!(out.results[0].1.f64_values("x").unwrap()[9], 12.0);
        let kept = format!("{text}[results]\nkeep = [\"step#1\", \"step\"]\n");
        let (out, _) = run(&kept, 1);
        let out = out.unwrap();
        let names: Vec<&str> = out.results.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["step#1", "step"]);
        assert_eq!(out.results[0].1.f64_values("x").unwrap()[9], 10.0);
    }

    #[test]
    fn a_bad_param_in_a_repeated_stage_is_reported_once() {
        let text = "version = 1\n\
            [stages.src]\ntype = \"count\"\nparams = { n = 10 }\n\
            [stages.step]\ntype = \"add_one\"\ninputs = [\"current\"]\nparams = { lie = 3 }\n\
            [repeat.pass]\ntimes = 4\nstages = [\"step\"]\n\
            carry = { current = { first = \"src\", then = \"step\" } }\n";
        let peak = Arc::new(AtomicUsize::new(0));
        let reg = registry(&peak);
        let config =
            parse_pipeline(&SourceFile::new("t.toml", text), &[], UnsetVars::Error).unwrap();
        let err = plan_pipeline(config, &reg, &CreateCtx::default()).unwrap_err();
        assert_eq!(err.0.len(), 1, "{err}");
        assert!(err.to_string().contains("stage `step` (add_one)"), "{err}");
    }
}
