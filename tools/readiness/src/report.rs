//! Check results and the two reports (markdown for people, JSON for machines), written
//! atomically so a reader never sees half a report.

use std::fmt::Write as _;
use std::path::Path;

use gaitd_service::files::write_atomic;
use serde::Serialize;

use crate::cli::Check;

/// Bumped when a JSON field changes meaning or goes away.
pub const FORMAT_VERSION: u32 = 1;
pub const FORMAT: &str = "gaitd-readiness-report";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Pass,
    Fail,
    /// Not selected (`--only` / `--skip`).
    Skipped,
    /// Selected, but the run stopped before it (set-up failure or interruption).
    #[serde(rename = "not_run")]
    NotRun,
}

impl Verdict {
    pub fn word(self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Fail => "FAIL",
            Verdict::Skipped => "skipped",
            Verdict::NotRun => "not run",
        }
    }
}

/// One measured number with its unit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Measure {
    pub name: String,
    pub value: f64,
    pub unit: String,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckResult {
    pub number: u32,
    pub name: &'static str,
    pub verdict: Verdict,
    pub passed: bool,
    /// The headline numbers, as the table shows them.
    pub measured: String,
    pub measures: Vec<Measure>,
    pub threshold: String,
    /// One line: why it passed or failed.
    pub detail: String,
    /// Further facts (one per line in the markdown details).
    pub notes: Vec<String>,
    pub duration_s: f64,
}

impl CheckResult {
    pub fn new(check: Check) -> Self {
        CheckResult {
            number: check.number(),
            name: check.name(),
            verdict: Verdict::NotRun,
            passed: false,
            measured: String::new(),
            measures: Vec::new(),
            threshold: String::new(),
            detail: String::new(),
            notes: Vec::new(),
            duration_s: 0.0,
        }
    }

    pub fn with_verdict(check: Check, verdict: Verdict, detail: &str) -> Self {
        let mut r = CheckResult::new(check);
        r.set_verdict(verdict);
        r.detail = detail.to_string();
        r
    }

    pub fn set_verdict(&mut self, v: Verdict) {
        self.verdict = v;
        self.passed = v == Verdict::Pass;
    }

    /// Pass if every condition held; the detail lists the ones that did not.
    pub fn decide(&mut self, failures: &[String], pass_detail: &str) {
        if failures.is_empty() {
            self.set_verdict(Verdict::Pass);
            self.detail = pass_detail.to_string();
        } else {
            self.set_verdict(Verdict::Fail);
            self.detail = failures.join("; ");
        }
    }

    pub fn measure(&mut self, name: &str, value: f64, unit: &str) {
        self.measures.push(Measure {
            name: name.to_string(),
            value,
            unit: unit.to_string(),
        });
    }

    pub fn note(&mut self, line: impl Into<String>) {
        self.notes.push(line.into());
    }
}

/// Facts about the machine the run happened on.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Machine {
    pub cores: usize,
    pub cpu_model: String,
    pub kernel: String,
    pub load_average_at_start: String,
}

