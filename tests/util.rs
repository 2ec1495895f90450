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

/// A background process whose stderr goes to a file; killed when dropped.
pub struct Proc {
    pub child: std::process::Child,
    pub log: PathBuf,
    pub name: String,
}

impl Proc {
    pub fn spawn(name: &str, bin: &str, args: &[&str], log: &Path) -> Proc {
        let err = std::fs::File::create(log).unwrap();
        let out = std::fs::File::create(log.with_extension("stdout")).unwrap();
        let child = Command::new(bin)
            .args(args)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("could not start {bin}: {e}"));
        Proc {
            child,
            log: log.to_path_buf(),
            name: name.to_string(),
        }
    }
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
    pub fn logs(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
    pub fn stdout(&self) -> String {
        std::fs::read_to_string(self.log.with_extension("stdout")).unwrap_or_default()
    }
    pub fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.pid().to_string()])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        assert!(ok, "kill {sig} {} ({}) failed", self.pid(), self.name);
    }
    /// SIGKILL and reap.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
    /// Waits for the exit status, at most `secs`.
    pub fn wait(&mut self, secs: f64) -> std::process::ExitStatus {
        let t = std::time::Instant::now();
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return s;
            }
            if t.elapsed().as_secs_f64() > secs {
                let _ = self.child.kill();
                panic!(
                    "{} did not exit within {secs} s\n--- log ---\n{}",
                    self.name,
                    tail(&self.logs(), 40)
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
    /// SIGTERM, then expect a clean exit.
    pub fn terminate(&mut self, secs: f64) {
        self.signal("-TERM");
        let s = self.wait(secs);
        assert!(
            s.success(),
            "{} exited with {s} after SIGTERM\n--- log ---\n{}",
            self.name,
            tail(&self.logs(), 40)
        );
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// Polls `f` every 100 ms until it returns Some, at most `secs`.
pub fn wait_for<T>(what: &str, secs: f64, mut f: impl FnMut() -> Option<T>) -> T {
    let t = std::time::Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            t.elapsed().as_secs_f64() < secs,
            "timed out after {secs} s waiting for {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

/// `RUN_DIR/serve.json` of a learner that listens: (url, metrics address).
pub fn serve_info(run_dir: &Path, secs: f64) -> (String, Option<String>) {
    let path = run_dir.join("serve.json");
    wait_for("serve.json", secs, || {
        let text = std::fs::read_to_string(&path).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        let url = v["url"].as_str()?.to_string();
        let metrics = v["metrics"].as_str().map(|m| {
            m.trim_start_matches("http://")
                .trim_end_matches("/metrics")
                .to_string()
        });
        Some((url, metrics))
    })
}

/// GET http://ADDR/metrics, parsed into `name{labels}` -> value.
pub fn metrics(addr: &str) -> Option<std::collections::HashMap<String, f64>> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(5)))
        .ok()?;
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .ok()?;
    let mut body = String::new();
    s.read_to_string(&mut body).ok()?;
    let (_, body) = body.split_once("\r\n\r\n")?;
    Some(
        body.lines()
            .filter(|l| !l.starts_with('#') && !l.is_empty())
            .filter_map(|l| {
                let (k, v) = l.rsplit_once(' ')?;
                Some((k.to_string(), v.parse().ok()?))
            })
            .collect(),
    )
}

/// Peak resident memory of a process in KiB (VmHWM).
pub fn peak_rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// The newest `RUN_DIR/checkpoints/ckpt-*` directory, and its state.json.
/// None while there is none.
pub fn try_latest_state(run_dir: &Path) -> Option<(PathBuf, serde_json::Value)> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(run_dir.join("checkpoints"))
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("ckpt-"))
        })
        .collect();
    dirs.sort();
    let d = dirs.pop()?;
    let v = serde_json::from_str(&std::fs::read_to_string(d.join("state.json")).ok()?).ok()?;
    Some((d, v))
}

/// [`try_latest_state`], which must exist.
pub fn latest_state(run_dir: &Path) -> (PathBuf, serde_json::Value) {
    try_latest_state(run_dir).unwrap_or_else(|| panic!("no checkpoint in {}", run_dir.display()))
}
