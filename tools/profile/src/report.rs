//! The run's summary: the JSON baseline (`profile.json`), the printed table, the markdown
//! report and the CSV files.

use std::fmt::Write as _;
use std::io::{self, Write};

use serde::{Deserialize, Serialize};

use crate::record::{Metric, MetricId, Recorder, TIMELINE_MAX_ROWS};

/// Names the file kind; `--compare` refuses anything else.
pub const FORMAT: &str = "gaitd-profile";
/// Bumped whenever a field changes meaning; `--compare` refuses other versions.
pub const FORMAT_VERSION: u32 = 2;
/// Inferred and nominal rates further apart than this (relative) are reported.
const RATE_MISMATCH: f64 = 0.01;

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ended {
    /// `--duration` elapsed.
    Duration,
    /// SIGINT or SIGTERM.
    Signal,
    /// No telemetry for `--silence-secs`: the daemon stopped.
    Silence,
    /// Receiving failed after the run had started.
    IpcFailure,
}

impl Ended {
    pub fn describe(self) -> &'static str {
        match self {
            Ended::Duration => "the requested duration elapsed",
            Ended::Signal => "stopped early by a signal",
            Ended::Silence => "stopped early: the telemetry stopped",
            Ended::IpcFailure => "stopped early: receiving failed",
        }
    }
}

/// The statistics a metric reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stat {
    P50,
    P90,
    P99,
    P999,
    Max,
}

impl Stat {
    pub const TABLE: [Stat; 5] = [Stat::P50, Stat::P90, Stat::P99, Stat::P999, Stat::Max];

    pub const fn name(self) -> &'static str {
        match self {
            Stat::P50 => "p50",
            Stat::P90 => "p90",
            Stat::P99 => "p99",
            Stat::P999 => "p99.9",
            Stat::Max => "max",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricSummary {
    pub key: String,
    pub label: String,
    pub count: u64,
    /// Values clamped into the histogram's fixed range (negative or above its bound).
    pub clamped: u64,
    pub p50_us: Option<f64>,
    pub p90_us: Option<f64>,
    pub p99_us: Option<f64>,
    pub p999_us: Option<f64>,
    pub max_us: Option<f64>,
    pub mean_us: Option<f64>,
}

impl MetricSummary {
    fn new(m: &Metric) -> MetricSummary {
        MetricSummary {
            key: m.id.key().into(),
            label: m.id.label().into(),
            count: m.count(),
            clamped: m.clamped(),
            p50_us: finite(m.quantile_us(0.5)),
            p90_us: finite(m.quantile_us(0.9)),
            p99_us: finite(m.quantile_us(0.99)),
            p999_us: finite(m.quantile_us(0.999)),
            max_us: finite(m.max_us()),
            mean_us: finite(m.mean_us()),
        }
    }

    pub fn stat(&self, s: Stat) -> Option<f64> {
        match s {
            Stat::P50 => self.p50_us,
            Stat::P90 => self.p90_us,
            Stat::P99 => self.p99_us,
            Stat::P999 => self.p999_us,
            Stat::Max => self.max_us,
        }
    }
}

/// Compute time as a share of the nominal period, %.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    pub p50_pct: Option<f64>,
    pub p99_pct: Option<f64>,
    pub p999_pct: Option<f64>,
    pub max_pct: Option<f64>,
}

/// Everything `profile.json` holds; `--compare` reads it back as the baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub format: String,
    pub version: u32,
    pub command: String,
    pub prefix: String,
    pub requested_duration_s: f64,
    /// First to last telemetry stamp.
    pub recorded_s: f64,
    pub ended: Ended,
    pub nominal_rate_hz: f64,
    /// From the most common step between consecutive deadlines (null in lockstep).
    pub inferred_rate_hz: Option<f64>,
    pub achieved_rate_hz: Option<f64>,
    pub lockstep: bool,
    pub ticks: u64,
    pub telemetry_received: u64,
    pub telemetry_lost: u64,
    pub telemetry_rejected: u64,
    pub restarts: u64,
    pub missed_deadlines: u64,
    /// Misses per tick run.
    pub miss_rate: f64,
    /// Of the misses, those inside a machine stall the stall probe saw, and the rest (the
    /// controller's own); none without a probe.
    pub missed_during_stalls: Option<u64>,
    pub missed_own: Option<u64>,
    /// Plan fallbacks on ticks that overlapped a stall the probe saw, and the rest.
    pub fallbacks_during_stalls: Option<u64>,
    pub fallbacks_own: Option<u64>,
    /// What the stall probe ran as and saw ("SCHED_FIFO 99 on CPUs [0, 1]: …").
    pub stall_probe: Option<String>,
    /// The planner budget the daemon reported ("H 4 N 1 M 16 Mπ 4 elites 4").
    pub planner_budget: Option<String>,
    /// The CPU the run happened on (`gaitd_stallprobe::cpu_description`).
    pub cpu: String,
    /// One line per miss-counter increase (the first [`MAX_MISS_LINES`]): when, how many, and
    /// what the stall probe saw then.
    pub miss_lines: Vec<String>,
    pub stale_state_ticks: u64,
    pub loop_allocations: u64,
    pub plan_ticks: u64,
    pub plan_fallbacks: u64,
    pub commands_seen: u64,
    pub commands_skipped: u64,
    pub budget: Budget,
    pub metrics: Vec<MetricSummary>,
    pub notes: Vec<String>,
}

