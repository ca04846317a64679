//! The Act3D-style keypose (macro-action) predictor of MODEL.md: the 3D scene encoder
//! (backbone + FPN, 2D-to-3D lifting, proprio and instruction tokens), relative 3D rotary
//! cross-attention, the three-stage ghost-point head and the rotation + gripper MLP, with
//! the training losses. Every layer is built from a path into the variable store, so the
//! checkpoint's tensor names read like this module tree (`backbone.stem.conv.weight`).

use tch::{nn, nn::Module, Device, Kind, Tensor};

use crate::clip_resnet::{self, ClipResNet50};
use crate::config::{BackboneKind, Config};
use crate::laps::Laps;
use crate::rng::Rng;

/// Fine tokens are at stride 2 (MODEL.md, scene encoder 1); coarse tokens at
/// `Config::coarse_stride`.
pub const FINE_STRIDE: i64 = 2;

/// Workspace box (m, world frame): min/max of the demo positions + a margin, stored in the
/// checkpoint so evaluation cannot use other bounds than training.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Workspace {
    pub const MARGIN: f64 = 0.04;

    /// The box around these positions, widened by `MARGIN`.
    pub fn around(positions: impl IntoIterator<Item = [f64; 3]>) -> Option<Workspace> {
        let mut it = positions.into_iter().peekable();
        it.peek()?;
        let (mut min, mut max) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in it {
            for a in 0..3 {
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
        }
        Some(Workspace { min: min.map(|v| v - Self::MARGIN), max: max.map(|v| v + Self::MARGIN) })
    }

    /// Bounds a network can be built for: finite, min below max by at least 1 mm per axis
    /// and at most `MAX_EXTENT` m.
    pub fn validate(&self) -> Result<(), String> {
        let ok = (0..3).all(|a| {
            let extent = self.max[a] - self.min[a];
            self.min[a].is_finite() && self.max[a].is_finite() && (1e-3..=Self::MAX_EXTENT).contains(&extent)
        });
        if ok {
            Ok(())
        } else {
            Err(format!(
                "min {:?} / max {:?}: each axis needs finite bounds with min below max by 1 mm to {} m",
                self.min,
                self.max,
                Self::MAX_EXTENT
            ))
        }
    }

    pub const MAX_EXTENT: f64 = 100.0;

    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }
}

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

// ---------------------------------------------------------------------------------------
// Backbone + FPN

#[derive(Debug)]
struct ConvNorm {
    conv: nn::Conv2D,
    norm: nn::GroupNorm,
}

impl ConvNorm {
    fn new(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> ConvNorm {
        let cfg = nn::ConvConfig { stride, padding: k / 2, bias: false, ..Default::default() };
        ConvNorm {
            conv: nn::conv2d(&p / "conv", cin, cout, k, cfg),
            norm: nn::group_norm(&p / "norm", (cout / 4).clamp(1, 8), cout, Default::default()),
        }
    }
    fn forward(&self, x: &Tensor) -> Tensor {
        self.norm.forward(&self.conv.forward(x))
    }
}

#[derive(Debug)]
struct BasicBlock {
    conv1: ConvNorm,
    conv2: ConvNorm,
    shortcut: Option<ConvNorm>,
}

impl BasicBlock {
    fn new(p: nn::Path, cin: i64, cout: i64, stride: i64) -> BasicBlock {
        BasicBlock {
            conv1: ConvNorm::new(&p / "conv1", cin, cout, 3, stride),
            conv2: ConvNorm::new(&p / "conv2", cout, cout, 3, 1),
            shortcut: (stride != 1 || cin != cout).then(|| ConvNorm::new(&p / "shortcut", cin, cout, 1, stride)),
        }
    }
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.conv2.forward(&self.conv1.forward(x).relu());
        let s = match &self.shortcut {
            Some(c) => c.forward(x),
            None => x.shallow_clone(),
        };
        (y + s).relu()
    }
}

/// The small ResNet trained from scratch: features at strides 2, 4 and 8.
#[derive(Debug)]
pub struct Backbone {
    stem: ConvNorm,
    layer1: BasicBlock,
    layer2: BasicBlock,
    layer3: BasicBlock,
}

impl Backbone {
    pub fn new(p: nn::Path, channels: [i64; 3]) -> Backbone {
        let [c2, c4, c8] = channels;
        Backbone {
            stem: ConvNorm::new(&p / "stem", 3, c2, 3, 2),
            layer1: BasicBlock::new(&p / "layer1", c2, c2, 1),
            layer2: BasicBlock::new(&p / "layer2", c2, c4, 2),
            layer3: BasicBlock::new(&p / "layer3", c4, c8, 2),
        }
    }

    /// images (N, 3, H, W) normalised -> features at strides 2, 4, 8.
    pub fn forward(&self, x: &Tensor) -> [Tensor; 3] {
        let s2 = self.layer1.forward(&self.stem.forward(x).relu());
        let s4 = self.layer2.forward(&s2);
        let s8 = self.layer3.forward(&s4);
        [s2, s4, s8]
    }
}

/// The image trunk in the `backbone.` slot (a pretrained one loads there, `backbone.*`
/// tensors of a safetensors file): the small ResNet, or CLIP's ResNet-50 (the paper's).
#[derive(Debug)]
pub enum Trunk {
    Small(Backbone),
    ClipRn50(ClipResNet50),
}

impl Trunk {
    pub fn new(p: nn::Path, cfg: &crate::config::BackboneConfig) -> Trunk {
        match cfg.kind {
            BackboneKind::Small => Trunk::Small(Backbone::new(p, cfg.channels)),
            BackboneKind::ClipRn50 => Trunk::ClipRn50(ClipResNet50::new(p)),
        }
    }

    /// Channels of the levels the FPN reads, finest first (strides 2, 4, 8, ...).
    pub fn channels(cfg: &crate::config::BackboneConfig) -> Vec<i64> {
        match cfg.kind {
            BackboneKind::Small => cfg.channels.to_vec(),
            BackboneKind::ClipRn50 => clip_resnet::CHANNELS.to_vec(),
        }
    }