impl Machine {
    pub fn probe() -> Machine {
        let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
        let cpu_model = gaitd_stallprobe::cpu_description();
        let load_average_at_start = std::fs::read_to_string("/proc/loadavg")
            .map(|t| t.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
            .unwrap_or_else(|_| "unknown".into());
        Machine {
            cores,
            cpu_model,
            kernel: kernel(),
            load_average_at_start,
        }
    }
}

fn kernel() -> String {
    // SAFETY: uname fills the struct we own; every field is NUL-terminated.
    unsafe {
        let mut u: libc::utsname = std::mem::zeroed();
        if libc::uname(&mut u) != 0 {
            return "unknown".into();
        }
        let f = |s: &[libc::c_char]| {
            std::ffi::CStr::from_ptr(s.as_ptr())
                .to_string_lossy()
                .into_owned()
        };
        format!("{} {} {}", f(&u.sysname), f(&u.release), f(&u.machine))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub format: &'static str,
    pub format_version: u32,
    pub passed: bool,
    pub exit_code: u8,
    pub checks_passed: usize,
    pub checks_failed: usize,
    pub checks_skipped: usize,
    /// Why the run could not be completed (set-up failure, interruption), if it could not.
    pub aborted: Option<String>,
    pub command_line: Vec<String>,
    pub settings: Vec<(String, String)>,
    pub machine: Machine,
    /// Wall-clock start, seconds since the Unix epoch.
    pub started_unix_s: u64,
    pub duration_s: f64,
    pub checks: Vec<CheckResult>,
}

impl Report {
    /// Exit code and counts from the checks: 0 all run checks passed, 1 one failed, 2 the
    /// run was aborted (or nothing ran).
    pub fn finish(&mut self) {
        self.checks_passed = self.count(Verdict::Pass);
        self.checks_failed = self.count(Verdict::Fail);
        self.checks_skipped = self.count(Verdict::Skipped);
        self.exit_code = if self.aborted.is_some() || self.checks_passed + self.checks_failed == 0 {
            2
        } else if self.checks_failed > 0 {
            1
        } else {
            0
        };
        self.passed = self.exit_code == 0;
    }

    fn count(&self, v: Verdict) -> usize {
        self.checks.iter().filter(|c| c.verdict == v).count()
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }

    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# gaitd readiness report\n");
        let verdict = match self.exit_code {
            0 => "PASS",
            1 => "FAIL",
            _ => "ABORTED",
        };
        let _ = writeln!(
            s,
            "**{verdict}**: {} passed, {} failed, {} skipped (exit code {}).\n",
            self.checks_passed, self.checks_failed, self.checks_skipped, self.exit_code
        );
        if let Some(a) = &self.aborted {
            let _ = writeln!(s, "Run aborted: {}\n", md_cell(a));
        }
        let _ = writeln!(s, "| # | check | result | measured | threshold |");
        let _ = writeln!(s, "|---|---|---|---|---|");
        for c in &self.checks {
            let _ = writeln!(
                s,
                "| {} | `{}` | {} | {} | {} |",
                c.number,
                c.name,
                if c.verdict == Verdict::Fail {
                    "**FAIL**"
                } else {
                    c.verdict.word()
                },
                md_cell(&c.measured),
                md_cell(&c.threshold)
            );
        }
        let _ = writeln!(s, "\n## Details\n");
        for c in &self.checks {
            let _ = writeln!(s, "### {} `{}`: {}\n", c.number, c.name, c.verdict.word());
            if !c.detail.is_empty() {
                let _ = writeln!(s, "{}\n", c.detail);
            }
            for m in &c.measures {
                let unit = if m.unit.is_empty() {
                    String::new()
                } else {
                    format!(" {}", m.unit)
                };
                let _ = writeln!(s, "- {}: {}{unit}", m.name, fmt_num(m.value));
            }
            for n in &c.notes {
                let _ = writeln!(s, "- {n}");
            }
            if c.verdict == Verdict::Pass || c.verdict == Verdict::Fail {
                let _ = writeln!(s, "- check took {:.1} s", c.duration_s);
            }
            let _ = writeln!(s);
        }
        let _ = writeln!(s, "## Run\n");
        let _ = writeln!(s, "- command: `{}`", self.command_line.join(" "));
        for (k, v) in &self.settings {
            let _ = writeln!(s, "- {k}: {v}");
        }
        let m = &self.machine;
        let _ = writeln!(
            s,
            "- machine: {} cores ({}), {}, load average at start {}",
            m.cores, m.cpu_model, m.kernel, m.load_average_at_start
        );
        let _ = writeln!(
            s,
            "- started at Unix time {}, took {:.1} s",
            self.started_unix_s, self.duration_s
        );
        s
    }

    /// Writes `readiness.md` and `readiness.json` into `dir`, each replaced atomically
    /// ([`gaitd_service::files::write_atomic`]).
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        write_atomic(&dir.join("readiness.json"), self.to_json().as_bytes())?;
        write_atomic(&dir.join("readiness.md"), self.to_markdown().as_bytes())
    }
}

/// A table cell: no line breaks, no column separators.
fn md_cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

