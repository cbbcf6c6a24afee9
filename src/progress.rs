//! Progress on stderr while stages run, only when stderr is a terminal.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use sagnac_engine::exec::Progress;

/// A spinner naming the running stages; silent when stderr is not a terminal.
pub struct TerminalProgress {
    bar: Option<ProgressBar>,
    running: Mutex<Vec<String>>,
}

impl TerminalProgress {
    pub fn new() -> Self {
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
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }

    fn show(&self) {
        if let (Some(b), Ok(r)) = (&self.bar, self.running.lock()) {
            b.set_message(format!("running {}", r.join(", ")));
        }
    }
}

impl Progress for TerminalProgress {
    fn stage_started(&self, stage: &str) {
        if let Ok(mut r) = self.running.lock() {
            r.push(stage.to_owned());
        }
        self.show();
    }

    fn stage_finished(&self, stage: &str, _seconds: f64) {
        if let Ok(mut r) = self.running.lock()
            && let Some(i) = r.iter().position(|s| s == stage)
        {
            r.remove(i);
        }
        self.show();
    }
}
