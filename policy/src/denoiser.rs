//! The local trajectory diffuser (MODEL.md, "Local trajectory diffuser"): a denoiser over
//! S-pose segments conditioned on the scene, the proprio, the macro-action (keypose)
//! token, the denoising-step token and the instruction. Per layer: cross-attention to the
//! conditioning tokens, self-attention among the S trajectory tokens, FFN (post-norm);
//! rotary 3D positions from the noisy xyz. The conditioning keys/values are projected once
//! per macro step and reused over all K denoising steps; only the step token is new.
//!
//! Rotations inside the diffuser use the 6D representation (first two columns of R).

use tch::{nn, nn::Module, Kind, Tensor};

use crate::act3d::Scene;
use crate::attention::{Attention, Rotary3d, Tokens};
use crate::workspace::Workspace;
use crate::config::{Config, DiffuserConfig, Method, PositionFrame, Sampler};
use crate::diffusion::{sampling_schedule, sinusoidal, ChannelSchedules, NoiseSchedule, PredictionType};
use crate::rng::Rng;

/// Channels of a diffused pose: normalised xyz (3) + 6D rotation (6).
pub const POSE_CHANNELS: i64 = 9;

/// Workspace bounds as (min, max) tensors (1, 1, 3) on a device.
fn bounds(ws: &Workspace, device: tch::Device) -> (Tensor, Tensor) {
    let t = |v: [f64; 3]| Tensor::from_slice(&v.map(|x| x as f32)).view([1, 1, 3]).to_device(device);
    (t(ws.min), t(ws.max))
}

/// World xyz (B, N, 3) -> [-1, 1] in the workspace box.
pub fn normalise_positions(xyz: &Tensor, ws: &Workspace) -> Tensor {
    let (lo, hi) = bounds(ws, xyz.device());
    (xyz - &lo) / (&hi - &lo) * 2.0 - 1.0
}

pub fn denormalise_positions(x: &Tensor, ws: &Workspace) -> Tensor {
    let (lo, hi) = bounds(ws, x.device());
    (x + 1.0) / 2.0 * (&hi - &lo) + lo
}

/// Quaternions wxyz (..., 4) -> 6D rotation (..., 6): the first two columns of R.
pub fn quaternion_to_6d(q: &Tensor) -> Tensor {
    let q = q / q.square().sum_dim_intlist(-1, true, Kind::Float).sqrt().clamp_min(1e-12);
    let (w, x, y, z) = (q.select(-1, 0), q.select(-1, 1), q.select(-1, 2), q.select(-1, 3));
    let c0 = [1.0 - (&y * &y + &z * &z) * 2.0, (&x * &y + &w * &z) * 2.0, (&x * &z - &w * &y) * 2.0];
    let c1 = [(&x * &y - &w * &z) * 2.0, 1.0 - (&x * &x + &z * &z) * 2.0, (&y * &z + &w * &x) * 2.0];
    Tensor::stack(&[&c0[0], &c0[1], &c0[2], &c1[0], &c1[1], &c1[2]], -1)
}

/// 6D rotation -> unit quaternion wxyz by Gram-Schmidt; degenerate inputs (zero or
/// parallel columns) fall back to a valid rotation instead of NaN.
pub fn rotation_6d_to_quaternion(r6: &[f64; 6]) -> [f64; 4] {
    use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
    let a1 = Vector3::new(r6[0], r6[1], r6[2]);
    let a2 = Vector3::new(r6[3], r6[4], r6[5]);
    let b1 = if a1.norm() > 1e-9 && a1.iter().all(|v| v.is_finite()) { a1.normalize() } else { Vector3::x() };
    let mut b2 = if a2.iter().all(|v| v.is_finite()) { a2 - b1 * b1.dot(&a2) } else { Vector3::zeros() };
    if b2.norm() < 1e-9 {
        // any unit vector perpendicular to b1
        let helper = if b1.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        b2 = helper - b1 * b1.dot(&helper);
    }
    let b2 = b2.normalize();
    let b3 = b1.cross(&b2);
    let m = Matrix3::from_columns(&[b1, b2, b3]);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    [q.w, q.i, q.j, q.k]
}

/// The shortest distance between a segment's ends that `PositionFrame::Line` takes as its
/// unit: a gripper step's ends are a few millimetres apart, and its offsets from the line (at
/// most 1.4 cm in the lead demos) stay within a unit or so.
pub const LINE_FRAME_MIN_UNIT_M: f64 = 0.02;

