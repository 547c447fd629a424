//! Progress bars on stderr for the long commands (`train`, `eval`, `bench`,
//! `convert`), on indicatif.
//!
//! A bar is drawn only when stderr is a terminal and the command was not
//! given `--quiet`; it never writes to stdout, so tables and JSON stay
//! clean. It is honest about how a run ended: [`Progress::finish`] on a
//! bar that did not reach its total leaves it at the count it reached and
//! says why it stopped, instead of filling it.

use std::borrow::Cow;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressFinish, ProgressStyle};

/// One bar (or spinner) on stderr; every method is cheap when it is hidden.
#[derive(Debug, Clone)]
pub struct Progress {
    bar: ProgressBar,
    /// The template once it ended: no eta, which would read 0s on a bar
    /// stopped short.
    ended: Option<String>,
}

impl Progress {
    /// A bar `label [elapsed] [####....] pos/total unit (eta) message`,
    /// hidden when `quiet` or when stderr is not a terminal.
    pub fn new(label: &str, total: u64, unit: &str, quiet: bool) -> Progress {
        let template = |eta: &str| {
            format!("{{prefix}} [{{elapsed_precise}}] [{{bar:30}}] {{pos}}/{{len}} {unit}{eta} {{msg}}")
        };
        let ended = Some(template(""));
        let style = bar_style(&template(" (eta {eta})"));
        // Dropped unfinished (an error ended the command): the bar stays at
        // the count it reached, under the error message.
        let bar = ProgressBar::with_draw_target(Some(total), target(quiet))
            .with_style(style)
            .with_prefix(label.to_string())
            .with_finish(ProgressFinish::Abandon);
        Progress { bar, ended }
    }

    /// A spinner for work of unknown length (`label [elapsed] message`),
    /// ticking on its own thread ten times a second; hidden as [`Progress::new`].
    pub fn spinner(label: &str, message: impl Into<Cow<'static, str>>, quiet: bool) -> Progress {
        let style = ProgressStyle::with_template("{spinner} {prefix} [{elapsed_precise}] {msg}")
            .expect("the template is valid");
        let bar = ProgressBar::with_draw_target(None, target(quiet))
            .with_style(style)
            .with_prefix(label.to_string())
            .with_message(message);
        bar.enable_steady_tick(Duration::from_millis(100));
        Progress { bar, ended: None }
    }

    /// A bar that never draws (tests, library callers without a terminal).
    pub fn hidden(total: u64) -> Progress {
        Progress {
            bar: ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden()),
            ended: None,
        }
    }

    /// Move to `position` (indicatif redraws at most 20 times a second).
    pub fn set(&self, position: u64) {
        self.bar.set_position(position);
    }

    /// The text after the bar.
    pub fn message(&self, message: impl Into<Cow<'static, str>>) {
        self.bar.set_message(message);
    }

    /// Where the bar is.
    pub fn position(&self) -> u64 {
        self.bar.position()
    }

    /// The text after the bar now.
    pub fn current_message(&self) -> String {
        self.bar.message()
    }

    /// Run `f` (which prints to stdout) with the bar cleared, then redraw
    /// it, so output lines and the bar do not overwrite each other on a
    /// terminal.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        self.bar.suspend(f)
    }

    /// End the bar with `message`. A bar that reached its total is shown
    /// full; one that did not stays at the count it reached, and `message`
    /// should say why it stopped (a time limit, an error).
    pub fn finish(&self, message: impl Into<Cow<'static, str>>) {
        if let Some(template) = &self.ended {
            self.bar.set_style(bar_style(template));
        }
        let complete = self.bar.length().is_some_and(|len| self.bar.position() >= len);
        if complete {
            self.bar.finish_with_message(message);
        } else {
            self.bar.abandon_with_message(message);
        }
    }

    /// End a spinner (or a bar) and erase it.
    pub fn clear(&self) {
        self.bar.finish_and_clear();
    }
}

fn bar_style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template)
        .expect("the templates are valid")
        .progress_chars("#>.")
}

/// stderr, which indicatif leaves blank when it is not a terminal; nothing
/// with `quiet`.
fn target(quiet: bool) -> ProgressDrawTarget {
    if quiet {
        ProgressDrawTarget::hidden()
    } else {
        ProgressDrawTarget::stderr()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bar_stopped_early_keeps_its_count_and_says_why() {
        let p = Progress::hidden(100_000);
        p.set(4_180);
        p.finish("stopped at the time limit (40 min): 4180 of 100000 tunnels");
        assert_eq!(p.position(), 4_180);
        assert!(p.current_message().contains("time limit"));
    }

    #[test]
    fn a_complete_bar_finishes_at_its_total() {
        let p = Progress::hidden(3);
        p.set(3);
        p.finish("done");
        assert_eq!(p.position(), 3);
        assert_eq!(p.current_message(), "done");
    }

    #[test]
    fn a_quiet_bar_is_hidden() {
        let p = Progress::new("eval tunnel", 10, "columns", true);
        assert!(p.bar.is_hidden());
        let p = Progress::spinner("convert", "x.pt", true);
        assert!(p.bar.is_hidden());
        p.clear();
    }
}
