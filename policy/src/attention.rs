//! Relative 3D attention (MODEL.md, "Relative 3D attention"): the rotary 3D position
//! encoding and multi-head cross-attention with it, shared by the keypose head (act3d) and
//! the trajectory denoiser.

use tch::{nn, nn::Module, Kind, Tensor};

// ---------------------------------------------------------------------------------------
// Relative 3D rotary position encoding

/// Rotary 3D encoding (MODEL.md, "Relative 3D attention"): d = F/3 channels per axis,
/// theta_j = 10000^(-j/d) for j = 0, 2, ..., d-2; channel pair (2i, 2i+1) of an axis turns
/// by coordinate * theta_i. Applied to queries and keys over the full width, so the logit
/// of two tokens depends only on their relative position.
#[derive(Debug, Clone, Copy)]
pub struct Rotary3d {
    pub dim: i64,
    pub position_scale: f64,
}

impl Rotary3d {
    /// (cos, sin), each (B, N, F), for positions (B, N, 3).
    pub fn encode(&self, xyz: &Tensor) -> (Tensor, Tensor) {
        let d = self.dim / 3;
        let j = Tensor::arange_start_step(0, d, 2, (Kind::Float, xyz.device()));
        let theta = (j * (-(10000f64.ln()) / d as f64)).exp(); // (d/2)
        let angles = (xyz.to_kind(Kind::Float) * self.position_scale).unsqueeze(-1) * theta; // (B, N, 3, d/2)
        let angles = angles.repeat_interleave_self_int(2, -1, None).flatten(-2, -1); // (B, N, F)
        (angles.cos(), angles.sin())
    }

    /// The encoding of tokens without a position (no rotation), broadcasting over (B, N).
    pub fn unpositioned(&self, device: tch::Device) -> (Tensor, Tensor) {
        (Tensor::ones([1, 1, self.dim], (Kind::Float, device)), Tensor::zeros([1, 1, self.dim], (Kind::Float, device)))
    }

    /// Rotate channel pairs of x (B, N, F) by the encoded angles.
    pub fn apply(x: &Tensor, cos_sin: &(Tensor, Tensor)) -> Tensor {
        let size = x.size();
        let pairs = x.reshape([size[0], size[1], size[2] / 2, 2]);
        let rotated = Tensor::stack(&[-pairs.select(-1, 1), pairs.select(-1, 0)], -1).reshape(size.as_slice());
        x * &cos_sin.0 + rotated * &cos_sin.1
    }
}

// ---------------------------------------------------------------------------------------
// Attention

/// Multi-head attention with rotary positions on queries and keys (not values).
#[derive(Debug)]
pub struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    out: nn::Linear,
    heads: i64,
}

/// Tokens with their rotary encoding and an optional key mask (B, N) (true = attend).
pub struct Tokens<'a> {
    pub features: &'a Tensor,
    pub rotary: &'a (Tensor, Tensor),
    pub mask: Option<&'a Tensor>,
}

impl Attention {
    pub fn new(p: nn::Path, dim: i64, heads: i64) -> Attention {
        let lin = |name: &str| nn::linear(&p / name, dim, dim, Default::default());
        Attention { q: lin("q"), k: lin("k"), v: lin("v"), out: lin("out"), heads }
    }

    fn split(&self, t: Tensor) -> Tensor {
        let s = t.size(); // (B, N, F) -> (B, heads, N, F / heads)
        t.reshape([s[0], s[1], self.heads, s[2] / self.heads]).transpose(1, 2)
    }

    /// Rotated, head-split keys and values of the context: (B, heads, M, F/heads) each. A
    /// context that does not change (the scene over all denoising steps) is projected once.
    pub fn keys_values(&self, ctx: &Tokens) -> (Tensor, Tensor) {
        let k = Rotary3d::apply(&self.k.forward(ctx.features), ctx.rotary);
        (self.split(k), self.split(self.v.forward(ctx.features)))
    }

    fn queries(&self, x: &Tokens) -> Tensor {
        self.split(Rotary3d::apply(&self.q.forward(x.features), x.rotary))
    }

    /// Attention logits (B, heads, N, M), for tests of the relative encoding.
    pub fn logits(&self, x: &Tokens, ctx: &Tokens) -> Tensor {
        let (q, (k, _)) = (self.queries(x), self.keys_values(ctx));
        let dh = q.size()[3] as f64;
        q.matmul(&k.transpose(-2, -1)) / dh.sqrt()
    }

