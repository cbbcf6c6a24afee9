//! Typed planning of a whole pipeline before any data is read: stage creation from params,
//! graph checks, schema propagation and the columns each reader must project.

use std::collections::BTreeSet;

use arrow::datatypes::SchemaRef;

use crate::config::{PipelineConfig, StageConfig};
use crate::diagnostic::{Diagnostic, Diagnostics, did_you_mean};
use crate::error::{ParamError, PlanError};
use crate::graph::{Edge, Graph, build_graph};
use crate::registry::{Registry, StageDoc};
use crate::stage::{CreateCtx, Needs, Stage, StagePlan};

/// A stage ready to run.
#[derive(Debug)]
pub struct PlannedStage {
    pub id: String,
    pub kind: String,
    pub stage: Box<dyn Stage>,
    pub inputs: Vec<Edge>,
    pub plan: StagePlan,
    pub port_names: Vec<String>,
}

/// An output written as a result: `name` is `id` for a first port, else `id.port`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResultRef {
    pub node: usize,
    pub port: usize,
    pub name: String,
}

/// A pipeline whose every stage has been planned.
#[derive(Debug)]
pub struct PlannedPipeline {
    pub config: PipelineConfig,
    pub stages: Vec<PlannedStage>,
    pub graph: Graph,
    pub results: Vec<ResultRef>,
    /// Per stage and output port: the columns consumers read (`None` = all).
    pub demand: Vec<Vec<Option<BTreeSet<String>>>>,
    pub warnings: Vec<String>,
}

/// Plans a pipeline; every problem of the whole file is returned at once.
pub fn plan_pipeline(
    config: PipelineConfig,
    registry: &Registry,
    ctx: &CreateCtx,
) -> Result<PlannedPipeline, Diagnostics> {
    let src = config.source.clone();
    let mut errors: Vec<Diagnostic> = Vec::new();
    let mut docs: Vec<Option<&StageDoc>> = Vec::with_capacity(config.stages.len());
    let mut created: Vec<Option<Box<dyn Stage>>> = Vec::with_capacity(config.stages.len());

    for sc in &config.stages {
        // The passes of a repeat share their type and params: their problems are the first
        // pass's.
        let first_pass = sc.pass.as_ref().is_none_or(|p| p.index == 1);
        let Some(factory) = registry.get(&sc.kind) else {
            if !first_pass {
                docs.push(None);
                created.push(None);
                continue;
            }
            let mut d = Diagnostic::new(format!("unknown stage type `{}`", sc.kind))
                .at(&src, sc.kind_span.clone());
            d = match did_you_mean(&sc.kind, registry.kinds()) {
                Some(s) => d.label(format!("did you mean `{s}`?")),
                None => d.note("`sagnac stages` lists the stage types"),
            };
            errors.push(d);
            docs.push(None);
            created.push(None);
            continue;
        };
        let doc = factory.doc();
        docs.push(Some(doc));
        let key_errors = check_param_keys(sc, doc, &src);
        if !key_errors.is_empty() {
            if first_pass {
                errors.extend(key_errors);
            }
            created.push(None);
            continue;
        }
        match factory.create(&sc.params, ctx) {
            Ok(stage) => created.push(Some(stage)),
            Err(errs) => {
                if first_pass {
                    errors.extend(
                        errs.into_iter()
                            .map(|e| param_diagnostic(sc, doc, &e, &src)),
                    );
                }
                created.push(None);
            }
        }
    }

    let graph = match build_graph(&config, &docs) {
        Ok(g) => Some(g),
        Err(errs) => {
            errors.extend(errs);
            None
        }
    };

    for keep in &config.keep {
        match config.stages.iter().position(|s| s.id == keep.stage) {
            None => errors.push(
                Diagnostic::new(format!(
                    "`[results] keep` names unknown stage `{}`",
                    keep.stage
                ))
                .at(&src, keep.span.clone()),
            ),
            Some(i) => {
                if let Some(doc) = docs[i]
                    && doc.port_index(keep.port.as_deref()).is_none()
                {
                    errors.push(
                        Diagnostic::new(format!(
                            "stage `{}` has no output port `{}`",
                            keep.stage,
                            keep.port.as_deref().unwrap_or("")
                        ))
                        .at(&src, keep.span.clone()),
                    );
                }
            }
        }
    }

    let Some(graph) = graph else {
        return Err(Diagnostics(errors));
    };

    // Schema propagation in topological order; a stage whose inputs failed is skipped so one
    // mistake is reported once, not again by every stage downstream.
    let n = config.stages.len();
    let mut plans: Vec<Option<StagePlan>> = vec![None; n];
    let mut warnings = Vec::new();
    for &i in &graph.order {
        let (Some(stage), Some(doc)) = (&created[i], docs[i]) else {
            continue;
        };
        let mut schemas: Vec<SchemaRef> = Vec::new();
        let mut ready = true;
        for e in &graph.inputs[i] {
            match &plans[e.from] {
                Some(p) => schemas.push(p.outputs[e.port].clone()),
                None => ready = false,
            }
        }
        if !ready {
            continue;
        }
        let sc = &config.stages[i];
        match stage.plan(&schemas) {
            Ok(plan) => {
                if plan.outputs.len() != doc.outputs.len() {
                    errors.push(Diagnostic::new(format!(
                        "internal error: stage type `{}` planned {} outputs but documents {}",
                        doc.kind,
                        plan.outputs.len(),
                        doc.outputs.len()
                    )));
                    continue;
                }
                warnings.extend(plan.warnings.iter().map(|w| format!("{}: {w}", sc.id)));
                plans[i] = Some(plan);
            }
            Err(e) => {
                for err in e.flatten() {
                    errors.push(plan_diagnostic(sc, &err, &src));
                }
            }
        }
    }
    if !errors.is_empty() {
        return Err(Diagnostics(errors));
    }

    let mut stages = Vec::with_capacity(n);
    for (i, (stage, plan)) in created.into_iter().zip(plans).enumerate() {
        let sc = &config.stages[i];
        let doc = docs[i].expect("planned stages have docs");
        stages.push(PlannedStage {
            id: sc.id.clone(),
            kind: sc.kind.clone(),
            stage: stage.expect("planned stages were created"),
            inputs: graph.inputs[i].clone(),
            plan: plan.expect("every stage planned"),
            port_names: doc.outputs.iter().map(|o| o.name.clone()).collect(),
        });
    }

    let results = result_refs(&config, &stages, &graph);
    let demand = demand(&stages, &graph, &results);
    Ok(PlannedPipeline {
        config,
        stages,
        graph,
        results,
        demand,
        warnings,
    })
}

