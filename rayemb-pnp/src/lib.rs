//! Pose from 2D-3D correspondences (not built yet).
//!
//! This crate will hold a hand-written EPnP inside MAGSAC++ with PROSAC-style ordering, local
//! optimisation and a Levenberg-Marquardt polish of the reprojection error.
#![deny(missing_docs)]
