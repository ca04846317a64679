//! The Act3D-style keypose (macro-action) predictor of MODEL.md: the scene (the image
//! encoder's features lifted to 3D, with proprio and instruction tokens), the three-stage
//! ghost-point head and the rotation + gripper MLP, with the training losses. Its parts live
//! beside it: `encoder` (trunk + FPN), `lifting` (pixels to world points), `attention`
//! (relative 3D rotary cross-attention), `workspace` (the box keyposes lie in). Every layer
//! is built from a path into the variable store, so the checkpoint's tensor names read like
//! this module tree (`encoder.backbone.stem.conv.weight`, `keypose.ghost_stages.0...`; the
//! layout's history in crate::checkpoint).

use tch::{nn, nn::Module, Device, Kind, Tensor};

use crate::attention::{CrossBlock, Rotary3d, Tokens};
use crate::checkpoint::{ENCODER, KEYPOSE};
use crate::config::Config;
use crate::encoder::{Fpn, Trunk};
use crate::laps::Laps;
use crate::lifting::{LiftedPoints, FINE_STRIDE};
use crate::rng::Rng;
use crate::workspace::Workspace;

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

/// The ghost-point head: three attention stages, the rotation + gripper MLP and the
/// visual-instruction attention the stages share (`ghost.language_layers`; checkpoint
/// tensors `keypose.*`). Only methods with a keypose head have one.
#[derive(Debug)]
struct GhostHead {
    stages: Vec<GhostStage>,
    head1: nn::Linear,
    head2: nn::Linear,
    language: Vec<CrossBlock>,
}

impl GhostHead {
    fn new(p: &nn::Path, cfg: &Config) -> GhostHead {
        let f = cfg.embedding_dim;
        GhostHead {
            stages: (0..3).map(|i| GhostStage::new(p / "ghost_stages" / i, cfg)).collect(),
            head1: nn::linear(p / "rotation_gripper" / "0", f, f, Default::default()),
            head2: nn::linear(p / "rotation_gripper" / "1", f, 5, Default::default()),
            // built last: without these layers every other starts from the same draws
            language: (0..cfg.ghost.language_layers).map(|i| CrossBlock::new(p / "language" / i, f, cfg.num_heads)).collect(),
        }
    }
}

/// The keypose predictor (Act3D head) with its scene encoder: the encoder's layers are the
/// checkpoint's `encoder.*` tensors (trunk, FPN, proprio and instruction projections), the
/// ghost-point head's `keypose.*` (absent where the method has no keypose head).
#[derive(Debug)]
pub struct Act3d {
    pub rotary: Rotary3d,
    backbone: Trunk,
    fpn: Fpn,
    proprio1: nn::Linear,
    proprio2: nn::Linear,
    instruction: nn::Linear,
    head: Option<GhostHead>,
    ncam: i64,
    coarse_stride: i64,
    fine_tokens: i64,
    ball_radii: [f64; 2],
    label_temperatures: [f64; 3],
}

impl Act3d {
    pub fn new(root: &nn::Path, cfg: &Config) -> Act3d {
        let f = cfg.embedding_dim;
        let encoder = root / ENCODER;
        let backbone = Trunk::new(&encoder / "backbone", &cfg.backbone);
        let fpn = Fpn::new(&encoder / "fpn", &Trunk::channels(&cfg.backbone), f);
        let proprio1 = nn::linear(&encoder / "proprio" / "0", 8, f, Default::default());
        let proprio2 = nn::linear(&encoder / "proprio" / "1", f, f, Default::default());
        let instruction = nn::linear(&encoder / "instruction", cfg.instruction_dim, f, Default::default());
        let head = if cfg.has_keypose_head() {
            Some(GhostHead::new(&(root / KEYPOSE), cfg))
        } else {
            // drawn and dropped: the layers built after it (the denoiser) start from the same
            // seeded values whether or not the method has a keypose head
            let _ = GhostHead::new(&nn::VarStore::new(root.device()).root(), cfg);
            None
        };
        Act3d {
            rotary: Rotary3d { dim: f, position_scale: cfg.rotary_position_scale },
            backbone,
            fpn,
            proprio1,
            proprio2,
            instruction,
            head,
            ncam: cfg.cameras.len() as i64,
            coarse_stride: cfg.coarse_stride,
            fine_tokens: cfg.ghost.fine_tokens,
            ball_radii: cfg.ghost.ball_diameters.map(|d| d / 2.0),
            label_temperatures: cfg.ghost.label_temperatures,
        }
    }

    fn head(&self) -> &GhostHead {
        self.head.as_ref().expect("keyposes are predicted only for methods with a keypose head (Config::has_keypose_head)")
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

    /// Visual tokens (B, n, F) after attending to the instruction (`ghost.language_layers`;
    /// neither side has a position); unchanged without those layers.
    pub(crate) fn read_against_instruction(&self, visual: Tensor, scene: &Scene) -> Tensor {
        let layers = &self.head().language;
        if layers.is_empty() {
            return visual;
        }
        let none = self.rotary.unpositioned(visual.device());
        let instruction = Tokens { features: &scene.instruction, rotary: &none, mask: Some(&scene.instruction_mask) };
        layers.iter().fold(visual, |x, block| block.forward(&Tokens { features: &x, rotary: &none, mask: None }, &instruction))
    }

    fn stage(&self, i: usize, scene: &Scene, ghosts: &Tensor, centre: Option<&Tensor>) -> (Tensor, Tensor) {
        let ctx = match centre {
            None => scene.context(&self.read_against_instruction(scene.coarse.shallow_clone(), scene), &scene.coarse_xyz, &scene.coarse_valid),
            Some(c) => {
                let (idx, x, v) = scene.nearest_fine(c, self.fine_tokens);
                scene.context(&self.read_against_instruction(self.fine_features(scene, &idx), scene), &x, &v)
            }
        };
        self.head().stages[i].forward(&self.rotary, ghosts, &scene.proprio_xyz, ctx)
    }

    /// (quaternion (B, 4), gripper logit (B,)) from the last stage's query features.
    fn rotation_gripper(&self, query: &Tensor) -> (Tensor, Tensor) {
        let head = self.head();
        let out = head.head2.forward(&head.head1.forward(query).relu());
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
    use crate::test_util::{max_abs, rand};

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
}
