use faer::{Mat, MatRef};
use rayon::prelude::*;

use crate::error::{SubspaceError, check_dim};
use crate::template::{TemplateBank, TemplateSubsets};

/// The rank cut of numpy's and torch's `pinv` for `f32` data: singular values at or below
/// `max(D, T) * f32::EPSILON * sigma_max` are dropped.
///
/// The SVD itself runs in `f64`, but the cut uses the `f32` epsilon because the template
/// embeddings are `f32`: two templates that agree up to `f32` rounding span one direction, as they
/// do for `torch.linalg.pinv` on the paper's `f32` tensors.
///
/// ```
/// use rayemb_subspace::rank_tolerance;
/// assert_eq!(rank_tolerance(32, 4, 2.0), 32.0 * f32::EPSILON as f64 * 2.0);
/// ```
pub fn rank_tolerance(dim: usize, templates: usize, sigma_max: f64) -> f64 {
    dim.max(templates) as f64 * f64::from(f32::EPSILON) * sigma_max
}

/// The ray-embedding subspace of one 3D point: an orthonormal basis `U` (`D x r`) of the span of
/// its `T` template embeddings `F` (`D x T`, one column per template).
///
/// `U` is the first `r` left singular vectors of `F` (faer's thin SVD in `f64`), `r` the number
/// of singular values above [`rank_tolerance`], so `U U^T` equals the paper's projector
/// `P = F F^+` (Eq. 5) and the similarity of a query embedding `e` is
/// `|U^T e| / |e| = cos(e, P e)` (Eq. 6).
///
/// Templates that are all zero give rank 0: an *invalid* subspace, whose similarity is 0 everywhere
/// and whose search result is `None`, so it never wins a selection or a TTA round. NaN or infinite
/// template values are an error.
///
/// ```
/// use faer::Mat;
/// use rayemb_subspace::Subspace;
/// // Two templates in D = 3 spanning the x-y plane; the second is a multiple of the first plus y.
/// let f = Mat::<f32>::from_fn(3, 2, |i, j| [[1.0, 2.0], [0.0, 1.0], [0.0, 0.0]][i][j]);
/// let s = Subspace::from_templates(f.as_ref())?;
/// assert_eq!(s.rank(), 2);
/// assert!((s.similarity(&[3.0, 4.0, 0.0])? - 1.0).abs() < 1e-6);
/// assert!((s.similarity(&[0.0, 3.0, 4.0])? - 0.6).abs() < 1e-6);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Subspace {
    dim: usize,
    rank: usize,
    basis: Vec<f32>,
    singular_values: Vec<f64>,
}

impl Subspace {
    /// Builds the subspace of a `D x T` template matrix (columns are template embeddings).
    ///
    /// ```
    /// use faer::Mat;
    /// use rayemb_subspace::{Subspace, SubspaceError};
    /// let zero = Mat::<f32>::zeros(4, 2);
    /// assert!(!Subspace::from_templates(zero.as_ref())?.is_valid());
    /// let nan = Mat::<f32>::from_fn(4, 2, |i, j| if (i, j) == (1, 1) { f32::NAN } else { 1.0 });
    /// assert!(matches!(Subspace::from_templates(nan.as_ref()),
    ///                  Err(SubspaceError::NonFiniteTemplate { template: 1, channel: 1, .. })));
    /// # Ok::<(), SubspaceError>(())
    /// ```
    pub fn from_templates(templates: MatRef<'_, f32>) -> Result<Self, SubspaceError> {
        let dim = templates.nrows();
        if dim == 0 {
            return Err(SubspaceError::Empty { what: "template embeddings (D = 0)" });
        }
        let columns: Vec<Vec<f32>> =
            (0..templates.ncols()).map(|j| (0..dim).map(|i| templates[(i, j)]).collect()).collect();
        Self::from_columns(dim, columns.iter().map(Vec::as_slice), 0)
    }

    /// The rank-0 subspace of a point seen in no template.
    ///
    /// ```
    /// let s = rayemb_subspace::Subspace::invalid(32);
    /// assert_eq!((s.dim(), s.rank(), s.is_valid()), (32, 0, false));
    /// ```
    pub fn invalid(dim: usize) -> Self {
        Self { dim, rank: 0, basis: Vec::new(), singular_values: Vec::new() }
    }

