//! Inline SVG plots for the report: tip depth vs time, d_rcm vs time (from run time series) and
//! detection latency per fault (from campaign rows). Plain SVG text, no scripts, so the HTML stays
//! one self-contained file that any browser (or a headless one in a test) renders.

use super::inputs::{CampaignRecord, RunRecord};
use super::render::esc;
use super::specs::Specs;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write;

/// Most points kept per series; longer series are decimated (keeping every n-th point).
pub const MAX_POINTS: usize = 1500;

/// One named line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// A labelled horizontal reference line (a limit or a target).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefLine {
    pub label: String,
    pub y: f64,
}

/// Detection latency of one fault over all its campaign rows.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyBar {
    pub fault: String,
    pub runs: usize,
    pub detected: usize,
    pub max_ms: Option<f64>,
    pub median_ms: Option<f64>,
    /// The catalogue's allowed latency (largest over the rows), ms.
    pub limit_ms: Option<f64>,
}

/// Everything the three plots show.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PlotData {
    pub depth: Vec<Series>,
    pub depth_refs: Vec<RefLine>,
    pub d_rcm: Vec<Series>,
    pub d_rcm_refs: Vec<RefLine>,
    pub latency: Vec<LatencyBar>,
}

fn decimate(points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    if points.len() <= MAX_POINTS {
        return points;
    }
    let step = points.len().div_ceil(MAX_POINTS);
    points.into_iter().step_by(step).collect()
}

impl PlotData {
    /// Collect plot data; reference lines come from the requirements' acceptance limits so the
    /// plots show exactly the bounds the report judges against.
    pub fn from_inputs(specs: &Specs, campaigns: &[CampaignRecord], runs: &[RunRecord]) -> Self {
        let mut p = PlotData::default();
        for r in runs {
            let Some(ts) = &r.timeseries else { continue };
            let pick = |col: &[Option<f64>]| decimate(ts.t_s.iter().zip(col).filter_map(|(t, v)| v.map(|v| (*t, v))).collect());
            let d = pick(&ts.depth_um);
            if !d.is_empty() {
                p.depth.push(Series { name: r.name.clone(), points: d });
            }
            let rc = pick(&ts.d_rcm_um);
            if !rc.is_empty() {
                p.d_rcm.push(Series { name: r.name.clone(), points: rc });
            }
        }
        let mut targets: Vec<f64> = runs.iter().filter_map(|r| r.summary.target_depth_um).collect();
        targets.sort_by(f64::total_cmp);
        targets.dedup();
        for t in targets {
            p.depth_refs.push(RefLine { label: format!("target {t:.0} µm"), y: t });
        }
        for req in &specs.requirements.requirements {
            if matches!(req.acceptance.metric.as_deref(), Some("peak_d_rcm_um" | "max_d_rcm_um")) {
                p.d_rcm_refs.push(RefLine { label: format!("{} {:.0} {}", req.id, req.acceptance.limit, req.acceptance.unit), y: req.acceptance.limit });
            }
        }
        let mut by_fault: BTreeMap<String, Vec<&super::inputs::CampaignRow>> = BTreeMap::new();
        for c in campaigns {
            for row in &c.results.runs {
                if let Some(f) = &row.fault {
                    by_fault.entry(f.clone()).or_default().push(row);
                }
            }
        }
        for (fault, rows) in by_fault {
            let mut lat: Vec<f64> = rows.iter().filter(|r| r.detected).filter_map(|r| r.latency_ms).collect();
            lat.sort_by(f64::total_cmp);
            p.latency.push(LatencyBar {
                fault,
                runs: rows.len(),
                detected: rows.iter().filter(|r| r.detected).count(),
                max_ms: lat.last().copied(),
                median_ms: perception::stats::quantile_sorted(&lat, 0.5),
                limit_ms: rows.iter().filter_map(|r| r.max_latency_ms).reduce(f64::max),
            });
        }
        p
    }
}

const COLORS: [&str; 6] = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#17becf"];

fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<(f64, String)> {
    let span = (hi - lo).max(1e-12);
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let mut k = (lo / step).ceil();
    let mut out = Vec::new();
    while k * step <= hi + step * 1e-9 && out.len() < 50 {
        let v = k * step;
        // Multiples of the step, printed at the step's precision (no "-0", no 0.30000000000000004).
        let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
        out.push((v, format!("{v:.decimals$}")));
        k += 1.0;
    }
    out
}

