//! `histogram.png` (one log-log distribution panel per metric and a CCDF of all of them) and
//! `timeline.png` (period, latencies and plan time against run time, misses marked), drawn
//! with plotters in the style of the expert's report (`tools/expert/src/report.rs`).

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::output::write_with;
use crate::record::{Metric, MetricId, Recorder, Row, NUM_METRICS};

/// Fonts the figures can use, in order of preference (DejaVu ships with most Linux images).
const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// One colour per metric, indexed by [`MetricId`].
const COLORS: [RGBColor; NUM_METRICS] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];
const MISS: RGBColor = RGBColor(214, 39, 40);
const RESTART: RGBColor = RGBColor(90, 90, 90);
const P99_MARK: RGBColor = RGBColor(255, 127, 14);
/// Log-spaced histogram bins per decade.
const BINS_PER_DECADE: f64 = 12.0;
/// Time buckets across the timeline (about one per pixel column).
const TIME_BUCKETS: usize = 1400;

type PlotResult<T = ()> = Result<T, Box<dyn std::error::Error>>;
type Panel<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// A distribution panel's chart: log µs against a log count or fraction.
type LogLogChart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<LogCoord<f64>, LogCoord<f64>>>;
/// A timeline panel's chart: run time (s) against `Y`.
type TimeChart<'a, 'b, Y> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, Y>>;

/// Axis numbers without needless decimals ("1000", "0.01").
fn num(v: &f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// Registers DejaVu Sans as "sans-serif": same approach as tools/expert/src/report.rs (ten
/// lines do not warrant a shared crate), done once per process because the bytes are leaked.
fn register_font() -> Result<(), String> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let path = FONT_PATHS
                .iter()
                .find(|p| Path::new(p).exists())
                .ok_or_else(|| format!("no TrueType font for the figures; looked for {FONT_PATHS:?}"))?;
            let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
            // plotters keeps fonts for the life of the process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| format!("{path} is not a usable font"))
        })
        .clone()
}

/// Writes both figures into `dir`, each atomically.
pub fn write(dir: &Path, r: &Recorder) -> Result<(), String> {
    register_font()?;
    write_with(&dir.join("histogram.png"), |p| histogram_figure(p, r))?;
    write_with(&dir.join("timeline.png"), |p| timeline_figure(p, r))
}

/// (value µs, count) of every recorded histogram value.
fn recorded_us(m: &Metric) -> Vec<(f64, u64)> {
    m.hist
        .iter_recorded()
        .map(|v| (v.value_iterated_to() as f64 / 1000.0, v.count_at_value()))
        .collect()
}

/// Counts in log-spaced bins: (lower edge, upper edge, count), µs.
pub fn log_bins(values: &[(f64, u64)]) -> Vec<(f64, f64, u64)> {
    let Some(lo) = values.iter().map(|v| v.0).reduce(f64::min) else {
        return Vec::new();
    };
    let hi = values.iter().map(|v| v.0).fold(lo, f64::max);
    let start = (lo.log10() * BINS_PER_DECADE).floor();
    let n = ((hi.log10() * BINS_PER_DECADE).floor() - start) as usize + 1;
    let edge = |i: f64| 10f64.powf((start + i) / BINS_PER_DECADE);
    let mut bins: Vec<(f64, f64, u64)> = (0..n)
        .map(|i| (edge(i as f64), edge(i as f64 + 1.0), 0))
        .collect();
    for &(v, c) in values {
        let i = ((v.log10() * BINS_PER_DECADE).floor() - start) as usize;
        bins[i.min(n - 1)].2 += c;
    }
    bins
}

/// P(X ≥ x) at each recorded value x.
pub fn ccdf(values: &[(f64, u64)]) -> Vec<(f64, f64)> {
    let n: u64 = values.iter().map(|v| v.1).sum();
    let mut above = n;
    values
        .iter()
        .map(|&(v, c)| {
            let p = above as f64 / n as f64;
            above -= c;
            (v, p)
        })
        .collect()
}

/// A log x axis around the values, at least a decade wide.
fn x_range(values: &[(f64, u64)]) -> (f64, f64) {
    let lo = values.iter().map(|v| v.0).fold(f64::INFINITY, f64::min);
    let hi = values.iter().map(|v| v.0).fold(0.0, f64::max);
    (lo / 1.5, (hi * 1.5).max(lo * 10.0))
}

