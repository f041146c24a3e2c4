//! The simulated OCT engine: each scan rendered from the simulated world as it stands at the
//! end of the scan.
//!
//! The simulator publishes that state, a [`SimulatedScene`] per scan, through a bounded
//! [`SceneFeed`] (the simulated world's part of the physics a real OCT images); the device takes
//! the scene of the requested sequence and renders it. Nothing of the scene reaches the
//! acquisition but the rendered voxels.

use super::{Acquisition, OctDevice, OctDeviceError, ScanMetadata, ScanRequest};
use crate::oct::{needle_contact, render, NeedleBend, NeedleState, OctFault, OctScanner, RenderOptions};
use crate::EyeModel;
use nalgebra::{Isometry3, Vector3};
use perception::NeedleModel;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};

/// The needle's roll about its axis as the simulated needle is mounted (rad): the bevel faces
/// away from the microscope, so the OCT sees the shaft's round top (the half ellipse per B-scan
/// that the segmentation fits, thesis Fig. 3.2, 4.4) rather than the flat bevel face, which on a
/// 15° bevel covers the front d/tan 15° ≈ 1.2 mm of a 30G needle and shows as a straight line.
pub const MOUNTED_NEEDLE_ROLL: f64 = std::f64::consts::PI;

/// The simulated world at the end of one scan: ground truth, for the simulated devices and the
/// referee only.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulatedScene {
    pub sequence: u64,
    /// End of the scan on the run clock (s).
    pub acquired_at: f64,
    /// The straight shaft's tip and axis (unit, base → tip) in the eye frame, as the robot's
    /// kinematics place them; a flexible needle's real tip is this one moved by `bend`.
    pub tip_eye: Vector3<f64>,
    pub axis_eye: Vector3<f64>,
    /// How the needle bends in the tissue (straight: the default), and whether it has
    /// punctured the ILM (the membrane stays open once it has).
    pub bend: NeedleBend,
    pub punctured: bool,
    /// Frame O in the eye frame: the OCT is fixed to the microscope, the eye may move under it.
    pub oct_in_eye: Isometry3<f64>,
    /// The real (bent) tip and the shaft's axis in the room frame W, and frame O there (`T_WO`).
    pub tip_w: Vector3<f64>,
    pub axis_w: Vector3<f64>,
    pub t_wo: Isometry3<f64>,
    /// The real tip's signed depth below the undeformed ILM, and its margin to the RPE (m).
    pub depth: f64,
    pub rpe_margin: f64,
    /// The image fault the OCT engine suffers in this scan.
    pub fault: OctFault,
}

/// The simulator's end of the scene channel.
pub struct SceneFeed(SyncSender<SimulatedScene>);

impl SceneFeed {
    /// Publish a scan's scene without blocking or allocating; `false` when the channel is full
    /// or its device is gone (that scan then has no scene, and its device refuses it).
    pub fn publish(&self, scene: SimulatedScene) -> bool {
        !matches!(self.0.try_send(scene), Err(TrySendError::Full(_) | TrySendError::Disconnected(_)))
    }
}

/// The simulated device's end of the scene channel.
pub struct SceneReceiver {
    scenes: Receiver<SimulatedScene>,
    /// A scene received ahead of its request.
    ahead: Option<SimulatedScene>,
}

impl SceneReceiver {
    /// The scene of scan `sequence`: scenes of earlier scans (dropped frames) are skipped.
    pub fn scene_for(&mut self, sequence: u64) -> Option<SimulatedScene> {
        loop {
            let scene = match self.ahead.take() {
                Some(scene) => scene,
                None => self.scenes.try_recv().ok()?,
            };
            match scene.sequence.cmp(&sequence) {
                std::cmp::Ordering::Less => continue,
                std::cmp::Ordering::Equal => return Some(scene),
                std::cmp::Ordering::Greater => {
                    self.ahead = Some(scene);
                    return None;
                }
            }
        }
    }
}

/// A bounded scene channel holding up to `capacity` scans' scenes.
pub fn scene_feed(capacity: usize) -> (SceneFeed, SceneReceiver) {
    let (sender, scenes) = sync_channel(capacity.max(1));
    (SceneFeed(sender), SceneReceiver { scenes, ahead: None })
}

/// Renders each requested scan of the simulated eye and needle.
pub struct SimulatedOct {
    eye: EyeModel,
    needle: NeedleModel,
    render_options: RenderOptions,
    seed: u64,
    scenes: SceneReceiver,
    /// Once punctured, the ILM stays open around the needle (membrane hysteresis).
    punctured: bool,
}

impl SimulatedOct {
    /// The OCT of the simulated `eye` with the mounted `needle`, its speckle and noise seeded by
    /// `seed` and each scan's sequence.
    pub fn new(eye: EyeModel, needle: NeedleModel, seed: u64, scenes: SceneReceiver) -> Self {
        Self { eye, needle, render_options: RenderOptions::default(), seed, scenes, punctured: false }
    }
}

impl OctDevice for SimulatedOct {
    fn acquire(&mut self, request: &ScanRequest) -> Result<Acquisition, OctDeviceError> {
        let scene = self.scenes.scene_for(request.sequence).ok_or(OctDeviceError::NoScene { sequence: request.sequence })?;
        let pattern = &request.pattern;
        let scanner = OctScanner::new(pattern.dims, pattern.scan_range, scene.oct_in_eye * pattern.pattern_in_o)?;
        let mut state = NeedleState::new(scene.tip_eye, scene.axis_eye, MOUNTED_NEEDLE_ROLL).with_bend(scene.bend);
        if self.punctured || scene.punctured {
            state.punctured = Some(true);
        }
        self.punctured |= needle_contact(&self.eye, &state)?.punctured;
        let options = RenderOptions { fault: scene.fault, acquired_at: scene.acquired_at, ..self.render_options.clone() };
        let volume = render(&self.eye, &self.needle, Some(&state), &scanner, &options, self.seed ^ request.sequence.wrapping_mul(0x9E37_79B9_7F4A_7C15))?;
        let scan = ScanMetadata {
            sequence: request.sequence,
            started_at: request.started_at,
            ended_at: request.ended_at,
            scan_range: pattern.scan_range,
            pattern_in_o: pattern.pattern_in_o,
            distortion: volume.meta.distortion,
        };
        Ok(Acquisition::new(volume, scan).0)
    }
}
