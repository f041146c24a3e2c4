//! Property smoke of every file and text parser the fuzz targets in `fuzz/` cover: the NIfTI and
//! Cirrus volume readers, the volume sidecar, the MCAP recording reader, and the fault-spec,
//! scenario and campaign parsers. Each is fed the project's own valid inputs (which must read
//! back Ok), those inputs with random byte edits and truncations, and random bytes; a parser must
//! answer Ok or its typed error, never panic. The fuzz targets run the same entry points for
//! minutes (README, "Fuzzing"); this runs a few hundred cases of each on every build, from a
//! fixed seed so the suite is deterministic.

mod common;

use perception::io::{read_cirrus_img, read_nifti, sidecar_path, write_cirrus_img, write_nifti};
use perception::{Volume, VolumeMeta};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::{Config, RngSeed};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use subretinal::campaign::faults::{FaultCatalogue, FaultSpec, PHASE_NAMES};
use subretinal::campaign::plan::CampaignFile;
use subretinal::scenario::Scenario;

/// A directory of this test process for the files the readers take by path.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-parser-smoke-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch directory");
    dir.join(name)
}

/// One edit of a mutated input: replace, insert or delete the byte at a position.
#[derive(Debug, Clone)]
enum Edit {
    Replace(Index, u8),
    Insert(Index, u8),
    Delete(Index),
}

fn edit(byte: impl Strategy<Value = u8> + Clone) -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<Index>(), byte.clone()).prop_map(|(i, b)| Edit::Replace(i, b)),
        (any::<Index>(), byte).prop_map(|(i, b)| Edit::Insert(i, b)),
        any::<Index>().prop_map(Edit::Delete),
    ]
}

/// Up to eight edits and an optional truncation.
fn mutation(byte: impl Strategy<Value = u8> + Clone) -> impl Strategy<Value = (Vec<Edit>, Option<Index>)> {
    (prop::collection::vec(edit(byte), 1..8), prop::option::weighted(0.3, any::<Index>()))
}

fn mutate(valid: &[u8], (edits, cut): &(Vec<Edit>, Option<Index>)) -> Vec<u8> {
    let mut bytes = valid.to_vec();
    for e in edits {
        match e {
            Edit::Replace(i, b) if !bytes.is_empty() => {
                let at = i.index(bytes.len());
                bytes[at] = *b;
            }
            Edit::Insert(i, b) => {
                let at = i.index(bytes.len() + 1);
                bytes.insert(at, *b);
            }
            Edit::Delete(i) if !bytes.is_empty() => {
                let at = i.index(bytes.len());
                bytes.remove(at);
            }
            _ => {}
        }
    }
    if let Some(cut) = cut {
        let keep = cut.index(bytes.len() + 1);
        bytes.truncate(keep);
    }
    bytes
}

/// Bytes that keep a mutated TOML or spec text text-like: digits, signs, quotes, brackets,
/// separators, letters and a newline, plus any byte now and then.
fn text_byte() -> impl Strategy<Value = u8> + Clone {
    prop_oneof![
        8 => prop::sample::select(b"0123456789-+.eE_=,:@[]{}\"' \nabtsxyz#".to_vec()),
        1 => any::<u8>(),
    ]
}

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(0x5eed_f022), failure_persistence: None, ..Config::default() }
}

// --- volumes ---------------------------------------------------------------------------------

const DIMS: [usize; 3] = [8, 4, 16];
const VOXEL: [f64; 3] = [2.5e-5, 5e-5, 3.9e-6];

fn small_volume() -> Volume {
    let meta = VolumeMeta {
        distortion: None,
        scan_range: [DIMS[0] as f64 * VOXEL[0], DIMS[1] as f64 * VOXEL[1], DIMS[2] as f64 * VOXEL[2]],
        acquired_at: 0.5,
        acquisition_time: 0.1,
        ground_truth: None,
    };
    let mut volume = Volume::zeros(DIMS, VOXEL, meta);
    for (i, v) in volume.data.iter_mut().enumerate() {
        *v = (i * 37 % 251) as u8;
    }
    volume
}

/// A valid `.nii` (or `.nii.gz`) of [`small_volume`], its bytes and its sidecar's text.
fn valid_nifti(gz: bool) -> &'static (Vec<u8>, String) {
    static PLAIN: OnceLock<(Vec<u8>, String)> = OnceLock::new();
    static GZ: OnceLock<(Vec<u8>, String)> = OnceLock::new();
    let cell = if gz { &GZ } else { &PLAIN };
    cell.get_or_init(|| {
        let path = scratch(if gz { "valid.nii.gz" } else { "valid.nii" });
        write_nifti(&path, &small_volume()).expect("write the valid volume");
        let sidecar = std::fs::read_to_string(sidecar_path(&path)).expect("its sidecar");
        (std::fs::read(&path).expect("read it back"), sidecar)
    })
}

