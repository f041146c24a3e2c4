//! One B-scan's contour groups (thesis §3.3.1, §4.3.2): the connected runs of its topmost
//! contour, an ellipse per group with the filters of Eq. 3.1, the accepted groups' boxes.

use super::contour::{band_lower_edge, topmost_contour};
use super::{BoundingBox, BscanStats, SegmentationOptions, SurfacePoint};
use crate::geometry::{fit_ellipse, Ellipse};
use crate::volume::Volume;
use nalgebra::Vector3;
use std::cmp::Ordering;

/// Result of one B-scan.
pub(super) struct BscanResult {
    pub points: Vec<SurfacePoint>,
    pub boxes: Vec<BoundingBox>,
    /// Contour groups dropped as the mirror ghost of a needle above the range.
    pub mirror_ghosts: usize,
    /// Those groups mirrored back above the range (see [`mirrored_ghost`]): their points (voted)
    /// and boxes, the boxes' `first_point` indexing `ghost_points`.
    pub ghost_points: Vec<SurfacePoint>,
    pub ghost_boxes: Vec<BoundingBox>,
    /// Indices (ascending) of `points` that lie on a ghost's flank, mirrored back among
    /// `ghost_points` too: left out with the ghosts mirrored back.
    pub ghost_flank: Vec<u32>,
}

/// Segment B-scan `y`: its topmost contour cut into contour groups, an ellipse fitted to each group
/// wide enough; the points of every group (voted when the group is accepted) and the accepted
/// groups' boxes, in raw coordinates. A needle-sized arc that opens upward is the mirror ghost of
/// a needle above the range: dropped from the points, and kept mirrored back apart.
pub(super) fn segment_bscan(volume: &Volume, y: usize, stats: BscanStats, opts: &SegmentationOptions) -> BscanResult {
    let [nx, _, nz] = volume.dims;
    let [sx, sy, sz] = volume.voxel_size;
    let bscan = volume.bscan(y);
    let mut top = Vec::with_capacity(nx);
    let max_step = (opts.max_contour_step / sz).max(opts.max_contour_slope * sx / sz).max(1.0);
    topmost_contour(bscan, nx, nz, stats.threshold, (4.0 * max_step).ceil() as usize + 4, &mut top);
    let top_rows = (opts.reflection_margin / sz).ceil();
    let mut out = BscanResult {
        points: Vec::with_capacity(nx),
        boxes: Vec::new(),
        mirror_ghosts: 0,
        ghost_points: Vec::new(),
        ghost_boxes: Vec::new(),
        ghost_flank: Vec::new(),
    };
    let mut column = vec![ColumnKind::Empty; nx];
    let mut point_at = vec![u32::MAX; nx];
    let mut fit_buf: Vec<[f64; 2]> = Vec::with_capacity(nx);
    let lower_edge_rows = (opts.minor_axis_min / sz).ceil() as usize;
    let lower_edge = |xx: usize, z: u32| band_lower_edge(bscan, nx, nz, xx, z as usize, stats.threshold, lower_edge_rows);
    let mut x = 0;
    while x < nx {
        if top[x].is_none() {
            x += 1;
            continue;
        }
        let (start, end) = (x, group_end(&top, x, max_step, top_rows));
        x = end;
        fit_buf.clear();
        fit_buf.extend((start..end).filter_map(|xx| top[xx].map(|z| [xx as f64 * sx, z as f64 * sz])));
        match classify_group(&fit_buf, sx, opts) {
            Group::MirrorGhost => {
                out.mirror_ghosts += 1;
                column[start..end].fill(ColumnKind::Ghost);
                let lower = (start..end).filter_map(|xx| top[xx].map(|z| (xx, lower_edge(xx, z))));
                if let Some(b) = mirrored_ghost(lower, y, volume.voxel_size, out.ghost_points.len(), &mut fit_buf, opts) {
                    out.ghost_points.extend(fit_buf.iter().map(|p| SurfacePoint {
                        position: Vector3::new(p[0], y as f64 * sy, p[1]),
                        vote: true,
                        bscan: y as u32,
                    }));
                    out.ghost_boxes.push(b);
                }
            }
            group => {
                let first_point = out.points.len();
                let vote = matches!(group, Group::Needle(_));
                for (xx, z) in (start..end).filter_map(|xx| top[xx].map(|z| (xx, z))) {
                    point_at[xx] = out.points.len() as u32;
                    column[xx] = if vote { ColumnKind::Needle } else { ColumnKind::Other };
                    out.points.push(SurfacePoint { position: Vector3::new(xx as f64 * sx, y as f64 * sy, z as f64 * sz), vote, bscan: y as u32 });
                }
                if let Group::Needle(ellipse) = group {
                    let (z_top, z_bottom) = fit_buf.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p[1]), a.1.max(p[1])));
                    let (x_min, x_max) = (start as f64 * sx, (end - 1) as f64 * sx);
                    out.boxes.push(BoundingBox { bscan: y, y: y as f64 * sy, x_min, x_max, z_top, z_bottom, ellipse, first_point });
                }
            }
        }
    }
    // The ghost's steep flanks down to zero delay: mirrored back as unvoted points, so that the
    // mirrored ghost meets the needle where the range shows it directly.
    for xx in ghost_flank_columns(&top, &column, 4.0 * max_step, top_rows) {
        if let Some(z) = top[xx] {
            out.ghost_flank.push(point_at[xx]);
            let z_low = lower_edge(xx, z);
            out.ghost_points.push(SurfacePoint { position: Vector3::new(xx as f64 * sx, y as f64 * sy, -(z_low as f64) * sz), vote: false, bscan: y as u32 });
        }
    }
    out
}

