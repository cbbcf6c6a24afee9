//! Helpers: running the binary, writing pipelines and simulated recordings into temp dirs.

use std::path::{Path, PathBuf};
use std::process::Command;

pub struct Output {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

/// Runs `sagnac` with `args` in `dir`.
pub fn sagnac(dir: &Path, args: &[&str]) -> Output {
    output_of(
        Command::new(env!("CARGO_BIN_EXE_sagnac"))
            .args(args)
            .current_dir(dir),
    )
}

fn output_of(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("run sagnac");
    Output {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Every file under `dir`, by its path relative to `dir`, with its bytes: two result
/// directories compared whole.
pub fn tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        for e in std::fs::read_dir(&d).expect("read a directory") {
            let p = e.expect("a directory entry").path();
            if p.is_dir() {
                pending.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                found.push((rel, std::fs::read(&p).expect("read a file")));
            }
        }
    }
    found.sort();
    found
}

/// Runs `sagnac` with `args` in `dir` with exactly these object-store settings: every
/// `AWS_*` and `SAGNAC_STORE_*` variable of the test's own environment is removed first.
pub fn sagnac_with_env(dir: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sagnac"));
    for (k, _) in std::env::vars_os() {
        let k = k.to_string_lossy();
        if k.starts_with("AWS_") || k.starts_with("SAGNAC_STORE_") {
            cmd.env_remove(k.as_ref());
        }
    }
    output_of(cmd.args(args).envs(env.iter().copied()).current_dir(dir))
}

/// Writes `text` to `dir/name` and returns the path.
pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write file");
    p
}

/// The repository root (for `pipelines/`).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The path of the recipe `pipelines/<name>` as an argument.
pub fn recipe_path(name: &str) -> String {
    repo().join("pipelines").join(name).display().to_string()
}

/// Simulates a short dithered recording into `dir/name` through the CLI.
pub fn simulated_recording(dir: &Path, name: &str, sets: &[&str]) -> PathBuf {
    let mut args = vec!["simulate", "--preset", "dithered", "--out", name];
    for s in sets {
        args.push("--set");
        args.push(s);
    }
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "simulate failed: {}", o.stderr);
    dir.join(name)
}