/// Decade ticks for a log axis.
fn log_ticks(lo: f64, hi: f64) -> Vec<(f64, String)> {
    let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    (a..=b)
        .map(|e| {
            let v = 10f64.powi(e);
            let label = if e < 0 { format!("{v:.prec$}", prec = (-e) as usize) } else { format!("{v:.0}") };
            (v, label)
        })
        .collect()
}

pub fn empty_plot(id: &str, title: &str, note: &str) -> String {
    format!(
        r##"<svg id="{id}" class="plot" xmlns="http://www.w3.org/2000/svg" width="720" height="120" viewBox="0 0 720 120" role="img" aria-label="{t}"><title>{t}</title><rect x="0.5" y="0.5" width="719" height="119" fill="#fafafa" stroke="#bbb"/><text x="360" y="30" text-anchor="middle" font-size="15" font-weight="bold">{t}</text><text x="360" y="70" text-anchor="middle" font-size="13" fill="#a00">{n}</text></svg>"##,
        t = esc(title),
        n = esc(note)
    )
}

/// A labelled span of the x axis shaded behind the lines (a workflow phase).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Band {
    pub label: String,
    pub from: f64,
    pub to: f64,
}

/// A line chart as an `<svg>` element. `invert_y` draws larger values lower (depth).
pub fn line_chart(id: &str, title: &str, x_label: &str, y_label: &str, series: &[Series], refs: &[RefLine], invert_y: bool) -> String {
    if series.iter().all(|s| s.points.is_empty()) {
        return empty_plot(id, title, "no time series in the given runs: pass --runs DIR with timeseries.csv");
    }
    line_chart_with_bands(id, title, x_label, y_label, series, refs, &[], invert_y)
}

/// [`line_chart`] with `bands` shaded behind the lines, alternately, each labelled at its top.
#[allow(clippy::too_many_arguments)]
pub fn line_chart_with_bands(
    id: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    refs: &[RefLine],
    bands: &[Band],
    invert_y: bool,
) -> String {
    if series.iter().all(|s| s.points.is_empty()) {
        return empty_plot(id, title, "no data to plot");
    }
    let f = Frame::fit(series, refs, invert_y);
    let (w, h, l, r) = (f.w, f.h, f.l, f.r);
    let mut s = String::new();
    let _ = write!(
        s,
        r##"<svg id="{id}" class="plot" xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" aria-label="{tt}"><title>{tt}</title><rect x="0" y="0" width="{w}" height="{h}" fill="white"/><text x="{cx}" y="22" text-anchor="middle" font-size="15" font-weight="bold">{tt}</text>"##,
        tt = esc(title),
        cx = (l + w - r) / 2.0
    );
    write_grid(&mut s, &f);
    write_bands(&mut s, &f, bands);
    write_axes(&mut s, &f, x_label, y_label);
    write_lines(&mut s, &f, series, refs);
    s.push_str("</svg>");
    s
}

/// Geometry of a line chart (size and margins, in px) and the data range it shows.
struct Frame {
    w: f64,
    h: f64,
    l: f64,
    r: f64,
    t: f64,
    b: f64,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    invert_y: bool,
}

impl Frame {
    /// The fixed chart size, with axes spanning every point and reference line (y padded by 5 % of
    /// its span, at least 1).
    fn fit(series: &[Series], refs: &[RefLine], invert_y: bool) -> Self {
        let (w, h, l, r, t, b) = (720.0, 360.0, 70.0, 170.0, 36.0, 46.0);
        let xs = series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
        let ys = series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).chain(refs.iter().map(|r| r.y));
        let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let (mut y0, mut y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let pad = ((y1 - y0) * 0.05).max(1.0);
        y0 -= pad;
        y1 += pad;
        let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
        Self { w, h, l, r, t, b, x0, x1, y0, y1, invert_y }
    }

    /// SVG x of data x.
    fn px(&self, x: f64) -> f64 {
        self.l + (x - self.x0) / (self.x1 - self.x0) * (self.w - self.l - self.r)
    }

    /// SVG y of data y (larger values lower when `invert_y`).
    fn py(&self, y: f64) -> f64 {
        let f = (y - self.y0) / (self.y1 - self.y0);
        if self.invert_y {
            self.t + f * (self.h - self.t - self.b)
        } else {
            self.h - self.b - f * (self.h - self.t - self.b)
        }
    }
}

