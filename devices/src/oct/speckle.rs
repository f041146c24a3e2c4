//! Speckle, additive noise and log compression (SPEC §3).
//!
//! Speckle: the backscattered field in a resolution cell is a sum of many random phasors, a
//! circular complex Gaussian; its intensity is exponentially distributed (Gamma with `L` shape
//! for `L` compounded looks). Neighbouring pixels share scatterers, so the complex field is a
//! white complex Gaussian low-pass filtered over the resolution cell — binomial kernels of 5 px
//! axially and 3 px laterally — and the intensity is normalised to mean 1 and multiplies the
//! reflectivity. Additive noise is an independent exponential intensity at the noise floor.
//!
//! Speed: the white field is made of uniform deviates (16 random bits each, two per ChaCha word,
//! converted in a vectorisable loop); after the 15-tap filter the field is Gaussian to within a
//! few per cent by the central limit theorem, so the intensity is exponential as it should be.
//! The log compression is a table on the f32 bit pattern. One voxel costs a few nanoseconds.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Axial (depth) speckle kernel of the default grain, binomial 5 taps: about the axial
/// resolution at 2 µm pixels.
const AXIAL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
/// Longest axial kernel a [`SpeckleGrain`] may ask for.
pub const MAX_AXIAL_TAPS: usize = 9;

/// Size of the speckle grain: the resolution cell over which the complex field is correlated.
/// An instrument with a coarser axial resolution (a narrower source spectrum) or a wider beam
/// waist than the default shows larger grains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeckleGrain {
    /// Binomial axial kernel length: 3, 5, 7 or 9 px.
    pub axial_taps: usize,
    /// Weight of the centre A-scan in the 3-tap lateral kernel, in [1/3, 1]: 1 leaves
    /// neighbouring A-scans uncorrelated, 1/3 correlates them most.
    pub lateral_centre: f32,
}

impl Default for SpeckleGrain {
    fn default() -> Self {
        Self { axial_taps: AXIAL.len(), lateral_centre: 0.5 }
    }
}

impl SpeckleGrain {
    /// The axial kernel: binomial coefficients of `axial_taps − 1`, summing to 1.
    fn axial_kernel(&self) -> Vec<f32> {
        let n = self.axial_taps.clamp(1, MAX_AXIAL_TAPS);
        let mut row = vec![1.0f64];
        for _ in 1..n {
            let mut next = vec![1.0; row.len() + 1];
            for k in 1..row.len() {
                next[k] = row[k - 1] + row[k];
            }
            row = next;
        }
        let total: f64 = row.iter().sum();
        row.iter().map(|c| (c / total) as f32).collect()
    }

    fn lateral_kernel(&self) -> [f32; 3] {
        let c = self.lateral_centre.clamp(1.0 / 3.0, 1.0);
        [(1.0 - c) / 2.0, c, (1.0 - c) / 2.0]
    }
}
/// Offset (px) between a pixel and the field sample its additive noise uses: beyond the kernel so
/// noise and speckle of a pixel are independent.
const NOISE_OFFSET: usize = 11;
/// Unit-variance uniform deviate from 16 random bits: (v − 32767.5)·√3/32768.
const UNIFORM_SCALE: f32 = 1.732_050_8 / 32_768.0;

/// Seeded generator of the speckle of one B-scan: columns of filtered complex field in a ring of
/// three so each A-scan sees its neighbours.
pub(crate) struct BscanSpeckle {
    nz: usize,
    looks: usize,
    rng: ChaCha8Rng,
    words: Vec<u32>,
    raw_re: Vec<f32>,
    raw_im: Vec<f32>,
    /// ring[slot] = looks × (re, im) axially filtered, each nz long.
    ring: [Vec<f32>; 3],
    /// ring_noise[slot] = white exponential intensity (mean 1), nz long.
    ring_noise: [Vec<f32>; 3],
    columns: usize,
    norm: f32,
    axial_norm: f32,
    axial: Vec<f32>,
    lateral: [f32; 3],
}

