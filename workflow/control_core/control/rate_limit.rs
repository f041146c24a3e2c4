//! Master-input shaping of thesis §2.2.3: keep only the dominant component (Eq. 2.10), clamp it
//! to V_max, clamp its change per cycle to Δt·A_max (Eq. 2.11), and the online V_max reduction
//! of Eq. 2.13 when the measured RCM deviation approaches the tolerance.

/// Speed and acceleration bounds per input component: three translations (m/s, m/s²) and two
/// rotations (rad/s, rad/s²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputLimits {
    pub v_max: [f64; 5],
    pub a_max: [f64; 5],
}

impl InputLimits {
    pub fn new(translation_speed: f64, rotation_speed: f64, translation_accel: f64, rotation_accel: f64) -> Self {
        Self {
            v_max: [translation_speed, translation_speed, translation_speed, rotation_speed, rotation_speed],
            a_max: [translation_accel, translation_accel, translation_accel, rotation_accel, rotation_accel],
        }
    }
}

/// The stateful limiter; `output` is s' of Eq. 2.11, the value sent in the previous cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RateLimiter {
    output: [f64; 5],
}

/// Index of the dominant component of `m`, comparing each against its own V_max so that a
/// translation (m/s) and a rotation (rad/s) are commensurable; `None` if all are zero.
pub fn dominant_component(m: &[f64; 5], limits: &InputLimits) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (i, (&mi, &vi)) in m.iter().zip(limits.v_max.iter()).enumerate() {
        let normalised = if mi.is_finite() { mi.abs() / vi } else { 0.0 };
        if normalised > 0.0 && best.is_none_or(|(_, b)| normalised > b) {
            best = Some((i, normalised));
        }
    }
    best.map(|(i, _)| i)
}

impl RateLimiter {
    pub fn output(&self) -> [f64; 5] {
        self.output
    }

    /// Stop at once (hold, trip): the next ramp starts from rest.
    pub fn reset(&mut self) {
        self.output = [0.0; 5];
    }

    /// Shape one cycle of master input `m` over period `dt`.
    ///
    /// `speed_reduction` is Eq. 2.13: when the measured d_rcm ≥ κ·ε, V_max drops to the current
    /// input magnitude, i.e. the output may not grow beyond what it already is (read here as the
    /// magnitude already being sent, since letting V_max follow the raw input would not limit
    /// anything).
    pub fn apply(&mut self, m: &[f64; 5], dt: f64, limits: &InputLimits, speed_reduction: bool) -> [f64; 5] {
        // Eq. 2.10: the dominant component, clamped to V_max (NaN input counts as zero).
        let mut desired = [0.0; 5];
        if let Some(i) = dominant_component(m, limits) {
            let mut v_max = limits.v_max[i];
            if speed_reduction {
                v_max = v_max.min(self.output[i].abs());
            }
            desired[i] = m[i].clamp(-v_max, v_max);
        }
        // Eq. 2.11, applied to every component (also the ones ramping down after the dominant
        // axis changed) so no component ever jumps by more than Δt·A_max.
        for i in 0..5 {
            let step = dt * limits.a_max[i];
            self.output[i] += (desired[i] - self.output[i]).clamp(-step, step);
        }
        self.output
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn limits() -> InputLimits {
        InputLimits::new(0.5e-3, 10f64.to_radians(), 5e-3, 50f64.to_radians())
    }

    #[test]
    fn ramps_up_at_a_max_and_saturates_at_v_max() {
        let l = limits();
        let mut r = RateLimiter::default();
        let mut out = [0.0; 5];
        for _ in 0..50 {
            out = r.apply(&[1.0, 0.0, 0.0, 0.0, 0.0], 1e-3, &l, false);
        }
        assert!((out[0] - 50.0 * 1e-3 * 5e-3).abs() < 1e-15);
        for _ in 0..1000 {
            out = r.apply(&[1.0, 0.0, 0.0, 0.0, 0.0], 1e-3, &l, false);
        }
        assert_eq!(out[0], 0.5e-3);
    }

    #[test]
    fn speed_reduction_freezes_the_speed() {
        let l = limits();
        let mut r = RateLimiter::default();
        for _ in 0..20 {
            r.apply(&[1.0, 0.0, 0.0, 0.0, 0.0], 1e-3, &l, false);
        }
        let before = r.output()[0];
        let after = r.apply(&[1.0, 0.0, 0.0, 0.0, 0.0], 1e-3, &l, true)[0];
        assert_eq!(before, after);
    }

    proptest! {
        /// Never above V_max, never a change above Δt·A_max, and a non-dominant component never
        /// grows (the output tends to the dominant component only).
        #[test]
        fn never_exceeds_limits_and_keeps_only_the_dominant(
            inputs in prop::collection::vec(prop::array::uniform5(-2e-2f64..2e-2), 1..200),
            reduction in prop::collection::vec(any::<bool>(), 200),
            dt in 5e-4f64..2e-2,
        ) {
            let l = limits();
            let mut r = RateLimiter::default();
            let mut prev = [0.0; 5];
            for (k, m) in inputs.iter().enumerate() {
                let out = r.apply(m, dt, &l, reduction[k]);
                let dom = dominant_component(m, &l);
                for i in 0..5 {
                    prop_assert!(out[i].abs() <= l.v_max[i] * (1.0 + 1e-12));
                    prop_assert!((out[i] - prev[i]).abs() <= dt * l.a_max[i] * (1.0 + 1e-9));
                    if Some(i) != dom {
                        prop_assert!(out[i].abs() <= prev[i].abs() + 1e-18, "non-dominant component {} grew", i);
                    }
                }
                prev = out;
            }
        }
    }
}
