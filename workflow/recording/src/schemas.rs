//! JSON schemas of every channel (`schema encoding = "jsonschema"`, `message encoding = "json"`).
//!
//! The Foxglove ones follow the field layout of Foxglove's published well-known schemas, so
//! Foxglove's 3-D, Log and Plot panels recognise the messages by schema name. They are built
//! from small pieces here (vector, quaternion, pose, colour, time) but emitted fully inlined,
//! without `$ref`, because Foxglove walks JSON schemas field by field (it finds base64 `bytes`
//! fields such as `PointCloud.data` through `contentEncoding`). The project's own messages use
//! the hand-written `subretinal.*` schemas below.

use serde_json::{json, Value};

/// Schema encoding of every schema in a recording.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Message encoding of every channel in a recording.
pub const MESSAGE_ENCODING: &str = "json";

/// A named schema ready to register with the MCAP writer.
#[derive(Debug, Clone, PartialEq)]
pub struct SchemaDef {
    pub name: &'static str,
    pub text: String,
}

fn number(description: &str) -> Value {
    json!({ "type": "number", "description": description })
}

fn time(description: &str) -> Value {
    json!({
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 }
        }
    })
}

fn duration(description: &str) -> Value {
    json!({
        "type": "object",
        "title": "duration",
        "description": description,
        "properties": {
            "sec": { "type": "integer" },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 }
        }
    })
}

fn vector3(description: &str) -> Value {
    json!({
        "title": "foxglove.Vector3",
        "description": description,
        "type": "object",
        "properties": { "x": number("x (m)"), "y": number("y (m)"), "z": number("z (m)") }
    })
}

fn point3() -> Value {
    json!({
        "title": "foxglove.Point3",
        "description": "A position in 3-D space",
        "type": "object",
        "properties": { "x": number("x (m)"), "y": number("y (m)"), "z": number("z (m)") }
    })
}

fn quaternion(description: &str) -> Value {
    json!({
        "title": "foxglove.Quaternion",
        "description": description,
        "type": "object",
        "properties": { "x": number("x"), "y": number("y"), "z": number("z"), "w": number("w") }
    })
}

fn pose(description: &str) -> Value {
    json!({
        "title": "foxglove.Pose",
        "description": description,
        "type": "object",
        "properties": {
            "position": vector3("Position"),
            "orientation": quaternion("Orientation")
        }
    })
}

fn color(description: &str) -> Value {
    json!({
        "title": "foxglove.Color",
        "description": description,
        "type": "object",
        "properties": {
            "r": number("Red, 0..1"), "g": number("Green, 0..1"), "b": number("Blue, 0..1"), "a": number("Alpha, 0..1")
        }
    })
}

fn array(items: Value, description: &str) -> Value {
    json!({ "type": "array", "items": items, "description": description })
}

fn enumeration(title: &str, description: &str, values: &[(&str, u32)]) -> Value {
    let one_of: Vec<Value> = values.iter().map(|(name, value)| json!({ "title": name, "const": value })).collect();
    json!({ "title": title, "description": description, "oneOf": one_of })
}

fn object(title: &str, description: &str, properties: Value) -> Value {
    json!({ "title": title, "description": description, "type": "object", "properties": properties })
}

/// `foxglove.PoseInFrame`.
pub fn pose_in_frame() -> Value {
    object(
        "foxglove.PoseInFrame",
        "A timestamped pose in a named frame",
        json!({
            "timestamp": time("Timestamp of the pose"),
            "frame_id": { "type": "string", "description": "Frame of reference" },
            "pose": pose("Pose in the frame")
        }),
    )
}

/// `foxglove.FrameTransform`.
pub fn frame_transform() -> Value {
    object(
        "foxglove.FrameTransform",
        "A transform between two reference frames",
        json!({
            "timestamp": time("Timestamp of the transform"),
            "parent_frame_id": { "type": "string", "description": "Parent frame" },
            "child_frame_id": { "type": "string", "description": "Child frame" },
            "translation": vector3("Translation of the child origin in the parent frame"),
            "rotation": quaternion("Rotation of the child frame in the parent frame")
        }),
    )
}

