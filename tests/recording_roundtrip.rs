//! Recorder → MCAP file → reader (SPEC §10): every channel present with the right counts,
//! monotonic log times, the final depth consistent, drops counted, files valid after an abort
//! and readable up to the damage after truncation, and schemas that are valid JSON.

use nalgebra::Vector3;
use perception::{EstimatorKind, PerceptionResult, Rejection};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;
use subretinal::estimator::AcquisitionPictures;
use subretinal::oct_images::{oct_images, Overlay};
use subretinal::recording::events::{CycleRecord, FaultRecord, PointCloudRecord, RecordEvent, RunMetadata, SceneRecord, TransitionRecord, TripRecord};
use subretinal::recording::{base64_decode, check_monotonic_log_times, read_recording, replay_text, schemas, topics, FinishedBy, Recorder, RecorderOptions};

fn temp_path(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-recording-tests-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

fn metadata() -> RunMetadata {
    RunMetadata {
        scenario_name: "nominal".into(),
        scenario_toml: "name = \"nominal\"\n".into(),
        limits_toml: "[speed]\ntip_outside = 0.005\n".into(),
        robot_toml: "[mount]\n".into(),
        seed: 7,
        commit: "abc1234".into(),
        perception: "surrogate".into(),
    }
}

fn scene() -> SceneRecord {
    let mut patch = Vec::new();
    for r in 0..10 {
        for c in 0..10 {
            patch.push([r as f32 * 1e-4, c as f32 * 1e-4, -0.011]);
        }
    }
    SceneRecord {
        globe_radius: 0.012,
        ilm_radius: 0.011,
        target: [0.0, 0.0, -0.0112],
        trocar: [0.0, 0.008, 0.008],
        retina_patch: patch,
        needle_diameter: 0.31e-3,
        needle_length: 0.03,
        rcm_tolerance: 1e-3,
        target_depth: 200e-6,
    }
}

fn cycle(i: u64) -> CycleRecord {
    let t = i as f64 * 1e-3;
    let phase = match i {
        0..=999 => "approach",
        1000..=1999 => "register",
        _ => "insert",
    };
    CycleRecord {
        cycle: i,
        t,
        phase,
        mode: "rcm",
        encoders: [0.001, 0.002, 0.003, 0.004, 1e-6 * i as f64],
        setpoint: [0.001, 0.002, 0.003, 0.004, 1e-6 * (i + 1) as f64],
        tip_w: [0.0, 0.0, -0.010 - 1e-7 * i as f64],
        base_w: [0.0, 0.01, 0.01],
        axis_w: [0.0, -0.6, -0.8],
        d_rcm: 1e-6 * (i % 17) as f64,
        lambda: 0.4,
        tip_speed: 1e-4,
        angular_speed: 0.01,
        slider_speed: 1e-4,
        predicted_depth: if i < 2000 { f64::NAN } else { 1e-7 * (i - 2000) as f64 },
        depth_margin: f64::NAN,
        true_depth: 1e-7 * i as f64 - 1e-4,
        true_rpe_margin: 1e-4,
        true_tip_w: [0.0, 0.0, -0.011],
        true_tip_room: [0.0, 0.0, -0.011],
        true_d_rcm: 1e-6,
        gate_held: i.is_multiple_of(100),
        tripped: i >= 2500,
    }
}

fn estimate(t: f64, seq: u64, depth: Option<f64>) -> RecordEvent {
    let result = match depth {
        Some(d) => PerceptionResult {
            volume_seq: seq,
            acquired_at: t - 0.1,
            produced_at: t,
            tip: Some(Vector3::new(1e-3, 1.5e-3, 0.8e-3)),
            axis: Some(Vector3::new(0.0, -0.6, 0.8)),
            roll: None,
            depth: Some(d),
            rpe_margin: Some(250e-6 - d),
            ilm_z_at_tip: Some(0.7e-3),
            confidence: 0.9,
            rejected: None,
            source: EstimatorKind::Image,
            retina_motion: None,
        },
        None => PerceptionResult::rejected(seq, t - 0.1, t, Rejection::TooNoisy, EstimatorKind::Image),
    };
    RecordEvent::Perception { t, result, tip_w: depth.map(|_| [0.0, 0.0, -0.0111]) }
}

struct Script {
    events: Vec<RecordEvent>,
    cycles: u64,
    estimates: u64,
    final_depth: f64,
    cloud_points: usize,
}

/// A synthetic run in time order: 3000 cycles, 3 transitions, a fault, a trip, the RCM
/// registration, estimates every 0.25 s (one rejected), point clouds and the summary.
fn script() -> Script {
    let mut events = Vec::new();
    let cycles = 3000u64;
    let mut estimates = 0;
    let mut final_depth = f64::NAN;
    let mut seq = 0;
    let meta = perception::VolumeMeta { distortion: None, scan_range: [3e-3, 3e-3, 2e-3], acquired_at: 0.0, acquisition_time: 0.1, ground_truth: None };
    let inputs = subretinal::estimator::AcquisitionInputs {
        scan: devices::ScanMetadata {
            sequence: 1,
            started_at: 0.1,
            ended_at: 0.2,
            scan_range: [3e-3, 3e-3, 2e-3],
            pattern_in_o: nalgebra::Isometry3::identity(),
            distortion: None,
        },
        knowledge: subretinal::estimator::WorkflowKnowledge { t_wo: nalgebra::Isometry3::identity(), predicted_tip_o: None, encoder: None },
        faults: devices::PerceptionFaults::default(),
        produced_at: 0.249,
    };
    let volume = perception::Volume::zeros([16, 4, 32], [3e-3 / 16.0, 3e-3 / 4.0, 2e-3 / 32.0], meta);
    let cloud: Vec<[f32; 3]> = (0..64).map(|k| [k as f32 * 1e-5, 0.5e-3, -0.0105 - k as f32 * 1e-6]).collect();
    for i in 0..cycles {
        let t = i as f64 * 1e-3;
        match i {
            0 => events.push(RecordEvent::Transition(TransitionRecord { t, from: "idle".into(), to: "approach".into(), reason: "start".into() })),
            1000 => events.push(RecordEvent::Transition(TransitionRecord { t, from: "approach".into(), to: "register".into(), reason: "at trocar".into() })),
            1500 => events.push(RecordEvent::RcmRegistered { t, point_w: [0.0, 0.008, 0.008] }),
            2000 => events.push(RecordEvent::Transition(TransitionRecord { t, from: "register".into(), to: "insert".into(), reason: "RCM registered".into() })),
            2200 => events.push(RecordEvent::Fault(FaultRecord { t, id: "oct-noise".into(), params: "sigma = 30".into() })),
            2500 => events.push(RecordEvent::Trip(TripRecord {
                t,
                cycle: i,
                requirement: safety::RequirementId::Depth,
                measured: 260e-6,
                limit: 250e-6,
                message: "predicted depth beyond the bound".into(),
            })),
            _ => {}
        }
        events.push(RecordEvent::Cycle(cycle(i)));
        if i % 250 == 249 {
            seq += 1;
            estimates += 1;
            let pictures = AcquisitionPictures {
                volume_seq: seq,
                inputs,
                images: oct_images(&volume, &Overlay::default()).expect("pictures").into(),
                volume: (seq == 1).then(|| volume.clone()),
            };
            events.push(RecordEvent::Oct { t, pictures: Box::new(pictures) });
            if seq == 3 {
                events.push(estimate(t, seq, None));
            } else {
                let d = 1e-6 * seq as f64 * 10.0;
                final_depth = d;
                events.push(estimate(t, seq, Some(d)));
            }
        }
        if i % 600 == 599 {
            events.push(RecordEvent::PointCloud(PointCloudRecord { t, name: "needle".into(), points: cloud.clone() }));
            events.push(RecordEvent::PointCloud(PointCloudRecord { t, name: "retina".into(), points: cloud.clone() }));
        }
    }
    let summary = serde_json::json!({ "outcome": "tripped", "seed": 7, "final_depth_m": final_depth, "cycles": cycles });
    events.push(RecordEvent::Summary { json: summary.to_string() });
    Script { events, cycles, estimates, final_depth, cloud_points: cloud.len() }
}

fn record_all(path: &Path, capacity: usize) -> (Script, subretinal::recording::RecordingStats, u64) {
    let s = script();
    let (handle, _join) = Recorder::start(path, metadata(), scene(), capacity).expect("start recorder");
    for e in &s.events {
        handle.record(e.clone());
    }
    let dropped = handle.dropped();
    let stats = handle.finish().expect("finish");
    (s, stats, dropped)
}

#[test]
fn recording_roundtrip_every_channel_counts_and_final_depth() {
    let path = temp_path("roundtrip.mcap");
    let (s, stats, dropped) = record_all(&path, 100_000);
    assert_eq!(dropped, 0);
    assert_eq!(stats.dropped, 0);
    assert_eq!(stats.finished_by, FinishedBy::Finish);
    assert_eq!(stats.events, s.events.len() as u64);

    let c = read_recording(&path).expect("read");
    assert!(c.is_complete(), "{:?}", c.truncated);
    for (topic, schema) in topics::ALL {
        let info = c.channels.get(topic).unwrap_or_else(|| panic!("channel {topic} missing"));
        assert_eq!(info.schema_name, schema);
        assert_eq!(info.schema_encoding, "jsonschema");
        assert_eq!(info.message_encoding, "json");
        assert!(info.message_count > 0, "{topic} has no messages");
    }
    // Counts: the reader's, the writer's and the summary section's agree.
    let read_counts: BTreeMap<String, u64> = c.channels.values().map(|i| (i.topic.clone(), i.message_count)).collect();
    assert_eq!(read_counts, stats.messages);
    let summary_stats = c.summary_stats.as_ref().expect("summary section");
    assert_eq!(summary_stats.channel_message_counts, stats.messages);
    assert_eq!(summary_stats.message_count, stats.total_messages);
    assert_eq!(c.message_count(topics::ROBOT_STATE), s.cycles);
    assert_eq!(c.message_count(topics::SAFETY_STATUS), s.cycles);
    assert_eq!(c.message_count(topics::TIP_POSE), s.cycles);
    assert_eq!(c.message_count(topics::TRANSITIONS), 3);
    assert_eq!(c.message_count(topics::OCT_BSCAN), s.estimates);
    assert_eq!(c.message_count(topics::OCT_ENFACE_ANNOTATIONS), s.estimates);
    assert_eq!(c.message_count(topics::OCT_VOLUME), 1);
    assert_eq!(c.message_count(topics::TRIPS), 1);
    assert_eq!(c.message_count(topics::FAULTS), 1);
    assert_eq!(c.message_count(topics::LOG), 3 + 1 + 1 + 1);
    assert_eq!(c.message_count(topics::ESTIMATES), s.estimates);
    assert_eq!(c.message_count(topics::NEEDLE_POINTS), 5);
    assert_eq!(c.message_count(topics::RETINA_POINTS), 5);
    assert_eq!(c.message_count(topics::SUMMARY), 1);
    // 3 s of cycles at 20 Hz, plus the static scene and the RCM point.
    let tf = c.message_count(topics::TF);
    assert!((59..=61).contains(&tf), "tf {tf}");
    assert_eq!(c.message_count(topics::SCENE), tf + 2);

    assert!(check_monotonic_log_times(&c), "non-monotonic: {:?}", c.non_monotonic);
    assert_eq!(c.undecodable, 0);
    assert_eq!(c.cycles.total, s.cycles);
    assert_eq!(c.cycles.t.len() as u64, s.cycles);
    assert!(c.cycles.predicted_depth[0].is_nan() && c.cycles.predicted_depth[2100].is_finite());
    assert!((c.cycles.true_depth[1234] - (1234e-7 - 1e-4)).abs() < 1e-15);
    assert_eq!(c.cycles.tripped_cycles, 500);

    let run = c.metadata.get("run").expect("run metadata");
    assert_eq!(run.get("seed").map(String::as_str), Some("7"));
    assert_eq!(run.get("scenario_name").map(String::as_str), Some("nominal"));
    assert_eq!(run.get("limits_toml").map(String::as_str), Some(metadata().limits_toml.as_str()));
    assert_eq!(c.metadata.get("recorder").and_then(|r| r.get("dropped")).map(String::as_str), Some("0"));

    assert_eq!(c.transitions.len(), 3);
    assert_eq!(c.transitions[1].to, "register");
    assert_eq!(c.trips.len(), 1);
    assert_eq!(c.trips[0].requirement, safety::RequirementId::Depth);
    assert_eq!(c.faults[0].id, "oct-noise");
    assert_eq!(c.estimates.iter().filter(|e| e.rejected.is_some()).count(), 1);
    assert_eq!(c.point_clouds.get(topics::NEEDLE_POINTS).map(|p| p.last_points), Some(s.cloud_points));

    let (_, last_depth) = c.last_estimate_depth().expect("an estimate with depth");
    assert_eq!(last_depth, s.final_depth);
    assert_eq!(c.summary_final_depth(), Some(last_depth));

    let phases = c.phases();
    let names: Vec<&str> = phases.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["idle", "approach", "register", "insert"]);
    assert!((phases[2].start - 1.0).abs() < 1e-12 && (phases[2].end - 2.0).abs() < 1e-12);
    let cycle_phases: Vec<&str> = c.cycle_phases.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(cycle_phases, ["approach", "register", "insert"]);

    let text = replay_text(&c);
    eprintln!("{text}");
    for needle in ["complete", "approach", "register", "insert", "SR-DEPTH", "oct-noise", "final depth (last estimate", "outcome tripped", "seed 7"] {
        assert!(text.contains(needle), "replay text lacks {needle:?}:\n{text}");
    }
}

