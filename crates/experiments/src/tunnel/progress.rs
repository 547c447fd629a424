//! A small progress bar on stderr: `label [#####.....] 12/40 2m10s msg`,
//! redrawn at most every 200 ms, silent when `quiet`.

use std::io::Write;
use std::time::{Duration, Instant};

pub struct Progress {
    label: String,
    total: u64,
    done: u64,
    start: Instant,
    last: Option<Instant>,
    quiet: bool,
}

impl Progress {
    pub fn new(label: impl Into<String>, total: u64, quiet: bool) -> Progress {
        Progress {
            label: label.into(),
            total: total.max(1),
            done: 0,
            start: Instant::now(),
            last: None,
            quiet,
        }
    }

    /// Set the position and redraw (throttled).
    pub fn set(&mut self, done: u64, msg: &str) {
        self.done = done.min(self.total);
        let now = Instant::now();
        if self.last.is_some_and(|t| now - t < Duration::from_millis(200)) && self.done < self.total {
            return;
        }
        self.last = Some(now);
        self.draw(msg);
    }

    pub fn finish(&mut self, msg: &str) {
        self.done = self.total;
        self.draw(msg);
        if !self.quiet {
            eprintln!();
        }
    }

    fn draw(&self, msg: &str) {
        if self.quiet {
            return;
        }
        const WIDTH: u64 = 30;
        let filled = (self.done * WIDTH / self.total) as usize;
        let secs = self.start.elapsed().as_secs();
        let bar = format!("{}{}", "#".repeat(filled), ".".repeat(WIDTH as usize - filled));
        let mut err = std::io::stderr().lock();
        let _ = write!(
            err,
            "\r{} [{bar}] {}/{} {}m{:02}s {msg}\x1b[K",
            self.label,
            self.done,
            self.total,
            secs / 60,
            secs % 60
        );
        let _ = err.flush();
    }
}