/// `foxglove.Log`.
pub fn log() -> Value {
    object(
        "foxglove.Log",
        "A log message",
        json!({
            "timestamp": time("Timestamp of the message"),
            "level": enumeration(
                "foxglove.LogLevel",
                "Log level",
                &[("UNKNOWN", 0), ("DEBUG", 1), ("INFO", 2), ("WARNING", 3), ("ERROR", 4), ("FATAL", 5)]
            ),
            "message": { "type": "string", "description": "Message" },
            "name": { "type": "string", "description": "Emitting component" },
            "file": { "type": "string", "description": "Source file" },
            "line": { "type": "integer", "minimum": 0, "description": "Source line" }
        }),
    )
}

/// `foxglove.PointCloud` (this project writes packed little-endian float32 x, y, z).
pub fn point_cloud() -> Value {
    let field = object(
        "foxglove.PackedElementField",
        "A field of each packed element",
        json!({
            "name": { "type": "string", "description": "Field name" },
            "offset": { "type": "integer", "minimum": 0, "description": "Byte offset within the element" },
            "type": enumeration(
                "foxglove.NumericType",
                "Numeric type of the field (little-endian)",
                &[("UNKNOWN", 0), ("UINT8", 1), ("INT8", 2), ("UINT16", 3), ("INT16", 4), ("UINT32", 5), ("INT32", 6), ("FLOAT32", 7), ("FLOAT64", 8)]
            )
        }),
    );
    object(
        "foxglove.PointCloud",
        "Points with packed fields",
        json!({
            "timestamp": time("Timestamp of the cloud"),
            "frame_id": { "type": "string", "description": "Frame of reference" },
            "pose": pose("Origin of the cloud in the frame"),
            "point_stride": { "type": "integer", "minimum": 0, "description": "Bytes per point in data" },
            "fields": array(field, "Fields of each point"),
            "data": { "type": "string", "contentEncoding": "base64", "description": "Packed point data" }
        }),
    )
}

/// `foxglove.SceneUpdate` with the primitives Foxglove defines (this project uses spheres,
/// cylinders, lines, triangles and texts).
pub fn scene_update() -> Value {
    let deletion = object(
        "foxglove.SceneEntityDeletion",
        "Removes previously published entities",
        json!({
            "timestamp": time("Only matching entities older than this are deleted"),
            "type": enumeration("foxglove.SceneEntityDeletionType", "Deletion kind", &[("MATCHING_ID", 0), ("ALL", 1)]),
            "id": { "type": "string", "description": "Entity id for MATCHING_ID" }
        }),
    );
    let key_value = object("foxglove.KeyValuePair", "A key and its value", json!({ "key": { "type": "string" }, "value": { "type": "string" } }));
    let arrow = object(
        "foxglove.ArrowPrimitive",
        "An arrow",
        json!({
            "pose": pose("Tail position and orientation (+x)"),
            "shaft_length": number("Shaft length"),
            "shaft_diameter": number("Shaft diameter"),
            "head_length": number("Head length"),
            "head_diameter": number("Head diameter"),
            "color": color("Colour")
        }),
    );
    let cube = object(
        "foxglove.CubePrimitive",
        "A box",
        json!({ "pose": pose("Centre and orientation"), "size": vector3("Size along each axis"), "color": color("Colour") }),
    );
    let sphere = object(
        "foxglove.SpherePrimitive",
        "A sphere or ellipsoid",
        json!({ "pose": pose("Centre and orientation"), "size": vector3("Diameter along each axis"), "color": color("Colour") }),
    );
    let cylinder = object(
        "foxglove.CylinderPrimitive",
        "A cylinder, cone or truncated cone along +z",
        json!({
            "pose": pose("Centre and orientation"),
            "size": vector3("Diameters in x and y, length in z"),
            "bottom_scale": number("Scale of the bottom face"),
            "top_scale": number("Scale of the top face"),
            "color": color("Colour")
        }),
    );
    let (line, triangles, text) = scene_line_triangle_text();
    let entity = object(
        "foxglove.SceneEntity",
        "A visual element made of primitives sharing one frame",
        json!({
            "timestamp": time("Timestamp of the entity"),
            "frame_id": { "type": "string", "description": "Frame of reference" },
            "id": { "type": "string", "description": "Replaces the prior entity with this id on the topic" },
            "lifetime": duration("Zero keeps the entity until replaced or deleted"),
            "frame_locked": { "type": "boolean", "description": "Follow frame_id as it moves" },
            "metadata": array(key_value, "User metadata"),
            "arrows": array(arrow, "Arrows"),
            "cubes": array(cube, "Boxes"),
            "spheres": array(sphere, "Spheres"),
            "cylinders": array(cylinder, "Cylinders"),
            "lines": array(line, "Lines"),
            "triangles": array(triangles, "Triangle lists"),
            "texts": array(text, "Texts")
        }),
    );
    object(
        "foxglove.SceneUpdate",
        "An update to the entities of a 3-D scene",
        json!({ "deletions": array(deletion, "Entities to delete"), "entities": array(entity, "Entities to add or replace") }),
    )
}

