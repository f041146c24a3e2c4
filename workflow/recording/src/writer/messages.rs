//! The JSON shapes of the recording's messages (Foxglove's well-known layouts where one fits) and
//! the small geometry helpers that fill them.

use serde::Serialize;
use serde_json::{json, Value};

use super::FRAME;

pub(super) fn nanos(t: f64) -> Option<u64> {
    if (0.0..1.8e10).contains(&t) {
        Some((t * 1e9).round() as u64)
    } else {
        None
    }
}

pub(super) fn stamp(log_time: u64) -> Stamp {
    Stamp { sec: log_time / 1_000_000_000, nsec: (log_time % 1_000_000_000) as u32 }
}

#[derive(Serialize, Clone, Copy)]
pub(super) struct Stamp {
    pub(super) sec: u64,
    pub(super) nsec: u32,
}

#[derive(Serialize, Clone, Copy)]
pub(super) struct Vec3 {
    pub(super) x: f64,
    pub(super) y: f64,
    pub(super) z: f64,
}

impl From<[f64; 3]> for Vec3 {
    fn from(v: [f64; 3]) -> Self {
        Vec3 { x: v[0], y: v[1], z: v[2] }
    }
}

#[derive(Serialize, Clone, Copy)]
pub(super) struct Quat {
    pub(super) x: f64,
    pub(super) y: f64,
    pub(super) z: f64,
    pub(super) w: f64,
}

pub(super) const IDENTITY: Quat = Quat { x: 0.0, y: 0.0, z: 0.0, w: 1.0 };

#[derive(Serialize, Clone, Copy)]
pub(super) struct Pose {
    pub(super) position: Vec3,
    pub(super) orientation: Quat,
}

pub(super) fn unit(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n.is_finite() && n > 1e-12).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

/// The shortest rotation taking the unit vector `from` (+x or +z) onto `to`.
pub(super) fn rotation_onto(from: [f64; 3], to: [f64; 3]) -> Quat {
    let Some(a) = unit(to) else { return IDENTITY };
    let dot = from[0] * a[0] + from[1] * a[1] + from[2] * a[2];
    let cross = [from[1] * a[2] - from[2] * a[1], from[2] * a[0] - from[0] * a[2], from[0] * a[1] - from[1] * a[0]];
    if dot < -1.0 + 1e-9 {
        // Opposite: half a turn about any axis perpendicular to `from`.
        let perp = if from[0].abs() < 0.5 { [1.0, 0.0, 0.0] } else { [0.0, 0.0, 1.0] };
        return Quat { x: perp[0], y: perp[1], z: perp[2], w: 0.0 };
    }
    let (x, y, z, w) = (cross[0], cross[1], cross[2], 1.0 + dot);
    let n = (x * x + y * y + z * z + w * w).sqrt();
    Quat { x: x / n, y: y / n, z: z / n, w: w / n }
}

pub(super) fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({ "r": r, "g": g, "b": b, "a": a })
}

pub(super) fn pose_value(position: [f64; 3], orientation: Quat) -> Value {
    json!({
        "position": { "x": position[0], "y": position[1], "z": position[2] },
        "orientation": { "x": orientation.x, "y": orientation.y, "z": orientation.z, "w": orientation.w }
    })
}

pub(super) fn sphere(center: [f64; 3], diameter: f64, rgba: Value) -> Value {
    json!({ "pose": pose_value(center, IDENTITY), "size": { "x": diameter, "y": diameter, "z": diameter }, "color": rgba })
}

pub(super) fn entity(log_time: u64, id: &str, extra: Value) -> Value {
    let mut e = json!({
        "timestamp": stamp(log_time),
        "frame_id": FRAME,
        "id": id,
        "lifetime": { "sec": 0, "nsec": 0 },
        "frame_locked": false,
        "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": []
    });
    if let (Some(target), Value::Object(fields)) = (e.as_object_mut(), extra) {
        for (k, v) in fields {
            target.insert(k, v);
        }
    }
    e
}

#[derive(Serialize)]
pub(super) struct RobotStateMsg<'a> {
    pub(super) cycle: u64,
    pub(super) t: f64,
    pub(super) phase: &'a str,
    pub(super) mode: &'a str,
    pub(super) encoders: [f64; 5],
    pub(super) setpoint: [f64; 5],
    pub(super) tip_w: [f64; 3],
    pub(super) base_w: [f64; 3],
    pub(super) axis_w: [f64; 3],
}

#[derive(Serialize)]
pub(super) struct SafetyStatusMsg {
    pub(super) cycle: u64,
    pub(super) t: f64,
    pub(super) d_rcm: f64,
    pub(super) lambda: f64,
    pub(super) tip_speed: f64,
    pub(super) angular_speed: f64,
    pub(super) slider_speed: f64,
    pub(super) predicted_depth: f64,
    pub(super) depth_margin: f64,
    pub(super) true_depth: f64,
    pub(super) true_rpe_margin: f64,
    pub(super) true_d_rcm: f64,
    pub(super) rcm_tolerance: f64,
    pub(super) target_depth: f64,
    pub(super) gate_held: bool,
    pub(super) tripped: bool,
}

#[derive(Serialize)]
pub(super) struct PoseInFrameMsg {
    pub(super) timestamp: Stamp,
    pub(super) frame_id: &'static str,
    pub(super) pose: Pose,
}

#[derive(Serialize)]
pub(super) struct FrameTransformMsg {
    pub(super) timestamp: Stamp,
    pub(super) parent_frame_id: &'static str,
    pub(super) child_frame_id: &'static str,
    pub(super) translation: Vec3,
    pub(super) rotation: Quat,
}

#[derive(Serialize)]
pub(super) struct LogMsg<'a> {
    pub(super) timestamp: Stamp,
    pub(super) level: u8,
    pub(super) message: &'a str,
    pub(super) name: &'a str,
    pub(super) file: &'a str,
    pub(super) line: u32,
}

#[derive(Serialize)]
pub(super) struct EstimateMsg<'a> {
    pub(super) t: f64,
    pub(super) tip_w: Option<[f64; 3]>,
    #[serde(flatten)]
    pub(super) result: &'a perception::PerceptionResult,
}

pub(super) const LOG_INFO: u8 = 2;
pub(super) const LOG_WARNING: u8 = 3;
pub(super) const LOG_ERROR: u8 = 4;