/// What a column's topmost contour belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ColumnKind {
    Empty,
    Ghost,
    Needle,
    Other,
}

/// A contour group judged by its ellipse (Eq. 3.1).
enum Group {
    /// Accepted: the needle's top arc.
    Needle(Ellipse),
    /// A needle-sized arc that opens upward.
    MirrorGhost,
    /// Anything else: the retina, specks, an arc at the top of the range.
    Other,
}

/// The end (exclusive) of the contour group that starts at column `start`: the connected run of
/// topmost pixels, neighbours at most `max_step` rows apart. A group that has climbed to the top
/// of the range (`top_rows`) also ends where its contour leaves it downward: there a needle
/// crossing the top of the range meets its own mirror ghost (the contour falls to zero delay
/// along the ghost and rises from it along the needle seen directly), and the two halves are
/// judged apart.
fn group_end(top: &[Option<u32>], start: usize, max_step: f64, top_rows: f64) -> usize {
    let first = top[start].map_or(0.0, |z| z as f64);
    let mut prev = first;
    let mut end = start + 1;
    while end < top.len() {
        match top[end] {
            Some(z) if (z as f64 - prev).abs() <= max_step && !(prev <= top_rows && z as f64 > prev && first > prev) => {
                prev = z as f64;
                end += 1;
            }
            _ => break,
        }
    }
    end
}

/// Judge a contour group's points (x, z in metres) by the filters of Eq. 3.1.
fn classify_group(points: &[[f64; 2]], sx: f64, opts: &SegmentationOptions) -> Group {
    let width = points.len() as f64 * sx;
    if points.len() < opts.min_group_columns || width >= 2.0 * opts.minor_axis_max {
        return Group::Other;
    }
    let Some(arc) = NeedleArc::fit(points, opts) else { return Group::Other };
    let z_top = points.iter().map(|p| p[1]).fold(f64::MAX, f64::min);
    // The mirror ghost of a needle above the imaging range (thesis Fig. 3.1b) is the needle's top
    // arc upside down: a needle-sized arc that opens upward. It is an artefact, neither needle nor
    // retina: left out of the cloud, so that the needle's cluster does not grow along it into the
    // retina where the ghost, deeper in the B-scans farther from the tip, reaches the ILM.
    match arc.opening {
        Ordering::Less => Group::MirrorGhost,
        Ordering::Greater if z_top > opts.reflection_margin => Group::Needle(arc.ellipse),
        _ => Group::Other,
    }
}

/// A contour group's ellipse that passes the minor-axis filter of Eq. 3.1, and which way the
/// arc opens: the ellipse's centre below the points' mean depth (`Greater`, the top of the
/// ellipse, as a needle's half-ellipse is), above it (`Less`, upside down) or level.
struct NeedleArc {
    ellipse: Ellipse,
    opening: Ordering,
}

impl NeedleArc {
    /// The arc of `points` (x, z in metres), or None when no ellipse fits or it is not
    /// needle-sized (m_t > m_e > the lower bound that rejects noise specks).
    fn fit(points: &[[f64; 2]], opts: &SegmentationOptions) -> Option<Self> {
        let ellipse = fit_ellipse(points)?;
        let m_e = 2.0 * ellipse.semi_minor;
        let mean_z = points.iter().map(|p| p[1]).sum::<f64>() / points.len() as f64;
        let opening = ellipse.center[1].partial_cmp(&mean_z).unwrap_or(Ordering::Equal);
        (m_e < opts.minor_axis_max && m_e > opts.minor_axis_min).then_some(Self { ellipse, opening })
    }
}

