//! `--compare`: the run against a stored `profile.json`. A statistic regresses when
//! `current > baseline · (1 + tolerance) + slack`; the slack keeps microsecond-sized values
//! from flapping on noise.

use std::fmt::{self, Write as _};
use std::path::Path;

use crate::record::MetricId;
use crate::report::{Stat, Summary, FORMAT, FORMAT_VERSION};

/// The statistics compared per metric (max is too noisy to gate on: one stall sets it).
pub const COMPARED: [Stat; 3] = [Stat::P50, Stat::P99, Stat::P999];

/// A baseline that cannot be used (exit code 2).
#[derive(Debug)]
pub enum BaselineError {
    Read(String),
    Malformed(String),
    Version { format: String, version: i64 },
}

impl fmt::Display for BaselineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BaselineError::Read(e) => write!(f, "cannot read the baseline: {e}"),
            BaselineError::Malformed(e) => write!(f, "the baseline is not a gaitd-profile summary: {e}"),
            BaselineError::Version { format, version } => write!(
                f,
                "the baseline is format '{format}' version {version}; this build reads '{FORMAT}' \
                 version {FORMAT_VERSION}: record a new baseline"
            ),
        }
    }
}

impl std::error::Error for BaselineError {}

/// Parses a baseline, checking the format and version before the fields.
pub fn parse_baseline(text: &str) -> Result<Summary, BaselineError> {
    let v: serde_json::Value =
        serde_json::from_str(text).map_err(|e| BaselineError::Malformed(e.to_string()))?;
    let format = v.get("format").and_then(|f| f.as_str()).unwrap_or("").to_string();
    let version = v.get("version").and_then(|f| f.as_i64()).unwrap_or(-1);
    if format != FORMAT || version != FORMAT_VERSION as i64 {
        return Err(BaselineError::Version { format, version });
    }
    serde_json::from_value(v).map_err(|e| BaselineError::Malformed(e.to_string()))
}