/// What the recorder does not know about its run.
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub command: String,
    pub prefix: String,
    pub requested_duration_s: f64,
    pub ended: Ended,
    pub nominal_rate_hz: f64,
    /// The stall probe's record of the run, if one ran.
    pub probe: Option<ProbeRecord>,
}

/// Misses listed one by one in the report; the counts cover them all.
pub const MAX_MISS_LINES: usize = 100;

/// "at 7.66 s: 2 missed; the probe on CPU 1 was 1.3 ms late then: a machine stall".
fn miss_lines(r: &Recorder, probe: Option<&ProbeRecord>) -> Vec<String> {
    let t0 = r.first_stamp_ns().unwrap_or(0);
    r.miss_spans
        .iter()
        .take(MAX_MISS_LINES)
        .map(|m| {
            let at = m.to_ns.saturating_sub(t0) as f64 * 1e-9;
            let why = match probe.map(|p| gaitd_stallprobe::overlapping(&p.stalls, m.from_ns, m.to_ns)) {
                Some(Some(st)) => format!(
                    "the probe on CPU {} was {:.2} ms late then: a machine stall",
                    st.cpu,
                    st.late_ns as f64 * 1e-6
                ),
                Some(None) => "no probe stall then: the controller's own".into(),
                None => "no stall probe".into(),
            };
            format!(
                "at {at:.3} s: {} missed (span {:.2} ms); {why}",
                m.count,
                (m.to_ns - m.from_ns.min(m.to_ns)) as f64 * 1e-6
            )
        })
        .collect()
}

/// What a stall probe beside the run recorded.
#[derive(Debug, Clone)]
pub struct ProbeRecord {
    /// Every probe thread got SCHED_FIFO (its lateness is then the machine's).
    pub realtime: bool,
    pub cpus: Vec<usize>,
    pub stalls: Vec<gaitd_stallprobe::Stall>,
}

