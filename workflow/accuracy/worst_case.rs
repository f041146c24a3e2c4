//! The pipeline's time on the volumes that cost it most (SPEC §5: a volume is localized or
//! refused in bounded time): blank, saturated, noise without any structure, speckle drowned in
//! added noise, a retina without a needle, beside a nominal volume. Each is timed over several
//! runs of `localize` on the same volume; the table says what the pipeline answered and how long
//! it took.

use super::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use std::time::Instant;

/// The worst-case volumes, rendered one at a time (a full-resolution volume is 67 MB).
#[derive(Debug, Clone, Copy)]
enum WorstCase {
    Nominal,
    Blank,
    Saturated,
    /// Noise only, no structure: Gaussian grey levels `mean ± sigma`, seeded.
    GaussianNoise {
        mean: f64,
        sigma: f64,
        seed: u64,
    },
    /// Noise only: uniform grey levels 0–255.
    UniformNoise,
    NeedleFree,
    /// The nominal scene with Gaussian noise of `sigma` grey levels added.
    AddedNoise(f64),
}

const WORST_CASES: [WorstCase; 12] = [
    WorstCase::Nominal,
    WorstCase::Blank,
    WorstCase::Saturated,
    WorstCase::GaussianNoise { mean: 40.0, sigma: 30.0, seed: 1 },
    WorstCase::UniformNoise,
    // Under the noise gate: the pipeline must look for structure in it.
    WorstCase::GaussianNoise { mean: 30.0, sigma: 10.0, seed: 3 },
    WorstCase::NeedleFree,
    WorstCase::AddedNoise(8.0),
    WorstCase::AddedNoise(16.0),
    WorstCase::AddedNoise(24.0),
    WorstCase::AddedNoise(48.0),
    WorstCase::AddedNoise(96.0),
];

/// How many volumes [`worst_case_timings`] times.
pub const WORST_CASE_VOLUMES: usize = WORST_CASES.len();

impl WorstCase {
    fn name(self) -> String {
        match self {
            WorstCase::Nominal => "nominal".into(),
            WorstCase::Blank => "blank".into(),
            WorstCase::Saturated => "saturated".into(),
            WorstCase::GaussianNoise { mean, sigma, .. } => format!("noise only, Gaussian {mean} ± {sigma}"),
            WorstCase::UniformNoise => "noise only, uniform 0–255".into(),
            WorstCase::NeedleFree => "needle-free retina".into(),
            WorstCase::AddedNoise(sigma) => format!("speckle + noise σ {sigma}"),
        }
    }

    /// This volume of `scene`'s first case; the noise-only ones take the shape and metadata of
    /// `like` (the nominal volume).
    fn render(self, scene: &Scene, base: &Case, tip: &Vector3<f64>, like: &Volume) -> Result<Volume, AccuracyError> {
        Ok(match self {
            WorstCase::Nominal => like.clone(),
            WorstCase::Blank => scene.render_at(&Case { fault: OctFault::Blank, ..base.clone() }, tip, true)?,
            WorstCase::Saturated => scene.render_at(&Case { fault: OctFault::Saturated, ..base.clone() }, tip, true)?,
            WorstCase::GaussianNoise { mean, sigma, seed } => noise_only(like, seed, |rng| {
                let z: f64 = StandardNormal.sample(rng);
                mean + sigma * z
            }),
            WorstCase::UniformNoise => noise_only(like, 2, |rng| rng.gen_range(0.0..=255.0)),
            WorstCase::NeedleFree => scene.render_at(base, tip, false)?,
            WorstCase::AddedNoise(sigma) => scene.render_at(&Case { noise_sigma: sigma, ..base.clone() }, tip, true)?,
        })
    }
}

/// One worst-case volume: what `localize` answered and how long it took.
#[derive(Debug, Clone, Serialize)]
pub struct WorstCaseRow {
    pub volume: String,
    /// The rejection, or `None` when the needle was localized.
    pub rejected: Option<Rejection>,
    pub median_ms: f64,
    pub max_ms: f64,
    pub runs: usize,
}

