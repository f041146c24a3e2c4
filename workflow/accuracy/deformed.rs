//! Needles under the retina (thesis Ch. 6) on the simulator: seeded scenes, the per-B-scan
//! ground truth (class and the box of the needle's cut by the B-scan, thesis §6.3.2's labels) and the
//! labelled crops the learned ROI detector trains on.
//!
//! Two scene sets: [`thesis_scene`], the 41G set of the classical detector's first measurement
//! (default appearance, full resolution), and [`randomized_scene`], the training and test set:
//! bent 41G, straight 30G and microcannula needles above, touching and under the retina, with the
//! appearance drawn from `specs/randomized_volumes.toml` (layer reflectivities, speckle, noise,
//! needle reflectivity) at full or half resolution. The test split is by seed: training seeds
//! start at [`TRAINING_SEED_BASE`], test seeds are below it.

use super::AccuracyError;
use devices::oct::RandomizedRanges;
use devices::oct::{bent_tip, ilm_z_in_o, needle_contact, render, NeedleBend, NeedleState, OctFault, OctScanner, RenderOptions, SCAN_RANGE_3MM};
use devices::{EyeModel, EyeParams};
use nalgebra::Vector3;
use perception::bend::{BendOptions, BentTip, StraightPrediction};
use perception::deformed::{DeformedOptions, PixelBox, RoiClass};
use perception::deformed::{Detection, Roi};
use perception::detector::train::TrainingSample;
use perception::detector::{crop_roi, INPUT_H, INPUT_W};
use perception::geometry::SplitMix64;
use perception::{NeedleModel, Volume};

/// The thesis's 512 A-scans × 1024 px B-scans over 3 × 3 × 2 mm; 64 of its 128 B-scans.
pub const DEFORMED_FULL: [usize; 3] = [512, 64, 1024];
/// Half of each, as the image pipeline's 41G runs sample.
pub const DEFORMED_HALF: [usize; 3] = [256, 64, 512];
/// Seeds of training scenes start here; test scenes use seeds below.
pub const TRAINING_SEED_BASE: u64 = 1 << 32;

/// One simulated volume's setting.
pub struct DeformedScene {
    pub seed: u64,
    pub eye: EyeModel,
    pub scanner: OctScanner,
    pub model: NeedleModel,
    pub state: NeedleState,
    pub options: RenderOptions,
}

/// Ground truth of one B-scan: the needle's class there, the box of its cut by the B-scan (raw
/// pixels) and the centreline's voxel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BscanTruth {
    pub class: RoiClass,
    pub bbox: Option<PixelBox>,
    pub centre_voxel: Option<Vector3<f64>>,
}

impl DeformedScene {
    pub fn render(&self) -> Result<Volume, AccuracyError> {
        Ok(render(&self.eye, &self.model, Some(&self.state), &self.scanner, &self.options, self.seed)?)
    }

    /// The straight prediction `perception::bend` measures a bend against: the shaft's tip, axis
    /// and roll (frame O).
    pub fn straight_prediction(&self) -> StraightPrediction {
        let s = &self.scanner;
        StraightPrediction { tip: s.o_from_w(&self.state.tip), axis: s.pose_wo.rotation.inverse() * self.state.axis.normalize(), roll: self.state.roll }
    }

    /// The straight prediction and the true bent tip (frame O) it is scored by.
    pub fn straight_prediction_and_truth(&self) -> Result<(StraightPrediction, Vector3<f64>), AccuracyError> {
        let s = &self.scanner;
        let true_tip_w = bent_tip(&self.eye, &self.model, &self.state, &s.up_w())?;
        Ok((self.straight_prediction(), s.o_from_w(&true_tip_w)))
    }

    /// `perception::bend::bent_tip` on `detections` of `volume` against the scene's straight
    /// prediction, with the scene's true undeformed ILM.
    pub fn fit_bend(&self, volume: &Volume, detections: &[Detection]) -> Result<BentTip, AccuracyError> {
        let prediction = self.straight_prediction();
        let ilm = |x: f64, y: f64| ilm_z_in_o(&self.eye, &self.scanner, x, y);
        Ok(perception::bend::bent_tip(volume, &self.model, detections, &prediction, ilm, &BendOptions::default())?)
    }