impl ProbeRecord {
    fn describe(&self) -> String {
        gaitd_stallprobe::describe(self.realtime, &self.cpus, &self.stalls)
    }
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// The report's notes: what qualifies the numbers, in report order.
fn notes(r: &Recorder, info: &RunInfo, metrics: &[MetricSummary]) -> Vec<String> {
    let mut notes = Vec::new();
    if let Some(hz) = r.inferred_rate_hz() {
        if ((hz - info.nominal_rate_hz) / info.nominal_rate_hz).abs() > RATE_MISMATCH {
            notes.push(format!(
                "the daemon's deadlines step at {hz:.1} Hz but --rate-hz is {}: jitter and budget \
                 are relative to --rate-hz; rerun with --rate-hz {hz:.0}",
                info.nominal_rate_hz
            ));
        }
    }
    // One note per counter that is not zero; the clamped metrics' notes go between the two groups.
    type Note = fn(u64) -> String;
    let counted = |counters: &[(u64, Note)]| -> Vec<String> {
        counters
            .iter()
            .filter(|c| c.0 > 0)
            .map(|&(n, note)| note(n))
            .collect()
    };
    notes.extend(counted(&[
        (r.lockstep_ticks, |n| {
            format!("{n} ticks had no deadline (lockstep): no wake latency or inferred rate for them")
        }),
        (r.lost, |n| {
            format!(
                "{n} telemetry samples were lost (sequence gaps): the profiler fell more than the \
                 queue depth behind; the miss and tick counts still cover them"
            )
        }),
        (r.rejected, |n| {
            format!("{n} telemetry samples failed validation and were ignored")
        }),
        (r.restarts, |n| {
            format!("the daemon restarted {n} time(s) (new session): counters were carried across")
        }),
    ]));
    notes.extend(metrics.iter().filter(|m| m.clamped > 0).map(|m| {
        format!(
            "{}: {} values outside the histogram's fixed range were clamped into it",
            m.key, m.clamped
        )
    }));
    notes.extend(counted(&[
        (r.timeline_dropped, |n| {
            format!("timeline.csv holds the first {TIMELINE_MAX_ROWS} ticks; {n} later ticks are only in the histograms")
        }),
        (r.loop_allocations(), |n| {
            format!(
                "the daemon reported {n} heap operations inside its loop (iceoryx2 allocates when a \
                 peer such as this profiler connects)"
            )
        }),
    ]));
    if info.ended != Ended::Duration {
        notes.push(format!("run {}", info.ended.describe()));
    }
    notes
}

impl Summary {
    pub fn new(r: &Recorder, info: &RunInfo) -> Summary {
        let metrics: Vec<MetricSummary> = r.metrics.iter().map(MetricSummary::new).collect();
        let notes = notes(r, info, &metrics);
        let attributed = info.probe.as_ref().map(|p| {
            let (machine, own) = gaitd_stallprobe::attribute(&r.miss_spans, &p.stalls);
            // Increments the spans could not place (the first tick of a session) count as own.
            let unplaced = r.missed_deadlines().saturating_sub(machine + own);
            (machine, own + unplaced)
        });
        let fallbacks = info
            .probe
            .as_ref()
            .map(|p| gaitd_stallprobe::attribute(&r.fallback_spans, &p.stalls));
        let b = r.plan_budget;
        let planner_budget = (b != [0; 5]).then(|| {
            use gaitd_schema::plan_budget as pb;
            format!(
                "H {} N {} M {} Mπ {} elites {}",
                b[pb::HORIZON],
                b[pb::ITERATIONS],
                b[pb::SAMPLES],
                b[pb::POLICY_SAMPLES],
                b[pb::ELITES]
            )
        });
        Summary {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
            command: info.command.clone(),
            prefix: info.prefix.clone(),
            requested_duration_s: info.requested_duration_s,
            recorded_s: r.span_s(),
            ended: info.ended,
            nominal_rate_hz: info.nominal_rate_hz,
            inferred_rate_hz: r.inferred_rate_hz(),
            achieved_rate_hz: finite(r.achieved_rate_hz()),
            lockstep: r.lockstep_ticks > 0 && r.metric(MetricId::WakeLatency).count() == 0,
            ticks: r.ticks(),
            telemetry_received: r.received,
            telemetry_lost: r.lost,
            telemetry_rejected: r.rejected,
            restarts: r.restarts,
            missed_deadlines: r.missed_deadlines(),
            miss_rate: r.miss_rate(),
            missed_during_stalls: attributed.map(|a| a.0),
            missed_own: attributed.map(|a| a.1),
            fallbacks_during_stalls: fallbacks.map(|a| a.0),
            fallbacks_own: fallbacks.map(|a| a.1),
            stall_probe: info.probe.as_ref().map(ProbeRecord::describe),
            planner_budget,
            cpu: gaitd_stallprobe::cpu_description(),
            miss_lines: miss_lines(r, info.probe.as_ref()),
            stale_state_ticks: r.stale_state_ticks(),
            loop_allocations: r.loop_allocations(),
            plan_ticks: r.plan_ticks,
            plan_fallbacks: r.plan_fallbacks,
            commands_seen: r.commands_seen,
            commands_skipped: r.commands_skipped,
            budget: Budget {
                p50_pct: finite(r.budget_pct(Some(0.5))),
                p99_pct: finite(r.budget_pct(Some(0.99))),
                p999_pct: finite(r.budget_pct(Some(0.999))),
                max_pct: finite(r.budget_pct(None)),
            },
            metrics,
            notes,
        }
    }

