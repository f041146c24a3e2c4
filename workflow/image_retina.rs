//! The retina's motion on the image pipeline: each volume's ILM surface registered against a
//! reference volume's (`perception::retina_motion`), for SR-CONSIST's eye-rotation check
//! (`PerceptionResult::retina_motion`). Only what the volume and the workflow know is used: the
//! reconstructed ILM, the needle the volume shows (and the encoder-predicted tip, to leave its
//! dimple and shadow out) and the scan pattern S in O.
//!
//! The reference is the first volume whose ILM is well covered (most cells measured) and
//! registers with itself:
//! - it is the volume closest in time to the RCM registration, so its eye pose is the one the
//!   RCM point belongs to (the watchdog measures the trocar's displacement from there);
//! - the needle is then farthest from the retina (above it in the RCM phase), so its ILM carries
//!   no dimple;
//! - it is never replaced: a slow drift adds up against a fixed reference instead of being
//!   absorbed volume by volume, and the watchdog's reference (the first motion it sees after the
//!   RCM registration) stays the same one.
//!
//! The needle moves between volumes and dimples the ILM before puncture: each surface leaves out
//! its own volume's needle footprint (the reference's when it is made, the current one's when it
//! is registered).
//!
//! The twist about the viewing axis is registered but reported as none: the watchdog takes
//! `RetinaMotion::twist` as exact (the motion carries the lateral σ alone), and the relief
//! determines a twist only to σ ≈ 0.2° by the covariance — which understates the slide's error
//! 2–4× on rendered volumes — while the trocar, ~8 mm off the viewing axis, moves ~30 µm per 0.2°.
//! A nominal run (seed 1) read a 0.7° twist and tripped at 106 µm. A rotation about an axis across
//! the view (the catalogue's `eye.rotate`) slides the retina and is measured; a pure cyclotorsion
//! is not.

use nalgebra::{Isometry3, Point3, Vector3};
use perception::retina_motion::{register, NeedleFootprint, ReferenceSurface, RegistrationOptions, ReliefMotion, SurfaceRegistration};
use perception::{Localization, PerceptionResult, RetinaMotion};

/// The reference ILM (frame S) and the last registration against it.
struct Reference {
    seq: u64,
    surface: ReferenceSurface,
    /// The last motion found, the next fit's start (the retina moves little between volumes).
    last: Option<ReliefMotion>,
}

/// One volume's retinal registration, for the debug trace and the tests.
#[derive(Debug, Clone, PartialEq)]
pub struct RetinaFix {
    pub registration: SurfaceRegistration,
    pub milliseconds: f64,
}

/// Keeps the reference ILM and registers each later volume's ILM to it (module docs).
pub struct RetinaTracker {
    options: RegistrationOptions,
    /// Fewest measured cells (fraction of the grid) for an ILM to become the reference.
    reference_coverage: f64,
    reference: Option<Reference>,
    /// The last volume's registration (or why there was none), for diagnostics.
    pub last_fix: Option<Result<RetinaFix, String>>,
}

impl RetinaTracker {
    pub fn new(options: RegistrationOptions, reference_coverage: f64) -> Self {
        Self { options, reference_coverage, reference: None, last_fix: None }
    }

    /// The reference volume's sequence number, once there is one.
    pub fn reference_seq(&self) -> Option<u64> {
        self.reference.as_ref().map(|r| r.seq)
    }

    /// The needle's footprints in this volume (frame S): around every tip the workflow has for
    /// it — the result's, the visual tip, the fitted pose's and the encoder prediction
    /// (`predicted_s`) — each with the imaged axis's shadow. Empty when the volume shows no needle
    /// and none is predicted: then its dimple could be anywhere.
    pub fn footprints(localization: &Localization, result_s: &PerceptionResult, predicted_s: Option<&Vector3<f64>>) -> Vec<NeedleFootprint> {
        let axis = localization.axis.as_ref().map(|a| a.line.direction).or(result_s.axis);
        let tips = [result_s.tip, localization.visual_tip, localization.pose.as_ref().map(|p| p.pose.tip), predicted_s.copied()];
        tips.iter().flatten().filter(|t| t.iter().all(|v| v.is_finite())).map(|t| NeedleFootprint::new(t, axis.as_ref())).collect()
    }

    /// The retina's motion in frame O for this volume, or `None` (no surface, no needle
    /// footprint, a failed or refused registration). `pattern`: S in O.
    pub fn measure(&mut self, volume_seq: u64, localization: &Localization, footprints: &[NeedleFootprint], pattern: &Isometry3<f64>) -> Option<RetinaMotion> {
        let fix = self.register(volume_seq, localization, footprints);
        let motion = fix.as_ref().ok().and_then(|fix| {
            let reference = self.reference.as_ref()?;
            let r = &fix.registration;
            // S is O turned about z: the translation turns with it, the twist and the lateral
            // uncertainty's worst direction's size do not change.
            Some(RetinaMotion {
                reference_seq: reference.seq,
                translation: pattern.rotation * r.translation,
                // Not resolved well enough for the trocar check (module docs).
                twist: 0.0,
                centre: pattern.transform_point(&Point3::from(r.centre)).coords,
                uncertainty: r.lateral_sigma(),
            })
        });
        self.last_fix = Some(fix);
        motion
    }

    fn register(&mut self, volume_seq: u64, localization: &Localization, footprints: &[NeedleFootprint]) -> Result<RetinaFix, String> {
        let Some(ilm) = localization.ilm.as_deref() else {
            return Err("no ILM surface".into());
        };
        if footprints.is_empty() {
            return Err("no needle footprint".into());
        }
        let start = std::time::Instant::now();
        if self.reference.is_none() && ilm.coverage() >= self.reference_coverage {
            let surface = ReferenceSurface::new(ilm, footprints, &self.options).map_err(|e| format!("reference: {e}"))?;
            self.reference = Some(Reference { seq: volume_seq, surface, last: None });
        }
        let Some(reference) = self.reference.as_mut() else {
            return Err(format!("no reference yet (coverage {:.2})", ilm.coverage()));
        };
        let registration = register(ilm, footprints, &reference.surface, reference.last.as_ref(), &self.options).map_err(|e| e.to_string())?;
        reference.last = Some(registration.motion);
        Ok(RetinaFix { registration, milliseconds: start.elapsed().as_secs_f64() * 1e3 })
    }
}

/// The true motion of the retinal point `centre_o` (frame O at the reference) between the
/// reference's `T_O→eye` and the current one: diagnostics only (the debug trace and the tests
/// compare the registration with it; no estimate uses it).
pub fn true_translation(reference_oct_in_eye: &Isometry3<f64>, oct_in_eye: &Isometry3<f64>, centre_o: &Vector3<f64>) -> Vector3<f64> {
    let point_eye = reference_oct_in_eye.transform_point(&Point3::from(*centre_o));
    oct_in_eye.inverse_transform_point(&point_eye).coords - centre_o
}
