//! The noise curve (thesis Fig. 4.11: tip error against added noise σ) and the unusable volumes
//! the quality gates must refuse.

use super::*;

/// The noise curve twice over the same volumes: `raw` with the TooNoisy gate off (what the
/// pipeline itself makes of the volume, the thesis's Fig. 4.11 view) and `gated` with the
/// default gates (what a caller receives).
#[derive(Debug, Clone, Serialize)]
pub struct NoiseCurve {
    pub raw: Vec<NoisePoint>,
    pub gated: Vec<NoisePoint>,
    /// Measured noise σ per added σ: (min, max) over the volumes.
    pub measured: Vec<(f64, f64)>,
    /// Measured contrast-to-noise ratio (the TooNoisy gate's quantity) per added σ: (min, max).
    pub contrast_to_noise: Vec<(f64, f64)>,
}

/// Error vs additive noise (thesis Fig. 4.11): σ = 0…40 in steps of 4 over `per_sigma` 30G and
/// 41G volumes each; `progress` is called once per volume.
pub fn noise_curve(per_sigma: usize, dims: [usize; 3], progress: &mut dyn FnMut()) -> Result<NoiseCurve, AccuracyError> {
    let base: Vec<Case> = above_cases(3 * per_sigma).into_iter().filter(|c| !is_cannula(c.needle)).take(per_sigma).collect();
    let gated_options = LocalizeOptions::default();
    let mut raw_options = LocalizeOptions::default();
    raw_options.gates.min_contrast_to_noise = 0.0;
    let mut curve = NoiseCurve { raw: Vec::new(), gated: Vec::new(), measured: Vec::new(), contrast_to_noise: Vec::new() };
    for k in 0..=10 {
        let sigma = 4.0 * k as f64;
        let (mut raw, mut gated) = (Vec::new(), Vec::new());
        let mut measured = (f64::INFINITY, f64::NEG_INFINITY);
        let mut contrast = (f64::INFINITY, f64::NEG_INFINITY);
        for c in &base {
            let case = Case { noise_sigma: sigma, ..c.clone() };
            let (v, gt) = render_case(&case, dims)?;
            let model = model_of(c.needle)?;
            for (options, errors) in [(&raw_options, &mut raw), (&gated_options, &mut gated)] {
                let l = localize(&v, &model, None, options);
                if let Some(q) = &l.quality {
                    measured = (measured.0.min(q.noise_sigma), measured.1.max(q.noise_sigma));
                    contrast = (contrast.0.min(q.contrast_to_noise()), contrast.1.max(q.contrast_to_noise()));
                }
                if let (Some(t), None) = (l.result.tip, &l.result.rejected) {
                    errors.push((t - gt.tip).norm() * 1e6);
                }
            }
            progress();
        }
        let point = |e: &[f64]| {
            let s = summary(e);
            (sigma, s.ae, s.me, e.len(), base.len())
        };
        curve.raw.push(point(&raw));
        curve.gated.push(point(&gated));
        curve.measured.push(measured);
        curve.contrast_to_noise.push(contrast);
    }
    Ok(curve)
}