    pub fn metric(&self, key: &str) -> Option<&MetricSummary> {
        self.metrics.iter().find(|m| m.key == key)
    }

    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("a summary always serialises");
        s.push('\n');
        s
    }

    fn rate_line(&self) -> String {
        let achieved = self
            .achieved_rate_hz
            .map_or("n/a".into(), |v| format!("{v:.2} Hz"));
        let inferred = self
            .inferred_rate_hz
            .map_or("none (lockstep)".into(), |v| format!("{v:.2} Hz"));
        format!(
            "rate achieved {achieved}; nominal {} Hz; inferred from deadlines {inferred}",
            self.nominal_rate_hz
        )
    }

    fn counts_line(&self) -> String {
        format!(
            "ticks {}; telemetry received {}, lost {}, rejected {}; daemon restarts {}",
            self.ticks, self.telemetry_received, self.telemetry_lost, self.telemetry_rejected, self.restarts
        )
    }

    fn misses_line(&self) -> String {
        let split = match (self.missed_during_stalls, self.missed_own) {
            (Some(m), Some(o)) => format!(": {m} during machine stalls, {o} the controller's own"),
            _ => String::new(),
        };
        let fallback_split = match (self.fallbacks_during_stalls, self.fallbacks_own) {
            (Some(m), Some(o)) => format!(": {m} during machine stalls, {o} the controller's own"),
            _ => String::new(),
        };
        format!(
            "deadline misses {} ({:.4} % of ticks){split}; stale-state ticks {}; loop heap operations {}; \
             plan fallbacks {} of {} planned ticks ({:.3} %){fallback_split}",
            self.missed_deadlines,
            100.0 * self.miss_rate,
            self.stale_state_ticks,
            self.loop_allocations,
            self.plan_fallbacks,
            self.plan_ticks,
            100.0 * self.plan_fallbacks as f64 / self.plan_ticks.max(1) as f64
        )
    }

    fn probe_line(&self) -> String {
        format!(
            "stall probe: {}; planner budget: {}; CPU: {}",
            self.stall_probe.as_deref().unwrap_or("not run"),
            self.planner_budget.as_deref().unwrap_or("none"),
            self.cpu
        )
    }

    fn budget_line(&self) -> String {
        format!(
            "budget use (compute / nominal period {:.1} µs): p50 {}, p99 {}, p99.9 {}, max {}",
            1e6 / self.nominal_rate_hz,
            pct(self.budget.p50_pct),
            pct(self.budget.p99_pct),
            pct(self.budget.p999_pct),
            pct(self.budget.max_pct)
        )
    }

    fn ipc_line(&self) -> String {
        format!(
            "commands read {} (skipped between wake-ups {})",
            self.commands_seen, self.commands_skipped
        )
    }

    /// The lines above the table, in both reports.
    fn overview(&self) -> [String; 6] {
        [
            self.rate_line(),
            self.counts_line(),
            self.misses_line(),
            self.probe_line(),
            self.budget_line(),
            self.ipc_line(),
        ]
    }

    /// Each metric's label and cells: count, the statistics of [`Stat::TABLE`] (µs), clamped.
    fn table_rows(&self) -> impl Iterator<Item = (&str, Vec<String>)> {
        self.metrics.iter().map(|m| {
            let mut cells = vec![m.count.to_string()];
            cells.extend(Stat::TABLE.map(|st| us(m.stat(st))));
            cells.push(m.clamped.to_string());
            (m.label.as_str(), cells)
        })
    }