/// The bound `clip_sample` puts on line-frame positions: the lead demos' segments (close_door,
/// open_fridge, push_button) stray from their end-to-end line by at most 2.9 units on an axis
/// (99% within 1.4), so 3 keeps every demo segment and stops a wild prediction.
pub const LINE_FRAME_CLIP: f64 = 3.0;

/// Where a batch of segments' waypoint positions live for the network.
pub enum Frame {
    /// Normalised to [-1, 1] over the workspace box.
    Workspace(Workspace),
    /// Offsets from `line` (B, S, 3: world xyz, the straight line from each segment's first
    /// waypoint to its last, evenly in the waypoint index) in units `unit` (B, 1, 1: metres,
    /// the distance between the ends, at least LINE_FRAME_MIN_UNIT_M).
    Line { line: Tensor, unit: Tensor },
}

impl Frame {
    /// The frame of S-waypoint segments under `kind`: the workspace's, or the line from
    /// `start` (B, 3) to `end` (B, 3), world xyz.
    pub fn new(kind: PositionFrame, ws: &Workspace, start: &Tensor, end: Option<&Tensor>, s: i64) -> Frame {
        match (kind, end) {
            (PositionFrame::Workspace, _) => Frame::Workspace(*ws),
            (PositionFrame::Line, Some(end)) => {
                let (a, e) = (start.to_kind(Kind::Float).unsqueeze(1), end.to_kind(Kind::Float).unsqueeze(1));
                let w = (Tensor::arange(s, (Kind::Float, a.device())) / (s - 1).max(1) as f64).view([1, s, 1]);
                let unit = (&e - &a).square().sum_dim_intlist(-1, true, Kind::Float).sqrt().clamp_min(LINE_FRAME_MIN_UNIT_M);
                Frame::Line { line: &a + (&e - &a) * w, unit }
            }
            (PositionFrame::Line, None) => unreachable!("validated: a line frame has a keypose head, so both ends"),
        }
    }

    /// World xyz (B, S, 3) -> the network's positions.
    pub fn positions_in(&self, xyz: &Tensor) -> Tensor {
        match self {
            Frame::Workspace(ws) => normalise_positions(xyz, ws),
            Frame::Line { line, unit } => (xyz - line) / unit,
        }
    }

    /// The network's positions (B, S, 3) -> world xyz.
    pub fn positions_out(&self, x: &Tensor) -> Tensor {
        match self {
            Frame::Workspace(ws) => denormalise_positions(x, ws),
            Frame::Line { line, unit } => line + x * unit,
        }
    }

    /// `clip_sample`'s bound on a pose (B, S, 9): positions within the frame's range ([-1, 1],
    /// or +-LINE_FRAME_CLIP), the 6D rotation within [-1, 1].
    fn clip(&self, x: &Tensor) -> Tensor {
        let bound = match self {
            Frame::Workspace(_) => 1.0,
            Frame::Line { .. } => LINE_FRAME_CLIP,
        };
        Tensor::cat(&[x.narrow(2, 0, 3).clamp(-bound, bound), x.narrow(2, 3, POSE_CHANNELS - 3).clamp(-1.0, 1.0)], 2)
    }

    /// Segments (B, S, 8: xyz, wxyz, gripper) -> diffusion targets (B, S, 9) and grippers (B, S).
    pub fn segment_to_x0(&self, segment: &Tensor) -> (Tensor, Tensor) {
        let seg = segment.to_kind(Kind::Float);
        let xyz = self.positions_in(&seg.narrow(2, 0, 3));
        (Tensor::cat(&[xyz, quaternion_to_6d(&seg.narrow(2, 3, 4))], 2), seg.select(2, 7))
    }

    /// One pose (B, 8) as waypoint `index` of the segment, in the network's space (B, 1, 9).
    fn pose_at(&self, pose: &Tensor, index: i64) -> Tensor {
        let p = pose.to_kind(Kind::Float).unsqueeze(1);
        let xyz = match self {
            Frame::Workspace(ws) => normalise_positions(&p.narrow(2, 0, 3), ws),
            Frame::Line { line, unit } => (p.narrow(2, 0, 3) - line.narrow(1, index, 1)) / unit,
        };
        Tensor::cat(&[xyz, quaternion_to_6d(&p.narrow(2, 3, 4))], 2)
    }
}

