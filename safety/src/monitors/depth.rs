//! SR-DEPTH and SR-BLIND: the tip's depth below the ILM, predicted between OCT volumes from the
//! last depth estimate and the encoder-measured slider advance since that volume was acquired.

use crate::context::SafetyContext;
use crate::limits::Limits;
use crate::motion::KinematicSample;
use crate::requirement::Verdict;
use crate::stopping::StoppingModel;
use devices::MotionMode;
use nalgebra::Vector3;

/// A usable depth estimate, placed in robot terms: where the slider and the tip were (by the
/// encoders) when the volume was acquired.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthEstimateRecord {
    pub volume_seq: u64,
    pub acquired_at: f64,
    pub produced_at: f64,
    /// Tip depth below the ILM (m, positive under the ILM).
    pub depth: f64,
    /// Tip height above the RPE (m), if the estimator saw the RPE.
    pub rpe_margin: Option<f64>,
    /// ILM z at the tip in frame O (m), if available.
    pub ilm_z_at_tip: Option<f64>,
    pub slider_at_acquisition: f64,
    pub tip_at_acquisition: Vector3<f64>,
}

/// Per-cycle depth values for the record.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthOutcome {
    /// Predicted tip depth below the ILM (m), in the tissue modes.
    pub predicted_depth: Option<f64>,
    /// Smallest distance of the prediction to a depth limit (m, negative = beyond it).
    pub depth_margin: Option<f64>,
    /// Predicted tip height above the RPE (m).
    pub rpe_margin: Option<f64>,
    /// Tip height above the ILM (m), in the free/RCM modes inside the eye.
    pub height_above_ilm: Option<f64>,
    pub verdict: Verdict,
}

/// SR-DEPTH. In the tissue modes (insertion, hold, retract) the predicted depth
/// `d̂ = d_est + max(0, s − s_est)·c` (c = |axis · retina normal| when the normal is known,
/// else 1 — a 1:1 slider-to-depth bound is conservative because the needle cannot go deeper
/// than it advances) must stay ≤ target + tolerance and leave ≥ rpe_margin above the RPE. The
/// RPE bound is physical and trips `overshoot` early, the depth the slider can still gain before
/// the robot stops ([`StoppingModel::insertion_overshoot`]); the target band is procedural (the
/// planner stops inside it) and trips at its edge.
/// In free/RCM motion inside the eye the tip must stay ≥ min_height_above_ilm over the ILM: the
/// height now is the estimate's height plus the kinematic tip motion since the volume, measured
/// along the OCT depth axis when `T_RO` is known (absolutely against the estimate's ILM z when
/// that is given too), along the supervisor's retina normal otherwise, or — with neither — as if
/// all motion since the volume went toward the retina.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthMonitor {
    pub depth_tolerance: f64,
    pub rpe_margin: f64,
    pub min_height_above_ilm: f64,
    /// Depth the tip can still gain after a trip in insertion (m).
    pub overshoot: f64,
}

impl DepthMonitor {
    pub fn new(limits: &Limits, stopping: StoppingModel) -> Self {
        Self {
            depth_tolerance: limits.safety.depth_tolerance,
            rpe_margin: limits.safety.rpe_margin,
            min_height_above_ilm: limits.safety.min_height_above_ilm,
            overshoot: stopping.insertion_overshoot(),
        }
    }

    pub fn check(&self, sample: &KinematicSample, estimate: Option<&DepthEstimateRecord>, context: &SafetyContext) -> DepthOutcome {
        let mut out = DepthOutcome { predicted_depth: None, depth_margin: None, rpe_margin: None, height_above_ilm: None, verdict: Verdict::Nominal };
        if !context.in_eye {
            return out;
        }
        let slider = sample.motors[devices::kinematics::SLIDER];
        match context.granted_mode {
            MotionMode::Insertion | MotionMode::Hold | MotionMode::Retract => {
                if context.granted_mode == MotionMode::Insertion && context.target_depth.is_none() {
                    out.verdict =
                        Verdict::violation(f64::NAN, f64::NAN, crate::inline_text!("insertion granted in phase {} without a target depth", context.phase));
                    return out;
                }
                let Some(est) = estimate else {
                    return out;
                };
                let projection = context.retina_normal.map(|n| sample.axis.dot(&n).abs().min(1.0)).unwrap_or(1.0);
                let advance = (slider - est.slider_at_acquisition).max(0.0) * projection;
                let predicted = est.depth + advance;
                out.predicted_depth = Some(predicted);
                let mut margin = f64::INFINITY;
                if let Some(target) = context.target_depth {
                    let limit = target + self.depth_tolerance;
                    margin = margin.min(limit - predicted);
                    if predicted > limit || !predicted.is_finite() {
                        out.verdict = Verdict::violation(
                            predicted,
                            limit,
                            crate::inline_text!(
                                "predicted depth {:.1} µm (estimate {:.1} µm of volume {} + slider advance {:.1} µm) beyond target {:.1} + {:.1} µm",
                                predicted * 1e6,
                                est.depth * 1e6,
                                est.volume_seq,
                                advance * 1e6,
                                target * 1e6,
                                self.depth_tolerance * 1e6
                            ),
                        );
                    }
                }
                if let Some(rpe_at_estimate) = est.rpe_margin {
                    let rpe_now = rpe_at_estimate - advance;
                    out.rpe_margin = Some(rpe_now);
                    let keep = self.rpe_margin + self.overshoot;
                    margin = margin.min(rpe_now - keep);
                    if rpe_now < keep && !out.verdict.is_violation() {
                        out.verdict = Verdict::violation(
                            rpe_now,
                            keep,
                            crate::inline_text!(
                                "predicted tip only {:.1} µm above the RPE (keep ≥ {:.1} µm + {:.1} µm stopping overshoot)",
                                rpe_now * 1e6,
                                self.rpe_margin * 1e6,
                                self.overshoot * 1e6
                            ),
                        );
                    }
                }
                if margin.is_finite() {
                    out.depth_margin = Some(margin);
                    if margin < self.depth_tolerance && !out.verdict.is_violation() {
                        out.verdict = Verdict::Warning;
                    }
                }
            }
            MotionMode::Free | MotionMode::Rcm => self.check_height(sample, estimate, context, &mut out),
        }
        out
    }

