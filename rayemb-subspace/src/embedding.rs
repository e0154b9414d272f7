use crate::error::{SubspaceError, check_len, config};

/// A query ray-embedding map: one `D`-dimensional embedding per pixel of an `H x W` image.
///
/// Pixels are in the *pixel* frame of `rayemb-geom`: pixel `(row r, col c)` covers
/// `u in [c, c + 1)`, `v in [r, r + 1)`; flat pixel index `p = r * W + c` (row-major, row 0 at the
/// top).
///
/// **Layout: planar** (`D x H x W`, channel-major, the layout of an `NCHW` encoder output): channel
/// `d` of every pixel is contiguous, at `data[d * H * W + p]`. The similarity kernel multiplies
/// `E^T` (pixels x `D`) by the stacked subspace bases and reduces the product along pixels with
/// SIMD; with channels contiguous over pixels, `E^T` is an ordinary column-major matrix for faer's
/// GEMM and every reduction reads contiguous runs of pixels. [`EmbeddingMap::from_interleaved`]
/// converts the pixel-major (`H x W x D`) layout.
///
/// Construction validates that every value is finite and every squared norm fits in `f32`, and
/// caches `1 / |e(x)|^2` per pixel. A zero embedding (or one with a subnormal squared norm) has no
/// direction: its similarity to every subspace is defined as 0.
///
/// ```
/// use rayemb_subspace::EmbeddingMap;
/// // 1 x 2 pixels, D = 2, pixel-major: pixel 0 = (3, 4), pixel 1 = (0, 0).
/// let map = EmbeddingMap::from_interleaved(1, 2, 2, &[3.0, 4.0, 0.0, 0.0])?;
/// assert_eq!(map.channel(0), &[3.0, 0.0]);
/// assert_eq!(map.embedding(0, 0), Some(vec![3.0, 4.0]));
/// assert!((map.inv_norm_sq()[0] - 1.0 / 25.0).abs() < 1e-9);
/// assert_eq!(map.inv_norm_sq()[1], 0.0);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct EmbeddingMap {
    height: usize,
    width: usize,
    dim: usize,
    data: Vec<f32>,
    inv_norm_sq: Vec<f32>,
}