/// Keyposes (B, 8) -> the macro-action token's input (B, 10): normalised xyz, 6D, gripper.
fn keypose_features(keypose: &Tensor, ws: &Workspace) -> Tensor {
    let k = keypose.to_kind(Kind::Float);
    let xyz = normalise_positions(&k.narrow(1, 0, 3).unsqueeze(1), ws).squeeze_dim(1);
    Tensor::cat(&[xyz, quaternion_to_6d(&k.narrow(1, 3, 4)), k.narrow(1, 7, 1)], 1)
}

fn mlp(p: nn::Path, din: i64, dout: i64) -> nn::Sequential {
    nn::seq().add(nn::linear(&p / "0", din, dout, Default::default())).add_fn(|x| x.relu()).add(nn::linear(&p / "1", dout, dout, Default::default()))
}

#[derive(Debug)]
struct DenoiserLayer {
    cross: Attention,
    norm1: nn::LayerNorm,
    self_attention: Attention,
    norm2: nn::LayerNorm,
    ffn1: nn::Linear,
    ffn2: nn::Linear,
    norm3: nn::LayerNorm,
}

/// What the denoiser reads of an encoded scene (B rows): the coarse scene tokens with their
/// positions and validity, the proprio token and the instruction tokens. With a frozen
/// encoder these are a pure function of the sample, so `training.denoiser_only` computes
/// them once per sample and keeps them on the CPU as N rows.
pub struct SceneTokens {
    coarse: Tensor,           // (B, Nc, F)
    coarse_xyz: Tensor,       // (B, Nc, 3)
    coarse_valid: Tensor,     // (B, Nc) bool
    proprio: Tensor,          // (B, 1, F)
    proprio_xyz: Tensor,      // (B, 1, 3)
    instruction: Tensor,      // (B, L, F)
    instruction_mask: Tensor, // (B, L) bool
}

impl SceneTokens {
    /// The denoiser's part of `scene` (shared storage, gradients kept).
    pub fn of(scene: &Scene) -> SceneTokens {
        SceneTokens {
            coarse: scene.coarse.shallow_clone(),
            coarse_xyz: scene.coarse_xyz.shallow_clone(),
            coarse_valid: scene.coarse_valid.shallow_clone(),
            proprio: scene.proprio.shallow_clone(),
            proprio_xyz: scene.proprio_xyz.shallow_clone(),
            instruction: scene.instruction.shallow_clone(),
            instruction_mask: scene.instruction_mask.shallow_clone(),
        }
    }

    fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> SceneTokens {
        SceneTokens {
            coarse: f(&self.coarse),
            coarse_xyz: f(&self.coarse_xyz),
            coarse_valid: f(&self.coarse_valid),
            proprio: f(&self.proprio),
            proprio_xyz: f(&self.proprio_xyz),
            instruction: f(&self.instruction),
            instruction_mask: f(&self.instruction_mask),
        }
    }

    /// The same tokens with the proprio token and its position replaced (B, 1, F), (B, 1, 3).
    pub fn with_proprio(self, token: Tensor, xyz: Tensor) -> SceneTokens {
        SceneTokens { proprio: token, proprio_xyz: xyz, ..self }
    }

    /// Detached copies on the CPU, to be kept (no graph, no device memory).
    pub fn detached_cpu(&self) -> SceneTokens {
        self.map(|t| t.detach().to_device(tch::Device::Cpu))
    }

    /// The rows `idx` (an int64 index tensor) on `device`.
    pub fn select(&self, idx: &Tensor, device: tch::Device) -> SceneTokens {
        self.map(|t| t.index_select(0, idx).to_device(device))
    }

    /// Rows of several batches stacked.
    pub fn cat(parts: &[SceneTokens]) -> SceneTokens {
        let all = |f: fn(&SceneTokens) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
        SceneTokens {
            coarse: all(|p| &p.coarse),
            coarse_xyz: all(|p| &p.coarse_xyz),
            coarse_valid: all(|p| &p.coarse_valid),
            proprio: all(|p| &p.proprio),
            proprio_xyz: all(|p| &p.proprio_xyz),
            instruction: all(|p| &p.instruction),
            instruction_mask: all(|p| &p.instruction_mask),
        }
    }
}

/// The conditioning of one macro step, projected once per layer.
pub struct DiffusionContext {
    /// Per layer: keys and values of the fixed conditioning tokens (B, heads, M, F/heads).
    keys_values: Vec<(Tensor, Tensor)>,
    mask: Tensor, // (B, M + 1): fixed tokens, then the step token
    zero_rotary: (Tensor, Tensor),
    batch: i64,
}