    /// The report printed at the end of a run.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "gaitd-profile: prefix '{}', {:.1} s recorded ({})",
            self.prefix,
            self.recorded_s,
            self.ended.describe()
        );
        for line in self.overview() {
            let _ = writeln!(s, "  {line}");
        }
        s.push('\n');
        text_row(&mut s, "metric (µs)", &table_header(|stat| stat.into()));
        for (label, cells) in self.table_rows() {
            text_row(&mut s, label, &cells);
        }
        if !self.notes.is_empty() {
            s.push('\n');
            for n in &self.notes {
                let _ = writeln!(s, "  note: {n}");
            }
        }
        s
    }

    /// `profile.md`: the same report with the command line and the definitions.
    pub fn markdown(&self, figures: bool) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# gaitd latency profile\n");
        let _ = writeln!(s, "Command: `{}`\n", self.command);
        let _ = writeln!(
            s,
            "Prefix `{}`; requested {} s, recorded {:.1} s ({}).\n",
            self.prefix,
            self.requested_duration_s,
            self.recorded_s,
            self.ended.describe()
        );
        for line in self.overview() {
            let _ = writeln!(s, "- {line}");
        }
        let header = table_header(|stat| format!("{stat} (µs)"));
        let _ = writeln!(s, "\n| metric | {} |", header.join(" | "));
        let _ = writeln!(s, "|---|{}", "---:|".repeat(header.len()));
        for (label, cells) in self.table_rows() {
            // The jitter label holds '|', which would end a markdown cell.
            let _ = writeln!(s, "| {} | {} |", label.replace('|', r"\|"), cells.join(" | "));
        }
        if !self.miss_lines.is_empty() {
            s.push_str(
                "\nMissed deadlines (a span runs from the previous tick's wake-up to the late command):\n\n",
            );
            for l in &self.miss_lines {
                let _ = writeln!(s, "- {l}");
            }
        }
        if !self.notes.is_empty() {
            s.push_str("\nNotes:\n\n");
            for n in &self.notes {
                let _ = writeln!(s, "- {n}");
            }
        }
        s.push_str(
            "\nDefinitions: jitter = |period − nominal period| (period = wake-up to previous wake-up, \
             the daemon's first tick excluded); wake latency = wake-up − deadline; compute = wake-up → \
             LowCmd published; state → command = LowCmd publish − the LowState's publish stamp; plan = \
             planner time on ticks that planned; IPC LowCmd = profiler read time − LowCmd publish stamp, \
             read right after the command event woke the profiler (publish → event → wake-up → read, the \
             simulator's path); telemetry delivery = profiler receive time − telemetry publish stamp, which \
             includes waiting for the profiler's next wake-up (up to one period). Percentiles come from \
             fixed-bound HdrHistograms (1 ns to 10 s, 3 significant digits); max is exact. Misses are the \
             growth of the daemon's cumulative counter over the run.\n",
        );
        if figures {
            s.push_str("\n![latency distributions](histogram.png)\n\n![timeline](timeline.png)\n");
        }
        s
    }

    /// `percentiles.csv`: one row per metric, then the budget row (in %).
    pub fn percentiles_csv(&self) -> String {
        let mut s = String::from("metric,unit,count,clamped,p50,p90,p99,p999,max,mean\n");
        for m in &self.metrics {
            let _ = write!(s, "{},us,{},{}", m.key, m.count, m.clamped);
            for v in [m.p50_us, m.p90_us, m.p99_us, m.p999_us, m.max_us, m.mean_us] {
                let _ = write!(s, ",{}", csv_num(v));
            }
            s.push('\n');
        }
        let b = &self.budget;
        let compute = self.metric(MetricId::Compute.key());
        let _ = writeln!(
            s,
            "budget,pct,{},{},{},,{},{},{},",
            compute.map_or(0, |m| m.count),
            compute.map_or(0, |m| m.clamped),
            csv_num(b.p50_pct),
            csv_num(b.p99_pct),
            csv_num(b.p999_pct),
            csv_num(b.max_pct)
        );
        s
    }
}

/// Widths of the printed table's columns after the label: count, the statistics, clamped.
const TEXT_WIDTHS: [usize; Stat::TABLE.len() + 2] = [8, 9, 9, 9, 9, 9, 7];

/// The table's column names after the label; `stat` names a statistic's column.
fn table_header(stat: impl Fn(&str) -> String) -> Vec<String> {
    let mut header = vec!["count".to_string()];
    header.extend(Stat::TABLE.map(|st| stat(st.name())));
    header.push("clamped".into());
    header
}

/// One line of the printed table.
fn text_row(s: &mut String, label: &str, cells: &[String]) {
    let _ = write!(s, "  {label:<46}");
    for (cell, width) in cells.iter().zip(TEXT_WIDTHS) {
        let _ = write!(s, " {cell:>width$}");
    }
    s.push('\n');
}

