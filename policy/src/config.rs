//! The policy configuration (MODEL.md): architecture, ghost points, training. Validated on
//! load; presets `smoke` (tests and pipeline checks), `cpu` (the default benchmark on a
//! 2-core machine) and `paper` (the paper's scale).

use serde::{Deserialize, Serialize};

use crate::diffusion::{BetaSchedule, PredictionType};

/// Declares a closed set of names (serialised as the snake_case strings): the type, its
/// `ALL` list, `as_str`, `Display` and a `FromStr` whose error lists every name.
macro_rules! named_enum {
    ($(#[$doc:meta])* $name:ident, $what:literal, $plural:literal, { $($variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "snake_case")]
        pub enum $name {
            $($variant),+
        }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = ConfigError;

            fn from_str(text: &str) -> Result<Self, ConfigError> {
                $name::ALL.iter().copied().find(|m| m.as_str() == text).ok_or_else(|| {
                    let names: Vec<&str> = $name::ALL.iter().map(|m| m.as_str()).collect();
                    ConfigError(format!("unknown {} '{text}'; {}: {}", $what, $plural, names.join(", ")))
                })
            }
        }
    };
}

named_enum!(
    /// The methods of MODEL.md, "The baselines": the one source of their names (Python reads
    /// `chained_policy.METHODS`).
    Method, "method", "methods", {
        ChainedDiffuser => "chained_diffuser",
        Act3dPlanner => "act3d_planner",
        Act3dRegression => "act3d_regression",
        OpenloopDiffusion => "openloop_diffusion",
    }
);

named_enum!(
    /// The config presets: `smoke` (tests and pipeline checks), `cpu` (the default benchmark on
    /// a 2-core machine), `paper` (the paper's scale).
    Preset, "preset", "presets", {
        Smoke => "smoke",
        Cpu => "cpu",
        Paper => "paper",
    }
);

/// Upper bounds of the sizes a config (or a caller) can set: far above every preset (the
/// paper's is 10 000 ghost points, 256 pixels, 100 denoising steps), low enough that no
/// allocation they imply can abort the process.
pub mod limits {
    pub const GHOST_POINTS: i64 = 200_000;
    pub const IMAGE_SIZE: i64 = 1024;
    pub const WIDTH: i64 = 4096;
    pub const LAYERS: i64 = 64;
    pub const TOKENS: i64 = 65_536;
    pub const BATCH: i64 = 4096;
    pub const SEGMENT_LENGTH: i64 = 10_000;
    pub const DENOISING_STEPS: i64 = 10_000;
}

#[derive(Debug, thiserror::Error)]
#[error("policy config: {0}")]
pub struct ConfigError(pub String);

/// Which image trunk fills the `backbone.` slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackboneKind {
    /// A small ResNet (`channels`), trained from scratch unless `weights` are given.
    #[default]
    Small,
    /// CLIP's modified ResNet-50 visual trunk (crate::clip_resnet), the paper's encoder:
    /// pretrained weights converted by scripts/convert_clip_weights.py go in `weights`;
    /// the FPN reads its stem and layers 1-4 (strides 2-32).
    ClipRn50,
}

/// The 2D backbone + FPN (MODEL.md, "Scene encoder" 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    /// The trunk (checkpoints written before it existed are `small`).
    #[serde(default)]
    pub kind: BackboneKind,
    /// Channels of the small ResNet at strides 2, 4 and 8 (`kind` = small only).
    pub channels: [i64; 3],
    /// A safetensors file whose tensors load into the `backbone.` slot (same names and
    /// shapes as the module tree); `None` = train from scratch.
    pub weights: Option<String>,
    /// Keep the backbone's weights fixed during training (the paper freezes CLIP).
    pub frozen: bool,
}