    /// RGB in [0, 1] (N, 3, H, W) -> the trunk's input normalisation.
    pub fn normalise(&self, rgb: Tensor) -> Tensor {
        match self {
            Trunk::Small(_) => (rgb - 0.5) / 0.25,
            Trunk::ClipRn50(_) => {
                let stats = |v: [f64; 3]| Tensor::from_slice(&v.map(|x| x as f32)).view([1, 3, 1, 1]).to_device(rgb.device());
                (&rgb - stats(clip_resnet::PIXEL_MEAN)) / stats(clip_resnet::PIXEL_STD)
            }
        }
    }

    /// Features at strides 2, 4, 8, ... (finest first) of normalised images (N, 3, H, W).
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        match self {
            Trunk::Small(b) => b.forward(x).into(),
            Trunk::ClipRn50(c) => c.forward(x),
        }
    }
}

/// Feature pyramid over the trunk's levels (strides 2, 4, 8, ..., finest first): a 1x1
/// lateral convolution per level and the top-down sum from the coarsest level down to
/// stride 4; the coarse map is the output convolution at stride 8 (or 4), and the fine map
/// (stride 2) is fine_out(lateral_0(s2) + nearest_up(p4)) with 1x1 convolutions. The ghost
/// stages read the fine map at a few hundred tokens out of thousands, so it is computed at
/// those tokens only (`fine_at`): the same numbers as the whole map, at a fraction of its cost.
#[derive(Debug)]
struct Fpn {
    lateral: Vec<nn::Conv2D>,
    coarse_out: nn::Conv2D,
    fine_out: nn::Conv2D,
}

/// A 1x1 convolution applied to token rows (..., Cin) -> (..., Cout).
fn pointwise(conv: &nn::Conv2D, x: &Tensor) -> Tensor {
    let w = conv.ws.flatten(1, -1); // (Cout, Cin)
    x.linear(&w, conv.bs.as_ref())
}

impl Fpn {
    fn new(p: nn::Path, channels: &[i64], dim: i64) -> Fpn {
        assert!(channels.len() >= 3, "an FPN reads strides 2, 4 and 8 at least");
        let one = |q: nn::Path, cin: i64| nn::conv2d(q, cin, dim, 1, Default::default());
        let lateral = channels.iter().enumerate().map(|(i, &c)| one(&p / "lateral" / i, c)).collect();
        let three = nn::ConvConfig { padding: 1, ..Default::default() };
        Fpn { lateral, coarse_out: nn::conv2d(&p / "coarse_out", dim, dim, 3, three), fine_out: one(&p / "fine_out", dim) }
    }

    /// The coarse map (N, F, h/s, w/s) at `coarse_stride` s (the output convolution on the
    /// stride-8 or the stride-4 level) and p4 (N, F, h/4, w/4), the stride-4 level that the
    /// fine tokens upsample.
    fn forward(&self, f: &[Tensor], coarse_stride: i64) -> (Tensor, Tensor) {
        // top-down: p_k = lateral_k(f_k) + nearest_up(p_k+1), from the coarsest level to stride 4
        let top = f.len() - 1;
        let mut p = self.lateral[top].forward(&f[top]);
        let mut p8 = (top == 2).then(|| p.shallow_clone());
        for level in (1..top).rev() {
            let s = f[level].size();
            p = self.lateral[level].forward(&f[level]) + p.upsample_nearest2d([s[2], s[3]], None, None);
            if level == 2 {
                p8 = Some(p.shallow_clone());
            }
        }
        let p8 = p8.expect("the levels include stride 8");
        let coarse = self.coarse_out.forward(if coarse_stride == 4 { &p } else { &p8 });
        (coarse, p)
    }

    /// Fine features (B, k, F) from the stride-2 backbone features (B, k, c2) of k tokens
    /// and the p4 features (B, k, F) of the tokens' stride-4 parents.
    fn fine_at(&self, s2: &Tensor, p4: &Tensor) -> Tensor {
        pointwise(&self.fine_out, &(pointwise(&self.lateral[0], s2) + p4))
    }

    /// The whole fine map (N, F, h/2, w/2), as the plain FPN computes it (tests).
    #[cfg(test)]
    fn fine_map(&self, s2: &Tensor, p4: &Tensor) -> Tensor {
        let s = s2.size();
        self.fine_out.forward(&(self.lateral[0].forward(s2) + p4.upsample_nearest2d([s[2], s[3]], None, None)))
    }
}

// ---------------------------------------------------------------------------------------
// Scene encoding

/// A batch of observations as tensors (B = batch, C = cameras).
pub struct ObservationBatch {
    pub images: Tensor,          // (B, C, H, W, 3) uint8
    pub depth: Tensor,           // (B, C, H, W) float metres, 0 = no return
    pub intrinsics: Tensor,      // (B, C, 3, 3)
    pub camera_to_world: Tensor, // (B, C, 4, 4), OpenCV camera frame
    pub proprio: Tensor,         // (B, 8): xyz, quaternion wxyz, gripper
    pub instruction: Tensor,     // (B, L, D)
    pub instruction_mask: Tensor, // (B, L) bool
}

/// World xyz of every pixel, (N, H, W, 3), and its validity (N, H, W), for depth (N, H, W),
/// intrinsics (N, 3, 3) and camera-to-world (N, 4, 4); pixel centres at +0.5 (the same
/// model as geometry::unproject_depth, batched on tensors).
pub fn unproject(depth: &Tensor, intrinsics: &Tensor, camera_to_world: &Tensor) -> (Tensor, Tensor) {
    let s = depth.size();
    let (h, w) = (s[1], s[2]);
    let opts = (Kind::Float, depth.device());
    let d = depth.to_kind(Kind::Float);
    let k = intrinsics.to_kind(Kind::Float);
    let (fx, fy, cx, cy) = (k.select(1, 0).select(1, 0), k.select(1, 1).select(1, 1), k.select(1, 0).select(1, 2), k.select(1, 1).select(1, 2));
    let u = (Tensor::arange(w, opts) + 0.5).view([1, 1, w]);
    let v = (Tensor::arange(h, opts) + 0.5).view([1, h, 1]);
    let x = (u - cx.view([-1, 1, 1])) / fx.view([-1, 1, 1]) * &d;
    let y = (v - cy.view([-1, 1, 1])) / fy.view([-1, 1, 1]) * &d;
    let cam = Tensor::stack(&[x, y, d.shallow_clone()], -1); // (N, H, W, 3)
    let t = camera_to_world.to_kind(Kind::Float);
    let r = t.narrow(1, 0, 3).narrow(2, 0, 3); // (N, 3, 3)
    let trans = t.narrow(1, 0, 3).select(2, 3); // (N, 3)
    let world = cam.view([s[0], h * w, 3]).matmul(&r.transpose(1, 2)) + trans.unsqueeze(1);
    (world.view([s[0], h, w, 3]), d.gt(0.0))
}