fn check_param_keys(
    sc: &StageConfig,
    doc: &StageDoc,
    src: &crate::diagnostic::SourceFile,
) -> Vec<Diagnostic> {
    let mut errors = Vec::new();
    let known: Vec<&str> = doc.params.iter().map(|p| p.name.as_str()).collect();
    for key in sc.params.keys() {
        if !known.contains(&key) {
            let mut d = Diagnostic::new(format!(
                "unknown parameter `{key}` for stage `{}` ({})",
                sc.id, doc.kind
            ))
            .at(src, sc.params.key_span(key));
            d = match did_you_mean(key, known.iter().copied()) {
                Some(s) => d.label(format!("did you mean `{s}`?")),
                None => d.note(if known.is_empty() {
                    format!("`{}` takes no parameters", doc.kind)
                } else {
                    format!("parameters of `{}`: {}", doc.kind, known.join(", "))
                }),
            };
            errors.push(d);
        }
    }
    // A misspelt required parameter is reported once, as the unknown key with its suggestion.
    let misspelt: Vec<&str> = sc
        .params
        .keys()
        .filter(|k| !known.contains(k))
        .filter_map(|k| did_you_mean(k, known.iter().copied()))
        .collect();
    for p in &doc.params {
        if p.default.is_none()
            && !sc.params.table.contains_key(&p.name)
            && !misspelt.contains(&p.name.as_str())
        {
            errors.push(
                Diagnostic::new(format!(
                    "stage `{}` ({}) is missing parameter `{}`",
                    sc.id, doc.kind, p.name
                ))
                .at(src, sc.params.span.clone())
                .note(format!("`{}` ({}): {}", p.name, p.ty, p.doc)),
            );
        }
    }
    errors
}

fn param_diagnostic(
    sc: &StageConfig,
    doc: &StageDoc,
    e: &ParamError,
    src: &crate::diagnostic::SourceFile,
) -> Diagnostic {
    let top = e.path.split(['.', '[']).next().unwrap_or("");
    let mut d = Diagnostic::new(format!(
        "invalid parameter{} for stage `{}` ({}): {}",
        if e.path.is_empty() {
            String::new()
        } else {
            format!(" `{}`", e.path)
        },
        // The passes of a repeat share the params written for the stage in the file.
        sc.pass.as_ref().map_or(&sc.id, |p| &p.stage),
        doc.kind,
        e.message
    ))
    .at(src, sc.params.span_of(&e.path));
    if let Some(p) = doc.params.iter().find(|p| p.name == top) {
        d = d.note(format!("`{}` is {}: {}", p.name, p.ty, p.doc));
    }
    d
}

