//! CLIP's modified ResNet-50 visual trunk (Radford et al. 2021, "ModifiedResNet"), the
//! paper's frozen image encoder: a three-convolution stem with an average pool in place of
//! the max pool, and bottlenecks that downsample with an average pool before their last 1x1
//! convolution (and on the shortcut) instead of a strided convolution. The attention pooling
//! at the top is not used: the FPN reads the stem and layers 1-4.
//!
//! Variable names are CLIP's state-dict keys without the `visual.` prefix (`conv1.weight`,
//! `layer2.0.downsample.1.running_var`, ...), so a converted CLIP checkpoint
//! (scripts/convert_clip_weights.py) loads one to one into the `backbone.` slot. Batch norm
//! always runs with its stored statistics (eval mode): the pretrained ones, never updated.

use tch::nn::{self, Module, ModuleT};
use tch::Tensor;

/// Blocks per layer of ResNet-50.
pub const LAYERS: [i64; 4] = [3, 4, 6, 3];
/// The stem's output width (CLIP's `width`); layer k's bottlenecks are width * 2^k wide.
pub const WIDTH: i64 = 64;
/// Output channels of the stem (stride 2) and layers 1-4 (strides 4, 8, 16, 32).
pub const CHANNELS: [i64; 5] = [WIDTH, WIDTH * 4, WIDTH * 8, WIDTH * 16, WIDTH * 32];
/// CLIP's pixel normalisation of RGB in [0, 1].
pub const PIXEL_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
pub const PIXEL_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

fn conv(p: nn::Path, cin: i64, cout: i64, k: i64) -> nn::Conv2D {
    strided_conv(p, cin, cout, k, 1)
}

fn strided_conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(p, cin, cout, k, nn::ConvConfig { stride, padding: k / 2, bias: false, ..Default::default() })
}

fn norm(p: nn::Path, c: i64) -> nn::BatchNorm {
    nn::batch_norm2d(p, c, Default::default())
}

/// Convolution then batch norm with its stored statistics.
fn conv_norm(conv: &nn::Conv2D, norm: &nn::BatchNorm, x: &Tensor) -> Tensor {
    norm.forward_t(&conv.forward(x), false)
}

#[derive(Debug)]
struct Bottleneck {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    conv3: nn::Conv2D,
    bn3: nn::BatchNorm,
    stride: i64,
    /// avg-pool(stride), 1x1 convolution, batch norm (CLIP's `downsample.0` / `.1` / `.2`,
    /// the pool has no weights: `downsample.0.weight` is the convolution's).
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl Bottleneck {
    fn new(p: nn::Path, cin: i64, planes: i64, stride: i64) -> Bottleneck {
        let cout = planes * 4;
        Bottleneck {
            conv1: conv(&p / "conv1", cin, planes, 1),
            bn1: norm(&p / "bn1", planes),
            conv2: conv(&p / "conv2", planes, planes, 3),
            bn2: norm(&p / "bn2", planes),
            conv3: conv(&p / "conv3", planes, cout, 1),
            bn3: norm(&p / "bn3", cout),
            stride,
            downsample: (stride > 1 || cin != cout).then(|| (conv(&p / "downsample" / "0", cin, cout, 1), norm(&p / "downsample" / "1", cout))),
        }
    }

    fn pool(&self, x: Tensor) -> Tensor {
        if self.stride > 1 {
            x.avg_pool2d([self.stride, self.stride], [self.stride, self.stride], [0, 0], false, true, None::<i64>)
        } else {
            x
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let y = conv_norm(&self.conv1, &self.bn1, x).relu();
        let y = conv_norm(&self.conv2, &self.bn2, &y).relu();
        let y = conv_norm(&self.conv3, &self.bn3, &self.pool(y));
        let identity = match &self.downsample {
            Some((c, n)) => conv_norm(c, n, &self.pool(x.shallow_clone())),
            None => x.shallow_clone(),
        };
        (y + identity).relu()
    }
}

/// The trunk: features at strides 2 (the stem, before its pool), 4, 8, 16 and 32.
#[derive(Debug)]
pub struct ClipResNet50 {
    stem: [(nn::Conv2D, nn::BatchNorm); 3],
    layers: Vec<Vec<Bottleneck>>,
}

impl ClipResNet50 {
    pub fn new(p: nn::Path) -> ClipResNet50 {
        let half = WIDTH / 2;
        let stem = [
            (strided_conv(&p / "conv1", 3, half, 3, 2), norm(&p / "bn1", half)),
            (conv(&p / "conv2", half, half, 3), norm(&p / "bn2", half)),
            (conv(&p / "conv3", half, WIDTH, 3), norm(&p / "bn3", WIDTH)),
        ];
        let mut cin = WIDTH;
        let layers = LAYERS
            .iter()
            .enumerate()
            .map(|(k, &blocks)| {
                let planes = WIDTH << k;
                let q = &p / format!("layer{}", k + 1);
                (0..blocks)
                    .map(|i| {
                        let b = Bottleneck::new(&q / i, cin, planes, if i == 0 && k > 0 { 2 } else { 1 });
                        cin = planes * 4;
                        b
                    })
                    .collect()
            })
            .collect();
        ClipResNet50 { stem, layers }
    }

    /// Images (N, 3, H, W), CLIP-normalised, H and W multiples of 32 -> [stride 2 (64 ch),
    /// 4 (256), 8 (512), 16 (1024), 32 (2048)].
    pub fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        let mut y = x.shallow_clone();
        for (c, n) in &self.stem {
            y = conv_norm(c, n, &y).relu();
        }
        let mut out = vec![y.shallow_clone()];
        y = y.avg_pool2d([2, 2], [2, 2], [0, 0], false, true, None::<i64>);
        for layer in &self.layers {
            for block in layer {
                y = block.forward(&y);
            }
            out.push(y.shallow_clone());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    #[test]
    fn names_and_shapes_follow_clip_keys_and_strides_halve() {
        let vs = VarStore::new(Device::Cpu);
        let trunk = ClipResNet50::new(vs.root());
        let vars = vs.variables();
        // CLIP RN50's visual trunk without attnpool: 3 stem conv + bn pairs, 16 bottlenecks of
        // 3 conv + bn pairs, 4 downsample pairs; a batch norm holds 4 tensors here (CLIP's
        // num_batches_tracked is not a weight)
        assert_eq!(vars.len(), (3 + 16 * 3 + 4) * 5);
        for (name, shape) in [
            ("conv1.weight", vec![32, 3, 3, 3]),
            ("bn3.running_var", vec![64]),
            ("layer1.0.downsample.0.weight", vec![256, 64, 1, 1]),
            ("layer2.0.conv2.weight", vec![128, 128, 3, 3]),
            ("layer3.5.bn3.bias", vec![1024]),
            ("layer4.0.downsample.1.running_mean", vec![2048]),
            ("layer4.2.conv3.weight", vec![2048, 512, 1, 1]),
        ] {
            assert_eq!(vars.get(name).map(|t| t.size()), Some(shape), "{name}");
        }
        assert!(!vars.contains_key("layer1.1.downsample.0.weight"));
        let out = tch::no_grad(|| trunk.forward(&Tensor::randn([2, 3, 64, 96], (Kind::Float, Device::Cpu))));
        let sizes: Vec<Vec<i64>> = out.iter().map(|t| t.size()).collect();
        assert_eq!(sizes, (0..5).map(|i| vec![2, CHANNELS[i], 32 >> i, 48 >> i]).collect::<Vec<_>>());
    }
}
