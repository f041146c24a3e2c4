//! The topmost contour of a B-scan (thesis §3.3.1): per column the first voxel of the filtered
//! binary image, found without materialising the image (see the parent module).

/// The filtered binary (3×3 median of the binary image, then 3×3 Gaussian 1-2-1 ≥ ½) for
/// column x at rows c−1 … c+3, from one read of the 5 × 9 binary neighbourhood. Returns the
/// first of those rows that is set.
///
/// The neighbourhood is held as five 9-bit masks (bit j: row c−3+j), so the medians are
/// population counts; fewer than five set voxels in it (an isolated speckle or noise voxel, the
/// commonest candidate) cannot make any median set.
#[inline]
fn first_filtered_near(bscan: &[u8], nx: usize, nz: usize, x: usize, c: usize, t: u8) -> Option<usize> {
    // Binary window: columns x−2..=x+2, rows c−3..=c+5 (clamped at the borders).
    let mut bin = [0u16; 5];
    let interior = c >= 3 && c + 6 <= nz;
    for (i, mask) in bin.iter_mut().enumerate() {
        let xx = (x as isize + i as isize - 2).clamp(0, nx as isize - 1) as usize;
        let col = &bscan[xx * nz..(xx + 1) * nz];
        if interior {
            for (j, &v) in col[c - 3..c + 6].iter().enumerate() {
                *mask |= ((v >= t) as u16) << j;
            }
        } else {
            for j in 0..9 {
                let zz = (c as isize + j as isize - 3).clamp(0, nz as isize - 1) as usize;
                *mask |= ((col[zz] >= t) as u16) << j;
            }
        }
    }
    if bin.iter().map(|m| m.count_ones()).sum::<u32>() < 5 {
        return None;
    }
    // Median (majority of 9) at columns x−1..=x+1 (i = 1..=3), rows c−2..=c+4 (j = 1..=7):
    // med[i] bit j.
    let mut med = [0u16; 5];
    for i in 1..=3 {
        for j in 1..=7 {
            let window = |m: u16| ((m >> (j - 1)) & 7).count_ones();
            let count = window(bin[i - 1]) + window(bin[i]) + window(bin[i + 1]);
            med[i] |= ((count >= 5) as u16) << j;
        }
    }
    if med[1] | med[2] | med[3] == 0 {
        return None;
    }
    const W: [u32; 3] = [1, 2, 1];
    for j in 2..=6 {
        let mut acc = 0;
        for di in 0..3 {
            for dj in 0..3 {
                acc += W[di] * W[dj] * ((med[1 + di] >> (j + dj - 1)) & 1) as u32;
            }
        }
        let z = c as isize + j as isize - 3;
        if acc >= 8 && z >= 0 && (z as usize) < nz {
            return Some(z as usize);
        }
    }
    None
}

/// Whether any byte of `word` is ≥ t (SWAR: eight bytes per test, no carries between bytes).
/// For t ≤ 128 a byte b < 128 gets bit 7 from b + (128 − t) iff b ≥ t, and bytes ≥ 128 are
/// caught by their own bit 7; for t > 128 the byte needs bit 7 and its low 7 bits ≥ t − 128.
#[inline]
pub(super) fn any_byte_at_least(word: u64, t: u8) -> bool {
    const L: u64 = 0x0101_0101_0101_0101;
    const H: u64 = 0x8080_8080_8080_8080;
    if t == 0 {
        return true;
    }
    if t <= 128 {
        ((word & !H).wrapping_add(L * (128 - t as u64)) | word) & H != 0
    } else {
        ((word & !H).wrapping_add(L * (256 - t as u64)) & word & H) != 0
    }
}

/// First index ≥ `from` with value ≥ t, testing 32 bytes at a time as four 64-bit words.
#[inline]
pub(super) fn first_at_least(col: &[u8], from: usize, t: u8) -> Option<usize> {
    let tail = col.get(from..)?;
    let mut chunks = tail.chunks_exact(32);
    let mut base = from;
    for chunk in &mut chunks {
        let hit = chunk.chunks_exact(8).any(|w| {
            let mut bytes = [0u8; 8];
            bytes.copy_from_slice(w);
            any_byte_at_least(u64::from_le_bytes(bytes), t)
        });
        if hit {
            return chunk.iter().position(|&v| v >= t).map(|k| base + k);
        }
        base += 32;
    }
    chunks.remainder().iter().position(|&v| v >= t).map(|k| base + k)
}

/// Topmost filtered-contour depth (voxels) of column x, searching from depth `from` through at
/// most `max_candidates` above-threshold voxels.
#[inline]
pub(super) fn topmost_in_column(bscan: &[u8], nx: usize, nz: usize, x: usize, mut from: usize, t: u8, max_candidates: usize) -> Option<u32> {
    let col = &bscan[x * nz..(x + 1) * nz];
    for _ in 0..max_candidates {
        let c = first_at_least(col, from, t)?;
        if let Some(z) = first_filtered_near(bscan, nx, nz, x, c, t) {
            return Some(z as u32);
        }
        from = c + 1;
    }
    None
}

