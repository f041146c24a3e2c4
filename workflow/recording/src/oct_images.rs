//! What perception saw, as pictures for the recording: for one acquisition the B-scan through the
//! tip estimate and an en-face projection of the volume, PNG-encoded, with the estimate drawn on
//! them (Foxglove's `ImageAnnotations`, in pixel coordinates): the tip, the ILM and RPE the
//! segmentation found, and the target depth below the ILM.
//!
//! Both are built from the volume in its own frame S (the scan pattern): x along the B-scan, y
//! across B-scans, z the depth. A voxel (i, j, k) is centred at (i·vx, j·vy, k·vz), so a point's
//! pixel coordinate is its position over the voxel size plus half a pixel (Foxglove counts from
//! the top-left pixel's corner).

use nalgebra::Vector3;
use perception::surface::SurfaceGrid;
use perception::Volume;

/// Which picture of a volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OctView {
    /// The B-scan (x across, z down) through the tip estimate, or the middle one without a tip.
    BScan,
    /// The mean intensity along each A-scan (x across, y down).
    EnFace,
}

/// An annotation in pixel coordinates (x right, y down).
#[derive(Debug, Clone, PartialEq)]
pub enum Annotation {
    /// A circle of `diameter` pixels.
    Circle {
        centre: [f64; 2],
        diameter: f64,
        rgba: [f64; 4],
    },
    /// An open polyline.
    Line {
        points: Vec<[f64; 2]>,
        rgba: [f64; 4],
    },
    Text {
        position: [f64; 2],
        text: String,
        rgba: [f64; 4],
    },
}

/// One encoded picture and what is drawn on it.
#[derive(Debug, Clone, PartialEq)]
pub struct OctImage {
    pub view: OctView,
    pub width: u32,
    pub height: u32,
    /// 8-bit greyscale PNG.
    pub png: Vec<u8>,
    pub annotations: Vec<Annotation>,
    /// The B-scan's index (its y) in the volume; for the en-face view, the B-scan marked on it.
    pub bscan_index: usize,
}

/// The estimate to draw: the tip (frame S, m), the surfaces the volume's segmentation found and
/// the depth below the ILM the insertion aims for (m).
#[derive(Debug, Clone, Copy, Default)]
pub struct Overlay<'a> {
    pub tip: Option<Vector3<f64>>,
    pub ilm: Option<&'a SurfaceGrid>,
    pub rpe: Option<&'a SurfaceGrid>,
    pub target_depth: Option<f64>,
    pub depth: Option<f64>,
}

const TIP: [f64; 4] = [1.0, 0.2, 0.2, 1.0];
const ILM: [f64; 4] = [0.2, 0.9, 0.3, 1.0];
const RPE: [f64; 4] = [1.0, 0.6, 0.1, 1.0];
const TARGET: [f64; 4] = [0.2, 0.8, 1.0, 1.0];