fn plan_diagnostic(
    sc: &StageConfig,
    e: &PlanError,
    src: &crate::diagnostic::SourceFile,
) -> Diagnostic {
    let span = match e.param() {
        Some(p) => sc.params.span_of(p),
        None => sc.kind_span.clone(),
    };
    Diagnostic::new(format!("stage `{}` ({}): {e}", sc.id, sc.kind)).at(src, span)
}

fn result_refs(config: &PipelineConfig, stages: &[PlannedStage], graph: &Graph) -> Vec<ResultRef> {
    let name = |node: usize, port: usize| {
        if port == 0 {
            stages[node].id.clone()
        } else {
            format!("{}.{}", stages[node].id, stages[node].port_names[port])
        }
    };
    let mut out: Vec<ResultRef> = Vec::new();
    for (node, st) in stages.iter().enumerate() {
        // What an earlier pass of a repeat leaves unread is the last pass's business: only
        // `keep` makes it a result (`id#k`).
        if config.stages[node]
            .pass
            .as_ref()
            .is_some_and(|p| p.index < p.of)
        {
            continue;
        }
        for port in 0..st.port_names.len() {
            if graph.consumers(node, port).is_empty() {
                out.push(ResultRef {
                    node,
                    port,
                    name: name(node, port),
                });
            }
        }
    }
    for keep in &config.keep {
        if let Some(node) = stages.iter().position(|s| s.id == keep.stage) {
            let port = match &keep.port {
                None => 0,
                Some(p) => stages[node]
                    .port_names
                    .iter()
                    .position(|x| x == p)
                    .unwrap_or(0),
            };
            if !out.iter().any(|r| r.node == node && r.port == port) {
                out.push(ResultRef {
                    node,
                    port,
                    name: name(node, port),
                });
            }
        }
    }
    out.sort_by_key(|r| (graph.order.iter().position(|&o| o == r.node), r.port));
    out
}

/// Backward pass: what each output port must provide.
fn demand(
    stages: &[PlannedStage],
    graph: &Graph,
    results: &[ResultRef],
) -> Vec<Vec<Option<BTreeSet<String>>>> {
    let mut demand: Vec<Vec<Option<BTreeSet<String>>>> = stages
        .iter()
        .map(|s| vec![Some(BTreeSet::new()); s.port_names.len()])
        .collect();
    // A result is kept whole: every column of its port, by name (not `None`, "whatever the
    // input has", which through a stage that hands columns on would make every column of that
    // stage's input demanded because of a side port of its own, such as `detrend.trend`).
    for r in results {
        demand[r.node][r.port] = Some(
            stages[r.node].plan.outputs[r.port]
                .fields()
                .iter()
                .map(|f| f.name().clone())
                .collect(),
        );
    }
    for &node in graph.order.iter().rev() {
        let own: Vec<Option<BTreeSet<String>>> = demand[node].clone();
        let downstream_all: Option<BTreeSet<String>> =
            own.iter().try_fold(BTreeSet::new(), |mut acc, d| {
                acc.extend(d.as_ref()?.iter().cloned());
                Some(acc)
            });
        for (slot, e) in stages[node].inputs.iter().enumerate() {
            let need = stages[node]
                .plan
                .needs
                .get(slot)
                .cloned()
                .unwrap_or_default();
            let want: Option<BTreeSet<String>> = match need {
                Needs::All => None,
                Needs::Columns {
                    columns,
                    passthrough,
                } => {
                    let mut set: BTreeSet<String> = columns.into_iter().collect();
                    if passthrough {
                        match &downstream_all {
                            None => None,
                            Some(d) => {
                                let input_schema = &stages[e.from].plan.outputs[e.port];
                                set.extend(
                                    d.iter()
                                        .filter(|c| input_schema.field_with_name(c).is_ok())
                                        .cloned(),
                                );
                                Some(set)
                            }
                        }
                    } else {
                        Some(set)
                    }
                }
            };
            let slot_demand = &mut demand[e.from][e.port];
            *slot_demand = match (slot_demand.take(), want) {
                (Some(mut a), Some(b)) => {
                    a.extend(b);
                    Some(a)
                }
                _ => None,
            };
        }
    }
    demand
}
