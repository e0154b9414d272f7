//! Bilinear reads of the encoder's raw cells at the points' projections in the templates
//! ([`SampleCells`]), one graph node for a whole step's reads.

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use super::taps::PixelTaps;
use super::{slice, values};

/// Bilinear reads of the encoder's raw cells at points' projections in the templates: read `j`
/// of the output (`M x T x D`, row-major over `(point, template)`) is
/// `Σ weights · raw[slot, cells]`, or zeros for a point outside that template. One graph node in
/// place of a sampling matrix, a product and a `narrow` per template (each `narrow` costing a
/// zero-filled gradient of the whole batch in backward).
pub(crate) struct SampleCells {
    reads: Vec<Option<(usize, PixelTaps)>>,
    points: usize,
    templates: usize,
}

impl SampleCells {
    /// `reads` (`points · templates` of them): the batch image and pixel position `(u, v)` of
    /// each, `None` where the point is outside the template; the cells form an `h x w` grid
    /// `stride` pixels apart (cell `(i, j)` centred at pixel `((j + 0.5) stride, (i + 0.5) stride)`),
    /// clamped at the outer cell centres.
    pub(crate) fn new(
        reads: &[Option<(usize, (f64, f64))>],
        (points, templates): (usize, usize),
        (h, w): (usize, usize),
        stride: f64,
    ) -> Self {
        let reads = reads
            .iter()
            .map(|r| {
                r.map(|(slot, (u, v))| {
                    let x = (u / stride - 0.5).clamp(0.0, (w - 1) as f64);
                    let y = (v / stride - 0.5).clamp(0.0, (h - 1) as f64);
                    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
                    let cells = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1];
                    (slot, (cells, [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy]))
                })
            })
            .collect();
        Self { reads, points, templates }
    }
}

impl candle_core::CustomOp1 for SampleCells {
    fn name(&self) -> &'static str {
        "sample_cells"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, h, w, d) = l1.shape().dims4()?;
        let raw = slice(s1, l1)?;
        let hw = h * w;
        let ok = self.reads.len() == self.points * self.templates
            && self.reads.iter().flatten().all(|(slot, (c, _))| *slot < b && c.iter().all(|c| *c < hw));
        if !ok {
            return Err(candle_core::Error::Msg("sample_cells: reads outside the batch's cells".into()));
        }
        let mut out = vec![0f32; self.reads.len() * d];
        for (o, read) in out.chunks_mut(d).zip(&self.reads) {
            if let Some((slot, (c, wt))) = read {
                let base = &raw[slot * hw * d..];
                for j in 0..4 {
                    for (o, v) in o.iter_mut().zip(&base[c[j] * d..][..d]) {
                        *o += wt[j] * v;
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((self.points, self.templates, d))))
    }

    fn bwd(&self, raw: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, w, d) = raw.dims4()?;
        let hw = h * w;
        let g = values(grad)?;
        let mut dr = vec![0f32; b * hw * d];
        for (gj, read) in g.chunks(d).zip(&self.reads) {
            if let Some((slot, (c, wt))) = read {
                for j in 0..4 {
                    let dst = &mut dr[(slot * hw + c[j]) * d..][..d];
                    for (o, v) in dst.iter_mut().zip(gj) {
                        *o += wt[j] * v;
                    }
                }
            }
        }
        Ok(Some(Tensor::from_vec(dr, (b, h, w, d), raw.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{check_grad, uniform};
    use candle_core::{Device, Var};

    #[test]
    fn sampled_cells_match_the_sampling_matrix_and_scatter_back() {
        let dev = Device::Cpu;
        let (b, h, w, d) = (2, 4, 5, 3);
        let raw = uniform(-1f32, 1f32, (b, h, w, d), 12);
        let uv = [(3.0, 5.0), (0.2, 15.9), (19.0, 1.0)];
        let reads: Vec<Option<(usize, (f64, f64))>> = vec![Some((1, uv[0])), None, Some((0, uv[1])), Some((1, uv[2]))];
        let op = || SampleCells::new(&reads, (2, 2), (h, w), 4.0);
        let ours = values(&raw.apply_op1(op()).unwrap()).unwrap();
        for (j, read) in reads.iter().enumerate() {
            let expect = match read {
                Some((slot, p)) => {
                    let m = crate::loss::bilinear_sampling_matrix(&[*p], h, w, 4.0, &dev).unwrap();
                    values(&m.matmul(&raw.narrow(0, *slot, 1).unwrap().reshape((h * w, d)).unwrap()).unwrap()).unwrap()
                }
                None => vec![0.0; d],
            };
            for k in 0..d {
                assert!((ours[j * d + k] - expect[k]).abs() < 1e-6, "read {j}: {:?} vs {expect:?}", &ours[j * d..]);
            }
        }
        let weights = uniform(-1f32, 1f32, (2, 2, d), 13);
        let vr = Var::from_tensor(&raw).unwrap();
        check_grad(|x| x.apply_op1(op())?.mul(&weights)?.sum_all(), &vr, &[0, 20, 61, 100]);
        let outside = SampleCells::new(&[Some((2, (1.0, 1.0)))], (1, 1), (h, w), 4.0);
        assert!(raw.apply_op1(outside).is_err());
    }
}