fn us(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.1}"))
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.2} %"))
}

fn csv_num(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x:.3}"))
}

/// A timeline cell: ns as µs, empty where there is no value.
fn write_us_cell(w: &mut (impl Write + ?Sized), v: Option<i32>) -> io::Result<()> {
    match v {
        Some(ns) => write!(w, ",{:.3}", ns as f64 / 1000.0),
        None => write!(w, ","),
    }
}

/// `timeline.csv`: one row per recorded tick; empty cells where a value does not exist.
pub fn write_timeline(r: &Recorder, w: &mut (impl Write + ?Sized)) -> io::Result<()> {
    writeln!(
        w,
        "t_s,tick,period_us,wake_latency_us,compute_us,plan_us,state_to_cmd_us,missed"
    )?;
    for row in &r.timeline {
        write!(w, "{:.6},{}", row.t_ns as f64 * 1e-9, row.tick)?;
        write_us_cell(w, row.period_ns)?;
        write_us_cell(w, row.wake_latency_ns)?;
        write_us_cell(w, Some(row.compute_ns))?;
        write_us_cell(w, row.plan_ns)?;
        write_us_cell(w, row.state_to_cmd_ns)?;
        writeln!(w, ",{}", row.missed)?;
    }
    Ok(())
}

/// Shell-like rendering of a command line for the report (arguments with spaces or shell
/// characters quoted).
pub fn command_line(args: impl IntoIterator<Item = String>) -> String {
    args.into_iter()
        .map(|a| {
            if a.is_empty() || a.contains(|c: char| c.is_whitespace() || "'\"$`\\".contains(c)) {
                format!("'{}'", a.replace('\'', r"'\''"))
            } else {
                a
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::record::tests::{cfg, tel};

    pub fn info() -> RunInfo {
        RunInfo {
            command: "gaitd-profile --duration 1".into(),
            prefix: "p".into(),
            requested_duration_s: 1.0,
            ended: Ended::Duration,
            nominal_rate_hz: 330.0,
            probe: None,
        }
    }

    pub fn recorded() -> Recorder {
        let mut r = Recorder::new(cfg());
        for k in 0..200 {
            let mut t = tel(7, k + 1, k, k / 100);
            t.plan_ns = 900_000 + k as i64 * 100;
            r.on_telemetry(&t, t.header.stamp_ns + 4_000);
        }
        r
    }

    #[test]
    fn json_round_trips() {
        let s = Summary::new(&recorded(), &info());
        let back: Summary = serde_json::from_str(&s.to_json()).unwrap();
        assert_eq!(back, s);
        assert_eq!((back.format.as_str(), back.version), (FORMAT, FORMAT_VERSION));
        // Empty metrics (no commands were read) are nulls, not NaN.
        let ipc = back.metric("ipc_cmd").unwrap();
        assert_eq!((ipc.count, ipc.p99_us), (0, None));
    }

    #[test]
    fn the_stall_probe_splits_the_misses_and_the_budget_is_reported() {
        let mut r = recorded();
        let mut t = tel(7, 201, 200, 1);
        t.plan_budget = [4, 1, 16, 4, 4];
        r.on_telemetry(&t, t.header.stamp_ns + 4_000);
        // The one miss is noticed at tick 100: its span runs from tick 99's wake-up.
        let woke_99 = 1_000_000_000 + 99 * crate::record::tests::P + 40_000;
        let stall = gaitd_stallprobe::Stall {
            cpu: 1,
            woke_ns: woke_99 + 2_000_000,
            late_ns: 1_500_000,
        };
        let with = |stalls: Vec<gaitd_stallprobe::Stall>| RunInfo {
            probe: Some(ProbeRecord {
                realtime: true,
                cpus: vec![0, 1],
                stalls,
            }),
            ..info()
        };
        let s = Summary::new(&r, &with(vec![stall]));
        assert_eq!((s.missed_during_stalls, s.missed_own), (Some(1), Some(0)));
        assert!(
            s.text()
                .contains("1 during machine stalls, 0 the controller's own"),
            "{}",
            s.text()
        );
        assert!(s
            .text()
            .contains("SCHED_FIFO 99 on CPUs [0, 1]: 1 wake-ups ≥ 0.3 ms late, worst 1.5 ms"));
        assert_eq!(s.planner_budget.as_deref(), Some("H 4 N 1 M 16 Mπ 4 elites 4"));
        assert_eq!(s.miss_lines.len(), 1);
        assert!(
            s.miss_lines[0].contains("1 missed") && s.miss_lines[0].contains("CPU 1 was 1.50 ms late"),
            "{:?}",
            s.miss_lines
        );
        assert!(s.markdown(false).contains("Missed deadlines"));
        let s = Summary::new(&r, &with(Vec::new()));
        assert_eq!((s.missed_during_stalls, s.missed_own), (Some(0), Some(1)));
        let s = Summary::new(&r, &info());
        assert_eq!((s.missed_during_stalls, s.stall_probe.as_deref()), (None, None));
        assert!(s.text().contains("stall probe: not run"));
    }

    #[test]
    fn the_stall_probe_splits_the_fallbacks() {
        let mut r = recorded();
        for (k, seq) in [(200, 201), (201, 202)] {
            let mut t = tel(7, seq, k, 1);
            t.plan_ns = 2_000_000;
            t.plan_fallback = 1;
            r.on_telemetry(&t, t.header.stamp_ns + 4_000);
        }
        // A stall that made tick 200 wake 40 µs late (it ended at the wake-up), none in 201.
        let woke_200 = 1_000_000_000 + 200 * crate::record::tests::P + 40_000;
        let stall = gaitd_stallprobe::Stall {
            cpu: 1,
            woke_ns: woke_200 - 1_000,
            late_ns: 30_000,
        };
        let info = RunInfo {
            probe: Some(ProbeRecord {
                realtime: true,
                cpus: vec![1],
                stalls: vec![stall],
            }),
            ..info()
        };
        let s = Summary::new(&r, &info);
        assert_eq!(s.plan_fallbacks, 2);
        assert_eq!((s.fallbacks_during_stalls, s.fallbacks_own), (Some(1), Some(1)));
        assert!(
            s.text()
                .contains("(0.990 %): 1 during machine stalls, 1 the controller's own"),
            "{}",
            s.text()
        );
    }

    #[test]
    fn summary_counts_and_text() {
        let s = Summary::new(&recorded(), &info());
        assert_eq!(s.ticks, 200);
        assert_eq!(s.missed_deadlines, 1);
        assert!((s.miss_rate - 0.005).abs() < 1e-12);
        assert_eq!(s.metric("plan").unwrap().count, 200);
        let text = s.text();
        assert!(text.contains("deadline misses 1"), "{text}");
        assert!(text.contains("compute (wake → command)"), "{text}");
        let md = s.markdown(true);
        assert!(md.contains("`gaitd-profile --duration 1`") && md.contains("histogram.png"));
        let jitter = md.lines().find(|l| l.starts_with("| tick jitter")).unwrap();
        assert_eq!(jitter.matches(" | ").count(), 7, "one cell per column: {jitter}");
        let csv = s.percentiles_csv();
        assert_eq!(csv.lines().count(), 1 + 7 + 1);
        assert!(
            csv.lines().nth(3).unwrap().starts_with("compute,us,200,0,20.0"),
            "{csv}"
        );
    }

    #[test]
    fn a_rate_mismatch_is_noted() {
        let mut i = info();
        i.nominal_rate_hz = 500.0;
        let s = Summary::new(&recorded(), &i);
        assert!(
            s.notes.iter().any(|n| n.contains("--rate-hz 330")),
            "{:?}",
            s.notes
        );
        assert!(Summary::new(&recorded(), &info()).notes.is_empty());
    }

    #[test]
    fn timeline_rows_leave_missing_values_empty() {
        let r = recorded();
        let mut out = Vec::new();
        write_timeline(&r, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 201);
        assert_eq!(lines[1], "0.000000,0,,40.000,20.000,900.000,300.000,0");
        assert!(lines[2].starts_with("0.003030,1,3031.303,"), "{}", lines[2]);
        assert!(lines[200].ends_with(",1"));
    }

    #[test]
    fn command_lines_are_quoted_where_needed() {
        let c = command_line(["gaitd-profile", "--out", "a b", "it's"].map(String::from));
        assert_eq!(c, r"gaitd-profile --out 'a b' 'it'\''s'");
    }
}