/// Grid lines with their tick labels on both axes.
fn write_grid(s: &mut String, f: &Frame) {
    let (w, h, l, r, t, b) = (f.w, f.h, f.l, f.r, f.t, f.b);
    for (tx, tx_label) in nice_ticks(f.x0, f.x1, 8) {
        let x = f.px(tx);
        let _ = write!(
            s,
            r##"<line x1="{x:.1}" y1="{t}" x2="{x:.1}" y2="{yb}" stroke="#eee"/><text x="{x:.1}" y="{ty}" text-anchor="middle" font-size="11">{tx_label}</text>"##,
            yb = h - b,
            ty = h - b + 15.0
        );
    }
    for (ty, ty_label) in nice_ticks(f.y0, f.y1, 6) {
        let y = f.py(ty);
        let _ = write!(
            s,
            r##"<line x1="{l}" y1="{y:.1}" x2="{xr}" y2="{y:.1}" stroke="#eee"/><text x="{tx}" y="{yy:.1}" text-anchor="end" font-size="11">{ty_label}</text>"##,
            xr = w - r,
            tx = l - 6.0,
            yy = y + 4.0
        );
    }
}

/// Shaded x spans, clipped to the plot; a label is shown only where it fits.
fn write_bands(s: &mut String, f: &Frame, bands: &[Band]) {
    let (h, t, b) = (f.h, f.t, f.b);
    for (i, band) in bands.iter().enumerate() {
        let (a, z) = (f.px(band.from.max(f.x0)), f.px(band.to.min(f.x1)));
        if !(z > a) {
            continue;
        }
        let fill = if i % 2 == 0 { "#eef3fb" } else { "#f7f7f7" };
        let _ = write!(
            s,
            r##"<rect class="band" x="{a:.1}" y="{t}" width="{bw:.1}" height="{ph}" fill="{fill}" fill-opacity="0.8"><title>{lab}</title></rect><text x="{cx:.1}" y="{ty}" text-anchor="middle" font-size="9" fill="#678">{short}</text>"##,
            bw = z - a,
            ph = h - t - b,
            lab = esc(&band.label),
            cx = (a + z) / 2.0,
            ty = t + 10.0 + (i % 2) as f64 * 10.0,
            short = if z - a > 6.0 * band.label.len() as f64 { esc(&band.label) } else { String::new() }
        );
    }
}