/// Why a volume could not be pictured.
#[derive(Debug, thiserror::Error)]
pub enum OctImageError {
    #[error("the volume's data ({len} bytes) does not match its dimensions {dims:?}")]
    Dimensions { len: usize, dims: [usize; 3] },
    #[error("PNG encoding: {0}")]
    Png(#[from] png::EncodingError),
}

/// The B-scan through the tip and the en-face projection of `volume`, with `overlay` drawn.
pub fn oct_images(volume: &Volume, overlay: &Overlay) -> Result<[OctImage; 2], OctImageError> {
    let [nx, ny, nz] = volume.dims;
    if nx == 0 || ny == 0 || nz == 0 || volume.data.len() != nx * ny * nz {
        return Err(OctImageError::Dimensions { len: volume.data.len(), dims: volume.dims });
    }
    let [vx, vy, _] = volume.voxel_size;
    let tip = overlay.tip.filter(|t| t.iter().all(|v| v.is_finite()));
    let row = tip.map_or(ny / 2, |t| ((t.y / vy).round().max(0.0) as usize).min(ny - 1));
    let bscan = bscan_image(volume, row, overlay)?;
    // The en-face view: the mean of each A-scan (a summed-voxel projection).
    let mut pixels = vec![0u8; nx * ny];
    for y in 0..ny {
        for x in 0..nx {
            let start = volume.index(x, y, 0);
            let sum: u32 = volume.data[start..start + nz].iter().map(|&v| u32::from(v)).sum();
            pixels[y * nx + x] = (sum / nz as u32) as u8;
        }
    }
    let mut annotations = vec![Annotation::Line { points: vec![[0.0, row as f64 + 0.5], [nx as f64, row as f64 + 0.5]], rgba: [1.0, 1.0, 1.0, 0.5] }];
    if let Some(t) = tip {
        annotations.push(Annotation::Circle { centre: [t.x / vx + 0.5, t.y / vy + 0.5], diameter: 6.0, rgba: TIP });
    }
    let enface = OctImage { view: OctView::EnFace, width: nx as u32, height: ny as u32, png: encode_png(&pixels, nx, ny)?, annotations, bscan_index: row };
    Ok([bscan, enface])
}

fn bscan_image(volume: &Volume, row: usize, overlay: &Overlay) -> Result<OctImage, OctImageError> {
    let [nx, _, nz] = volume.dims;
    let [vx, vy, vz] = volume.voxel_size;
    let slice = volume.bscan(row);
    // The slice is nx A-scans of nz pixels; the image is nz rows of nx pixels.
    let mut pixels = vec![0u8; nx * nz];
    for x in 0..nx {
        for z in 0..nz {
            pixels[z * nx + x] = slice[x * nz + z];
        }
    }
    let y = row as f64 * vy;
    let pixel = |x: f64, z: f64| [x / vx + 0.5, z / vz + 0.5];
    let mut annotations = Vec::new();
    let along = |surface: &SurfaceGrid, offset: f64| -> Vec<Vec<[f64; 2]>> {
        surface_polylines(surface, y, offset).into_iter().map(|run| run.iter().map(|&(x, z)| pixel(x, z)).collect()).collect()
    };
    if let Some(ilm) = overlay.ilm {
        annotations.extend(along(ilm, 0.0).into_iter().map(|points| Annotation::Line { points, rgba: ILM }));
        if let Some(depth) = overlay.target_depth.filter(|d| d.is_finite()) {
            annotations.extend(along(ilm, depth).into_iter().map(|points| Annotation::Line { points, rgba: TARGET }));
        }
    }
    if let Some(rpe) = overlay.rpe {
        annotations.extend(along(rpe, 0.0).into_iter().map(|points| Annotation::Line { points, rgba: RPE }));
    }
    if let Some(t) = overlay.tip.filter(|t| t.iter().all(|v| v.is_finite())) {
        let centre = pixel(t.x, t.z);
        annotations.push(Annotation::Circle { centre, diameter: 8.0, rgba: TIP });
        let label = overlay.depth.filter(|d| d.is_finite()).map_or_else(|| "tip".to_string(), |d| format!("tip, depth {:.0} µm", d * 1e6));
        annotations.push(Annotation::Text { position: [centre[0] + 6.0, centre[1] - 6.0], text: label, rgba: TIP });
    }
    Ok(OctImage { view: OctView::BScan, width: nx as u32, height: nz as u32, png: encode_png(&pixels, nx, nz)?, annotations, bscan_index: row })
}

/// The surface's heights (plus `offset`) along the line at `y`, as runs of (x, z) between cells
/// without a height.
fn surface_polylines(surface: &SurfaceGrid, y: f64, offset: f64) -> Vec<Vec<(f64, f64)>> {
    let j = (y / surface.cell).floor();
    let mut runs = vec![Vec::new()];
    if j < 0.0 || j as usize >= surface.ny {
        return Vec::new();
    }
    for i in 0..surface.nx {
        let z = surface.z.get(j as usize * surface.nx + i).copied().unwrap_or(f64::NAN);
        if z.is_finite() {
            if let Some(run) = runs.last_mut() {
                run.push(((i as f64 + 0.5) * surface.cell, z + offset));
            }
        } else if runs.last().is_some_and(|r| !r.is_empty()) {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| r.len() >= 2);
    runs
}

/// 8-bit greyscale PNG of `pixels` (row-major, `width` × `height`).
fn encode_png(pixels: &[u8], width: usize, height: usize) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(pixels)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::surface::{SurfaceGrid, SurfaceOptions};
    use perception::VolumeMeta;

    /// A volume dark above z = 100 voxels and bright below, with a brighter blob at the tip.
    fn layered(dims: [usize; 3], voxel: [f64; 3], tip: [usize; 3]) -> Volume {
        let meta = VolumeMeta {
            distortion: None,
            scan_range: [dims[0] as f64 * voxel[0], dims[1] as f64 * voxel[1], dims[2] as f64 * voxel[2]],
            acquired_at: 0.0,
            acquisition_time: 0.0,
            ground_truth: None,
        };
        let mut v = Volume::zeros(dims, voxel, meta);
        for y in 0..dims[1] {
            for x in 0..dims[0] {
                for z in 100..dims[2] {
                    let i = v.index(x, y, z);
                    v.data[i] = 120;
                }
            }
        }
        let i = v.index(tip[0], tip[1], tip[2]);
        v.data[i] = 255;
        v
    }

    fn decode(png_bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let decoder = png::Decoder::new(png_bytes);
        let mut reader = decoder.read_info().expect("png header");
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).expect("png frame");
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    #[test]
    fn the_bscan_through_the_tip_and_the_en_face_view_show_the_volume() {
        let (dims, voxel) = ([40, 10, 160], [10e-6, 30e-6, 5e-6]);
        let volume = layered(dims, voxel, [12, 7, 130]);
        let tip = Vector3::new(12.0 * voxel[0], 7.0 * voxel[1], 130.0 * voxel[2]);
        // The ILM at z = 100 voxels everywhere.
        let points: Vec<Vector3<f64>> =
            (0..40).flat_map(|i| (0..30).map(move |j| Vector3::new(i as f64 * 10e-6 + 5e-6, j as f64 * 10e-6 + 5e-6, 100.0 * 5e-6))).collect();
        let ilm = SurfaceGrid::sampled(&points, [400e-6, 300e-6], &SurfaceOptions { cell: 10e-6, ..SurfaceOptions::default() });
        let overlay = Overlay { tip: Some(tip), ilm: Some(&ilm), rpe: None, target_depth: Some(150e-6), depth: Some(150e-6) };
        let [bscan, enface] = oct_images(&volume, &overlay).expect("pictures");
        assert_eq!((bscan.view, bscan.bscan_index, enface.view), (OctView::BScan, 7, OctView::EnFace));
        let (w, h, pixels) = decode(&bscan.png);
        assert_eq!((w, h), (40, 160));
        // Row z, column x: dark above the layer, bright below, the tip's voxel brightest.
        assert_eq!((pixels[50 * 40 + 3], pixels[120 * 40 + 3], pixels[130 * 40 + 12]), (0, 120, 255));
        let (w, h, pixels) = decode(&enface.png);
        assert_eq!((w, h), (40, 10));
        assert_eq!(pixels[0], (120 * 60 / 160) as u8);
        // The tip circle at its voxel's pixel centre, the ILM line at row 100, the target 30 rows below.
        assert!(bscan
            .annotations
            .iter()
            .any(|a| matches!(a, Annotation::Circle { centre, .. } if (centre[0] - 12.5).abs() < 1e-9 && (centre[1] - 130.5).abs() < 1e-9)));
        let lines: Vec<&Vec<[f64; 2]>> =
            bscan.annotations.iter().filter_map(|a| if let Annotation::Line { points, .. } = a { Some(points) } else { None }).collect();
        assert_eq!(lines.len(), 2, "ILM and target");
        assert!(lines[0].iter().all(|p| (p[1] - 100.5).abs() < 1e-9) && lines[1].iter().all(|p| (p[1] - 130.5).abs() < 1e-9));
        assert_eq!(lines[0].len(), 40);
    }

    #[test]
    fn a_volume_whose_data_does_not_match_its_dimensions_is_refused() {
        let mut volume = layered([4, 2, 8], [1e-5; 3], [0, 0, 0]);
        volume.data.pop();
        assert!(matches!(oct_images(&volume, &Overlay::default()), Err(OctImageError::Dimensions { .. })));
    }
}