impl BscanSpeckle {
    /// Stream `bscan` of `seed`: independent of every other B-scan, so rendering order is free.
    pub(crate) fn new(seed: u64, bscan: u64, nz: usize, looks: usize, grain: SpeckleGrain) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(bscan);
        let looks = looks.max(1);
        let axial = grain.axial_kernel();
        let lateral = grain.lateral_kernel();
        let sum_axial: f32 = axial.iter().map(|w| w * w).sum();
        let sum_lateral: f32 = lateral.iter().map(|w| w * w).sum();
        let raw = nz + axial.len() - 1;
        Self {
            nz,
            looks,
            rng,
            words: vec![0; raw],
            raw_re: vec![0.0; raw],
            raw_im: vec![0.0; raw],
            ring: [vec![0.0; 2 * looks * nz], vec![0.0; 2 * looks * nz], vec![0.0; 2 * looks * nz]],
            ring_noise: [vec![0.0; nz], vec![0.0; nz], vec![0.0; nz]],
            columns: 0,
            norm: 1.0 / (2.0 * sum_axial * sum_lateral * looks as f32),
            axial_norm: 1.0 / (2.0 * sum_axial),
            axial,
            lateral,
        }
    }

    fn fill_raw(&mut self) {
        self.rng.fill(&mut self.words[..]);
        for ((w, re), im) in self.words.iter().zip(self.raw_re.iter_mut()).zip(self.raw_im.iter_mut()) {
            *re = ((w & 0xffff) as f32 - 32_767.5) * UNIFORM_SCALE;
            *im = ((w >> 16) as f32 - 32_767.5) * UNIFORM_SCALE;
        }
    }

    /// Generate the next column of field (lateral position = number of columns so far − 1).
    pub(crate) fn push_column(&mut self) {
        let slot = self.columns % 3;
        let nz = self.nz;
        for look in 0..self.looks {
            self.fill_raw();
            let mut column = std::mem::take(&mut self.ring[slot]);
            {
                let (re_out, im_out) = column[2 * look * nz..2 * (look + 1) * nz].split_at_mut(nz);
                axial_filter(&self.axial, &self.raw_re, re_out);
                axial_filter(&self.axial, &self.raw_im, im_out);
            }
            self.ring[slot] = column;
            if look == 0 {
                // Axially filtered field, NOISE_OFFSET pixels away, normalised to mean 1.
                let column = &self.ring[slot][..2 * nz];
                let (re, im) = column.split_at(nz);
                let noise = &mut self.ring_noise[slot];
                let norm = self.axial_norm;
                let split = nz - NOISE_OFFSET.min(nz);
                for (z, v) in noise.iter_mut().enumerate() {
                    let k = if z < split { z + NOISE_OFFSET } else { z - split };
                    *v = norm * (re[k] * re[k] + im[k] * im[k]);
                }
            }
        }
        self.columns += 1;
    }

    /// Whether the three columns around the next A-scan are ready (after the third push).
    pub(crate) fn ready(&self) -> bool {
        self.columns >= 3
    }

    /// Speckle intensity (mean 1) of the A-scan between the last three columns, into `out`.
    pub(crate) fn speckle(&self, out: &mut [f32]) {
        let nz = self.nz;
        let c = self.columns;
        let slots = [(c - 3) % 3, (c - 2) % 3, (c - 1) % 3];
        let lateral = self.lateral;
        out.iter_mut().for_each(|v| *v = 0.0);
        for look in 0..self.looks {
            let part = |s: usize| {
                let col = &self.ring[slots[s]][2 * look * nz..2 * (look + 1) * nz];
                col.split_at(nz)
            };
            let (re0, im0) = part(0);
            let (re1, im1) = part(1);
            let (re2, im2) = part(2);
            for z in 0..nz {
                let re = lateral[0] * re0[z] + lateral[1] * re1[z] + lateral[2] * re2[z];
                let im = lateral[0] * im0[z] + lateral[1] * im1[z] + lateral[2] * im2[z];
                out[z] += re * re + im * im;
            }
        }
        let norm = self.norm;
        out.iter_mut().for_each(|v| *v *= norm);
    }

    /// White exponential noise (mean 1) of the centre column.
    pub(crate) fn noise(&self) -> &[f32] {
        &self.ring_noise[(self.columns - 2) % 3]
    }

    /// Uniform deviates in [0, 1), one column of `out.len() ≤ nz` values.
    pub(crate) fn uniform_column(&mut self, out: &mut [f32]) {
        self.fill_raw();
        for (v, re) in out.iter_mut().zip(&self.raw_re) {
            *v = (re / UNIFORM_SCALE + 32_767.5) / 65_536.0;
        }
    }

    /// Unit-variance, near-Gaussian deviates (Irwin–Hall sum of four independent uniforms) for a
    /// fault's Gaussian noise, one column of `out.len() ≤ nz` values.
    pub(crate) fn gaussian_column(&mut self, out: &mut [f32]) {
        self.fill_raw();
        for ((v, re), im) in out.iter_mut().zip(&self.raw_re).zip(&self.raw_im) {
            *v = 0.5 * (re + im);
        }
        self.fill_raw();
        for ((v, re), im) in out.iter_mut().zip(&self.raw_re).zip(&self.raw_im) {
            *v += 0.5 * (re + im);
        }
    }
}

