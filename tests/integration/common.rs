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
    let out = Command::new(env!("CARGO_BIN_EXE_sagnac"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run sagnac");
    Output {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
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
    let out = cmd
        .args(args)
        .envs(env.iter().copied())
        .current_dir(dir)
        .output()
        .expect("run sagnac");
    Output {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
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