    /// The subspace of `point` of `bank` spanned by its embeddings in `templates` (one of a
    /// [`TemplateSubsets`]' lists); an invisible template contributes zeros.
    ///
    /// ```
    /// use rayemb_subspace::{Subspace, TemplateBank};
    /// // 1 point, 2 templates, D = 3.
    /// let bank = TemplateBank::new(3, 2, 1, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0], vec![true, true])?;
    /// assert_eq!(Subspace::from_bank(&bank, 0, &[0, 1])?.rank(), 2);
    /// assert_eq!(Subspace::from_bank(&bank, 0, &[1])?.similarity(&[0.0, 1.0, 0.0])?, 1.0);
    /// assert!(Subspace::from_bank(&bank, 1, &[0]).is_err());
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn from_bank(bank: &TemplateBank, point: usize, templates: &[usize]) -> Result<Self, SubspaceError> {
        if point >= bank.points() {
            return Err(SubspaceError::PointOutOfRange { index: point, len: bank.points() });
        }
        if let Some(&t) = templates.iter().find(|&&t| t >= bank.templates()) {
            return Err(SubspaceError::TemplateOutOfRange { point, template: t, templates: bank.templates() });
        }
        Self::from_columns(bank.dim(), templates.iter().map(|&t| bank.embedding(point, t)), point)
    }

    /// Builds the subspace from template columns of length `dim`; `point` only labels errors.
    pub(crate) fn from_columns<'a>(
        dim: usize,
        columns: impl ExactSizeIterator<Item = &'a [f32]>,
        point: usize,
    ) -> Result<Self, SubspaceError> {
        let t = columns.len();
        let mut f = Mat::<f64>::zeros(dim, t);
        for (j, col) in columns.enumerate() {
            check_dim("template embedding", dim, col.len())?;
            for (i, &v) in col.iter().enumerate() {
                if !v.is_finite() {
                    return Err(SubspaceError::NonFiniteTemplate { point, template: j, channel: i, value: v });
                }
                f[(i, j)] = f64::from(v);
            }
        }
        if t == 0 || (0..t).all(|j| (0..dim).all(|i| f[(i, j)] == 0.0)) {
            return Ok(Self::invalid(dim));
        }
        let svd = f.thin_svd().map_err(|_| SubspaceError::SvdFailed { point })?;
        let s = svd.S().column_vector();
        let k = s.nrows();
        let singular_values: Vec<f64> = (0..k).map(|i| s[i]).collect();
        let sigma_max = singular_values.iter().copied().fold(0.0f64, f64::max);
        let tol = rank_tolerance(dim, t, sigma_max);
        let rank = singular_values.iter().filter(|&&v| v > tol).count();
        let u = svd.U();
        let mut basis = vec![0.0f32; dim * rank];
        for (j, col) in basis.chunks_exact_mut(dim).enumerate() {
            for (i, b) in col.iter_mut().enumerate() {
                *b = u[(i, j)] as f32;
            }
        }
        Ok(Self { dim, rank, basis, singular_values })
    }

    /// Embedding dimension `D`.
    ///
    /// ```
    /// assert_eq!(rayemb_subspace::Subspace::invalid(8).dim(), 8);
    /// ```
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Rank `r` after the rank cut (0 for an invalid subspace).
    ///
    /// ```
    /// use faer::Mat;
    /// // Three templates, two of them equal: rank 2.
    /// let f = Mat::<f32>::from_fn(5, 3, |i, j| if j == 2 { (i == 0) as u8 as f32 } else { (i == j) as u8 as f32 });
    /// assert_eq!(rayemb_subspace::Subspace::from_templates(f.as_ref())?.rank(), 2);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Whether the subspace has rank >= 1 (an invalid one never wins a search).
    ///
    /// ```
    /// assert!(!rayemb_subspace::Subspace::invalid(4).is_valid());
    /// ```
    pub fn is_valid(&self) -> bool {
        self.rank > 0
    }

    /// The orthonormal basis `U`, `D x r`, column-major.
    ///
    /// ```
    /// use faer::Mat;
    /// let f = Mat::<f32>::from_fn(3, 1, |i, _| [0.0, 2.0, 0.0][i]);
    /// let s = rayemb_subspace::Subspace::from_templates(f.as_ref())?;
    /// assert!((s.basis()[(1, 0)].abs() - 1.0).abs() < 1e-7);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn basis(&self) -> MatRef<'_, f32> {
        MatRef::from_column_major_slice(&self.basis, self.dim, self.rank)
    }

    /// The singular values of the template matrix, non-increasing (all `min(D, T)` of them,
    /// including those below the rank cut; empty for all-zero templates).
    ///
    /// ```
    /// use faer::Mat;
    /// let f = Mat::<f32>::from_fn(3, 1, |i, _| [0.0, 2.0, 0.0][i]);
    /// let s = rayemb_subspace::Subspace::from_templates(f.as_ref())?;
    /// assert!((s.singular_values()[0] - 2.0).abs() < 1e-12);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn singular_values(&self) -> &[f64] {
        &self.singular_values
    }

    /// The orthogonal projector `P = U U^T` (`D x D`, `f64`), equal to the paper's `F F^+`.
    ///
    /// ```
    /// use faer::Mat;
    /// let f = Mat::<f32>::from_fn(2, 1, |i, _| [1.0, 1.0][i]);
    /// let p = rayemb_subspace::Subspace::from_templates(f.as_ref())?.projector();
    /// assert!((p[(0, 1)] - 0.5).abs() < 1e-7);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn projector(&self) -> Mat<f64> {
        let u = self.basis();
        Mat::from_fn(self.dim, self.dim, |i, j| {
            (0..self.rank).map(|k| f64::from(u[(i, k)]) * f64::from(u[(j, k)])).sum()
        })
    }

    /// The similarity `|U^T e| / |e|` of one query embedding (Eq. 6), accumulated in `f64`;
    /// 0 for a zero embedding or an invalid subspace.
    ///
    /// ```
    /// use faer::Mat;
    /// let f = Mat::<f32>::from_fn(2, 1, |i, _| [1.0, 0.0][i]);
    /// let s = rayemb_subspace::Subspace::from_templates(f.as_ref())?;
    /// assert!((s.similarity(&[1.0, 1.0])? - 0.5f32.sqrt()).abs() < 1e-6);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn similarity(&self, e: &[f32]) -> Result<f32, SubspaceError> {
        check_dim("query embedding", self.dim, e.len())?;
        let norm_sq: f64 = e.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        if norm_sq == 0.0 || self.rank == 0 {
            return Ok(0.0);
        }
        let proj_sq: f64 = self
            .basis
            .chunks_exact(self.dim)
            .map(|u| u.iter().zip(e).map(|(&a, &b)| f64::from(a) * f64::from(b)).sum::<f64>().powi(2))
            .sum();
        Ok((proj_sq / norm_sq).sqrt() as f32)
    }
}

