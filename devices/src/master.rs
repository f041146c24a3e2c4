//! Master input (SPEC §4): the operator's joystick as five speeds `m = (m1..m5)` — three
//! translational (m/s) and two rotational (rad/s) — behind a trait, with a scripted operator
//! that replays a joystick profile from a TOML file.

use crate::config::{load_toml, parse_toml, ConfigError, Validator};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One joystick sample: `m1..m3` translational speeds (m/s, frame R), `m4, m5` rotational speeds
/// about R.x and R.y (rad/s), and the buttons.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MasterSample {
    pub m: [f64; 5],
    /// The registration button (thesis Fig. 2.5a: registers the RCM point).
    pub register: bool,
}

/// A source of master input: a joystick adapter, a scripted operator, or a planner.
pub trait MasterInput: Send {
    /// The input at `time` (s).
    fn sample(&mut self, time: f64) -> MasterSample;
}

/// One segment of a scripted profile: hold `m` from `start` for `duration` seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileSegment {
    pub start: f64,
    pub duration: f64,
    /// Translational speeds in mm/s and rotational in deg/s, as a joystick is configured.
    pub translation_mm_s: [f64; 3],
    #[serde(default)]
    pub rotation_deg_s: [f64; 2],
    #[serde(default)]
    pub register: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoystickProfile {
    pub segment: Vec<ProfileSegment>,
}

/// Replays a [`JoystickProfile`]; zero input outside every segment.
#[derive(Debug, Clone)]
pub struct ScriptedOperator {
    profile: JoystickProfile,
}

impl ScriptedOperator {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let profile: JoystickProfile = load_toml(path)?;
        Self::new(path, profile)
    }

    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let profile: JoystickProfile = parse_toml(path, text)?;
        Self::new(path, profile)
    }

    fn new(path: &Path, profile: JoystickProfile) -> Result<Self, ConfigError> {
        let v = Validator::new(path);
        for (i, s) in profile.segment.iter().enumerate() {
            v.range(&format!("segment[{i}].start"), s.start, 0.0, 1e5, "s")?;
            v.positive(&format!("segment[{i}].duration"), s.duration, 1e5, "s")?;
            for (j, x) in s.translation_mm_s.iter().enumerate() {
                v.range(&format!("segment[{i}].translation_mm_s[{j}]"), *x, -20.0, 20.0, "mm/s")?;
            }
            for (j, x) in s.rotation_deg_s.iter().enumerate() {
                v.range(&format!("segment[{i}].rotation_deg_s[{j}]"), *x, -90.0, 90.0, "deg/s")?;
            }
        }
        Ok(Self { profile })
    }
}

impl MasterInput for ScriptedOperator {
    fn sample(&mut self, time: f64) -> MasterSample {
        for s in &self.profile.segment {
            if time >= s.start && time < s.start + s.duration {
                let t = s.translation_mm_s.map(|x| x * 1e-3);
                let r = s.rotation_deg_s.map(f64::to_radians);
                return MasterSample { m: [t[0], t[1], t[2], r[0], r[1]], register: s.register };
            }
        }
        MasterSample::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_replays_segments_in_si_units() {
        let text = "[[segment]]\nstart = 1.0\nduration = 2.0\ntranslation_mm_s = [0.5, 0.0, 0.0]\n\n[[segment]]\nstart = 4.0\nduration = 1.0\ntranslation_mm_s = [0.0, 0.0, 0.0]\nrotation_deg_s = [0.0, 10.0]\nregister = true\n";
        let mut op = ScriptedOperator::from_toml_str(Path::new("p.toml"), text).unwrap();
        assert_eq!(op.sample(0.5), MasterSample::default());
        assert!((op.sample(1.5).m[0] - 0.5e-3).abs() < 1e-15);
        let s = op.sample(4.5);
        assert!((s.m[4] - 10f64.to_radians()).abs() < 1e-15 && s.register);
    }

    #[test]
    fn out_of_range_speed_names_the_key() {
        let text = "[[segment]]\nstart = 0.0\nduration = 1.0\ntranslation_mm_s = [50.0, 0.0, 0.0]\n";
        let err = ScriptedOperator::from_toml_str(Path::new("p.toml"), text).unwrap_err();
        assert!(err.to_string().contains("segment[0].translation_mm_s[0]"), "{err}");
    }
}
