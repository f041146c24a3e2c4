//! The campaign parser (`CampaignFile::parse`) and its expansion into runs (`expand`, which
//! parses triggers, phase offsets and fault parameters against the built-in catalogue) on
//! arbitrary text: an error naming the file and field or a list of runs, never a panic or an
//! unbounded allocation.
//!
//! With `SUBRETINAL_FUZZ_MAX_RUNS=N` in the environment, campaigns whose seed counts ask for
//! more than N runs are not expanded: `expand` allocates every run it is asked for (README,
//! "Fuzzing"), and this keeps the rest of the parser under the fuzzer until it bounds them.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;
use subretinal::campaign::plan::CampaignFile;
use subretinal::campaign::faults::FaultCatalogue;

/// The runs `campaign` asks for: every case's seeds, and one run per seed of every catalogued
/// fault and phase for `all_faults_seeds` (an upper bound: link faults are left out there).
fn requested_runs(campaign: &CampaignFile, catalogue: &FaultCatalogue) -> u128 {
    let per_seed: u128 = catalogue.fault.iter().map(|d| d.phases.len() as u128).sum();
    let all = campaign.all_faults_seeds.unwrap_or(0) as u128 * per_seed;
    all + campaign.case.iter().map(|c| c.seeds.len() as u128 + c.seed_count.unwrap_or(0) as u128).sum::<u128>()
}

fuzz_target!(|data: &[u8]| {
    static CATALOGUE: OnceLock<FaultCatalogue> = OnceLock::new();
    static MAX_RUNS: OnceLock<Option<u128>> = OnceLock::new();
    let catalogue = CATALOGUE.get_or_init(FaultCatalogue::builtin);
    let max_runs = *MAX_RUNS.get_or_init(|| std::env::var("SUBRETINAL_FUZZ_MAX_RUNS").ok().and_then(|n| n.parse().ok()));
    let Ok(text) = std::str::from_utf8(data) else { return };
    let path = Path::new("fuzz/campaign.toml");
    if let Ok(campaign) = CampaignFile::parse(path, text) {
        if max_runs.is_some_and(|max| requested_runs(&campaign, catalogue) > max) {
            return;
        }
        let _ = campaign.expand(path, catalogue);
    }
});