/// The line, triangle-list and text primitives of `foxglove.SceneUpdate`.
fn scene_line_triangle_text() -> (Value, Value, Value) {
    let line = object(
        "foxglove.LinePrimitive",
        "Points joined by lines",
        json!({
            "type": enumeration("foxglove.LineType", "How points are joined", &[("LINE_STRIP", 0), ("LINE_LOOP", 1), ("LINE_LIST", 2)]),
            "pose": pose("Origin of the points"),
            "thickness": number("Line thickness"),
            "scale_invariant": { "type": "boolean", "description": "Thickness in screen pixels" },
            "points": array(point3(), "Points"),
            "color": color("Colour of the whole line"),
            "colors": array(color("Per-point colour"), "Per-point colours"),
            "indices": array(json!({ "type": "integer", "minimum": 0 }), "Indices into points")
        }),
    );
    let triangles = object(
        "foxglove.TriangleListPrimitive",
        "A set of triangles",
        json!({
            "pose": pose("Origin of the vertices"),
            "points": array(point3(), "Vertices, three per triangle unless indexed"),
            "color": color("Colour of the whole mesh"),
            "colors": array(color("Per-vertex colour"), "Per-vertex colours"),
            "indices": array(json!({ "type": "integer", "minimum": 0 }), "Indices into points")
        }),
    );
    let text = object(
        "foxglove.TextPrimitive",
        "A text label",
        json!({
            "pose": pose("Position of the label"),
            "billboard": { "type": "boolean", "description": "Always face the camera" },
            "font_size": number("Font size"),
            "scale_invariant": { "type": "boolean", "description": "Font size in screen pixels" },
            "color": color("Colour"),
            "text": { "type": "string", "description": "Text" }
        }),
    );
    (line, triangles, text)
}

/// `/robot/state`: robot state and command of one control cycle.
pub const CYCLE_RECORD: &str = r#"{
  "title": "subretinal.CycleRecord",
  "description": "Robot state and command of one control cycle (SI units, frame W = eye)",
  "type": "object",
  "properties": {
    "cycle": { "type": "integer", "minimum": 0 },
    "t": { "type": "number", "description": "Run clock (s)" },
    "phase": { "type": "string", "description": "Workflow phase" },
    "mode": { "type": "string", "description": "Control mode" },
    "encoders": { "type": "array", "items": { "type": "number" }, "description": "Encoders a1, a2, b1, b2, s (m)" },
    "setpoint": { "type": "array", "items": { "type": "number" }, "description": "Setpoints after the safety gate (m)" },
    "tip_w": { "type": "array", "items": { "type": "number" }, "description": "Measured tip (m)" },
    "base_w": { "type": "array", "items": { "type": "number" }, "description": "Measured needle base (m)" },
    "axis_w": { "type": "array", "items": { "type": "number" }, "description": "Unit needle axis" }
  }
}"#;

/// `/safety/status`: the watchdog's per-cycle values. Non-finite values are written as null.
pub const SAFETY_STATUS: &str = r#"{
  "title": "subretinal.SafetyStatus",
  "description": "Watchdog values of one control cycle (SI units); null where not available",
  "type": "object",
  "properties": {
    "cycle": { "type": "integer", "minimum": 0 },
    "t": { "type": "number", "description": "Run clock (s)" },
    "d_rcm": { "type": "number", "description": "Distance of the needle axis from the RCM point (m)" },
    "lambda": { "type": "number", "description": "Position of the RCM point along the needle" },
    "tip_speed": { "type": "number", "description": "Tip speed (m/s)" },
    "angular_speed": { "type": "number", "description": "Needle angular speed (rad/s)" },
    "slider_speed": { "type": "number", "description": "Insertion slider speed (m/s)" },
    "predicted_depth": { "type": ["number", "null"], "description": "Predicted depth below the ILM (m)" },
    "depth_margin": { "type": ["number", "null"], "description": "Margin to the nearest depth bound (m)" },
    "true_depth": { "type": ["number", "null"], "description": "Simulator ground-truth depth below the ILM (m)" },
    "true_rpe_margin": { "type": ["number", "null"], "description": "Simulator ground-truth margin to the RPE (m)" },
    "true_d_rcm": { "type": ["number", "null"], "description": "Simulator ground-truth distance of the needle from the trocar (m)" },
    "rcm_tolerance": { "type": "number", "description": "The RCM bound d_rcm is held to: epsilon of Eq. 2.13 (m)" },
    "target_depth": { "type": "number", "description": "The depth below the ILM the insertion aims for (m)" },
    "gate_held": { "type": "boolean", "description": "The safety gate held the command this cycle" },
    "tripped": { "type": "boolean", "description": "A trip is latched" }
  }
}"#;

