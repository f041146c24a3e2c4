//! The OCT device boundary: acquisitions carry no ground truth, the simulated OCT renders the
//! scene the simulated world published for the requested scan, and the replay plays a folder of
//! NIfTI volumes (with or without scan sidecars) or a fed stream in order.

use devices::oct::{render, NeedleState, OctFault, OctScanner, RenderOptions, SCAN_RANGE_3MM};
use devices::oct_device::{scan_sidecar_path, scene_feed, SimulatedScene, MOUNTED_NEEDLE_ROLL};
use devices::{Acquisition, EyeModel, EyeParams, OctDevice, OctDeviceError, ReplayOct, ScanMetadata, ScanPattern, ScanRequest, SimulatedOct};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use perception::NeedleModel;
use std::path::PathBuf;

const DIMS: [usize; 3] = [64, 16, 128];

fn eye() -> EyeModel {
    EyeModel::new(EyeParams::builtin(), 1)
}

/// Frame O centred on the retina, the needle 150 µm above the target descending at 30°.
fn scene(eye: &EyeModel, sequence: u64, fault: OctFault) -> SimulatedScene {
    let scanner = OctScanner::centred_on_retina(eye, DIMS, SCAN_RANGE_3MM).expect("scanner");
    let axis = Vector3::new(30f64.to_radians().cos(), 0.0, -30f64.to_radians().sin());
    let tip = eye.target_on_ilm() + Vector3::new(0.0, 0.0, 150e-6);
    SimulatedScene {
        sequence,
        acquired_at: sequence as f64 * 0.1,
        tip_eye: tip,
        axis_eye: axis,
        bend: Default::default(),
        punctured: false,
        oct_in_eye: scanner.pose_wo,
        tip_w: tip,
        axis_w: axis,
        t_wo: scanner.pose_wo,
        depth: eye.depth_below_ilm(&tip),
        rpe_margin: eye.margin_to_rpe(&tip),
        fault,
    }
}

