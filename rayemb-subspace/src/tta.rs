//! Test-time augmentation: search each selected point again with other template subsets and keep,
//! per point, the round with the highest peak.
//!
//! Round 0 builds every point's subspace from one subset of `T` of its visible templates and
//! searches all points ([`first_round`]); the `top_k` best peaks go on to rounds `1..=rounds`
//! ([`augment`]), each with another subset. (The original code's rounds all reused the same four
//! templates, so its TTA changed nothing; here every round draws a new subset where the point's
//! pool allows one.) All rounds of all selected points are stacked into one [`SubspaceSet`] and
//! searched in one pass, which keeps the GEMM tiles full.
//!
//! Subsets are a pure function of `(seed, point, round)`: each point has its own
//! `ChaCha8Rng` stream, seeded from `seed` and the point index, that draws its rounds in order,
//! retrying (up to 16 times) a draw that repeats an earlier round. A round whose subset still
//! repeats an earlier one (a pool of at most `T` templates) is skipped, since it would find the
//! same peak.

use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::coarse_to_fine::{CoarseToFineConfig, coarse_to_fine};
use crate::embedding::EmbeddingMap;
use crate::error::{SubspaceError, check_len, config};
use crate::peak::Peak;
use crate::peak::{best_pixel, complete_peak};
use crate::search_config::SearchConfig;
use crate::selection::top_k_by;
use crate::similarity::{SearchScratch, cell_maxima, search};
use crate::subspace::SubspaceSet;
use crate::template::{TemplateBank, TemplateSubsets};

/// How each round picks `T` of a point's visible templates.
///
/// ```
/// use rayemb_subspace::TemplateSelection;
/// // Rank 4 templates by their angular distance (radians) to the pose guess.
/// let nearest = TemplateSelection::Nearest { distances: vec![0.3, 0.1, 0.7, 0.2], pool: 3 };
/// assert_ne!(nearest, TemplateSelection::Random);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum TemplateSelection {
    /// Every round: a uniformly random `T`-subset of the point's visible templates.
    Random,
    /// Round 0: the `T` visible templates nearest to a pose guess; later rounds: random
    /// `T`-subsets of the point's `pool` nearest visible templates.
    Nearest {
        /// Per template (length `K`), its distance to the pose guess (any finite measure, e.g.
        /// the rotation angle between the template's pose and the guess).
        distances: Vec<f64>,
        /// How many of the nearest visible templates later rounds draw from (at least `T`).
        pool: usize,
    },
}

/// Which points count as the most confident: the `top_k` kept after round 0, and the order of
/// the result.
///
/// ```
/// use rayemb_subspace::Ranking;
/// assert_eq!(Ranking::default(), Ranking::Similarity);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Ranking {
    /// By peak similarity (the paper's choice).
    #[default]
    Similarity,
    /// By distinctiveness, `1 - second / peak` ([`Peak::peak_ratio`]): a point whose best rival
    /// peak elsewhere in the image is nearly as high is ambiguous however high its own peak.
    PeakRatio,
}

impl Ranking {
    /// The score of a peak under this ranking (higher is more confident).
    ///
    /// ```
    /// use rayemb_subspace::{Peak, Ranking};
    /// let p = Peak { row: 0, col: 0, value: 0.8, second: 0.6, u: 0.5, v: 0.5 };
    /// assert_eq!(Ranking::Similarity.score(&p), 0.8);
    /// assert!((Ranking::PeakRatio.score(&p) - 0.25).abs() < 1e-6);
    /// ```
    pub fn score(&self, peak: &Peak) -> f32 {
        match self {
            Ranking::Similarity => peak.value,
            Ranking::PeakRatio => 1.0 - peak.peak_ratio(),
        }
    }
}

/// How each round searches.
///
/// ```
/// use rayemb_subspace::{CoarseToFineConfig, SearchMode};
/// let mode = SearchMode::CoarseToFine(CoarseToFineConfig::default());
/// assert_ne!(mode, SearchMode::Exhaustive);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SearchMode {
    /// Every pixel ([`search`](crate::search())).
    Exhaustive,
    /// [`coarse_to_fine`](crate::coarse_to_fine()) with these settings.
    CoarseToFine(CoarseToFineConfig),
}