#[test]
fn recording_messages_are_json_with_foxglove_fields() {
    let path = temp_path("foxglove.mcap");
    let (s, _, _) = record_all(&path, 100_000);
    let bytes = std::fs::read(&path).expect("read file");
    let mut last_time: BTreeMap<String, u64> = BTreeMap::new();
    let mut checked_cloud = false;
    let mut first_scene = true;
    for message in mcap::MessageStream::new(&bytes).expect("stream") {
        let message = message.expect("message");
        let topic = message.channel.topic.clone();
        let value: serde_json::Value = serde_json::from_slice(&message.data).expect("JSON message");
        let previous = last_time.insert(topic.clone(), message.log_time).unwrap_or(0);
        assert!(message.log_time >= previous, "{topic} goes back in time");
        match topic.as_str() {
            topics::TIP_POSE => {
                assert_eq!(value["frame_id"], "eye");
                let q = &value["pose"]["orientation"];
                let norm: f64 = ["x", "y", "z", "w"].iter().map(|k| q[k].as_f64().expect("number").powi(2)).sum();
                assert!((norm - 1.0).abs() < 1e-9);
                let ts = &value["timestamp"];
                let ns = ts["sec"].as_u64().expect("sec") * 1_000_000_000 + ts["nsec"].as_u64().expect("nsec");
                assert_eq!(ns, message.log_time);
            }
            topics::TF => {
                assert_eq!(value["parent_frame_id"], "eye");
                assert!(value["translation"]["z"].is_number());
            }
            topics::LOG => assert!(matches!(value["level"].as_u64(), Some(2..=4))),
            topics::NEEDLE_POINTS => {
                assert_eq!(value["point_stride"], 12);
                assert_eq!(value["fields"][2]["name"], "z");
                assert_eq!(value["fields"][2]["type"], 7);
                let data = base64_decode(value["data"].as_str().expect("data")).expect("base64");
                assert_eq!(data.len(), 12 * s.cloud_points);
                let x1 = f32::from_le_bytes([data[12], data[13], data[14], data[15]]);
                assert_eq!(x1, 1e-5);
                checked_cloud = true;
            }
            topics::SCENE => {
                let entities = value["entities"].as_array().expect("entities");
                for e in entities {
                    assert_eq!(e["frame_id"], "eye");
                    assert!(e["id"].is_string());
                }
                if std::mem::take(&mut first_scene) {
                    assert_eq!(message.log_time, 0);
                    let ids: Vec<&str> = entities.iter().filter_map(|e| e["id"].as_str()).collect();
                    for id in ["globe", "target", "trocar", "retina_patch"] {
                        assert!(ids.contains(&id), "static scene lacks {id}");
                    }
                    let patch = entities.iter().find(|e| e["id"] == "retina_patch").expect("patch");
                    assert_eq!(patch["triangles"][0]["indices"].as_array().map(Vec::len), Some(9 * 9 * 6));
                }
            }
            topics::SAFETY_STATUS => assert!(value["d_rcm"].is_number()),
            _ => {}
        }
    }
    assert!(checked_cloud);
}