/// The plot-area border and both axis labels.
fn write_axes(s: &mut String, f: &Frame, x_label: &str, y_label: &str) {
    let (w, h, l, r, t, b) = (f.w, f.h, f.l, f.r, f.t, f.b);
    let _ = write!(s, r##"<rect x="{l}" y="{t}" width="{pw}" height="{ph}" fill="none" stroke="#444"/>"##, pw = w - l - r, ph = h - t - b);
    let _ = write!(s, r##"<text x="{cx}" y="{yy}" text-anchor="middle" font-size="12">{xl}</text>"##, cx = (l + w - r) / 2.0, yy = h - 8.0, xl = esc(x_label));
    let _ = write!(
        s,
        r##"<text transform="translate(16 {cy}) rotate(-90)" text-anchor="middle" font-size="12">{yl}</text>"##,
        cy = (t + h - b) / 2.0,
        yl = esc(y_label)
    );
}

/// Dashed reference lines, then the series, each with its legend entry at the right.
fn write_lines(s: &mut String, f: &Frame, series: &[Series], refs: &[RefLine]) {
    let (w, l, r) = (f.w, f.l, f.r);
    let mut legend_y = f.t + 10.0;
    for rl in refs {
        let y = f.py(rl.y);
        let _ = write!(s, r##"<line x1="{l}" y1="{y:.1}" x2="{xr}" y2="{y:.1}" stroke="#c00" stroke-dasharray="6 4"/>"##, xr = w - r);
        let _ = write!(s, r##"<text x="{lx}" y="{legend_y:.1}" font-size="11" fill="#c00">– – {lab}</text>"##, lx = w - r + 8.0, lab = esc(&rl.label));
        legend_y += 16.0;
    }
    for (i, se) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let pts: String = se.points.iter().map(|(x, y)| format!("{:.1},{:.1}", f.px(*x), f.py(*y))).collect::<Vec<_>>().join(" ");
        let _ = write!(
            s,
            r##"<polyline class="series" fill="none" stroke="{c}" stroke-width="1.5" points="{pts}"><title>{n}</title></polyline>"##,
            n = esc(&se.name)
        );
        let _ = write!(s, r##"<text x="{lx}" y="{legend_y:.1}" font-size="11" fill="{c}">— {n}</text>"##, lx = w - r + 8.0, n = esc(&se.name));
        legend_y += 16.0;
    }
}

/// Horizontal bar chart of detection latency per fault, with the allowed latency as a tick.
pub fn latency_chart(id: &str, bars: &[LatencyBar]) -> String {
    let title = "Detection latency per fault (max over runs)";
    if bars.is_empty() {
        return empty_plot(id, title, "no fault-injection rows in the given campaign results: pass --campaign-results DIR");
    }
    let (w, l, r, t, row) = (720.0, 210.0, 90.0, 40.0, 20.0);
    let h = t + row * bars.len() as f64 + 40.0;
    // Latencies span from sub-millisecond (encoder checks) to one OCT volume (2.4 s): log axis.
    let values: Vec<f64> = bars.iter().flat_map(|b| [b.max_ms, b.limit_ms]).flatten().filter(|v| *v > 0.0).collect();
    let vmin = values.iter().copied().fold(f64::INFINITY, f64::min).clamp(1e-3, 1.0);
    let vmax = values.iter().copied().fold(1.0f64, f64::max);
    let (d0, d1) = (10f64.powf(vmin.log10().floor()), 10f64.powf(vmax.log10().ceil().max(vmin.log10().floor() + 1.0)));
    let px = |v: f64| l + ((v.max(d0).log10() - d0.log10()) / (d1.log10() - d0.log10())) * (w - l - r);
    let mut s = String::new();
    let _ = write!(
        s,
        r##"<svg id="{id}" class="plot" xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" aria-label="{title}"><title>{title}</title><rect x="0" y="0" width="{w}" height="{h}" fill="white"/><text x="{cx}" y="22" text-anchor="middle" font-size="15" font-weight="bold">{title}</text>"##,
        cx = w / 2.0
    );
    for (tx, label) in log_ticks(d0, d1) {
        let x = px(tx);
        let _ = write!(
            s,
            r##"<line x1="{x:.1}" y1="{t}" x2="{x:.1}" y2="{yb}" stroke="#eee"/><text x="{x:.1}" y="{ty}" text-anchor="middle" font-size="11">{label}</text>"##,
            yb = h - 34.0,
            ty = h - 20.0
        );
    }
    let _ = write!(
        s,
        r##"<text x="{cx}" y="{yy}" text-anchor="middle" font-size="12">detection latency (ms, simulated time, log scale); black tick: allowed latency</text>"##,
        cx = (l + w - r) / 2.0,
        yy = h - 5.0
    );
    for (i, b) in bars.iter().enumerate() {
        let y = t + row * i as f64;
        let missed = b.detected < b.runs;
        let over = matches!((b.max_ms, b.limit_ms), (Some(m), Some(lim)) if m > lim);
        let color = if missed || over { "#d62728" } else { "#2ca02c" };
        let _ = write!(s, r##"<text x="{tx}" y="{yy:.1}" text-anchor="end" font-size="11">{f}</text>"##, tx = l - 6.0, yy = y + 14.0, f = esc(&b.fault));
        if let Some(m) = b.max_ms {
            let _ = write!(
                s,
                r##"<rect class="bar" x="{l}" y="{yy:.1}" width="{bw:.1}" height="{bh}" fill="{color}"><title>{f}: max {m:.2} ms, median {md:.2} ms, {d}/{n} detected</title></rect>"##,
                yy = y + 3.0,
                bw = (px(m) - l).max(1.0),
                bh = row - 6.0,
                f = esc(&b.fault),
                md = b.median_ms.unwrap_or(m),
                d = b.detected,
                n = b.runs
            );
        }
        if let Some(lim) = b.limit_ms {
            let x = px(lim);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{y1:.1}" stroke="#000" stroke-width="2"><title>allowed {lim} ms</title></line>"##,
                y0 = y + 1.0,
                y1 = y + row - 1.0
            );
        }
        let label = if missed { format!("{}/{} detected", b.detected, b.runs) } else { b.max_ms.map(|m| format!("{m:.1} ms")).unwrap_or_default() };
        let _ = write!(s, r##"<text x="{tx}" y="{yy:.1}" font-size="11" fill="{color}">{label}</text>"##, tx = w - r + 6.0, yy = y + 14.0);
    }
    s.push_str("</svg>");
    s
}
