//! Campaign triggers whose offset is drawn per run: `phase=insertion+U(0.1,4)` fires the fault a
//! uniformly drawn 0.1–4 s into the insertion, so a campaign exercises each fault across its
//! phase instead of at one instant. The draw is seeded by the case and the run's seed, so a
//! campaign is the same every time it runs (and in every shard).

use crate::campaign::faults::{Trigger, PHASE_NAMES};
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};

/// Longest offset a trigger may name (s): no phase lasts longer than its timeout.
pub const MAX_OFFSET_S: f64 = 600.0;

/// A trigger offset: fixed, or drawn uniformly from `[min, max)` per run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TriggerOffset {
    Fixed(f64),
    Uniform { min: f64, max: f64 },
}

impl TriggerOffset {
    /// `SECONDS` or `U(MIN,MAX)`, each in [0, MAX_OFFSET_S] s and MIN < MAX.
    pub fn parse(text: &str) -> Result<Self, String> {
        let text = text.trim();
        let number = |s: &str| -> Result<f64, String> {
            let v: f64 = s.trim().parse().map_err(|_| format!("`{s}` is not a number of seconds"))?;
            if v.is_finite() && (0.0..=MAX_OFFSET_S).contains(&v) {
                Ok(v)
            } else {
                Err(format!("offset {v} s outside [0, {MAX_OFFSET_S}] s"))
            }
        };
        if let Some(inner) = text.strip_prefix("U(").and_then(|s| s.strip_suffix(')')) {
            let (a, b) = inner.split_once(',').ok_or_else(|| format!("`{text}`: expected U(MIN,MAX)"))?;
            let (min, max) = (number(a)?, number(b)?);
            if !(min < max) {
                return Err(format!("`{text}`: MIN must be below MAX"));
            }
            return Ok(Self::Uniform { min, max });
        }
        number(text).map(Self::Fixed)
    }

    /// The offset for one run: the fixed value, or a draw seeded by `key` and `seed`.
    pub fn draw(&self, key: &str, seed: u64) -> f64 {
        match *self {
            Self::Fixed(v) => v,
            Self::Uniform { min, max } => {
                let mut hasher = Sha256::new();
                hasher.update(key.as_bytes());
                hasher.update(seed.to_le_bytes());
                let digest = hasher.finalize();
                let mut bytes = [0u8; 32];
                bytes.copy_from_slice(&digest);
                let mut rng = rand_chacha::ChaCha8Rng::from_seed(bytes);
                // Millisecond resolution: the offset prints and re-parses exactly.
                (rng.gen_range(min..max) * 1e3).round() / 1e3
            }
        }
    }
}

/// A trigger as a campaign case writes it: `t=OFFSET` or `phase=NAME+OFFSET`.
#[derive(Debug, Clone, PartialEq)]
pub enum TriggerTemplate {
    Time(TriggerOffset),
    Phase { phase: String, offset: TriggerOffset },
}

impl TriggerTemplate {
    pub fn parse(text: &str) -> Result<Self, String> {
        if let Some(t) = text.strip_prefix("t=") {
            return TriggerOffset::parse(t).map(Self::Time);
        }
        let Some(rest) = text.strip_prefix("phase=") else {
            return Err(format!("trigger `{text}`: expected t=OFFSET or phase=NAME+OFFSET (OFFSET: seconds or U(MIN,MAX))"));
        };
        let (phase, offset) = match rest.split_once('+') {
            Some((name, offset)) => (name, TriggerOffset::parse(offset).map_err(|e| format!("trigger `{text}`: {e}"))?),
            None => (rest, TriggerOffset::Fixed(0.0)),
        };
        if !PHASE_NAMES.contains(&phase) {
            return Err(format!("trigger `{text}`: unknown phase `{phase}` (one of {})", PHASE_NAMES.join(", ")));
        }
        Ok(Self::Phase { phase: phase.to_string(), offset })
    }

    /// The concrete trigger of one run.
    pub fn instantiate(&self, key: &str, seed: u64) -> Trigger {
        match self {
            Self::Time(offset) => Trigger::Time { t: offset.draw(key, seed) },
            Self::Phase { phase, offset } => Trigger::Phase { phase: phase.clone(), after: offset.draw(key, seed) },
        }
    }

    /// The phase it names, for case ids.
    pub fn label(&self) -> String {
        match self {
            Self::Time(TriggerOffset::Fixed(t)) => format!("t{t}"),
            Self::Time(TriggerOffset::Uniform { min, max }) => format!("t{min}-{max}"),
            Self::Phase { phase, .. } => phase.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn parses_fixed_and_uniform_offsets_and_refuses_the_rest() {
        assert_eq!(TriggerOffset::parse("3.5"), Ok(TriggerOffset::Fixed(3.5)));
        assert_eq!(TriggerOffset::parse("U(0.1, 4)"), Ok(TriggerOffset::Uniform { min: 0.1, max: 4.0 }));
        for bad in ["-1", "nan", "+inf", "U(4,0.1)", "U(1,1)", "U(0.1)", "U(0,700)", "x"] {
            assert!(TriggerOffset::parse(bad).is_err(), "{bad} accepted");
        }
        assert!(TriggerTemplate::parse("phase=insertoin+U(0.1,4)").is_err());
        assert!(TriggerTemplate::parse("insertion+1").is_err());
        assert_eq!(TriggerTemplate::parse("phase=hold+U(0.1,1)").map(|t| t.label()), Ok("hold".to_string()),);
    }

    proptest! {
        /// Every draw lies in its range, is the same for the same case and seed, and the draws
        /// of many seeds spread over the range.
        #[test]
        fn draws_are_seeded_and_in_range(min in 0.0f64..100.0, width in 0.01f64..50.0, seed in 0u64..1_000_000) {
            let max = min + width;
            let offset = TriggerOffset::Uniform { min, max };
            let v = offset.draw("motor.stall@rcm", seed);
            prop_assert!(v >= min - 5e-4 && v <= max + 5e-4);
            prop_assert_eq!(v, offset.draw("motor.stall@rcm", seed));
        }
    }

    #[test]
    fn draws_cover_the_range() {
        let offset = TriggerOffset::Uniform { min: 0.0, max: 10.0 };
        let draws: Vec<f64> = (0..200).map(|s| offset.draw("case", s)).collect();
        let below = draws.iter().filter(|&&v| v < 5.0).count();
        assert!((70..=130).contains(&below), "{below} of 200 draws below the middle");
        assert!(draws.iter().any(|&v| v < 1.0) && draws.iter().any(|&v| v > 9.0));
        assert_ne!(offset.draw("case-a", 1), offset.draw("case-b", 1));
    }
}