#[test]
fn recording_schemas_are_valid_json() {
    for schema in schemas::all() {
        let value: serde_json::Value = serde_json::from_str(&schema.text).unwrap_or_else(|e| panic!("{}: {e}", schema.name));
        assert_eq!(value["title"], schema.name);
        assert_eq!(value["type"], "object");
        assert!(!schema.text.contains("$ref"));
    }
    let cloud = schemas::point_cloud();
    assert_eq!(cloud["properties"]["data"]["contentEncoding"], "base64");
    let scene = schemas::scene_update();
    let entity = &scene["properties"]["entities"]["items"]["properties"];
    for primitive in ["spheres", "cylinders", "lines", "triangles", "cubes", "arrows", "texts"] {
        assert!(entity[primitive]["items"]["properties"]["pose"].is_object(), "{primitive}");
    }
}

#[test]
fn recording_capacity_one_flood_counts_drops() {
    let path = temp_path("flood.mcap");
    let (handle, join) = Recorder::start(&path, metadata(), scene(), 1).expect("start");
    let sent = 20_000u64;
    for i in 0..sent {
        handle.record(RecordEvent::Cycle(cycle(i)));
    }
    let dropped = handle.dropped();
    assert!(dropped > 0, "a queue of 1 under a flood must drop");
    let stats = handle.finish().expect("finish");
    assert_eq!(stats.dropped, dropped);
    assert_eq!(stats.events + stats.dropped, sent);
    let joined = join.join().expect("join");
    assert_eq!(joined, stats);
    let c = read_recording(&path).expect("read");
    assert!(c.is_complete());
    assert_eq!(c.cycles.total, sent - dropped);
    assert!(check_monotonic_log_times(&c));
    assert_eq!(c.metadata.get("recorder").and_then(|r| r.get("dropped")).cloned(), Some(dropped.to_string()));
}

