//! `[repeat.<name>]`: a group of stages run several times in sequence, each pass seeing what
//! the pass before it made through a carried name.
//!
//! ```toml
//! [repeat.pass]
//! times = "${passes}"
//! stages = ["apply", "fit", "update"]
//! # in pass 1 `current` is the stage `start`; in pass k > 1 it is pass k-1's `update`
//! carry = { current = { first = "start", then = "update" } }
//! ```
//!
//! The group is unrolled when the file is parsed, into ordinary stages: pass `k` of stage
//! `id` is the stage `id#k`, and the last pass keeps the plain `id`, so everything outside the
//! group (other stages, `[results] keep`) that names a group stage sees the final pass without
//! being rewritten, and `id#k` names an earlier one. Inside the group a stage's inputs name
//! the same pass's group stages; the carried name stands for `first` in pass 1 and for `then`
//! of the previous pass after that. Graph building, planning and execution never see a
//! repeat: a pass is a set of stages like any other, and independent stages of one pass run in
//! parallel as usual.

use std::collections::{HashMap, HashSet};
use std::ops::Range;

use crate::config::{InputRef, StageConfig};
use crate::diagnostic::{Diagnostic, SourceFile};

/// The largest `times` accepted: each pass is a copy of the group's stages.
pub const MAX_TIMES: usize = 100;

/// A carried name of a group.
#[derive(Debug, Clone)]
pub struct Carry {
    pub name: String,
    pub span: Range<usize>,
    /// What the name stands for in the first pass: a stage outside the group.
    pub first: InputRef,
    /// What it stands for in pass k > 1: this group stage's output in pass k-1.
    pub then: InputRef,
}

/// One `[repeat.<name>]` table.
#[derive(Debug, Clone)]
pub struct RepeatGroup {
    pub name: String,
    pub name_span: Range<usize>,
    pub times: usize,
    pub stages: Vec<(String, Range<usize>)>,
    pub carry: Vec<Carry>,
}

/// Which pass of which group a stage instance is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pass {
    pub group: String,
    /// The stage id written in the file.
    pub stage: String,
    /// 1-based.
    pub index: usize,
    pub of: usize,
}

/// The id of pass `pass` of `times` of stage `id`: the last pass keeps `id`.
pub fn instance_id(id: &str, pass: usize, times: usize) -> String {
    if pass == times {
        id.to_owned()
    } else {
        format!("{id}#{pass}")
    }
}

