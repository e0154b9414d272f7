//! Intensity-based pose refinement (not built yet).
//!
//! This crate will hold global and patch NCC between a DRR and an X-ray, the exact gradient of
//! the similarity with respect to the 6-DoF pose, and an Adam optimiser over se(3).
#![deny(missing_docs)]
