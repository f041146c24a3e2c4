//! `run --realtime`: the same control core against the wall clock. The procedure runs on a
//! dedicated `control` thread (SCHED_FIFO where permitted) whose every cycle waits for its
//! deadline with the spin-then-sleep clock of `realtime`; the recorder stays on its own thread
//! behind a non-blocking bounded queue.

use crate::engine::{Engine, RecordSink};
use crate::procedure::{run_procedure_paced, RunConfig, RunSummary};
use anyhow::{Context, Result};

pub fn run_paced(
    config: &RunConfig,
    sink: &(dyn RecordSink + Sync),
    approver: &mut (dyn FnMut(&Engine) -> bool + Send),
    acknowledge: &mut (dyn FnMut(&Engine) -> bool + Send),
) -> Result<RunSummary> {
    std::thread::scope(|scope| {
        let handle = std::thread::Builder::new()
            .name("control".into())
            .spawn_scoped(scope, move || {
                let fifo = crate::realtime::try_sched_fifo(80);
                tracing::info!(target: "subretinal::workflow", sched_fifo = fifo, "real-time control thread started");
                let sink: &dyn RecordSink = sink;
                run_procedure_paced(config, sink, approver, acknowledge, true).map(|o| o.summary)
            })
            .context("spawning the control thread")?;
        let summary = handle.join().map_err(|_| anyhow::anyhow!("the control thread panicked"))??;
        Ok(summary)
    })
}