/// Settings of test-time augmentation; the default is the paper's: `T = 4` templates per
/// subspace, the top 600 points, 10 rounds; but each round searches coarse to fine
/// ([`SearchMode::CoarseToFine`]), not every pixel: on the registration benchmarks it gave the
/// exhaustive search's poses on nearly every view, in less time (docs/speed.md in the
/// repository).
///
/// ```
/// use rayemb_subspace::TtaConfig;
/// let c = TtaConfig::default().with_rounds(3).with_seed(7);
/// assert_eq!((c.templates_per_round, c.top_k, c.rounds, c.seed), (4, 600, 3, 7));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct TtaConfig {
    /// Templates per subspace `T`.
    pub templates_per_round: usize,
    /// Points kept after round 0.
    pub top_k: usize,
    /// Augmentation rounds after round 0.
    pub rounds: usize,
    /// Seed of the template subsets.
    pub seed: u64,
    /// How rounds pick templates.
    pub selection: TemplateSelection,
    /// How rounds search.
    pub mode: SearchMode,
    /// Tiling and exclusion radius of exhaustive rounds.
    pub search: SearchConfig,
    /// How the kept points are chosen and ordered.
    #[serde(default)]
    pub ranking: Ranking,
}

impl Default for TtaConfig {
    fn default() -> Self {
        Self {
            templates_per_round: 4,
            top_k: 600,
            rounds: 10,
            seed: 0,
            selection: TemplateSelection::Random,
            mode: SearchMode::CoarseToFine(CoarseToFineConfig::default()),
            search: SearchConfig::default(),
            ranking: Ranking::Similarity,
        }
    }
}

impl TtaConfig {
    /// Sets [`TtaConfig::templates_per_round`] (default `4`).
    pub fn with_templates_per_round(mut self, templates_per_round: usize) -> Self {
        self.templates_per_round = templates_per_round;
        self
    }

    /// Sets [`TtaConfig::top_k`] (default `600`).
    pub fn with_top_k(mut self, top_k: usize) -> Self {
        self.top_k = top_k;
        self
    }

    /// Sets [`TtaConfig::rounds`] (default `10`).
    pub fn with_rounds(mut self, rounds: usize) -> Self {
        self.rounds = rounds;
        self
    }

    /// Sets [`TtaConfig::seed`] (default `0`).
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Sets [`TtaConfig::selection`] (default `TemplateSelection::Random`).
    pub fn with_selection(mut self, selection: TemplateSelection) -> Self {
        self.selection = selection;
        self
    }

    /// Sets [`TtaConfig::mode`] (default `SearchMode::CoarseToFine(CoarseToFineConfig::default())`).
    pub fn with_mode(mut self, mode: SearchMode) -> Self {
        self.mode = mode;
        self
    }

    /// Sets [`TtaConfig::search`] (default `SearchConfig::default()`).
    pub fn with_search(mut self, search: SearchConfig) -> Self {
        self.search = search;
        self
    }

    /// Sets [`TtaConfig::ranking`] (default `Ranking::Similarity`).
    pub fn with_ranking(mut self, ranking: Ranking) -> Self {
        self.ranking = ranking;
        self
    }