/// The columns of a mirror ghost's flanks: from each end of a ghost group, the run of columns
/// whose contour climbs monotonically (steps of at most `max_step` rows) to the top of the range
/// (`top_rows`), where the needle crosses it. A flank that does not reach the top is not one.
/// Ascending, each column once.
fn ghost_flank_columns(top: &[Option<u32>], column: &[ColumnKind], max_step: f64, top_rows: f64) -> Vec<usize> {
    let nx = top.len();
    let mut flank = Vec::new();
    for x in 0..nx {
        if column[x] != ColumnKind::Ghost {
            continue;
        }
        for dir in [-1isize, 1] {
            let next = x as isize + dir;
            if next < 0 || next as usize >= nx || column[next as usize] == ColumnKind::Ghost {
                continue;
            }
            let mut prev = top[x].map_or(f64::MAX, |z| z as f64);
            let mut run = Vec::new();
            let mut c = next;
            while c >= 0 && (c as usize) < nx && column[c as usize] == ColumnKind::Other {
                let Some(z) = top[c as usize].map(|z| z as f64) else { break };
                if z > prev || prev - z > max_step {
                    break;
                }
                run.push(c as usize);
                prev = z;
                if z <= top_rows {
                    flank.extend_from_slice(&run);
                    break;
                }
                c += dir;
            }
        }
    }
    // Two flanks may climb to the same crossing.
    flank.sort_unstable();
    flank.dedup();
    flank
}

/// A mirror ghost's group mirrored back to where the needle is (thesis Fig. 3.1b): the conjugate
/// image of a surface at depth −d lies at +d with its band reflected, so each column's lower
/// band edge `(x, z)` (voxels) is the needle's top surface at depth −z. Returns the box of the
/// mirrored arc, which must again pass the minor-axis filter and open downward, and leaves its
/// points (x, z in metres) in `fit_buf`.
fn mirrored_ghost(
    lower_edges: impl Iterator<Item = (usize, usize)>,
    y: usize,
    voxel_size: [f64; 3],
    first_point: usize,
    fit_buf: &mut Vec<[f64; 2]>,
    opts: &SegmentationOptions,
) -> Option<BoundingBox> {
    let [sx, sy, sz] = voxel_size;
    fit_buf.clear();
    fit_buf.extend(lower_edges.map(|(x, z)| [x as f64 * sx, -(z as f64) * sz]));
    let arc = NeedleArc::fit(fit_buf, opts).filter(|a| a.opening == Ordering::Greater)?;
    let (x_min, x_max) = fit_buf.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p[0]), a.1.max(p[0])));
    let (z_top, z_bottom) = fit_buf.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p[1]), a.1.max(p[1])));
    Some(BoundingBox { bscan: y, y: y as f64 * sy, x_min, x_max, z_top, z_bottom, ellipse: arc.ellipse, first_point })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A contour group ends where its contour leaves the top of the range downward, whatever
    /// its step; elsewhere it ends at a step larger than allowed.
    #[test]
    fn a_group_ends_where_its_contour_leaves_the_top_of_the_range() {
        let top: Vec<Option<u32>> = [30, 20, 10, 4, 0, 0, 3, 12, 25, 60, 62].iter().map(|&z| Some(z)).collect();
        assert_eq!(group_end(&top, 0, 15.0, 5.0), 6);
        assert_eq!(group_end(&top, 6, 15.0, 5.0), 9);
        assert_eq!(group_end(&top, 9, 15.0, 5.0), 11);
        // Never at the top of the range: a step within bounds continues the group.
        let low: Vec<Option<u32>> = [30, 20, 10, 12, 25].iter().map(|&z| Some(z)).collect();
        assert_eq!(group_end(&low, 0, 15.0, 5.0), 5);
    }

    /// A ghost's flank is the monotone climb from its end to the top of the range; a climb that
    /// stops short of the top, or columns of another kind, are not.
    #[test]
    fn a_ghost_flank_climbs_to_the_top_of_the_range() {
        use ColumnKind::{Empty, Ghost, Needle, Other};
        let top: Vec<Option<u32>> = [90, 80, 100, 110, 100, 60, 30, 2, 95, 90, 100, 95, 85].iter().map(|&z| Some(z)).collect();
        let kind = [Other, Other, Ghost, Ghost, Ghost, Other, Other, Other, Other, Other, Ghost, Other, Needle];
        assert_eq!(ghost_flank_columns(&top, &kind, 50.0, 5.0), vec![5, 6, 7]);
        let mut kind = kind;
        kind[6] = Empty;
        assert!(ghost_flank_columns(&top, &kind, 50.0, 5.0).is_empty());
    }
}
