//! A tiny real forward pass through tch, for `harness doctor`: proves libtorch is linked,
//! the attention kernel runs, and results are reproducible from a seed. And the image
//! trunk alone, for checking a converted pretrained backbone against its source.

use std::path::Path;

use tch::{nn, nn::Module, Device, Kind, Tensor};

use crate::encoder::Trunk;
use crate::config::Config;
use crate::error::PolicyError;

/// The features at strides 2, 4, 8, ... (finest first) that `cfg`'s image trunk computes
/// for RGB images (N, H, W, 3) uint8, through the encoder's own normalisation, with the
/// backbone slot's weights from `weights` (a safetensors file, as `backbone.weights`
/// loads) or, without, the seeded initialisation (`seed`).
pub fn backbone_features(cfg: &Config, weights: Option<&Path>, images: &Tensor, seed: i64) -> Result<Vec<Tensor>, PolicyError> {
    let s = images.size();
    if s.len() != 4 || s[3] != 3 || images.kind() != Kind::Uint8 {
        return Err(PolicyError::Input(format!("images: expected (N, H, W, 3) uint8, got {:?} {:?}", s, images.kind())));
    }
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let trunk = Trunk::new(vs.root() / crate::checkpoint::ENCODER / "backbone", &cfg.backbone);
    if let Some(path) = weights {
        crate::train::load_backbone(&vs, path)?;
    }
    let rgb = images.permute([0, 3, 1, 2]).contiguous().to_kind(Kind::Float) / 255.0;
    Ok(tch::no_grad(|| trunk.forward(&trunk.normalise(rgb))))
}

/// Names and shapes of the variables in the backbone slot of `cfg` (without the
/// `backbone.` prefix): the layout a converted weights file must have.
pub fn backbone_layout(cfg: &Config) -> Vec<(String, Vec<i64>)> {
    let vs = nn::VarStore::new(Device::Cpu);
    let _trunk = Trunk::new(vs.root() / crate::checkpoint::ENCODER / "backbone", &cfg.backbone);
    let mut out: Vec<(String, Vec<i64>)> =
        vs.variables().into_iter().map(|(n, t)| (n.strip_prefix(crate::train::BACKBONE_SLOT).unwrap_or(&n).to_string(), t.size())).collect();
    out.sort();
    out
}

/// What the forward pass produced.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeReport {
    /// Output shape, (batch, queries, features).
    pub shape: Vec<i64>,
    /// Sum of the output: the same seed gives the same value.
    pub checksum: f64,
    pub torch_threads: i32,
    pub cuda_available: bool,
}

/// One cross-attention layer (projections + fused scaled-dot-product attention) on seeded
/// random tokens; errors if the output is not finite.
pub fn forward_check(seed: i64) -> Result<ProbeReport, String> {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let root = vs.root();
    let (batch, queries, keys, features, heads) = (2i64, 16i64, 64i64, 24i64, 4i64);
    let q_proj = nn::linear(&root / "q", features, features, Default::default());
    let k_proj = nn::linear(&root / "k", features, features, Default::default());
    let v_proj = nn::linear(&root / "v", features, features, Default::default());
    let x = Tensor::randn([batch, queries, features], (Kind::Float, Device::Cpu));
    let ctx = Tensor::randn([batch, keys, features], (Kind::Float, Device::Cpu));
    // (B, N, F) -> (B, heads, N, F / heads)
    let split = |t: Tensor, n: i64| t.view([batch, n, heads, features / heads]).transpose(1, 2);
    let q = split(q_proj.forward(&x), queries);
    let k = split(k_proj.forward(&ctx), keys);
    let v = split(v_proj.forward(&ctx), keys);
    let out = Tensor::scaled_dot_product_attention(&q, &k, &v, None::<&Tensor>, 0.0, false, None, false)
        .transpose(1, 2)
        .reshape([batch, queries, features]);
    let checksum = out.sum(Kind::Double).double_value(&[]);
    if !checksum.is_finite() {
        return Err(format!("attention output is not finite (sum = {checksum})"));
    }
    Ok(ProbeReport {
        shape: out.size(),
        checksum,
        torch_threads: tch::get_num_threads(),
        cuda_available: tch::Cuda::is_available(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_is_finite_and_seeded() {
        let a = forward_check(7).unwrap();
        let b = forward_check(7).unwrap();
        let c = forward_check(8).unwrap();
        assert_eq!(a.shape, vec![2, 16, 24]);
        assert_eq!(a.checksum, b.checksum);
        assert_ne!(a.checksum, c.checksum);
    }
}