#[test]
fn valid_volume_files_read_back_exactly() {
    let volume = small_volume();
    for gz in [false, true] {
        let path = scratch(if gz { "exact.nii.gz" } else { "exact.nii" });
        std::fs::write(&path, &valid_nifti(gz).0).expect("write");
        std::fs::write(sidecar_path(&path), &valid_nifti(gz).1).expect("write sidecar");
        let read = read_nifti(&path).expect("the valid NIfTI reads");
        assert_eq!(read.dims, volume.dims);
        assert_eq!(read.data, volume.data);
        assert_eq!(read.meta, volume.meta);
    }
    let img = scratch("exact.img");
    write_cirrus_img(&img, &volume).expect("write .img");
    let read = read_cirrus_img(&img, DIMS, volume.meta.scan_range).expect("the valid .img reads");
    assert_eq!(read.data, volume.data);
}

proptest! {
    #![proptest_config(config(192))]

    /// A mutated `.nii` / `.nii.gz` (no sidecar): Ok with data matching its dimensions, or an
    /// error naming the file.
    #[test]
    fn mutated_nifti_reads_or_errs(gz in any::<bool>(), m in mutation(any::<u8>())) {
        let path = scratch(if gz { "mutated.nii.gz" } else { "mutated.nii" });
        std::fs::write(&path, mutate(&valid_nifti(gz).0, &m)).expect("write");
        match read_nifti(&path) {
            Ok(v) => prop_assert_eq!(v.data.len(), v.dims.iter().product::<usize>()),
            Err(e) => prop_assert!(e.to_string().contains("mutated.nii"), "{}", e),
        }
    }

    /// Random bytes as a `.nii`: always an error naming the file (a valid header by chance is
    /// out of reach of 400 random bytes).
    #[test]
    fn random_bytes_are_not_a_nifti(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let path = scratch("random.nii");
        std::fs::write(&path, &bytes).expect("write");
        let e = read_nifti(&path).expect_err("random bytes are no NIfTI volume");
        prop_assert!(e.to_string().contains("random.nii"), "{}", e);
    }

    /// A mutated sidecar beside a valid `.nii`: Ok or an error naming the sidecar.
    #[test]
    fn mutated_sidecar_reads_or_errs(m in mutation(text_byte())) {
        let path = scratch("side.nii");
        std::fs::write(&path, &valid_nifti(false).0).expect("write");
        std::fs::write(sidecar_path(&path), mutate(valid_nifti(false).1.as_bytes(), &m)).expect("write sidecar");
        if let Err(e) = read_nifti(&path) {
            prop_assert!(e.to_string().contains("side.json"), "{}", e);
        }
    }

    /// A `.img` of any length read with any dimensions (small ones, where the sizes can agree, and
    /// arbitrary ones, whose product may overflow) and scan range: Ok exactly when the size fits.
    #[test]
    fn cirrus_img_with_any_dims_reads_or_errs(
        len in 0usize..600,
        small in any::<bool>(),
        dims in prop::array::uniform3(any::<usize>()),
        range in prop::array::uniform3(prop_oneof![Just(2e-3), Just(0.0), Just(-1.0), Just(f64::NAN), Just(f64::INFINITY)]),
    ) {
        let dims = if small { dims.map(|d| d % 9) } else { dims };
        let path = scratch("any.img");
        std::fs::write(&path, vec![7u8; len]).expect("write");
        let fits = !dims.contains(&0) && dims.iter().try_fold(1usize, |p, &d| p.checked_mul(d)) == Some(len);
        let sane = range.iter().all(|r| r.is_finite() && *r > 0.0);
        match read_cirrus_img(&path, dims, range) {
            Ok(v) => prop_assert!(fits && sane && v.data.len() == len),
            Err(e) => prop_assert!(!(fits && sane) && e.to_string().contains("any.img"), "{}", e),
        }
    }
}

// --- recordings ------------------------------------------------------------------------------

/// A short real run's recording (a NaN command at 0.05 s trips SR-PLAUS and ends it early).
fn valid_recording() -> &'static Vec<u8> {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let path = scratch("valid.mcap");
        let config = common::builtin_config("nominal", 1, &["command.nan@t=0.05"]);
        let recorder = subretinal::cli::recording_glue::start(&path, &config, "name = \"nominal\"", true).expect("start the recorder");
        let outcome = subretinal::control_core::procedure::run_procedure(&config, &recorder, &mut |_| true, &mut |_| false).expect("run");
        let summary = outcome.summary.clone();
        drop(outcome);
        let (file, _) = subretinal::cli::recording_glue::finish(recorder, &summary).expect("finish the recording");
        std::fs::read(file).expect("read the recording")
    })
}