/// Mean world xyz of the depth-valid pixels each stride x stride token covers: (N, h, w, 3)
/// and whether it covers any (N, h, w).
pub fn lift(xyz: &Tensor, valid: &Tensor, stride: i64) -> (Tensor, Tensor) {
    let v = valid.to_kind(Kind::Float).unsqueeze(1); // (N, 1, H, W)
    let p = xyz.permute([0, 3, 1, 2]) * &v; // (N, 3, H, W)
    let pool = |t: &Tensor| t.avg_pool2d([stride, stride], [stride, stride], [0, 0], false, true, None);
    let count = pool(&v); // fraction of valid pixels
    let mean = pool(&p) / count.clamp_min(1e-9);
    (mean.permute([0, 2, 3, 1]), count.squeeze_dim(1).gt(0.0))
}

/// Where each coarse and fine token is in the world (the mean of its valid pixels) and
/// whether any depth return backs it. A function of depth, intrinsics and camera pose
/// only, so training computes it once per sample (`TrainSet`), inference once per call.
pub struct LiftedPoints {
    pub coarse_xyz: Tensor,   // (B, Nc, 3)
    pub coarse_valid: Tensor, // (B, Nc) bool
    pub fine_xyz: Tensor,     // (B, Nf, 3)
    pub fine_valid: Tensor,   // (B, Nf) bool
}

impl LiftedPoints {
    /// Lift a batch: depth (B, C, H, W), intrinsics (B, C, 3, 3), camera_to_world (B, C, 4, 4),
    /// coarse tokens at `coarse_stride` pixels.
    pub fn of(depth: &Tensor, intrinsics: &Tensor, camera_to_world: &Tensor, coarse_stride: i64) -> LiftedPoints {
        let s = depth.size();
        let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
        let (xyz, valid) = unproject(&depth.view([b * c, h, w]), &intrinsics.view([b * c, 3, 3]), &camera_to_world.view([b * c, 4, 4]));
        let tokens = |stride: i64| {
            let (lx, lv) = lift(&xyz, &valid, stride);
            let n = c * (h / stride) * (w / stride);
            (lx.reshape([b, n, 3]), lv.reshape([b, n]))
        };
        let (coarse_xyz, coarse_valid) = tokens(coarse_stride);
        let (fine_xyz, fine_valid) = tokens(FINE_STRIDE);
        LiftedPoints { coarse_xyz, coarse_valid, fine_xyz, fine_valid }
    }

    /// The rows `idx` (a batch of samples out of a cached set).
    pub fn index_select(&self, idx: &Tensor) -> LiftedPoints {
        let pick = |t: &Tensor| t.index_select(0, idx);
        LiftedPoints { coarse_xyz: pick(&self.coarse_xyz), coarse_valid: pick(&self.coarse_valid), fine_xyz: pick(&self.fine_xyz), fine_valid: pick(&self.fine_valid) }
    }

    /// Rows of several batches, in order.
    pub fn cat(parts: &[LiftedPoints]) -> LiftedPoints {
        let cat = |f: &dyn Fn(&LiftedPoints) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
        LiftedPoints { coarse_xyz: cat(&|p| &p.coarse_xyz), coarse_valid: cat(&|p| &p.coarse_valid), fine_xyz: cat(&|p| &p.fine_xyz), fine_valid: cat(&|p| &p.fine_valid) }
    }

    pub fn to_device(&self, device: Device) -> LiftedPoints {
        let d = |t: &Tensor| t.to_device(device);
        LiftedPoints { coarse_xyz: d(&self.coarse_xyz), coarse_valid: d(&self.coarse_valid), fine_xyz: d(&self.fine_xyz), fine_valid: d(&self.fine_valid) }
    }
}

/// The encoded scene of a batch: what every ghost stage attends to.
pub struct Scene {
    pub coarse: Tensor,       // (B, Nc, F)
    pub coarse_xyz: Tensor,   // (B, Nc, 3)
    pub coarse_valid: Tensor, // (B, Nc) bool
    /// What the fine tokens are computed from (`Fpn::fine_at`): the stride-2 backbone
    /// features (B, Nf, c2), the FPN's stride-4 level (B, N4, F) and, per fine token, the
    /// index of its stride-4 parent (Nf,).
    pub fine_s2: Tensor,
    pub fine_p4: Tensor,
    pub fine_parent: Tensor,
    pub fine_xyz: Tensor,     // (B, Nf, 3)
    pub fine_valid: Tensor,   // (B, Nf) bool
    pub proprio: Tensor,      // (B, 1, F)
    pub proprio_xyz: Tensor,  // (B, 1, 3)
    pub instruction: Tensor,  // (B, L, F), position = origin
    pub instruction_mask: Tensor, // (B, L) bool
}

impl Scene {
    /// The scene with its learned tokens replaced by detached copies that collect
    /// gradients (leaves), and the (original, copy) pairs, so a benchmark can run the
    /// backward pass of the heads and of the encoder separately.
    pub fn detached(self) -> (Scene, Vec<(Tensor, Tensor)>) {
        let leaf = |t: &Tensor| t.detach().set_requires_grad(t.requires_grad());
        let (coarse, fine_s2, fine_p4) = (leaf(&self.coarse), leaf(&self.fine_s2), leaf(&self.fine_p4));
        let (proprio, instruction) = (leaf(&self.proprio), leaf(&self.instruction));
        let pairs = [(&self.coarse, &coarse), (&self.fine_s2, &fine_s2), (&self.fine_p4, &fine_p4), (&self.proprio, &proprio), (&self.instruction, &instruction)]
            .into_iter()
            .map(|(a, b)| (a.shallow_clone(), b.shallow_clone()))
            .collect();
        (Scene { coarse, fine_s2, fine_p4, proprio, instruction, ..self }, pairs)
    }

