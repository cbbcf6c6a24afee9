//! The stage DAG: edges from `inputs`, topological order, cycle detection with the cycle's path.

use std::collections::HashMap;

use crate::config::PipelineConfig;
use crate::diagnostic::{Diagnostic, did_you_mean};
use crate::registry::StageDoc;

/// An edge into a stage: output `port` of stage `from`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    pub from: usize,
    pub port: usize,
}

/// The graph of a pipeline; nodes are indices into `config.stages`.
#[derive(Debug, Clone)]
pub struct Graph {
    /// Per node, its inputs in order.
    pub inputs: Vec<Vec<Edge>>,
    /// Topological order (file order among independent stages).
    pub order: Vec<usize>,
    /// Per node, its depth (longest path from a source); stages of equal depth are independent.
    pub depth: Vec<usize>,
}

impl Graph {
    /// Consumers of each (node, port), as (consumer node, input slot).
    pub fn consumers(&self, node: usize, port: usize) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for (c, ins) in self.inputs.iter().enumerate() {
            for (slot, e) in ins.iter().enumerate() {
                if e.from == node && e.port == port {
                    out.push((c, slot));
                }
            }
        }
        out
    }
}

/// Builds the graph. `docs[i]` is the doc of stage i's type when the type is known; ports of
/// unknown types are not checked (their type error is reported elsewhere).
pub fn build_graph(
    config: &PipelineConfig,
    docs: &[Option<&StageDoc>],
) -> Result<Graph, Vec<Diagnostic>> {
    let src = &config.source;
    let index: HashMap<&str, usize> = config
        .stages
        .iter()
        .enumerate()
        .map(|(i, s)| (s.id.as_str(), i))
        .collect();
    let mut errors = Vec::new();
    let mut inputs = vec![Vec::new(); config.stages.len()];

    for (i, stage) in config.stages.iter().enumerate() {
        for input in &stage.inputs {
            let Some(&from) = index.get(input.stage.as_str()) else {
                let mut d = Diagnostic::new(format!(
                    "stage `{}` reads from unknown stage `{}`",
                    stage.id, input.stage
                ))
                .at(src, input.span.clone());
                d = match did_you_mean(&input.stage, index.keys().copied()) {
                    Some(s) => d.label(format!("did you mean `{s}`?")),
                    None => d.label("no stage has this id"),
                };
                errors.push(d);
                continue;
            };
            let port = match docs[from] {
                None => 0,
                Some(doc) => {
                    if let Some(p) = doc.port_index(input.port.as_deref()) {
                        p
                    } else {
                        let ports: Vec<&str> =
                            doc.outputs.iter().map(|o| o.name.as_str()).collect();
                        let name = input.port.as_deref().unwrap_or("");
                        let mut d = Diagnostic::new(format!(
                            "stage `{}` ({}) has no output port `{name}`",
                            input.stage, doc.kind
                        ))
                        .at(src, input.span.clone());
                        d = match did_you_mean(name, ports.iter().copied()) {
                            Some(s) => d.label(format!("did you mean `{}.{s}`?", input.stage)),
                            None => d.label(format!("its ports: {}", ports.join(", "))),
                        };
                        errors.push(d);
                        continue;
                    }
                }
            };
            inputs[i].push(Edge { from, port });
        }
        if let Some(doc) = docs[i] {
            let max = doc.inputs.len();
            let min = max - doc.optional_inputs.min(max);
            let n = stage.inputs.len();
            if n < min || n > max {
                let want = if min == max {
                    format!("{max}")
                } else {
                    format!("{min} to {max}")
                };
                let names: Vec<&str> = doc.inputs.iter().map(|p| p.name.as_str()).collect();
                errors.push(
                    Diagnostic::new(format!(
                        "stage `{}` ({}) takes {want} input{}, got {n}",
                        stage.id,
                        doc.kind,
                        if max == 1 { "" } else { "s" }
                    ))
                    .at(src, stage.kind_span.clone())
                    .note(if names.is_empty() {
                        "it is a source stage: remove `inputs`".to_owned()
                    } else {
                        format!("inputs: {}", names.join(", "))
                    }),
                );
            }
        }
    }
    if !errors.is_empty() {
        return Err(errors);
    }

    // Kahn's algorithm, always taking the earliest stage in file order that is ready.
    let n = config.stages.len();
    let mut indegree: Vec<usize> = inputs.iter().map(Vec::len).collect();
    let mut done = vec![false; n];
    let mut order = Vec::with_capacity(n);
    let mut depth = vec![0; n];
    while let Some(next) = (0..n).find(|&i| !done[i] && indegree[i] == 0) {
        done[next] = true;
        order.push(next);
        for (c, ins) in inputs.iter().enumerate() {
            for e in ins {
                if e.from == next {
                    indegree[c] -= 1;
                    depth[c] = depth[c].max(depth[next] + 1);
                }
            }
        }
    }
    if order.len() < n {
        return Err(vec![cycle_diagnostic(config, &inputs, &done)]);
    }
    Ok(Graph {
        inputs,
        order,
        depth,
    })
}

/// Finds one cycle among the stages not ordered and describes it as `a -> b -> a`.
fn cycle_diagnostic(config: &PipelineConfig, inputs: &[Vec<Edge>], done: &[bool]) -> Diagnostic {
    // Walk backwards along inputs from any unordered node; within the unordered set every node
    // has an unordered input, so the walk must revisit a node.
    let start = (0..done.len())
        .find(|&i| !done[i])
        .expect("an unordered node");
    let mut path = vec![start];
    let mut seen = HashMap::from([(start, 0usize)]);
    let mut cur = start;
    loop {
        let prev = inputs[cur]
            .iter()
            .map(|e| e.from)
            .find(|&f| !done[f])
            .expect("unordered nodes have an unordered input");
        if let Some(&pos) = seen.get(&prev) {
            let mut cycle: Vec<usize> = path[pos..].to_vec();
            cycle.reverse();
            // cycle lists producer -> consumer order; close it.
            cycle.push(cycle[0]);
            let names: Vec<&str> = cycle
                .iter()
                .map(|&i| config.stages[i].id.as_str())
                .collect();
            let first = &config.stages[cycle[1]];
            let closing = first
                .inputs
                .iter()
                .find(|inp| inp.stage == config.stages[cycle[0]].id)
                .map_or_else(|| first.id_span.clone(), |inp| inp.span.clone());
            return Diagnostic::new(format!("the stages form a cycle: {}", names.join(" -> ")))
                .at(&config.source, closing)
                .label("this input closes the cycle")
                .note("a pipeline must be a directed acyclic graph");
        }
        seen.insert(prev, path.len());
        path.push(prev);
        cur = prev;
    }
}
