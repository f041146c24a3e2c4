//! `RecorderHandle::record` is called from the control thread: it must not allocate, whether
//! the event is queued or dropped on a full queue.

use std::path::PathBuf;
use subretinal::alloc_count::{thread_allocations, CountingAllocator};
use subretinal::recording::events::{CycleRecord, RecordEvent, RunMetadata, SceneRecord};
use subretinal::recording::Recorder;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn cycle(i: u64) -> CycleRecord {
    CycleRecord {
        cycle: i,
        t: i as f64 * 1e-3,
        phase: "insert",
        mode: "rcm",
        encoders: [0.0; 5],
        setpoint: [0.0; 5],
        tip_w: [0.0, 0.0, -0.01],
        base_w: [0.0, 0.01, 0.01],
        axis_w: [0.0, -0.6, -0.8],
        d_rcm: 1e-6,
        lambda: 0.5,
        tip_speed: 1e-4,
        angular_speed: 0.0,
        slider_speed: 1e-4,
        predicted_depth: f64::NAN,
        depth_margin: f64::NAN,
        true_depth: 1e-4,
        true_rpe_margin: 1e-4,
        true_tip_w: [0.0, 0.0, -0.011],
        true_tip_room: [0.0, 0.0, -0.011],
        true_d_rcm: 1e-6,
        gate_held: false,
        tripped: false,
    }
}

#[test]
fn recording_record_does_not_allocate() {
    let dir = std::env::temp_dir().join(format!("subretinal-recording-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path: PathBuf = dir.join("alloc.mcap");
    let metadata = RunMetadata {
        scenario_name: "alloc".into(),
        scenario_toml: String::new(),
        limits_toml: String::new(),
        robot_toml: String::new(),
        seed: 1,
        commit: String::new(),
        perception: String::new(),
    };
    let scene = SceneRecord {
        globe_radius: 0.012,
        ilm_radius: 0.011,
        target: [0.0; 3],
        trocar: [0.0; 3],
        retina_patch: Vec::new(),
        needle_diameter: 3e-4,
        needle_length: 0.03,
        rcm_tolerance: 1e-3,
        target_depth: 200e-6,
    };
    for capacity in [100_000, 4] {
        let (handle, _join) = Recorder::start(&path, metadata.clone(), scene.clone(), capacity).expect("start");
        handle.record(RecordEvent::Cycle(cycle(0)));
        let before = thread_allocations();
        for i in 1..20_000 {
            handle.record(RecordEvent::Cycle(cycle(i)));
        }
        let allocations = thread_allocations() - before;
        assert_eq!(allocations, 0, "record() allocated {allocations} times (capacity {capacity})");
        let stats = handle.finish().expect("finish");
        assert_eq!(stats.events + stats.dropped, 20_000);
        if capacity == 4 {
            assert!(stats.dropped > 0);
        }
    }
}
