//! Fusion of the encoder-predicted tip with a volume (SPEC §5.6, thesis §5.4.3). A straight
//! needle in the tissue shows no feature at a known distance from its tip, so one volume cannot
//! place the tip; the workflow's encoder prediction can. The prediction is accepted only on the
//! needle axis the volume shows and inside its field, and its depth is measured in the volume:
//! the ILM z under it (Eq. 5.8, 5.9), taken from the undeformed retina (the anchor volume's
//! surface moved by the retina's offset since, measured away from the tip's dimple and shadow).

use crate::geometry::Line3;
use crate::surface::SurfaceGrid;
use crate::{EstimatorKind, Localization, LocalizeOptions, NeedleModel, PerceptionResult, Rejection, Volume};
use nalgebra::{Vector2, Vector3};

/// The ILM dimple under a needle that presses on it before puncture (SPEC §3: up to
/// `max_indentation`, spread over a few hundred µm) is a local deformation, not the retina's
/// position: depth is measured from the undeformed ILM. Cells of the retinal surface farther than
/// this from the predicted tip (and off the needle's shadow) compare the current volume with the
/// last one taken above the retina.
const DIMPLE_EXCLUSION: f64 = 0.9e-3;
/// Half-width of the needle's shadow band on the retina excluded from that comparison.
const SHADOW_EXCLUSION: f64 = 0.45e-3;
/// Fewest compared cells for the offset.
const MIN_COMPARED_CELLS: usize = 50;

/// Median z offset (m) of the retinal surface `current` against `reference` over the cells both
/// measured, away from the tip at `tip` and from the needle's shadow along the xy projection of
/// `line` behind the tip; `None` with too few such cells. Eye motion moves the whole retina and
/// shows here; a dimple under the tip does not.
pub fn retina_offset(current: &SurfaceGrid, reference: &SurfaceGrid, tip: &Vector3<f64>, line: &Line3) -> Option<f64> {
    if current.nx != reference.nx || current.ny != reference.ny || current.cell != reference.cell {
        return None;
    }
    let back = Vector2::new(-line.direction.x, -line.direction.y);
    let back = back.try_normalize(1e-9);
    let mut diffs: Vec<f64> = (0..current.nx * current.ny)
        .filter(|&i| current.measured[i] && reference.measured[i] && current.z[i].is_finite() && reference.z[i].is_finite())
        .filter(|&i| {
            let c = Vector2::new(((i % current.nx) as f64 + 0.5) * current.cell, ((i / current.nx) as f64 + 0.5) * current.cell);
            let d = c - Vector2::new(tip.x, tip.y);
            let in_shadow = back.is_some_and(|b| d.dot(&b) > 0.0 && (d.x * b.y - d.y * b.x).abs() < SHADOW_EXCLUSION);
            d.norm() > DIMPLE_EXCLUSION && !in_shadow
        })
        .map(|i| current.z[i] - reference.z[i])
        .collect();
    if diffs.len() < MIN_COMPARED_CELLS {
        return None;
    }
    crate::stats::upper_median_in_place(&mut diffs)
}

/// Confidence factor of an encoder-predicted tip against an imaged one: the depth is measured,
/// the tip position along the axis is not.
const FUSED_CONFIDENCE: f64 = 0.5;

/// The encoder-predicted tip fused with a volume (frame S of the volume).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedTip {
    /// The predicted tip (m).
    pub tip: Vector3<f64>,
    /// The undeformed ILM's z under it (m).
    pub ilm_z: f64,
    /// Its margin to the RPE (m), where the volume shows the RPE under it.
    pub rpe_margin: Option<f64>,
    /// The confidence of the fused estimate, below an imaged tip's.
    pub confidence: f64,
}

impl FusedTip {
    /// The tip's depth under the undeformed ILM (m; z is depth, so positive below it, negative
    /// above): Eq. 5.9's depth.
    pub fn depth(&self) -> f64 {
        self.tip.z - self.ilm_z
    }

    /// The estimate this fusion makes of scan `volume_seq` (frame S), with the needle
    /// direction `axis` the volume showed.
    pub fn result(&self, volume_seq: u64, acquired_at: f64, produced_at: f64, axis: Option<Vector3<f64>>) -> PerceptionResult {
        PerceptionResult {
            volume_seq,
            acquired_at,
            produced_at,
            tip: Some(self.tip),
            axis,
            roll: None,
            depth: Some(self.depth()),
            rpe_margin: self.rpe_margin,
            ilm_z_at_tip: Some(self.ilm_z),
            confidence: self.confidence,
            rejected: None,
            source: EstimatorKind::Image,
            retina_motion: None,
        }
    }
}

/// The undeformed ILM's z under `tip` (frame S): the `reference` (anchor) surface there, moved
/// by the retina's offset since ([`retina_offset`]); the current surface `ilm` itself when there
/// is no reference or too little to compare. `tangent_k`: the surface's local-fit neighbours.
pub fn undeformed_ilm_z(ilm: &SurfaceGrid, reference: Option<&SurfaceGrid>, tip: &Vector3<f64>, line: &Line3, tangent_k: usize) -> Option<f64> {
    let anchored = reference.and_then(|reference| {
        let offset = retina_offset(ilm, reference, tip, line)?;
        Some(reference.z_at(tip.x, tip.y, tangent_k)? + offset)
    });
    anchored.or_else(|| ilm.z_at(tip.x, tip.y, tangent_k))
}