/// `/workflow/transitions`.
pub const TRANSITION: &str = r#"{
  "title": "subretinal.Transition",
  "description": "A workflow transition",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "Run clock (s)" },
    "from": { "type": "string" },
    "to": { "type": "string" },
    "reason": { "type": "string" }
  }
}"#;

/// `/safety/trips`.
pub const TRIP: &str = r#"{
  "title": "subretinal.Trip",
  "description": "A latched safety trip",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "Run clock (s)" },
    "cycle": { "type": "integer", "minimum": 0 },
    "requirement": { "type": "string", "description": "Safety requirement id" },
    "measured": { "type": ["number", "null"] },
    "limit": { "type": ["number", "null"] },
    "message": { "type": "string" }
  }
}"#;

/// `/faults`.
pub const FAULT: &str = r#"{
  "title": "subretinal.Fault",
  "description": "An injected fault becoming active",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "Run clock (s)" },
    "id": { "type": "string", "description": "Fault id (specs/faults.toml)" },
    "params": { "type": "string" }
  }
}"#;

/// `/perception/estimates`: a serialised `perception::PerceptionResult` plus the tip in W.
pub const PERCEPTION_ESTIMATE: &str = r#"{
  "title": "subretinal.PerceptionEstimate",
  "description": "One perception result (frame O, metres) and the tip in frame W",
  "type": "object",
  "properties": {
    "t": { "type": "number", "description": "Run clock when recorded (s)" },
    "tip_w": { "type": ["array", "null"], "items": { "type": "number" } },
    "volume_seq": { "type": "integer", "minimum": 0 },
    "acquired_at": { "type": "number" },
    "produced_at": { "type": "number" },
    "tip": { "type": ["array", "null"], "items": { "type": "number" } },
    "axis": { "type": ["array", "null"], "items": { "type": "number" } },
    "roll": { "type": ["number", "null"] },
    "depth": { "type": ["number", "null"], "description": "Signed tip depth below the ILM (m)" },
    "rpe_margin": { "type": ["number", "null"] },
    "ilm_z_at_tip": { "type": ["number", "null"] },
    "confidence": { "type": "number" },
    "rejected": { "type": ["object", "null"], "properties": { "kind": { "type": "string" }, "detail": { "type": ["string", "object", "array", "null"], "description": "The reason's values (lengths in m)" } } },
    "source": { "type": "string" }
  }
}"#;

fn point2() -> Value {
    json!({
        "title": "foxglove.Point2",
        "type": "object",
        "properties": { "x": number("x (pixels)"), "y": number("y (pixels)") }
    })
}

/// `foxglove.CompressedImage` (this project writes PNG).
pub fn compressed_image() -> Value {
    object(
        "foxglove.CompressedImage",
        "A compressed image",
        json!({
            "timestamp": time("Timestamp of the image"),
            "frame_id": { "type": "string", "description": "Frame of the image" },
            "data": { "type": "string", "contentEncoding": "base64", "description": "Compressed image data" },
            "format": { "type": "string", "description": "Image format: png" }
        }),
    )
}