/// `out[z] = Σ kernel[k]·raw[z + k]`; the default 5-tap kernel has its own unrolled loop.
#[inline]
fn axial_filter(kernel: &[f32], raw: &[f32], out: &mut [f32]) {
    let n = out.len();
    if let Ok(k) = <&[f32; 5]>::try_from(kernel) {
        for z in 0..n {
            out[z] = k[0] * raw[z] + k[1] * raw[z + 1] + k[2] * raw[z + 2] + k[3] * raw[z + 3] + k[4] * raw[z + 4];
        }
        return;
    }
    for (z, o) in out.iter_mut().enumerate() {
        *o = kernel.iter().zip(&raw[z..]).fold(0.0, |acc, (w, r)| acc + w * r);
    }
}

/// Log compression of intensity to u8: `grey = 255·(10·log10 I − W + DR)/DR`, clamped, where the
/// white level W (dB, 0 by default) is shown as 255 and W − DR as 0. A table on the top 17 bits
/// of the f32 pattern (0.03 dB steps).
pub(crate) struct LogCompressor {
    table: Vec<u8>,
    min_key: u32,
    min_intensity: f32,
    max_intensity: f32,
}

const KEY_SHIFT: u32 = 15;

impl LogCompressor {
    pub(crate) fn new(dynamic_range_db: f64, white_db: f64) -> Self {
        let dr = dynamic_range_db.clamp(1.0, 120.0);
        let white = white_db.clamp(-60.0, 60.0);
        let min_intensity = 10f64.powf((white - dr) / 10.0) as f32;
        let max_intensity = 10f64.powf(white / 10.0) as f32;
        let min_key = min_intensity.to_bits() >> KEY_SHIFT;
        let max_key = max_intensity.to_bits() >> KEY_SHIFT;
        let table = (min_key..=max_key)
            .map(|key| {
                // Centre of the bucket.
                let value = f32::from_bits((key << KEY_SHIFT) | (1 << (KEY_SHIFT - 1))) as f64;
                let grey = 255.0 * (10.0 * value.log10() - white + dr) / dr;
                grey.round().clamp(0.0, 255.0) as u8
            })
            .collect();
        Self { table, min_key, min_intensity, max_intensity }
    }

    /// Branch-free (NaN maps to 0): clamp, then look the bit pattern up.
    #[inline]
    pub(crate) fn grey(&self, intensity: f32) -> u8 {
        let v = intensity.max(self.min_intensity).min(self.max_intensity);
        let index = ((v.to_bits() >> KEY_SHIFT).wrapping_sub(self.min_key) as usize).min(self.table.len() - 1);
        self.table[index]
    }
}
