#!/usr/bin/env python3
"""Peer implementation of the needle-localization chain of SPEC §5 (thesis §3.3, §4.3.2) with the
libraries the thesis used: OpenCV for the 2-D per-B-scan stages and Open3D for the 3-D ones.

Why it exists: SPEC §12 asks the Rust pipeline to be >= 20x faster than "the OpenCV/Open3D chain"
on the same volumes; this file is that chain, written the way a careful Python user of these
libraries would write it (vectorised NumPy where the libraries have no primitive, no Python loop
over pixels), so that the ratio measures the pipelines and not a strawman.

Chain per volume (all lengths in mm):
  1. per B-scan: adaptive threshold (cv2.adaptiveThreshold, mean, block 51, pixel > mean + C),
     median (5) then Gaussian (5x5) filter and re-binarisation;
  2. per B-scan: external contours (cv2.findContours); each contour's topmost points per column
     (the "column scan top to bottom"), split at depth steps > 20 um; ellipse fit (cv2.fitEllipse)
     with the minor-axis filter (0.4 d < m_e < 1.5 d), the reflection filter (top edge not at the
     top of the range) and the arc opening downward; bounding boxes;
  3. point cloud (x, y, z, vote) -> Open3D voxel grid (20 um) -> Open3D DBSCAN (eps 50 um,
     min_points 1, i.e. Euclidean clustering); needle = cluster with the most votes; visual tip =
     centroid of the cluster in its first B-scan at the tip end;
  4. axis: box centres (top middle + r down, Eq. 3.2) -> RANSAC line (0.05 mm);
  5. pose: Open3D point-to-point ICP of a sampled CAD needle (mantle with the bevel cut) against
     the needle points cropped behind the visual tip, from the initial guess "CAD tip at the
     visual tip, CAD axis on the RANSAC axis"; tip = transformed CAD tip;
  6. depth: ILM z under the tip = median z of the retina points within 60 um laterally.

Usage: localize_peer.py DIR [RUNS] [needle_diameter_mm]   (prints per-stage medians, accuracy
vs the sidecar ground truth, and a final `RESULT {json}` line for run.sh).
"""
import glob
import json
import os
import sys
import time

import cv2
import nibabel as nib
import numpy as np
import open3d as o3d

LEAF = 0.020
CLUSTER_EPS = 0.050
MAX_STEP = 0.020
MIN_COLUMNS = 6
RANSAC_T = 0.05
REFLECTION_MARGIN = 0.010


def load(path):
    img = nib.load(path)
    vol = np.asarray(img.dataobj, dtype=np.uint8)  # (x, y, z)
    zooms = [float(z) for z in img.header.get_zooms()[:3]]  # mm
    side = path[: -len(".nii")] + ".json"
    with open(side) as f:
        meta = json.load(f)
    return vol, zooms, meta


def segment(vol, zooms, d):
    """Stages 1-2 over every B-scan. Returns per-B-scan top points and accepted boxes."""
    nx, ny, nz = vol.shape
    sx, sy, sz = zooms
    pts, votes, bscans, boxes = [], [], [], []
    t_filter = 0.0
    t_contour = 0.0
    for y in range(ny):
        t0 = time.perf_counter()
        img = np.ascontiguousarray(vol[:, y, :].T)  # rows z, cols x
        binary = cv2.adaptiveThreshold(img, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, 51, -40)
        binary = cv2.medianBlur(binary, 5)
        binary = cv2.GaussianBlur(binary, (5, 5), 0)
        _, binary = cv2.threshold(binary, 127, 255, cv2.THRESH_BINARY)
        t1 = time.perf_counter()
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for c in contours:
            c = c[:, 0, :]  # (x, z) pixel
            if len(c) < MIN_COLUMNS:
                continue
            # topmost point per column
            order = np.lexsort((c[:, 1], c[:, 0]))
            c = c[order]
            first = np.ones(len(c), bool)
            first[1:] = c[1:, 0] != c[:-1, 0]
            top = c[first]
            # split at depth steps
            steps = np.abs(np.diff(top[:, 1])) * sz > MAX_STEP
            gaps = np.diff(top[:, 0]) > 1
            cuts = np.flatnonzero(steps | gaps) + 1
            for g in np.split(top, cuts):
                xs = g[:, 0] * sx
                zs = g[:, 1] * sz
                vote = False
                width = (g[-1, 0] - g[0, 0] + 1) * sx
                if len(g) >= MIN_COLUMNS and width < 3.0 * d:
                    (cx, cz), (a, b), _ = cv2.fitEllipse(np.column_stack([xs, zs]).astype(np.float32))
                    m_e = min(a, b)
                    z_top = zs.min()
                    if 0.4 * d < m_e < 1.5 * d and z_top > REFLECTION_MARGIN and cz > zs.mean():
                        vote = True
                        boxes.append((y, xs.min(), xs.max(), z_top))
                pts.append(np.column_stack([xs, np.full(len(g), y * sy), zs]))
                votes.append(np.full(len(g), vote))
                bscans.append(np.full(len(g), y))
        t_contour += time.perf_counter() - t1
        t_filter += t1 - t0
    if pts:
        return np.vstack(pts), np.concatenate(votes), np.concatenate(bscans), boxes, t_filter, t_contour
    return np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0, int), boxes, t_filter, t_contour


