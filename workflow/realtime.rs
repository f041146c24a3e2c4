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
        }
    }

    /// Sleep until the next deadline; returns the wake-up latency.
    pub fn wait(&mut self) -> Duration {
        let now = Instant::now();
        if now > self.next {
            // The previous cycle overran: count it and re-anchor, skipping lost periods.
            self.missed += 1;
            while self.next < now {
                self.next += self.period;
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
