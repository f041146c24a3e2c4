//! Channel (topic) names of a recording.

pub const ROBOT_STATE: &str = "/robot/state";
pub const SAFETY_STATUS: &str = "/safety/status";
pub const TIP_POSE: &str = "/tip/pose";
pub const TF: &str = "/tf";
pub const TRANSITIONS: &str = "/workflow/transitions";
pub const LOG: &str = "/log";
pub const TRIPS: &str = "/safety/trips";
pub const FAULTS: &str = "/faults";
pub const ESTIMATES: &str = "/perception/estimates";
pub const NEEDLE_POINTS: &str = "/perception/needle_points";
pub const RETINA_POINTS: &str = "/perception/retina_points";
pub const SCENE: &str = "/scene";
pub const SUMMARY: &str = "/summary";
pub const OCT_BSCAN: &str = "/oct/bscan";
pub const OCT_BSCAN_ANNOTATIONS: &str = "/oct/bscan/annotations";
pub const OCT_ENFACE: &str = "/oct/enface";
pub const OCT_ENFACE_ANNOTATIONS: &str = "/oct/enface/annotations";
pub const OCT_VOLUME: &str = "/oct/volume";

/// Every fixed channel with its schema name; all are registered when recording starts, so a
/// channel with no messages is still listed in the file.
pub const ALL: [(&str, &str); 18] = [
    (ROBOT_STATE, "subretinal.CycleRecord"),
    (SAFETY_STATUS, "subretinal.SafetyStatus"),
    (TIP_POSE, "foxglove.PoseInFrame"),
    (TF, "foxglove.FrameTransform"),
    (TRANSITIONS, "subretinal.Transition"),
    (LOG, "foxglove.Log"),
    (TRIPS, "subretinal.Trip"),
    (FAULTS, "subretinal.Fault"),
    (ESTIMATES, "subretinal.PerceptionEstimate"),
    (NEEDLE_POINTS, "foxglove.PointCloud"),
    (RETINA_POINTS, "foxglove.PointCloud"),
    (SCENE, "foxglove.SceneUpdate"),
    (SUMMARY, "subretinal.RunSummary"),
    (OCT_BSCAN, "foxglove.CompressedImage"),
    (OCT_BSCAN_ANNOTATIONS, "foxglove.ImageAnnotations"),
    (OCT_ENFACE, "foxglove.CompressedImage"),
    (OCT_ENFACE_ANNOTATIONS, "foxglove.ImageAnnotations"),
    (OCT_VOLUME, "subretinal.OctVolume"),
];

/// The channel of a point cloud by its record name: names mentioning the needle go to
/// [`NEEDLE_POINTS`], the retina/ILM to [`RETINA_POINTS`], anything else to its own channel.
pub fn point_cloud(name: &str) -> String {
    let lower = name.to_ascii_lowercase();
    if lower.contains("needle") {
        NEEDLE_POINTS.to_string()
    } else if lower.contains("retina") || lower.contains("ilm") {
        RETINA_POINTS.to_string()
    } else {
        let clean: String = lower.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c } else { '_' }).collect();
        format!("/perception/{clean}_points")
    }
}