/// Waypoints of a segment known before sampling, in the network's space (B, 1, 9): the
/// current pose (waypoint 0) and, with a keypose head, the keypose (waypoint S - 1); and the
/// frame the segments are sampled in.
pub struct KnownEnds {
    start: Option<Tensor>,
    end: Option<Tensor>,
    pub frame: Frame,
}

impl KnownEnds {
    /// Overwrite the known waypoints of x (B, S, 9).
    fn apply(&self, x: &Tensor) -> Tensor {
        let s = x.size()[1];
        let mut parts = Vec::with_capacity(3);
        parts.push(self.start.as_ref().map_or_else(|| x.narrow(1, 0, 1), |t| t.shallow_clone()));
        parts.push(x.narrow(1, 1, s - 2));
        parts.push(self.end.as_ref().map_or_else(|| x.narrow(1, s - 1, 1), |t| t.shallow_clone()));
        Tensor::cat(&parts, 1)
    }

    /// 1 where the loss counts a waypoint, 0 at the known ones: (1, S, 1).
    fn loss_mask(&self, s: i64, device: tch::Device) -> Tensor {
        let mut m = vec![1.0f32; s as usize];
        if self.start.is_some() {
            m[0] = 0.0;
        }
        if self.end.is_some() {
            m[s as usize - 1] = 0.0;
        }
        Tensor::from_slice(&m).view([1, s, 1]).to_device(device)
    }
}

/// The trajectory network (denoiser, or one-pass regressor for act3d_regression).
#[derive(Debug)]
pub struct Denoiser {
    rotary: Rotary3d,
    scene: nn::Linear,
    proprio: nn::Linear,
    instruction: nn::Linear,
    macro_action: Option<nn::Sequential>,
    step: nn::Sequential,
    trajectory_in: nn::Sequential,
    index: Tensor, // (S, F) sinusoidal index embedding (not trained)
    layers: Vec<DenoiserLayer>,
    head1: nn::Linear,
    head2: nn::Linear,
    pub cfg: DiffuserConfig,
    pub schedules: ChannelSchedules,
    dim: i64,
}

impl Denoiser {
    pub fn new(p: &nn::Path, cfg: &Config) -> Denoiser {
        let d = cfg.diffuser.clone().expect("validated: methods with a diffuser have its config");
        let (f, fk) = (d.embedding_dim, cfg.embedding_dim);
        let layers = (0..d.num_layers)
            .map(|i| {
                let q = p / "layers" / i;
                DenoiserLayer {
                    cross: Attention::new(&q / "cross", f, d.num_heads),
                    norm1: nn::layer_norm(&q / "norm1", vec![f], Default::default()),
                    self_attention: Attention::new(&q / "self", f, d.num_heads),
                    norm2: nn::layer_norm(&q / "norm2", vec![f], Default::default()),
                    ffn1: nn::linear(&q / "ffn1", f, 4 * f, Default::default()),
                    ffn2: nn::linear(&q / "ffn2", 4 * f, f, Default::default()),
                    norm3: nn::layer_norm(&q / "norm3", vec![f], Default::default()),
                }
            })
            .collect();
        let k = d.denoising_steps as usize;
        let index = sinusoidal(&Tensor::arange(d.segment_length, (Kind::Float, p.device())), f);
        Denoiser {
            rotary: Rotary3d { dim: f, position_scale: cfg.rotary_position_scale },
            scene: nn::linear(p / "scene", fk, f, Default::default()),
            proprio: nn::linear(p / "proprio", fk, f, Default::default()),
            instruction: nn::linear(p / "instruction", fk, f, Default::default()),
            macro_action: (cfg.method != Method::OpenloopDiffusion).then(|| mlp(p / "macro_action", 10, f)),
            step: mlp(p / "step", f, f),
            trajectory_in: mlp(p / "trajectory_in", POSE_CHANNELS, f),
            index,
            layers,
            head1: nn::linear(p / "head" / "0", f, f, Default::default()),
            head2: nn::linear(p / "head" / "1", f, POSE_CHANNELS + 1, Default::default()),
            schedules: ChannelSchedules {
                position: NoiseSchedule::new(d.position_schedule, k),
                rotation: NoiseSchedule::new(d.rotation_schedule, k),
                split: 3,
            },
            cfg: d,
            dim: f,
        }
    }