/// Integers without decimals, others with up to 3 significant decimals.
pub fn fmt_num(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v.fract() == 0.0 && v.abs() < 1e15 {
        return format!("{}", v as i64);
    }
    let a = v.abs();
    if a >= 100.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(verdicts: &[Verdict]) -> Report {
        let checks = verdicts
            .iter()
            .zip(Check::ALL)
            .map(|(v, c)| {
                let mut r = CheckResult::with_verdict(c, *v, "because");
                r.measured = "2 ticks | x".into();
                r.threshold = "≤ 2 ticks".into();
                r.measure("stale ticks", 2.0, "ticks");
                r
            })
            .collect();
        let mut r = Report {
            format: FORMAT,
            format_version: FORMAT_VERSION,
            passed: false,
            exit_code: 0,
            checks_passed: 0,
            checks_failed: 0,
            checks_skipped: 0,
            aborted: None,
            command_line: vec!["gaitd-readiness".into(), "--sustain-secs".into(), "3".into()],
            settings: vec![("mode".into(), "mppi".into())],
            machine: Machine {
                cores: 2,
                cpu_model: "cpu".into(),
                kernel: "Linux 6".into(),
                load_average_at_start: "0.1 0.2 0.3".into(),
            },
            started_unix_s: 1,
            duration_s: 2.5,
            checks,
        };
        r.finish();
        r
    }

    #[test]
    fn exit_code_follows_the_verdicts() {
        assert_eq!(report(&[Verdict::Pass, Verdict::Skipped]).exit_code, 0);
        assert_eq!(report(&[Verdict::Pass, Verdict::Fail]).exit_code, 1);
        assert_eq!(report(&[Verdict::Skipped, Verdict::Skipped]).exit_code, 2);
        let mut r = report(&[Verdict::Pass]);
        r.aborted = Some("the simulator is missing".into());
        r.finish();
        assert_eq!(r.exit_code, 2);
        assert!(!r.passed);
    }

    #[test]
    fn markdown_has_a_row_per_check_and_escapes_cells() {
        let r = report(&[Verdict::Pass, Verdict::Fail]);
        let md = r.to_markdown();
        assert!(
            md.contains("| 1 | `schema_handshake` | pass | 2 ticks \\| x | ≤ 2 ticks |"),
            "{md}"
        );
        assert!(md.contains("| 2 | `second_daemon_refused` | **FAIL** |"), "{md}");
        assert!(
            md.contains("**FAIL**: 1 passed, 1 failed, 0 skipped (exit code 1)"),
            "{md}"
        );
        assert!(md.contains("- stale ticks: 2 ticks"), "{md}");
        assert!(md.contains("`gaitd-readiness --sustain-secs 3`"), "{md}");
    }

    #[test]
    fn json_is_versioned_and_lists_every_check() {
        let r = report(&[Verdict::Pass, Verdict::Fail, Verdict::Skipped]);
        let v: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        assert_eq!(v["format"], FORMAT);
        assert_eq!(v["format_version"], FORMAT_VERSION);
        assert_eq!(v["exit_code"], 1);
        let checks = v["checks"].as_array().unwrap();
        assert_eq!(checks.len(), 3);
        assert_eq!(checks[0]["name"], "schema_handshake");
        assert_eq!(checks[0]["verdict"], "pass");
        assert_eq!(checks[0]["passed"], true);
        assert_eq!(checks[1]["passed"], false);
        assert_eq!(checks[2]["verdict"], "skipped");
        assert_eq!(checks[0]["measures"][0]["unit"], "ticks");
    }

    #[test]
    fn reports_are_written_atomically_and_replace_old_ones() {
        let dir = std::env::temp_dir().join(format!("gaitd-readiness-report-{}", std::process::id()));
        let r = report(&[Verdict::Pass]);
        r.write(&dir).unwrap();
        r.write(&dir).unwrap();
        let names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.len(), 2, "no temporary files left: {names:?}");
        let md = std::fs::read_to_string(dir.join("readiness.md")).unwrap();
        assert_eq!(md, r.to_markdown());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn numbers_are_formatted_for_people() {
        assert_eq!(fmt_num(3.0), "3");
        assert_eq!(fmt_num(329.987), "330.0");
        assert_eq!(fmt_num(1.2345), "1.23");
        assert_eq!(fmt_num(0.01234), "0.012");
        assert_eq!(fmt_num(f64::NAN), "NaN");
    }
}