    /// Context tokens [visual, proprio, instruction] with positions and mask.
    fn context(&self, visual: &Tensor, xyz: &Tensor, valid: &Tensor) -> (Tensor, Tensor, Tensor) {
        let l = self.instruction.size()[1];
        let b = visual.size()[0];
        let origin = Tensor::zeros([b, l, 3], (Kind::Float, visual.device()));
        let proprio_valid = Tensor::ones([b, 1], (Kind::Bool, visual.device()));
        (
            Tensor::cat(&[visual, &self.proprio, &self.instruction], 1),
            Tensor::cat(&[xyz, &self.proprio_xyz, &origin], 1),
            Tensor::cat(&[valid, &proprio_valid, &self.instruction_mask], 1),
        )
    }

    /// The indices (B, k) of the `count` fine tokens nearest each centre (B, 3), invalid
    /// tokens last, with their xyz (B, k, 3) and validity (B, k).
    fn nearest_fine(&self, centre: &Tensor, count: i64) -> (Tensor, Tensor, Tensor) {
        let n = self.fine_xyz.size()[1];
        let k = count.min(n);
        let dist = (&self.fine_xyz - centre.unsqueeze(1)).square().sum_dim_intlist(-1, false, Kind::Float);
        let dist = dist.masked_fill(&self.fine_valid.logical_not(), f64::INFINITY);
        let (_, idx) = dist.topk(k, 1, false, true); // (B, k)
        let xyz = self.fine_xyz.gather(1, &idx.unsqueeze(-1).expand([-1, -1, 3], false), false);
        let valid = self.fine_valid.gather(1, &idx, false);
        (idx, xyz, valid)
    }
}

/// Rows `idx` (B, k) of tokens (B, N, F): (B, k, F).
fn gather_rows(tokens: &Tensor, idx: &Tensor) -> Tensor {
    let f = tokens.size()[2];
    tokens.gather(1, &idx.unsqueeze(-1).expand([-1, -1, f], false), false)
}

/// Per fine token (cam, y, x) at stride 2, the index of its stride-4 parent (cam, y/2, x/2)
/// in the token order (cam, row, column): nearest-neighbour upsampling by 2.
fn fine_parents(cameras: i64, fine_h: i64, fine_w: i64, device: Device) -> Tensor {
    let (h4, w4) = (fine_h / 2, fine_w / 2);
    let parents: Vec<i64> = (0..cameras)
        .flat_map(|c| (0..fine_h).flat_map(move |y| (0..fine_w).map(move |x| c * h4 * w4 + (y / 2) * w4 + x / 2)))
        .collect();
    Tensor::from_slice(&parents).to_device(device)
}

// ---------------------------------------------------------------------------------------
// Ghost points

/// n points uniform in the box, for each of `batch` samples: (B, n, 3).
pub fn sample_box(rng: &mut Rng, batch: i64, n: i64, ws: &Workspace, device: Device) -> Tensor {
    let values: Vec<f32> = (0..batch * n)
        .flat_map(|_| (0..3).map(|a| (ws.min[a] + rng.uniform() * (ws.max[a] - ws.min[a])) as f32).collect::<Vec<_>>())
        .collect();
    Tensor::from_slice(&values).view([batch, n, 3]).to_device(device)
}

/// Points (..., 3) moved onto the workspace box where they lie outside it.
pub fn clamp_to_workspace(points: &Tensor, ws: &Workspace) -> Tensor {
    let bound = |v: [f64; 3]| Tensor::from_slice(&v.map(|x| x as f32)).to_device(points.device());
    points.maximum(&bound(ws.min)).minimum(&bound(ws.max))
}

/// n points uniform in the ball of `radius` around each centre (B, 3): (B, n, 3).
pub fn sample_ball(rng: &mut Rng, centre: &Tensor, n: i64, radius: f64) -> Tensor {
    let b = centre.size()[0];
    let mut offsets = Vec::with_capacity((b * n * 3) as usize);
    for _ in 0..b * n {
        let d = [rng.normal(), rng.normal(), rng.normal()];
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
        let r = radius * rng.uniform().cbrt();
        offsets.extend(d.map(|v| (v / norm * r) as f32));
    }
    centre.to_kind(Kind::Float).unsqueeze(1) + Tensor::from_slice(&offsets).view([b, n, 3]).to_device(centre.device())
}

/// One ghost-point stage: a learned ghost embedding and a learned query token, each
/// cross-attending to the context; score = dot(query, ghost).
#[derive(Debug)]
struct GhostStage {
    ghost: Tensor,
    query: Tensor,
    blocks: Vec<CrossBlock>,
}

impl GhostStage {
    fn new(p: nn::Path, cfg: &Config) -> GhostStage {
        let f = cfg.embedding_dim;
        let init = nn::Init::Randn { mean: 0.0, stdev: 1.0 };
        GhostStage {
            ghost: p.var("ghost_embedding", &[f], init),
            query: p.var("query_embedding", &[f], init),
            blocks: (0..cfg.num_layers).map(|i| CrossBlock::new(&p / "blocks" / i, f, cfg.num_heads)).collect(),
        }
    }

    /// Scores (B, n) of ghost points (B, n, 3) and the query features (B, F).
    fn forward(&self, rotary: &Rotary3d, ghosts: &Tensor, query_xyz: &Tensor, ctx: (Tensor, Tensor, Tensor)) -> (Tensor, Tensor) {
        let s = ghosts.size();
        let (b, n, f) = (s[0], s[1], self.ghost.size()[0]);
        let tokens = Tensor::cat(&[self.query.view([1, 1, f]).expand([b, 1, f], false), self.ghost.view([1, 1, f]).expand([b, n, f], false)], 1);
        let xyz = Tensor::cat(&[query_xyz, ghosts], 1);
        let rot = rotary.encode(&xyz);
        let (cf, cxyz, cmask) = ctx;
        let crot = rotary.encode(&cxyz);
        let context = Tokens { features: &cf, rotary: &crot, mask: Some(&cmask) };
        let mut x = tokens;
        for block in &self.blocks {
            x = block.forward(&Tokens { features: &x, rotary: &rot, mask: None }, &context);
        }
        let query = x.select(1, 0); // (B, F)
        let ghost = x.narrow(1, 1, n); // (B, n, F)
        (ghost.matmul(&query.unsqueeze(-1)).squeeze_dim(-1), query)
    }
}