#[test]
fn valid_recording_reads_complete() {
    let path = scratch("complete.mcap");
    std::fs::write(&path, valid_recording()).expect("write");
    let contents = subretinal::recording::read_recording(&path).expect("the recording reads");
    assert!(contents.is_complete(), "a finished recording has its summary: {:?}", contents.truncated);
    assert!(contents.message_count("/safety/status") > 0);
    assert!(!subretinal::recording::replay_text(&contents).is_empty());
}

proptest! {
    #![proptest_config(config(96))]

    /// A recording cut anywhere: the complete chunks before the cut are recovered (or a typed
    /// error when the cut is inside the header); never the summary of a finished file.
    #[test]
    fn truncated_recording_reads_up_to_the_cut(cut in any::<Index>()) {
        let valid = valid_recording();
        let keep = cut.index(valid.len() - 1);
        let path = scratch("truncated.mcap");
        std::fs::write(&path, &valid[..keep]).expect("write");
        if let Ok(contents) = subretinal::recording::read_recording(&path) {
            prop_assert!(!contents.is_complete(), "a file cut at {} of {} bytes read as complete", keep, valid.len());
            let _ = subretinal::recording::replay_text(&contents);
        }
    }

    /// A mutated or truncated recording: contents (complete or recovered up to the damage) or a
    /// typed error; the replay text of whatever was read.
    #[test]
    fn mutated_recording_reads_or_errs(m in mutation(any::<u8>())) {
        let path = scratch("mutated.mcap");
        std::fs::write(&path, mutate(valid_recording(), &m)).expect("write");
        if let Ok(contents) = subretinal::recording::read_recording(&path) {
            let _ = subretinal::recording::replay_text(&contents);
        }
    }

    /// Random bytes, with and without the MCAP magic in front.
    #[test]
    fn random_bytes_are_not_a_recording(magic in any::<bool>(), bytes in prop::collection::vec(any::<u8>(), 0..2000)) {
        let mut file = if magic { b"\x89MCAP0\r\n".to_vec() } else { Vec::new() };
        file.extend_from_slice(&bytes);
        let path = scratch("random.mcap");
        std::fs::write(&path, &file).expect("write");
        if let Ok(contents) = subretinal::recording::read_recording(&path) {
            prop_assert!(!contents.is_complete());
        }
    }
}

// --- fault specs -----------------------------------------------------------------------------

fn catalogue() -> &'static FaultCatalogue {
    static CATALOGUE: OnceLock<FaultCatalogue> = OnceLock::new();
    CATALOGUE.get_or_init(FaultCatalogue::builtin)
}

/// Every catalogued fault in `--fault` syntax, with its default parameters, at its first phase.
fn valid_fault_specs() -> Vec<String> {
    catalogue()
        .fault
        .iter()
        .map(|def| {
            let params = def.params.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(",");
            let phase = def.phases.first().map(String::as_str).unwrap_or(PHASE_NAMES[0]);
            if params.is_empty() {
                format!("{}@phase={phase}+1.5", def.id)
            } else {
                format!("{}:{params}@phase={phase}+1.5", def.id)
            }
        })
        .collect()
}

#[test]
fn valid_fault_specs_parse_and_print_back() {
    let specs = valid_fault_specs();
    assert!(specs.len() >= 20, "the catalogue lists its faults");
    for text in specs.iter().map(String::as_str).chain(["motor.runaway:motor=0,speed_mm_s=3@t=2", "encoder.freeze@phase=insertion"]) {
        let spec = FaultSpec::parse(text, catalogue()).unwrap_or_else(|e| panic!("{text}: {e}"));
        assert_eq!(FaultSpec::parse(&spec.to_arg(), catalogue()).expect("its own text parses"), spec);
    }
}

proptest! {
    #![proptest_config(config(512))]

    /// A mutated valid spec: an error, or a spec whose own text parses back to it.
    #[test]
    fn mutated_fault_spec_parses_or_errs(which in any::<Index>(), m in mutation(text_byte())) {
        let specs = valid_fault_specs();
        let text = String::from_utf8_lossy(&mutate(which.get(&specs).as_bytes(), &m)).into_owned();
        if let Ok(spec) = FaultSpec::parse(&text, catalogue()) {
            prop_assert_eq!(FaultSpec::parse(&spec.to_arg(), catalogue()).expect("its own text parses"), spec);
        }
    }

    /// Arbitrary text in the spec's shape.
    #[test]
    fn random_fault_spec_parses_or_errs(text in "[a-z._]{0,24}(:[a-z_0-9=.,eE+-]{0,30})?(@(t=|phase=)[a-z_0-9.+eE-]{0,16})?") {
        let _ = FaultSpec::parse(&text, catalogue());
    }
}