    /// Project the conditioning tokens of a macro step once: scene (coarse) tokens,
    /// proprio, macro-action token at the keypose xyz (if any), instruction.
    pub fn context(&self, scene: &SceneTokens, keypose: Option<&Tensor>, ws: &Workspace) -> DiffusionContext {
        let b = scene.coarse.size()[0];
        let dev = scene.coarse.device();
        let l = scene.instruction.size()[1];
        let mut feats = vec![self.scene.forward(&scene.coarse), self.proprio.forward(&scene.proprio)];
        let mut xyz = vec![scene.coarse_xyz.shallow_clone(), scene.proprio_xyz.shallow_clone()];
        let mut mask = vec![scene.coarse_valid.shallow_clone(), Tensor::ones([b, 1], (Kind::Bool, dev))];
        if let (Some(mlp), Some(k)) = (&self.macro_action, keypose) {
            feats.push(mlp.forward(&keypose_features(k, ws)).unsqueeze(1));
            xyz.push(k.to_kind(Kind::Float).narrow(1, 0, 3).unsqueeze(1));
            mask.push(Tensor::ones([b, 1], (Kind::Bool, dev)));
        }
        feats.push(self.instruction.forward(&scene.instruction));
        xyz.push(Tensor::zeros([b, l, 3], (Kind::Float, dev)));
        mask.push(scene.instruction_mask.shallow_clone());
        mask.push(Tensor::ones([b, 1], (Kind::Bool, dev))); // the step token
        let (f, x) = (Tensor::cat(&feats, 1), Tensor::cat(&xyz, 1));
        let rot = self.rotary.encode(&x);
        let tokens = Tokens { features: &f, rotary: &rot, mask: None };
        DiffusionContext {
            keys_values: self.layers.iter().map(|layer| layer.cross.keys_values(&tokens)).collect(),
            mask: Tensor::cat(&mask, 1),
            zero_rotary: self.rotary.encode(&Tensor::zeros([b, 1, 3], (Kind::Float, dev))),
            batch: b,
        }
    }

    /// Network output (B, S, 10) for trajectories x (B, S, 9) in `frame` at steps t (B,).
    pub fn forward(&self, ctx: &DiffusionContext, x: &Tensor, t: &Tensor, frame: &Frame) -> Tensor {
        let step_tok = self.step.forward(&sinusoidal(t, self.dim)).unsqueeze(1); // (B, 1, F)
        let rot = self.rotary.encode(&frame.positions_out(&x.narrow(2, 0, 3)));
        let mut h = self.trajectory_in.forward(x) + self.index.unsqueeze(0);
        for (layer, (k, v)) in self.layers.iter().zip(&ctx.keys_values) {
            let step = Tokens { features: &step_tok, rotary: &ctx.zero_rotary, mask: None };
            let (ks, vs) = layer.cross.keys_values(&step);
            let (k, v) = (Tensor::cat(&[k, &ks], 2), Tensor::cat(&[v, &vs], 2));
            let q = Tokens { features: &h, rotary: &rot, mask: None };
            h = layer.norm1.forward(&(&h + layer.cross.attend(&q, &k, &v, Some(&ctx.mask))));
            let q = Tokens { features: &h, rotary: &rot, mask: None };
            h = layer.norm2.forward(&(&h + layer.self_attention.forward(&q, &q)));
            h = layer.norm3.forward(&(&h + layer.ffn2.forward(&layer.ffn1.forward(&h).relu())));
        }
        self.head2.forward(&self.head1.forward(&h).relu())
    }

    fn steps_tensor(&self, t: &[usize], device: tch::Device) -> Tensor {
        Tensor::from_slice(&t.iter().map(|&v| v as f32).collect::<Vec<_>>()).to_device(device)
    }

    fn normal(rng: &mut Rng, shape: [i64; 3], device: tch::Device) -> Tensor {
        let v: Vec<f32> = (0..shape.iter().product::<i64>()).map(|_| rng.normal() as f32).collect();
        Tensor::from_slice(&v).view(shape).to_device(device)
    }

    /// The frame of segments from `start` (B, 3) to `end` (B, 3) (world xyz; the end only
    /// matters, and must be given, for the line frame).
    fn frame(&self, ws: &Workspace, start: &Tensor, end: Option<&Tensor>) -> Frame {
        Frame::new(self.cfg.position_frame, ws, start, end, self.cfg.segment_length)
    }