/// Per-part wall times of one prediction (seconds).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct KeyposeTimings {
    pub encoder_s: f64,
    pub stages_s: [f64; 3],
    /// All K denoising steps (or the one regression pass) of the segment.
    pub denoising_s: f64,
}

/// Predicted keyposes of a batch.
pub struct KeyposePrediction {
    pub position: Tensor,   // (B, 3)
    pub quaternion: Tensor, // (B, 4) unit, wxyz, w >= 0
    pub gripper: Tensor,    // (B,) openness probability
    pub stage_positions: [Tensor; 3],
    /// Per stage, its `TOP_GHOSTS` best-scoring ghost points (B, K, 3) and their softmax
    /// probabilities among the stage's points (B, K), best first: what a user debugging a
    /// policy wants drawn.
    pub top_ghosts: [(Tensor, Tensor); 3],
}

/// Ghost points per stage reported with a prediction (`KeyposePrediction::top_ghosts`).
pub const TOP_GHOSTS: i64 = 8;

/// The `TOP_GHOSTS` best of a stage's ghost points (B, N, 3) by score (B, N).
fn top_ghosts(scores: &Tensor, ghosts: &Tensor) -> (Tensor, Tensor) {
    let k = TOP_GHOSTS.min(scores.size()[1]);
    let (p, idx) = scores.softmax(1, Kind::Float).topk(k, 1, true, true);
    let b = scores.size()[0];
    (ghosts.gather(1, &idx.unsqueeze(2).expand([b, k, 3], false), false), p)
}

/// Losses of one batch (Eq. 7's keypose terms).
pub struct KeyposeLosses {
    pub ghost: [Tensor; 3],
    pub rotation: Tensor,
    pub gripper: Tensor,
    pub total: Tensor,
}

/// Soft-label cross-entropy over ghost points: labels = softmax(-|ghost - target| / T).
pub fn ghost_cross_entropy(scores: &Tensor, ghosts: &Tensor, target: &Tensor, temperature: f64) -> Tensor {
    let dist = (ghosts - target.unsqueeze(1)).square().sum_dim_intlist(-1, false, Kind::Float).sqrt(); // (B, n)
    let labels = (-dist / temperature).softmax(-1, Kind::Float);
    -(labels * scores.log_softmax(-1, Kind::Float)).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float)
}

/// Rotation loss that treats q and -q alike: min(|p - q|^2, |p + q|^2), batch mean.
pub fn rotation_loss(predicted: &Tensor, target: &Tensor) -> Tensor {
    let minus = (predicted - target).square().sum_dim_intlist(-1, false, Kind::Float);
    let plus = (predicted + target).square().sum_dim_intlist(-1, false, Kind::Float);
    minus.minimum(&plus).mean(Kind::Float)
}

/// Unit quaternions with w >= 0, (B, 4).
pub fn canonical_quaternion(raw: &Tensor) -> Tensor {
    let q = raw / raw.square().sum_dim_intlist(-1, true, Kind::Float).sqrt().clamp_min(1e-12);
    let sign = q.select(-1, 0).ge(0.0).to_kind(Kind::Float) * 2.0 - 1.0;
    q * sign.unsqueeze(-1)
}

/// The keypose predictor (Act3D head) with its scene encoder.
#[derive(Debug)]
pub struct Act3d {
    pub rotary: Rotary3d,
    backbone: Trunk,
    fpn: Fpn,
    proprio1: nn::Linear,
    proprio2: nn::Linear,
    instruction: nn::Linear,
    stages: Vec<GhostStage>,
    head1: nn::Linear,
    head2: nn::Linear,
    ncam: i64,
    coarse_stride: i64,
    fine_tokens: i64,
    ball_radii: [f64; 2],
    label_temperatures: [f64; 3],
}

impl Act3d {
    pub fn new(root: &nn::Path, cfg: &Config) -> Act3d {
        let f = cfg.embedding_dim;
        Act3d {
            rotary: Rotary3d { dim: f, position_scale: cfg.rotary_position_scale },
            backbone: Trunk::new(root / "backbone", &cfg.backbone),
            fpn: Fpn::new(root / "fpn", &Trunk::channels(&cfg.backbone), f),
            proprio1: nn::linear(root / "proprio" / "0", 8, f, Default::default()),
            proprio2: nn::linear(root / "proprio" / "1", f, f, Default::default()),
            instruction: nn::linear(root / "instruction", cfg.instruction_dim, f, Default::default()),
            stages: (0..3).map(|i| GhostStage::new(root / "ghost_stages" / i, cfg)).collect(),
            head1: nn::linear(root / "rotation_gripper" / "0", f, f, Default::default()),
            head2: nn::linear(root / "rotation_gripper" / "1", f, 5, Default::default()),
            ncam: cfg.cameras.len() as i64,
            coarse_stride: cfg.coarse_stride,
            fine_tokens: cfg.ghost.fine_tokens,
            ball_radii: cfg.ghost.ball_diameters.map(|d| d / 2.0),
            label_temperatures: cfg.ghost.label_temperatures,
        }
    }

    /// Encode a batch once per macro step: visual tokens with their lifted xyz, proprio and
    /// instruction tokens.
    pub fn encode(&self, obs: &ObservationBatch) -> Scene {
        let lifted = LiftedPoints::of(&obs.depth, &obs.intrinsics, &obs.camera_to_world, self.coarse_stride);
        self.encode_lifted(&obs.images, lifted, &obs.proprio, &obs.instruction, &obs.instruction_mask, &mut Laps::off())
    }

    /// `encode` with the token positions already lifted (`LiftedPoints`), its parts timed:
    /// images (B, C, H, W, 3) uint8, proprio (B, 8), instruction (B, L, D) and its mask.
    /// The proprio token (B, 1, F) of proprioception rows (B, 8); it sits at the TCP's xyz.
    pub fn proprio_token(&self, proprio: &Tensor) -> Tensor {
        self.proprio2.forward(&self.proprio1.forward(&proprio.to_kind(Kind::Float)).relu()).unsqueeze(1)
    }