    /// Outside insertion (free and RCM motion): the tip's height above the ILM now, from the
    /// last estimate and the kinematic motion since, kept above `min_height_above_ilm`.
    fn check_height(&self, sample: &KinematicSample, estimate: Option<&DepthEstimateRecord>, context: &SafetyContext, out: &mut DepthOutcome) {
        let Some(est) = estimate else {
            return;
        };
        let moved = sample.tip - est.tip_at_acquisition;
        let height = match (context.hand_eye, est.ilm_z_at_tip) {
            // The ILM is taken as locally flat at z = ilm_z in O (+z = deeper): the
            // kinematic tip mapped into O gives the height now.
            (Some(hand_eye), Some(ilm_z)) => ilm_z - hand_eye.t_ro.inverse_transform_point(&sample.tip.into()).z,
            // O's depth axis as the retina normal: motion along +z_O lowers the tip.
            (Some(hand_eye), None) => -est.depth - hand_eye.t_ro.inverse_transform_vector(&moved).z,
            (None, _) => match context.retina_normal {
                Some(n) => -est.depth + moved.dot(&n),
                // Without a normal assume every metre moved went toward the retina.
                None => -est.depth - moved.norm(),
            },
        };
        out.height_above_ilm = Some(height);
        if height < self.min_height_above_ilm || !height.is_finite() {
            out.verdict = Verdict::violation(
                height,
                self.min_height_above_ilm,
                crate::inline_text!(
                    "tip {:.1} µm above the ILM in {} motion (keep ≥ {:.1} µm outside insertion)",
                    height * 1e6,
                    context.granted_mode.name(),
                    self.min_height_above_ilm * 1e6
                ),
            );
        } else if height < 1.5 * self.min_height_above_ilm {
            out.verdict = Verdict::Warning;
        }
    }
}

/// SR-BLIND: in insertion the slider may advance at most `blind_advance` beyond the slider
/// position of the last fresh depth estimate; once the estimate is older than
/// `estimate_max_age` (or there is none) no further advance is allowed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlindMonitor {
    pub blind_advance: f64,
    pub estimate_max_age: f64,
    pub stale_deadband: f64,
    /// Slider position when the estimate went stale.
    stale_reference: Option<f64>,
}

impl BlindMonitor {
    pub fn new(limits: &Limits) -> Self {
        Self {
            blind_advance: limits.safety.blind_advance,
            estimate_max_age: limits.safety.estimate_max_age,
            stale_deadband: limits.safety.stale_advance_deadband,
            stale_reference: None,
        }
    }

    pub fn reset(&mut self) {
        self.stale_reference = None;
    }

    /// Returns the advance beyond the last estimate (m) and the verdict.
    pub fn check(&mut self, time: f64, slider: f64, estimate: Option<&DepthEstimateRecord>, context: &SafetyContext) -> (Option<f64>, Verdict) {
        if !(context.in_eye && context.granted_mode == MotionMode::Insertion) {
            self.stale_reference = None;
            return (None, Verdict::Nominal);
        }
        let fresh = estimate.filter(|e| time - e.acquired_at <= self.estimate_max_age);
        let advance = estimate.map(|e| slider - e.slider_at_acquisition);
        if let (Some(_), Some(advance)) = (fresh, advance) {
            self.stale_reference = None;
            return if advance > self.blind_advance || !advance.is_finite() {
                (
                    Some(advance),
                    Verdict::violation(
                        advance,
                        self.blind_advance,
                        crate::inline_text!(
                            "slider advanced {:.1} µm beyond the last depth estimate (allowed {:.1} µm)",
                            advance * 1e6,
                            self.blind_advance * 1e6
                        ),
                    ),
                )
            } else if advance > 0.8 * self.blind_advance {
                (Some(advance), Verdict::Warning)
            } else {
                (Some(advance), Verdict::Nominal)
            };
        }
        // Stale or missing estimate: freeze the slider where it is now.
        let reference = *self.stale_reference.get_or_insert(slider);
        let since_stale = slider - reference;
        if since_stale > self.stale_deadband || !since_stale.is_finite() {
            let age = estimate.map(|e| time - e.acquired_at);
            let message = match age {
                Some(age) => {
                    crate::inline_text!(
                        "slider advanced {:.1} µm on a depth estimate {:.2} s old (max age {:.2} s)",
                        since_stale * 1e6,
                        age,
                        self.estimate_max_age
                    )
                }
                None => crate::inline_text!("slider advanced {:.1} µm in insertion without any depth estimate", since_stale * 1e6),
            };
            (advance.or(Some(since_stale)), Verdict::violation(since_stale, self.stale_deadband, message))
        } else {
            (advance.or(Some(since_stale)), Verdict::Warning)
        }
    }
}