    /// The known ends of segments starting at `current` (B, 8: xyz, wxyz, gripper) and, for
    /// a network with a macro-action token, ending at `keypose` (B, 8), with their frame;
    /// none held unless `inpaint_endpoints`.
    pub fn known_ends(&self, current: &Tensor, keypose: Option<&Tensor>, ws: &Workspace) -> KnownEnds {
        let xyz = |pose: &Tensor| pose.to_kind(Kind::Float).narrow(1, 0, 3);
        let frame = self.frame(ws, &xyz(current), keypose.map(xyz).as_ref());
        let s = self.cfg.segment_length;
        let (start, end) = (frame.pose_at(current, 0), keypose.map(|k| frame.pose_at(k, s - 1)));
        self.held(start, end, frame)
    }

    /// Known ends already in the network's space (B, 1, 9): none unless
    /// `inpaint_endpoints`; the end only for a network with a macro-action token.
    fn held(&self, start: Tensor, end: Option<Tensor>, frame: Frame) -> KnownEnds {
        if !self.cfg.inpaint_endpoints {
            return KnownEnds { start: None, end: None, frame };
        }
        KnownEnds { start: Some(start), end: end.filter(|_| self.macro_action.is_some()), frame }
    }

    /// Training loss of a batch of target segments (B, S, 8): the diffusion noise MSE (or,
    /// for the regression baseline, the one-pass MSE to the segment) + gripper BCE, averaged
    /// over the samples of weight 1 in `weights` (B,) (0: a keypose-only sample, whose
    /// segment does not count; a batch of none gives 0). With `inpaint_endpoints` the
    /// segment's own ends are held in the input, as in sampling.
    pub fn loss(&self, rng: &mut Rng, ctx: &DiffusionContext, segment: &Tensor, weights: &Tensor, ws: &Workspace, regression: bool) -> (Tensor, Tensor) {
        let s = segment.size()[1];
        let xyz = segment.to_kind(Kind::Float).narrow(2, 0, 3);
        let frame = self.frame(ws, &xyz.select(1, 0), Some(&xyz.select(1, s - 1)));
        let (x0, grip) = frame.segment_to_x0(segment);
        let b = x0.size()[0];
        let dev = x0.device();
        let k = self.cfg.denoising_steps as usize;
        let known = self.held(x0.narrow(1, 0, 1), Some(x0.narrow(1, s - 1, 1)), frame);
        let (input, t, target) = if regression {
            (known.apply(&x0.zeros_like()), vec![k - 1; b as usize], x0.shallow_clone())
        } else {
            let t: Vec<usize> = (0..b).map(|_| rng.below(k)).collect();
            let eps = Self::normal(rng, [b, s, POSE_CHANNELS], dev);
            let xt = self.schedules.add_noise(&x0, &eps, &t);
            let target = match self.cfg.prediction_type {
                PredictionType::Epsilon => eps,
                PredictionType::Sample => x0.shallow_clone(),
            };
            (known.apply(&xt), t, target)
        };
        let out = self.forward(ctx, &input, &self.steps_tensor(&t, dev), &known.frame);
        let mask = known.loss_mask(s, dev);
        let w = weights.to_kind(Kind::Float).view([b, 1, 1]);
        let samples = w.sum(Kind::Float).clamp_min(1.0);
        let counted = mask.sum(Kind::Float) * &samples * POSE_CHANNELS as f64;
        let mse = ((out.narrow(2, 0, POSE_CHANNELS) - target).square() * &mask * &w).sum(Kind::Float) / counted;
        let per_waypoint = w.view([b, 1]).expand([b, s], false);
        let gripper = out.select(2, POSE_CHANNELS).binary_cross_entropy_with_logits::<&Tensor>(&grip, Some(&per_waypoint), None, tch::Reduction::Sum)
            / (&samples * s as f64);
        (mse, gripper)
    }