    pub fn encode_lifted(&self, images: &Tensor, lifted: LiftedPoints, proprio: &Tensor, instruction: &Tensor, instruction_mask: &Tensor, laps: &mut Laps) -> Scene {
        let s = images.size();
        let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
        assert_eq!(c, self.ncam, "camera count is checked before encoding");
        // Contiguous NCHW: a channels-last input propagates through the convolutions, and
        // libtorch 2.13's oneDNN crashes in the backward pass of a stride-2 1x1 convolution
        // in channels-last (segfault, reproduced in plain PyTorch).
        let images = images.view([b * c, h, w, 3]).permute([0, 3, 1, 2]).contiguous().to_kind(Kind::Float) / 255.0;
        let images = self.backbone.normalise(images);
        laps.lap("image normalisation");
        let features = self.backbone.forward(&images);
        laps.lap("backbone forward");
        let (coarse, p4) = self.fpn.forward(&features, self.coarse_stride); // (B*C, F, h/s, w/s), (B*C, F, h/4, w/4)
        // token-major (B, C * h' * w', channels), tokens in the order (camera, row, column)
        let tokens = |t: &Tensor| {
            let s = t.size();
            t.permute([0, 2, 3, 1]).reshape([b, c * s[2] * s[3], s[1]])
        };
        let (coarse, fine_s2, fine_p4) = (tokens(&coarse), tokens(&features[0]), tokens(&p4));
        let fine_parent = fine_parents(c, h / FINE_STRIDE, w / FINE_STRIDE, images.device());
        laps.lap("FPN forward + tokens");
        let proprio = proprio.to_kind(Kind::Float);
        let proprio_tok = self.proprio_token(&proprio);
        let scene = Scene {
            coarse,
            coarse_xyz: lifted.coarse_xyz,
            coarse_valid: lifted.coarse_valid,
            fine_s2,
            fine_p4,
            fine_parent,
            fine_xyz: lifted.fine_xyz,
            fine_valid: lifted.fine_valid,
            proprio: proprio_tok,
            proprio_xyz: proprio.narrow(1, 0, 3).unsqueeze(1),
            instruction: self.instruction.forward(&instruction.to_kind(Kind::Float)),
            instruction_mask: instruction_mask.shallow_clone(),
        };
        laps.lap("proprio + instruction tokens");
        scene
    }

    /// The fine tokens `idx` (B, k) of a scene: (B, k, F).
    fn fine_features(&self, scene: &Scene, idx: &Tensor) -> Tensor {
        let parent = scene.fine_parent.index_select(0, &idx.flatten(0, -1)).view_as(idx);
        self.fpn.fine_at(&gather_rows(&scene.fine_s2, idx), &gather_rows(&scene.fine_p4, &parent))
    }

    fn stage(&self, i: usize, scene: &Scene, ghosts: &Tensor, centre: Option<&Tensor>) -> (Tensor, Tensor) {
        let ctx = match centre {
            None => scene.context(&scene.coarse, &scene.coarse_xyz, &scene.coarse_valid),
            Some(c) => {
                let (idx, x, v) = scene.nearest_fine(c, self.fine_tokens);
                scene.context(&self.fine_features(scene, &idx), &x, &v)
            }
        };
        self.stages[i].forward(&self.rotary, ghosts, &scene.proprio_xyz, ctx)
    }

    /// (quaternion (B, 4), gripper logit (B,)) from the last stage's query features.
    fn rotation_gripper(&self, query: &Tensor) -> (Tensor, Tensor) {
        let out = self.head2.forward(&self.head1.forward(query).relu());
        (canonical_quaternion(&out.narrow(1, 0, 4)), out.select(1, 4))
    }

    /// Training losses against target keyposes (B, 8). Stage 1 samples the workspace box;
    /// stages 2-3 sample balls centred near the ground truth. We jitter the centre by up to
    /// half the ball radius so the target is not always the centre of its ball.
    #[allow(clippy::too_many_arguments)]
    pub fn losses(&self, rng: &mut Rng, scene: &Scene, target: &Tensor, ws: &Workspace, points: [i64; 3], rotation_weight: f64, gripper_weight: f64, laps: &mut Laps) -> KeyposeLosses {
        const STAGES: [&str; 3] = ["ghost stage 1 attention", "ghost stage 2 fine tokens + attention", "ghost stage 3 fine tokens + attention"];
        let b = target.size()[0];
        let device = target.device();
        let target = target.to_kind(Kind::Float);
        let gt = target.narrow(1, 0, 3);
        let g1 = sample_box(rng, b, points[0], ws, device);
        laps.lap("ghost-point sampling");
        let (s1, _) = self.stage(0, scene, &g1, None);
        laps.lap(STAGES[0]);
        let mut ce = vec![ghost_cross_entropy(&s1, &g1, &gt, self.label_temperatures[0])];
        laps.lap("losses");
        let mut query = None;
        for (i, radius) in self.ball_radii.iter().enumerate() {
            let centre = sample_ball(rng, &gt, 1, radius / 2.0).squeeze_dim(1);
            let ghosts = sample_ball(rng, &centre, points[i + 1], *radius);
            laps.lap("ghost-point sampling");
            let (s, q) = self.stage(i + 1, scene, &ghosts, Some(&centre));
            laps.lap(STAGES[i + 1]);
            ce.push(ghost_cross_entropy(&s, &ghosts, &gt, self.label_temperatures[i + 1]));
            laps.lap("losses");
            query = Some(q);
        }
        let (quat, grip_logit) = self.rotation_gripper(&query.expect("two fine stages"));
        let rotation = rotation_loss(&quat, &canonical_quaternion(&target.narrow(1, 3, 4)));
        let gripper = grip_logit.binary_cross_entropy_with_logits::<Tensor>(&target.select(1, 7), None, None, tch::Reduction::Mean);
        let total = &ce[0] + &ce[1] + &ce[2] + &rotation * rotation_weight + &gripper * gripper_weight;
        let [c0, c1, c2]: [Tensor; 3] = ce.try_into().expect("three stages");
        laps.lap("rotation + gripper head + losses");
        KeyposeLosses { ghost: [c0, c1, c2], rotation, gripper, total }
    }