    /// Checks the settings against a bank.
    ///
    /// ```
    /// use rayemb_subspace::{TemplateBank, TemplateSelection, TtaConfig};
    /// let bank = TemplateBank::new(1, 2, 1, vec![1.0, 2.0], vec![true, true])?;
    /// assert!(TtaConfig::default().validate(&bank).is_ok());
    /// let bad = TtaConfig::default().with_selection(TemplateSelection::Nearest { distances: vec![0.0], pool: 4 });
    /// assert!(bad.validate(&bank).is_err()); // one distance for two templates
    /// assert!(TtaConfig::default().with_rounds(usize::MAX).validate(&bank).is_err());
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn validate(&self, bank: &TemplateBank) -> Result<(), SubspaceError> {
        if let Some(kept) = bank.kept_for() {
            let mine = self.subsets_key();
            config(kept == mine, "template subsets", || {
                format!("the bank keeps only the embeddings of the subsets of {kept}, not of {mine}")
            })?;
        }
        check_subset_settings(self, bank.templates())?;
        // The augmented rounds of every kept point are stacked at once.
        let stacked = self.rounds.saturating_mul(self.top_k.min(bank.points()));
        config(stacked <= MAX_STACKED_SUBSPACES, "rounds", || {
            format!(
                "{} rounds of {} kept points are {stacked} subspaces, more than {MAX_STACKED_SUBSPACES}",
                self.rounds,
                self.top_k.min(bank.points())
            )
        })?;
        match &self.mode {
            SearchMode::Exhaustive => self.search.validate(),
            SearchMode::CoarseToFine(c) => c.validate(),
        }
    }
}

/// The settings that pick the template subsets, checked for `templates` templates.
fn check_subset_settings(c: &TtaConfig, templates: usize) -> Result<(), SubspaceError> {
    let t = c.templates_per_round;
    config(t >= 1, "templates_per_round", || "must be >= 1".to_string())?;
    if let TemplateSelection::Nearest { distances, pool } = &c.selection {
        check_len("template distances", templates, distances.len())?;
        config(distances.iter().all(|d| d.is_finite()), "distances", || "must all be finite".to_string())?;
        config(*pool >= t, "pool", || format!("must be >= templates_per_round {t}, got {pool}"))?;
    }
    Ok(())
}

impl TtaConfig {
    /// What picks the template subsets (the rest of the config does not), as the text a bank
    /// made by [`TemplateBank::for_tta`] records.
    fn subsets_key(&self) -> String {
        let selection = match &self.selection {
            TemplateSelection::Random => "random".to_string(),
            TemplateSelection::Nearest { distances, pool } => {
                let bits: Vec<String> = distances.iter().map(|d| format!("{:x}", d.to_bits())).collect();
                format!("the nearest {pool} by distances [{}]", bits.join(","))
            }
        };
        format!(
            "seed {}, {} templates per round, rounds 0..={}, selection {selection}",
            self.seed, self.templates_per_round, self.rounds
        )
    }
}

impl TemplateBank {
    /// A bank of `points` points in `templates` templates of `D = dim` that keeps only the
    /// embeddings `config`'s rounds can pick, `fill(point, template, out)` writing the embedding
    /// of each such visible pair into `out` (as [`TemplateBank::new`]'s data would hold it;
    /// called in parallel). `visible` is laid out as for [`TemplateBank::new`]. The subsets depend
    /// on the visible templates and on `config`'s seed, templates per round, rounds and selection
    /// alone, so the bank gives every search with `config` what a bank of all the embeddings
    /// gives, to the last bit, in a fraction of the memory (at most `(rounds + 1) x T` embeddings
    /// per point); a config that picks other subsets is refused ([`TtaConfig::validate`]).
    ///
    /// ```
    /// use rayemb_subspace::{TemplateBank, TtaConfig};
    /// // 2 points in 50 templates, D = 3, each visible everywhere; its embeddings a function of both.
    /// let e = |p: usize, t: usize, out: &mut [f32]| out.copy_from_slice(&[1.0, p as f32, t as f32]);
    /// let config = TtaConfig::default().with_rounds(2);
    /// let bank = TemplateBank::for_tta(3, 50, 2, vec![true; 100], &config, e)?;
    /// assert!(bank.held() <= 2 * 3 * 4);
    /// let mut full = vec![0f32; 2 * 50 * 3];
    /// full.chunks_exact_mut(3).enumerate().for_each(|(j, out)| e(j / 50, j % 50, out));
    /// let all = TemplateBank::new(3, 50, 2, full, vec![true; 100])?;
    /// let (subsets, _) = rayemb_subspace::choose_subsets(&bank, &[0, 1], 0, 2, false, &config)?;
    /// for i in 0..subsets.len() {
    ///     let (point, templates) = subsets.get(i);
    ///     for &t in templates {
    ///         assert_eq!(bank.embedding(point, t), all.embedding(point, t));
    ///     }
    /// }
    /// assert!(config.with_seed(1).validate(&bank).is_err());
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn for_tta(
        dim: usize,
        templates: usize,
        points: usize,
        visible: Vec<bool>,
        config: &TtaConfig,
        fill: impl Fn(usize, usize, &mut [f32]) + Sync,
    ) -> Result<Self, SubspaceError> {
        if dim == 0 {
            return Err(SubspaceError::Empty { what: "template bank (D = 0)" });
        }
        check_len("template bank visibility", points * templates, visible.len())?;
        check_subset_settings(config, templates)?;
        if config.rounds > MAX_STACKED_SUBSPACES {
            return Err(SubspaceError::InvalidConfig {
                what: "rounds",
                reason: format!("{} rounds, more than {MAX_STACKED_SUBSPACES}", config.rounds),
            });
        }
        let pairs: Vec<(usize, usize)> = (0..points)
            .into_par_iter()
            .flat_map_iter(|point| {
                let row = &visible[point * templates..(point + 1) * templates];
                let seen = row.iter().enumerate().filter(|(_, v)| **v).map(|(k, _)| k).collect();
                let mut picked: Vec<usize> = rounds_of(seen, point, config.rounds, config).concat();
                picked.sort_unstable();
                picked.dedup();
                picked.into_iter().map(move |t| (point, t))
            })
            .collect();
        let mut data = vec![0f32; (pairs.len() + 1) * dim];
        data[dim..].par_chunks_mut(dim).zip(&pairs).for_each(|(out, &(point, template))| fill(point, template, out));
        Self::kept(dim, (templates, points), &pairs, data, visible, config.subsets_key())
    }
}