/// A volume of `like`'s size and metadata (without its ground truth) holding only noise, no
/// structure: each voxel drawn from `draw`, seeded.
fn noise_only(like: &Volume, seed: u64, mut draw: impl FnMut(&mut rand_chacha::ChaCha8Rng) -> f64) -> Volume {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let meta = perception::VolumeMeta { ground_truth: None, ..like.meta.clone() };
    let mut volume = Volume::zeros(like.dims, like.voxel_size, meta);
    for v in volume.data.iter_mut() {
        *v = draw(&mut rng).round().clamp(0.0, 255.0) as u8;
    }
    volume
}

/// The worst-case volumes of the first Table 3.1 case at `dims`, each localized `runs` times
/// (at least once); `progress` is called once per volume.
pub fn worst_case_timings(dims: [usize; 3], runs: usize, progress: &mut dyn FnMut()) -> Result<Vec<WorstCaseRow>, AccuracyError> {
    let runs = runs.max(1);
    let base = above_cases(1).remove(0);
    let model = model_of(base.needle)?;
    let options = LocalizeOptions::default();
    let scene = Scene::new(&base, dims)?;
    let tip = scene.tip_o(&base);
    let nominal = scene.render_at(&base, &tip, true)?;
    let mut rows = Vec::with_capacity(WORST_CASE_VOLUMES);
    for case in WORST_CASES {
        let volume = case.render(&scene, &base, &tip, &nominal)?;
        let mut times = Vec::with_capacity(runs);
        let mut rejected = None;
        for _ in 0..runs {
            let t = Instant::now();
            let l = localize(&volume, &model, None, &options);
            times.push(t.elapsed().as_secs_f64() * 1e3);
            rejected = l.result.rejected;
        }
        rows.push(WorstCaseRow {
            volume: case.name(),
            rejected,
            median_ms: perception::stats::median(&times).unwrap_or(f64::NAN),
            max_ms: perception::stats::quantile(&times, 1.0).unwrap_or(f64::NAN),
            runs,
        });
        progress();
    }
    Ok(rows)
}

/// The rows as a Markdown table.
pub fn worst_case_markdown(rows: &[WorstCaseRow], dims: [usize; 3]) -> String {
    let mut s = format!(
        "## Worst-case volumes ({} × {} × {})\n\n| volume | answer | median ms | max ms | runs |\n|---|---|---:|---:|---:|\n",
        dims[0], dims[1], dims[2]
    );
    for r in rows {
        let answer = r.rejected.as_ref().map_or_else(|| "localized".to_string(), |j| format!("refused: {j}"));
        let _ = writeln!(s, "| {} | {answer} | {:.1} | {:.1} | {} |", r.volume, r.median_ms, r.max_ms, r.runs);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn volumes_without_a_needle_image_are_refused_and_the_nominal_one_localized() {
        let mut seen = 0;
        let rows = worst_case_timings(HALF, 1, &mut || seen += 1).expect("the worst cases render");
        assert_eq!((rows.len(), seen), (WORST_CASE_VOLUMES, WORST_CASE_VOLUMES));
        let answer = |name: &str| rows.iter().find(|r| r.volume.starts_with(name)).map(|r| r.rejected.clone()).unwrap_or_else(|| panic!("no row {name}"));
        assert_eq!(answer("nominal"), None, "{rows:?}");
        assert_eq!(answer("blank"), Some(Rejection::Blank));
        assert_eq!(answer("saturated"), Some(Rejection::Saturated));
        for row in rows.iter().filter(|r| r.volume.starts_with("noise only") || r.volume.starts_with("needle-free")) {
            assert!(row.rejected.is_some(), "{} was localized", row.volume);
        }
        assert!(rows.iter().all(|r| r.median_ms.is_finite() && r.max_ms >= r.median_ms), "{rows:?}");
    }
}
