//! The real-time clock of the control thread (SPEC §4, §13): a dedicated thread that wakes every
//! period by sleeping until shortly before the deadline and spinning the rest (tokio's timers
//! are millisecond-grained), optionally under SCHED_FIFO, and measures its wake-up latency into a
//! preallocated histogram.

use hdrhistogram::Histogram;
use std::time::{Duration, Instant};

/// How close to the deadline the thread stops sleeping and starts spinning.
const SPIN_MARGIN: Duration = Duration::from_micros(150);

/// Wake-up statistics of a real-time loop.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoopStats {
    pub cycles: u64,
    pub period_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// Cycles whose body finished after the next deadline.
    pub missed_deadlines: u64,
    /// Whether SCHED_FIFO could be set (needs CAP_SYS_NICE).
    pub sched_fifo: bool,
    /// Heap allocations made on the control thread inside the loop.
    pub allocations_in_loop: u64,
}

/// Try to make the calling thread SCHED_FIFO at `priority`; false when not permitted.
pub fn try_sched_fifo(priority: i32) -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: priority };
        // SAFETY: plain syscall on the calling thread with a valid parameter struct.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        false
    }
}

/// Put the calling thread back on normal (SCHED_OTHER) scheduling.
pub fn set_normal_scheduling() {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: plain syscall on the calling thread with a valid parameter struct.
        let _ = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
    }
}

/// A periodic wake-up source with latency accounting. `wait` never allocates.
pub struct PeriodicClock {
    period: Duration,
    next: Instant,
    histogram: Histogram<u64>,
    cycles: u64,
    missed: u64,
    /// Periods whose deadline passed while the previous cycle was still running, at the last wait.
    last_skipped: u64,
}

impl PeriodicClock {
    pub fn new(period: Duration) -> Self {
        Self {
            period,
            next: Instant::now() + period,
            // 1 ns .. 1 s at 3 significant digits, allocated once here.
            histogram: Histogram::new_with_bounds(1, 1_000_000_000, 3).expect("static histogram bounds are valid"),
            cycles: 0,
            missed: 0,
            last_skipped: 0,
        }
    }

    /// Start counting periods from now (the first deadline one period ahead).
    pub fn restart(&mut self) {
        self.next = Instant::now() + self.period;
        self.last_skipped = 0;
    }

    /// Whole periods that went by without a cycle before the last wake-up (0 when on time): a
    /// stall of the calling thread, which the world it controls did not wait for.
    pub fn skipped_periods(&self) -> u64 {
        self.last_skipped
    }

    /// Sleep until the next deadline; returns the wake-up latency.
    pub fn wait(&mut self) -> Duration {
        let now = Instant::now();
        self.last_skipped = 0;
        if now > self.next {
            // The previous cycle overran: count it and re-anchor, skipping lost periods.
            self.missed += 1;
            while self.next < now {
                self.next += self.period;
                self.last_skipped += 1;
            }
        }
        if let Some(sleep) = self.next.checked_duration_since(now).and_then(|d| d.checked_sub(SPIN_MARGIN)) {
            std::thread::sleep(sleep);
        }
        while Instant::now() < self.next {
            std::hint::spin_loop();
        }
        let woke = Instant::now();
        let latency = woke - self.next;
        let _ = self.histogram.record((latency.as_nanos() as u64).max(1));
        self.cycles += 1;
        self.next += self.period;
        latency
    }

    pub fn stats(&self, sched_fifo: bool, allocations_in_loop: u64) -> LoopStats {
        let us = |ns: u64| ns as f64 / 1000.0;
        LoopStats {
            cycles: self.cycles,
            period_us: self.period.as_secs_f64() * 1e6,
            p50_us: us(self.histogram.value_at_quantile(0.5)),
            p99_us: us(self.histogram.value_at_quantile(0.99)),
            p999_us: us(self.histogram.value_at_quantile(0.999)),
            max_us: us(self.histogram.max()),
            missed_deadlines: self.missed,
            sched_fifo,
            allocations_in_loop,
        }
    }
}

/// Percentiles of one per-cycle quantity over a whole run (µs).
#[derive(Debug, Clone, Copy, serde::Serialize, PartialEq)]
pub struct Percentiles {
    pub samples: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
}

impl Percentiles {
    fn of(histogram: &Histogram<u64>) -> Self {
        let us = |ns: u64| ns as f64 / 1000.0;
        Self {
            samples: histogram.len(),
            p50_us: us(histogram.value_at_quantile(0.5)),
            p99_us: us(histogram.value_at_quantile(0.99)),
            p999_us: us(histogram.value_at_quantile(0.999)),
            max_us: us(histogram.max()),
        }
    }
}

/// A real-time run's timing over all its cycles: `summary.json`'s `realtime` section (and with
/// it the recording's summary message).
#[derive(Debug, Clone, serde::Serialize, PartialEq)]
pub struct RealtimeRunStats {
    /// Wake-up latency of the control thread past each deadline.
    pub wake_up: Percentiles,
    /// Cycles whose body ran past the next deadline, and periods lost to stalls.
    pub missed_deadlines: u64,
    pub lost_periods: u64,
    /// Age of the watchdog's heartbeat when the gate judged each command (control time; the
    /// gate holds past `safety.heartbeat_timeout`).
    pub heartbeat_age: Percentiles,
    /// Age of the robot state each cycle worked on (control time; SR-TIMING trips past
    /// `safety.state_deadline`).
    pub state_age: Percentiles,
    pub heartbeat_timeout_us: f64,
    pub state_deadline_us: f64,
    pub layout: crate::control_core::realtime_layout::LayoutReport,
}

/// Per-cycle ages of a real-time run, into histograms allocated before the loop (recording
/// never allocates).
pub struct RunMeter {
    heartbeat_age: Histogram<u64>,
    state_age: Histogram<u64>,
    lost_periods: u64,
    pub layout: crate::control_core::realtime_layout::LayoutReport,
}

impl RunMeter {
    pub fn new(layout: crate::control_core::realtime_layout::LayoutReport) -> Self {
        let histogram = || Histogram::new_with_bounds(1, 1_000_000_000, 3).expect("static histogram bounds are valid");
        Self { heartbeat_age: histogram(), state_age: histogram(), lost_periods: 0, layout }
    }

    /// One cycle's ages (s); a non-finite age (no heartbeat yet) is not counted.
    pub fn record(&mut self, heartbeat_age: f64, state_age: f64) {
        let ns = |s: f64| (s.max(0.0) * 1e9).round() as u64;
        if heartbeat_age.is_finite() {
            self.heartbeat_age.saturating_record(ns(heartbeat_age).max(1));
        }
        if state_age.is_finite() {
            self.state_age.saturating_record(ns(state_age).max(1));
        }
    }

    pub fn lost(&mut self, periods: u64) {
        self.lost_periods += periods;
    }

    pub fn stats(&self, clock: &LoopStats, limits: &safety::Limits) -> RealtimeRunStats {
        RealtimeRunStats {
            wake_up: Percentiles { samples: clock.cycles, p50_us: clock.p50_us, p99_us: clock.p99_us, p999_us: clock.p999_us, max_us: clock.max_us },
            missed_deadlines: clock.missed_deadlines,
            lost_periods: self.lost_periods,
            heartbeat_age: Percentiles::of(&self.heartbeat_age),
            state_age: Percentiles::of(&self.state_age),
            heartbeat_timeout_us: limits.safety.heartbeat_timeout * 1e6,
            state_deadline_us: limits.safety.state_deadline * 1e6,
            layout: self.layout.clone(),
        }
    }
}