pub fn load_baseline(path: &Path) -> Result<Summary, BaselineError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| BaselineError::Read(format!("{}: {e}", path.display())))?;
    parse_baseline(&text).map_err(|e| match e {
        BaselineError::Malformed(m) => BaselineError::Malformed(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// The regression rule.
#[derive(Debug, Clone, Copy)]
pub struct Rule {
    /// Relative tolerance (0.25: 25 % worse is still fine).
    pub tolerance: f64,
    /// Absolute slack for latencies, µs.
    pub slack_us: f64,
    /// Absolute slack for the miss rate (misses per tick).
    pub miss_rate_slack: f64,
}

impl Rule {
    pub fn limit(&self, base: f64, slack: f64) -> f64 {
        base * (1.0 + self.tolerance) + slack
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Ok,
    /// Better than the baseline by more than the tolerance and slack.
    Better,
    Regressed,
    /// Shown, never gated (telemetry delivery).
    Info,
    /// In the baseline, nothing recorded now (e.g. no planner this time).
    Absent,
    /// Recorded now, not in the baseline.
    New,
}

impl Verdict {
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Ok => "ok",
            Verdict::Better => "better",
            Verdict::Regressed => "REGRESSED",
            Verdict::Info => "info",
            Verdict::Absent => "absent now",
            Verdict::New => "new",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    pub what: String,
    pub unit: &'static str,
    pub base: Option<f64>,
    pub current: Option<f64>,
    pub limit: Option<f64>,
    pub verdict: Verdict,
}

impl Line {
    /// Baseline, now and limit as table cells; `missing` stands for a value that does not exist.
    fn cells(&self, missing: &str) -> [String; 3] {
        [self.base, self.current, self.limit].map(|v| match v {
            Some(x) if self.unit == "%" => format!("{x:.4} %"),
            Some(x) => format!("{x:.1}"),
            None => missing.to_string(),
        })
    }
}

#[derive(Debug, Clone)]
pub struct Comparison {
    pub lines: Vec<Line>,
    pub notes: Vec<String>,
}

impl Comparison {
    pub fn regressed(&self) -> bool {
        self.lines.iter().any(|l| l.verdict == Verdict::Regressed)
    }

    pub fn text(&self, baseline: &str) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "comparison against {baseline}");
        let _ = writeln!(
            s,
            "  {:<40} {:>12} {:>12} {:>12}  verdict",
            "statistic", "baseline", "now", "limit"
        );
        for l in &self.lines {
            let [base, now, limit] = l.cells("-");
            let _ = writeln!(
                s,
                "  {:<40} {base:>12} {now:>12} {limit:>12}  {}",
                format!("{} ({})", l.what, l.unit),
                l.verdict.name()
            );
        }
        for n in &self.notes {
            let _ = writeln!(s, "  note: {n}");
        }
        let _ = writeln!(
            s,
            "  verdict: {}",
            if self.regressed() {
                "REGRESSION against the baseline"
            } else {
                "no regression"
            }
        );
        s
    }

    pub fn markdown(&self, baseline: &str) -> String {
        let mut s = format!("\n## Comparison against `{baseline}`\n\n");
        s.push_str("| statistic | baseline | now | limit | verdict |\n|---|---:|---:|---:|---|\n");
        for l in &self.lines {
            let [base, now, limit] = l.cells("–");
            let _ = writeln!(
                s,
                "| {} ({}) | {base} | {now} | {limit} | {} |",
                l.what,
                l.unit,
                l.verdict.name()
            );
        }
        for n in &self.notes {
            let _ = writeln!(s, "\nNote: {n}");
        }
        s
    }
}

fn judge(base: f64, current: f64, rule: &Rule, slack: f64) -> Verdict {
    if current > rule.limit(base, slack) {
        Verdict::Regressed
    } else if rule.limit(current, slack) < base {
        Verdict::Better
    } else {
        Verdict::Ok
    }
}

pub fn compare(base: &Summary, now: &Summary, rule: &Rule) -> Comparison {
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    for id in MetricId::ALL {
        let b = base.metric(id.key()).filter(|m| m.count > 0);
        let c = now.metric(id.key()).filter(|m| m.count > 0);
        for st in COMPARED {
            let bv = b.and_then(|m| m.stat(st));
            let cv = c.and_then(|m| m.stat(st));
            let verdict = match (bv, cv) {
                (None, None) => continue,
                (Some(_), None) => Verdict::Absent,
                (None, Some(_)) => Verdict::New,
                (Some(_), Some(_)) if !id.gated() => Verdict::Info,
                (Some(x), Some(y)) => judge(x, y, rule, rule.slack_us),
            };
            lines.push(Line {
                what: format!("{} {}", id.key(), st.name()),
                unit: "µs",
                base: bv,
                current: cv,
                limit: bv.filter(|_| id.gated()).map(|x| rule.limit(x, rule.slack_us)),
                verdict,
            });
        }
    }
    lines.push(Line {
        what: "deadline miss rate".into(),
        unit: "%",
        base: Some(100.0 * base.miss_rate),
        current: Some(100.0 * now.miss_rate),
        limit: Some(100.0 * rule.limit(base.miss_rate, rule.miss_rate_slack)),
        verdict: judge(base.miss_rate, now.miss_rate, rule, rule.miss_rate_slack),
    });
    if (base.nominal_rate_hz - now.nominal_rate_hz).abs() > 1e-9 {
        notes.push(format!(
            "the baseline ran at a nominal {} Hz, this run at {} Hz",
            base.nominal_rate_hz, now.nominal_rate_hz
        ));
    }
    if base.lockstep != now.lockstep {
        notes.push(
            "one run is lockstep and the other real time: the comparison is of different set-ups".into(),
        );
    }
    if lines.iter().any(|l| l.verdict == Verdict::Absent) {
        notes.push(
            "some metrics of the baseline were not recorded now (a planner in one run only?); they do \
             not fail the comparison"
                .into(),
        );
    }
    Comparison { lines, notes }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::tests::{info, recorded};

    fn rule() -> Rule {
        Rule {
            tolerance: 0.25,
            slack_us: 10.0,
            miss_rate_slack: 0.001,
        }
    }

    fn base() -> Summary {
        Summary::new(&recorded(), &info())
    }

    fn set(s: &mut Summary, key: &str, f: impl Fn(f64) -> f64) {
        let m = s.metrics.iter_mut().find(|m| m.key == key).unwrap();
        for v in [
            &mut m.p50_us,
            &mut m.p90_us,
            &mut m.p99_us,
            &mut m.p999_us,
            &mut m.max_us,
        ] {
            *v = v.map(&f);
        }
    }

    #[test]
    fn the_same_run_passes() {
        let c = compare(&base(), &base(), &rule());
        assert!(!c.regressed(), "{}", c.text("b"));
        assert!(c
            .lines
            .iter()
            .all(|l| matches!(l.verdict, Verdict::Ok | Verdict::Info)));
    }

    #[test]
    fn within_tolerance_and_slack_passes() {
        let mut now = base();
        // compute p50 is 20 µs: 20·1.25 + 10 = 35 µs is the limit.
        set(&mut now, "compute", |_| 34.9);
        assert!(!compare(&base(), &now, &rule()).regressed());
        set(&mut now, "compute", |_| 35.1);
        let c = compare(&base(), &now, &rule());
        assert!(c.regressed());
        let bad: Vec<_> = c
            .lines
            .iter()
            .filter(|l| l.verdict == Verdict::Regressed)
            .collect();
        assert_eq!(bad.len(), 3);
        assert_eq!(bad[0].what, "compute p50");
        assert!((bad[0].limit.unwrap() - 35.0).abs() < 0.05);
        assert!(c.text("b").contains("REGRESSION"));
    }

    #[test]
    fn the_miss_rate_regresses_beyond_its_slack() {
        let mut now = base();
        now.miss_rate = base().miss_rate * 1.25 + 0.0009;
        assert!(!compare(&base(), &now, &rule()).regressed());
        now.miss_rate = base().miss_rate * 1.25 + 0.0011;
        let c = compare(&base(), &now, &rule());
        assert!(c.regressed());
        assert_eq!(c.lines.last().unwrap().verdict, Verdict::Regressed);
    }

    #[test]
    fn improvements_absent_and_ungated_metrics_do_not_fail() {
        let b = base();
        let mut now = base();
        set(&mut now, "state_to_cmd", |v| v / 10.0);
        set(&mut now, "telemetry_delivery", |v| v * 100.0);
        let m = now.metrics.iter_mut().find(|m| m.key == "plan").unwrap();
        m.count = 0;
        let c = compare(&b, &now, &rule());
        assert!(!c.regressed(), "{}", c.text("b"));
        let v = |what: &str| c.lines.iter().find(|l| l.what == what).unwrap().verdict;
        assert_eq!(v("state_to_cmd p99"), Verdict::Better);
        assert_eq!(v("telemetry_delivery p99"), Verdict::Info);
        assert_eq!(v("plan p50"), Verdict::Absent);
        assert!(!c.notes.is_empty());
    }

    #[test]
    fn bad_baselines_are_errors() {
        assert!(matches!(
            parse_baseline("{not json"),
            Err(BaselineError::Malformed(_))
        ));
        assert!(matches!(
            parse_baseline(r#"{"format":"gaitd-profile","version":99}"#),
            Err(BaselineError::Version { version: 99, .. })
        ));
        assert!(matches!(
            parse_baseline(r#"{"something":"else"}"#),
            Err(BaselineError::Version { .. })
        ));
        // The right header but missing fields.
        let e = parse_baseline(r#"{"format":"gaitd-profile","version":2}"#).unwrap_err();
        assert!(matches!(e, BaselineError::Malformed(_)), "{e}");
        let missing = load_baseline(Path::new("/nonexistent/profile.json")).unwrap_err();
        assert!(matches!(missing, BaselineError::Read(_)));
        assert!(parse_baseline(&base().to_json()).is_ok());
    }
}
