//! The simulated scene of `subretinal calibrate`: the workflow's eye, OCT frame and robot, the
//! needle pivoting about the trocar along a micro-trajectory, a volume rendered and localized
//! after each step, and the marker ball's visible half-sphere.

use super::*;
/// The simulated scene of the calibration: eye, scanner, needle, robot and the truth `T_RO`.
#[derive(Debug, Clone)]
pub struct CalibrationSim {
    pub eye: EyeModel,
    pub scanner: OctScanner,
    pub needle: NeedleModel,
    pub geometry: RobotGeometry,
    /// `T_WR` (robot mount pose).
    pub t_wr: Isometry3<f64>,
    /// The RCM (trocar) in W.
    pub rcm_w: Vector3<f64>,
    /// Start tip in R.
    pub start_r: Vector3<f64>,
    /// Signs of the R.x, R.y, R.z steps that move the tip away from the retina.
    pub signs: [f64; 3],
    pub seed: u64,
    pub renderer: Renderer,
    /// The robot's encoder resolution (m, `specs/robot.toml` `motors.encoder_resolution`): the
    /// motors are quantized to it.
    pub encoder_resolution: f64,
}

/// One captured micro-trajectory.
#[derive(Debug, Clone, Default)]
pub struct Capture {
    /// Robot tip positions A' (frame R, from the forward kinematics of the encoder readings).
    pub robot: Vec<Vector3<f64>>,
    /// Localized OCT tips B (frame O), None where the volume was rejected.
    pub oct: Vec<Option<Vector3<f64>>>,
    /// True tips (frame O).
    pub truth_oct: Vec<Vector3<f64>>,
    /// Marker-ball centres (frame O) by RANSAC sphere fit, None where the fit failed.
    pub marker: Vec<Option<Vector3<f64>>>,
    /// Simulated procedure time (s): motion, settling and acquisitions.
    pub sim_time_s: f64,
    /// Wall time of rendering and of localization (s).
    pub render_s: f64,
    pub localize_s: f64,
}

impl Capture {
    /// Pairs (B, A') of the accepted localizations.
    pub fn tip_pairs(&self) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        self.oct.iter().zip(&self.robot).filter_map(|(b, a)| b.map(|b| (b, *a))).unzip()
    }

    pub fn marker_pairs(&self) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        self.marker.iter().zip(&self.robot).filter_map(|(b, a)| b.map(|b| (b, *a))).unzip()
    }

    pub fn rejected(&self) -> usize {
        self.oct.iter().filter(|b| b.is_none()).count()
    }
}

/// Lowest contrast-to-noise ratio at which a calibration volume is still localized: below the
/// insertion-time gate's 7, so the calibration sweep of Fig. 4.11 (to an added σ of 40, which
/// reads 7.3 on the simulator's volumes) is localized.
pub const CALIBRATION_MIN_CONTRAST_TO_NOISE: f64 = 4.0;

/// Marker ball radius (0.5 mm diameter, thesis §4.4).
pub const BALL_RADIUS: f64 = 0.25e-3;

impl CalibrationSim {
    /// Volume size of the simulated calibration: the 3 × 3 × 2 mm field at 512 × 96 × 512.
    pub const DIMS: [usize; 3] = [512, 96, 512];

    /// Elevation of the needle against the B-scan plane's lateral axes in the fixture's frame O
    /// (the fixture's default scene; its segmentation handles up to about 25°).
    pub const FIXTURE_ELEVATION_DEG: f64 = 15.7;