    /// Sample segments: K ancestral DDPM steps (Eq. 5) from x_K ~ N(0, I), or the config's
    /// `sampling_steps` deterministic DDIM steps, or one pass for the regression baseline.
    /// Returns x0 (B, S, 9) in `known.frame` and gripper probabilities (B, S).
    pub fn sample(&self, rng: &mut Rng, ctx: &DiffusionContext, regression: bool, known: &KnownEnds) -> (Tensor, Tensor) {
        let (b, s) = (ctx.batch, self.cfg.segment_length);
        let dev = ctx.mask.device();
        let k = self.cfg.denoising_steps as usize;
        let frame = &known.frame;
        if regression {
            let input = known.apply(&Tensor::zeros([b, s, POSE_CHANNELS], (Kind::Float, dev)));
            let out = self.forward(ctx, &input, &self.steps_tensor(&vec![k - 1; b as usize], dev), frame);
            let x0 = known.apply(&frame.clip(&out.narrow(2, 0, POSE_CHANNELS)));
            return (x0, out.select(2, POSE_CHANNELS).sigmoid());
        }
        let mut x = known.apply(&Self::normal(rng, [b, s, POSE_CHANNELS], dev));
        let mut grip = Tensor::zeros([b, s], (Kind::Float, dev));
        let steps: Vec<usize> = match (self.cfg.sampler, self.cfg.sampling_steps) {
            (Sampler::Ddim, Some(n)) => sampling_schedule(k, n as usize),
            _ => (0..k).rev().collect(),
        };
        for (i, &t) in steps.iter().enumerate() {
            let out = self.forward(ctx, &x, &self.steps_tensor(&vec![t; b as usize], dev), frame);
            let mut x0 = self.schedules.x0_from_prediction(&x, &out.narrow(2, 0, POSE_CHANNELS), t, self.cfg.prediction_type);
            if self.cfg.clip_sample {
                x0 = frame.clip(&x0);
            }
            let next = match self.cfg.sampler {
                Sampler::Ddpm => {
                    let z = if t > 0 { Self::normal(rng, [b, s, POSE_CHANNELS], dev) } else { x.zeros_like() };
                    self.schedules.step(&x, &x0, t, &z)
                }
                Sampler::Ddim => self.schedules.ddim_step(&x, &x0, t, steps.get(i + 1).copied()),
            };
            x = known.apply(&next);
            if t == 0 {
                grip = out.select(2, POSE_CHANNELS).sigmoid();
            }
        }
        (x, grip)
    }
}

