//! The OCT channels of a recording: each acquisition's B-scan and en-face pictures as
//! `foxglove.CompressedImage` (PNG) with the estimate drawn on them as `foxglove.ImageAnnotations`
//! of the same timestamp (Foxglove's Image panel pairs them by it), and with `--record-volumes`
//! the whole volume (`subretinal.OctVolume`, zstd-compressed).

use super::{stamp, topics, WriterState};
use crate::base64;
use crate::oct_images::{Annotation, OctImage, OctView};
use crate::AcquisitionPictures;
use crate::Result;
use serde_json::{json, Value};

/// The frame of the OCT's volumes and pictures (the scan pattern S).
pub const OCT_FRAME: &str = "oct";

/// zstd level of recorded volumes: fast enough for the writer thread to keep up with rendering.
const VOLUME_ZSTD_LEVEL: i32 = 3;

fn rgba(c: [f64; 4]) -> Value {
    json!({ "r": c[0], "g": c[1], "b": c[2], "a": c[3] })
}

fn point2(p: [f64; 2]) -> Value {
    json!({ "x": p[0], "y": p[1] })
}

/// The `foxglove.ImageAnnotations` message of `image` at `stamp`.
fn annotations(image: &OctImage, stamp: &Value) -> Value {
    let (mut circles, mut points, mut texts) = (Vec::new(), Vec::new(), Vec::new());
    for a in &image.annotations {
        match a {
            Annotation::Circle { centre, diameter, rgba: c } => circles.push(json!({
                "timestamp": stamp, "position": point2(*centre), "diameter": diameter, "thickness": 2.0,
                "fill_color": rgba([0.0; 4]), "outline_color": rgba(*c)
            })),
            Annotation::Line { points: line, rgba: c } => points.push(json!({
                "timestamp": stamp, "type": 3, "points": line.iter().map(|p| point2(*p)).collect::<Vec<_>>(),
                "outline_color": rgba(*c), "outline_colors": [], "fill_color": rgba([0.0; 4]), "thickness": 1.5
            })),
            Annotation::Text { position, text, rgba: c } => texts.push(json!({
                "timestamp": stamp, "position": point2(*position), "text": text, "font_size": 12.0,
                "text_color": rgba(*c), "background_color": rgba([0.0, 0.0, 0.0, 0.6])
            })),
        }
    }
    json!({ "circles": circles, "points": points, "texts": texts })
}

impl WriterState {
    /// An acquisition's pictures with their annotations, then its volume if it carries one.
    pub(super) fn write_oct(&mut self, t: f64, pictures: &AcquisitionPictures) -> Result<()> {
        for image in &pictures.images {
            let (topic, annotation_topic) = match image.view {
                OctView::BScan => (topics::OCT_BSCAN, topics::OCT_BSCAN_ANNOTATIONS),
                OctView::EnFace => (topics::OCT_ENFACE, topics::OCT_ENFACE_ANNOTATIONS),
            };
            // One log time for the picture and its annotations.
            let log_time = self.log_time_for(topic, t).max(self.log_time_for(annotation_topic, t));
            let stamp = serde_json::to_value(stamp(log_time))?;
            let message = json!({ "timestamp": stamp, "frame_id": OCT_FRAME, "data": base64::encode(&image.png), "format": "png" });
            self.emit_json(topic, Some(log_time), &message)?;
            self.emit_json(annotation_topic, Some(log_time), &annotations(image, &stamp))?;
        }
        match &pictures.volume {
            Some(volume) => self.write_oct_volume(t, pictures, volume),
            None => Ok(()),
        }
    }

    fn write_oct_volume(&mut self, t: f64, pictures: &AcquisitionPictures, volume: &perception::Volume) -> Result<()> {
        let compressed = zstd::bulk::compress(&volume.data, VOLUME_ZSTD_LEVEL)
            .map_err(|e| crate::RecordingError::Writer(format!("compressing volume {}: {e}", pictures.volume_seq)))?;
        let log_time = self.log_time_for(topics::OCT_VOLUME, t);
        let message = json!({
            "timestamp": stamp(log_time),
            "frame_id": OCT_FRAME,
            "volume_seq": pictures.volume_seq,
            "acquired_at": volume.meta.acquired_at,
            "acquisition_time": volume.meta.acquisition_time,
            "dims": volume.dims,
            "voxel_size": volume.voxel_size,
            "scan_range": volume.meta.scan_range,
            "distortion": volume.meta.distortion,
            "inputs": pictures.inputs,
            "encoding": "zstd",
            "data": base64::encode(&compressed),
        });
        self.emit_json(topics::OCT_VOLUME, Some(log_time), &message)?;
        Ok(())
    }
}