/// SPEC §5.6 fusion for a tip the volume cannot determine: the encoder-predicted tip
/// `predicted_s` (frame S), cross-checked against the imaged needle axis `axis_line`, its depth
/// under the undeformed ILM reconstructed from this volume (Eq. 5.8, 5.9, against the anchor
/// surface `reference_ilm`) and its margin to the RPE. Refused with the reason when the
/// prediction and the image disagree or the volume shows no retina under it.
pub fn fuse_prediction(
    volume: &Volume,
    localization: &Localization,
    model: &NeedleModel,
    predicted_s: &Vector3<f64>,
    axis_line: Option<&Line3>,
    reference_ilm: Option<&SurfaceGrid>,
    options: &LocalizeOptions,
) -> Result<FusedTip, Rejection> {
    let Some(line) = axis_line else {
        return Err(Rejection::TipUndetermined);
    };
    // The prediction must lie on the needle the volume shows (within its radius plus the
    // RANSAC threshold of §5.3), else the encoders and the image disagree.
    let off_axis = line.distance(predicted_s);
    let allowed = 0.5 * model.diameter + options.axis_threshold;
    if !(off_axis <= allowed) {
        return Err(Rejection::PredictionOffAxis { off_axis, allowed });
    }
    let extent = [volume.dims[0] as f64 * volume.voxel_size[0], volume.dims[1] as f64 * volume.voxel_size[1]];
    if !(predicted_s.x >= 0.0 && predicted_s.y >= 0.0 && predicted_s.x <= extent[0] && predicted_s.y <= extent[1]) {
        return Err(Rejection::PredictionOutsideField);
    }
    // The volume's own surfaces, as `localize` reconstructed them (§5.4.3).
    let Some(ilm) = localization.ilm.as_deref() else {
        return Err(Rejection::NoRetinalSurface);
    };
    let k = options.surface.tangent_k;
    let Some(ilm_z) = undeformed_ilm_z(ilm, reference_ilm, predicted_s, line, k) else {
        return Err(Rejection::NoRetinaUnderPrediction);
    };
    let rpe_margin = localization.rpe.as_ref().and_then(|rpe| rpe.z_at(predicted_s.x, predicted_s.y, k)).map(|z| z - predicted_s.z);
    let confidence = FUSED_CONFIDENCE * ilm.coverage().clamp(0.0, 1.0).sqrt();
    Ok(FusedTip { tip: *predicted_s, ilm_z, rpe_margin, confidence })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A surface over a 3 × 3 mm field sampled every 50 µm at height `z(x, y)`, reconstructed
    /// on the default cells.
    fn grid(z: impl Fn(f64, f64) -> f64) -> SurfaceGrid {
        let points: Vec<Vector3<f64>> = (0..60 * 60)
            .map(|i| {
                let (x, y) = (((i % 60) as f64 + 0.5) * 50e-6, ((i / 60) as f64 + 0.5) * 50e-6);
                Vector3::new(x, y, z(x, y))
            })
            .collect();
        SurfaceGrid::reconstruct(&points, [3e-3, 3e-3], &crate::surface::SurfaceOptions::default())
    }

    fn needle_along_x(tip: Vector3<f64>) -> Line3 {
        Line3 { point: tip, direction: Vector3::x() }
    }

    #[test]
    fn the_retinas_shift_is_measured_and_the_dimple_under_the_tip_is_not() {
        let tip = Vector3::new(1.5e-3, 1.5e-3, 1.0e-3);
        let reference = grid(|_, _| 1.0e-3);
        // The whole retina 20 µm higher, and a 60 µm dimple under the tip.
        let current = grid(|x, y| {
            let r = ((x - tip.x).powi(2) + (y - tip.y).powi(2)).sqrt();
            1.02e-3 - if r < 0.4e-3 { 60e-6 } else { 0.0 }
        });
        let offset = retina_offset(&current, &reference, &tip, &needle_along_x(tip)).expect("enough cells away from the tip");
        assert!((offset - 20e-6).abs() < 1e-9, "offset {offset}");
        let ilm_z = undeformed_ilm_z(&current, Some(&reference), &tip, &needle_along_x(tip), 20).expect("ILM under the tip");
        assert!((ilm_z - 1.02e-3).abs() < 1e-6, "undeformed ILM {ilm_z}, not the dimple's");
    }

    #[test]
    fn grids_of_different_shape_are_not_compared() {
        let tip = Vector3::new(1.5e-3, 1.5e-3, 1.0e-3);
        let coarse = crate::surface::SurfaceOptions { cell: 2.0 * crate::surface::SurfaceOptions::default().cell, ..Default::default() };
        let points = [Vector3::new(1e-3, 1e-3, 1e-3), Vector3::new(2e-3, 2e-3, 1e-3)];
        let other = SurfaceGrid::reconstruct(&points, [3e-3, 3e-3], &coarse);
        assert_eq!(retina_offset(&grid(|_, _| 1.0e-3), &other, &tip, &needle_along_x(tip)), None);
    }

    #[test]
    fn a_fused_tips_depth_is_its_height_over_the_ilm() {
        let fused = FusedTip { tip: Vector3::new(0.0, 0.0, 0.9e-3), ilm_z: 1.0e-3, rpe_margin: None, confidence: 0.4 };
        assert!((fused.depth() + 0.1e-3).abs() < 1e-12);
        let result = fused.result(7, 1.0, 1.1, None);
        assert_eq!(result.depth, Some(fused.depth()));
        assert_eq!(result.volume_seq, 7);
        assert!(result.rejected.is_none());
    }
}