fn no_data(panel: &Panel<'_>, title: &str, why: &str) -> PlotResult {
    let (w, h) = panel.dim_in_pixel();
    panel.draw(&Text::new(title.to_string(), (20, 12), ("sans-serif", 18)))?;
    panel.draw(&Text::new(
        why.to_string(),
        (w as i32 / 2 - 80, h as i32 / 2),
        ("sans-serif", 16).into_font().color(&BLACK.mix(0.6)),
    ))?;
    Ok(())
}

/// A series' sample in the legend: a short line drawn in `style`.
fn legend_mark(style: ShapeStyle) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style)
}

/// The legend box of every panel.
fn legend<'a, DB: DrawingBackend + 'a, X: Ranged, Y: Ranged>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    position: SeriesLabelPosition,
    font_size: u32,
) -> PlotResult
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(position)
        .label_font(("sans-serif", font_size))
        .draw()?;
    Ok(())
}

/// A log-log chart of a distribution: µs on x, `y_desc` on y.
fn distribution_chart<'a, 'b>(
    panel: &Panel<'b>,
    caption: &str,
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
    y_desc: &str,
    y_labels: usize,
    y_format: &dyn Fn(&f64) -> String,
) -> PlotResult<LogLogChart<'a, 'b>> {
    let mut chart = ChartBuilder::on(panel)
        .caption(caption, ("sans-serif", 17))
        .margin(10)
        .x_label_area_size(38)
        .y_label_area_size(55)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("µs (log)")
        .y_desc(y_desc)
        .x_labels(6)
        .y_labels(y_labels)
        .x_label_formatter(&num)
        .y_label_formatter(y_format)
        .draw()?;
    Ok(chart)
}

fn metric_panel(panel: &Panel<'_>, m: &Metric, color: RGBColor) -> PlotResult {
    let values = recorded_us(m);
    let title = m.id.label();
    if values.is_empty() {
        return no_data(panel, title, "no samples");
    }
    let bins = log_bins(&values);
    let x = x_range(&values);
    // Headroom above the tallest bar for the legend.
    let top = bins.iter().map(|b| b.2).max().unwrap_or(1) as f64 * 30.0;
    let caption = format!("{title}  (n = {})", m.count());
    let mut chart = distribution_chart(panel, &caption, x, (0.5, top), "ticks (log)", 5, &num)?;
    chart.draw_series(
        bins.iter()
            .filter(|b| b.2 > 0)
            .map(|b| Rectangle::new([(b.0, 0.5), (b.1, b.2 as f64)], color.mix(0.8).filled())),
    )?;
    let marks = [
        ("p50", m.quantile_us(0.5), BLACK),
        ("p99", m.quantile_us(0.99), P99_MARK),
        // A negative max (every value clamped up to 1 ns) has no place on a log axis.
        ("max", m.max_us().max(x.0), MISS),
    ];
    for (name, v, c) in marks {
        chart
            .draw_series(DashedLineSeries::new(
                [(v, 0.5), (v, top)],
                6,
                4,
                c.stroke_width(2),
            ))?
            .label(format!("{name} {v:.1} µs"))
            .legend(legend_mark(c.stroke_width(2)));
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight, 14)
}

fn ccdf_panel(panel: &Panel<'_>, r: &Recorder) -> PlotResult {
    let series: Vec<(MetricId, Vec<(f64, f64)>)> = r
        .metrics
        .iter()
        .filter(|m| m.count() > 0)
        .map(|m| (m.id, ccdf(&recorded_us(m))))
        .collect();
    if series.is_empty() {
        return no_data(panel, "CCDF", "no samples");
    }
    let all: Vec<(f64, u64)> = series.iter().flat_map(|s| s.1.iter().map(|p| (p.0, 1))).collect();
    let n_max = r.metrics.iter().map(Metric::count).max().unwrap_or(1) as f64;
    let mut chart = distribution_chart(
        panel,
        "all metrics: fraction of samples ≥ x",
        x_range(&all),
        (0.5 / n_max, 1.5),
        "P(X ≥ x) (log)",
        6,
        &|v| format!("{v:e}"),
    )?;
    for (id, pts) in series {
        let c = COLORS[id as usize];
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
            .label(id.key())
            .legend(legend_mark(c.stroke_width(2)));
    }
    legend(&mut chart, SeriesLabelPosition::LowerLeft, 13)
}