    /// The scene for `renderer`. The needle pivots about the trocar (RCM). With the `devices`
    /// renderer it is the workflow's scene: `engine::oct_frame`, the image estimator's scan
    /// pattern (B-scans across the needle) and needle roll (bevel away from the microscope), the
    /// steep trocar → target approach. With the `fixture` the view axis is tilted toward the
    /// needle so that it descends at [`Self::FIXTURE_ELEVATION_DEG`] in O (the fixture's
    /// segmentation handles up to about 25°) and its cross-sections are in the B-scans.
    pub fn new(seed: u64, dims: [usize; 3], renderer: Renderer) -> Result<Self> {
        let eye = EyeModel::new(EyeParams::builtin(), seed);
        let params = RobotParams::builtin();
        let geometry = RobotGeometry::from_params(&params);
        let t_wr = params.mount_pose();
        let rcm_w = eye.trocar();
        let target = eye.target_on_ilm();
        let n = (target - rcm_w).normalize();
        let down = Vector3::new(0.0, 0.0, -1.0);
        let view = match renderer {
            Renderer::Devices => down,
            Renderer::Fixture => {
                let u = (down - n * n.dot(&down)).try_normalize(1e-9).context("needle axis parallel to the microscope axis")?;
                let a = Self::FIXTURE_ELEVATION_DEG.to_radians();
                u * a.cos() + n * a.sin()
            }
        };
        // O.x across the needle, so O.y runs along it; the needle points toward −O.y.
        let mut hint = n.cross(&view);
        if view.cross(&hint).dot(&n) > 0.0 {
            hint = -hint;
        }
        let mut scanner = match renderer {
            // The workflow's own scene: its T_WO and the scan pattern the image estimator uses
            // (B-scans across the nominal approach), so the CLI calibrates what a run calibrates.
            Renderer::Devices => {
                let t_wo = crate::control_core::engine::oct_frame(&eye, SCAN_RANGE_3MM);
                let approach_o = t_wo.inverse_transform_vector(&crate::control_core::scan_plan::nominal_approach(&eye));
                let pattern = crate::control_core::scan_plan::scan_pattern_in_o(&-approach_o, SCAN_RANGE_3MM);
                OctScanner::new(dims, SCAN_RANGE_3MM, t_wo * pattern)?
            }
            Renderer::Fixture => OctScanner::centred_on_looking(&target, &view, &hint, dims, SCAN_RANGE_3MM)?,
        };
        if renderer == Renderer::Fixture {
            // The fixture's segmentation wants the needle well inside the range: ILM at 1.4 mm.
            let shift = 1.4e-3 - dims[2] as f64 / 3.0 * scanner.voxel_size()[2];
            scanner.pose_wo.translation.vector -= scanner.pose_wo.rotation * Vector3::new(0.0, 0.0, shift);
        }
        let up_w = scanner.up_w();
        // Start 200 µm above the ILM, near the target.
        let start_w = target + up_w * 200e-6 - scanner.pose_wo.rotation * Vector3::new(100e-6, -100e-6, 0.0);
        let start_r = t_wr.inverse_transform_point(&Point3::from(start_w)).coords;
        let signs = [Vector3::x(), Vector3::y(), Vector3::z()].map(|e| if (t_wr.rotation * e).dot(&up_w) >= -1e-3 { 1.0 } else { -1.0 });
        let needle = NeedleModel::builtin("30g").context("built-in 30G needle model missing")?;
        let encoder_resolution = params.motors.encoder_resolution;
        Ok(Self { eye, scanner, needle, geometry, t_wr, rcm_w, start_r, signs, seed, renderer, encoder_resolution })
    }

    /// The truth `T_RO = T_RW·T_WO`.
    pub fn t_ro(&self) -> Isometry3<f64> {
        self.t_wr.inverse() * self.scanner.pose_wo
    }

    /// Motors for a tip at `tip_r` (frame R) with the needle through the RCM, quantized to the
    /// encoder resolution.
    fn motors_for(&self, tip_r: &Vector3<f64>) -> Result<MotorVector> {
        let rcm_r = self.t_wr.inverse_transform_point(&Point3::from(self.rcm_w)).coords;
        let axis = (tip_r - rcm_r).normalize();
        let m = self.geometry.inverse(tip_r, &axis)?;
        let step = self.encoder_resolution;
        Ok(m.map(|v| (v / step).round() * step))
    }

