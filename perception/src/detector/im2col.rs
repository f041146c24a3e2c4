//! im2col for channel-last activations as a candle custom op with its adjoint (col2im) as the
//! backward pass: (B, H, W, C) → (B·OH·OW, k·k·C), rows in (ky, kx, c) order, zero padding k/2,
//! OH = ⌈H/s⌉. One gather forward and one scatter-add backward, where composing it from candle's
//! views would allocate and add a full-size gradient per kernel tap.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, Error, Layout, Result, Shape, Tensor};

#[derive(Debug, Clone, Copy)]
struct Geometry {
    b: usize,
    h: usize,
    w: usize,
    c: usize,
    kernel: usize,
    stride: usize,
}

impl Geometry {
    fn out(&self) -> (usize, usize) {
        (self.h.div_ceil(self.stride), self.w.div_ceil(self.stride))
    }
    fn row_len(&self) -> usize {
        self.kernel * self.kernel * self.c
    }
    /// Calls `f(column offset, input offset)` for every in-image tap: the column element
    /// starts at the first, the input pixel (C channels) at the second.
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize)) {
        let (oh, ow) = self.out();
        let pad = (self.kernel / 2) as isize;
        for b in 0..self.b {
            for oy in 0..oh {
                for ox in 0..ow {
                    let row = ((b * oh + oy) * ow + ox) * self.row_len();
                    for ky in 0..self.kernel {
                        let iy = (oy * self.stride + ky) as isize - pad;
                        if iy < 0 || iy >= self.h as isize {
                            continue;
                        }
                        for kx in 0..self.kernel {
                            let ix = (ox * self.stride + kx) as isize - pad;
                            if ix < 0 || ix >= self.w as isize {
                                continue;
                            }
                            f(row + (ky * self.kernel + kx) * self.c, ((b * self.h + iy as usize) * self.w + ix as usize) * self.c);
                        }
                    }
                }
            }
        }
    }
}

fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &'static str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else { return Err(Error::UnsupportedDTypeForOp(storage.dtype(), op)) };
    let (start, end) = layout.contiguous_offsets().ok_or_else(|| Error::Msg(format!("{op}: input must be contiguous")))?;
    Ok(&data[start..end])
}

struct Im2Col {
    kernel: usize,
    stride: usize,
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, self.name())?;
        let (b, h, w, c) = layout.shape().dims4()?;
        let g = Geometry { b, h, w, c, kernel: self.kernel, stride: self.stride };
        let (oh, ow) = g.out();
        let mut columns = vec![0f32; b * oh * ow * g.row_len()];
        g.for_each_tap(|col, src| columns[col..col + c].copy_from_slice(&x[src..src + c]));
        Ok((CpuStorage::F32(columns), Shape::from((b * oh * ow, g.row_len()))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, w, c) = arg.dims4()?;
        let g = Geometry { b, h, w, c, kernel: self.kernel, stride: self.stride };
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&Col2Im(g))?))
    }
}

/// The adjoint of [`Im2Col`]: every column element added back onto its input pixel.
struct Col2Im(Geometry);

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let columns = contiguous_f32(storage, layout, self.name())?;
        let g = self.0;
        let mut x = vec![0f32; g.b * g.h * g.w * g.c];
        g.for_each_tap(|col, dst| x[dst..dst + g.c].iter_mut().zip(&columns[col..col + g.c]).for_each(|(a, v)| *a += v));
        Ok((CpuStorage::F32(x), Shape::from((g.b, g.h, g.w, g.c))))
    }
}

/// `x` (B, H, W, C) as im2col rows (B·⌈H/s⌉·⌈W/s⌉, k·k·C).
pub fn im2col(x: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Im2Col { kernel, stride })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// ⟨im2col(x), g⟩ = ⟨x, col2im(g)⟩: the backward pass is the forward's adjoint.
    #[test]
    fn col2im_is_the_adjoint_of_im2col() {
        let dev = Device::Cpu;
        for (k, s) in [(3, 1), (3, 2)] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 6, 8, 3), &dev).unwrap()).unwrap();
            let cols = im2col(x.as_tensor(), k, s).unwrap();
            let g = Tensor::randn(0f32, 1.0, cols.dims(), &dev).unwrap();
            let lhs = (&cols * &g).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            let grads = (&cols * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let dx = grads.get(x.as_tensor()).unwrap();
            let rhs = (x.as_tensor() * dx).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!((lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0), "k {k} s {s}: {lhs} vs {rhs}");
        }
    }
}