    /// Attend from x to projected keys/values with an optional key mask (B, M).
    pub fn attend(&self, x: &Tokens, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let s = x.features.size();
        let q = self.queries(x);
        let mask = mask.map(|m| m.unsqueeze(1).unsqueeze(1)); // (B, 1, 1, M)
        let o = Tensor::scaled_dot_product_attention(&q, k, v, mask.as_ref(), 0.0, false, None, false);
        self.out.forward(&o.transpose(1, 2).reshape([s[0], s[1], s[2]]))
    }

    pub fn forward(&self, x: &Tokens, ctx: &Tokens) -> Tensor {
        let (k, v) = self.keys_values(ctx);
        self.attend(x, &k, &v, ctx.mask)
    }
}

/// Post-norm cross-attention block: x = LN(x + MHA(x, ctx)); x = LN(x + FFN(x)).
#[derive(Debug)]
pub struct CrossBlock {
    attention: Attention,
    norm1: nn::LayerNorm,
    ffn1: nn::Linear,
    ffn2: nn::Linear,
    norm2: nn::LayerNorm,
}

impl CrossBlock {
    pub fn new(p: nn::Path, dim: i64, heads: i64) -> CrossBlock {
        CrossBlock {
            attention: Attention::new(&p / "attention", dim, heads),
            norm1: nn::layer_norm(&p / "norm1", vec![dim], Default::default()),
            ffn1: nn::linear(&p / "ffn1", dim, 4 * dim, Default::default()),
            ffn2: nn::linear(&p / "ffn2", 4 * dim, dim, Default::default()),
            norm2: nn::layer_norm(&p / "norm2", vec![dim], Default::default()),
        }
    }

    pub fn forward(&self, x: &Tokens, ctx: &Tokens) -> Tensor {
        let h = self.norm1.forward(&(x.features + self.attention.forward(x, ctx)));
        self.norm2.forward(&(&h + self.ffn2.forward(&self.ffn1.forward(&h).relu())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{max_abs, rand};
    use tch::Device;

    #[test]
    fn rotary_logits_invariant_to_translating_all_tokens() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let (f, heads) = (48, 4);
        let attn = Attention::new(vs.root() / "a", f, heads);
        let rotary = Rotary3d { dim: f, position_scale: 100.0 };
        let (x, cx) = (rand(&[2, 5, f]), rand(&[2, 7, f]));
        let (px, pc) = (rand(&[2, 5, 3]) * 0.3, rand(&[2, 7, 3]) * 0.3);
        let shift = Tensor::from_slice(&[0.37f32, -0.52, 0.21]);
        let logits = |px: &Tensor, pc: &Tensor| {
            let (rx, rc) = (rotary.encode(px), rotary.encode(pc));
            attn.logits(&Tokens { features: &x, rotary: &rx, mask: None }, &Tokens { features: &cx, rotary: &rc, mask: None })
        };
        let a = logits(&px, &pc);
        let b = logits(&(&px + &shift), &(&pc + &shift));
        assert!(max_abs(&(&a - &b)) < 1e-3 * max_abs(&a), "translation changed logits by {}", max_abs(&(&a - &b)));
        // ...while moving one set relative to the other changes them
        let c = logits(&(&px + &shift), &pc);
        assert!(max_abs(&(&a - &c)) > 0.1);
        // 15-channel heads split a rotary pair across heads: per-head invariance breaks
        let attn15 = Attention::new(vs.root() / "b", 60, 4);
        let rot60 = Rotary3d { dim: 60, position_scale: 100.0 };
        let (y, cy) = (rand(&[2, 5, 60]), rand(&[2, 7, 60]));
        let l15 = |px: &Tensor, pc: &Tensor| {
            let (rx, rc) = (rot60.encode(px), rot60.encode(pc));
            attn15.logits(&Tokens { features: &y, rotary: &rx, mask: None }, &Tokens { features: &cy, rotary: &rc, mask: None })
        };
        let d = l15(&px, &pc) - l15(&(&px + &shift), &(&pc + &shift));
        assert!(max_abs(&d) > 1e-2, "odd head width unexpectedly invariant");
    }
}
