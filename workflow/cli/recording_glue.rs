//! Wiring between a run and the MCAP recorder: metadata, the static scene, and the sink the
//! engine records into.

use crate::control_core::engine::RecordSink;
use crate::control_core::procedure::{RunConfig, RunSummary};
use crate::estimator::PictureRequest;
use crate::recording::events::{RecordEvent, RunMetadata, SceneRecord};
use crate::recording::{Recorder, RecorderHandle, RecorderJoin};
use anyhow::{Context, Result};
use devices::EyeModel;
use std::path::Path;

/// The recorder of one run. In simulated lockstep time the engine waits for queue room
/// (`blocking`), so the recording is complete and deterministic; in real time it never blocks
/// and counts drops instead.
pub struct RunRecorder {
    handle: RecorderHandle,
    join: RecorderJoin,
    blocking: bool,
    /// Every acquisition's pictures; its volume only when asked ([`RunRecorder::with_volumes`]).
    pictures: PictureRequest,
}

impl RunRecorder {
    /// Record every acquisition's whole volume too (`run --record-volumes`).
    pub fn with_volumes(mut self, volumes: bool) -> Self {
        self.pictures.volume = volumes;
        self
    }
}

impl RecordSink for RunRecorder {
    fn record(&self, event: RecordEvent) {
        if self.blocking {
            self.handle.record_blocking(event);
        } else {
            self.handle.record(event);
        }
    }

    fn pictures(&self) -> PictureRequest {
        self.pictures
    }
}

/// The static 3-D scene: globe, ILM patch around the target, trocar, target, needle size.
pub fn scene(config: &RunConfig) -> SceneRecord {
    let eye = EyeModel::new(config.scenario.eye_params(&config.eye), config.seed);
    let target = eye.target_on_ilm();
    let mut patch = Vec::new();
    let (polar, azimuth) = (config.eye.target.polar_deg, config.eye.target.azimuth_deg);
    let radius = config.eye.retina.ilm_radius;
    for i in -10..=10 {
        for j in -10..=10 {
            let dp = (i as f64 * 0.15e-3 / radius).to_degrees();
            let da = (j as f64 * 0.15e-3 / radius).to_degrees();
            let dir = EyeModel::direction(polar + dp, azimuth + da);
            let p = dir.into_inner() * eye.ilm_radius(&dir);
            patch.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    let needle = perception::NeedleModel::builtin(&config.scenario.needle);
    let trocar = eye.trocar();
    SceneRecord {
        globe_radius: config.eye.globe.radius,
        ilm_radius: radius,
        target: [target.x, target.y, target.z],
        trocar: [trocar.x, trocar.y, trocar.z],
        retina_patch: patch,
        needle_diameter: needle.map(|n| n.diameter).unwrap_or(0.31e-3),
        needle_length: config.robot.geometry.needle_length,
        rcm_tolerance: config.limits.control.rcm_tolerance,
        target_depth: config.scenario.target_depth(),
    }
}

/// Start recording to `path`.
pub fn start(path: &Path, config: &RunConfig, scenario_text: &str, blocking: bool) -> Result<RunRecorder> {
    start_live(path, config, scenario_text, blocking, None)
}

/// [`start`], offering every message to a live view too.
pub fn start_live(path: &Path, config: &RunConfig, scenario_text: &str, blocking: bool, live: Option<crate::live::LiveTap>) -> Result<RunRecorder> {
    let metadata = RunMetadata {
        scenario_name: config.scenario.name.clone(),
        scenario_toml: scenario_text.to_string(),
        limits_toml: toml::to_string(&config.limits).unwrap_or_default(),
        robot_toml: toml::to_string(&config.robot).unwrap_or_default(),
        seed: config.seed,
        commit: crate::provenance::commit_id(),
        perception: config.scenario.perception.name().into(),
    };
    // The first SIGINT/SIGTERM is the run's safe abort, which then finishes the file itself with
    // the abort in it; a second one finishes the file at once and exits.
    let options = crate::recording::RecorderOptions { queue_capacity: 8192, finish_on_ctrlc: false, exit_on_ctrlc: true, live, ..Default::default() };
    let (handle, join) =
        Recorder::start_with(path, metadata, scene(config), options).with_context(|| format!("starting the recorder at {}", path.display()))?;
    Ok(RunRecorder { handle, join, blocking, pictures: PictureRequest { images: true, ..PictureRequest::default() } })
}

/// Write the summary as the last message, finish the file; returns its path and the drop count.
pub fn finish(recorder: RunRecorder, summary: &RunSummary) -> Result<(String, u64)> {
    let mut with_path = summary.clone();
    let RunRecorder { handle, join, .. } = recorder;
    with_path.recording = None;
    handle.record_blocking(RecordEvent::Summary { json: serde_json::to_string(&with_path)? });
    let stats = handle.finish().context("finishing the recording")?;
    let _ = join.join();
    Ok((stats.path.display().to_string(), stats.dropped))
}