fn histogram_figure(path: &Path, r: &Recorder) -> PlotResult {
    let root = BitMapBackend::new(path, (1840, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    // One panel per metric, the CCDF in the last of the 2 × 4.
    let panels = root.split_evenly((2, 4));
    for (panel, m) in panels.iter().zip(&r.metrics) {
        metric_panel(panel, m, COLORS[m.id as usize])?;
    }
    ccdf_panel(&panels[NUM_METRICS], r)?;
    root.present()?;
    Ok(())
}

/// Per time bucket: (bucket start s, min, max) of one column of the timeline, µs.
pub type Envelope = Vec<(f64, f64, f64)>;

pub fn envelope(rows: &[Row], t_end_s: f64, get: impl Fn(&Row) -> Option<i32>) -> Envelope {
    let width = t_end_s.max(1e-9) / TIME_BUCKETS as f64;
    let mut out: Envelope = Vec::new();
    let mut cur: Option<(usize, f64, f64)> = None;
    for row in rows {
        let Some(v) = get(row) else { continue };
        let v = v as f64 / 1000.0;
        let b = ((row.t_ns as f64 * 1e-9 / width) as usize).min(TIME_BUCKETS - 1);
        cur = match cur {
            Some((cb, lo, hi)) if cb == b => Some((cb, lo.min(v), hi.max(v))),
            Some((cb, lo, hi)) => {
                out.push((cb as f64 * width, lo, hi));
                Some((b, v, v))
            }
            None => Some((b, v, v)),
        };
    }
    if let Some((cb, lo, hi)) = cur {
        out.push((cb as f64 * width, lo, hi));
    }
    out
}

/// A timeline panel: run time on x up to `t_end`, `y` on y, with the daemon restarts (grey)
/// and deadline misses (red) as vertical lines behind the data.
fn timeline_chart<'a, 'b, Y>(
    panel: &Panel<'b>,
    r: &Recorder,
    t_end: f64,
    caption: &str,
    y_desc: &str,
    y: Y,
) -> PlotResult<TimeChart<'a, 'b, Y::CoordDescType>>
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let mut chart = ChartBuilder::on(panel)
        .caption(caption, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..t_end, y)?;
    chart
        .configure_mesh()
        .x_desc("run time (s)")
        .y_desc(y_desc)
        .x_label_formatter(&num)
        .y_label_formatter(&num)
        .draw()?;
    let y = chart.y_range();
    let vertical = |t_ns: u64, style: ShapeStyle| {
        let t = t_ns as f64 * 1e-9;
        PathElement::new(vec![(t, y.start), (t, y.end)], style)
    };
    if !r.restart_times_ns.is_empty() {
        let style = RESTART.stroke_width(3);
        chart
            .draw_series(r.restart_times_ns.iter().map(|&t| vertical(t, style)))?
            .label(format!("daemon restart ({})", r.restart_times_ns.len()))
            .legend(legend_mark(style));
    }
    if !r.miss_times_ns.is_empty() {
        let style = MISS.mix(0.6).stroke_width(1);
        chart
            .draw_series(r.miss_times_ns.iter().map(|&t| vertical(t, style)))?
            .label(format!("deadline miss ({})", r.missed_deadlines()))
            .legend(legend_mark(MISS.stroke_width(2)));
    }
    Ok(chart)
}

/// The min–max band of each time bucket, at least `min_height` tall so a constant value shows.
fn band_series<Y: Ranged<ValueType = f64>>(
    chart: &mut TimeChart<'_, '_, Y>,
    band: &Envelope,
    color: RGBColor,
    label: &str,
    min_height: f64,
) -> PlotResult {
    let style = color.stroke_width(2);
    chart
        .draw_series(
            band.iter()
                .map(|&(t, lo, hi)| PathElement::new(vec![(t, lo), (t, hi.max(lo + min_height))], style)),
        )?
        .label(label)
        .legend(legend_mark(style));
    Ok(())
}

/// What every timeline panel shares.
struct Timeline<'r> {
    r: &'r Recorder,
    /// Run time of the last row, s.
    t_end: f64,
    nominal_us: f64,
}

