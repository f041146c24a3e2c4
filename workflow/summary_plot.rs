//! The run at a glance as one SVG: `run` writes `summary.svg` beside `summary.json`, and
//! `replay --svg FILE` draws the same from any recording. Top: the tip's depth below the ILM
//! against time with the target band and the depth at which the tip would come within the RPE
//! margin; bottom: d_rcm against the RCM holding tolerance and ε (Eq. 2.12, 2.13). The workflow
//! phases are shaded behind both and the trips named in the titles. Drawn from the recording, so
//! a run and its replay give the same picture.

use crate::recorded_config::{recorded_limits, recorded_scenario};
use crate::recording::RecordingContents;
use crate::report::plots::{empty_plot, line_chart_with_bands, Band, RefLine, Series, MAX_POINTS};
use safety::Limits;
use std::fmt::Write;
use std::path::PathBuf;

/// Shallowest depth drawn (µm): the approach, millimetres above the retina, would flatten the
/// insertion into a line.
const SHALLOWEST_UM: f64 = -300.0;

#[derive(Debug, thiserror::Error)]
pub enum SummaryPlotError {
    #[error("{0}: the recording has no control cycles to plot")]
    NoCycles(PathBuf),
    #[error("{path}: the recorded {what} does not parse: {message}")]
    Metadata { path: PathBuf, what: &'static str, message: String },
}

/// What the plot needs besides the cycles: the target and the limits the run was judged by.
struct Bounds {
    target_um: f64,
    tolerance_um: f64,
    rpe_margin_um: f64,
    holding_um: f64,
    epsilon_um: f64,
}

fn bounds_of(contents: &RecordingContents) -> Result<Bounds, SummaryPlotError> {
    let metadata_error = |what, e: devices::config::ConfigError| SummaryPlotError::Metadata { path: contents.path.clone(), what, message: e.to_string() };
    let limits = recorded_limits(contents).map_err(|e| metadata_error("limits", e))?.unwrap_or_else(Limits::builtin);
    let scenario = recorded_scenario(contents).map_err(|e| metadata_error("scenario", e))?;
    let summary_target = contents.summary.as_ref().and_then(|s| s.get("target_depth_um")).and_then(|v| v.as_f64());
    Ok(Bounds {
        target_um: scenario.as_ref().map(|s| s.target_depth_um).or(summary_target).unwrap_or(f64::NAN),
        tolerance_um: scenario.as_ref().map_or(limits.safety.depth_tolerance * 1e6, |s| s.depth_tolerance_um),
        rpe_margin_um: limits.safety.rpe_margin * 1e6,
        holding_um: limits.safety.rcm_holding_tolerance * 1e6,
        epsilon_um: limits.control.rcm_tolerance * 1e6,
    })
}

/// Points `(t, f(i))` in µm for every kept cycle where `f` is finite and `keep` holds, at most
/// [`MAX_POINTS`] of them.
fn series(contents: &RecordingContents, name: &str, f: impl Fn(usize) -> f64, keep: impl Fn(usize) -> bool) -> Series {
    let c = &contents.cycles;
    let indices: Vec<usize> = (0..c.t.len()).filter(|&i| keep(i) && f(i).is_finite()).collect();
    let stride = indices.len().div_ceil(MAX_POINTS).max(1);
    Series { name: name.into(), points: indices.iter().step_by(stride).map(|&i| (c.t[i], f(i) * 1e6)).collect() }
}

fn trips_text(contents: &RecordingContents) -> String {
    let mut text = String::new();
    for trip in contents.trips.iter().take(3) {
        let _ = write!(text, "; {} at {:.2} s", trip.requirement, trip.t);
    }
    text
}

/// The summary plot of a recording, as a standalone SVG document.
pub fn summary_svg(contents: &RecordingContents) -> Result<String, SummaryPlotError> {
    let c = &contents.cycles;
    if c.t.is_empty() {
        return Err(SummaryPlotError::NoCycles(contents.path.clone()));
    }
    let b = bounds_of(contents)?;
    let bands: Vec<Band> = contents.phases().into_iter().map(|p| Band { label: p.name, from: p.start, to: p.end }).collect();
    // Inside the eye: between the first and the last cycle with the tip well above the ILM (in
    // the vitreous). Outside the globe the depth below the ILM is positive too.
    let in_vitreous = |i: usize| c.true_depth[i] * 1e6 < SHALLOWEST_UM;
    let window = (0..c.t.len()).find(|&i| in_vitreous(i)).zip((0..c.t.len()).rev().find(|&i| in_vitreous(i)));
    let in_view = |i: usize| window.is_some_and(|(first, last)| (first..=last).contains(&i)) && c.true_depth[i] * 1e6 >= SHALLOWEST_UM;
    let depth = [
        series(contents, "true depth", |i| c.true_depth[i], in_view),
        series(contents, "predicted depth (watchdog)", |i| c.predicted_depth[i], |i| in_view(i) && c.predicted_depth[i] * 1e6 >= SHALLOWEST_UM),
        series(contents, "RPE margin (limit)", |i| c.true_depth[i] + c.true_rpe_margin.get(i).copied().unwrap_or(f64::NAN) - b.rpe_margin_um * 1e-6, in_view),
    ];
    let depth_refs = [
        RefLine { label: format!("target {:.0} µm", b.target_um), y: b.target_um },
        RefLine { label: format!("target + {:.0} µm", b.tolerance_um), y: b.target_um + b.tolerance_um },
    ];
    let d_rcm = [
        series(contents, "true d_rcm", |i| c.true_d_rcm.get(i).copied().unwrap_or(f64::NAN), |_| true),
        series(contents, "d_rcm (watchdog)", |i| c.d_rcm[i], |_| true),
    ];
    // ε is drawn when d_rcm comes within a tenth of it; below that it would flatten the
    // micrometre-scale curves into the axis, and the title states it instead.
    let peak_d_rcm = d_rcm.iter().flat_map(|s| s.points.iter().map(|p| p.1)).fold(0.0, f64::max);
    let mut d_rcm_refs = vec![RefLine { label: format!("not held {:.0} µm", b.holding_um), y: b.holding_um }];
    let epsilon_note = if peak_d_rcm >= 0.1 * b.epsilon_um {
        d_rcm_refs.push(RefLine { label: format!("ε {:.0} µm", b.epsilon_um), y: b.epsilon_um });
        String::new()
    } else {
        format!(" (ε = {:.0} µm off scale)", b.epsilon_um)
    };
    let trips = trips_text(contents);
    let depth_refs: Vec<RefLine> = depth_refs.into_iter().filter(|r| r.y.is_finite()).collect();
    let depth_title = format!("Tip depth below the ILM{trips}");
    let top = if depth[0].points.is_empty() {
        empty_plot("summary-depth", &depth_title, &format!("the tip never came within {:.0} µm of the ILM", -SHALLOWEST_UM))
    } else {
        line_chart_with_bands("summary-depth", &depth_title, "time (s)", "depth (µm, down = deeper)", &depth, &depth_refs, &bands, true)
    };
    let bottom = line_chart_with_bands(
        "summary-drcm",
        &format!("RCM deviation d_rcm{epsilon_note}{trips}"),
        "time (s)",
        "d_rcm (µm)",
        &d_rcm,
        &d_rcm_refs,
        &bands,
        false,
    );
    Ok(format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="720" height="730" viewBox="0 0 720 730"><g>{top}</g><g transform="translate(0 370)">{bottom}</g></svg>"##
    ))
}