    /// Coarse-to-fine inference: the argmax ghost of each stage centres the next ball.
    pub fn predict(&self, rng: &mut Rng, scene: &Scene, ws: &Workspace, points: [i64; 3], timings: &mut KeyposeTimings) -> KeyposePrediction {
        let b = scene.coarse.size()[0];
        let device = scene.coarse.device();
        let argmax = |scores: &Tensor, ghosts: &Tensor| {
            let idx = scores.argmax(1, false); // (B,)
            ghosts.gather(1, &idx.view([b, 1, 1]).expand([b, 1, 3], false), false).squeeze_dim(1)
        };
        let t = std::time::Instant::now();
        let g1 = sample_box(rng, b, points[0], ws, device);
        let (s1, _) = self.stage(0, scene, &g1, None);
        let mut position = argmax(&s1, &g1);
        timings.stages_s[0] = t.elapsed().as_secs_f64();
        let mut stage_positions = vec![position.shallow_clone()];
        let mut tops = vec![top_ghosts(&s1, &g1)];
        let mut query = None;
        for (i, radius) in self.ball_radii.iter().enumerate() {
            let t = std::time::Instant::now();
            // a ball around a point near the box's face reaches outside it: the keypose stays
            // inside the workspace the demos' poses span
            let ghosts = clamp_to_workspace(&sample_ball(rng, &position, points[i + 1], *radius), ws);
            let (s, q) = self.stage(i + 1, scene, &ghosts, Some(&position));
            position = argmax(&s, &ghosts);
            stage_positions.push(position.shallow_clone());
            tops.push(top_ghosts(&s, &ghosts));
            query = Some(q);
            timings.stages_s[i + 1] = t.elapsed().as_secs_f64();
        }
        let (quaternion, grip_logit) = self.rotation_gripper(&query.expect("two fine stages"));
        let [p0, p1, p2]: [Tensor; 3] = stage_positions.try_into().expect("three stages");
        let top_ghosts: [(Tensor, Tensor); 3] = tops.try_into().expect("three stages");
        KeyposePrediction { position, quaternion, gripper: grip_logit.sigmoid(), stage_positions: [p0, p1, p2], top_ghosts }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Intrinsics, Pose};

    fn rand(shape: &[i64]) -> Tensor {
        Tensor::randn(shape, (Kind::Float, Device::Cpu))
    }

    fn max_abs(t: &Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }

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

    #[test]
    fn fine_tokens_at_their_indices_equal_the_whole_fine_map() {
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let (channels, f, cams, b) = ([8, 16, 16], 24, 3, 2);
        let fpn = Fpn::new(vs.root() / "fpn", &channels, f);
        let (h2, w2) = (16, 12); // a fine map of 16 x 12 per camera (images of 32 x 24)
        let feats = [rand(&[b * cams, 8, h2, w2]), rand(&[b * cams, 16, h2 / 2, w2 / 2]), rand(&[b * cams, 16, h2 / 4, w2 / 4])];
        let (_, p4) = fpn.forward(&feats, 8);
        let full = fpn.fine_map(&feats[0], &p4); // (B*C, F, h2, w2)
        let full_tokens = full.permute([0, 2, 3, 1]).reshape([b, cams * h2 * w2, f]);
        let tokens = |t: &Tensor| {
            let s = t.size();
            t.permute([0, 2, 3, 1]).reshape([b, cams * s[2] * s[3], s[1]])
        };
        let parents = fine_parents(cams, h2, w2, Device::Cpu);
        let n = cams * h2 * w2;
        let idx = Tensor::randint(n, [b, 40], (Kind::Int64, Device::Cpu));
        let parent = parents.index_select(0, &idx.flatten(0, -1)).view_as(&idx);
        let lazy = fpn.fine_at(&gather_rows(&tokens(&feats[0]), &idx), &gather_rows(&tokens(&p4), &parent));
        let want = gather_rows(&full_tokens, &idx);
        let err = max_abs(&(&lazy - &want));
        assert!(err < 1e-5 * max_abs(&want).max(1.0), "fine tokens differ from the whole map by {err}");
        // every token, not only a sample of them: the parents are the nearest-upsampling ones
        let all = Tensor::arange(n, (Kind::Int64, Device::Cpu)).unsqueeze(0).repeat([b, 1]);
        let lazy_all = fpn.fine_at(&tokens(&feats[0]), &gather_rows(&tokens(&p4), &parents.unsqueeze(0).repeat([b, 1])));
        assert!(max_abs(&(&lazy_all - gather_rows(&full_tokens, &all))) < 1e-5 * max_abs(&full_tokens).max(1.0));
    }

    #[test]
    fn lifting_a_batch_equals_lifting_its_samples_one_by_one() {
        let (b, c, h, w) = (3, 2, 16, 16);
        let depth = (Tensor::rand([b, c, h, w], (Kind::Float, Device::Cpu)) + 0.5) * Tensor::rand([b, c, h, w], (Kind::Float, Device::Cpu)).gt(0.1);
        let k = Tensor::from_slice(&[12.0f32, 0.0, 8.0, 0.0, 12.0, 8.0, 0.0, 0.0, 1.0]).view([1, 1, 3, 3]).repeat([b, c, 1, 1]);
        let pose = crate::geometry::Pose::from_parts("p", [0.1, -0.2, 0.8], [0.9, 0.1, -0.3, 0.2]).unwrap().to_matrix();
        let m: Vec<f32> = (0..4).flat_map(|r| (0..4).map(move |col| pose[(r, col)] as f32)).collect();
        let t = Tensor::from_slice(&m).view([1, 1, 4, 4]).repeat([b, c, 1, 1]);
        let whole = LiftedPoints::of(&depth, &k, &t, 8);
        let singles: Vec<LiftedPoints> = (0..b).map(|i| LiftedPoints::of(&depth.narrow(0, i, 1), &k.narrow(0, i, 1), &t.narrow(0, i, 1), 8)).collect();
        let cat = LiftedPoints::cat(&singles);
        let picked = cat.index_select(&Tensor::from_slice(&[2i64, 0]));
        for (a, b) in [(&whole.coarse_xyz, &cat.coarse_xyz), (&whole.fine_xyz, &cat.fine_xyz)] {
            assert!(max_abs(&(a - b)) < 1e-6);
        }
        assert!(bool::try_from(whole.fine_valid.eq_tensor(&cat.fine_valid).all()).unwrap());
        assert!(max_abs(&(picked.fine_xyz.select(0, 0) - whole.fine_xyz.select(0, 2))) < 1e-6);
        assert_eq!(whole.fine_xyz.size(), vec![b, c * (h / 2) * (w / 2), 3]);
    }

