//! Safety requirement ids (SPEC §8), the trips the monitors raise, and small fixed-size sets of
//! requirements used for per-cycle warnings without allocating.

use crate::text::InlineText;
use serde::{Deserialize, Serialize};

/// One safety requirement of SPEC §8. The serde form is the id the evidence report uses
/// (`"SR-RCM"`, `"SR-SPEED"`, …), so recorded trips and the requirement table join on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum RequirementId {
    #[serde(rename = "SR-RCM")]
    Rcm,
    #[serde(rename = "SR-SPEED")]
    Speed,
    #[serde(rename = "SR-ACCEL")]
    Accel,
    #[serde(rename = "SR-DEPTH")]
    Depth,
    #[serde(rename = "SR-BLIND")]
    Blind,
    #[serde(rename = "SR-TRACK")]
    Track,
    #[serde(rename = "SR-PLAUS")]
    Plaus,
    #[serde(rename = "SR-TIMING")]
    Timing,
    #[serde(rename = "SR-CONSIST")]
    Consist,
    #[serde(rename = "SR-CAL")]
    Cal,
    #[serde(rename = "SR-MODE")]
    Mode,
    #[serde(rename = "SR-CONFIG")]
    Config,
}

impl RequirementId {
    /// Whether the abort may retract the needle after a trip of this requirement: only while the
    /// robot's own sensing and actuation are trustworthy. Encoder, tracking, mode, speed,
    /// acceleration and watchdog-timing trips keep the robot held (e-stop) until an operator
    /// acknowledges.
    pub fn permits_retract(self) -> bool {
        !matches!(self, RequirementId::Plaus | RequirementId::Track | RequirementId::Timing | RequirementId::Mode | RequirementId::Accel | RequirementId::Speed)
    }

    pub const ALL: [RequirementId; 12] = [
        RequirementId::Rcm,
        RequirementId::Speed,
        RequirementId::Accel,
        RequirementId::Depth,
        RequirementId::Blind,
        RequirementId::Track,
        RequirementId::Plaus,
        RequirementId::Timing,
        RequirementId::Consist,
        RequirementId::Cal,
        RequirementId::Mode,
        RequirementId::Config,
    ];

    /// The id string of SPEC §8 (identical to the serde form).
    pub fn as_str(self) -> &'static str {
        match self {
            RequirementId::Rcm => "SR-RCM",
            RequirementId::Speed => "SR-SPEED",
            RequirementId::Accel => "SR-ACCEL",
            RequirementId::Depth => "SR-DEPTH",
            RequirementId::Blind => "SR-BLIND",
            RequirementId::Track => "SR-TRACK",
            RequirementId::Plaus => "SR-PLAUS",
            RequirementId::Timing => "SR-TIMING",
            RequirementId::Consist => "SR-CONSIST",
            RequirementId::Cal => "SR-CAL",
            RequirementId::Mode => "SR-MODE",
            RequirementId::Config => "SR-CONFIG",
        }
    }

    /// Parse an id string such as `"SR-RCM"`.
    pub fn from_id(id: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.as_str() == id)
    }

    /// Bit position in a [`RequirementSet`].
    pub fn bit(self) -> u16 {
        1u16 << (self as u16)
    }
}

impl std::fmt::Display for RequirementId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A set of requirements as a bitset: `Copy`, no allocation, cheap to record every cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct RequirementSet(pub u16);

impl RequirementSet {
    pub const EMPTY: RequirementSet = RequirementSet(0);

    pub fn insert(&mut self, requirement: RequirementId) {
        self.0 |= requirement.bit();
    }

    pub fn contains(self, requirement: RequirementId) -> bool {
        self.0 & requirement.bit() != 0
    }

    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    pub fn len(self) -> usize {
        self.0.count_ones() as usize
    }

    /// The members in the order of [`RequirementId::ALL`].
    pub fn iter(self) -> impl Iterator<Item = RequirementId> {
        RequirementId::ALL.into_iter().filter(move |r| self.contains(*r))
    }
}

impl FromIterator<RequirementId> for RequirementSet {
    fn from_iter<I: IntoIterator<Item = RequirementId>>(iter: I) -> Self {
        let mut set = RequirementSet::EMPTY;
        for r in iter {
            set.insert(r);
        }
        set
    }
}

/// A violated requirement: what was measured against which limit, in which cycle. `measured`
/// and `limit` are in SI units of the quantity the message names. `Copy`: a trip is recorded
/// in the control cycle, which does not allocate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Trip {
    pub requirement: RequirementId,
    pub cycle: u64,
    pub time: f64,
    /// May be non-finite (a NaN encoder is what was measured); serialised as `null` then.
    #[serde(with = "finite_or_null")]
    pub measured: f64,
    #[serde(with = "finite_or_null")]
    pub limit: f64,
    pub message: InlineText,
}