def ransac_line(p, threshold, iters=300, seed=0):
    rng = np.random.default_rng(seed)
    best = None
    n = len(p)
    for _ in range(iters):
        i, j = rng.choice(n, 2, replace=False)
        d = p[j] - p[i]
        norm = np.linalg.norm(d)
        if norm < 1e-9:
            continue
        d /= norm
        w = p - p[i]
        dist = np.linalg.norm(w - np.outer(w @ d, d), axis=1)
        inl = dist < threshold
        if best is None or inl.sum() > best.sum():
            best = inl
    q = p[best]
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c)
    return c, vt[0]


def cad_needle(d, bevel_deg, length):
    """Sampled CAD cloud in the needle frame, the part OCT sees from above: sharp point at the
    origin, +X toward the base, +Z down (deeper), bevel face toward -Z (the microscope, roll 0):
    the upper half of the mantle behind the bevel cut, and the bevel face itself."""
    r = d / 2.0
    tanb = np.tan(np.radians(bevel_deg))
    step = 0.005
    s = np.arange(0.0, length, step)
    th = np.radians(np.arange(90.0, 270.1, 3.0))  # upper half: cos(th) <= 0
    S, T = np.meshgrid(s, th)
    y = r * np.sin(T)
    z = r * np.cos(T)  # z = +r is the bottom line through the sharp point
    h = r - z  # height above the bottom line: 0 .. 2r
    keep = S >= h / tanb
    mantle = np.column_stack([S[keep], y[keep], z[keep] - r])
    # bevel face: height h = S tan(b) above the bottom line, chord half-width at that height
    sf = np.arange(0.0, 2 * r / tanb, step)
    yy = np.arange(-r, r + step / 2, step)
    SF, YY = np.meshgrid(sf, yy)
    hf = SF * tanb
    inside = np.abs(YY) <= np.sqrt(np.clip(r * r - (r - hf) ** 2, 0.0, None))
    face = np.column_stack([SF[inside], YY[inside], -hf[inside]])
    return np.vstack([mantle, face])


def frame_from_axis(n):
    """Rotation whose columns map the CAD frame (X back along the needle, Z down) onto O."""
    x = -n / np.linalg.norm(n)  # CAD +X = toward the base
    down = np.array([0.0, 0.0, 1.0])
    z = down - x * (x @ down)
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def localize(vol, zooms, d, bevel_deg):
    t = {}
    t0 = time.perf_counter()
    pts, votes, bscans, boxes, t_filter, t_contour = segment(vol, zooms, d)
    t["threshold_median_gauss"] = t_filter * 1e3
    t["contours_ellipses"] = t_contour * 1e3
    if len(boxes) < 4:
        t["total"] = (time.perf_counter() - t0) * 1e3
        return None, t
    t1 = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    colors = np.zeros((len(pts), 3))
    colors[:, 0] = votes
    colors[:, 1] = bscans / max(1, vol.shape[1])
    pcd.colors = o3d.utility.Vector3dVector(colors)
    down = pcd.voxel_down_sample(LEAF)
    t2 = time.perf_counter()
    labels = np.asarray(down.cluster_dbscan(eps=CLUSTER_EPS, min_points=1))
    t3 = time.perf_counter()
    dpts = np.asarray(down.points)
    dcol = np.asarray(down.colors)
    voted = dcol[:, 0] > 0
    if not voted.any():
        t["total"] = (time.perf_counter() - t0) * 1e3
        return None, t
    counts = np.bincount(labels[voted & (labels >= 0)])
    needle_label = int(np.argmax(counts))
    needle = dpts[labels == needle_label]
    retina = dpts[labels != needle_label]
    # tip end: the end of the cluster (in y) that is deeper
    ys = needle[:, 1]
    lo = needle[ys <= ys.min() + zooms[1] * 0.5]
    hi = needle[ys >= ys.max() - zooms[1] * 0.5]
    first = lo if lo[:, 2].mean() > hi[:, 2].mean() else hi
    visual_tip = first.mean(axis=0)
    t["voxel_grid"] = (t2 - t1) * 1e3
    t["dbscan"] = (t3 - t2) * 1e3
    # axis
    t4 = time.perf_counter()
    r = d / 2.0
    centres = np.array([[0.5 * (b[1] + b[2]), b[0] * zooms[1], b[3] + r] for b in boxes])
    c, n = ransac_line(centres, RANSAC_T)
    # orient base -> tip: toward the visual tip
    if (visual_tip - c) @ n < 0:
        n = -n
    t5 = time.perf_counter()
    t["ransac_line"] = (t5 - t4) * 1e3
    # ICP: CAD tip at the visual tip (shifted by r so the sharp point sits under the top surface)
    p_v = c + n * ((visual_tip - c) @ n)
    R = frame_from_axis(n)
    tip0 = p_v + R[:, 2] * r  # sharp point underneath the axis
    bevel_len = d / np.tan(np.radians(bevel_deg))
    cad = cad_needle(d, bevel_deg, bevel_len + 2 * d)
    # crop the OCT needle points behind the visual tip (plane Γ)
    s = (p_v - needle) @ n
    crop = needle[(s >= -0.06) & (s <= bevel_len + d)]
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cad))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(crop))
    init = np.eye(4)
    init[:3, :3] = R
    init[:3, 3] = tip0
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, 0.05, init, o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50))
    T = reg.transformation
    tip = T[:3, 3]
    t6 = time.perf_counter()
    t["icp"] = (t6 - t5) * 1e3
    # depth under the tip: plane z = a + b x + c y through the retina points within 0.3 mm
    # laterally (the needle's shadow leaves a hole right under the tip)
    lat = np.hypot(retina[:, 0] - tip[0], retina[:, 1] - tip[1])
    near = retina[(lat < 0.3) & (retina[:, 2] > tip[2])]
    if len(near):
        # the ILM is the topmost surface of each column (inner retinal layers form contours too)
        key = np.round(near[:, 0] / LEAF).astype(np.int64) * 100003 + np.round(near[:, 1] / LEAF).astype(np.int64)
        order = np.lexsort((near[:, 2], key))
        k = key[order]
        first = np.ones(len(k), bool)
        first[1:] = k[1:] != k[:-1]
        near = near[order][first]
    if len(near) >= 3:
        A = np.column_stack([np.ones(len(near)), near[:, 0] - tip[0], near[:, 1] - tip[1]])
        coef, *_ = np.linalg.lstsq(A, near[:, 2], rcond=None)
        depth = tip[2] - coef[0]
    else:
        depth = float("nan")
    t["depth"] = (time.perf_counter() - t6) * 1e3
    t["total"] = (time.perf_counter() - t0) * 1e3
    return (tip, depth, visual_tip), t


