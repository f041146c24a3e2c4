//! `subretinal bench …`: the benchmarks' command line (their figures are in BENCHMARKS.md).

use super::args::BenchCommand;
use crate::bail_input;
use anyhow::{Context, Result};

/// `subretinal bench …`.
pub fn bench_cli(command: BenchCommand, robot: &devices::RobotParams, limits: &safety::Limits) -> Result<()> {
    match command {
        BenchCommand::Rcm { steps, json } => {
            let t = crate::bench::bench_rcm_step(robot, limits, steps.max(1));
            if json {
                println!("{}", serde_json::to_string_pretty(&t)?);
            } else {
                println!(
                    "RCM step over {} steps: median {:.2} us, p99 {:.2} us, max {:.2} us, {:.2} Newton iterations on average",
                    t.steps, t.median_us, t.p99_us, t.max_us, t.mean_iterations
                );
            }
        }
        BenchCommand::Watchdog { ticks, json } => {
            let t = crate::bench::bench_watchdog_tick(robot, limits, ticks.max(1));
            if json {
                println!("{}", serde_json::to_string_pretty(&t)?);
            } else {
                println!("watchdog tick over {} ticks: median {:.2} us, p99 {:.2} us, max {:.2} us", t.steps, t.median_us, t.p99_us, t.max_us);
            }
        }
        BenchCommand::Engine { cycles, json } => {
            let rows = crate::bench::bench_engine_cycles(cycles.max(1)).context("bench engine")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                for r in rows {
                    println!(
                        "engine cycle, {:<12} over {} cycles: median {:.2} us, p99 {:.2} us, max {:.1} us, {} allocations",
                        r.mode, r.cycles, r.median_us, r.p99_us, r.max_us, r.allocations
                    );
                }
            }
        }
        BenchCommand::Link { seconds, rate, json } => {
            if !(seconds > 0.0 && seconds <= 3600.0) {
                bail_input!("--seconds {seconds}: must be in (0, 3600]");
            }
            let rate = rate.unwrap_or(limits.control.rate_hz);
            if !(10.0..=10_000.0).contains(&rate) {
                bail_input!("--rate {rate}: must be in [10, 10000] Hz");
            }
            let r = crate::cli::link_bench::bench_link(robot, seconds, rate)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "robot link on loopback, {} exchanges at {:.0} Hz over {:.0} s (SCHED_FIFO {}):",
                    r.exchanges,
                    r.rate_hz,
                    r.seconds,
                    if r.sched_fifo { "on" } else { "not permitted" }
                );
                println!("  round trip p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us", r.p50_us, r.p99_us, r.p999_us, r.max_us);
                println!("  late or lost {} (reports arriving after their deadline {}), loop overruns {}", r.late_or_lost, r.late_reports, r.missed_periods);
                println!(
                    "  bytes per cycle: {:.1} out, {:.1} back; server executed {} commands, {} holds",
                    r.request_bytes_per_cycle, r.report_bytes_per_cycle, r.server_commands_executed, r.server_holds
                );
            }
        }
        BenchCommand::Perception(a) => crate::cli::perception::bench_perception_cli(&a)?,
        BenchCommand::Deformed(a) => crate::cli::detector::bench_deformed_cli(&a)?,
        BenchCommand::Realtime { seconds, with_load, json } => {
            if !(seconds > 0.0 && seconds <= 3600.0) {
                bail_input!("--seconds {seconds}: must be in (0, 3600]");
            }
            let r = crate::bench::bench_realtime(robot, limits, seconds, with_load);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                let s = &r.stats;
                println!(
                    "control thread at {:.0} Hz for {:.0} s ({} cycles, SCHED_FIFO {}):",
                    1e6 / s.period_us,
                    r.seconds,
                    s.cycles,
                    if s.sched_fifo { "on" } else { "not permitted" }
                );
                println!("  wake-up latency p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us", s.p50_us, s.p99_us, s.p999_us, s.max_us);
                println!(
                    "  missed deadlines {}, allocations in the loop {}, records {} received / {} dropped",
                    s.missed_deadlines, s.allocations_in_loop, r.records_received, r.records_dropped
                );
                println!("  max d_rcm {:.2} um", r.max_d_rcm_um);
                if let Some(volumes) = r.load_volumes {
                    println!("  beside it: {volumes} OCT volumes rendered and localized (SCHED_BATCH on CPUs {:?})", r.layout.background_cpus);
                }
                println!("  {}", r.layout.describe());
            }
        }
    }
    Ok(())
}