    /// The undeformed ILM's z (frame O) at O (x, y).
    fn ilm_z(&self, x: f64, y: f64) -> f64 {
        ilm_z_in_o(&self.eye, &self.scanner, x, y).unwrap_or(f64::NAN)
    }

    /// Per B-scan truth from the simulator's centreline (`devices::oct::needle_geometry`,
    /// restated): the straight shaft r above the sharp point, displaced by ½κ(u_in − u)² along
    /// the bend direction for u < u_in (the length in tissue, capped at the flexible length). A
    /// B-scan's needle is the tube's cut by the B-scan: where each of 72 lines along the tube's
    /// surface crosses it, less what the bevel (the plane through the sharp point and the top
    /// edge 2r/tan(bevel) behind it) cut away; the box is that cut's, NUR when any of it lies
    /// under the undeformed ILM. This is what the B-scan shows of the needle (thesis §6.4.1
    /// annotates the B-scan images), at any pitch: a steep needle's cut is an ellipse far taller
    /// than its diameter.
    pub fn truth(&self) -> Result<Vec<BscanTruth>, AccuracyError> {
        const STEP: f64 = 2e-6;
        const SAMPLES: usize = 3000;
        const LINES: usize = 72;
        let (s, state, model) = (&self.scanner, &self.state, &self.model);
        let contact = needle_contact(&self.eye, state)?;
        let axis = state.axis.normalize();
        let up = s.up_w();
        let reference = (up - axis * axis.dot(&up)).normalize();
        let side = axis.cross(&reference);
        let face = reference * state.roll.cos() + side * state.roll.sin();
        let bend_dir = reference * state.bend.direction.cos() + side * state.bend.direction.sin();
        let r = model.radius_at(0.0);
        let u_in = if state.bend.curvature != 0.0 { contact.length_in_tissue.clamp(0.0, model.thin_length.unwrap_or(20e-3)) } else { 0.0 };
        let centre = |u: f64| {
            let d = if u < u_in { 0.5 * state.bend.curvature * (u_in - u).powi(2) } else { 0.0 };
            state.tip + face * r - axis * u + bend_dir * d
        };
        let distortion = self.options.distortion.as_ref();
        let voxel = |p: &Vector3<f64>| s.voxel_of_w(p, distortion);
        let tan = model.bevel_deg.to_radians().tan();
        let c_bevel = state.tip + face * r + bend_dir * (0.5 * state.bend.curvature * u_in * u_in);
        let normal = face + axis * tan;
        let kept = |p: &Vector3<f64>| normal.dot(&(p - c_bevel)) <= -r;
        let centreline: Vec<Vector3<f64>> = (0..SAMPLES).map(|i| voxel(&centre(i as f64 * STEP))).collect();
        // Each surface line sampled along the needle: (world point, voxel, not cut by the bevel).
        let lines: Vec<Vec<(Vector3<f64>, Vector3<f64>, bool)>> = (0..LINES)
            .map(|k| {
                let (sin, cos) = (k as f64 * std::f64::consts::TAU / LINES as f64).sin_cos();
                (0..SAMPLES)
                    .map(|i| {
                        let u = i as f64 * STEP;
                        let p = centre(u) + (face * cos + side * sin) * model.radius_at(u);
                        (p, voxel(&p), kept(&p))
                    })
                    .collect()
            })
            .collect();
        let crossing = |track: &[Vector3<f64>], y: f64| track.windows(2).position(|w| (w[0].y - y) * (w[1].y - y) <= 0.0 && w[0].y != w[1].y);
        let none = BscanTruth { class: RoiClass::Nn, bbox: None, centre_voxel: None };
        let [nx, ny, nz] = s.dims;
        Ok((0..ny)
            .map(|iy| {
                let y = iy as f64;
                let centre_voxel = crossing(&centreline, y)
                    .map(|i| {
                        let t = (y - centreline[i].y) / (centreline[i + 1].y - centreline[i].y);
                        centreline[i] + (centreline[i + 1] - centreline[i]) * t
                    })
                    .filter(|v| v.x >= 0.0 && v.x < nx as f64 && v.z >= 0.0 && v.z < nz as f64);
                let cut: Vec<(Vector3<f64>, Vector3<f64>)> = lines
                    .iter()
                    .filter_map(|line| {
                        let i = line.windows(2).position(|w| (w[0].1.y - y) * (w[1].1.y - y) <= 0.0 && w[0].1.y != w[1].1.y)?;
                        let (a, b) = (&line[i], &line[i + 1]);
                        if !(a.2 && b.2) {
                            return None;
                        }
                        let t = (y - a.1.y) / (b.1.y - a.1.y);
                        Some((a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t))
                    })
                    .filter(|(_, v)| v.x >= 0.0 && v.x < nx as f64 && v.z >= 0.0 && v.z < nz as f64)
                    .collect();
                if cut.is_empty() || centre_voxel.is_none() {
                    return none;
                }
                let class = if cut.iter().any(|(p, _)| self.eye.depth_below_ilm(p) > 0.0) { RoiClass::Nur } else { RoiClass::Nar };
                let lo = |f: fn(&Vector3<f64>) -> f64| cut.iter().map(|(_, v)| f(v)).fold(f64::INFINITY, f64::min);
                let hi = |f: fn(&Vector3<f64>) -> f64| cut.iter().map(|(_, v)| f(v)).fold(f64::NEG_INFINITY, f64::max);
                BscanTruth { class, bbox: Some([lo(|v| v.x), lo(|v| v.z), hi(|v| v.x), hi(|v| v.z)]), centre_voxel }
            })
            .collect())
    }
}

