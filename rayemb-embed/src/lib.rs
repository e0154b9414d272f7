//! Ray-embedding encoders (not built yet).
//!
//! This crate will hold the candle encoder that maps every pixel of an X-ray or DRR to a D = 32
//! ray embedding, its self-supervised InfoNCE training on DRRs rendered by `rayemb-drr`, and
//! safetensors weights with the hyper-parameters that define them.
#![deny(missing_docs)]