def main():
    d_dir = sys.argv[1]
    runs = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    d = float(sys.argv[3]) if len(sys.argv) > 3 else 0.31
    bevel = 15.0
    files = sorted(glob.glob(os.path.join(d_dir, "*.nii")))
    if not files:
        sys.exit(f"no .nii volumes in {d_dir}")
    per_file = []
    tip_err, depth_err, vis_err, rejected = [], [], [], 0
    for f in files:
        vol, zooms, meta = load(f)
        gt = meta["ground_truth"]
        truth_tip = np.array(gt["tip"]) * 1e3
        truth_depth = (gt["tip"][2] - gt["ilm_z_at_tip"]) * 1e3
        times = []
        res = None
        for _ in range(runs):
            res, t = localize(vol, zooms, d, bevel)
            times.append(t)
        times.sort(key=lambda t: t["total"])
        per_file.append(times[len(times) // 2])
        if res is None:
            rejected += 1
            print(f"{f}: needle not found")
            continue
        tip, depth, vt = res
        tip_err.append(np.linalg.norm(tip - truth_tip) * 1e3)
        vis_err.append(np.linalg.norm(vt - truth_tip) * 1e3)
        if np.isfinite(depth):
            depth_err.append(abs(depth - truth_depth) * 1e3)
    stages = ["threshold_median_gauss", "contours_ellipses", "voxel_grid", "dbscan", "ransac_line", "icp", "depth", "total"]
    med = {s: float(np.median([t[s] for t in per_file if s in t])) for s in stages if any(s in t for t in per_file)}
    print(f"Python peer (OpenCV {cv2.__version__}, Open3D {o3d.__version__}): {len(files)} volumes x {runs} runs")
    for s, v in med.items():
        print(f"  {s:<24} {v:9.1f} ms (median over volumes)")
    stat = lambda v: (float(np.mean(v)), float(np.max(v))) if v else (float("nan"), float("nan"))
    tm, tx = stat(tip_err)
    dm, dx = stat(depth_err)
    vm, vx = stat(vis_err)
    print(f"  accuracy: tip mean {tm:.2f} um, max {tx:.2f} um; depth mean {dm:.2f} um, max {dx:.2f} um; "
          f"visual tip mean {vm:.2f} um; not found {rejected}/{len(files)}")
    print("RESULT " + json.dumps({"volumes": len(files), "runs": runs, "stages_ms": med, "tip_mean_um": tm, "tip_max_um": tx,
                                  "depth_mean_um": dm, "depth_max_um": dx, "visual_mean_um": vm, "rejected": rejected}))


if __name__ == "__main__":
    main()
