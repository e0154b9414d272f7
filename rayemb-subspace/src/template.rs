use crate::error::{SubspaceError, check_len};

/// The template embeddings of `N` 3D points in `K` template images: the embedding of point `i`
/// in template `k` (a `D`-vector, sampled by the caller from template `k`'s embedding map at the
/// point's projection), and whether point `i` is visible in template `k`.
///
/// The subspace of a point is spanned by `T` of its visible templates; test-time augmentation
/// ([`tta`](crate::tta)) draws different subsets of the `K` candidates per round. Templates are
/// shared by all points (template `k` is one rendered pose), so a per-template "distance to the
/// pose guess" array of length `K` ranks them for every point
/// ([`TemplateSelection::Nearest`](crate::TemplateSelection::Nearest)).
///
/// Layout: `data[(i * K + k) * D + d]`, `visible[i * K + k]`. Entries of invisible templates are
/// never read (they may hold anything, NaN included, and are zeroed on construction).
///
/// ```
/// use rayemb_subspace::TemplateBank;
/// // 1 point, 3 templates, D = 2; the point is hidden in template 1.
/// let data = vec![1.0, 0.0, f32::NAN, f32::NAN, 0.0, 1.0];
/// let bank = TemplateBank::new(2, 3, 1, data, vec![true, false, true])?;
/// assert_eq!(bank.visible_templates(0).collect::<Vec<_>>(), vec![0, 2]);
/// assert_eq!(bank.embedding(0, 2), &[0.0, 1.0]);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct TemplateBank {
    dim: usize,
    templates: usize,
    points: usize,
    data: Vec<f32>,
    visible: Vec<bool>,
}

impl TemplateBank {
    /// Wraps `data` (`N x K x D`) and `visible` (`N x K`); see the type's docs for the layout.
    ///
    /// ```
    /// use rayemb_subspace::{SubspaceError, TemplateBank};
    /// let err = TemplateBank::new(2, 1, 1, vec![f32::INFINITY, 0.0], vec![true]).unwrap_err();
    /// assert!(matches!(err, SubspaceError::NonFiniteTemplate { point: 0, template: 0, channel: 0, .. }));
    /// ```
    pub fn new(
        dim: usize,
        templates: usize,
        points: usize,
        mut data: Vec<f32>,
        visible: Vec<bool>,
    ) -> Result<Self, SubspaceError> {
        if dim == 0 {
            return Err(SubspaceError::Empty { what: "template bank (D = 0)" });
        }
        check_len("template bank data", points * templates * dim, data.len())?;
        check_len("template bank visibility", points * templates, visible.len())?;
        for (j, (e, &vis)) in data.chunks_exact_mut(dim).zip(&visible).enumerate() {
            if !vis {
                e.fill(0.0);
            } else if let Some(d) = e.iter().position(|v| !v.is_finite()) {
                return Err(SubspaceError::NonFiniteTemplate {
                    point: j / templates,
                    template: j % templates,
                    channel: d,
                    value: e[d],
                });
            }
        }
        Ok(Self { dim, templates, points, data, visible })
    }

    /// Embedding dimension `D`.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert_eq!((bank.dim(), bank.templates(), bank.points()), (2, 1, 1));
    /// ```
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of candidate templates `K`.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert_eq!(bank.templates(), 1);
    /// ```
    pub fn templates(&self) -> usize {
        self.templates
    }

    /// Number of 3D points `N`.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert_eq!(bank.points(), 1);
    /// ```
    pub fn points(&self) -> usize {
        self.points
    }

    /// The embedding of `point` in `template` (zeros where invisible). Panics out of range, like
    /// slice indexing.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert_eq!(bank.embedding(0, 0), &[1.0, 0.0]);
    /// ```
    pub fn embedding(&self, point: usize, template: usize) -> &[f32] {
        let j = point * self.templates + template;
        &self.data[j * self.dim..(j + 1) * self.dim]
    }

    /// Whether `point` is visible in `template` (false out of range).
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert!(bank.is_visible(0, 0) && !bank.is_visible(0, 1) && !bank.is_visible(1, 0));
    /// ```
    pub fn is_visible(&self, point: usize, template: usize) -> bool {
        point < self.points && template < self.templates && self.visible[point * self.templates + template]
    }

