//! Helpers for the integration tests: run a real binary, and on failure show
//! the command line with its stdout and stderr.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The output of a finished command, with its command line for messages.
pub struct Run {
    pub cmdline: String,
    pub output: Output,
}

impl Run {
    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.output.stdout).into_owned()
    }
    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.output.stderr).into_owned()
    }
    fn describe(&self) -> String {
        format!(
            "command: {}\nstatus: {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
            self.cmdline,
            self.output.status,
            self.stdout(),
            self.stderr()
        )
    }
    /// Panics with the whole story unless the command succeeded.
    pub fn success(self) -> Self {
        assert!(
            self.output.status.success(),
            "expected success\n{}",
            self.describe()
        );
        self
    }
    /// Panics unless the command failed with `needle` in its stderr.
    pub fn failure_mentioning(self, needle: &str) -> Self {
        assert!(
            !self.output.status.success(),
            "expected failure\n{}",
            self.describe()
        );
        assert!(
            self.stderr().contains(needle),
            "expected {needle:?} in stderr\n{}",
            self.describe()
        );
        self
    }
}

pub fn run(bin: &str, args: &[&str]) -> Run {
    let output = Command::new(bin)
        .args(args)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .output()
        .unwrap_or_else(|e| panic!("could not start {bin}: {e}"));
    Run {
        cmdline: format!("{bin} {}", args.join(" ")),
        output,
    }
}

/// A fresh directory under the target directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let base = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap_or_else(|e| panic!("creating {}: {e}", base.display()));
    base
}