#[test]
fn recording_blocking_record_loses_nothing_with_capacity_one() {
    let path = temp_path("blocking.mcap");
    let (handle, _join) = Recorder::start(&path, metadata(), scene(), 1).expect("start");
    for i in 0..5_000 {
        handle.record_blocking(RecordEvent::Cycle(cycle(i)));
    }
    let stats = handle.finish().expect("finish");
    assert_eq!((stats.events, stats.dropped), (5_000, 0));
    assert_eq!(read_recording(&path).expect("read").cycles.total, 5_000);
}

#[test]
fn recording_valid_after_handles_dropped_without_finish() {
    let path = temp_path("abort.mcap");
    let (handle, join) = Recorder::start(&path, metadata(), scene(), 10_000).expect("start");
    let worker = handle.clone();
    // A thread that panics while holding a handle (its unwinding drops the handle).
    let panicking = std::thread::spawn(move || {
        for i in 0..500 {
            worker.record(RecordEvent::Cycle(cycle(i)));
        }
        panic!("simulated failure in a worker");
    });
    assert!(panicking.join().is_err());
    handle.record(RecordEvent::Trip(TripRecord {
        t: 0.6,
        cycle: 600,
        requirement: safety::RequirementId::Rcm,
        measured: 1.0,
        limit: 0.5,
        message: "abort".into(),
    }));
    drop(handle);
    let stats = join.join().expect("writer finished the file");
    assert_eq!(stats.finished_by, FinishedBy::HandlesDropped);
    let c = read_recording(&path).expect("read");
    assert!(c.is_complete(), "{:?}", c.truncated);
    assert_eq!(c.cycles.total, 500);
    assert_eq!(c.trips.len(), 1);
    assert!(c.summary.is_none());
    assert_eq!(c.metadata.get("recorder").and_then(|r| r.get("finished_by")).map(String::as_str), Some("handles_dropped"));
}

