//! `run --realtime`: the same control core against the wall clock. The procedure runs on a
//! dedicated `control` thread (SCHED_FIFO where permitted) whose every cycle waits for its
//! deadline ([`crate::control_core::orchestra::WallClock`]); the robot adapter, the OCT adapter, the operator
//! console and the logger are tokio tasks and perception a blocking-pool worker
//! ([`crate::control_core::orchestra`]); the recorder stays on its own thread behind a non-blocking bounded queue.

use crate::control_core::engine::{Engine, RecordSink};
use crate::control_core::procedure::{run_procedure_with, RunConfig, RunMode, RunSummary};
use anyhow::{Context, Result};

pub fn run_paced(
    config: &RunConfig,
    sink: &(dyn RecordSink + Sync),
    mode: RunMode,
    approver: &mut (dyn FnMut(&Engine) -> bool + Send),
    acknowledge: &mut (dyn FnMut(&Engine) -> bool + Send),
    network: Option<crate::control_core::orchestra::NetworkRobot>,
) -> Result<RunSummary> {
    std::thread::scope(|scope| {
        let handle = std::thread::Builder::new()
            .name("control".into())
            .spawn_scoped(scope, move || {
                let sink: &dyn RecordSink = sink;
                run_procedure_with(config, sink, approver, acknowledge, mode, network).map(|o| o.summary)
            })
            .context("spawning the control thread")?;
        let summary = handle.join().map_err(|_| anyhow::anyhow!("the control thread panicked"))??;
        Ok(summary)
    })
}
