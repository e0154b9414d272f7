//! Ray-embedding subspaces and the correspondence search of RayEmb (Shrestha et al., ACCV 2024):
//! for each 3D point, the subspace spanned by its template embeddings, and the pixel of the query
//! X-ray whose embedding lies closest to it.
//!
//! - [`Subspace`]: an orthonormal basis `U` (`D x r`) of a point's `T` template embeddings from
//!   faer's thin SVD with the rank cut of numpy's / torch's `pinv` ([`rank_tolerance`]), so
//!   `U U^T` is the paper's `P = F F^+` (Eq. 5). [`SubspaceSet`] stacks `N` of them.
//! - [`search`]: the similarity `sim(x) = |U^T e(x)| / |e(x)|` (Eq. 6) of every pixel for all `N`
//!   points at once, a tiled GEMM with the maximum fused in ([`similarity`] explains the algebra
//!   and the tiling), returning per point a [`Peak`]: argmax pixel, peak similarity, the best
//!   similarity outside a radius (a peak-ratio confidence) and a sub-pixel peak. [`search_into`]
//!   is the allocation-free kernel; [`heatmap`] materialises one point's heatmap for figures.
//! - [`top_k`]: the best points by peak similarity.
//! - [`tta`]: test-time augmentation over template subsets drawn from a [`TemplateBank`]
//!   (seeded random subsets, or the templates nearest to a pose guess).
//! - [`coarse_to_fine()`]: search a downsampled map, refine at full resolution
//!   ([`mod@coarse_to_fine`] describes the method).
//! - [`naive`]: the paper's formulation (`D x D` projector, `P e`, cosine), as reference and
//!   baseline; [`synthetic`]: seeded workloads for benchmarks and tests.
//!
//! **Frames.** Pixel locations follow `rayemb-geom`'s pixel frame: pixel `(row r, col c)` covers
//! `u in [c, c + 1)`, `v in [r, r + 1)`, its centre is `(c + 0.5, r + 0.5)`; [`Peak::u`] and
//! [`Peak::v`] are sub-pixel positions in that frame. Embeddings are `f32`.
//!
//! **Speed.** On the paper's workload (3000 points, `T = 4`, `D = 32`, 224 x 224 pixels; the
//! paper reports about 1000 ms plus 10 x 200 ms of TTA on an RTX 3090) a 2-core AVX-512 Xeon,
//! otherwise idle, measured: the exhaustive pass in 165-174 ms (87-90% of faer's 1024^3 f32
//! matmul rate), 10 TTA rounds of the top 600 in 334-352 ms, coarse-to-fine in 33-40 ms at
//! factor 4 (about 80-100 ms at the default factor 2), and the paper's `D x D` projector
//! formulation ([`naive`]) 17-21 times slower than the exhaustive pass. `cargo run --release
//! --example subspace_throughput` measures these (medians; the last line is JSON), and
//! `cargo bench --bench subspace` benchmarks them.
//!
//! # Example
//! ```
//! use rayemb_subspace::{SearchConfig, SubspaceSet, SyntheticConfig, SyntheticWorkload, TemplateSubsets,
//!                       TtaConfig, run_tta, search, top_k};
//!
//! // A smooth random query map and 50 points, each with a planted peak at its true pixel.
//! let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(48, 48).with_points(50))?;
//!
//! // One subspace per point from its first four visible templates, searched exhaustively.
//! let lists: Vec<_> = (0..50).map(|i| (i, w.bank.visible_templates(i).take(4).collect())).collect();
//! let set = SubspaceSet::from_bank(&w.bank, &TemplateSubsets::from_lists(&w.bank, &lists)?)?;
//! let peaks = search(&w.map, &set, &SearchConfig::default())?;
//! let best = top_k(&peaks, 10);
//! let p = peaks[best[0]].unwrap();
//! assert!(p.value > 0.9 && p.second <= p.value);
//! let (row, col) = w.truth[best[0]];
//! assert!(p.row.abs_diff(row) <= 2 && p.col.abs_diff(col) <= 2);
//!
//! // The paper's pipeline: top 10 of 50, then 3 rounds of test-time augmentation.
//! let matches = run_tta(&w.map, &w.bank, &TtaConfig::default().with_top_k(10).with_rounds(3))?;
//! assert_eq!(matches.len(), 10);
//! # Ok::<(), rayemb_subspace::SubspaceError>(())
//! ```
#![deny(missing_docs)]

pub mod coarse_to_fine;
mod embedding;
mod error;
mod kernel;
pub mod naive;
mod peak;
mod search_config;
mod selection;
pub mod similarity;
mod subspace;
pub mod synthetic;
mod template;
pub mod tta;

pub use coarse_to_fine::{CoarseToFineConfig, coarse_to_fine, coarse_to_fine_into};
pub use embedding::EmbeddingMap;
pub use error::SubspaceError;
pub use peak::{Peak, subpixel_offset};
pub use search_config::SearchConfig;
pub use selection::{top_k, top_k_by};
pub use similarity::{SearchScratch, heatmap, search, search_into};
pub use subspace::{Subspace, SubspaceSet, rank_tolerance};
pub use synthetic::{SyntheticConfig, SyntheticWorkload};
pub use template::{TemplateBank, TemplateSubsets};
pub use tta::{
    Correspondence, Ranking, SearchMode, TemplateSelection, TtaConfig, augment, choose_subsets, first_round, run_tta,
};