#[test]
fn recording_truncated_file_reads_up_to_the_damage() {
    let path = temp_path("full.mcap");
    let options = RecorderOptions { queue_capacity: 10_000, flush_interval: Duration::from_millis(5), chunk_size: 16 * 1024, ..RecorderOptions::default() };
    let (handle, _join) = Recorder::start_with(&path, metadata(), scene(), options).expect("start");
    for i in 0..3000 {
        handle.record(RecordEvent::Cycle(cycle(i)));
    }
    let stats = handle.finish().expect("finish");
    let bytes = std::fs::read(&path).expect("read");
    // What a killed process leaves: the data so far, no summary, a chunk cut in the middle.
    let cut = temp_path("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).expect("write cut");
    let c = read_recording(&cut).expect("a truncated file still reads");
    assert!(!c.is_complete());
    assert!(c.truncated.is_some());
    assert!(c.summary_stats.is_none());
    assert!(c.metadata.contains_key("run"));
    assert!(c.cycles.total > 500 && c.cycles.total < 3000, "recovered {} of {}", c.cycles.total, stats.events);
    assert_eq!(c.cycles.cycle[..10], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]);
    assert!(check_monotonic_log_times(&c));
    assert!(replay_text(&c).contains("TRUNCATED"));
}

#[test]
fn recording_rejects_zero_capacity_and_reports_bad_paths() {
    assert!(Recorder::start(&temp_path("zero.mcap"), metadata(), scene(), 0).is_err());
    assert!(read_recording(Path::new("/nonexistent/recording.mcap")).is_err());
    let garbage = temp_path("garbage.mcap");
    std::fs::write(&garbage, b"not an mcap file at all").expect("write");
    assert!(read_recording(&garbage).map(|c| !c.is_complete()).unwrap_or(true));
}

