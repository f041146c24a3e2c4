//! The image pipeline in the workflow and the `sim-volume` / `perceive`
//! CLI, checked against the ground truth the simulator writes into each volume's sidecar.
//!
//! Run with `cargo test --release --test perception_image`.

mod common;

use devices::oct::OctFault;
use devices::oct_device::{scene_feed, SceneFeed, SimulatedScene};
use devices::{PerceptionFaults, ScanPattern, ScanRequest, SimulatedOct};
use nalgebra::Vector3;
use perception::{EstimatorKind, Rejection};
use std::path::{Path, PathBuf};
use std::process::Command;
use subretinal::cli::perception::PerceiveReport;
use subretinal::control_core::scan_plan::{nominal_approach, planned_scan};
use subretinal::estimator::{EncoderTrack, Estimator, ScanOrder, WorkflowKnowledge};
use subretinal::image_estimator::{ImageEstimator, ImagePipeline};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_subretinal"))
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-perception-image-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn perceive_json(file: &Path, extra: &[&str]) -> (PerceiveReport, serde_json::Value) {
    let out = Command::new(bin()).arg("perceive").arg(file).args(extra).arg("--json").output().expect("run perceive");
    assert!(out.status.success(), "perceive failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let value: serde_json::Value = serde_json::from_str(&text).expect("perceive --json prints JSON");
    (serde_json::from_value(value.clone()).expect("perceive report"), value)
}

fn sim_volume(out: &Path, extra: &[&str]) {
    let status = Command::new(bin()).arg("sim-volume").args(extra).arg("--out").arg(out).output().expect("run sim-volume");
    assert!(status.status.success(), "sim-volume failed: {}", String::from_utf8_lossy(&status.stderr));
}

/// `perceive --json` keys are exactly the documented ones, and an error names the file.
#[test]
fn perceive_json_keys_and_file_errors() {
    let dir = temp_dir("keys");
    let file = dir.join("v.nii.gz");
    sim_volume(&file, &["--resolution", "quarter"]);
    let (_, value) = perceive_json(&file, &[]);
    let mut keys: Vec<&str> = value.as_object().expect("object").keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(keys, ["axis", "confidence", "depth_um", "ilm_z_at_tip", "rejected", "roll_deg", "rpe_margin_um", "timings_ms", "tip"]);
    let missing = dir.join("missing.nii.gz");
    let out = Command::new(bin()).arg("perceive").arg(&missing).output().expect("run perceive");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.nii.gz"), "{}", String::from_utf8_lossy(&out.stderr));
    let _ = std::fs::remove_dir_all(&dir);
}

/// sim-volume writes the volume and a sidecar whose ground truth is the requested pose (frame O,
/// mm on the command line, m in the sidecar), readable back with the same dimensions.
#[test]
fn sim_volume_sidecar_carries_the_requested_pose() {
    let dir = temp_dir("pose");
    let file = dir.join("pose.nii.gz");
    sim_volume(&file, &["--resolution", "quarter", "--seed", "3", "--pose", "1.5,2.0,0.5,0,-0.96,0.27"]);
    let volume = perception::io::read_nifti(&file).expect("read back");
    assert_eq!(volume.dims, [128, 32, 256]);
    let gt = volume.meta.ground_truth.expect("ground truth in the sidecar");
    assert!((gt.tip - Vector3::new(1.5e-3, 2.0e-3, 0.5e-3)).norm() < 1e-9, "{:?}", gt.tip);
    assert!((gt.axis - Vector3::new(0.0, -0.96, 0.27).normalize()).norm() < 1e-9, "{:?}", gt.axis);
    assert!(gt.depth < 0.0 && gt.needle_visible);
    assert_eq!(gt.needle, "30g");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The perceive path (file → pipeline → report in mm) on the perception crate's own fixture
/// volume, whose needle the pipeline finds: the reported tip against the sidecar truth.
#[test]
fn perceive_round_trip_on_fixture_volume() {
    let dir = temp_dir("fixture");
    let file = dir.join("fixture.nii.gz");
    let scene = perception::synthetic::Scene::needle_above_retina([512, 96, 512], 2);
    let (mut volume, truth) = scene.render();
    let truth = truth.expect("fixture has a needle");
    volume.meta.ground_truth = Some(truth.clone());
    perception::io::write_nifti(&file, &volume).expect("write fixture");
    let (report, _) = perceive_json(&file, &["--needle", "30g"]);
    assert_eq!(report.rejected, None);
    let tip = report.tip.expect("tip");
    let error_um = (Vector3::new(tip[0], tip[1], tip[2]) * 1e-3 - truth.tip).norm() * 1e6;
    let depth_error_um = (report.depth_um.expect("depth") - truth.depth * 1e6).abs();
    println!("fixture round trip: tip error {error_um:.1} um, depth error {depth_error_um:.1} um");
    assert!(error_um < 30.0, "tip error {error_um:.1} um");
    assert!(depth_error_um < 15.0, "depth error {depth_error_um:.1} um");
    assert!(report.timings_ms.total > 0.0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// sim-volume → perceive on the simulator's own volume, default pose (150 µm above the ILM at the
/// target along the nominal approach, 62° below horizontal, bevel away from the microscope):
/// tip and depth error against the sidecar. The tip along the axis comes from the silhouette at
/// the tip end (`perception::pose::fit_tip_end`): the mantle the OCT sees near the tip does not
/// fix it. One pose is one phase of the fit's sawtooth along the axis (single volumes at half
/// resolution: −12…+11 µm, mean −1 µm over the phase, see the test below), so the bound is a
/// single volume's, not the mean's (measured: tip 6.3 µm, depth 2.6 µm).
#[test]
fn sim_volume_perceive_round_trip_tip_error() {
    let dir = temp_dir("roundtrip");
    let file = dir.join("nominal.nii.gz");
    sim_volume(&file, &["--resolution", "half"]);
    let gt = perception::io::read_nifti(&file).expect("read back").meta.ground_truth.expect("truth");
    let (report, _) = perceive_json(&file, &[]);
    assert_eq!(report.rejected, None, "pipeline rejected the simulated volume");
    let tip = report.tip.expect("tip");
    let error_um = (Vector3::new(tip[0], tip[1], tip[2]) * 1e-3 - gt.tip).norm() * 1e6;
    let depth_error_um = (report.depth_um.expect("depth") - gt.depth * 1e6).abs();
    println!("simulator round trip (half): tip error {error_um:.1} um, depth error {depth_error_um:.1} um");
    assert!(error_um < 12.0, "tip error {error_um:.1} um");
    assert!(depth_error_um < 5.0, "depth error {depth_error_um:.1} um");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The image pipeline on the simulated OCT of `eye` with the 30G, as a run sets it up: the
/// scenes go in through `feed`, the orders carry only what the workflow knows.
struct SimulatedScans {
    eye: devices::EyeModel,
    feed: SceneFeed,
    pipeline: ImagePipeline,
    t_wo: nalgebra::Isometry3<f64>,
    pattern: ScanPattern,
}

impl SimulatedScans {
    fn new(eye: &devices::EyeModel, dims: [usize; 3], seed: u64) -> Self {
        let (feed, scenes) = scene_feed(4);
        let needle = perception::NeedleModel::builtin("30g").expect("30G");
        let oct = SimulatedOct::new(eye.clone(), needle, seed, scenes);
        let pipeline = ImagePipeline::new(Box::new(oct), ImageEstimator::new("30g", dims).expect("estimator"));
        let t_wo = subretinal::control_core::engine::oct_frame(eye, devices::oct::SCAN_RANGE_3MM);
        Self { eye: eye.clone(), feed, pipeline, t_wo, pattern: planned_scan(eye, &t_wo, dims) }
    }

    /// Scan `seq` of the 30G with its tip at `tip` (W = eye frame, the eye at rest) on the
    /// nominal approach, under `fault`, with what the workflow knows (`encoder`).
    fn scan(&mut self, seq: u64, tip: Vector3<f64>, fault: OctFault, encoder: Option<EncoderTrack>) -> perception::PerceptionResult {
        self.scan_with(seq, tip, fault, encoder, PerceptionFaults::default())
    }

    /// As [`Self::scan`], with the perception fault stage's `faults`.
    fn scan_with(
        &mut self,
        seq: u64,
        tip: Vector3<f64>,
        fault: OctFault,
        encoder: Option<EncoderTrack>,
        faults: PerceptionFaults,
    ) -> perception::PerceptionResult {
        let axis = nominal_approach(&self.eye);
        let scene = SimulatedScene {
            sequence: seq,
            acquired_at: 1.0,
            tip_eye: tip,
            axis_eye: axis,
            bend: Default::default(),
            punctured: false,
            oct_in_eye: self.t_wo,
            tip_w: tip,
            axis_w: axis,
            t_wo: self.t_wo,
            depth: self.eye.depth_below_ilm(&tip),
            rpe_margin: self.eye.margin_to_rpe(&tip),
            fault,
        };
        assert!(self.feed.publish(scene));
        let order = ScanOrder {
            request: ScanRequest { sequence: seq, pattern: self.pattern, started_at: 0.9, ended_at: 1.0 },
            knowledge: WorkflowKnowledge { t_wo: self.t_wo, predicted_tip_o: None, encoder },
            faults,
            due: 1.25,
        };
        self.pipeline.estimate(&order)
    }

    /// The 30G's tip 200 µm behind the target on the ILM along the nominal approach, moved
    /// `along` (m) down it.
    fn tip(&self, along: f64) -> Vector3<f64> {
        let axis = nominal_approach(&self.eye);
        self.eye.target_on_ilm() - axis * 200e-6 + axis * along
    }
}

/// OCT faults reach the pipeline as rendered images and come back as its rejections.
#[test]
fn image_estimator_rejects_corrupted_volumes() {
    let eye = devices::EyeModel::new(devices::EyeParams::builtin(), 1);
    let mut scans = SimulatedScans::new(&eye, [128, 32, 256], 1);
    assert_eq!(scans.pipeline.kind(), EstimatorKind::Image);
    let tip = scans.tip(0.0);
    // Without a fault the volume passes the quality gates (at this coarse resolution the needle
    // itself may go unfound): each rejection below is its fault's.
    let clean = scans.scan(1, tip, OctFault::None, None);
    assert!(!matches!(clean.rejected, Some(Rejection::Blank | Rejection::Saturated | Rejection::TooNoisy)), "{clean:?}");
    for (seq, (fault, expected)) in
        [(OctFault::Blank, Rejection::Blank), (OctFault::Saturated, Rejection::Saturated), (OctFault::noise_burst(60.0), Rejection::TooNoisy)]
            .into_iter()
            .enumerate()
    {
        let r = scans.scan(seq as u64 + 2, tip, fault, None);
        assert_eq!(r.rejected, Some(expected), "{fault:?}");
        assert_eq!((r.source, r.produced_at, r.depth, r.confidence), (EstimatorKind::Image, 1.25, None, 0.0));
    }
    assert!(ImageEstimator::new("no-such-needle", [128, 32, 256]).is_err());
}

/// Runs built-in `scenario` on `seed` and asserts a closed-loop success on the image pipeline:
/// `done`, a safe state, no trip, |true final depth − target| ≤ 10 µm, under a minute of wall time.
fn assert_image_run_reaches_target(scenario: &str, seed: u64) {
    let config = common::builtin_config(scenario, seed, &[]);
    let summary = subretinal::control_core::procedure::run_quiet(&config).expect("run");
    println!(
        "{scenario} seed {seed}: {} ({}), true final depth {:?} um (estimate {:?}), {:.2} s wall",
        summary.outcome, summary.final_state, summary.true_final_depth_um, summary.final_depth_um, summary.wall_s
    );
    assert_eq!(summary.perception, "image");
    assert!(summary.safe_state_reached, "{summary:?}");
    assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Done, "{:?}", summary.abort_reason);
    assert!(summary.trips.is_empty(), "{:?}", summary.trips);
    let error = (summary.true_final_depth_um.expect("final depth") - summary.target_depth_um).abs();
    assert!(error <= 10.0, "true final depth off the target by {error:.1} um");
    assert!(summary.wall_s < 60.0, "{:.1} s wall", summary.wall_s);
}

/// `nominal_image` runs on the image pipeline and ends `done` with |true final depth − target|
/// ≤ 10 µm (seeds 1–24 in BENCHMARKS.md).
#[test]
fn nominal_image_run_reaches_target() {
    assert_image_run_reaches_target("nominal_image", 1);
}

/// A calibration capture whose volume perception refuses takes another at the same pose
/// (`[calibration] capture_attempts`), so one bad volume costs neither the capture nor the run.
/// On `nominal_image` seed 24 one capture's volume is refused (its tip-end fit misses the
/// sections; taken as it was, that tip lay 63 µm off and SR-CAL refused the calibration): every
/// capture still gets its tip, with one volume more than captures, and the run reaches the target.
#[test]
fn a_refused_calibration_volume_is_taken_again() {
    let config = common::builtin_config("nominal_image", 24, &[]);
    let summary = subretinal::control_core::procedure::run_quiet(&config).expect("run");
    let record = summary.calibration.as_ref().and_then(|c| c.run).expect("calibration record");
    println!("{} captures, {} volumes, {} localized; {} {:?}", record.captures, record.volumes, record.localized, summary.outcome, summary.true_final_depth_um);
    assert_eq!(record.localized, record.captures, "every capture got its tip");
    assert!(record.volumes > record.captures, "this seed's calibration has a refused volume, taken again");
    assert_eq!(summary.outcome, subretinal::control_core::procedure::Outcome::Done, "{:?}", summary.abort_reason);
    let error = (summary.true_final_depth_um.expect("final depth") - summary.target_depth_um).abs();
    assert!(error <= 5.0, "true final depth off the target by {error:.1} um");
}

/// The 41G on the image pipeline (`needle_41g_image`) ends `done` with |true final depth −
/// target| ≤ 10 µm: at the ILM every volume must not be rejected as "needle pose inconsistent
/// with the visible needle" (that trips SR-TIMING), and at the stand-off the tip-end fit must not
/// take the roll-flipped twin of the tip, ≈ 310 µm ahead (seed 2, the one run here, is where it
/// would).
#[test]
fn needle_41g_image_run_reaches_target() {
    assert_image_run_reaches_target("needle_41g_image", 2);
}

/// The Ch. 5 microcannula on the image pipeline (`microcannula_image`) reaches `done` with
/// |true final depth − target| ≤ 10 µm. Run once (seed 1); the figures of more seeds are in
/// BENCHMARKS.md.
#[test]
fn microcannula_image_run_reaches_target() {
    assert_image_run_reaches_target("microcannula_image", 1);
}

/// Goal 3 of the flex issue (a confident wrong depth that nothing caught): along an axial track
/// the image estimator reports the track's mean tip, and a volume whose confident tip disagrees
/// with the encoders by more than the gate is rejected with the reason, not reported. Here the
/// encoders claim 120 µm more advance than the needle made (as a slipping slider would): the
/// volume is declined. The consistent volumes' depths stay within 12 µm of the truth.
#[test]
fn image_estimator_rejects_a_tip_off_the_encoder_track() {
    let eye = devices::EyeModel::new(devices::EyeParams::builtin(), 3);
    let mut scans = SimulatedScans::new(&eye, [256, 64, 512], 3);
    let axis_o = scans.t_wo.inverse_transform_vector(&nominal_approach(&eye));
    let track = |along: f64| Some(EncoderTrack { along, axis_o });
    for (i, along) in [-100e-6, -80e-6, -60e-6, -40e-6].into_iter().enumerate() {
        let tip = scans.tip(along);
        let r = scans.scan(i as u64 + 1, tip, OctFault::None, track(along));
        assert_eq!(r.rejected, None, "volume {i}");
        let true_depth = eye.depth_below_ilm(&tip);
        let error = (r.depth.expect("depth") - true_depth).abs();
        println!("track volume {i}: true depth {:.1} um, estimate {:.1} um", true_depth * 1e6, r.depth.unwrap_or(f64::NAN) * 1e6);
        assert!(error < 12e-6, "volume {i}: depth error {:.1} um", error * 1e6);
    }
    let r = scans.scan(5, scans.tip(-20e-6), OctFault::None, track(100e-6));
    println!("off the track: {:?}", r.rejected);
    assert!(r.depth.is_none() && r.confidence == 0.0, "{r:?}");
    assert!(matches!(&r.rejected, Some(Rejection::OffEncoderTrack { distance, gate, .. }) if distance > gate), "{:?}", r.rejected);
    // Back on the track (the encoders agree again), the volume is accepted.
    assert_eq!(scans.scan(6, scans.tip(-20e-6), OctFault::None, track(-20e-6)).rejected, None);
}

/// The tip-end fit's error along the needle is a sawtooth in where the tip falls between the
/// B-scans and columns, and an axial track averages it over that phase: its mean must be near
/// zero, or the track's tip (and every encoder prediction made from it) keeps the bias to the
/// end of the insertion. 26 single volumes (no track) with the 30G's tip 4 µm apart along the
/// nominal approach, over one B-scan spacing and more along the axis: the mean error along the
/// axis within ±2 µm (it was −4.6 µm with the section edges a quarter column wide).
#[test]
fn the_tip_along_the_axis_is_unbiased_over_where_it_falls_between_bscans() {
    let eye = devices::EyeModel::new(devices::EyeParams::builtin(), 3);
    let mut scans = SimulatedScans::new(&eye, [256, 64, 512], 3);
    let axis_o = scans.t_wo.inverse_transform_vector(&nominal_approach(&eye));
    let errors: Vec<f64> = (0..26)
        .filter_map(|k| {
            let tip_w = scans.tip(-250e-6 + k as f64 * 4e-6);
            let r = scans.scan(k as u64 + 1, tip_w, OctFault::None, None);
            let tip_o = scans.t_wo.inverse_transform_point(&nalgebra::Point3::from(tip_w)).coords;
            r.tip.map(|t| (t - tip_o).dot(&axis_o))
        })
        .collect();
    assert!(errors.len() >= 24, "only {} of 26 volumes localized", errors.len());
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let (lo, hi) = errors.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &e| (lo.min(e), hi.max(e)));
    println!("along-axis tip error over the phase: mean {:.2} um, range {:.1} .. {:.1} um", mean * 1e6, lo * 1e6, hi * 1e6);
    assert!(mean.abs() < 2e-6, "mean along-axis tip error {:.2} um", mean * 1e6);
}

/// The `perception.wrong_needle` fault on the image pipeline: the 30G fitted with the
/// microcannula's model converges (SR-ICP fits any radius) onto a misplaced tip, but the radius
/// its own points show is the 30G's, not the model's 117.5 µm thin part: every volume is refused
/// as `NeedleModelMismatch`, and the same volumes under the mounted model are not.
#[test]
fn a_wrong_needle_model_is_refused_by_the_radius_the_needle_shows() {
    let eye = devices::EyeModel::new(devices::EyeParams::builtin(), 2);
    let mut scans = SimulatedScans::new(&eye, [256, 64, 512], 2);
    let wrong = PerceptionFaults { wrong_needle: true, ..PerceptionFaults::default() };
    for (k, along) in [-200e-6, -120e-6, -40e-6].into_iter().enumerate() {
        let tip = scans.tip(along);
        let mounted = scans.scan(2 * k as u64 + 1, tip, OctFault::None, None);
        assert!(!matches!(mounted.rejected, Some(Rejection::NeedleModelMismatch { .. })), "mounted model at {along}: {:?}", mounted.rejected);
        let r = scans.scan_with(2 * k as u64 + 2, tip, OctFault::None, None, wrong);
        println!("wrong model at {:.0} um: {:?}", along * 1e6, r.rejected);
        match r.rejected {
            Some(Rejection::NeedleModelMismatch { seen, model, tolerance }) => {
                assert!((seen - 155e-6).abs() < 15e-6 && (model - 117.5e-6).abs() < 1e-9 && (seen - model).abs() > tolerance, "{:?}", r.rejected)
            }
            other => panic!("wrong model at {along}: {other:?}"),
        }
        assert!(r.depth.is_none() && r.confidence == 0.0);
    }
}

/// `perceive --deformed` on a simulated 41G volume with the needle above the retina: the curve
/// follows the needle (its x at the tip's B-scan within 50 µm of the truth) and the ROIs that
/// show it are NAR, none NUR.
#[test]
fn perceive_deformed_reports_the_41g_needle_above_the_retina() {
    let dir = temp_dir("deformed");
    let file = dir.join("n41.nii.gz");
    sim_volume(&file, &["--scenario", "needle_41g", "--resolution", "half"]);
    let gt = perception::io::read_nifti(&file).expect("read back").meta.ground_truth.expect("truth");
    let out = Command::new(bin()).arg("perceive").arg(&file).args(["--deformed", "--json"]).output().expect("run perceive");
    assert!(out.status.success(), "perceive --deformed failed: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let counts: Vec<u64> = v["counts"].as_array().expect("counts").iter().map(|c| c.as_u64().expect("count")).collect();
    println!("deformed: counts NN/NAR/NUR {counts:?}, inliers {}", v["curve_inliers"]);
    assert!(counts[1] >= 3, "too few NAR ROIs: {counts:?}");
    assert_eq!(counts[2], 0, "NUR reported for a needle above the retina");
    let a: Vec<f64> = v["curve_a"].as_array().expect("curve").iter().map(|c| c.as_f64().expect("coefficient")).collect();
    let s = gt.tip.y * 1e3;
    let x_mm = a[0] * s * s + a[1] * s + a[2];
    assert!((x_mm - gt.tip.x * 1e3).abs() < 0.05, "curve x {x_mm:.3} mm at the tip's s, truth {:.3} mm", gt.tip.x * 1e3);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `reperceive FOLDER` feeds a folder of NIfTI scans through the OCT replay into the image
/// pipeline in file-name order: every scan is localized, its tip within 10 µm of the ground
/// truth in its sidecar (which the replay keeps from the pipeline), and an empty folder is an
/// error naming it.
#[test]
fn reperceive_runs_the_pipeline_on_a_folder_of_scans() {
    let dir = temp_dir("folder");
    let scans = dir.join("scans");
    std::fs::create_dir_all(&scans).expect("scans dir");
    for seed in ["1", "2"] {
        sim_volume(&scans.join(format!("scan_{seed}.nii.gz")), &["--resolution", "half", "--seed", seed]);
    }
    let out = Command::new(bin()).arg("reperceive").arg(&scans).output().expect("run reperceive");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "reperceive failed: {}", String::from_utf8_lossy(&out.stderr));
    println!("{stdout}");
    assert!(stdout.contains("2 scans, 2 localized"), "{stdout}");
    for (row, seed) in [(1, "1"), (2, "2")] {
        let line = stdout.lines().find(|l| l.starts_with(&format!("| {row} |"))).unwrap_or_else(|| panic!("row {row} in {stdout}"));
        let tip_mm: Vec<f64> = line.split('|').nth(3).expect("tip column").split(',').map(|v| v.trim().parse().expect("mm")).collect();
        let gt = perception::io::read_nifti(&scans.join(format!("scan_{seed}.nii.gz"))).expect("read").meta.ground_truth.expect("truth");
        let error_um = (Vector3::new(tip_mm[0], tip_mm[1], tip_mm[2]) * 1e-3 - gt.tip).norm() * 1e6;
        println!("scan {row}: tip error {error_um:.1} um");
        assert!(error_um < 10.0, "scan {row}: tip error {error_um:.1} um");
    }
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).expect("empty dir");
    let out = Command::new(bin()).arg("reperceive").arg(&empty).output().expect("run reperceive");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("empty"), "{}", String::from_utf8_lossy(&out.stderr));
    let _ = std::fs::remove_dir_all(&dir);
}