/// Ghost points of the three stages (MODEL.md, "Macro-action predictor").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GhostConfig {
    /// Points per stage in training (the paper: 1000 split over the three stages).
    pub train_points: [i64; 3],
    /// Points per stage at inference (the paper: many more, 10 000+).
    pub inference_points: [i64; 3],
    /// Diameters (m) of the balls of stages 2 and 3.
    pub ball_diameters: [f64; 2],
    /// Soft-label temperature (m) per stage: labels = softmax(-|ghost - target| / T). The
    /// paper uses 0.01 m throughout; we shrink stage 3's with its ball: at 0.01 m the labels
    /// over a 2 cm ball are nearly uniform (entropy 5.56 nats against 5.70 for uniform over
    /// 300 points), so the finest stage had almost nothing to learn.
    pub label_temperatures: [f64; 3],
    /// Fine tokens nearest the previous prediction that stages 2-3 attend to.
    pub fine_tokens: i64,
    /// Layers in which the visual tokens of each stage's context first cross-attend to the
    /// instruction tokens (no positions), so that what a token shows can be read against
    /// what the instruction names before the ghost points attend to it: the public Act3D
    /// code's visual-instruction attention (`vis_ins_attn`, 2 layers, shared by the stages).
    /// 0: none (the presets; checkpoints written before this field read 0).
    #[serde(default)]
    pub language_layers: i64,
}

/// The local trajectory diffuser (MODEL.md, "Local trajectory diffuser"); also the network
/// of the regression baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffuserConfig {
    /// Poses per segment S, current pose (index 0) to the next keypose (index S - 1).
    pub segment_length: i64,
    pub embedding_dim: i64,
    pub num_heads: i64,
    pub num_layers: i64,
    /// K, for training and sampling.
    pub denoising_steps: i64,
    pub prediction_type: PredictionType,
    pub position_schedule: BetaSchedule,
    pub rotation_schedule: BetaSchedule,
    /// Clip the predicted clean sample to [-1, 1] (normalised positions, 6D rotation).
    pub clip_sample: bool,
    /// Hold the segment's known ends fixed (Janner et al. 2022's inpainting): waypoint 0 at
    /// the current pose and, for methods with a keypose head, the last at the keypose, in
    /// the network's input at every denoising step (and in training, where those two
    /// waypoints leave the loss). Not in MODEL.md, so off in the paper preset; a departure
    /// of the cpu preset (results/policy/README.md measures both).
    #[serde(default)]
    pub inpaint_endpoints: bool,
    /// Keypose-only steps before the diffusion term joins (Eq. 7's schedule); skipped when
    /// training starts from a keypose checkpoint.
    pub keypose_steps: i64,
    pub diffusion_weight: f64,
    pub gripper_weight: f64,
    /// How segments are sampled from the trained network: `ddpm` (the paper's ancestral
    /// sampler, every one of the K steps) or `ddim` (Song et al. 2021: a deterministic
    /// sampler over `sampling_steps` of the K steps, the same network). Checkpoints written
    /// before it existed load as `ddpm`.
    #[serde(default)]
    pub sampler: Sampler,
    /// Steps the `ddim` sampler takes (2..=K, evenly spaced over the K training steps); null
    /// for `ddpm`, which takes all K.
    #[serde(default)]
    pub sampling_steps: Option<i64>,
    /// After sampling, bend each segment to its known ends instead of jumping onto them:
    /// its held first and last waypoints are replaced by their interior neighbours', and the
    /// segment is retargeted (augment::retarget_segments) to start at the current pose and,
    /// with a keypose head, end at the keypose, the offsets spread evenly over its S - 1
    /// steps. A denoiser whose interior does not meet an end that inpainting writes in (a
    /// live start or a keypose off what it trained on) then moves there gradually, not in
    /// one waypoint. An inference setting (`Policy.blend_ends`); checkpoints written before
    /// it existed load as false (the sampled segment as it is).
    #[serde(default)]
    pub blend_ends: bool,
    /// Where the denoiser sees a segment's waypoint positions: `workspace` (each position
    /// normalised to [-1, 1] over the demos' workspace box, MODEL.md's) or `line` (each
    /// waypoint's offset from the straight line between the segment's held ends, in units of
    /// the distance between those ends, at least 2 cm: a gripper step of a few millimetres
    /// is then ~0 everywhere, not a few thousandths of a 30 cm unit). `line` needs both ends
    /// held: `inpaint_endpoints` and a keypose head. Checkpoints written before it existed
    /// load as `workspace`.
    #[serde(default)]
    pub position_frame: PositionFrame,
}

/// How the denoiser sees waypoint positions (`DiffuserConfig::position_frame`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionFrame {
    #[default]
    Workspace,
    Line,
}

/// The sampler of a trained denoiser (`DiffuserConfig::sampler`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sampler {
    #[default]
    Ddpm,
    Ddim,
}

