//! The axial track of the image estimator (SPEC §5.6): the confident tips seen along one axial
//! motion of the needle, averaged into the tip the encoders predict.

use crate::estimator::EncoderTrack;
use nalgebra::Vector3;

/// Confident tips above the retina averaged along one axial track (the latest this many).
/// Along the axis a single volume at half resolution places a steep needle's tip only to about a
/// lateral column's worth of its tip-end sections (11.7 µm columns: errors up to ≈ 25 µm for the
/// 41G, ≈ 10 µm for the 30G, depending on where the columns fall on the sections); the slider
/// steps move the needle by 20 µm between volumes, so these errors differ from volume to volume
/// and their mean is better than the last one alone — and the last one alone is what an encoder
/// prediction would otherwise start from, for the whole depth under the ILM.
const TRACK_VOLUMES: usize = 8;
/// Largest distance (m) between a confident image tip and the track of the earlier volumes
/// (twice the largest single-volume error above): farther, the image and the encoders disagree.
pub const TRACK_GATE: f64 = 50e-6;

/// The tips seen along one axial track, each with the track position it was seen at.
#[derive(Debug, Clone, Default)]
pub struct TipTrack {
    seen: Vec<(Vector3<f64>, f64)>,
}

impl TipTrack {
    pub fn len(&self) -> usize {
        self.seen.len()
    }

    pub fn is_empty(&self) -> bool {
        self.seen.is_empty()
    }

    pub fn clear(&mut self) {
        self.seen.clear();
    }

    /// Add a tip (frame O) seen at `along` on the track, keeping the latest `TRACK_VOLUMES`.
    pub fn push(&mut self, tip: Vector3<f64>, along: f64) {
        if self.seen.len() == TRACK_VOLUMES {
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