impl Timeline<'_> {
    fn envelope(&self, get: impl Fn(&Row) -> Option<i32>) -> Envelope {
        envelope(&self.r.timeline, self.t_end, get)
    }

    /// Period: the min–max band of each time bucket, the nominal period dashed.
    fn period_panel(&self, panel: &Panel<'_>) -> PlotResult {
        let period = self.envelope(|x| x.period_ns);
        if period.is_empty() {
            return no_data(panel, "tick period", "no periods recorded");
        }
        let lo = period.iter().map(|p| p.1).fold(self.nominal_us, f64::min);
        let hi = period.iter().map(|p| p.2).fold(self.nominal_us, f64::max);
        let pad = ((hi - lo) * 0.08).max(5.0);
        // Extra room on top for the legend.
        let (y0, y1) = (lo - pad, hi + 3.0 * pad);
        let caption = "tick period (wake-up to previous wake-up): min–max per time bucket";
        let mut chart = timeline_chart(panel, self.r, self.t_end, caption, "period (µs)", y0..y1)?;
        band_series(&mut chart, &period, COLORS[0], "period", (y1 - y0) * 0.002)?;
        self.period_line(&mut chart, &self.nominal_label())?;
        legend(&mut chart, SeriesLabelPosition::UpperRight, 14)
    }

    /// Latencies: the max of each bucket on a log axis, the deadline (one period) dashed.
    fn latency_panel(&self, panel: &Panel<'_>) -> PlotResult {
        type Get = fn(&Row) -> Option<i32>;
        let columns: [(MetricId, Get); 3] = [
            (MetricId::WakeLatency, |x| x.wake_latency_ns),
            (MetricId::Compute, |x| Some(x.compute_ns)),
            (MetricId::StateToCmd, |x| x.state_to_cmd_ns),
        ];
        let lat: Vec<(MetricId, Envelope)> = columns
            .iter()
            .map(|(id, get)| (*id, self.envelope(get)))
            .filter(|s| !s.1.is_empty())
            .collect();
        let maxima = || lat.iter().flat_map(|s| s.1.iter().map(|p| p.2));
        // Headroom: the legend sits above the data.
        let hi = maxima().fold(self.nominal_us, f64::max) * 12.0;
        // A log axis needs a positive floor.
        let lo = maxima().fold(self.nominal_us, f64::min).max(0.5) / 2.0;
        let caption = "latencies: max per time bucket";
        let mut chart = timeline_chart(
            panel,
            self.r,
            self.t_end,
            caption,
            "µs (log)",
            (lo..hi).log_scale(),
        )?;
        let bucket_s = self.t_end / TIME_BUCKETS as f64;
        for (id, pts) in &lat {
            let color = COLORS[*id as usize];
            let line = |run: &[(f64, f64, f64)]| {
                LineSeries::new(run.iter().map(|p| (p.0, p.2.max(lo))), color.stroke_width(1))
            };
            // No line across a stretch without ticks (a restart, a stalled daemon).
            let mut runs = pts.chunk_by(|a, b| b.0 - a.0 < 3.0 * bucket_s);
            chart
                .draw_series(line(runs.next().unwrap_or(&[])))?
                .label(id.label())
                .legend(legend_mark(color.stroke_width(2)));
            for run in runs {
                chart.draw_series(line(run))?;
            }
        }
        self.period_line(&mut chart, "one period: the command's deadline")?;
        legend(&mut chart, SeriesLabelPosition::UpperRight, 14)
    }

    /// Plan time (drawn only when a planner ran): min–max band per bucket against the period.
    fn plan_panel(&self, panel: &Panel<'_>, plan: &Envelope) -> PlotResult {
        let hi = plan.iter().map(|p| p.2).fold(self.nominal_us, f64::max) * 1.25;
        let caption = "plan time: min–max per time bucket";
        let mut chart = timeline_chart(panel, self.r, self.t_end, caption, "plan (µs)", 0f64..hi)?;
        let color = COLORS[MetricId::Plan as usize];
        band_series(&mut chart, plan, color, "plan time", hi * 0.002)?;
        self.period_line(&mut chart, &self.nominal_label())?;
        legend(&mut chart, SeriesLabelPosition::UpperRight, 14)
    }

    fn nominal_label(&self) -> String {
        format!("nominal period {:.1} µs", self.nominal_us)
    }

    /// The nominal period as a dashed horizontal line across the run.
    fn period_line<Y: Ranged<ValueType = f64>>(
        &self,
        chart: &mut TimeChart<'_, '_, Y>,
        label: &str,
    ) -> PlotResult {
        let us = self.nominal_us;
        let style = BLACK.stroke_width(2);
        chart
            .draw_series(DashedLineSeries::new([(0.0, us), (self.t_end, us)], 8, 5, style))?
            .label(label)
            .legend(legend_mark(style));
        Ok(())
    }
}

