//! RetinaNet's anchors (Lin et al., the detector of thesis §6.3.2) on the ROI's input grid: per
//! pyramid level a grid of boxes of `ANCHOR_RATIOS.len() × ANCHOR_SCALES.len()` shapes, the
//! matching of anchors to the ground-truth box (IoU ≥ 0.5 positive, < 0.4 background, the best
//! anchor always positive) and the box encoding that the box subnet regresses.

use super::{INPUT_H, INPUT_W, PYRAMID_STRIDES};

/// Height-to-width ratios of the anchors: the needle's cross-section is round, the bevelled
/// tip's a flat spot, a shaft cut at a slant a tall oval.
pub const ANCHOR_RATIOS: [f32; 3] = [0.5, 1.0, 2.0];
/// Anchor sizes relative to the level's base size (twice its stride).
pub const ANCHOR_SCALES: [f32; 2] = [1.0, std::f32::consts::SQRT_2];
/// Anchors per grid cell.
pub const ANCHORS_PER_CELL: usize = ANCHOR_RATIOS.len() * ANCHOR_SCALES.len();
/// IoU at or above which an anchor is trained as the object, below which as background.
pub const POSITIVE_IOU: f32 = 0.5;
pub const NEGATIVE_IOU: f32 = 0.4;
/// Scaling of the encoded offsets (centre, log size), as in Faster R-CNN and RetinaNet.
const ENCODING_SCALE: [f32; 4] = [0.1, 0.1, 0.2, 0.2];

/// A box on the input grid: [x_min, y_min, x_max, y_max] in input pixels (y is depth).
pub type GridBox = [f32; 4];

/// Cells per pyramid level (width, height) for the input grid.
pub fn level_dims() -> Vec<(usize, usize)> {
    PYRAMID_STRIDES.iter().map(|&s| (INPUT_W.div_ceil(s), INPUT_H.div_ceil(s))).collect()
}

/// All anchors in the order the network's outputs are flattened: level, row, column, shape.
pub fn anchors() -> Vec<GridBox> {
    let mut out = Vec::new();
    for (&stride, (w, h)) in PYRAMID_STRIDES.iter().zip(level_dims()) {
        let base = 2.0 * stride as f32;
        for row in 0..h {
            for col in 0..w {
                let (cx, cy) = ((col as f32 + 0.5) * stride as f32, (row as f32 + 0.5) * stride as f32);
                for ratio in ANCHOR_RATIOS {
                    for scale in ANCHOR_SCALES {
                        let (aw, ah) = (base * scale / ratio.sqrt(), base * scale * ratio.sqrt());
                        out.push([cx - 0.5 * aw, cy - 0.5 * ah, cx + 0.5 * aw, cy + 0.5 * ah]);
                    }
                }
            }
        }
    }
    out
}

pub fn box_iou(a: &GridBox, b: &GridBox) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

/// How an anchor is trained for one ROI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnchorTarget {
    Background,
    /// Between the two IoU thresholds: contributes no loss.
    Ignored,
    Object,
}

/// Targets of every anchor against the ROI's box (None: no needle in the ROI).
pub fn match_anchors(anchors: &[GridBox], truth: Option<&GridBox>) -> Vec<AnchorTarget> {
    let Some(truth) = truth else { return vec![AnchorTarget::Background; anchors.len()] };
    let ious: Vec<f32> = anchors.iter().map(|a| box_iou(a, truth)).collect();
    let best = ious.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i);
    ious.iter()
        .enumerate()
        .map(|(i, &iou)| {
            if iou >= POSITIVE_IOU || Some(i) == best {
                AnchorTarget::Object
            } else if iou < NEGATIVE_IOU {
                AnchorTarget::Background
            } else {
                AnchorTarget::Ignored
            }
        })
        .collect()
}

/// The box subnet's regression target of `truth` relative to `anchor`.
pub fn encode(anchor: &GridBox, truth: &GridBox) -> [f32; 4] {
    let (aw, ah) = (anchor[2] - anchor[0], anchor[3] - anchor[1]);
    let (ax, ay) = (anchor[0] + 0.5 * aw, anchor[1] + 0.5 * ah);
    let (tw, th) = ((truth[2] - truth[0]).max(0.5), (truth[3] - truth[1]).max(0.5));
    let (tx, ty) = (truth[0] + 0.5 * (truth[2] - truth[0]), truth[1] + 0.5 * (truth[3] - truth[1]));
    [(tx - ax) / aw / ENCODING_SCALE[0], (ty - ay) / ah / ENCODING_SCALE[1], (tw / aw).ln() / ENCODING_SCALE[2], (th / ah).ln() / ENCODING_SCALE[3]]
}

/// Inverse of [`encode`]: the box the subnet's output `delta` puts on `anchor`.
pub fn decode(anchor: &GridBox, delta: &[f32; 4]) -> GridBox {
    let (aw, ah) = (anchor[2] - anchor[0], anchor[3] - anchor[1]);
    let (ax, ay) = (anchor[0] + 0.5 * aw, anchor[1] + 0.5 * ah);
    let cx = ax + delta[0] * ENCODING_SCALE[0] * aw;
    let cy = ay + delta[1] * ENCODING_SCALE[1] * ah;
    // (Bounded: an untrained subnet must not produce an infinite box.)
    let w = aw * (delta[2] * ENCODING_SCALE[2]).clamp(-5.0, 5.0).exp();
    let h = ah * (delta[3] * ENCODING_SCALE[3]).clamp(-5.0, 5.0).exp();
    [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn anchor_count_matches_the_levels() {
        let cells: usize = level_dims().iter().map(|(w, h)| w * h).sum();
        assert_eq!(anchors().len(), cells * ANCHORS_PER_CELL);
    }

    #[test]
    fn every_box_gets_an_object_anchor_and_far_anchors_are_background() {
        let a = anchors();
        for truth in [[40.0, 20.0, 43.0, 22.0], [10.0, 10.0, 60.0, 60.0], [30.0, 30.0, 52.0, 52.0]] {
            let t = match_anchors(&a, Some(&truth));
            assert!(t.contains(&AnchorTarget::Object));
            let far = a.iter().zip(&t).filter(|(b, _)| box_iou(b, &truth) == 0.0);
            assert!(far.clone().count() > 0 && far.clone().all(|(_, t)| *t == AnchorTarget::Background));
        }
        assert!(match_anchors(&a, None).iter().all(|t| *t == AnchorTarget::Background));
    }

    proptest! {
        #[test]
        fn decode_inverts_encode(x in 0.0f32..90.0, y in 0.0f32..60.0, w in 1.0f32..50.0, h in 1.0f32..50.0, k in 0usize..100) {
            let a = anchors();
            let anchor = a[k * 29 % a.len()];
            let truth = [x, y, x + w, y + h];
            let back = decode(&anchor, &encode(&anchor, &truth));
            for i in 0..4 {
                prop_assert!((back[i] - truth[i]).abs() < 1e-2 * (1.0 + truth[i].abs()), "{back:?} vs {truth:?}");
            }
        }
    }
}
