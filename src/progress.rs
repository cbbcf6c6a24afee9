//! Progress on stderr while stages run, only when stderr is a terminal; with `--timings`, each
//! stage's wall time on stderr at the end.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use sagnac_engine::exec::Progress;

/// A spinner naming the running stages; silent when stderr is not a terminal.
pub struct TerminalProgress {
    bar: Option<ProgressBar>,
    running: Mutex<Vec<String>>,
    /// With `--timings`: per stage id, total wall seconds and the number of runs.
    timings: Option<Mutex<Vec<(String, f64, usize)>>>,
    /// Warnings and notes of failed runs, printed with their error.
    before_failure: Mutex<Vec<String>>,
}

impl TerminalProgress {
    pub fn new(timings: bool) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = ProgressBar::new_spinner();
            b.set_style(
                ProgressStyle::with_template("{spinner} {elapsed} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            );
            b.enable_steady_tick(Duration::from_millis(120));
            b
        });
        Self {
            bar,
            running: Mutex::new(Vec::new()),
            timings: timings.then(|| Mutex::new(Vec::new())),
            before_failure: Mutex::new(Vec::new()),
        }
    }

    /// Prints on stderr what the stages of a failed run said before it failed.
    pub fn print_before_failure(&self) {
        if let Ok(lines) = self.before_failure.lock() {
            for l in lines.iter() {
                eprintln!("{l}");
            }
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        if let Some(Ok(t)) = self.timings.as_ref().map(Mutex::lock) {
            let mut rows = t.clone();
            rows.sort_by(|a, b| b.1.total_cmp(&a.1));
            let width = rows.iter().map(|r| r.0.len()).max().unwrap_or(5).max(5);
            eprintln!("{:width$}  {:>9}  runs", "stage", "seconds");
            for (id, secs, runs) in rows {
                eprintln!("{id:width$}  {secs:9.3}  {runs}");
            }
        }
    }

    fn show(&self) {
        if let (Some(b), Ok(r)) = (&self.bar, self.running.lock()) {
            b.set_message(format!("running {}", r.join(", ")));
        }
    }
}

impl Progress for TerminalProgress {
    fn run_failed(&self, warnings: &[String], notes: &[String]) {
        if let Ok(mut lines) = self.before_failure.lock() {
            lines.extend(notes.iter().map(|n| format!("note: {n}")));
            lines.extend(warnings.iter().map(|w| format!("warning: {w}")));
        }
    }

    fn stage_started(&self, stage: &str) {
        if let Ok(mut r) = self.running.lock() {
            r.push(stage.to_owned());
        }
        self.show();
    }

    fn stage_finished(&self, stage: &str, seconds: f64) {
        if let Some(Ok(mut t)) = self.timings.as_ref().map(Mutex::lock) {
            match t.iter_mut().find(|r| r.0 == stage) {
                Some(r) => {
                    r.1 += seconds;
                    r.2 += 1;
                }
                None => t.push((stage.to_owned(), seconds, 1)),
            }
        }
        if let Ok(mut r) = self.running.lock()
            && let Some(i) = r.iter().position(|s| s == stage)
        {
            r.remove(i);
        }
        self.show();
    }
}