/// The most subspaces the augmented rounds stack at once (`rounds x top_k`, the paper's 10 x
/// 600 = 6000): 2^20, 512 MiB of bases at D = 32, T = 4.
const MAX_STACKED_SUBSPACES: usize = 1 << 20;

/// One point's winning round.
///
/// ```
/// use rayemb_subspace::{Correspondence, Peak};
/// let c = Correspondence { point: 3, round: 2, peak: Peak { row: 1, col: 1, value: 0.9, second: 0.3, u: 1.5, v: 1.5 } };
/// assert_eq!(c.peak.center(), (1.5, 1.5));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Correspondence {
    /// The point (index into the [`TemplateBank`]).
    pub point: usize,
    /// The round whose subspace gave the peak (0 = the first round).
    pub round: usize,
    /// The peak, in the query's pixel frame.
    pub peak: Peak,
}

/// Template subsets of `points` for rounds `first..=last`, point-major (all rounds of the first
/// point, then the next); a round that repeats an earlier subset of its point is left out when
/// `skip_repeats`. Returns the subsets and each entry's `(index into points, round)`.
///
/// ```
/// use rayemb_subspace::{TemplateBank, TtaConfig, choose_subsets};
/// let bank = TemplateBank::new(1, 6, 1, vec![1.0; 6], vec![true; 6])?;
/// let config = TtaConfig::default().with_templates_per_round(2);
/// let (subsets, owners) = choose_subsets(&bank, &[0], 0, 3, false, &config)?;
/// assert_eq!((subsets.len(), owners[3]), (4, (0, 3)));
/// assert_eq!(subsets.get(2).1.len(), 2);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn choose_subsets(
    bank: &TemplateBank,
    points: &[usize],
    first: usize,
    last: usize,
    skip_repeats: bool,
    config: &TtaConfig,
) -> Result<(TemplateSubsets, Vec<(usize, usize)>), SubspaceError> {
    config.validate(bank)?;
    let mut subsets = TemplateSubsets::default();
    let mut owners = Vec::new();
    for (s, &point) in points.iter().enumerate() {
        if point >= bank.points() {
            return Err(SubspaceError::PointOutOfRange { index: point, len: bank.points() });
        }
        let rounds = point_rounds(bank, point, last, config);
        for (round, subset) in rounds.iter().enumerate().skip(first) {
            if skip_repeats && rounds[..round].contains(subset) {
                continue;
            }
            subsets.push(point, subset);
            owners.push((s, round));
        }
    }
    Ok((subsets, owners))
}