impl EmbeddingMap {
    /// Wraps planar data: `data[d * height * width + r * width + c]` is channel `d` of pixel
    /// `(r, c)`.
    ///
    /// ```
    /// use rayemb_subspace::EmbeddingMap;
    /// let map = EmbeddingMap::from_planar(1, 2, 2, vec![3.0, 0.0, 4.0, 1.0])?;
    /// assert_eq!(map.embedding(0, 1), Some(vec![0.0, 1.0]));
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn from_planar(height: usize, width: usize, dim: usize, data: Vec<f32>) -> Result<Self, SubspaceError> {
        if height == 0 || width == 0 {
            return Err(SubspaceError::Empty { what: "embedding map (no pixels)" });
        }
        if dim == 0 {
            return Err(SubspaceError::Empty { what: "embedding map (no channels)" });
        }
        let pixels = height * width;
        check_len("planar embedding data", pixels * dim, data.len())?;
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            let (channel, p) = (i / pixels, i % pixels);
            return Err(SubspaceError::NonFiniteEmbedding { row: p / width, col: p % width, channel, value: data[i] });
        }
        let mut norm_sq = vec![0.0f64; pixels];
        for plane in data.chunks_exact(pixels) {
            for (n, &v) in norm_sq.iter_mut().zip(plane) {
                *n += f64::from(v) * f64::from(v);
            }
        }
        let mut inv_norm_sq = vec![0.0f32; pixels];
        for (p, (inv, &n)) in inv_norm_sq.iter_mut().zip(&norm_sq).enumerate() {
            // Half of f32::MAX leaves room for the f32 rounding of |U^T e|^2 <= |e|^2 in the kernel.
            if n > f64::from(f32::MAX) * 0.5 {
                return Err(SubspaceError::NormOverflow { row: p / width, col: p % width });
            }
            *inv = if n < f64::from(f32::MIN_POSITIVE) { 0.0 } else { (1.0 / n) as f32 };
        }
        Ok(Self { height, width, dim, data, inv_norm_sq })
    }

    /// Converts pixel-major data: `data[(r * width + c) * dim + d]` is channel `d` of pixel
    /// `(r, c)` (an `H x W x D` array).
    ///
    /// ```
    /// use rayemb_subspace::EmbeddingMap;
    /// let map = EmbeddingMap::from_interleaved(1, 2, 2, &[1.0, 2.0, 3.0, 4.0])?;
    /// assert_eq!(map.planar(), &[1.0, 3.0, 2.0, 4.0]);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn from_interleaved(height: usize, width: usize, dim: usize, data: &[f32]) -> Result<Self, SubspaceError> {
        let pixels = height * width;
        check_len("interleaved embedding data", pixels * dim, data.len())?;
        let mut planar = vec![0.0f32; data.len()];
        if dim > 0 {
            for (p, e) in data.chunks_exact(dim).enumerate() {
                for (d, &v) in e.iter().enumerate() {
                    planar[d * pixels + p] = v;
                }
            }
        }
        Self::from_planar(height, width, dim, planar)
    }

    /// Image rows `H`.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(2, 3, 1, vec![1.0; 6]).unwrap();
    /// assert_eq!((map.height(), map.width(), map.dim(), map.pixels()), (2, 3, 1, 6));
    /// ```
    pub fn height(&self) -> usize {
        self.height
    }

    /// Image columns `W`.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(2, 3, 1, vec![1.0; 6]).unwrap();
    /// assert_eq!(map.width(), 3);
    /// ```
    pub fn width(&self) -> usize {
        self.width
    }

    /// Embedding dimension `D`.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(2, 3, 1, vec![1.0; 6]).unwrap();
    /// assert_eq!(map.dim(), 1);
    /// ```
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of pixels `H * W`.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(2, 3, 1, vec![1.0; 6]).unwrap();
    /// assert_eq!(map.pixels(), 6);
    /// ```
    pub fn pixels(&self) -> usize {
        self.height * self.width
    }

    /// The planar data (`D x H x W`, see the type's docs).
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(1, 1, 2, vec![1.0, 2.0]).unwrap();
    /// assert_eq!(map.planar(), &[1.0, 2.0]);
    /// ```
    pub fn planar(&self) -> &[f32] {
        &self.data
    }

    /// Channel `d` of every pixel, row-major (`H x W`). Panics if `d >= D`, like slice indexing.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(1, 2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
    /// assert_eq!(map.channel(1), &[3.0, 4.0]);
    /// ```
    pub fn channel(&self, d: usize) -> &[f32] {
        let p = self.pixels();
        &self.data[d * p..(d + 1) * p]
    }

    /// The embedding of pixel `(row, col)`, or `None` outside the image.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(1, 2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
    /// assert_eq!(map.embedding(0, 1), Some(vec![2.0, 4.0]));
    /// assert_eq!(map.embedding(1, 0), None);
    /// ```
    pub fn embedding(&self, row: usize, col: usize) -> Option<Vec<f32>> {
        if row >= self.height || col >= self.width {
            return None;
        }
        let p = row * self.width + col;
        Some(self.data.chunks_exact(self.pixels()).map(|plane| plane[p]).collect())
    }

    /// `1 / |e(x)|^2` per pixel (row-major), 0 for a zero embedding.
    ///
    /// ```
    /// # let map = rayemb_subspace::EmbeddingMap::from_planar(1, 1, 2, vec![0.0, 2.0]).unwrap();
    /// assert_eq!(map.inv_norm_sq(), &[0.25]);
    /// ```
    pub fn inv_norm_sq(&self) -> &[f32] {
        &self.inv_norm_sq
    }

    /// Average-pools the map by `factor` in both directions (the coarse level of
    /// [`coarse_to_fine`](crate::coarse_to_fine())). Coarse pixel `(R, C)` is the mean embedding of
    /// the fine pixels `[R f, (R + 1) f) x [C f, (C + 1) f)` that lie in the image, so its pixel
    /// frame is the fine one scaled by `1 / f`; the result is `ceil(H / f) x ceil(W / f)`.
    ///
    /// ```
    /// use rayemb_subspace::EmbeddingMap;
    /// let map = EmbeddingMap::from_planar(2, 3, 1, vec![1.0, 3.0, 5.0, 3.0, 5.0, 7.0])?;
    /// let coarse = map.downsample(2)?;
    /// assert_eq!((coarse.height(), coarse.width()), (1, 2));
    /// assert_eq!(coarse.channel(0), &[3.0, 6.0]);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn downsample(&self, factor: usize) -> Result<Self, SubspaceError> {
        config(factor >= 1, "downsample factor", || format!("must be >= 1, got {factor}"))?;
        let (h, w) = (self.height.div_ceil(factor), self.width.div_ceil(factor));
        let (fine, coarse) = (self.pixels(), h * w);
        let mut out = vec![0.0f32; coarse * self.dim];
        let mut counts = vec![0u32; coarse];
        for r in 0..self.height {
            for c in 0..self.width {
                counts[(r / factor) * w + c / factor] += 1;
            }
        }
        for (src, dst) in self.data.chunks_exact(fine).zip(out.chunks_exact_mut(coarse)) {
            for r in 0..self.height {
                let row = &src[r * self.width..(r + 1) * self.width];
                let out_row = &mut dst[(r / factor) * w..(r / factor + 1) * w];
                for (c, &v) in row.iter().enumerate() {
                    out_row[c / factor] += v;
                }
            }
            for (v, &n) in dst.iter_mut().zip(&counts) {
                *v /= n as f32;
            }
        }
        Self::from_planar(h, w, self.dim, out)
    }
}