fn timeline_figure(path: &Path, r: &Recorder) -> PlotResult {
    let rows = &r.timeline;
    let t_end = rows.last().map_or(1.0, |x| x.t_ns as f64 * 1e-9).max(1e-3);
    let timeline = Timeline {
        r,
        t_end,
        nominal_us: r.cfg.nominal_period_ns as f64 / 1000.0,
    };
    let plan = timeline.envelope(|x| x.plan_ns);
    let n_panels = if plan.is_empty() { 2 } else { 3 };
    let root = BitMapBackend::new(path, (1840, 400 * n_panels as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((n_panels, 1));
    timeline.period_panel(&panels[0])?;
    timeline.latency_panel(&panels[1])?;
    if !plan.is_empty() {
        timeline.plan_panel(&panels[2], &plan)?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::tests::{cfg, tel};

    #[test]
    fn log_bins_cover_every_count() {
        let v = [(0.9, 3), (1.0, 1), (10.0, 5), (999.0, 2)];
        let bins = log_bins(&v);
        assert_eq!(bins.iter().map(|b| b.2).sum::<u64>(), 11);
        for &(x, _) in &v {
            assert!(
                bins.iter().any(|b| b.0 <= x * 1.000001 && x < b.1 * 1.000001),
                "{x}"
            );
        }
        assert!(log_bins(&[]).is_empty());
    }

    #[test]
    fn ccdf_starts_at_one_and_ends_at_one_over_n() {
        let c = ccdf(&[(1.0, 2), (2.0, 1), (5.0, 1)]);
        assert_eq!(c, vec![(1.0, 1.0), (2.0, 0.5), (5.0, 0.25)]);
    }

    #[test]
    fn envelopes_hold_the_extremes_per_bucket() {
        let mut r = Recorder::new(cfg());
        for k in 0..5000 {
            let mut t = tel(7, k + 1, k, 0);
            t.compute_ns = if k == 2500 { 900_000 } else { 20_000 };
            r.on_telemetry(&t, t.header.stamp_ns);
        }
        let t_end = r.timeline.last().unwrap().t_ns as f64 * 1e-9;
        let e = envelope(&r.timeline, t_end, |x| Some(x.compute_ns));
        assert!(e.len() <= TIME_BUCKETS && e.len() > TIME_BUCKETS / 2);
        assert_eq!(e.iter().map(|p| p.2).fold(0.0, f64::max), 900.0);
        assert!(e.iter().all(|p| p.1 == 20.0));
    }

    #[test]
    fn figures_are_written() {
        let mut r = Recorder::new(cfg());
        for k in 0..3000 {
            let mut t = tel(7, k + 1, k, k / 1000);
            t.period_ns += (k as i64 % 7) * 3_000;
            t.plan_ns = 1_500_000 + (k as i64 % 13) * 20_000;
            r.on_telemetry(&t, t.header.stamp_ns + 30_000);
        }
        let dir = std::env::temp_dir().join(format!("gaitd-profile-fig-{}", std::process::id()));
        crate::output::prepare_dir(&dir).unwrap();
        write(&dir, &r).unwrap();
        for f in ["histogram.png", "timeline.png"] {
            assert!(std::fs::metadata(dir.join(f)).unwrap().len() > 10_000, "{f}");
        }
        // An empty run still draws (panels say there is nothing).
        write(&dir, &Recorder::new(cfg())).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
