//! Each class of pipeline error: the message, the TOML line:column, and exit code 2.

use super::common::{sagnac, write};

/// A valid simulate -> scale -> average -> allan -> `allan_fit` chain, with `{a}`..`{e}` holes.
fn pipeline(body: &str) -> String {
    format!("version = 1\n{body}")
}

const SIM: &str = "[stages.sim]\ntype = \"simulate\"\nparams = { duration_s = 60 }\n";

fn check(body: &str, expect_msg: &str, expect_pos: &str) {
    let dir = tempfile::tempdir().unwrap();
    let text = pipeline(body);
    write(dir.path(), "p.toml", &text);
    let o = sagnac(dir.path(), &["validate", "p.toml"]);
    assert_eq!(
        o.code, 2,
        "exit code for {expect_msg}: stdout {} stderr {}",
        o.stdout, o.stderr
    );
    assert!(
        o.stderr.contains(expect_msg),
        "expected `{expect_msg}` in:\n{}",
        o.stderr
    );
    assert!(
        o.stderr.contains(&format!("p.toml:{expect_pos}")),
        "expected position {expect_pos} in:\n{}",
        o.stderr
    );
    // `run` refuses the same pipeline before reading anything, with the same exit code.
    let r = sagnac(dir.path(), &["run", "p.toml", "--out", "out"]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        !dir.path().join("out").exists(),
        "an invalid run wrote results"
    );
}

#[test]
fn unknown_stage_type_suggests_the_closest() {
    check(
        &format!("{SIM}[stages.adev]\ntype = \"alan\"\ninputs = [\"sim\"]\n"),
        "unknown stage type `alan`",
        "6:8",
    );
    let dir = tempfile::tempdir().unwrap();
    write(
        dir.path(),
        "p.toml",
        &pipeline(&format!(
            "{SIM}[stages.adev]\ntype = \"alan\"\ninputs = [\"sim\"]\n"
        )),
    );
    let o = sagnac(dir.path(), &["validate", "p.toml"]);
    assert!(o.stderr.contains("did you mean `allan`?"), "{}", o.stderr);
}

#[test]
fn unknown_parameter_suggests_the_closest() {
    check(
        &format!(
            "{SIM}[stages.rate]\ntype = \"scale\"\ninputs = [\"sim\"]\nparams = {{ colums = [\"gyro_x\"], to = \"deg/h\" }}\n"
        ),
        "unknown parameter `colums` for stage `rate` (scale)",
        "8:12",
    );
}

#[test]
fn mistyped_parameter_points_at_the_value() {
    check(
        &format!(
            "{SIM}[stages.avg]\ntype = \"average\"\ninputs = [\"sim\"]\n[stages.avg.params]\nperiod_s = \"one second\"\n"
        ),
        "invalid parameter `period_s` for stage `avg` (average)",
        "9:12",
    );
}

#[test]
fn missing_column_lists_the_columns_that_exist() {
    let dir = tempfile::tempdir().unwrap();
    let body = format!(
        "{SIM}[stages.rate]\ntype = \"scale\"\ninputs = [\"sim\"]\nparams = {{ columns = [\"gyro_x\", \"gyro_q\"], to = \"deg/h\" }}\n"
    );
    check(&body, "missing column `gyro_q`", "8:33");
    write(dir.path(), "p.toml", &pipeline(&body));
    let o = sagnac(dir.path(), &["validate", "p.toml"]);
    assert!(
        o.stderr.contains("available: time, gyro_x, gyro_y, gyro_z"),
        "{}",
        o.stderr
    );
}

#[test]
fn wrong_arrow_type_names_both_types() {
    check(
        &format!(
            "{SIM}[stages.avg]\ntype = \"average\"\ninputs = [\"sim\"]\nparams = {{ period_s = 1.0, time = \"gyro_x\" }}\n"
        ),
        "column `gyro_x` has type Int64, expected Float64",
        "8:35",
    );
}

#[test]
fn wrong_unit_kind_is_refused() {
    check(
        &format!(
            "{SIM}[stages.adev]\ntype = \"allan\"\ninputs = [\"sim\"]\nparams = {{ columns = [\"temperature\"] }}\n"
        ),
        "column `temperature` has unit `degC`, expected an angular rate",
        "8:23",
    );
}

#[test]
fn cycles_print_their_path() {
    check(
        &format!(
            "{SIM}[stages.a]\ntype = \"scale\"\ninputs = [\"b\"]\nparams = {{ columns = [\"gyro_x\"], to = \"deg/h\" }}\n[stages.b]\ntype = \"scale\"\ninputs = [\"a\"]\nparams = {{ columns = [\"gyro_x\"], to = \"deg/h\" }}\n"
        ),
        "the stages form a cycle: b -> a -> b",
        "7:11",
    );
}

#[test]
fn unknown_input_and_port_are_named() {
    check(
        &format!(
            "{SIM}[stages.rate]\ntype = \"scale\"\ninputs = [\"simm\"]\nparams = {{ columns = [\"gyro_x\"], to = \"deg/h\" }}\n"
        ),
        "stage `rate` reads from unknown stage `simm`",
        "7:11",
    );
    check(
        &format!(
            "{SIM}[stages.rate]\ntype = \"scale\"\ninputs = [\"sim.truht\"]\nparams = {{ columns = [\"gyro_x\"], to = \"deg/h\" }}\n"
        ),
        "stage `sim` (simulate) has no output port `truht`",
        "7:11",
    );
}

#[test]
fn every_problem_is_reported_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let body = format!(
        "{SIM}[stages.rate]\ntype = \"scale\"\ninputs = [\"sim\"]\nparams = {{ colums = [\"gyro_x\"], to = \"deg/h\" }}\n[stages.adev]\ntype = \"alan\"\ninputs = [\"rate\"]\n"
    );
    write(dir.path(), "p.toml", &pipeline(&body));
    let o = sagnac(dir.path(), &["validate", "p.toml"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("unknown parameter `colums`"),
        "{}",
        o.stderr
    );
    assert!(
        o.stderr.contains("unknown stage type `alan`"),
        "{}",
        o.stderr
    );
    assert!(o.stderr.contains("2 problems"), "{}", o.stderr);
}

#[test]
fn toml_syntax_error_has_a_position() {
    check("[stages.a\ntype = 1\n", "invalid TOML", "2:");
}

#[test]
fn the_shipped_recipes_validate_offline() {
    let dir = tempfile::tempdir().unwrap();
    let mut recipes: Vec<_> = std::fs::read_dir(super::common::repo().join("pipelines"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    recipes.sort();
    assert!(recipes.len() >= 10, "{recipes:?}");
    for recipe in recipes {
        // This one loads a plugin library that only a release build of its crate makes.
        if recipe.ends_with("arw_dithered_despiked.toml") {
            continue;
        }
        let o = sagnac(dir.path(), &["validate", recipe.to_str().unwrap()]);
        assert_eq!(o.code, 0, "{}: {}{}", recipe.display(), o.stdout, o.stderr);
    }
}
