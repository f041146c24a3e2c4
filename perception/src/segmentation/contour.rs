//! The topmost contour of a B-scan (thesis §3.3.1): per column the first voxel of the filtered
//! binary image, found without materialising the image (see the parent module).

/// The filtered binary (3×3 median of the binary image, then 3×3 Gaussian 1-2-1 ≥ ½) for
/// column x at rows c−1 … c+3, from one read of the 5 × 9 binary neighbourhood. Returns the
/// first of those rows that is set.
///
/// The neighbourhood is held as five 9-bit masks (bit j: row c−3+j), so the medians and the
/// Gaussian are bit-sliced sums over all the rows at once; fewer than five set voxels in it (an
/// isolated speckle or noise voxel, the commonest candidate) cannot make any median set.
#[inline]
fn first_filtered_near(bscan: &[u8], nx: usize, nz: usize, x: usize, c: usize, t: u8) -> Option<usize> {
    // Binary window: columns x−2..=x+2, rows c−3..=c+5 (clamped at the borders).
    let mut bin = [0u16; 5];
    let interior = c >= 3 && c + 6 <= nz;
    for (i, mask) in bin.iter_mut().enumerate() {
        let xx = (x as isize + i as isize - 2).clamp(0, nx as isize - 1) as usize;
        let col = &bscan[xx * nz..(xx + 1) * nz];
        if interior {
            *mask = at_least_mask9(&col[c - 3..c + 6], t);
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
    // Median (majority of 9) at columns x−1, x, x+1, rows c−2..=c+4 (bits 1..=7), all rows at once.
    let [left, centre, right] = [0, 1, 2].map(|i| majority_of_nine(bin[i], bin[i + 1], bin[i + 2]));
    if left | centre | right == 0 {
        return None;
    }
    // Gaussian 1-2-1 × 1-2-1 of the medians ≥ ½ at rows c−1..=c+3 (j = 2..=6), within the volume.
    let mut rows = gaussian_at_least_half(left, centre, right) & 0b111_1100;
    rows &= u16::MAX.checked_shl((3usize.saturating_sub(c)) as u32).unwrap_or(0);
    let last = (nz + 3).saturating_sub(c); // bits j < last have z = c + j − 3 < nz
    rows &= if last >= 16 { u16::MAX } else { (1u16 << last) - 1 };
    (rows != 0).then(|| c + rows.trailing_zeros() as usize - 3)
}

/// The per-row 3-sum of a column's binary mask as a 2-bit count (bit-sliced: low, high), row j
/// counting bits j−1, j, j+1.
#[inline]
fn vertical_three(m: u16) -> (u16, u16) {
    let (up, down) = (m << 1, m >> 1);
    (up ^ m ^ down, (up & m) | (down & (up ^ m)))
}

/// Rows (bits) where at least 5 of the 9 binary voxels of the 3 × 3 window centred on the
/// middle column `b` are set: bit-sliced sums of the three columns' vertical 3-sums.
#[inline]
fn majority_of_nine(a: u16, b: u16, c: u16) -> u16 {
    let ((a0, a1), (b0, b1), (c0, c1)) = (vertical_three(a), vertical_three(b), vertical_three(c));
    // a + b: 0..6 in (t2 t1 t0).
    let t0 = a0 ^ b0;
    let k0 = a0 & b0;
    let t1 = a1 ^ b1 ^ k0;
    let t2 = (a1 & b1) | (k0 & (a1 ^ b1));
    // + c: 0..9 in (u3 u2 u1 u0).
    let u0 = t0 ^ c0;
    let k1 = t0 & c0;
    let u1 = t1 ^ c1 ^ k1;
    let k2 = (t1 & c1) | (k1 & (t1 ^ c1));
    let (u2, u3) = (t2 ^ k2, t2 & k2);
    (u3 | (u2 & (u1 | u0))) & 0b1111_1110
}

/// Rows (bits) where the 1-2-1 × 1-2-1 Gaussian (weights summing to 16) of the three median
/// columns reaches 8: bit-sliced vertical sums (0..4), then left + 2 · middle + right (0..16).
#[inline]
fn gaussian_at_least_half(left: u16, middle: u16, right: u16) -> u16 {
    let vertical = |m: u16| {
        let (up, down) = (m << 1, m >> 1);
        let (p0, p1) = (up ^ down, up & down);
        (p0, p1 ^ m, p1 & m)
    };
    let ((a0, a1, a2), (w0, w1, w2), (b0, b1, b2)) = (vertical(left), vertical(middle), vertical(right));
    // left + right: 0..8 in (s3 s2 s1 s0); s0 cannot reach 8 and is not formed.
    let k0 = a0 & b0;
    let s1 = a1 ^ b1 ^ k0;
    let k1 = (a1 & b1) | (k0 & (a1 ^ b1));
    let s2 = a2 ^ b2 ^ k1;
    let s3 = (a2 & b2) | (k1 & (a2 ^ b2));
    // + 2 · middle (its bits one place up): ≥ 8 when bit 3 or bit 4 of the sum is set.
    let t1k = s1 & w0;
    let k2 = (s2 & w1) | (t1k & (s2 ^ w1));
    let t3 = s3 ^ w2 ^ k2;
    let k3 = (s3 & w2) | (k2 & (s3 ^ w2));
    t3 | k3
}

/// Bit j set where `bytes[j]` ≥ t, for the 9 bytes of a binary window's column: the first eight
/// in one word (SWAR, [`bytes_at_least`]), their flags gathered into a byte by one multiply.
#[inline]
fn at_least_mask9(bytes: &[u8], t: u8) -> u16 {
    let mut word = [0u8; 8];
    word.copy_from_slice(&bytes[..8]);
    let flags = (bytes_at_least(u64::from_le_bytes(word), t) >> 7) & 0x0101_0101_0101_0101;
    // Byte k's flag (bit 8k) lands on bit 56 + k; the other products fall below bit 56 or
    // beyond bit 63.
    let low = (flags.wrapping_mul(0x0102_0408_1020_4080) >> 56) as u16;
    low | ((bytes[8] >= t) as u16) << 8
}

/// Bit 7 of each byte of the result set where that byte of `word` is ≥ t, the other bits clear
/// (SWAR: no carries between bytes). For t ≤ 128 a byte b < 128 gets bit 7 from b + (128 − t)
/// iff b ≥ t, and bytes ≥ 128 bring their own bit 7; for t > 128 the byte needs bit 7 and its
/// low 7 bits ≥ t − 128.
#[inline]
fn bytes_at_least(word: u64, t: u8) -> u64 {
    const L: u64 = 0x0101_0101_0101_0101;
    const H: u64 = 0x8080_8080_8080_8080;
    if t == 0 {
        H
    } else if t <= 128 {
        ((word & !H).wrapping_add(L * (128 - t as u64)) | word) & H
    } else {
        (word & !H).wrapping_add(L * (256 - t as u64)) & word & H
    }
}

/// Whether any byte of `word` is ≥ t (SWAR: eight bytes per test, [`bytes_at_least`]).
#[inline]
pub(super) fn any_byte_at_least(word: u64, t: u8) -> bool {
    bytes_at_least(word, t) != 0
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

    /// The gathered mask of nine bytes is their comparisons one by one, for every threshold.
    #[test]
    fn the_nine_byte_mask_is_the_bytes_compared_one_by_one() {
        let mut rng = crate::geometry::SplitMix64::new(5);
        for _ in 0..20_000 {
            let bytes: Vec<u8> = (0..9).map(|_| (rng.next_u64() & 0xFF) as u8).collect();
            let t = (rng.next_u64() & 0xFF) as u8;
            let expected = bytes.iter().enumerate().fold(0u16, |m, (j, &b)| m | ((b >= t) as u16) << j);
            assert_eq!(at_least_mask9(&bytes, t), expected, "{bytes:?} ≥ {t}");
        }
    }

    /// On random B-scans of every density, at every column and candidate row (borders
    /// included), the mask form gives the definition's answer.
    #[test]
    fn the_mask_filter_is_the_filter_by_definition() {
        let mut rng = crate::geometry::SplitMix64::new(41);
        for density in [0.05, 0.3, 0.5, 0.6, 0.7, 0.95].repeat(4) {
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