    /// The templates `point` is visible in, ascending. Panics if `point >= N`.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(1, 2, 1, vec![1.0, 2.0], vec![false, true]).unwrap();
    /// assert_eq!(bank.visible_templates(0).collect::<Vec<_>>(), vec![1]);
    /// ```
    pub fn visible_templates(&self, point: usize) -> impl Iterator<Item = usize> + '_ {
        let row = &self.visible[point * self.templates..(point + 1) * self.templates];
        row.iter().enumerate().filter(|(_, v)| **v).map(|(k, _)| k)
    }
}

/// Which templates span each subspace of a search: entry `i` is a point of a [`TemplateBank`]
/// and a list of its visible templates (distinct). Entries may repeat a point (one per TTA round).
///
/// ```
/// use rayemb_subspace::{TemplateBank, TemplateSubsets, SubspaceError};
/// let bank = TemplateBank::new(1, 3, 2, vec![1.0; 6], vec![true, true, false, true, true, true])?;
/// let subsets = TemplateSubsets::from_lists(&bank, &[(0, vec![1, 0]), (1, vec![2])])?;
/// assert_eq!(subsets.get(0), (0, &[1, 0][..]));
/// let hidden = TemplateSubsets::from_lists(&bank, &[(0, vec![2])]).unwrap_err();
/// assert!(matches!(hidden, SubspaceError::InvalidSubset { point: 0, .. }));
/// # Ok::<(), SubspaceError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TemplateSubsets {
    points: Vec<usize>,
    offsets: Vec<usize>,
    templates: Vec<usize>,
}

impl TemplateSubsets {
    /// Checks `(point, templates)` lists against `bank`: indices in range, templates visible and
    /// distinct.
    ///
    /// ```
    /// # use rayemb_subspace::{TemplateBank, TemplateSubsets};
    /// # let bank = TemplateBank::new(1, 2, 1, vec![1.0, 2.0], vec![true, true]).unwrap();
    /// assert!(TemplateSubsets::from_lists(&bank, &[(0, vec![1, 1])]).is_err());
    /// ```
    pub fn from_lists(bank: &TemplateBank, lists: &[(usize, Vec<usize>)]) -> Result<Self, SubspaceError> {
        let mut out = Self::default();
        for (point, templates) in lists {
            out.push_checked(bank, *point, templates)?;
        }
        Ok(out)
    }

    /// Appends one entry after checking it against `bank`.
    pub(crate) fn push_checked(
        &mut self,
        bank: &TemplateBank,
        point: usize,
        templates: &[usize],
    ) -> Result<(), SubspaceError> {
        if point >= bank.points() {
            return Err(SubspaceError::PointOutOfRange { index: point, len: bank.points() });
        }
        for (j, &t) in templates.iter().enumerate() {
            if t >= bank.templates() {
                return Err(SubspaceError::TemplateOutOfRange { point, template: t, templates: bank.templates() });
            }
            if !bank.is_visible(point, t) {
                return Err(SubspaceError::InvalidSubset { point, reason: "names a template the point is hidden in" });
            }
            if templates[..j].contains(&t) {
                return Err(SubspaceError::InvalidSubset { point, reason: "names a template twice" });
            }
        }
        self.push(point, templates);
        Ok(())
    }

    /// Appends one entry known to be valid.
    pub(crate) fn push(&mut self, point: usize, templates: &[usize]) {
        if self.offsets.is_empty() {
            self.offsets.push(0);
        }
        self.points.push(point);
        self.templates.extend_from_slice(templates);
        self.offsets.push(self.templates.len());
    }

    /// Number of entries.
    ///
    /// ```
    /// assert_eq!(rayemb_subspace::TemplateSubsets::default().len(), 0);
    /// ```
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no entries.
    ///
    /// ```
    /// assert!(rayemb_subspace::TemplateSubsets::default().is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Entry `i`: its point and its templates. Panics if `i >= len()`.
    ///
    /// ```
    /// # use rayemb_subspace::{TemplateBank, TemplateSubsets};
    /// # let bank = TemplateBank::new(1, 2, 1, vec![1.0, 2.0], vec![true, true]).unwrap();
    /// let s = TemplateSubsets::from_lists(&bank, &[(0, vec![1])])?;
    /// assert_eq!(s.get(0), (0, &[1][..]));
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn get(&self, i: usize) -> (usize, &[usize]) {
        (self.points[i], &self.templates[self.offsets[i]..self.offsets[i + 1]])
    }
}