/// Decode sampled segments (in `frame`) into poses (B x S x 8: xyz, unit wxyz quaternion with
/// consecutive quaternions in one hemisphere, gripper). Always finite and unit.
pub fn decode_segments(x0: &Tensor, gripper: &Tensor, frame: &Frame, ws: &Workspace) -> Result<Vec<Vec<[f64; 8]>>, tch::TchError> {
    let xyz = frame.positions_out(&x0.narrow(2, 0, 3));
    let (b, s) = (x0.size()[0] as usize, x0.size()[1] as usize);
    let p = Vec::<f32>::try_from(xyz.to_kind(Kind::Float).flatten(0, -1).to_device(tch::Device::Cpu))?;
    let r = Vec::<f32>::try_from(x0.narrow(2, 3, 6).to_kind(Kind::Float).flatten(0, -1).to_device(tch::Device::Cpu))?;
    let g = Vec::<f32>::try_from(gripper.to_kind(Kind::Float).flatten(0, -1).to_device(tch::Device::Cpu))?;
    let (lo, hi) = (ws.min, ws.max);
    let mut out = Vec::with_capacity(b);
    for i in 0..b {
        let mut seg: Vec<[f64; 8]> = Vec::with_capacity(s);
        for j in 0..s {
            let n = i * s + j;
            let r6: [f64; 6] = std::array::from_fn(|c| r[n * 6 + c] as f64);
            let mut q = rotation_6d_to_quaternion(&r6);
            let sign = match seg.last() {
                None => if q[0] < 0.0 { -1.0 } else { 1.0 },
                Some(prev) => if prev[3] * q[0] + prev[4] * q[1] + prev[5] * q[2] + prev[6] * q[3] < 0.0 { -1.0 } else { 1.0 },
            };
            q = q.map(|v| v * sign);
            // a non-finite network output still decodes to a pose inside the workspace
            let pos: [f64; 3] = std::array::from_fn(|a| {
                let v = p[n * 3 + a] as f64;
                if v.is_finite() { v } else { (lo[a] + hi[a]) / 2.0 }
            });
            let gv = g[n] as f64;
            seg.push([pos[0], pos[1], pos[2], q[0], q[1], q[2], q[3], if gv.is_finite() { gv.clamp(0.0, 1.0) } else { 1.0 }]);
        }
        out.push(seg);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn six_d_round_trip_and_degenerate_inputs_stay_valid() {
        let q = crate::act3d::canonical_quaternion(&Tensor::randn([20, 4], (Kind::Float, tch::Device::Cpu)));
        let r6 = Vec::<f32>::try_from(quaternion_to_6d(&q).flatten(0, -1)).unwrap();
        let qv = Vec::<f32>::try_from(q.flatten(0, -1)).unwrap();
        for i in 0..20 {
            let got = rotation_6d_to_quaternion(&std::array::from_fn(|c| r6[i * 6 + c] as f64));
            let dot: f64 = (0..4).map(|c| got[c] * qv[i * 4 + c] as f64).sum();
            assert!(dot.abs() > 1.0 - 1e-5, "sample {i}: dot {dot}");
        }
        for bad in [[0.0; 6], [1.0, 0.0, 0.0, 2.0, 0.0, 0.0], [f64::NAN; 6], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]] {
            let q = rotation_6d_to_quaternion(&bad);
            let n: f64 = q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-9, "{bad:?} -> {q:?}");
        }
    }

    #[test]
    fn the_line_frame_measures_offsets_from_the_held_ends_line_in_its_own_units() {
        let ws = Workspace { min: [-0.3, -0.4, 0.0], max: [0.4, 0.4, 0.7] };
        let s = 50;
        // a gripper step of 3 mm along y and a 30 cm move along x
        let start = Tensor::from_slice(&[0.1f32, 0.0, 0.3, 0.1, 0.0, 0.3]).view([2, 3]);
        let end = Tensor::from_slice(&[0.1f32, 0.003, 0.3, 0.4, 0.0, 0.3]).view([2, 3]);
        let frame = Frame::new(PositionFrame::Line, &ws, &start, Some(&end), s);
        let Frame::Line { unit, .. } = &frame else { panic!("a line frame") };
        let units = Vec::<f32>::try_from(unit.flatten(0, -1)).unwrap();
        assert!((units[0] as f64 - LINE_FRAME_MIN_UNIT_M).abs() < 1e-7 && (units[1] - 0.3).abs() < 1e-6, "{units:?}");
        // waypoints on the line plus a 1 mm bump in z at the middle
        let w = (Tensor::arange(s, (Kind::Float, tch::Device::Cpu)) / (s - 1) as f64).view([1, s, 1]);
        let mut xyz = start.unsqueeze(1) + (end.unsqueeze(1) - start.unsqueeze(1)) * &w;
        let bump = Tensor::zeros([2, s, 3], (Kind::Float, tch::Device::Cpu));
        let _ = bump.narrow(1, s / 2, 1).narrow(2, 2, 1).fill_(0.001);
        xyz = xyz + &bump;
        let x = frame.positions_in(&xyz);
        assert!(crate::test_util::max_abs(&(frame.positions_out(&x) - &xyz)) < 1e-6, "round trip");
        let v = Vec::<f32>::try_from(x.flatten(0, -1)).unwrap();
        let at = |b: usize, i: usize, c: usize| v[(b * s as usize + i) * 3 + c] as f64;
        for b in 0..2 {
            for c in 0..3 {
                assert!(at(b, 0, c).abs() < 1e-6 && at(b, s as usize - 1, c).abs() < 1e-5, "ends on the line: 0");
            }
        }
        // 1 mm is 0.05 of the short segment's 2 cm unit, 0.0033 of the long one's 30 cm, 0.0029 of the workspace's 0.35 m
        assert!((at(0, s as usize / 2, 2) - 0.05).abs() < 1e-4 && (at(1, s as usize / 2, 2) - 0.001 / 0.3).abs() < 1e-5);
        let ws_frame = Frame::new(PositionFrame::Workspace, &ws, &start, Some(&end), s);
        let xw = Vec::<f32>::try_from(ws_frame.positions_in(&xyz).flatten(0, -1)).unwrap();
        let mid = (s as usize / 2) * 3 + 2;
        assert!((xw[mid] as f64 - (0.301 / 0.7 * 2.0 - 1.0)).abs() < 1e-5);
        // the known ends of a line frame are 0 in position, their own 6D rotation
        let pose = Tensor::from_slice(&[0.1f32, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.1, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0]).view([2, 8]);
        let held = Vec::<f32>::try_from(frame.pose_at(&pose, 0).flatten(0, -1)).unwrap();
        assert_eq!(held, vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        // clip_sample: line positions within +-LINE_FRAME_CLIP, 6D within +-1
        let wild = Tensor::full([1, 1, POSE_CHANNELS], 5.0, (Kind::Float, tch::Device::Cpu));
        let clipped = Vec::<f32>::try_from(frame.clip(&wild).flatten(0, -1)).unwrap();
        assert_eq!(clipped, vec![3.0, 3.0, 3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
        let clipped = Vec::<f32>::try_from(ws_frame.clip(&wild).flatten(0, -1)).unwrap();
        assert_eq!(clipped, vec![1.0; 9]);
    }
}