/// `foxglove.ImageAnnotations`: circles, polylines and texts in pixel coordinates.
pub fn image_annotations() -> Value {
    let circle = object(
        "foxglove.CircleAnnotation",
        "A circle",
        json!({
            "timestamp": time("Timestamp of the circle"),
            "position": point2(),
            "diameter": number("Diameter (pixels)"),
            "thickness": number("Line thickness (pixels)"),
            "fill_color": color("Fill colour"),
            "outline_color": color("Outline colour")
        }),
    );
    let points = object(
        "foxglove.PointsAnnotation",
        "Points or a polyline",
        json!({
            "timestamp": time("Timestamp of the points"),
            "type": enumeration("foxglove.PointsAnnotationType", "How the points are drawn", &[("UNKNOWN", 0), ("POINTS", 1), ("LINE_LOOP", 2), ("LINE_STRIP", 3), ("LINE_LIST", 4)]),
            "points": array(point2(), "Points (pixels)"),
            "outline_color": color("Outline colour"),
            "outline_colors": array(color("Colour of one point"), "Per-point colours"),
            "fill_color": color("Fill colour"),
            "thickness": number("Line thickness (pixels)")
        }),
    );
    let text = object(
        "foxglove.TextAnnotation",
        "A text label",
        json!({
            "timestamp": time("Timestamp of the text"),
            "position": point2(),
            "text": { "type": "string" },
            "font_size": number("Font size (pixels)"),
            "text_color": color("Text colour"),
            "background_color": color("Background colour")
        }),
    );
    object(
        "foxglove.ImageAnnotations",
        "Annotations on an image",
        json!({
            "circles": array(circle, "Circles"),
            "points": array(points, "Points and polylines"),
            "texts": array(text, "Texts")
        }),
    )
}

/// `/oct/volume`: one whole OCT volume, as perception received it.
pub const OCT_VOLUME: &str = r#"{
  "title": "subretinal.OctVolume",
  "description": "One OCT volume (frame S of the scan pattern): u8 intensities, data[(y * nx + x) * nz + z], zstd-compressed then base64",
  "type": "object",
  "properties": {
    "timestamp": { "type": "object", "properties": { "sec": { "type": "integer" }, "nsec": { "type": "integer" } } },
    "frame_id": { "type": "string" },
    "volume_seq": { "type": "integer", "minimum": 0 },
    "acquired_at": { "type": "number", "description": "Acquisition start (s, run clock)" },
    "acquisition_time": { "type": "number", "description": "Acquisition duration (s)" },
    "dims": { "type": "array", "items": { "type": "integer" }, "description": "nx, ny, nz" },
    "voxel_size": { "type": "array", "items": { "type": "number" }, "description": "Voxel size x, y, z (m)" },
    "scan_range": { "type": "array", "items": { "type": "number" }, "description": "Scan range x, y, z (m)" },
    "distortion": { "type": ["object", "null"], "description": "Galvanometer distortion present in the data (Eq. 4.1), or null" },
    "inputs": { "type": "object", "description": "What the estimator took besides the volume: T_WO, the encoder track and prediction, the perception faults" },
    "encoding": { "type": "string", "description": "zstd" },
    "data": { "type": "string", "contentEncoding": "base64" }
  }
}"#;

/// `/summary`: the run's summary JSON, written last.
pub const RUN_SUMMARY: &str = r#"{
  "title": "subretinal.RunSummary",
  "description": "The run summary (see subretinal run); final_depth_m or final_depth_um gives the final depth",
  "type": "object"
}"#;

/// Every schema a recording registers, by name.
pub fn all() -> Vec<SchemaDef> {
    let owned = |name: &'static str, value: Value| SchemaDef { name, text: value.to_string() };
    let fixed = |name: &'static str, text: &str| SchemaDef { name, text: text.to_string() };
    vec![
        fixed("subretinal.CycleRecord", CYCLE_RECORD),
        fixed("subretinal.SafetyStatus", SAFETY_STATUS),
        fixed("subretinal.Transition", TRANSITION),
        fixed("subretinal.Trip", TRIP),
        fixed("subretinal.Fault", FAULT),
        fixed("subretinal.PerceptionEstimate", PERCEPTION_ESTIMATE),
        fixed("subretinal.RunSummary", RUN_SUMMARY),
        fixed("subretinal.OctVolume", OCT_VOLUME),
        owned("foxglove.PoseInFrame", pose_in_frame()),
        owned("foxglove.FrameTransform", frame_transform()),
        owned("foxglove.Log", log()),
        owned("foxglove.PointCloud", point_cloud()),
        owned("foxglove.SceneUpdate", scene_update()),
        owned("foxglove.CompressedImage", compressed_image()),
        owned("foxglove.ImageAnnotations", image_annotations()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recording_schemas_are_inlined_json_with_matching_titles() {
        for schema in all() {
            let value: Value = serde_json::from_str(&schema.text).expect("schema is JSON");
            assert_eq!(value["title"], schema.name, "title of {}", schema.name);
            assert_eq!(value["type"], "object");
            assert!(!schema.text.contains("$ref"), "{} must be inlined", schema.name);
        }
        assert_eq!(point_cloud()["properties"]["data"]["contentEncoding"], "base64");
    }
}