/// The subspaces of `N` points stacked for the similarity kernel: `B = [U_1 | ... | U_N]`,
/// `D x (N R)` column-major, where every point gets `R` columns (the largest rank in the set,
/// at least 1) and lower-rank bases are padded with zero columns, which add nothing to `|U^T e|`.
///
/// ```
/// use faer::Mat;
/// use rayemb_subspace::{Subspace, SubspaceSet};
/// let a = Subspace::from_templates(Mat::<f32>::from_fn(3, 2, |i, j| (i == j) as u8 as f32).as_ref())?;
/// let set = SubspaceSet::new(3, &[a, Subspace::invalid(3)])?;
/// assert_eq!((set.len(), set.cols_per_point(), set.rank(1)), (2, 2, 0));
/// assert!(set.is_valid(0) && !set.is_valid(1));
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct SubspaceSet {
    dim: usize,
    cols: usize,
    basis: Vec<f32>,
    ranks: Vec<usize>,
}

impl SubspaceSet {
    /// Stacks subspaces of dimension `dim`.
    ///
    /// ```
    /// use rayemb_subspace::{Subspace, SubspaceSet, SubspaceError};
    /// let err = SubspaceSet::new(4, &[Subspace::invalid(3)]).unwrap_err();
    /// assert!(matches!(err, SubspaceError::DimensionMismatch { expected: 4, got: 3, .. }));
    /// ```
    pub fn new(dim: usize, subspaces: &[Subspace]) -> Result<Self, SubspaceError> {
        if dim == 0 {
            return Err(SubspaceError::Empty { what: "subspace set (D = 0)" });
        }
        for s in subspaces {
            check_dim("subspace", dim, s.dim)?;
        }
        let cols = subspaces.iter().map(|s| s.rank).max().unwrap_or(1).max(1);
        let mut basis = vec![0.0f32; dim * cols * subspaces.len()];
        for (s, block) in subspaces.iter().zip(basis.chunks_exact_mut(dim * cols)) {
            block[..s.basis.len()].copy_from_slice(&s.basis);
        }
        Ok(Self { dim, cols, basis, ranks: subspaces.iter().map(|s| s.rank).collect() })
    }

