//! The axial track (SPEC §5.6): the confident tips seen along one axial motion of the needle,
//! averaged into the tip the encoders predict.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// One point of an axial track: the controller's tip position along its axis (m, from its
/// reference kinematics, so the slider or an RCM advance along the needle) and that axis (unit,
/// base → tip) in frame O. A tip seen at `along_i` lies at `tip_i + axis_o · (along − along_i)`
/// at `along`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EncoderTrack {
    pub along: f64,
    pub axis_o: Vector3<f64>,
}

/// Confident tips above the retina averaged along one axial track (the latest this many).
/// Along the axis a single volume at half resolution places a steep needle's tip only to about a
/// lateral column's worth of its tip-end sections (11.7 µm columns: errors up to ≈ 25 µm for the
/// 41G, ≈ 10 µm for the 30G, depending on where the columns fall on the sections); the slider
/// steps move the needle by 20 µm between volumes, so these errors differ from volume to volume
/// and their mean is better than the last one alone — and the last one alone is what an encoder
/// prediction would otherwise start from, for the whole depth under the ILM.
/// The default of [`TipTrack::new`]'s `volumes` (the workflow's is in specs/workflow.toml).
pub const TRACK_VOLUMES: usize = 8;
/// Largest distance (m) between a confident image tip and the track of the earlier volumes
/// (twice the largest single-volume error above): farther, the image and the encoders disagree.
/// The default of [`TipTrack::new`]'s `gate`.
pub const TRACK_GATE: f64 = 50e-6;

/// The tips seen along one axial track, each with the track position it was seen at.
#[derive(Debug, Clone)]
pub struct TipTrack {
    seen: Vec<(Vector3<f64>, f64)>,
    volumes: usize,
    gate: f64,
}

impl Default for TipTrack {
    fn default() -> Self {
        Self::new(TRACK_VOLUMES, TRACK_GATE)
    }
}

impl TipTrack {
    /// A track averaging the latest `volumes` tips (at least one), gating tips farther than
    /// `gate` (m) from it.
    pub fn new(volumes: usize, gate: f64) -> Self {
        let volumes = volumes.max(1);
        Self { seen: Vec::with_capacity(volumes), volumes, gate }
    }

    /// Largest distance (m) of a confident tip from the track before the image and the
    /// encoders disagree.
    pub fn gate(&self) -> f64 {
        self.gate
    }

    pub fn len(&self) -> usize {
        self.seen.len()
    }

    pub fn is_empty(&self) -> bool {
        self.seen.is_empty()
    }

    pub fn clear(&mut self) {
        self.seen.clear();
    }

    /// Add a tip (frame O) seen at `along` on the track, keeping the latest `volumes`.
    pub fn push(&mut self, tip: Vector3<f64>, along: f64) {
        if self.seen.len() >= self.volumes {
            self.seen.remove(0);
        }
        self.seen.push((tip, along));
    }

    /// The tip at `encoder`: the mean of the seen tips, each moved along the axis by the travel
    /// since it was seen (SPEC §5.6). `None` when empty.
    pub fn predict(&self, encoder: &EncoderTrack) -> Option<Vector3<f64>> {
        if self.seen.is_empty() {
            return None;
        }
        let sum = self.seen.iter().fold(Vector3::zeros(), |acc, (tip, s)| acc + tip + encoder.axis_o * (encoder.along - s));
        Some(sum / self.seen.len() as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_track_predicts_the_mean_of_its_tips_moved_by_the_travel_and_keeps_the_latest() {
        let axis = Vector3::new(0.0, -0.6, 0.8);
        let mut track = TipTrack::default();
        assert!(track.predict(&EncoderTrack { along: 0.0, axis_o: axis }).is_none());
        // Tips exactly on the track, with ±3 µm lateral errors that cancel.
        for k in 0..TRACK_VOLUMES + 2 {
            let along = k as f64 * 20e-6;
            let error = Vector3::new(if k % 2 == 0 { 3e-6 } else { -3e-6 }, 0.0, 0.0);
            track.push(Vector3::new(1e-3, 1.5e-3, 1e-3) + axis * along + error, along);
        }
        assert_eq!(track.len(), TRACK_VOLUMES);
        let at = 300e-6;
        let predicted = track.predict(&EncoderTrack { along: at, axis_o: axis }).expect("a prediction");
        assert!((predicted - (Vector3::new(1e-3, 1.5e-3, 1e-3) + axis * at)).norm() < 1e-12, "{predicted:?}");
        track.clear();
        assert!(track.is_empty());
    }

    #[test]
    fn a_track_keeps_as_many_tips_as_it_is_given_and_its_gate() {
        let mut track = TipTrack::new(3, 20e-6);
        for k in 0..5 {
            track.push(Vector3::new(k as f64 * 1e-6, 0.0, 0.0), 0.0);
        }
        assert_eq!(track.len(), 3);
        assert_eq!(track.gate(), 20e-6);
        // The latest three (2, 3, 4 µm) average to 3 µm.
        let predicted = track.predict(&EncoderTrack { along: 0.0, axis_o: Vector3::z() }).expect("a prediction");
        assert!((predicted.x - 3e-6).abs() < 1e-15, "{predicted:?}");
        assert_eq!(TipTrack::new(0, 1e-6).volumes, 1);
    }
}