/// Tip and axis in O for a needle along +O.y (across the B-scans, thesis §6.3.1) descending at
/// `pitch`, with the tip `depth` under the ILM (negative: above) at (x, y).
fn needle_in_o(scene_ilm_z: f64, x: f64, y: f64, pitch: f64, yaw: f64, depth: f64) -> (Vector3<f64>, Vector3<f64>) {
    let axis = Vector3::new(yaw.sin() * pitch.cos(), yaw.cos() * pitch.cos(), pitch.sin());
    (Vector3::new(x, y, scene_ilm_z + depth), axis)
}

fn place(
    eye: EyeModel,
    scanner: OctScanner,
    model: NeedleModel,
    options: RenderOptions,
    seed: u64,
    tip_axis: (Vector3<f64>, Vector3<f64>),
    roll: f64,
    bend: NeedleBend,
) -> DeformedScene {
    let state = NeedleState::new(scanner.w_from_o(&tip_axis.0), scanner.pose_wo.rotation * tip_axis.1, roll).with_bend(bend);
    DeformedScene { seed, eye, scanner, model, state, options }
}

/// The classical detector's first set: 41G descending 20–35°, tip 1.7–2.3 mm into the field,
/// 1 in 4 60–160 µm above the ILM, the others 60–220 µm under it and bent 150–600 m⁻¹.
pub fn thesis_scene(seed: u64) -> Result<DeformedScene, AccuracyError> {
    let eye = EyeModel::new(EyeParams::builtin(), 3);
    let scanner = OctScanner::centred_on_retina(&eye, DEFORMED_FULL, SCAN_RANGE_3MM)?;
    let mut rng = SplitMix64::new(0xdef0 + seed);
    let pitch = (20.0 + 15.0 * rng.uniform()).to_radians();
    let yaw = (rng.uniform() - 0.5) * 0.3;
    let (x, y) = (1.2e-3 + 0.6e-3 * rng.uniform(), 1.7e-3 + 0.6e-3 * rng.uniform());
    let under = seed % 4 != 3;
    let depth = if under { 60e-6 + 160e-6 * rng.uniform() } else { -(60e-6 + 100e-6 * rng.uniform()) };
    let bend = NeedleBend { curvature: if under { 150.0 + 450.0 * rng.uniform() } else { 0.0 }, direction: std::f64::consts::TAU * rng.uniform() };
    let ilm = ilm_z_in_o(&eye, &scanner, x, y).unwrap_or(f64::NAN);
    let model = NeedleModel::builtin("41g").expect("built-in 41g");
    Ok(place(eye, scanner, model, RenderOptions::default(), seed, needle_in_o(ilm, x, y, pitch, yaw, depth), 0.0, bend))
}

/// Where the randomized set puts the tip relative to the ILM.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    Above,
    Touching,
    Under,
}