impl DiffuserConfig {
    fn preset(preset: Preset) -> DiffuserConfig {
        let (f, heads, layers, keypose_steps) = match preset {
            Preset::Smoke => (24, 2, 1, 10),
            Preset::Cpu => (48, 4, 2, 1500),
            // The paper's F = 120 with 8 heads gives odd 15-channel heads: 6 heads of 20.
            Preset::Paper => (120, 6, 4, 100_000),
        };
        DiffuserConfig {
            segment_length: crate::dataset::SEGMENT_LENGTH as i64,
            embedding_dim: f,
            num_heads: heads,
            num_layers: layers,
            denoising_steps: 100,
            prediction_type: PredictionType::Epsilon,
            position_schedule: BetaSchedule::ScaledLinear,
            rotation_schedule: BetaSchedule::SquaredcosCapV2,
            clip_sample: true,
            inpaint_endpoints: preset != Preset::Paper,
            keypose_steps,
            diffusion_weight: 1.0,
            gripper_weight: 0.1,
            sampler: Sampler::Ddpm,
            sampling_steps: None,
            blend_ends: false,
            position_frame: PositionFrame::Workspace,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub steps: i64,
    pub batch_size: i64,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// Write a checkpoint every this many steps (and always at the end).
    pub checkpoint_every: i64,
    /// Report progress every this many steps.
    pub log_every: i64,
    pub rotation_weight: f64,
    pub gripper_weight: f64,
    /// Training-time augmentation; off unless set (checkpoints written before it existed
    /// load as "off").
    #[serde(default)]
    pub augment: AugmentConfig,
    /// Fraction of each batch drawn from the samples whose segment trains the denoiser
    /// (recorded keyframes, not keyframe views), the rest from all samples: with keyframe
    /// views most samples are keypose-only and a plain batch carries few segments. 0: one
    /// permutation of all samples (checkpoints written before it existed load as 0).
    #[serde(default)]
    pub segment_share: f64,
    /// Train only the trajectory network, from a checkpoint whose encoder and keypose head
    /// are trained (`--init-from`): they stay frozen, so what the denoiser reads of each
    /// sample (its scene, proprio and instruction tokens and the keypose the head predicts)
    /// is computed once before the first step, and a step costs the denoiser's forward and
    /// backward alone. Needs augmentation off (it would change those tokens every step).
    /// Off in every preset (checkpoints written before it existed load as off).
    #[serde(default)]
    pub denoiser_only: bool,
    /// [position std (m), rotation std (degrees)] of the noise on the keypose the denoiser is
    /// conditioned on (the keypose head's prediction), with its target segment bent to end at
    /// the noisy keypose (augment::retarget_segments): the ends inpainting holds then always
    /// are the conditioning keypose, as in closed loop, where the head's keypose is off by
    /// more than on its own training samples. [0, 0]: off, in every preset (checkpoints
    /// written before it existed load as off).
    #[serde(default)]
    pub keypose_noise: [f64; 2],
    /// The same at the other end, for methods with a denoiser: [position std (m), rotation
    /// std (degrees)] of the noise on the current pose a segment starts from (the
    /// proprioception, and so the proprio token and the start inpainting holds), with the
    /// target segment bent to start there: closed loop starts each segment wherever the last
    /// one left the hand, off the demo's pose by the last keypose's error. [0, 0]: off.
    #[serde(default)]
    pub start_noise: [f64; 2],
}

/// Training-time augmentation of each batch (crate::augment), drawn per sample and view from
/// the training seed and step. Targets are never changed: the network learns to map shifted
/// inputs to the same keypose and segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Random crop and rescale of each RGB-D view (the paper's augmentation in simulation):
    /// the side of the window cut from the image, as a fraction of the image side, uniform in
    /// [min, max], resized back to the image size, with the intrinsics changed to match so
    /// that lifted points stay metric. Above 1 the view zooms out (pixels beyond the image have
    /// no depth). [1, 1]: off.
    pub crop_scale: [f64; 2],
    /// Standard deviation (m) of Gaussian noise on each axis of the proprioception's TCP position.
    pub proprio_position_std: f64,
    /// Standard deviation (degrees) of the angle of a random-axis rotation applied to the
    /// proprioception's TCP orientation.
    pub proprio_rotation_std_deg: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig { crop_scale: [1.0, 1.0], proprio_position_std: 0.0, proprio_rotation_std_deg: 0.0 }
    }
}

impl AugmentConfig {
    pub fn crops(&self) -> bool {
        self.crop_scale != [1.0, 1.0]
    }