fn request(sequence: u64, pattern_in_o: Isometry3<f64>) -> ScanRequest {
    ScanRequest {
        sequence,
        pattern: ScanPattern { dims: DIMS, scan_range: SCAN_RANGE_3MM, pattern_in_o },
        started_at: sequence as f64 * 0.1 - 0.04,
        ended_at: sequence as f64 * 0.1,
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-oct-device-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

#[test]
fn an_acquisition_never_carries_ground_truth() {
    let eye = eye();
    let s = scene(&eye, 1, OctFault::None);
    let scanner = OctScanner::new(DIMS, SCAN_RANGE_3MM, s.oct_in_eye).expect("scanner");
    let needle = NeedleModel::builtin("30g").expect("30G");
    let state = NeedleState::new(s.tip_eye, s.axis_eye, MOUNTED_NEEDLE_ROLL);
    let volume = render(&eye, &needle, Some(&state), &scanner, &RenderOptions::default(), 3).expect("render");
    assert!(volume.meta.ground_truth.is_some(), "the renderer writes the truth into the volume");
    let scan = ScanMetadata { sequence: 1, started_at: 0.0, ended_at: 0.1, scan_range: SCAN_RANGE_3MM, pattern_in_o: Isometry3::identity(), distortion: None };
    let (acquisition, truth) = Acquisition::new(volume.clone(), scan);
    assert!(acquisition.volume().meta.ground_truth.is_none());
    assert_eq!(truth, volume.meta.ground_truth);
    assert_eq!(acquisition.volume().data, volume.data);
}

#[test]
fn the_simulated_oct_renders_the_published_scene_of_the_requested_scan() {
    let eye = eye();
    let (feed, scenes) = scene_feed(4);
    let needle = NeedleModel::builtin("30g").expect("30G");
    let mut oct = SimulatedOct::new(eye.clone(), needle.clone(), 7, scenes);
    // Nothing published: the scan is refused, not invented.
    assert!(matches!(oct.acquire(&request(1, Isometry3::identity())), Err(OctDeviceError::NoScene { sequence: 1 })));
    // A scene of a dropped frame (2) is skipped for the requested one (3).
    assert!(feed.publish(scene(&eye, 2, OctFault::Blank)));
    assert!(feed.publish(scene(&eye, 3, OctFault::None)));
    let turned = Isometry3::from_parts(Translation3::new(1e-4, -2e-4, 0.0), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.1));
    let acquisition = oct.acquire(&request(3, turned)).expect("scan 3");
    assert_eq!(acquisition.scan.sequence, 3);
    assert_eq!(acquisition.scan.pattern_in_o, turned);
    assert!((acquisition.scan.ended_at - 0.3).abs() < 1e-12 && (acquisition.scan.started_at - 0.26).abs() < 1e-12);
    assert!(acquisition.volume().meta.ground_truth.is_none());
    // The same voxels as a direct render of that scene in the pattern frame, seeded the same way.
    let s = scene(&eye, 3, OctFault::None);
    let scanner = OctScanner::new(DIMS, SCAN_RANGE_3MM, s.oct_in_eye * turned).expect("scanner");
    let options = RenderOptions { acquired_at: s.acquired_at, ..RenderOptions::default() };
    let state = NeedleState::new(s.tip_eye, s.axis_eye, MOUNTED_NEEDLE_ROLL);
    let direct = render(&eye, &needle, Some(&state), &scanner, &options, 7 ^ 3u64.wrapping_mul(0x9E37_79B9_7F4A_7C15)).expect("render");
    assert_eq!(acquisition.volume().data, direct.data);
    // The scene's fault is the OCT's: a blank scan renders blank.
    assert!(feed.publish(scene(&eye, 4, OctFault::Blank)));
    let blank = oct.acquire(&request(4, Isometry3::identity())).expect("scan 4");
    assert!(blank.volume().data.iter().all(|&v| v <= 2), "a blank scan");
}

#[test]
fn a_replay_plays_a_folder_of_volumes_in_name_order_with_their_scan_sidecars() {
    let eye = eye();
    let dir = temp_dir("folder");
    let (feed, scenes) = scene_feed(4);
    let mut oct = SimulatedOct::new(eye.clone(), NeedleModel::builtin("30g").expect("30G"), 1, scenes);
    let mut made = Vec::new();
    for seq in 1..=3 {
        assert!(feed.publish(scene(&eye, seq, OctFault::None)));
        let acquisition = oct.acquire(&request(seq, Isometry3::identity())).expect("scan");
        let file = dir.join(format!("scan_{seq:02}.nii{}", if seq == 2 { ".gz" } else { "" }));
        perception::io::write_nifti(&file, acquisition.volume()).expect("write");
        if seq != 1 {
            let mut scan = acquisition.scan;
            scan.sequence = 10 + seq;
            std::fs::write(scan_sidecar_path(&file), serde_json::to_string(&scan).expect("json")).expect("write scan sidecar");
        }
        made.push(acquisition);
    }
    std::fs::write(dir.join("notes.txt"), "not a volume").expect("write");
    let mut replay = ReplayOct::from_folder(&dir).expect("replay");
    for (k, made) in made.iter().enumerate() {
        let played = replay.acquire(&request(99, Isometry3::identity())).expect("played");
        assert_eq!(played.volume().data, made.volume().data, "volume {k} in name order");
        // Without a scan sidecar the place in the replay numbers the scan; with one, the sidecar.
        let expected_seq = if k == 0 { 1 } else { 11 + k as u64 };
        assert_eq!(played.scan.sequence, expected_seq);
        assert!((played.scan.ended_at - made.volume().meta.acquired_at).abs() < 1e-9);
    }
    assert!(matches!(replay.acquire(&request(4, Isometry3::identity())), Err(OctDeviceError::Exhausted { played: 3 })));
    // A damaged scan sidecar is refused with its file named.
    std::fs::write(scan_sidecar_path(&dir.join("scan_01.nii")), "{ not json").expect("write");
    let mut replay = ReplayOct::from_folder(&dir).expect("replay");
    let error = replay.acquire(&request(1, Isometry3::identity())).expect_err("damaged sidecar").to_string();
    assert!(error.contains("scan_01.scan.json"), "{error}");
    let empty = temp_dir("empty");
    assert!(ReplayOct::from_folder(&empty).is_err());
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&empty);
}

#[test]
fn a_fed_replay_plays_what_it_is_handed_and_refuses_an_empty_request() {
    let (feed, mut replay) = ReplayOct::fed(1);
    assert!(matches!(replay.acquire(&request(1, Isometry3::identity())), Err(OctDeviceError::Exhausted { played: 0 })));
    let meta = perception::VolumeMeta { distortion: None, scan_range: SCAN_RANGE_3MM, acquired_at: 0.5, acquisition_time: 0.04, ground_truth: None };
    let volume = perception::Volume::zeros(DIMS, [3e-3 / 64.0, 3e-3 / 16.0, 2e-3 / 128.0], meta);
    let scan = ScanMetadata { sequence: 5, started_at: 0.46, ended_at: 0.5, scan_range: SCAN_RANGE_3MM, pattern_in_o: Isometry3::identity(), distortion: None };
    feed.send(Acquisition::new(volume, scan).0).expect("feed");
    assert_eq!(replay.acquire(&request(5, Isometry3::identity())).expect("played").scan, scan);
}
