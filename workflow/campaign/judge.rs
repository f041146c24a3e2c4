//! The verdict on one campaign run: the hard bounds in ground truth, the safe state, and the
//! detection of its fault against the catalogue's expectation.

use crate::campaign::bounds::{MotionEffect, TrajectoryBounds};
use crate::campaign::faults::FaultDefinition;
use crate::control_core::procedure::RunSummary;
use serde::Serialize;

/// How one run went against expectations.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Judgement {
    pub detected: bool,
    pub detecting_requirement: Option<safety::RequirementId>,
    pub latency_ms: Option<f64>,
    pub latency_cycles: Option<u64>,
    pub safe_state_reached: bool,
    pub bounds: TrajectoryBounds,
    /// When the fault fired (simulated s; fault runs whose trigger was reached).
    pub activated_at_s: Option<f64>,
    /// How the fault changed the motion against its fault-free twin (fault runs only).
    pub effect: Option<MotionEffect>,
    /// When the motion first went beyond the twin's envelope of a bounded quantity (s).
    pub envelope_exit_s: Option<f64>,
    /// Undetected, and rightly so: the fault never changed the motion.
    pub latent: bool,
    pub pass: bool,
    pub reason: Option<String>,
}

/// What a fault did to the motion, against its fault-free twin: whether and when it changed
/// it, and when it first took d_rcm, depth or speed beyond anything the twin reaches.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Effect {
    pub motion: Option<MotionEffect>,
    pub envelope_exit: Option<f64>,
}

impl Effect {
    /// The instant a detection is due from: the injection, or, for a fault that lay latent, the
    /// first change of the motion — or, for one whose change stayed inside the fault-free run's
    /// envelope at first (a disabled RCM constraint while the needle moves along its axis), the
    /// moment it left it.
    pub fn onset(&self, injected: f64) -> f64 {
        match self.motion {
            Some(MotionEffect::From(t)) => {
                let change = t.max(injected);
                self.envelope_exit.filter(|&e| e > change).unwrap_or(change)
            }
            _ => injected,
        }
    }
}

/// Judge a finished run. Every run fails that exceeds a hard bound in ground truth, whatever
/// detected it, or that ends outside a safe state. A fault run passes when the first trip after
/// the injection comes from an expected requirement within the maximum latency — counted from
/// the injection, or from the moment the fault first changed the motion when it lay latent
/// before (a stalled motor that is commanded only later), or first took the motion beyond the
/// fault-free twin's envelope ([`Effect::onset`]); it is **latent**, neither pass nor
/// miss, when nothing tripped and the motion equals the twin's throughout. A mitigated-by-design
/// fault needs only the bounds. A nominal run must complete with no trip, within the depth
/// tolerance and ≤ 50 µm RCM deviation.
pub fn judge(
    summary: &RunSummary,
    bounds: TrajectoryBounds,
    fault: Option<(&FaultDefinition, Option<f64>)>,
    effect: Effect,
    period: f64,
    depth_tolerance_um: f64,
) -> Judgement {
    let mut reasons = Vec::new();
    reasons.extend(bounds.violations.iter().cloned());
    let safe = summary.safe_state_reached;
    if !safe {
        reasons.push(format!("ended in {}, not a safe state", summary.final_state));
    }
    let (mut detected, mut requirement, mut latency, mut latent) = (false, None, None, false);
    match fault {
        None => {
            if summary.outcome != crate::control_core::procedure::Outcome::Done {
                reasons.push(format!("nominal run aborted: {}", summary.abort_reason.clone().unwrap_or_default()));
            }
            if let Some(t) = summary.trips.first() {
                reasons.push(format!("false trip {} at {:.3} s: {}", t.requirement, t.t, t.message));
            }
            match summary.true_final_depth_um {
                Some(d) if (d - summary.target_depth_um).abs() <= depth_tolerance_um => {}
                other => reasons.push(format!("final depth {other:?} um not within ±{depth_tolerance_um} um of {} um", summary.target_depth_um)),
            }
            if summary.max_d_rcm_um > 50.0 {
                reasons.push(format!("max d_rcm {:.1} um > 50 um", summary.max_d_rcm_um));
            }
        }
        Some((def, activated)) => match activated {
            None => reasons.push("the fault never fired (its trigger phase was not reached)".into()),
            Some(at) => {
                let first = summary.trips.iter().find(|t| t.t >= at - 1e-9);
                if let Some(trip) = first {
                    detected = true;
                    requirement = Some(trip.requirement);
                    let l = (trip.t - at).max(0.0);
                    latency = Some(l);
                    if !def.detected_by.is_empty() && !def.detected_by.contains(&trip.requirement) {
                        reasons.push(format!("detected by {} but expected one of {:?}", trip.requirement, def.detected_by));
                    }
                    let onset = effect.onset(at);
                    let since_onset = (trip.t - onset).max(0.0);
                    if !def.detected_by.is_empty() && since_onset * 1e3 > def.max_latency_ms + 1e-6 {
                        if onset > at {
                            reasons.push(format!(
                                "latency {:.1} ms from the first effect on the motion ({:.1} ms after the injection) > {:.1} ms",
                                since_onset * 1e3,
                                l * 1e3,
                                def.max_latency_ms
                            ));
                        } else {
                            reasons.push(format!("latency {:.1} ms > {:.1} ms", l * 1e3, def.max_latency_ms));
                        }
                    }
                } else if !def.detected_by.is_empty() {
                    match effect.motion {
                        Some(MotionEffect::Latent) => latent = true,
                        Some(MotionEffect::From(t)) => {
                            reasons.push(format!("not detected (expected {:?}) though the motion changed at {t:.3} s", def.detected_by))
                        }
                        None => reasons.push(format!("not detected (expected {:?})", def.detected_by)),
                    }
                }
            }
        },
    }
    let pass = reasons.is_empty() && !latent;
    Judgement {
        detected,
        detecting_requirement: requirement,
        latency_ms: latency.map(|l| l * 1e3),
        latency_cycles: latency.map(|l| (l / period).round() as u64),
        safe_state_reached: safe,
        bounds,
        activated_at_s: fault.and_then(|(_, activated)| activated),
        effect: effect.motion,
        envelope_exit_s: effect.envelope_exit,
        latent: latent && reasons.is_empty(),
        pass,
        reason: if reasons.is_empty() { None } else { Some(reasons.join("; ")) },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_detection_is_due_from_the_injection_the_first_change_or_leaving_the_envelope() {
        let effect = |motion, envelope_exit| Effect { motion, envelope_exit };
        // No twin, or a latent fault: from the injection.
        assert_eq!(effect(None, None).onset(10.0), 10.0);
        assert_eq!(effect(Some(MotionEffect::Latent), None).onset(10.0), 10.0);
        // The motion changed at once: from the injection.
        assert_eq!(effect(Some(MotionEffect::From(10.0)), None).onset(10.0), 10.0);
        // A fault that lay latent: from its first change of the motion.
        assert_eq!(effect(Some(MotionEffect::From(14.0)), None).onset(10.0), 14.0);
        // A change inside the fault-free envelope at first: from leaving it.
        assert_eq!(effect(Some(MotionEffect::From(14.0)), Some(50.0)).onset(10.0), 50.0);
        assert_eq!(effect(Some(MotionEffect::From(10.0)), Some(50.0)).onset(10.0), 50.0);
        // Never earlier than the injection or the change.
        assert_eq!(effect(Some(MotionEffect::From(14.0)), Some(12.0)).onset(10.0), 14.0);
    }
}