    pub fn perturbs_proprio(&self) -> bool {
        self.proprio_position_std > 0.0 || self.proprio_rotation_std_deg > 0.0
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub method: Method,
    pub preset: Preset,
    /// Camera names, in the order the policy reads them (paper: left_shoulder,
    /// right_shoulder, wrist).
    pub cameras: Vec<String>,
    /// Square image side in pixels; demos and observations must match it.
    pub image_size: i64,
    /// Token width F: divisible by 6 (rotary 3D) and by `num_heads` into even head widths.
    pub embedding_dim: i64,
    pub num_heads: i64,
    /// Layers of each cross-attention stack.
    pub num_layers: i64,
    /// Coordinates are multiplied by this before the rotary encoding. We depart from the
    /// paper's metres (scale 1): its highest frequency is then 1 rad/m, which leaves ghost
    /// points a centimetre apart almost indistinguishable; 100 (centimetres) spans
    /// wavelengths from 6 cm to 200 m.
    pub rotary_position_scale: f64,
    /// Pixels per coarse scene token (4 or 8): the tokens stage 1 and the diffuser attend
    /// to. MODEL.md's stride 8 gives a 16x16 map per camera at 128 px, where the public
    /// Act3D code takes its stride-4 FPN level at 128 px (32x32, as stride 8 gives at 256 px).
    /// Checkpoints written before this field read 8.
    #[serde(default = "coarse_stride_8")]
    pub coarse_stride: i64,
    /// Instruction tokens (L) and their width (the frozen text encoder's: 384).
    pub instruction_tokens: i64,
    pub instruction_dim: i64,
    pub backbone: BackboneConfig,
    pub ghost: GhostConfig,
    /// The trajectory network (every method but act3d_planner uses it).
    #[serde(default)]
    pub diffuser: Option<DiffuserConfig>,
    pub training: TrainConfig,
}

fn coarse_stride_8() -> i64 {
    8
}

impl Config {
    /// The defaults of a preset for a method: the `cpu` preset, and what `smoke` and `paper`
    /// change in it.
    pub fn preset(preset: &str, method: &str) -> Result<Config, ConfigError> {
        let (preset, method): (Preset, Method) = (preset.parse()?, method.parse()?);
        let mut cfg = Config {
            method,
            preset,
            cameras: ["left_shoulder", "right_shoulder", "wrist"].map(String::from).to_vec(),
            image_size: 128,
            embedding_dim: 48,
            num_heads: 4,
            num_layers: 2,
            rotary_position_scale: 100.0,
            coarse_stride: 8,
            instruction_tokens: 32,
            instruction_dim: 384,
            backbone: BackboneConfig { kind: BackboneKind::Small, channels: [16, 32, 64], weights: None, frozen: false },
            ghost: GhostConfig {
                train_points: [400, 300, 300],
                inference_points: [4000, 2000, 2000],
                ball_diameters: [0.16, 0.04],
                label_temperatures: [0.01, 0.01, 0.0025],
                fine_tokens: 512,
                language_layers: 0,
            },
            diffuser: None,
            training: TrainConfig {
                steps: 3000,
                batch_size: 8,
                learning_rate: 3e-4,
                weight_decay: 0.01,
                seed: 0,
                checkpoint_every: 250,
                log_every: 25,
                rotation_weight: 1.0,
                gripper_weight: 1.0,
                augment: AugmentConfig::default(),
                segment_share: 0.0,
                denoiser_only: false,
                keypose_noise: [0.0, 0.0],
                start_noise: [0.0, 0.0],
            },
        };
        match preset {
            Preset::Cpu => {}
            Preset::Smoke => {
                (cfg.embedding_dim, cfg.num_heads, cfg.num_layers) = (24, 2, 1);
                cfg.backbone.channels = [8, 16, 16];
                cfg.ghost.train_points = [64, 32, 32];
                cfg.ghost.inference_points = [256, 128, 128];
                cfg.ghost.fine_tokens = 64;
                let t = &mut cfg.training;
                (t.steps, t.batch_size, t.checkpoint_every, t.log_every) = (20, 2, 10, 5);
            }
            Preset::Paper => {
                cfg.image_size = 256;
                // The paper's F = 60 with 4 heads gives 15-channel heads, which split rotary
                // channel pairs across heads and break relative invariance per head: 3 heads.
                (cfg.embedding_dim, cfg.num_heads) = (60, 3);
                // the paper's encoder: CLIP's ResNet-50, frozen; training needs its converted
                // weights (backbone.weights; scripts/convert_clip_weights.py)
                cfg.backbone = BackboneConfig { kind: BackboneKind::ClipRn50, channels: [32, 64, 128], weights: None, frozen: true };
                cfg.ghost.inference_points = [10000, 5000, 5000];
                cfg.ghost.fine_tokens = 3072;
                let t = &mut cfg.training;
                (t.steps, t.batch_size, t.learning_rate, t.checkpoint_every, t.log_every) = (200_000, 24, 1e-4, 5000, 100);
            }
        }
        let mut diffuser = DiffuserConfig::preset(preset);
        if method == Method::Act3dRegression {
            diffuser.prediction_type = PredictionType::Sample;
        }
        cfg.diffuser = Some(diffuser);
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parse JSON and validate.
    pub fn from_json(text: &str) -> Result<Config, ConfigError> {
        // serde_path_to_error names the key of a value of the wrong type (e.g.
        // "training.learning_rate: invalid type: string ...") instead of a JSON column
        let cfg: Config = serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_str(text)).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." || inner.is_syntax() || inner.is_eof() {
                ConfigError(format!("cannot parse ({inner})"))
            } else {
                let what = inner.to_string();
                let what = what.split(" at line ").next().unwrap_or(&what).to_string();
                ConfigError(format!("{path}: {what}"))
            }
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serialises")
    }

