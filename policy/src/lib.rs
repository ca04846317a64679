//! ChainedDiffuser and its baselines (Xian et al., CoRL 2023), in Rust on tch.
//!
//! Modules: `geometry` (poses, SE(3), camera unprojection), `dataset` (MCAP episode files
//! into training samples), `probe` (a tiny forward pass for `harness doctor`), and, with the `python` feature, the pyo3 module
//! `chained_policy` (conversion and errors only).

pub mod dataset;
pub mod geometry;
pub mod probe;

#[cfg(feature = "python")]
mod python;