    /// Points on the visible (microscope-side) half of the marker ball centred at `centre_o`,
    /// with the depth localisation noise of an A-scan surface (voxel-size quantisation plus
    /// `sigma`-dependent jitter) and 10 % clutter.
    pub(super) fn marker_points(&self, centre_o: &Vector3<f64>, sigma: f64, rng: &mut SplitMix64) -> Vec<Vector3<f64>> {
        let vs = self.scanner.voxel_size();
        let radial = 0.5 * vs[2] + 0.1e-6 * sigma;
        let mut pts = Vec::with_capacity(440);
        for _ in 0..400 {
            let phi = std::f64::consts::TAU * rng.uniform();
            let cos_t = rng.uniform();
            let sin_t = (1.0 - cos_t * cos_t).sqrt();
            let dir = Vector3::new(sin_t * phi.cos(), sin_t * phi.sin(), -cos_t);
            pts.push(centre_o + dir * (BALL_RADIUS + radial * rng.normal()));
        }
        for _ in 0..40 {
            pts.push(centre_o + Vector3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5) * 0.8e-3);
        }
        pts
    }

    /// A volume of perception's fixture with the needle at the simulator's true pose in O.
    fn fixture_volume(&self, tip_w: &Vector3<f64>, axis_w: &Vector3<f64>, sigma: f64, seed: u64) -> Volume {
        let base = Scene::needle_above_retina(self.scanner.dims, seed);
        let tip = self.scanner.o_from_w(tip_w);
        let axis = self.scanner.pose_wo.rotation.inverse() * axis_w;
        let ilm_depth = self.scanner.o_from_w(&self.eye.target_on_ilm()).z;
        let scene = Scene {
            scan_range: self.scanner.scan_range,
            background: Background::Retina { ilm_depth, thickness: 250e-6, bump_amplitude: 15e-6, eye_radius: 11e-3 },
            needle: Some((self.needle.clone(), ShapePose { tip, axis, roll: 0.1 })),
            // The added B-scan noise on top of the fixture's own.
            noise_sigma: (base.noise_sigma.powi(2) + sigma * sigma).sqrt(),
            distortion: Some(Distortion::THESIS),
            ..base
        };
        scene.render().0
    }

    /// Move along micro-trajectory `which`, render a volume after each step with B-scan noise
    /// `sigma` (0: the default speckle and noise only), and localize the tip.
    pub fn capture(&self, which: u8, sigma: f64, seed: u64) -> Result<Capture> {
        let path = micro_trajectory(which, self.signs).map_err(|e| crate::input_error!("{e}"))?;
        let mut cap = Capture::default();
        let mut options = RenderOptions::default();
        if sigma > 0.0 {
            options.fault = OctFault::noise_burst(sigma);
        }
        // The calibration's own noise gate: the sweep of Fig. 4.11 goes to σ = 40, past the
        // insertion-time TooNoisy gate; a noisy calibration is caught by its residual (SR-CAL)
        // instead. No RPE is needed here.
        let mut localize_options = LocalizeOptions { rpe: false, seed, ..LocalizeOptions::default() };
        localize_options.gates.min_contrast_to_noise = localize_options.gates.min_contrast_to_noise.min(CALIBRATION_MIN_CONTRAST_TO_NOISE);
        let mut rng = SplitMix64::new(seed ^ 0xBA11);
        let mut previous: Option<Vector3<f64>> = None;
        for (k, d) in path.iter().enumerate() {
            let m = self.motors_for(&(self.start_r + d))?;
            let pose = self.geometry.forward(&m);
            let tip_w = self.t_wr.transform_point(&Point3::from(pose.tip)).coords;
            let axis_w = self.t_wr.rotation * pose.axis;
            // Motion at 0.2 mm/s, 50 ms settling, then the acquisition.
            if let Some(p) = previous {
                cap.sim_time_s += (pose.tip - p).norm() / 0.2e-3 + 0.05;
            }
            previous = Some(pose.tip);
            options.acquired_at = cap.sim_time_s;
            let t0 = Instant::now();
            let volume_seed = seed.wrapping_mul(1000).wrapping_add(k as u64);
            let volume = match self.renderer {
                Renderer::Devices => render(
                    &self.eye,
                    &self.needle,
                    Some(&NeedleState::new(tip_w, axis_w, devices::oct_device::MOUNTED_NEEDLE_ROLL)),
                    &self.scanner,
                    &options,
                    volume_seed,
                )?,
                Renderer::Fixture => self.fixture_volume(&tip_w, &axis_w, sigma, volume_seed),
            };
            cap.render_s += t0.elapsed().as_secs_f64();
            cap.sim_time_s += volume.meta.acquisition_time;
            let truth = volume.meta.ground_truth.as_ref().map(|g| g.tip).unwrap_or_else(|| self.scanner.o_from_w(&tip_w));
            let t1 = Instant::now();
            let l = localize(&volume, &self.needle, None, &LocalizeOptions { volume_seq: k as u64, ..localize_options.clone() });
            cap.localize_s += t1.elapsed().as_secs_f64();
            cap.oct.push(if l.result.rejected.is_none() { l.result.tip } else { None });
            let ball = self.marker_points(&truth, sigma, &mut rng);
            cap.marker.push(
                fit_sphere_ransac(&ball, BALL_RADIUS, 3.0 * (0.5 * self.scanner.voxel_size()[2] + 0.1e-6 * sigma), seed ^ k as u64).ok().map(|s| s.centre),
            );
            cap.truth_oct.push(truth);
            cap.robot.push(pose.tip);
        }
        Ok(cap)
    }
}