/// Subsets of rounds `0..=last` of one point (each sorted ascending).
fn point_rounds(bank: &TemplateBank, point: usize, last: usize, config: &TtaConfig) -> Vec<Vec<usize>> {
    rounds_of(bank.visible_templates(point).collect(), point, last, config)
}

/// Subsets of rounds `0..=last` of `point`, visible in the templates `visible` (ascending).
fn rounds_of(mut visible: Vec<usize>, point: usize, last: usize, config: &TtaConfig) -> Vec<Vec<usize>> {
    let t = config.templates_per_round;
    let mut rng = ChaCha8Rng::seed_from_u64(splitmix(config.seed ^ splitmix(point as u64)));
    let (first_pool, later_pool) = match &config.selection {
        TemplateSelection::Random => (visible.len(), visible.len()),
        TemplateSelection::Nearest { distances, pool } => {
            visible.sort_by(|&a, &b| distances[a].total_cmp(&distances[b]).then(a.cmp(&b)));
            (t.min(visible.len()), (*pool).min(visible.len()))
        }
    };
    let mut rounds: Vec<Vec<usize>> = Vec::with_capacity(last + 1);
    for round in 0..=last {
        let pool = if round == 0 { first_pool } else { later_pool };
        let k = t.min(pool);
        let mut subset = Vec::new();
        for _ in 0..16 {
            subset = sample(&mut rng, pool, k).into_iter().map(|j| visible[j]).collect();
            subset.sort_unstable();
            if !rounds.contains(&subset) {
                break;
            }
        }
        rounds.push(subset);
    }
    rounds
}

/// SplitMix64's finaliser: decorrelates the per-point seeds.
fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Round 0: one subspace per point of `bank` from its round-0 subset, searched as
/// `config.mode` says. Entry `i` is point `i`'s peak (`None` if it is visible in no template).
///
/// ```
/// use rayemb_subspace::{SyntheticConfig, SyntheticWorkload, TtaConfig, first_round};
/// let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(32, 32).with_points(4))?;
/// let peaks = first_round(&w.map, &w.bank, &TtaConfig::default())?;
/// assert_eq!(peaks.len(), 4);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn first_round(
    map: &EmbeddingMap,
    bank: &TemplateBank,
    config: &TtaConfig,
) -> Result<Vec<Option<Peak>>, SubspaceError> {
    let points: Vec<usize> = (0..bank.points()).collect();
    let (subsets, _) = choose_subsets(bank, &points, 0, 0, false, config)?;
    run_mode(map, &SubspaceSet::from_bank(bank, &subsets)?, config)
}