/// A hand-written SVG of a noise curve (no plotting crate in Cargo.lock): mean and max tip
/// error and the accepted fraction against σ, for a person to look at.
pub fn noise_svg(curve: &[NoisePoint], title: &str) -> String {
    let (w, h, l, b) = (640.0, 400.0, 60.0, 50.0);
    let ymax = curve.iter().map(|c| if c.2.is_finite() { c.2 } else { 0.0 }).fold(10.0f64, f64::max).ceil();
    let px = |s: f64| l + (s / 40.0) * (w - l - 20.0);
    let py = |e: f64| h - b - (e / ymax) * (h - b - 30.0);
    let mut svg = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"18\" text-anchor=\"middle\">{title}</text>\n", w / 2.0);
    let _ = writeln!(
        svg,
        "<line x1=\"{l}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/><line x1=\"{l}\" y1=\"30\" x2=\"{l}\" y2=\"{}\" stroke=\"black\"/>",
        h - b,
        w - 20.0,
        h - b,
        h - b
    );
    for k in 0..=10 {
        let s = 4.0 * k as f64;
        let _ = writeln!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{s:.0}</text>", px(s), h - b + 16.0);
    }
    for k in 0..=5 {
        let e = ymax * k as f64 / 5.0;
        let _ = writeln!(
            svg,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{e:.1}</text><line x1=\"{l}\" y1=\"{y}\" x2=\"{}\" y2=\"{y}\" stroke=\"#ddd\"/>",
            l - 6.0,
            py(e) + 4.0,
            w - 20.0,
            y = py(e)
        );
    }
    let _ = writeln!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">σ (grey levels)</text><text x=\"16\" y=\"{}\" transform=\"rotate(-90 16 {})\" text-anchor=\"middle\">tip error (µm)</text>", w / 2.0, h - 12.0, h / 2.0, h / 2.0);
    let line = |f: &dyn Fn(&NoisePoint) -> f64, colour: &str| {
        let pts: Vec<String> = curve.iter().filter(|c| f(c).is_finite()).map(|c| format!("{:.1},{:.1}", px(c.0), py(f(c)))).collect();
        format!("<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>\n", pts.join(" "))
    };
    svg += &line(&|c| c.1, "#1f77b4");
    svg += &line(&|c| c.2, "#d62728");
    svg += &line(&|c| ymax * c.3 as f64 / c.4.max(1) as f64, "#999");
    let _ = writeln!(svg, "<line x1=\"{}\" y1=\"{y}\" x2=\"{}\" y2=\"{y}\" stroke=\"#1f77b4\" stroke-dasharray=\"4\"/><line x1=\"{}\" y1=\"{y2}\" x2=\"{}\" y2=\"{y2}\" stroke=\"#d62728\" stroke-dasharray=\"4\"/>", l, w - 20.0, l, w - 20.0, y = py(3.0), y2 = py(10.0));
    let _ = writeln!(svg, "<text x=\"{x}\" y=\"124\" fill=\"#1f77b4\">mean</text><text x=\"{x}\" y=\"138\" fill=\"#d62728\">max</text><text x=\"{x}\" y=\"152\" fill=\"#999\">accepted fraction (× y-range)</text><text x=\"{x}\" y=\"166\">dashed: goals 3 / 10 µm</text>", x = l + 12.0);
    svg += "</svg>\n";
    svg
}

pub fn noise_markdown(curve: &NoiseCurve) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Noise robustness (OctFault::noise_burst on every B-scan): raw = TooNoisy gate off, gated = default gates (contrast-to-noise ≥ {})\n",
        LocalizeOptions::default().gates.min_contrast_to_noise
    );
    let _ = writeln!(
        s,
        "| added σ | measured σ | contrast-to-noise | raw accepted | raw mean µm | raw max µm | gated accepted | gated mean µm | gated max µm |\n|---|---|---|---|---|---|---|---|---|"
    );
    for (((r, g), m), c) in curve.raw.iter().zip(&curve.gated).zip(&curve.measured).zip(&curve.contrast_to_noise) {
        let _ = writeln!(
            s,
            "| {:.0} | {:.1}–{:.1} | {:.1}–{:.1} | {}/{} | {:.2} | {:.2} | {}/{} | {:.2} | {:.2} |",
            r.0, m.0, m.1, c.0, c.1, r.3, r.4, r.1, r.2, g.3, g.4, g.1, g.2
        );
    }
    s
}

/// The SVG files of a noise curve: (file name, content).
pub fn noise_svgs(curve: &NoiseCurve) -> [(&'static str, String); 2] {
    [
        ("noise_curve_raw.svg", noise_svg(&curve.raw, "Tip error vs additive noise σ, TooNoisy gate off (grey: fraction localized)")),
        ("noise_curve.svg", noise_svg(&curve.gated, "Tip error vs additive noise σ, default gates (grey: fraction accepted)")),
    ]
}

/// The blank, saturated, needle-absent and needle-free volumes of the first case, each with the
/// rejection it must give and the one it got.
pub fn unusable_volume_rejections(dims: [usize; 3]) -> Result<Vec<(String, Rejection, Option<Rejection>, bool)>, AccuracyError> {
    let base = above_cases(1).remove(0);
    let model = model_of(base.needle)?;
    let opts = LocalizeOptions::default();
    let scene = Scene::new(&base, dims)?;
    let tip = scene.tip_o(&base);
    let mut out = Vec::new();
    for (fault, expected) in
        [(OctFault::Blank, Rejection::Blank), (OctFault::Saturated, Rejection::Saturated), (OctFault::NeedleAbsent, Rejection::NeedleAbsent)]
    {
        let v = scene.render_at(&Case { fault, ..base.clone() }, &tip, true)?;
        let r = localize(&v, &model, None, &opts).result;
        let empty = r.tip.is_none() && r.depth.is_none() && r.confidence == 0.0;
        out.push((format!("{fault:?}"), expected, r.rejected, empty));
    }
    let free = scene.render_at(&base, &tip, false)?;
    let r = localize(&free, &model, None, &opts).result;
    let empty = r.tip.is_none() && r.depth.is_none() && r.confidence == 0.0;
    out.push(("needle-free".into(), Rejection::NeedleAbsent, r.rejected, empty));
    Ok(out)
}
