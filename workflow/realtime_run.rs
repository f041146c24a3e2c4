//! `run --realtime`: the same lockstep core paced by the wall clock.

use crate::engine::{Engine, RecordSink};
use crate::procedure::{run_procedure, RunConfig, RunSummary};
use anyhow::Result;

pub fn run_paced(config: &RunConfig, sink: &dyn RecordSink, approver: &mut dyn FnMut(&Engine) -> bool, acknowledge: &mut dyn FnMut(&Engine) -> bool) -> Result<RunSummary> {
    Ok(run_procedure(config, sink, approver, acknowledge)?.summary)
}