/// Throughput of the writer thread (cycles per second of wall time), for sizing the queue:
/// `cargo test --test recording_roundtrip recording_throughput -- --ignored --nocapture`.
#[test]
#[ignore]
fn recording_throughput() {
    let path = temp_path("throughput.mcap");
    let n = 100_000u64;
    let (handle, _join) = Recorder::start(&path, metadata(), scene(), n as usize + 10).expect("start");
    let start = std::time::Instant::now();
    for i in 0..n {
        handle.record(RecordEvent::Cycle(cycle(i)));
    }
    let queued = start.elapsed();
    let stats = handle.finish().expect("finish");
    let total = start.elapsed();
    assert_eq!(stats.dropped, 0);
    eprintln!(
        "{n} cycles: record() {:.1} ns each; written in {:.2} s = {:.0} cycles/s; {} bytes ({:.0} B/cycle)",
        queued.as_nanos() as f64 / n as f64,
        total.as_secs_f64(),
        n as f64 / total.as_secs_f64(),
        stats.bytes,
        stats.bytes as f64 / n as f64
    );
}

#[test]
fn recording_event_size_is_bounded() {
    // The queue preallocates capacity × this many bytes.
    assert!(std::mem::size_of::<RecordEvent>() <= 512, "{}", std::mem::size_of::<RecordEvent>());
}
