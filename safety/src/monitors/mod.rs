//! One monitor per requirement of SPEC §8. Each holds its own limits (copied out of the
//! watchdog's validated [`crate::Limits`]) and returns a [`crate::Verdict`]; the watchdog turns a
//! violation into a latched [`crate::Trip`].

pub mod cal;
pub mod config;
pub mod consist;
pub mod depth;
pub mod mode;
pub mod plaus;
pub mod rcm;
pub mod speed;
pub mod timing;
pub mod track;

pub use cal::{check_calibration, check_calibration_eye_motion, CalMonitor};
pub use config::{validate_against_robot, validate_scenario, ConfigViolation, ScenarioSafety};
pub use consist::ConsistMonitor;
pub use depth::{BlindMonitor, DepthEstimateRecord, DepthMonitor, DepthOutcome};
pub use mode::{check_mode_change, ModeMonitor, ModeRuleViolation};
pub use plaus::PlausMonitor;
pub use rcm::RcmMonitor;
pub use speed::{AccelMonitor, SpeedMonitor};
pub use timing::TimingMonitor;
pub use track::TrackMonitor;

/// Counts consecutive cycles over a limit: a trip needs `needed` in a row, so a single noisy
/// cycle never trips, while a sustained excess does within `needed` cycles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Persistence {
    count: u32,
    needed: u32,
}

impl Persistence {
    pub fn new(needed: u32) -> Self {
        Self { count: 0, needed: needed.max(1) }
    }

    /// Record this cycle; `true` once the excess has lasted `needed` cycles.
    pub fn update(&mut self, over: bool) -> bool {
        self.count = if over { self.count.saturating_add(1) } else { 0 };
        self.count >= self.needed
    }

    pub fn count(&self) -> u32 {
        self.count
    }

    pub fn reset(&mut self) {
        self.count = 0;
    }
}