    /// Builds one subspace per entry of `subsets` from the template embeddings in `bank`
    /// (SVDs in parallel with rayon). Entry `i` of the set is entry `i` of `subsets`.
    ///
    /// ```
    /// use rayemb_subspace::{SubspaceSet, TemplateBank, TemplateSubsets};
    /// // 1 point, 2 templates, D = 2; the point is visible in both.
    /// let bank = TemplateBank::new(2, 2, 1, vec![1.0, 0.0, 0.0, 1.0], vec![true, true])?;
    /// let subsets = TemplateSubsets::from_lists(&bank, &[(0, vec![0, 1])])?;
    /// let set = SubspaceSet::from_bank(&bank, &subsets)?;
    /// assert_eq!(set.rank(0), 2);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn from_bank(bank: &TemplateBank, subsets: &TemplateSubsets) -> Result<Self, SubspaceError> {
        let dim = bank.dim();
        let subspaces: Vec<Subspace> = (0..subsets.len())
            .into_par_iter()
            .map(|i| {
                let (point, templates) = subsets.get(i);
                Subspace::from_bank(bank, point, templates)
            })
            .collect::<Result<_, _>>()?;
        Self::new(dim, &subspaces)
    }

    /// Number of subspaces `N`.
    ///
    /// ```
    /// # use rayemb_subspace::{Subspace, SubspaceSet};
    /// assert_eq!(SubspaceSet::new(2, &[Subspace::invalid(2)])?.len(), 1);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn len(&self) -> usize {
        self.ranks.len()
    }

    /// Whether the set has no subspaces.
    ///
    /// ```
    /// # use rayemb_subspace::SubspaceSet;
    /// assert!(SubspaceSet::new(2, &[])?.is_empty());
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn is_empty(&self) -> bool {
        self.ranks.is_empty()
    }

    /// Embedding dimension `D`.
    ///
    /// ```
    /// # use rayemb_subspace::SubspaceSet;
    /// assert_eq!(SubspaceSet::new(5, &[])?.dim(), 5);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Columns `R` per point in the stacked basis (the largest rank, at least 1).
    ///
    /// ```
    /// # use rayemb_subspace::SubspaceSet;
    /// assert_eq!(SubspaceSet::new(5, &[])?.cols_per_point(), 1);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn cols_per_point(&self) -> usize {
        self.cols
    }

    /// Rank of subspace `i` (0 if invalid). Panics if `i >= len()`, like slice indexing.
    ///
    /// ```
    /// # use rayemb_subspace::{Subspace, SubspaceSet};
    /// assert_eq!(SubspaceSet::new(2, &[Subspace::invalid(2)])?.rank(0), 0);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn rank(&self, i: usize) -> usize {
        self.ranks[i]
    }

    /// Whether subspace `i` has rank >= 1. Panics if `i >= len()`.
    ///
    /// ```
    /// # use rayemb_subspace::{Subspace, SubspaceSet};
    /// assert!(!SubspaceSet::new(2, &[Subspace::invalid(2)])?.is_valid(0));
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn is_valid(&self, i: usize) -> bool {
        self.ranks[i] > 0
    }

    /// The `D x R` block of subspace `i` in the stacked basis (zero-padded past its rank).
    /// Panics if `i >= len()`.
    ///
    /// ```
    /// use faer::Mat;
    /// use rayemb_subspace::{Subspace, SubspaceSet};
    /// let s = Subspace::from_templates(Mat::<f32>::from_fn(2, 1, |i, _| [0.0, 3.0][i]).as_ref())?;
    /// let set = SubspaceSet::new(2, &[s])?;
    /// assert!((set.basis(0)[(1, 0)].abs() - 1.0).abs() < 1e-7);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn basis(&self, i: usize) -> MatRef<'_, f32> {
        MatRef::from_column_major_slice(self.block(i), self.dim, self.cols)
    }

    /// The stacked basis `B`, `D x (N R)` column-major.
    ///
    /// ```
    /// # use rayemb_subspace::{Subspace, SubspaceSet};
    /// let set = SubspaceSet::new(3, &[Subspace::invalid(3), Subspace::invalid(3)])?;
    /// assert_eq!(set.stacked().len(), 3 * 1 * 2);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn stacked(&self) -> &[f32] {
        &self.basis
    }

    /// Useful floating-point operations of one exhaustive search over `pixels` pixels:
    /// `pixels * sum_i r_i * (2 D + 2)`, the `2 D` multiply-adds of each entry of `U_i^T e` and
    /// the square-and-accumulate of `|U_i^T e|^2` (padding columns and the final `1/|e|^2`
    /// scaling and max are not counted).
    ///
    /// ```
    /// # use faer::Mat;
    /// # use rayemb_subspace::{Subspace, SubspaceSet};
    /// let s = Subspace::from_templates(Mat::<f32>::from_fn(32, 4, |i, j| (i == j) as u8 as f32).as_ref())?;
    /// let set = SubspaceSet::new(32, &[s])?;
    /// assert_eq!(set.useful_flops(100), 100.0 * 4.0 * 66.0);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn useful_flops(&self, pixels: usize) -> f64 {
        let ranks: usize = self.ranks.iter().sum();
        pixels as f64 * ranks as f64 * (2 * self.dim + 2) as f64
    }

    pub(crate) fn block(&self, i: usize) -> &[f32] {
        let b = self.dim * self.cols;
        &self.basis[i * b..(i + 1) * b]
    }
}
