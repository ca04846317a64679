//! The image encoder of MODEL.md's scene encoder: a trunk (the small ResNet trained from
//! scratch, or CLIP's ResNet-50) and the feature pyramid over its levels.

use tch::{nn, nn::Module, Tensor};

use crate::clip_resnet::{self, ClipResNet50};
use crate::config::BackboneKind;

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
pub(crate) struct Fpn {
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
    pub(crate) fn new(p: nn::Path, channels: &[i64], dim: i64) -> Fpn {
        assert!(channels.len() >= 3, "an FPN reads strides 2, 4 and 8 at least");
        let one = |q: nn::Path, cin: i64| nn::conv2d(q, cin, dim, 1, Default::default());
        let lateral = channels.iter().enumerate().map(|(i, &c)| one(&p / "lateral" / i, c)).collect();
        let three = nn::ConvConfig { padding: 1, ..Default::default() };
        Fpn { lateral, coarse_out: nn::conv2d(&p / "coarse_out", dim, dim, 3, three), fine_out: one(&p / "fine_out", dim) }
    }

    /// The coarse map (N, F, h/s, w/s) at `coarse_stride` s (the output convolution on the
    /// stride-8 or the stride-4 level) and p4 (N, F, h/4, w/4), the stride-4 level that the
    /// fine tokens upsample.
    pub(crate) fn forward(&self, f: &[Tensor], coarse_stride: i64) -> (Tensor, Tensor) {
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
    pub(crate) fn fine_at(&self, s2: &Tensor, p4: &Tensor) -> Tensor {
        pointwise(&self.fine_out, &(pointwise(&self.lateral[0], s2) + p4))
    }

    /// The whole fine map (N, F, h/2, w/2), as the plain FPN computes it (tests).
    #[cfg(test)]
    pub(crate) fn fine_map(&self, s2: &Tensor, p4: &Tensor) -> Tensor {
        let s = s2.size();
        self.fine_out.forward(&(self.lateral[0].forward(s2) + p4.upsample_nearest2d([s[2], s[3]], None, None)))
    }
}