// --- scenarios and campaigns -----------------------------------------------------------------

/// The `.toml` files of `specs/<dir>`, with their paths.
fn spec_files(dir: &str) -> &'static [(PathBuf, String)] {
    static SCENARIOS: OnceLock<Vec<(PathBuf, String)>> = OnceLock::new();
    static CAMPAIGNS: OnceLock<Vec<(PathBuf, String)>> = OnceLock::new();
    let cell = if dir == "scenarios" { &SCENARIOS } else { &CAMPAIGNS };
    cell.get_or_init(|| {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("specs").join(dir);
        let mut files: Vec<_> = std::fs::read_dir(&root)
            .expect("specs directory")
            .map(|e| e.expect("directory entry").path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .map(|p| {
                let text = std::fs::read_to_string(&p).expect("read a spec file");
                (p, text)
            })
            .collect();
        files.sort();
        assert!(!files.is_empty(), "specs/{dir} holds TOML files");
        files
    })
}

#[test]
fn project_scenarios_and_campaigns_parse() {
    for (path, text) in spec_files("scenarios") {
        Scenario::from_toml_str(path, text).unwrap_or_else(|e| panic!("{e}"));
    }
    for (path, text) in spec_files("campaigns") {
        let runs = CampaignFile::parse(path, text).and_then(|c| c.expand(path, catalogue())).unwrap_or_else(|e| panic!("{e:#}"));
        assert!(!runs.is_empty(), "{}: a campaign has runs", path.display());
    }
}

proptest! {
    #![proptest_config(config(256))]

    /// A mutated project scenario: a valid scenario or an error naming the file.
    #[test]
    fn mutated_scenario_parses_or_errs(which in any::<Index>(), m in mutation(text_byte())) {
        let (path, text) = which.get(spec_files("scenarios"));
        let text = String::from_utf8_lossy(&mutate(text.as_bytes(), &m)).into_owned();
        if let Err(e) = Scenario::from_toml_str(path, &text) {
            let name = path.file_name().expect("file name").to_string_lossy();
            prop_assert!(e.to_string().contains(&*name), "{}", e);
        }
    }

    /// A mutated project campaign: runs or an error naming the file.
    #[test]
    fn mutated_campaign_parses_or_errs(which in any::<Index>(), m in mutation(text_byte())) {
        let (path, text) = which.get(spec_files("campaigns"));
        let text = String::from_utf8_lossy(&mutate(text.as_bytes(), &m)).into_owned();
        if let Err(e) = CampaignFile::parse(path, &text).and_then(|c| c.expand(path, catalogue())) {
            let name = path.file_name().expect("file name").to_string_lossy();
            prop_assert!(format!("{e:#}").contains(&*name), "{:#}", e);
        }
    }
}

proptest! {
    #![proptest_config(config(32))]

    /// Any seed count, first seed and all-faults count: the runs or an error naming the field,
    /// never an allocation abort or a `capacity overflow` panic (which end the whole test binary).
    #[test]
    fn any_seed_count_expands_or_errs(count in any::<u64>(), first in any::<u64>(), all in prop::option::of(any::<u64>())) {
        let all = all.map(|n| format!("all_faults_seeds = {}\n", n as i64)).unwrap_or_default();
        let text = format!(
            "name = \"counts\"\ndescription = \"\"\n{all}[[case]]\nseed_count = {}\nfirst_seed = {}\n",
            count as i64, first as i64
        );
        let path = Path::new("counts.toml");
        if let Err(e) = CampaignFile::parse(path, &text).and_then(|c| c.expand(path, catalogue())) {
            prop_assert!(format!("{e:#}").contains("counts.toml"), "{:#}", e);
        }
    }
}

/// The recording reader's fuzz findings (a chunk record length read from damaged zstd data, a
/// record length of 2^64 − 1, a 4 GiB string length, a decompressor that never ended) read as
/// damaged recordings: an error, a truncated read or a lost summary section, at once and without a
/// huge allocation.
#[test]
fn the_recording_readers_fuzz_findings_read_as_damaged() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/recording_read");
    let mut files: Vec<_> = std::fs::read_dir(&dir).expect("fuzz/regressions/recording_read").map(|e| e.expect("entry").path()).collect();
    files.sort();
    assert!(files.len() >= 4, "{files:?}");
    for file in files {
        let started = std::time::Instant::now();
        match subretinal::recording::read_recording(&file) {
            // A damaged summary section leaves the data readable and the file not complete.
            Ok(contents) => assert!(!contents.is_complete(), "{}: read as undamaged", file.display()),
            Err(e) => println!("{}: {e}", file.display()),
        }
        assert!(started.elapsed() < std::time::Duration::from_secs(5), "{}: took {:?}", file.display(), started.elapsed());
    }
}