/// JSON has no NaN: write non-finite values as `null` and read `null` back as NaN, so trips
/// round-trip through the recorder and the report.
pub mod finite_or_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        if value.is_finite() {
            serializer.serialize_f64(*value)
        } else {
            serializer.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NAN))
    }
}

impl Trip {
    pub fn summary(&self) -> TripSummary {
        TripSummary { requirement: self.requirement, cycle: self.cycle, time: self.time, measured: self.measured, limit: self.limit }
    }
}

impl std::fmt::Display for Trip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} tripped at cycle {} (t = {:.6} s): {} (measured {:.6e}, limit {:.6e})",
            self.requirement, self.cycle, self.time, self.message, self.measured, self.limit
        )
    }
}

/// The `Copy` part of a [`Trip`], carried in every [`crate::WatchdogStatus`] without cloning the
/// message.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TripSummary {
    pub requirement: RequirementId,
    pub cycle: u64,
    pub time: f64,
    #[serde(with = "finite_or_null")]
    pub measured: f64,
    #[serde(with = "finite_or_null")]
    pub limit: f64,
}

/// What one monitor concluded this cycle. The message is written (inline, never on the heap)
/// only on a violation.
#[derive(Debug, Clone, Copy, PartialEq)]
// The violation's message is inline on purpose: a boxed one would allocate in the cycle.
#[allow(clippy::large_enum_variant)]
pub enum Verdict {
    Nominal,
    /// Inside the limit but close to it (or over it for fewer than the configured cycles).
    Warning,
    Violation(Violation),
}

impl Verdict {
    pub fn violation(measured: f64, limit: f64, message: InlineText) -> Self {
        Verdict::Violation(Violation { measured, limit, message })
    }

    pub fn is_violation(&self) -> bool {
        matches!(self, Verdict::Violation(_))
    }

    /// Keep the more severe of two verdicts (the first violation wins).
    pub fn worst(self, other: Verdict) -> Verdict {
        match (&self, &other) {
            (Verdict::Violation(_), _) => self,
            (_, Verdict::Violation(_)) => other,
            (Verdict::Warning, _) | (_, Verdict::Warning) => Verdict::Warning,
            _ => Verdict::Nominal,
        }
    }

    /// Attach the requirement and cycle to a violation.
    pub fn into_trip(self, requirement: RequirementId, cycle: u64, time: f64) -> Option<Trip> {
        match self {
            Verdict::Violation(v) => Some(Trip { requirement, cycle, time, measured: v.measured, limit: v.limit, message: v.message }),
            _ => None,
        }
    }
}

/// The measured value, the limit it broke and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Violation {
    pub measured: f64,
    pub limit: f64,
    pub message: InlineText,
}

/// A hand-eye calibration refused (SR-CAL, checked when the calibration phase ends, outside the
/// control cycle): the measured value, its limit and why.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRefusal {
    pub measured: f64,
    pub limit: f64,
    pub message: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_trips_of_the_physical_bounds_permit_the_retract() {
        let permitting: Vec<RequirementId> = RequirementId::ALL.into_iter().filter(|r| r.permits_retract()).collect();
        for r in [RequirementId::Rcm, RequirementId::Depth, RequirementId::Blind, RequirementId::Consist, RequirementId::Cal] {
            assert!(permitting.contains(&r), "{r}");
        }
        for r in [RequirementId::Plaus, RequirementId::Track, RequirementId::Timing, RequirementId::Mode, RequirementId::Accel, RequirementId::Speed] {
            assert!(!permitting.contains(&r), "{r}");
        }
    }

    #[test]
    fn requirement_ids_serialise_as_spec_strings() {
        for r in RequirementId::ALL {
            let json = serde_json::to_string(&r).expect("serialises");
            assert_eq!(json, format!("\"{}\"", r.as_str()));
            assert_eq!(serde_json::from_str::<RequirementId>(&json).expect("parses"), r);
            assert_eq!(RequirementId::from_id(r.as_str()), Some(r));
        }
        assert_eq!(RequirementId::Rcm.as_str(), "SR-RCM");
        assert_eq!(RequirementId::Config.as_str(), "SR-CONFIG");
        let set: RequirementSet = [RequirementId::Rcm, RequirementId::Config].into_iter().collect();
        assert_eq!(serde_json::to_string(&set).expect("set"), format!("{}", 1 | (1 << 11)));
    }

    #[test]
    fn requirement_set_is_a_bitset() {
        let mut s = RequirementSet::EMPTY;
        assert!(s.is_empty());
        s.insert(RequirementId::Speed);
        s.insert(RequirementId::Mode);
        s.insert(RequirementId::Speed);
        assert_eq!(s.len(), 2);
        assert!(s.contains(RequirementId::Mode) && !s.contains(RequirementId::Rcm));
        assert_eq!(s.iter().collect::<Vec<_>>(), vec![RequirementId::Speed, RequirementId::Mode]);
    }
}