/// Deepest row of the filtered binary's run that starts at row `top` of column x, followed at
/// most `max_rows` down: the lower edge of the bright band whose upper edge the topmost contour
/// found. A mirror ghost is the A-scan reflected about zero delay, so its lower edge is the
/// conjugate of the surface's own rising edge (the band's tail lies above it).
pub fn band_lower_edge(bscan: &[u8], nx: usize, nz: usize, x: usize, top: usize, t: u8, max_rows: usize) -> usize {
    let set = |z: usize| first_filtered_near(bscan, nx, nz, x, z + 1, t) == Some(z);
    let mut z = top;
    while z + 1 < nz && z - top < max_rows && set(z + 1) {
        z += 1;
    }
    z
}

/// Topmost filtered-contour depth (voxels) of every column of one B-scan, coarse to fine: every
/// `COARSE`-th column is scanned from the top; a column between two coarse ones starts
/// `margin` voxels above the shallower of their surfaces. Any contour group wide enough to be
/// fitted (≥ `COARSE` columns) contains a coarse column, and inside a group neighbouring columns
/// differ by at most the group step, so with `margin` ≥ `COARSE` × step nothing fittable is
/// missed — while the vitreous above the surface (most of the voxels) is read for a quarter of
/// the columns only.
pub fn topmost_contour(bscan: &[u8], nx: usize, nz: usize, t: u8, margin: usize, out: &mut Vec<Option<u32>>) {
    const COARSE: usize = 4;
    out.clear();
    out.resize(nx, None);
    let last = nx.saturating_sub(1);
    for x in (0..nx).step_by(COARSE).chain(std::iter::once(last)) {
        out[x] = topmost_in_column(bscan, nx, nz, x, 0, t, usize::MAX);
    }
    for x in 0..nx {
        if x % COARSE == 0 || x == last {
            continue;
        }
        let left = x - x % COARSE;
        let right = (left + COARSE).min(last);
        let start = match (out[left], out[right]) {
            (Some(a), Some(b)) => (a.min(b) as usize).saturating_sub(margin),
            (Some(a), None) | (None, Some(a)) => (a as usize).saturating_sub(margin),
            (None, None) => 0,
        };
        out[x] = topmost_in_column(bscan, nx, nz, x, start, t, usize::MAX);
    }
}

/// Topmost filtered-contour depth (voxels) of the columns `x0..=x1` of one B-scan only, each
/// scanned from the top (for a few columns where the full coarse-to-fine pass would be waste).
pub fn topmost_columns(bscan: &[u8], nx: usize, nz: usize, t: u8, x0: usize, x1: usize, out: &mut Vec<Option<u32>>) {
    out.clear();
    out.resize(nx, None);
    for (x, o) in out.iter_mut().enumerate().take(x1.min(nx.saturating_sub(1)) + 1).skip(x0) {
        *o = topmost_in_column(bscan, nx, nz, x, 0, t, usize::MAX);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The filter written out voxel by voxel (the definition `first_filtered_near` computes).
    fn first_filtered_near_by_definition(bscan: &[u8], nx: usize, nz: usize, x: usize, c: usize, t: u8) -> Option<usize> {
        let at = |i: isize, j: isize| -> u32 {
            let xx = (x as isize + i).clamp(0, nx as isize - 1) as usize;
            let zz = (c as isize + j).clamp(0, nz as isize - 1) as usize;
            (bscan[xx * nz + zz] >= t) as u32
        };
        // Window rows j are relative to c; the clamping is of the binary window's own rows.
        let median = |i: isize, j: isize| -> u32 {
            let count: u32 = (-1..=1).flat_map(|di| (-1..=1).map(move |dj| (di, dj))).map(|(di, dj)| at(i + di, j + dj)).sum();
            (count >= 5) as u32
        };
        const W: [u32; 3] = [1, 2, 1];
        for j in -1..=3isize {
            let acc: u32 =
                (0..3).flat_map(|di| (0..3).map(move |dj| (di, dj))).map(|(di, dj)| W[di] * W[dj] * median(di as isize - 1, j + dj as isize - 1)).sum();
            let z = c as isize + j;
            if acc >= 8 && z >= 0 && (z as usize) < nz {
                return Some(z as usize);
            }
        }
        None
    }

    /// On random B-scans of every density, at every column and candidate row (borders
    /// included), the mask form gives the definition's answer.
    #[test]
    fn the_mask_filter_is_the_filter_by_definition() {
        let mut rng = crate::geometry::SplitMix64::new(41);
        for density in [0.05, 0.3, 0.5, 0.7, 0.95] {
            let (nx, nz) = (9, 24);
            let bscan: Vec<u8> = (0..nx * nz).map(|_| if (rng.next_u64() % 1000) as f64 / 1000.0 < density { 200 } else { 10 }).collect();
            for x in 0..nx {
                for c in 0..nz {
                    assert_eq!(
                        first_filtered_near(&bscan, nx, nz, x, c, 100),
                        first_filtered_near_by_definition(&bscan, nx, nz, x, c, 100),
                        "density {density}, x {x}, c {c}"
                    );
                }
            }
        }
    }
}
