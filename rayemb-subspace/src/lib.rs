//! Ray-embedding subspaces and the similarity search (not built yet).
//!
//! This crate will hold the orthonormal subspace spanned by a 3D point's template embeddings,
//! the similarity `|Uᵀe| / |e|` over every pixel of a query embedding map as a tiled GEMM with a
//! fused argmax, top-k selection and test-time augmentation over template subsets.
#![deny(missing_docs)]