    /// Methods with a keypose head (all but openloop_diffusion).
    pub fn has_keypose_head(&self) -> bool {
        self.method != Method::OpenloopDiffusion
    }

    /// The first setting, by its config key, in which the scene encoder or keypose head that
    /// `self` builds differs from `other`'s (None: a keypose checkpoint of one serves as the
    /// other's `--init-from`). Training settings (augmentation, steps) may differ.
    pub fn keypose_architecture_difference(&self, other: &Config) -> Option<&'static str> {
        let (a, b) = (self, other);
        [
            ("cameras", a.cameras == b.cameras),
            ("image_size", a.image_size == b.image_size),
            ("embedding_dim", a.embedding_dim == b.embedding_dim),
            ("num_heads", a.num_heads == b.num_heads),
            ("num_layers", a.num_layers == b.num_layers),
            ("rotary_position_scale", a.rotary_position_scale == b.rotary_position_scale),
            ("coarse_stride", a.coarse_stride == b.coarse_stride),
            ("instruction_tokens", a.instruction_tokens == b.instruction_tokens),
            ("instruction_dim", a.instruction_dim == b.instruction_dim),
            ("backbone.kind", a.backbone.kind == b.backbone.kind),
            ("backbone.channels", a.backbone.channels == b.backbone.channels),
            ("ghost.language_layers", a.ghost.language_layers == b.ghost.language_layers),
        ]
        .into_iter()
        .find(|(_, same)| !same)
        .map(|(key, _)| key)
    }

    /// Methods with the trajectory network (all but act3d_planner).
    pub fn has_diffuser(&self) -> bool {
        self.method != Method::Act3dPlanner
    }

    /// Every size a user sets, with its upper bound.
    fn sizes(&self) -> Vec<(String, i64, i64)> {
        let g = &self.ghost;
        let mut v = vec![
            ("image_size".to_string(), self.image_size, limits::IMAGE_SIZE),
            ("embedding_dim".into(), self.embedding_dim, limits::WIDTH),
            ("num_heads".into(), self.num_heads, limits::WIDTH),
            ("num_layers".into(), self.num_layers, limits::LAYERS),
            ("ghost.language_layers".into(), self.ghost.language_layers, limits::LAYERS),
            ("instruction_tokens".into(), self.instruction_tokens, limits::TOKENS),
            ("instruction_dim".into(), self.instruction_dim, limits::WIDTH),
            ("ghost.fine_tokens".into(), g.fine_tokens, limits::TOKENS),
            ("training.batch_size".into(), self.training.batch_size, limits::BATCH),
        ];
        for (i, c) in self.backbone.channels.iter().enumerate() {
            v.push((format!("backbone.channels[{i}]"), *c, limits::WIDTH));
        }
        for i in 0..3 {
            v.push((format!("ghost.train_points[{i}]"), g.train_points[i], limits::GHOST_POINTS));
            v.push((format!("ghost.inference_points[{i}]"), g.inference_points[i], limits::GHOST_POINTS));
        }
        if let Some(d) = &self.diffuser {
            v.push(("diffuser.embedding_dim".into(), d.embedding_dim, limits::WIDTH));
            v.push(("diffuser.num_layers".into(), d.num_layers, limits::LAYERS));
            v.push(("diffuser.segment_length".into(), d.segment_length, limits::SEGMENT_LENGTH));
            v.push(("diffuser.denoising_steps".into(), d.denoising_steps, limits::DENOISING_STEPS));
        }
        v
    }

    pub fn head_dim(&self) -> i64 {
        self.embedding_dim / self.num_heads
    }

    /// Every rule a config must satisfy, with what to change. Every size has an upper
    /// bound (`limits`), so that no setting can ask for an allocation that aborts.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |m: String| Err(ConfigError(m));
        for (name, value, max) in self.sizes() {
            if value > max {
                return err(format!("{name}: {value} is above the limit {max} of this build"));
            }
        }
        if self.cameras.is_empty() {
            return err("cameras: at least one camera is needed".into());
        }
        if self.image_size < 16 || self.image_size % 8 != 0 {
            return err(format!("image_size: must be a multiple of 8 and at least 16 (the backbone's deepest stride is 8), got {}", self.image_size));
        }
        if self.backbone.kind == BackboneKind::ClipRn50 && self.image_size % 32 != 0 {
            return err(format!("image_size: CLIP's ResNet-50 (backbone.kind = clip_rn50) halves the image five times: a multiple of 32, got {}", self.image_size));
        }
        if ![4, 8].contains(&self.coarse_stride) {
            return err(format!("coarse_stride: 4 (the FPN's stride-4 level) or 8 (its stride-8 level), got {}", self.coarse_stride));
        }
        let f = self.embedding_dim;
        if f <= 0 || f % 6 != 0 {
            return err(format!("embedding_dim: must be a positive multiple of 6 (rotary 3D: an even width per axis), got {f}"));
        }
        if self.num_heads <= 0 || f % self.num_heads != 0 || (f / self.num_heads) % 2 != 0 {
            return err(format!(
                "num_heads: embedding_dim {f} must split into num_heads {} heads of even width (rotary channel pairs may not straddle heads)",
                self.num_heads
            ));
        }
        if self.num_layers <= 0 {
            return err(format!("num_layers: must be positive, got {}", self.num_layers));
        }
        if !(self.rotary_position_scale.is_finite() && self.rotary_position_scale > 0.0) {
            return err(format!("rotary_position_scale: must be a positive number, got {}", self.rotary_position_scale));
        }
        if self.instruction_tokens <= 0 || self.instruction_dim <= 0 {
            return err("instruction_tokens and instruction_dim must be positive".into());
        }
        if self.backbone.channels.iter().any(|&c| c <= 0) {
            return err(format!("backbone.channels: must be positive, got {:?}", self.backbone.channels));
        }
        let g = &self.ghost;
        if g.train_points.iter().chain(&g.inference_points).any(|&n| n <= 0) {
            return err(format!("ghost points: every stage needs at least one point, got train {:?} inference {:?}", g.train_points, g.inference_points));
        }
        if g.ball_diameters.iter().any(|d| !(d.is_finite() && *d > 0.0)) || g.ball_diameters[1] > g.ball_diameters[0] {
            return err(format!("ghost.ball_diameters: positive and shrinking (stage 2 >= stage 3), got {:?}", g.ball_diameters));
        }
        if g.label_temperatures.iter().any(|t| !(t.is_finite() && *t > 0.0)) {
            return err(format!("ghost.label_temperatures: must be positive, got {:?}", g.label_temperatures));
        }
        if g.language_layers < 0 {
            return err(format!("ghost.language_layers: must be 0 (none) or more, got {}", g.language_layers));
        }
        if g.fine_tokens <= 0 {
            return err(format!("ghost.fine_tokens: must be positive, got {}", g.fine_tokens));
        }
        if self.has_diffuser() {
            let Some(d) = &self.diffuser else {
                return err(format!("diffuser: method {} needs the diffuser section", self.method));
            };
            if d.embedding_dim <= 0 || d.embedding_dim % 6 != 0 || d.num_heads <= 0 || d.embedding_dim % d.num_heads != 0 || (d.embedding_dim / d.num_heads) % 2 != 0 {
                return err(format!(
                    "diffuser: embedding_dim {} must be a multiple of 6 that splits into num_heads {} heads of even width",
                    d.embedding_dim, d.num_heads
                ));
            }
            if d.segment_length < 2 || d.denoising_steps < 2 || d.num_layers <= 0 || d.keypose_steps < 0 {
                return err("diffuser: segment_length and denoising_steps must be >= 2, num_layers > 0, keypose_steps >= 0".into());
            }
            match (d.sampler, d.sampling_steps) {
                (Sampler::Ddpm, None) => {}
                (Sampler::Ddpm, Some(n)) => {
                    return err(format!("diffuser.sampling_steps: the ddpm sampler takes all {} steps; got {n} (set it to null, or diffuser.sampler to \"ddim\")", d.denoising_steps));
                }
                (Sampler::Ddim, Some(n)) if (2..=d.denoising_steps).contains(&n) => {}
                (Sampler::Ddim, other) => {
                    return err(format!("diffuser.sampling_steps: the ddim sampler needs a step count in 2..={} (diffuser.denoising_steps), got {other:?}", d.denoising_steps));
                }
            }
            if d.position_frame == PositionFrame::Line && !(d.inpaint_endpoints && self.has_keypose_head()) {
                return err(format!(
                    "diffuser.position_frame = \"line\": offsets from the line between a segment's held ends need both ends held (diffuser.inpaint_endpoints = true and a keypose head; method {}{}); use \"workspace\"",
                    self.method,
                    if d.inpaint_endpoints { "" } else { ", inpaint_endpoints false" }
                ));
            }
            if d.prediction_type != PredictionType::Sample && self.method == Method::Act3dRegression {
                return err("diffuser.prediction_type: act3d_regression regresses the segment in one pass: use \"sample\"".into());
            }
        }
        let t = &self.training;
        if t.steps <= 0 || t.batch_size <= 0 || t.checkpoint_every <= 0 || t.log_every <= 0 {
            return err("training: steps, batch_size, checkpoint_every and log_every must be positive".into());
        }
        if !(t.learning_rate.is_finite() && t.learning_rate > 0.0) || !(t.weight_decay.is_finite() && t.weight_decay >= 0.0) {
            return err(format!("training: learning_rate must be positive and weight_decay >= 0, got {} and {}", t.learning_rate, t.weight_decay));
        }
        if !(t.rotation_weight.is_finite() && t.rotation_weight >= 0.0) || !(t.gripper_weight.is_finite() && t.gripper_weight >= 0.0) {
            return err(format!("training: rotation_weight and gripper_weight must be finite and >= 0, got {} and {}", t.rotation_weight, t.gripper_weight));
        }
        if !(t.segment_share.is_finite() && (0.0..=1.0).contains(&t.segment_share)) {
            return err(format!("training.segment_share: a fraction of the batch in [0, 1], got {}", t.segment_share));
        }
        let a = &t.augment;
        let [lo, hi] = a.crop_scale;
        if !(lo.is_finite() && hi.is_finite() && 0.5 <= lo && lo <= hi && hi <= 1.5) {
            return err(format!("training.augment.crop_scale: [min, max] with 0.5 <= min <= max <= 1.5 ([1, 1] = off), got {:?}", a.crop_scale));
        }
        if !(a.proprio_position_std.is_finite() && (0.0..=0.1).contains(&a.proprio_position_std)) {
            return err(format!("training.augment.proprio_position_std: metres in [0, 0.1], got {}", a.proprio_position_std));
        }
        if !(a.proprio_rotation_std_deg.is_finite() && (0.0..=45.0).contains(&a.proprio_rotation_std_deg)) {
            return err(format!("training.augment.proprio_rotation_std_deg: degrees in [0, 45], got {}", a.proprio_rotation_std_deg));
        }
        for (name, [position, rotation]) in [("keypose_noise", t.keypose_noise), ("start_noise", t.start_noise)] {
            if !(position.is_finite() && rotation.is_finite() && (0.0..=0.2).contains(&position) && (0.0..=90.0).contains(&rotation)) {
                return err(format!("training.{name}: [position std in metres in [0, 0.2], rotation std in degrees in [0, 90]], got {:?}", [position, rotation]));
            }
        }
        if t.keypose_noise != [0.0, 0.0] && !(self.has_diffuser() && self.has_keypose_head()) {
            return err(format!("training.keypose_noise: perturbs the keypose a denoiser is conditioned on; method {} has none (set it to [0, 0])", self.method));
        }
        if t.start_noise != [0.0, 0.0] && !self.has_diffuser() {
            return err(format!("training.start_noise: perturbs the pose a denoiser's segment starts from; method {} has no denoiser (set it to [0, 0])", self.method));
        }
        if t.denoiser_only {
            if !(self.has_diffuser() && self.has_keypose_head()) {
                return err(format!(
                    "training.denoiser_only: trains the denoiser under a frozen keypose head; method {} has no {}",
                    self.method,
                    if self.has_diffuser() { "keypose head" } else { "denoiser" }
                ));
            }
            if a.crops() || a.perturbs_proprio() {
                return err("training.denoiser_only: computes each sample's tokens once, which augmentation would change every step; turn training.augment off".into());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for p in Preset::ALL {
            let c = Config::preset(p.as_str(), "act3d_planner").unwrap();
            assert_eq!(Config::from_json(&c.to_json()).unwrap(), c);
        }
    }

    #[test]
    fn bad_configs_say_what_is_wrong() {
        let mut c = Config::preset("cpu", "act3d_planner").unwrap();
        c.num_heads = 5;
        assert!(c.validate().unwrap_err().to_string().contains("num_heads"));
        c = Config::preset("cpu", "act3d_planner").unwrap();
        c.embedding_dim = 60;
        c.num_heads = 4; // 15-channel heads
        assert!(c.validate().unwrap_err().to_string().contains("even width"));
        assert!(Config::preset("huge", "act3d_planner").unwrap_err().to_string().contains("smoke, cpu, paper"));
        assert!(Config::preset("cpu", "bc").unwrap_err().to_string().contains("act3d_planner"));
        let text = Config::preset("cpu", "act3d_planner").unwrap().to_json().replace("\"num_layers\"", "\"layers\"");
        assert!(Config::from_json(&text).unwrap_err().to_string().contains("layers"));
        c = Config::preset("cpu", "act3d_planner").unwrap();
        c.coarse_stride = 2;
        assert!(c.validate().unwrap_err().to_string().contains("coarse_stride"));
    }

    #[test]
    fn a_config_written_before_backbone_kinds_existed_reads_the_small_trunk() {
        let c = Config::preset("cpu", "act3d_planner").unwrap();
        let mut value: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        value["backbone"].as_object_mut().unwrap().remove("kind");
        assert_eq!(Config::from_json(&value.to_string()).unwrap().backbone.kind, BackboneKind::Small);
        assert_eq!(Config::preset("paper", "act3d_planner").unwrap().backbone.kind, BackboneKind::ClipRn50);
    }

    #[test]
    fn a_config_written_before_position_frames_existed_reads_the_workspace_frame() {
        let c = Config::preset("cpu", "chained_diffuser").unwrap();
        let mut value: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        value["diffuser"].as_object_mut().unwrap().remove("position_frame");
        assert_eq!(Config::from_json(&value.to_string()).unwrap().diffuser.unwrap().position_frame, PositionFrame::Workspace);
        value["diffuser"]["position_frame"] = serde_json::json!("line");
        assert_eq!(Config::from_json(&value.to_string()).unwrap().diffuser.unwrap().position_frame, PositionFrame::Line);
        value["diffuser"]["position_frame"] = serde_json::json!("chord");
        assert!(Config::from_json(&value.to_string()).unwrap_err().to_string().contains("position_frame"));
    }

    #[test]
    fn a_config_written_before_coarse_stride_existed_reads_stride_8() {
        let mut c = Config::preset("cpu", "act3d_planner").unwrap();
        c.coarse_stride = 4;
        let mut value: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        value.as_object_mut().unwrap().remove("coarse_stride");
        assert_eq!(Config::from_json(&value.to_string()).unwrap().coarse_stride, 8);
    }

    #[test]
    fn a_denoiser_config_shares_its_heads_architecture_whatever_its_training_settings() {
        let head = Config::preset("cpu", "act3d_planner").unwrap();
        let mut denoiser = Config::preset("cpu", "chained_diffuser").unwrap();
        denoiser.training.keypose_noise = [0.02, 20.0];
        assert_eq!(head.keypose_architecture_difference(&denoiser), None);
        denoiser.ghost.language_layers = 2;
        assert_eq!(head.keypose_architecture_difference(&denoiser), Some("ghost.language_layers"));
        assert_eq!(head.keypose_architecture_difference(&Config::preset("paper", "act3d_planner").unwrap()), Some("image_size"));
    }
}