/// Rounds `1..=config.rounds` for the points of `seeds` (their round-0 results): returns, per
/// seed and in its order, the round with the highest peak (the seed itself if no round beats it;
/// ties keep the earlier round).
///
/// ```
/// use rayemb_subspace::{Correspondence, SyntheticConfig, SyntheticWorkload, TtaConfig, augment, first_round};
/// let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(32, 32).with_points(3))?;
/// let config = TtaConfig::default().with_rounds(4);
/// let seeds: Vec<Correspondence> = first_round(&w.map, &w.bank, &config)?
///     .into_iter()
///     .enumerate()
///     .filter_map(|(point, p)| p.map(|peak| Correspondence { point, round: 0, peak }))
///     .collect();
/// let best = augment(&w.map, &w.bank, &seeds, &config)?;
/// assert!(best.iter().zip(&seeds).all(|(b, s)| b.point == s.point && b.peak.value >= s.peak.value));
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn augment(
    map: &EmbeddingMap,
    bank: &TemplateBank,
    seeds: &[Correspondence],
    config: &TtaConfig,
) -> Result<Vec<Correspondence>, SubspaceError> {
    let mut best = seeds.to_vec();
    if config.rounds == 0 || seeds.is_empty() {
        config.validate(bank)?;
        return Ok(best);
    }
    let points: Vec<usize> = seeds.iter().map(|s| s.point).collect();
    let (subsets, owners) = choose_subsets(bank, &points, 1, config.rounds, true, config)?;
    let set = SubspaceSet::from_bank(bank, &subsets)?;
    match &config.mode {
        SearchMode::Exhaustive => {
            // Only the winners need a second peak and a sub-pixel fit: find every round's
            // argmax from the cell maxima, then complete the peaks of the winning rounds.
            let search = &config.search;
            let mut scratch = SearchScratch::new();
            scratch.reserve(map, &set, search)?;
            cell_maxima(map, &set, search, &mut scratch)?;
            let cells = scratch.cells();
            let argmax: Vec<Option<(usize, f32)>> =
                (0..set.len()).into_par_iter().map(|i| best_pixel(map, &set, i, cells, search)).collect();
            let mut winner: Vec<Option<(usize, usize, f32)>> = vec![None; seeds.len()];
            for (entry, (&(s, _), hit)) in owners.iter().zip(&argmax).enumerate() {
                let Some((flat, score)) = *hit else { continue };
                let beats_seed = score.max(0.0).sqrt() > seeds[s].peak.value;
                let beats_round = winner[s].is_none_or(|(_, _, w)| score > w);
                if beats_seed && beats_round {
                    winner[s] = Some((entry, flat, score));
                }
            }
            let done: Vec<(usize, Correspondence)> = winner
                .par_iter()
                .enumerate()
                .filter_map(|(s, w)| {
                    let (entry, flat, score) = (*w)?;
                    let peak = complete_peak(map, &set, entry, flat, score, cells, search);
                    Some((s, Correspondence { point: seeds[s].point, round: owners[entry].1, peak }))
                })
                .collect();
            for (s, c) in done {
                best[s] = c;
            }
        }
        SearchMode::CoarseToFine(c) => {
            let peaks = coarse_to_fine(map, &map.downsample(c.factor)?, &set, c)?;
            for (&(s, round), peak) in owners.iter().zip(peaks) {
                match peak {
                    Some(peak) if peak.value > best[s].peak.value => {
                        best[s] = Correspondence { point: best[s].point, round, peak };
                    }
                    _ => {}
                }
            }
        }
    }
    Ok(best)
}

/// The paper's pipeline: [`first_round`] over all points, the `top_k` best peaks, [`augment`];
/// returns the kept points' best rounds, most confident first ([`TtaConfig::ranking`]).
///
/// ```
/// use rayemb_subspace::{SyntheticConfig, SyntheticWorkload, TtaConfig, run_tta};
/// let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(32, 32).with_points(10))?;
/// let out = run_tta(&w.map, &w.bank, &TtaConfig::default().with_top_k(4).with_rounds(2))?;
/// assert_eq!(out.len(), 4);
/// assert!(out.windows(2).all(|p| p[0].peak.value >= p[1].peak.value));
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn run_tta(
    map: &EmbeddingMap,
    bank: &TemplateBank,
    config: &TtaConfig,
) -> Result<Vec<Correspondence>, SubspaceError> {
    let peaks = first_round(map, bank, config)?;
    let ranking = config.ranking;
    let seeds: Vec<Correspondence> = top_k_by(&peaks, config.top_k, |p| ranking.score(p))
        .into_iter()
        .filter_map(|point| peaks[point].map(|peak| Correspondence { point, round: 0, peak }))
        .collect();
    let mut out = augment(map, bank, &seeds, config)?;
    out.sort_by(|a, b| ranking.score(&b.peak).total_cmp(&ranking.score(&a.peak)).then(a.point.cmp(&b.point)));
    Ok(out)
}

fn run_mode(map: &EmbeddingMap, set: &SubspaceSet, config: &TtaConfig) -> Result<Vec<Option<Peak>>, SubspaceError> {
    match &config.mode {
        SearchMode::Exhaustive => search(map, set, &config.search),
        SearchMode::CoarseToFine(c) => coarse_to_fine(map, &map.downsample(c.factor)?, set, c),
    }
}