/// Checks the groups against the stages and unrolls them. Every problem is returned at once.
pub fn expand(
    stages: Vec<StageConfig>,
    groups: &[RepeatGroup],
    src: &SourceFile,
) -> Result<Vec<StageConfig>, Vec<Diagnostic>> {
    let mut errors = Vec::new();
    let ids: HashSet<&str> = stages.iter().map(|s| s.id.as_str()).collect();
    // stage id -> group index
    let mut member: HashMap<&str, usize> = HashMap::new();
    // carried name -> (group index, carry index)
    let mut carried: HashMap<&str, (usize, usize)> = HashMap::new();
    for (g, group) in groups.iter().enumerate() {
        if group.stages.is_empty() {
            errors.push(
                Diagnostic::new(format!("repeat `{}` lists no stages", group.name))
                    .at(src, group.name_span.clone())
                    .note("`stages = [...]` names the stages every pass runs"),
            );
        }
        for (id, span) in &group.stages {
            if !ids.contains(id.as_str()) {
                errors.push(
                    Diagnostic::new(format!(
                        "repeat `{}` names unknown stage `{id}`",
                        group.name
                    ))
                    .at(src, span.clone()),
                );
            } else if let Some(&other) = member.get(id.as_str()) {
                errors.push(
                    Diagnostic::new(format!(
                        "stage `{id}` is in repeat `{}` and in repeat `{}`",
                        groups[other].name, group.name
                    ))
                    .at(src, span.clone())
                    .label("a stage can be in one repeat only"),
                );
            } else {
                member.insert(id.as_str(), g);
            }
        }
        for (c, carry) in group.carry.iter().enumerate() {
            if ids.contains(carry.name.as_str()) {
                errors.push(
                    Diagnostic::new(format!(
                        "carried name `{}` of repeat `{}` is also a stage id",
                        carry.name, group.name
                    ))
                    .at(src, carry.span.clone())
                    .label("choose a name no stage has"),
                );
            }
            if carried.insert(carry.name.as_str(), (g, c)).is_some() {
                errors.push(
                    Diagnostic::new(format!("carried name `{}` is given twice", carry.name))
                        .at(src, carry.span.clone()),
                );
            }
        }
    }
    for (g, group) in groups.iter().enumerate() {
        for carry in &group.carry {
            if !ids.contains(carry.first.stage.as_str()) {
                errors.push(
                    Diagnostic::new(format!(
                        "`first` of carried name `{}` names unknown stage `{}`",
                        carry.name, carry.first.stage
                    ))
                    .at(src, carry.first.span.clone()),
                );
            } else if member.get(carry.first.stage.as_str()) == Some(&g) {
                errors.push(
                    Diagnostic::new(format!(
                        "`first` of carried name `{}` is stage `{}`, which is in repeat `{}` itself",
                        carry.name, carry.first.stage, group.name
                    ))
                    .at(src, carry.first.span.clone())
                    .label("the first pass needs a stage from outside the repeat"),
                );
            }
            if member.get(carry.then.stage.as_str()) != Some(&g) {
                errors.push(
                    Diagnostic::new(format!(
                        "`then` of carried name `{}` must be a stage of repeat `{}`, not `{}`",
                        carry.name, group.name, carry.then.stage
                    ))
                    .at(src, carry.then.span.clone())
                    .label("the stage whose output the next pass sees"),
                );
            }
        }
    }
    // A carried name is a name inside its group only.
    for s in &stages {
        let own = member.get(s.id.as_str()).copied();
        for input in &s.inputs {
            if let Some(&(g, _)) = carried.get(input.stage.as_str())
                && own != Some(g)
            {
                errors.push(
                    Diagnostic::new(format!(
                        "stage `{}` reads `{}`, a name carried between the passes of repeat `{}`, but is not in that repeat",
                        s.id, input.stage, groups[g].name
                    ))
                    .at(src, input.span.clone())
                    .label(format!(
                        "outside the repeat, name the stage itself (`{}` is the last pass's)",
                        groups[g].carry[carried[input.stage.as_str()].1].then.stage
                    )),
                );
            }
        }
    }
    if !errors.is_empty() {
        return Err(errors);
    }

    let mut out = Vec::with_capacity(stages.len());
    for s in stages {
        let Some(&g) = member.get(s.id.as_str()) else {
            out.push(s);
            continue;
        };
        let group = &groups[g];
        for pass in 1..=group.times {
            let mut copy = s.clone();
            copy.id = instance_id(&s.id, pass, group.times);
            copy.pass = Some(Pass {
                group: group.name.clone(),
                stage: s.id.clone(),
                index: pass,
                of: group.times,
            });
            for input in &mut copy.inputs {
                if member.get(input.stage.as_str()) == Some(&g) {
                    input.stage = instance_id(&input.stage, pass, group.times);
                } else if let Some(&(cg, c)) = carried.get(input.stage.as_str()) {
                    debug_assert_eq!(cg, g);
                    let carry = &group.carry[c];
                    let (to, stage) = if pass == 1 {
                        (&carry.first, carry.first.stage.clone())
                    } else {
                        (
                            &carry.then,
                            instance_id(&carry.then.stage, pass - 1, group.times),
                        )
                    };
                    input.stage = stage;
                    if input.port.is_none() {
                        input.port.clone_from(&to.port);
                    }
                }
            }
            out.push(copy);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use crate::config::{PipelineConfig, UnsetVars, parse_pipeline};
    use crate::diagnostic::{Diagnostics, SourceFile};

    fn parse(text: &str, sets: &[(&str, &str)]) -> Result<PipelineConfig, Diagnostics> {
        let sets: Vec<(String, String)> = sets
            .iter()
            .map(|(a, b)| ((*a).to_owned(), (*b).to_owned()))
            .collect();
        parse_pipeline(&SourceFile::new("p.toml", text), &sets, UnsetVars::Error)
    }

    const LOOP: &str = r#"
version = 1
[vars]
passes = 3
[stages.src]
type = "count"
[stages.start]
type = "count"
[stages.apply]
type = "add"
inputs = ["src", "current"]
[stages.update]
type = "add"
inputs = ["apply", "current.side"]
[stages.after]
type = "add"
inputs = ["update"]
[repeat.pass]
times = "${passes}"
stages = ["apply", "update"]
carry = { current = { first = "start", then = "update" } }
"#;

    fn edges(p: &PipelineConfig, id: &str) -> Vec<String> {
        p.stage(id)
            .unwrap_or_else(|| panic!("no stage {id}"))
            .inputs
            .iter()
            .map(|i| match &i.port {
                Some(port) => format!("{}.{port}", i.stage),
                None => i.stage.clone(),
            })
            .collect()
    }

    #[test]
    fn passes_are_unrolled_with_the_carried_name_bound_per_pass() {
        let p = parse(LOOP, &[]).unwrap();
        let ids: Vec<&str> = p.stages.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "src", "start", "apply#1", "apply#2", "apply", "update#1", "update#2", "update",
                "after"
            ]
        );
        assert_eq!(edges(&p, "apply#1"), ["src", "start"]);
        assert_eq!(edges(&p, "update#1"), ["apply#1", "start.side"]);
        assert_eq!(edges(&p, "apply#2"), ["src", "update#1"]);
        assert_eq!(edges(&p, "update#2"), ["apply#2", "update#1.side"]);
        assert_eq!(edges(&p, "apply"), ["src", "update#2"]);
        assert_eq!(edges(&p, "after"), ["update"], "outside sees the last pass");
        let pass = p.stage("update#2").unwrap().pass.clone().unwrap();
        assert_eq!((pass.index, pass.of, pass.stage.as_str()), (2, 3, "update"));
        assert!(p.stage("src").unwrap().pass.is_none());
    }

    #[test]
    fn one_pass_keeps_the_plain_ids() {
        let p = parse(LOOP, &[("passes", "1")]).unwrap();
        let ids: Vec<&str> = p.stages.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(ids, ["src", "start", "apply", "update", "after"]);
        assert_eq!(edges(&p, "apply"), ["src", "start"]);
    }

    #[test]
    fn every_mistake_in_a_repeat_is_named_at_once() {
        let text = r#"
version = 1
[stages.src]
type = "count"
[stages.a]
type = "add"
inputs = ["src", "cur"]
[stages.b]
type = "add"
inputs = ["cur"]
[repeat.one]
times = 2
stages = ["a", "nope"]
carry = { cur = { first = "a", then = "src" }, src = { first = "src", then = "a" } }
"#;
        let err = parse(text, &[]).unwrap_err();
        let all = err.to_string();
        assert!(all.contains("names unknown stage `nope`"), "{all}");
        assert!(
            all.contains("carried name `src` of repeat `one` is also a stage id"),
            "{all}"
        );
        assert!(all.contains("which is in repeat `one` itself"), "{all}");
        assert!(
            all.contains("`then` of carried name `cur` must be a stage of repeat `one`, not `src`"),
            "{all}"
        );
        assert!(all.contains("stage `b` reads `cur`"), "{all}");
        assert!(err.0.iter().all(|d| d.position().is_some()), "{all}");
    }

    #[test]
    fn times_must_be_a_positive_integer() {
        for bad in ["0", "2.5", "\"x\"", "101"] {
            let text = LOOP.replace("\"${passes}\"", bad);
            let err = parse(&text, &[]).unwrap_err().to_string();
            assert!(
                err.contains("`times` of repeat `pass` must be an integer from 1 to 100"),
                "{bad}: {err}"
            );
        }
        let text = LOOP.replace("times = \"${passes}\"\n", "");
        let err = parse(&text, &[]).unwrap_err().to_string();
        assert!(err.contains("repeat `pass` has no `times`"), "{err}");
        let text = LOOP.replace("stages = [", "stagse = 1\nstages = [");
        let err = parse(&text, &[]).unwrap_err().to_string();
        assert!(err.contains("did you mean `stages`?"), "{err}");
    }
}
