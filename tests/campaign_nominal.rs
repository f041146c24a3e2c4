//! No false alarms: nominal runs of the standard campaign complete with zero trips, within the
//! depth tolerance and the RCM bound, judged by the same referee as the campaign (hard bounds
//! from the recorded ground truth). The suite runs every fourth of its 200 nominal runs (50, each
//! scenario's seeds among them); `subretinal campaign` runs all of them (BENCHMARKS.md).

use std::path::Path;
use subretinal::campaign::faults::FaultCatalogue;
use subretinal::campaign::plan::{CampaignFile, STANDARD_CAMPAIGN};
use subretinal::cli::campaign::{execute, TwinTrajectories};
mod common;

#[test]
fn nominal_part_of_the_standard_campaign_never_trips() {
    let catalogue = FaultCatalogue::builtin();
    let campaign = CampaignFile::parse(Path::new("specs/campaigns/standard.toml"), STANDARD_CAMPAIGN).unwrap();
    let runs: Vec<_> = campaign.expand(Path::new("specs/campaigns/standard.toml"), &catalogue).unwrap().into_iter().filter(|r| r.fault.is_none()).collect();
    assert!(runs.len() >= 200, "the standard campaign has {} nominal runs", runs.len());
    let scenarios: std::collections::BTreeSet<_> = runs.iter().map(|r| r.case_id.clone()).collect();
    let runs: Vec<_> = runs.into_iter().step_by(4).collect();
    let sampled: std::collections::BTreeSet<_> = runs.iter().map(|r| r.case_id.clone()).collect();
    assert_eq!(sampled, scenarios, "every nominal case is sampled");
    let base = common::builtin_config("nominal", 1, &[]);
    let twins = TwinTrajectories::default();
    let jobs = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2).max(1);
    let failures: Vec<String> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..jobs)
            .map(|j| {
                let (runs, base, catalogue, twins) = (&runs, &base, &catalogue, &twins);
                s.spawn(move || {
                    let mut failed = Vec::new();
                    for run in runs.iter().skip(j).step_by(jobs) {
                        let (summary, judgement) = execute(run, base, catalogue, twins).expect("run executes");
                        if !judgement.pass || !summary.trips.is_empty() {
                            failed.push(format!(
                                "{} seed {}: {:?} trips {:?}",
                                run.case_id,
                                run.seed,
                                judgement.reason,
                                summary.trips.iter().map(|t| &t.requirement).collect::<Vec<_>>()
                            ));
                        }
                    }
                    failed
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("worker")).collect()
    });
    println!("{} nominal runs, {} with a trip or outside the bounds", runs.len(), failures.len());
    assert!(failures.is_empty(), "{failures:#?}");
}
