//! `subretinal bench link`: the robot link on loopback — a robot server on its own thread, the
//! client adapter on a periodic wall-clock loop at the control rate, one exchange (a command and
//! an advance out, a state report back) per cycle. Reports the round trip p50/p99/p99.9/max, the
//! exchanges that came late (no report within 0.9 of a period, as `run --robot-link --realtime`
//! counts them) or not at all, and the bytes per cycle.

use crate::control_core::realtime::{try_sched_fifo, PeriodicClock};
use anyhow::{Context, Result};
use devices::link::{ClientOptions, LinkClient, LinkKey, RobotServer, ServerOptions, SessionMode};
use devices::{MotionMode, MotorCommand, Robot, RobotParams};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Serialize)]
pub struct LinkBench {
    pub seconds: f64,
    pub rate_hz: f64,
    pub exchanges: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// Exchanges without a report within 0.9 of a period (their reports, if any, arrive late and
    /// are dropped as stale by the next exchange).
    pub late_or_lost: u64,
    /// Reports that did arrive, after their exchange had given up.
    pub late_reports: u64,
    /// Periods the loop itself overran (the pacing, not the link).
    pub missed_periods: u64,
    pub request_bytes_per_cycle: f64,
    pub report_bytes_per_cycle: f64,
    pub sched_fifo: bool,
    pub server_commands_executed: u64,
    pub server_holds: usize,
}

/// Run the benchmark for `seconds` at `rate_hz`.
pub fn bench_link(robot: &RobotParams, seconds: f64, rate_hz: f64) -> Result<LinkBench> {
    let key = LinkKey::from_bytes(&rand::random::<[u8; 32]>()).map_err(anyhow::Error::msg)?;
    let options = ServerOptions { params: robot.clone(), send_truth: true };
    let mut server = RobotServer::bind("127.0.0.1:0".parse().expect("literal"), key.clone(), options, None).context("binding the loopback server")?;
    let addr = server.local_addr()?;
    let stop = Arc::new(AtomicBool::new(false));
    let server_stop = stop.clone();
    let server_thread = std::thread::Builder::new()
        .name("robot-server".into())
        .spawn(move || {
            let _ = try_sched_fifo(70);
            let result = server.run(&server_stop, None);
            (server, result)
        })
        .context("spawning the server thread")?;
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let deadline = period.mul_f64(0.9);
    let client_options = ClientOptions {
        mode: SessionMode::WallClock,
        reset_simulator: Some(1),
        reply_timeout: deadline,
        lost_after_exchanges: robot.link.lost_after_exchanges,
        degraded_timeout: deadline,
        handshake_timeout: Duration::from_secs(2),
    };
    let mut client = LinkClient::connect(addr, &key, client_options).context("opening the session")?;
    let sched_fifo = try_sched_fifo(80);
    let mut histogram = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).expect("static bounds");
    let home = robot.home_motors();
    let cycles = (seconds * rate_hz).round() as u64;
    let mut clock = PeriodicClock::new(period);
    let mut late_or_lost = 0;
    for k in 0..cycles {
        clock.wait();
        let command = MotorCommand { seq: k + 1, time: k as f64 / rate_hz, setpoint: home, mode: MotionMode::Hold };
        let _ = devices::robot::poll_ready(client.send_command(&command));
        client.queue_advance(1.0 / rate_hz);
        let sent = Instant::now();
        match client.exchange() {
            Ok(_) => {
                let _ = histogram.record((sent.elapsed().as_nanos() as u64).max(1));
            }
            Err(_) => late_or_lost += 1,
        }
    }
    let stats = client.stats();
    drop(client);
    stop.store(true, Ordering::Relaxed);
    let (server, result) = server_thread.join().map_err(|_| anyhow::anyhow!("the server thread panicked"))?;
    result.context("the server's socket")?;
    let us = |ns: u64| ns as f64 / 1000.0;
    let n = cycles.max(1) as f64;
    Ok(LinkBench {
        seconds,
        rate_hz,
        exchanges: stats.exchanges,
        p50_us: us(histogram.value_at_quantile(0.5)),
        p99_us: us(histogram.value_at_quantile(0.99)),
        p999_us: us(histogram.value_at_quantile(0.999)),
        max_us: us(histogram.max()),
        late_or_lost,
        late_reports: stats.replies_late,
        missed_periods: clock.stats(sched_fifo, 0).missed_deadlines,
        // The handshake's hello is in bytes_sent; it is one datagram in a minute of them.
        request_bytes_per_cycle: stats.bytes_sent as f64 / n,
        report_bytes_per_cycle: stats.bytes_received as f64 / n,
        sched_fifo,
        server_commands_executed: server.stats.commands_executed,
        server_holds: server.stats.holds.len(),
    })
}