/// A randomized scene: the appearance and eye of `ranges.draw(seed, 0, 1)`; the needle 41G
/// (60 %, bent 150–600 m⁻¹ under the retina, toward its bevel's point), 30G or microcannula
/// (20 % each, straight), with the drawn bevel and any roll, descending 15–65° (the simulated
/// runs' 41G is 62° steep); above (30 %, 20–300 µm), touching (20 %, −20 to +30 µm) or under
/// (50 %, 40–250 µm) the ILM; full or half resolution.
pub fn randomized_scene(seed: u64, ranges: &RandomizedRanges) -> Result<(DeformedScene, Placement), AccuracyError> {
    let drawn = ranges.draw(seed, 0, 1.0);
    let mut rng = SplitMix64::new(seed ^ 0x6465_665f_7365_6564);
    let eye = EyeModel::new(drawn.eye.clone(), seed);
    let dims = if rng.uniform() < 0.5 { DEFORMED_FULL } else { DEFORMED_HALF };
    let scanner = OctScanner::centred_on_retina(&eye, dims, SCAN_RANGE_3MM)?;
    let pick = rng.uniform();
    let name = if pick < 0.6 {
        "41g"
    } else if pick < 0.8 {
        "30g"
    } else {
        "microcannula"
    };
    let mut model = NeedleModel::builtin(name).expect("built-in needle");
    model.bevel_deg = drawn.needle.bevel_deg;
    let mut options = drawn.options.clone();
    options.fault = OctFault::None;
    let p = rng.uniform();
    let placement = if p < 0.3 {
        Placement::Above
    } else if p < 0.5 {
        Placement::Touching
    } else {
        Placement::Under
    };
    let depth = match placement {
        Placement::Above => -(20e-6 + 280e-6 * rng.uniform()),
        Placement::Touching => -20e-6 + 50e-6 * rng.uniform(),
        Placement::Under => 40e-6 + 210e-6 * rng.uniform(),
    };
    let pitch = (15.0 + 50.0 * rng.uniform()).to_radians();
    let yaw = (rng.uniform() - 0.5) * 0.3;
    let (x, y) = (1.2e-3 + 0.6e-3 * rng.uniform(), 1.7e-3 + 0.6e-3 * rng.uniform());
    let roll = std::f64::consts::TAU * rng.uniform();
    let flexible = name == "41g" && placement == Placement::Under;
    // A flexible needle bends toward its bevel's sharp point, opposite the face (as the
    // simulated runs' needle does).
    let bend = NeedleBend { curvature: if flexible { 150.0 + 450.0 * rng.uniform() } else { 0.0 }, direction: roll + std::f64::consts::PI };
    let ilm = ilm_z_in_o(&eye, &scanner, x, y).unwrap_or(f64::NAN);
    Ok((place(eye, scanner, model, options, seed, needle_in_o(ilm, x, y, pitch, yaw, depth), roll, bend), placement))
}

/// How many crops of each kind one volume gives.
#[derive(Debug, Clone, Copy)]
pub struct CropPlan {
    /// B-scans with a needle cross-section (drawn at random among them).
    pub needle: usize,
    /// B-scans without one: half on the needle's straight extension past the tip, half on the
    /// retina anywhere.
    pub empty: usize,
}

impl Default for CropPlan {
    fn default() -> Self {
        Self { needle: 16, empty: 8 }
    }
}

/// The Eq. 6.5 ROI size of `volume` in pixels (as `perception::deformed::roi_for`).
fn roi_px(volume: &Volume, opts: &DeformedOptions) -> (usize, usize) {
    let [nx, _, nz] = volume.dims;
    let [sx, _, sz] = volume.voxel_size;
    (((opts.roi_size[0] / sx).round() as usize).clamp(4, nx), ((opts.roi_size[1] / sz).round() as usize).clamp(4, nz))
}

/// The ROI of size (w, h) centred at (cx, cz) in B-scan `iy`, shifted inside the image.
fn roi_at(volume: &Volume, iy: usize, (w, h): (usize, usize), cx: f64, cz: f64) -> Roi {
    let [nx, _, nz] = volume.dims;
    let x0 = (cx - 0.5 * w as f64).round().clamp(0.0, (nx - w) as f64) as usize;
    let z0 = (cz - 0.5 * h as f64).round().clamp(0.0, (nz - h) as f64) as usize;
    Roi { bscan: iy, x0, z0, w, h }
}

