//! Each channel's messages read into [`RecordingContents`](super::RecordingContents).

use super::*;

/// Interpret one message; false when its JSON does not fit the channel.
pub(super) fn interpret(out: &mut RecordingContents, topic: &str, data: &[u8], last_phase: &mut Option<PhaseSpan>) -> bool {
    match topic {
        topics::SAFETY_STATUS => interpret_safety_status(out, data),
        topics::ROBOT_STATE => interpret_robot_state(data, out, last_phase),
        topics::TRANSITIONS => {
            let Ok(r) = serde_json::from_slice::<TransitionRow>(data) else { return false };
            out.transitions.push(TransitionRecord { t: r.t, from: r.from, to: r.to, reason: r.reason });
            true
        }
        topics::TRIPS => {
            let Ok(r) = serde_json::from_slice::<TripRow>(data) else { return false };
            out.trips.push(TripRecord {
                t: r.t,
                cycle: r.cycle,
                requirement: r.requirement,
                measured: finite(r.measured),
                limit: finite(r.limit),
                message: r.message.as_str().into(),
            });
            true
        }
        topics::FAULTS => {
            let Ok(r) = serde_json::from_slice::<FaultRow>(data) else { return false };
            out.faults.push(FaultRecord { t: r.t, id: r.id, params: r.params });
            true
        }
        topics::ESTIMATES => interpret_estimate(out, data),
        topics::SUMMARY => match serde_json::from_slice::<Value>(data) {
            Ok(v) => {
                out.summary = Some(v);
                true
            }
            Err(_) => false,
        },
        topics::SCENE => {
            out.scene_updates += 1;
            serde_json::from_slice::<serde::de::IgnoredAny>(data).is_ok()
        }
        _ if out.channels.get(topic).is_some_and(|c| c.schema_name == "foxglove.PointCloud") => interpret_point_cloud(out, topic, data),
        _ => serde_json::from_slice::<serde::de::IgnoredAny>(data).is_ok(),
    }
}

/// One `/safety/status` row: the run's peaks, and the cycle kept every `stride` cycles.
fn interpret_safety_status(out: &mut RecordingContents, data: &[u8]) -> bool {
    let Ok(row) = serde_json::from_slice::<SafetyRow>(data) else { return false };
    let c = &mut out.cycles;
    let keep = c.total.is_multiple_of(c.stride.max(1) as u64);
    c.total += 1;
    c.gate_held_cycles += u64::from(row.gate_held);
    c.tripped_cycles += u64::from(row.tripped);
    let d_rcm = finite(row.d_rcm);
    let speed = finite(row.tip_speed);
    if d_rcm > c.max_d_rcm {
        c.max_d_rcm = d_rcm;
    }
    if speed > c.max_tip_speed {
        c.max_tip_speed = speed;
    }
    if keep {
        c.cycle.push(row.cycle);
        c.t.push(row.t);
        c.d_rcm.push(d_rcm);
        c.true_depth.push(finite(row.true_depth));
        c.predicted_depth.push(finite(row.predicted_depth));
        c.true_rpe_margin.push(finite(row.true_rpe_margin));
        c.true_d_rcm.push(finite(row.true_d_rcm));
        c.tip_speed.push(speed);
    }
    true
}

/// One `/robot/state` row: the phase spans, from the phase each cycle names.
fn interpret_robot_state(data: &[u8], out: &mut RecordingContents, last_phase: &mut Option<PhaseSpan>) -> bool {
    let Ok(row) = serde_json::from_slice::<StateRow>(data) else { return false };
    match last_phase {
        Some(span) if span.name == row.phase => span.end = row.t,
        _ => {
            if let Some(done) = last_phase.take() {
                out.cycle_phases.push(done);
            }
            *last_phase = Some(PhaseSpan { name: row.phase.into_owned(), start: row.t, end: row.t });
        }
    }
    true
}

/// One estimate, its rejection worded.
fn interpret_estimate(out: &mut RecordingContents, data: &[u8]) -> bool {
    let Ok(r) = serde_json::from_slice::<EstimateRow>(data) else { return false };
    // The reason as this version words it; a recording's own form where it is not one.
    let rejected = r.rejected.filter(|v| !v.is_null()).map(|v| match serde_json::from_value::<perception::Rejection>(v.clone()) {
        Ok(rejection) => rejection.to_string(),
        Err(_) => match (v.get("kind").and_then(Value::as_str), v.get("detail")) {
            (Some(kind), Some(Value::String(detail))) => format!("{kind}: {detail}"),
            (Some(kind), _) => kind.to_string(),
            _ => v.to_string(),
        },
    });
    let source = r.source.as_str().map_or_else(|| r.source.to_string(), str::to_string);
    out.estimates.push(EstimateEntry {
        t: r.t,
        volume_seq: r.volume_seq,
        depth: r.depth,
        rpe_margin: r.rpe_margin,
        confidence: r.confidence,
        rejected,
        source,
    });
    true
}

/// One point cloud: its point count, or a malformed message counted.
fn interpret_point_cloud(out: &mut RecordingContents, topic: &str, data: &[u8]) -> bool {
    let info = out.point_clouds.entry(topic.to_string()).or_default();
    info.messages += 1;
    match serde_json::from_slice::<CloudRow>(data).ok().and_then(|row| base64::decode(&row.data).map(|d| (row.point_stride, d))) {
        Some((stride, bytes)) if stride > 0 && bytes.len() % stride == 0 => {
            info.last_points = bytes.len() / stride;
            true
        }
        _ => {
            info.malformed += 1;
            false
        }
    }
}