    #[test]
    fn soft_label_cross_entropy_matches_hand_computation() {
        // two ghosts at 0 and 0.01 m from the target, scores 1 and 0
        let ghosts = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.01, 0.0, 0.0]).view([1, 2, 3]);
        let target = Tensor::from_slice(&[0.0f32, 0.0, 0.0]).view([1, 3]);
        let scores = Tensor::from_slice(&[1.0f32, 0.0]).view([1, 2]);
        let got = ghost_cross_entropy(&scores, &ghosts, &target, 0.01).double_value(&[]);
        // labels softmax(0, -1) = (1/(1+e^-1), e^-1/(1+e^-1)); log p = (-ln(1+e^-1), -1-ln(1+e^-1))
        let e = (-1f64).exp();
        let (l0, l1) = (1.0 / (1.0 + e), e / (1.0 + e));
        let lse = (1.0 + e).ln();
        let want = l0 * lse + l1 * (1.0 + lse);
        assert!((got - want).abs() < 1e-6, "got {got}, want {want}");
    }

    #[test]
    fn ghost_points_respect_box_and_balls() {
        let mut rng = Rng::new(3, 0);
        let ws = Workspace { min: [-0.3, -0.4, 0.0], max: [0.5, 0.2, 0.6] };
        let g = sample_box(&mut rng, 4, 2000, &ws, Device::Cpu);
        for a in 0..3 {
            let c = g.select(-1, a as i64);
            assert!(c.min().double_value(&[]) >= ws.min[a] - 1e-6 && c.max().double_value(&[]) <= ws.max[a] + 1e-6);
            // and fill it: the extremes come within 2% of the walls
            let span = ws.max[a] - ws.min[a];
            assert!(c.min().double_value(&[]) < ws.min[a] + 0.02 * span && c.max().double_value(&[]) > ws.max[a] - 0.02 * span);
        }
        let centre = Tensor::from_slice(&[0.1f32, 0.2, 0.3, -0.1, 0.0, 0.5]).view([2, 3]);
        for r in [0.08, 0.02] {
            let b = sample_ball(&mut rng, &centre, 5000, r);
            let d = (&b - centre.unsqueeze(1)).square().sum_dim_intlist(-1, false, Kind::Float).sqrt();
            assert!(d.max().double_value(&[]) <= r + 1e-6);
            // uniform in volume: the median radius is r * 0.5^(1/3)
            let median = d.flatten(0, -1).median().double_value(&[]);
            assert!((median / r - 0.5f64.powf(1.0 / 3.0)).abs() < 0.02, "median radius {median} for r {r}");
        }
        // a ball at the box's corner, clamped: inside the box, the inner points untouched
        let corner = Tensor::from_slice(&[0.5f32, 0.2, 0.0]).view([1, 3]);
        let b = sample_ball(&mut rng, &corner, 2000, 0.08);
        let c = clamp_to_workspace(&b, &ws);
        for a in 0..3 {
            let x = c.select(-1, a as i64);
            assert!(x.min().double_value(&[]) >= ws.min[a] - 1e-6 && x.max().double_value(&[]) <= ws.max[a] + 1e-6);
        }
        let inside = b.ge_tensor(&c).logical_and(&b.le_tensor(&c)).all_dim(-1, false); // unchanged points
        assert!(inside.to_kind(Kind::Float).mean(Kind::Float).double_value(&[]) > 0.05);
    }

    #[test]
    fn rotation_loss_treats_q_and_minus_q_alike() {
        let q = canonical_quaternion(&rand(&[6, 4]));
        assert!(rotation_loss(&q, &(-&q)).double_value(&[]) < 1e-10);
        assert!(rotation_loss(&q, &q).double_value(&[]) < 1e-10);
        let other = canonical_quaternion(&rand(&[6, 4]));
        let a = rotation_loss(&q, &other).double_value(&[]);
        assert!((a - rotation_loss(&q, &(-&other)).double_value(&[])).abs() < 1e-7 && a > 1e-3);
        assert!(canonical_quaternion(&rand(&[50, 4])).select(1, 0).min().double_value(&[]) >= 0.0);
    }

    #[test]
    fn batched_unprojection_matches_geometry_and_lifting_averages_valid_pixels() {
        let (h, w) = (8usize, 12usize);
        let depth: Vec<f32> = (0..h * w).map(|i| if i % 5 == 0 { 0.0 } else { 0.5 + 0.01 * i as f32 }).collect();
        let k = Intrinsics { fx: 10.0, fy: 11.0, cx: 6.0, cy: 4.2 };
        let pose = Pose::from_parts("p", [0.1, -0.2, 0.8], [0.9, 0.1, -0.3, 0.2]).unwrap();
        let (points, valid) = crate::geometry::unproject_depth(&depth, h, w, &k, &pose);
        let km = Tensor::from_slice(&[10.0f32, 0.0, 6.0, 0.0, 11.0, 4.2, 0.0, 0.0, 1.0]).view([1, 3, 3]);
        let m = pose.to_matrix();
        let tm: Vec<f32> = (0..4).flat_map(|r| (0..4).map(move |c| m[(r, c)] as f32)).collect();
        let d = Tensor::from_slice(&depth).view([1, h as i64, w as i64]);
        let (xyz, v) = unproject(&d, &km, &Tensor::from_slice(&tm).view([1, 4, 4]));
        let flat = Vec::<f32>::try_from(xyz.flatten(0, -1)).unwrap();
        let vflat = Vec::<bool>::try_from(v.flatten(0, -1)).unwrap();
        for i in 0..h * w {
            assert_eq!(vflat[i], valid[i]);
            if valid[i] {
                for a in 0..3 {
                    assert!((flat[i * 3 + a] - points[i][a]).abs() < 1e-5);
                }
            }
        }
        let (mean, any) = lift(&xyz, &v, 4);
        assert_eq!(mean.size(), vec![1, 2, 3, 3]);
        // token (0, 0) covers rows 0..4, cols 0..4
        let mut acc = [0.0f64; 3];
        let mut n = 0.0;
        for r in 0..4 {
            for c in 0..4 {
                let i = r * w + c;
                if valid[i] {
                    n += 1.0;
                    for a in 0..3 {
                        acc[a] += points[i][a] as f64;
                    }
                }
            }
        }
        for a in 0..3 {
            assert!((mean.double_value(&[0, 0, 0, a as i64]) - acc[a] / n).abs() < 1e-5);
        }
        assert!(bool::try_from(any.all()).unwrap());
    }
}
