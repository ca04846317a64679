//! ChainedDiffuser and its baselines (Xian et al., CoRL 2023), in Rust on tch.
//!
//! Modules: `config` (presets, validation), `act3d` (the scene and the ghost-point keypose head, losses),
//! `encoder` (trunk + FPN), `lifting` (pixels to world points), `attention` (relative 3D
//! rotary attention), `workspace` (the keypose box), `diffusion` (DDPM schedules and sampler),
//! `denoiser` (the local trajectory diffuser), `train` (AdamW training, resumable), `checkpoint`
//! (safetensors + config.json), `policy` (load + act), `geometry` (poses, SE(3), camera
//! unprojection), `augment` (training-time crops of RGB-D views, proprioception noise), `dataset` (MCAP episode files into training samples), `rng`, `probe` (a
//! tiny forward pass for `harness doctor`), `protocol` (the policy protocol's messages and
//! one served connection: the `policy-server` binary), and, with the `python` feature, the pyo3
//! module `chained_policy` (conversion and errors only).

pub mod act3d;
pub mod attention;
pub mod augment;
pub mod checkpoint;
pub mod clip_resnet;
pub mod config;
pub mod dataset;
pub mod denoiser;
pub mod diffusion;
pub mod encoder;
pub mod error;
pub mod geometry;
pub mod laps;
pub mod lifting;
pub mod policy;
pub mod probe;
pub mod protocol;
pub mod rng;
pub mod train;
pub mod workspace;

#[cfg(feature = "python")]
mod python;

/// Helpers of the unit tests beside the code.
#[cfg(test)]
pub(crate) mod test_util {
    use tch::{Device, Kind, Tensor};

    pub fn rand(shape: &[i64]) -> Tensor {
        Tensor::randn(shape, (Kind::Float, Device::Cpu))
    }

    pub fn max_abs(t: &Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }
}