/// Labelled crops of one rendered scene (the B-scans under the retina first, then at random):
/// ROIs around the true cross-section, moved by up to 30 %
/// of the ROI (the pipeline centres them on a predicted curve that is tens of µm off), with the
/// box on the input grid; a crop that would cut more than 40 % of the box away is left out.
pub fn training_samples(
    scene: &DeformedScene,
    volume: &Volume,
    truth: &[BscanTruth],
    plan: CropPlan,
    opts: &DeformedOptions,
    rng: &mut SplitMix64,
) -> Result<Vec<TrainingSample>, AccuracyError> {
    let size = roi_px(volume, opts);
    let (w, h) = (size.0 as f64, size.1 as f64);
    let crop = |roi: &Roi| crop_roi(volume, roi).map_err(|e| AccuracyError::Detector(e.to_string()));
    let mut samples = Vec::new();
    let of_class = |c: RoiClass| (0..truth.len()).filter(|&i| truth[i].bbox.is_some() && truth[i].class == c).collect::<Vec<_>>();
    let (mut under, mut above) = (of_class(RoiClass::Nur), of_class(RoiClass::Nar));
    let mut empty: Vec<usize> = (0..truth.len()).filter(|&i| truth[i].bbox.is_none()).collect();
    for list in [&mut under, &mut above, &mut empty] {
        for i in (1..list.len()).rev() {
            list.swap(i, rng.index(i + 1));
        }
    }
    // The few B-scans under the retina first: a descending needle is under the ILM in only a
    // handful of them, and they are the ones the depth depends on.
    let needle: Vec<usize> = under.into_iter().chain(above).collect();
    for &iy in needle.iter().take(plan.needle) {
        let (Some(b), class) = (truth[iy].bbox, truth[iy].class) else { continue };
        let (cx, cz) = (0.5 * (b[0] + b[2]) + 0.6 * w * (rng.uniform() - 0.5), 0.5 * (b[1] + b[3]) + 0.6 * h * (rng.uniform() - 0.5));
        let roi = roi_at(volume, iy, size, cx, cz);
        let (x0, z0) = (roi.x0 as f64, roi.z0 as f64);
        let clipped = [b[0].max(x0), b[1].max(z0), b[2].min(x0 + w), b[3].min(z0 + h)];
        let area = |q: &[f64; 4]| (q[2] - q[0]).max(0.0) * (q[3] - q[1]).max(0.0);
        if area(&clipped) < 0.6 * area(&b) {
            continue;
        }
        let (kx, kz) = (INPUT_W as f64 / w, INPUT_H as f64 / h);
        let grid_box = [((clipped[0] - x0) * kx) as f32, ((clipped[1] - z0) * kz) as f32, ((clipped[2] - x0) * kx) as f32, ((clipped[3] - z0) * kz) as f32];
        samples.push(TrainingSample { crop: crop(&roi)?, class, grid_box: Some(grid_box) });
    }
    let (s, state) = (&scene.scanner, &scene.state);
    let [nx, _, nz] = volume.dims;
    let axis_o = s.pose_wo.rotation.inverse() * state.axis.normalize();
    let tip_o = s.pose_wo.inverse() * nalgebra::Point3::from(state.tip);
    for (k, &iy) in empty.iter().take(plan.empty).enumerate() {
        let y_o = (iy as f64 + 0.5) * s.voxel_size()[1];
        let beyond = axis_o.y.abs() > 1e-6 && k % 2 == 0;
        let p_o = if beyond {
            let t = (y_o - tip_o.y) / axis_o.y;
            tip_o.coords + axis_o * t
        } else {
            let x_o = rng.uniform() * nx as f64 * s.voxel_size()[0];
            Vector3::new(x_o, y_o, scene.ilm_z(x_o, y_o))
        };
        let v = s.voxel_of_w(&s.w_from_o(&p_o), scene.options.distortion.as_ref());
        if !(v.x.is_finite() && v.z.is_finite()) || v.x < 0.0 || v.x >= nx as f64 || v.z < 0.0 || v.z >= nz as f64 {
            continue;
        }
        let roi = roi_at(volume, iy, size, v.x + 0.6 * w * (rng.uniform() - 0.5), v.z + 0.6 * h * (rng.uniform() - 0.5));
        samples.push(TrainingSample { crop: crop(&roi)?, class: RoiClass::Nn, grid_box: None });
    }
    Ok(samples)
}
