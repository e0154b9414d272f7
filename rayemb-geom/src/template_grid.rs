//! The paper's grid of template views: `n x m` C-arm poses evenly spaced over LAO/RAO and
//! CRA/CAU ranges.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::carm::CArmPose;
use crate::error::{GeomError, finite, positive};

/// The most template views a grid may have: 4096 (the paper's grid has 324). Each view is a
/// rendered and embedded template, so the grid sizes a preparation's memory and time; a
/// config asking for more is refused ([`TemplateGrid::views`]) instead of allocating them.
pub const MAX_TEMPLATES: usize = 4096;

/// A regular grid of template views around an isocentre (CT world). The defaults are the paper's:
/// 18 x 18 = 324 views over ±45° LAO/RAO and ±22.5° CRA/CAU, endpoints included, no in-plane
/// rotation, at 850 mm from the isocentre.
///
/// ```
/// use rayemb_geom::TemplateGrid;
/// use rayemb_geom::nalgebra::Point3;
/// let grid = TemplateGrid::default();
/// let views = grid.views(Point3::origin())?;
/// assert_eq!(views.len(), 324);
/// assert!((views[0].lao_rao + 45f64.to_radians()).abs() < 1e-12);
/// assert!((views[323].cra_cau - 22.5f64.to_radians()).abs() < 1e-12);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TemplateGrid {
    /// LAO/RAO range `[min, max]` (radians).
    pub lao_rao: [f64; 2],
    /// CRA/CAU range `[min, max]` (radians).
    pub cra_cau: [f64; 2],
    /// Number of LAO/RAO steps (endpoints included).
    pub lao_rao_steps: usize,
    /// Number of CRA/CAU steps (endpoints included).
    pub cra_cau_steps: usize,
    /// Source-to-isocentre distance of every template (mm).
    pub source_to_isocenter: f64,
}

impl Default for TemplateGrid {
    fn default() -> Self {
        Self {
            lao_rao: [-45f64.to_radians(), 45f64.to_radians()],
            cra_cau: [-22.5f64.to_radians(), 22.5f64.to_radians()],
            lao_rao_steps: 18,
            cra_cau_steps: 18,
            source_to_isocenter: 850.0,
        }
    }
}

fn linspace(range: [f64; 2], steps: usize) -> impl Iterator<Item = f64> {
    (0..steps).map(move |i| {
        if steps == 1 {
            0.5 * (range[0] + range[1])
        } else {
            range[0] + (range[1] - range[0]) * i as f64 / (steps - 1) as f64
        }
    })
}

impl TemplateGrid {
    /// Sets the step counts.
    ///
    /// ```
    /// # use rayemb_geom::TemplateGrid; use rayemb_geom::nalgebra::Point3;
    /// let g = TemplateGrid::default().with_steps(3, 2);
    /// assert_eq!(g.len(), 6);
    /// ```
    pub fn with_steps(mut self, lao_rao_steps: usize, cra_cau_steps: usize) -> Self {
        self.lao_rao_steps = lao_rao_steps;
        self.cra_cau_steps = cra_cau_steps;
        self
    }

    /// Sets the angle ranges (radians).
    ///
    /// ```
    /// # use rayemb_geom::TemplateGrid;
    /// let g = TemplateGrid::default().with_ranges([-0.5, 0.5], [-0.2, 0.2]);
    /// assert_eq!(g.lao_rao, [-0.5, 0.5]);
    /// ```
    pub fn with_ranges(mut self, lao_rao: [f64; 2], cra_cau: [f64; 2]) -> Self {
        self.lao_rao = lao_rao;
        self.cra_cau = cra_cau;
        self
    }

    /// Sets the source-to-isocentre distance (mm) (default `850.0`).
    pub fn with_source_to_isocenter(mut self, d: f64) -> Self {
        self.source_to_isocenter = d;
        self
    }

    /// Number of views.
    ///
    /// ```
    /// # use rayemb_geom::TemplateGrid;
    /// assert_eq!(TemplateGrid::default().len(), 324);
    /// ```
    pub fn len(&self) -> usize {
        // Saturating: a grid read from a file may claim any counts.
        self.lao_rao_steps.saturating_mul(self.cra_cau_steps)
    }

    /// Whether the grid has no views.
    ///
    /// ```
    /// # use rayemb_geom::TemplateGrid;
    /// assert!(!TemplateGrid::default().is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `Ok` for a grid of 1 to [`MAX_TEMPLATES`] views.
    ///
    /// ```
    /// # use rayemb_geom::TemplateGrid;
    /// assert!(TemplateGrid::default().check_len().is_ok());
    /// assert!(TemplateGrid::default().with_steps(0, 3).check_len().is_err());
    /// let err = TemplateGrid::default().with_steps(100_000, 100_000).check_len().unwrap_err();
    /// assert!(err.to_string().contains("MAX_TEMPLATES"));
    /// ```
    pub fn check_len(&self) -> Result<(), GeomError> {
        if self.is_empty() {
            return Err(GeomError::InvalidRange { what: "template grid", reason: "zero steps".into() });
        }
        if self.len() > MAX_TEMPLATES {
            return Err(GeomError::InvalidRange {
                what: "template grid",
                reason: format!(
                    "{} x {} views, more than the {MAX_TEMPLATES} rayemb prepares (MAX_TEMPLATES)",
                    self.lao_rao_steps, self.cra_cau_steps
                ),
            });
        }
        Ok(())
    }

    /// The views around `isocenter` (CT world), LAO/RAO-major: view `i * cra_cau_steps + j` has
    /// the `i`-th LAO/RAO and the `j`-th CRA/CAU angle.
    ///
    /// ```
    /// # use rayemb_geom::TemplateGrid; use rayemb_geom::nalgebra::Point3;
    /// let views = TemplateGrid::default().with_steps(2, 3).views(Point3::origin())?;
    /// assert_eq!(views[1].lao_rao, views[0].lao_rao);
    /// assert!(TemplateGrid::default().with_steps(1 << 40, 1 << 40).views(Point3::origin()).is_err());
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn views(&self, isocenter: Point3<f64>) -> Result<Vec<CArmPose>, GeomError> {
        for (what, r) in [("LAO/RAO range", self.lao_rao), ("CRA/CAU range", self.cra_cau)] {
            finite(what, r[0])?;
            finite(what, r[1])?;
            if r[0] > r[1] {
                return Err(GeomError::InvalidRange { what, reason: format!("min {} > max {}", r[0], r[1]) });
            }
        }
        self.check_len()?;
        positive("source_to_isocenter", self.source_to_isocenter)?;
        let mut out = Vec::with_capacity(self.len());
        for a in linspace(self.lao_rao, self.lao_rao_steps) {
            for b in linspace(self.cra_cau, self.cra_cau_steps) {
                out.push(CArmPose::new(a, b, 0.0, self.source_to_isocenter, isocenter));
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_is_even_and_validated() {
        let views = TemplateGrid::default().views(Point3::origin()).unwrap();
        let step = views[18].lao_rao - views[0].lao_rao;
        assert!((step - 90f64.to_radians() / 17.0).abs() < 1e-12);
        let bad = TemplateGrid::default().with_ranges([1.0, -1.0], [0.0, 0.0]);
        assert!(bad.views(Point3::origin()).is_err());
        assert!(TemplateGrid::default().with_steps(0, 5).views(Point3::origin()).is_err());
    }
}
