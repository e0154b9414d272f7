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
/// A bank may keep only the embeddings one test-time augmentation can pick
/// ([`TemplateBank::for_tta`]): its subsets depend on the visible templates and the config
/// alone, so a few dozen of each point's hundreds of templates are ever read. Such a bank serves
/// that config only ([`TtaConfig::validate`](crate::TtaConfig::validate) refuses another), and
/// the embeddings it does not keep read as zeros.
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
    kept: Option<Kept>,
}

/// The embeddings a pruned bank keeps.
#[derive(Debug, Clone, PartialEq)]
struct Kept {
    /// Per `(point, template)`, its row of `data` (`point * K + template`); row 0 is zeros,
    /// the row of every embedding not kept.
    rows: Vec<u32>,
    /// What picks the subsets it was kept for (the config's description, compared whole).
    subsets: String,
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
        Ok(Self { dim, templates, points, data, visible, kept: None })
    }

    /// A bank keeping the embeddings of the `(point, template)` pairs `pairs` lists (each
    /// visible, each once, in any order), `data` a row of zeros and then their embeddings in that
    /// order (`(pairs.len() + 1) x D`), for the subsets `subsets` describes; the others read as
    /// the zeros.
    pub(crate) fn kept(
        dim: usize,
        (templates, points): (usize, usize),
        pairs: &[(usize, usize)],
        mut data: Vec<f32>,
        visible: Vec<bool>,
        subsets: String,
    ) -> Result<Self, SubspaceError> {
        if dim == 0 {
            return Err(SubspaceError::Empty { what: "template bank (D = 0)" });
        }
        check_len("template bank visibility", points * templates, visible.len())?;
        check_len("kept template embeddings", (pairs.len() + 1) * dim, data.len())?;
        let too_many = || SubspaceError::InvalidConfig {
            what: "template bank",
            reason: format!("{} kept embeddings, more than a u32 indexes", pairs.len()),
        };
        u32::try_from(pairs.len() + 1).map_err(|_| too_many())?;
        data[..dim].fill(0.0);
        let mut rows = vec![0u32; points * templates];
        for (row, (&(point, template), e)) in pairs.iter().zip(data[dim..].chunks_exact(dim)).enumerate() {
            let j = point * templates + template;
            if point >= points || template >= templates || !visible[j] || rows[j] != 0 {
                return Err(SubspaceError::InvalidConfig {
                    what: "kept template embeddings",
                    reason: format!("pair ({point}, {template}) is out of range, invisible or listed twice"),
                });
            }
            if let Some(d) = e.iter().position(|v| !v.is_finite()) {
                return Err(SubspaceError::NonFiniteTemplate { point, template, channel: d, value: e[d] });
            }
            rows[j] = (row + 1) as u32;
        }
        Ok(Self { dim, templates, points, data, visible, kept: Some(Kept { rows, subsets }) })
    }

    /// What picks the subsets a bank made by [`for_tta`](Self::for_tta) serves; `None` for a
    /// bank of every embedding.
    pub(crate) fn kept_for(&self) -> Option<&str> {
        self.kept.as_ref().map(|k| k.subsets.as_str())
    }

    /// How many embeddings the bank holds: `N x K`, or for a bank made by
    /// [`for_tta`](Self::for_tta) those it keeps.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert_eq!(bank.held(), 1);
    /// ```
    pub fn held(&self) -> usize {
        match &self.kept {
            None => self.points * self.templates,
            Some(_) => self.data.len() / self.dim - 1,
        }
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

    /// The embedding of `point` in `template` (zeros where invisible, and where a bank made by
    /// [`for_tta`](Self::for_tta) does not keep it). Panics out of range, like slice indexing.
    ///
    /// ```
    /// # let bank = rayemb_subspace::TemplateBank::new(2, 1, 1, vec![1.0, 0.0], vec![true]).unwrap();
    /// assert_eq!(bank.embedding(0, 0), &[1.0, 0.0]);
    /// ```
    pub fn embedding(&self, point: usize, template: usize) -> &[f32] {
        let j = point * self.templates + template;
        let row = match &self.kept {
            None => j,
            Some(k) => k.rows[j] as usize,
        };
        &self.data[row * self.dim..(row + 1) * self.dim]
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
