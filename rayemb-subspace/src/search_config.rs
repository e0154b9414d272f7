//! Tiling and peak settings of the exhaustive similarity search, shared by the search, the peak
//! extraction and the coarse-to-fine search.

use serde::{Deserialize, Serialize};

use crate::error::{SubspaceError, config};

/// The largest `cell_pixels`: per-point rescoring buffers live on the stack.
pub(crate) const MAX_CELL_PIXELS: usize = 1024;

/// Tiling and peak settings of the exhaustive search.
///
/// The defaults were measured on the paper-sized workload (3000 points, `D = 32`, `R = 4`,
/// 224 x 224 pixels) on a 2-core Xeon with AVX-512: a `512 x 192` block of `G` (384 KiB) sits
/// in L2 next to the `512 x 32` tile of `E^T` it came from.
///
/// ```
/// use rayemb_subspace::SearchConfig;
/// let config = SearchConfig::default().with_exclusion_radius(3.0).with_parallel(false);
/// assert_eq!(config.tile_pixels, 512);
/// assert_eq!(config.exclusion_radius, 3.0);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct SearchConfig {
    /// Pixels per tile (a multiple of `cell_pixels`).
    pub tile_pixels: usize,
    /// Points per tile (the tile of `G` has `tile_points * R` columns).
    pub tile_points: usize,
    /// Flat pixels per cell of the fused maximum (a multiple of 8, at most 1024).
    pub cell_pixels: usize,
    /// Radius in pixels around the peak excluded from the second peak (distance between pixel
    /// centres; pixels at distance `> exclusion_radius` compete).
    pub exclusion_radius: f64,
    /// Whether to run pixel tiles in parallel on rayon's current pool.
    pub parallel: bool,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self { tile_pixels: 512, tile_points: 48, cell_pixels: 64, exclusion_radius: 5.0, parallel: true }
    }
}

impl SearchConfig {
    /// Sets [`SearchConfig::tile_pixels`] (default `512`).
    pub fn with_tile_pixels(mut self, tile_pixels: usize) -> Self {
        self.tile_pixels = tile_pixels;
        self
    }

    /// Sets [`SearchConfig::tile_points`] (default `48`).
    pub fn with_tile_points(mut self, tile_points: usize) -> Self {
        self.tile_points = tile_points;
        self
    }

    /// Sets [`SearchConfig::cell_pixels`] (default `64`).
    pub fn with_cell_pixels(mut self, cell_pixels: usize) -> Self {
        self.cell_pixels = cell_pixels;
        self
    }

    /// Sets [`SearchConfig::exclusion_radius`] (default `5.0`).
    pub fn with_exclusion_radius(mut self, exclusion_radius: f64) -> Self {
        self.exclusion_radius = exclusion_radius;
        self
    }

    /// Sets [`SearchConfig::parallel`] (default `true`).
    pub fn with_parallel(mut self, parallel: bool) -> Self {
        self.parallel = parallel;
        self
    }

    /// Checks the settings.
    ///
    /// ```
    /// use rayemb_subspace::SearchConfig;
    /// assert!(SearchConfig::default().validate().is_ok());
    /// assert!(SearchConfig::default().with_cell_pixels(60).validate().is_err());
    /// assert!(SearchConfig::default().with_tile_pixels(96).validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), SubspaceError> {
        let c = self.cell_pixels;
        config(c >= 8 && c.checked_rem(8) == Some(0) && c <= MAX_CELL_PIXELS, "cell_pixels", || {
            format!("must be a multiple of 8 in [8, {MAX_CELL_PIXELS}], got {c}")
        })?;
        let t = self.tile_pixels;
        config(t >= c && t.checked_rem(c) == Some(0), "tile_pixels", || {
            format!("must be a positive multiple of cell_pixels {c}, got {t}")
        })?;
        config(self.tile_points >= 1, "tile_points", || "must be >= 1".to_string())?;
        let r = self.exclusion_radius;
        config(r.is_finite() && r >= 0.0, "exclusion_radius", || format!("must be finite and >= 0, got {r}"))
    }

    pub(crate) fn workers(&self) -> usize {
        if self.parallel { rayon::current_num_threads().max(1) } else { 1 }
    }
}

/// Cells of the whole image, padded to whole pixel tiles.
pub(crate) fn n_cells(pixels: usize, config: &SearchConfig) -> usize {
    pixels.div_ceil(config.tile_pixels) * (config.tile_pixels / config.cell_pixels)
}
