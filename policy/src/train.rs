//! Training of the keypose predictor (MODEL.md, "Training"): samples from the Rust dataset
//! reader, AdamW, seeded, progress reported to a callback, periodic and final checkpoints,
//! resumable. Batch order and ghost points are a pure function of (seed, step), and the
//! optimizer state is checkpointed, so a resumed run continues exactly where it stopped.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use tch::{nn, Device, Tensor};

use crate::lifting::LiftedPoints;
use crate::workspace::Workspace;
use crate::augment;
use crate::checkpoint::{self, CheckpointMeta, DataInfo};
use crate::config::{AugmentConfig, Config, Method, TrainConfig};
use crate::dataset::{self, Sample};
use crate::denoiser::SceneTokens;
use crate::error::PolicyError;
use crate::laps::Laps;
use crate::policy::{batch, Observation, Policy};
use crate::rng::Rng;

/// Every sample of the demo folders, and what the data was.
pub fn load_samples(folders: &[PathBuf], segment_length: usize) -> Result<(Vec<Sample>, DataInfo), PolicyError> {
    if folders.is_empty() {
        return Err(PolicyError::Input("dataset: no demo folders given".into()));
    }
    let mut samples = Vec::new();
    for folder in folders {
        samples.extend(dataset::folder_samples(folder, segment_length)?);
    }
    let (hash, episodes) = demo_files_hash(folders)?;
    let info = DataInfo { hash, folders: folders.iter().map(|f| f.display().to_string()).collect(), episodes, samples: samples.len() };
    Ok((samples, info))
}

/// What a checkpoint records as its demos (`DataInfo::hash`): CRC32 over every episode
/// file's name and bytes, folder by folder, in name order; and how many files there are.
/// Reads the files' bytes only, without decoding a sample.
pub fn demo_files_hash(folders: &[PathBuf]) -> Result<(String, usize), PolicyError> {
    let mut hasher = crc32fast::Hasher::new();
    let mut episodes = 0;
    for folder in folders {
        let mut files: Vec<PathBuf> = std::fs::read_dir(folder)
            .map_err(|e| PolicyError::io(folder, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        files.sort();
        for f in files {
            hasher.update(f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default().as_bytes());
            hasher.update(&std::fs::read(&f).map_err(|e| PolicyError::io(&f, e))?);
            episodes += 1;
        }
    }
    Ok((format!("{:08x}", hasher.finalize()), episodes))
}

/// A checkpoint in `out_dir` may be continued with `cfg` on demos whose files hash to
/// `data_hash` when only training.steps differs and the demos are the same.
fn check_resumable(meta: &CheckpointMeta, cfg: &Config, data_hash: &str, out_dir: &Path) -> Result<(), PolicyError> {
    let mut same = meta.config.clone();
    same.training.steps = cfg.training.steps;
    if &same != cfg {
        return Err(PolicyError::Checkpoint(format!(
            "{}: holds a checkpoint of another config (only training.steps may change on resume); train into another folder",
            out_dir.display()
        )));
    }
    if meta.data.as_ref().map(|d| d.hash.as_str()) != Some(data_hash) {
        return Err(PolicyError::Checkpoint(format!(
            "{}: was trained on other demos (data hash {:?}, these are {data_hash}); train into another folder",
            out_dir.display(),
            meta.data.as_ref().map(|d| d.hash.clone()),
        )));
    }
    Ok(())
}

/// The workspace box of the demos: every proprio, keypose and segment position + margin.
pub fn workspace_of(samples: &[Sample]) -> Option<Workspace> {
    Workspace::around(samples.iter().flat_map(|s| {
        let mut v = vec![[s.proprio[0], s.proprio[1], s.proprio[2]], [s.keypose[0], s.keypose[1], s.keypose[2]]];
        v.extend(s.segment.iter().map(|p| [p[0], p[1], p[2]]));
        v
    }))
}

/// AdamW (decoupled weight decay) whose moments are checkpointed with the weights.
struct AdamW {
    params: Vec<(String, Tensor, Tensor, Tensor)>, // name, variable, m, v
    step: i64,
    lr: f64,
    weight_decay: f64,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

impl AdamW {
    fn new(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> AdamW {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let params = vars.into_iter().map(|(n, t)| (n, t.shallow_clone(), t.zeros_like(), t.zeros_like())).collect();
        AdamW { params, step: 0, lr, weight_decay }
    }

    fn step(&mut self) {
        self.step += 1;
        let (c1, c2) = (1.0 - BETA1.powi(self.step as i32), 1.0 - BETA2.powi(self.step as i32));
        tch::no_grad(|| {
            for (_, var, m, v) in self.params.iter_mut() {
                let g = var.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(BETA1).g_add_(&(&g * (1.0 - BETA1)));
                let _ = v.g_mul_scalar_(BETA2).g_add_(&(g.square() * (1.0 - BETA2)));
                let _ = var.g_mul_scalar_(1.0 - self.lr * self.weight_decay);
                let update = (&*m / c1) / ((&*v / c2).sqrt() + EPS) * self.lr;
                let _ = var.g_sub_(&update);
            }
        });
    }

    fn zero_grad(&mut self) {
        for (_, var, _, _) in self.params.iter_mut() {
            var.zero_grad();
        }
    }

    fn save(&self, path: &Path) -> Result<(), PolicyError> {
        let mut named: Vec<(String, Tensor)> = vec![("step".into(), Tensor::from_slice(&[self.step]))];
        for (n, _, m, v) in &self.params {
            named.push((format!("m.{n}"), m.shallow_clone()));
            named.push((format!("v.{n}"), v.shallow_clone()));
        }
        Ok(Tensor::write_safetensors(&named, path)?)
    }

    /// The moments and step of a checkpoint's optimizer file (`tensors`: its contents under
    /// format-2 names, crate::checkpoint::read_tensors; `path` names it in errors).
    fn load(&mut self, tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<(), PolicyError> {
        let missing = |n: &str| PolicyError::Checkpoint(format!("{}: no tensor '{n}'", path.display()));
        self.step = tensors.get("step").ok_or_else(|| missing("step"))?.int64_value(&[0]);
        tch::no_grad(|| -> Result<(), PolicyError> {
            for (n, _, m, v) in self.params.iter_mut() {
                m.copy_(tensors.get(&format!("m.{n}")).ok_or_else(|| missing(&format!("m.{n}")))?);
                v.copy_(tensors.get(&format!("v.{n}")).ok_or_else(|| missing(&format!("v.{n}")))?);
            }
            Ok(())
        })
    }
}

/// Load a pretrained backbone into the backbone slot (the variables `encoder.backbone.*`)
/// from a weights file whose tensor names carry the prefix `backbone.` or none (as
/// scripts/convert_clip_weights.py writes them); every backbone variable must be present
/// with its shape.
pub fn load_backbone(vs: &nn::VarStore, path: &Path) -> Result<(), PolicyError> {
    let file: BTreeMap<String, Tensor> = Tensor::read_safetensors(path)
        .map_err(|e| PolicyError::Checkpoint(format!("{}: cannot read backbone weights ({e})", path.display())))?
        .into_iter()
        .map(|(n, t)| (n.strip_prefix("backbone.").map(String::from).unwrap_or(n), t))
        .collect();
    let vars = vs.variables();
    let mut problems = Vec::new();
    let mut matched = 0;
    tch::no_grad(|| {
        for (name, var) in vars.iter().filter(|(n, _)| n.starts_with(BACKBONE_SLOT)) {
            let key = &name[BACKBONE_SLOT.len()..];
            match file.get(key) {
                None => problems.push(format!("missing '{key}' {:?}", var.size())),
                Some(t) if t.size() != var.size() => problems.push(format!("'{key}': shape {:?}, expected {:?}", t.size(), var.size())),
                Some(t) => {
                    var.shallow_clone().copy_(t);
                    matched += 1;
                }
            }
        }
    });
    if !problems.is_empty() {
        problems.truncate(8);
        return Err(PolicyError::Checkpoint(format!("{}: does not fit the backbone slot: {}", path.display(), problems.join("; "))));
    }
    if matched == 0 {
        return Err(PolicyError::Checkpoint(format!("{}: no backbone tensors", path.display())));
    }
    Ok(())
}

/// One progress report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Progress {
    pub step: i64,
    pub steps: i64,
    pub losses: BTreeMap<String, f64>,
    pub seconds: f64,
    pub checkpoint: bool,
}

#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Recorded in config.json.
    pub commit: Option<String>,
    /// Continue from a checkpoint already in the output folder (else refuse to overwrite).
    pub resume: bool,
    /// Stop after this step even if `training.steps` is larger (tests of resumption).
    pub stop_after: Option<i64>,
    /// Start from a keypose checkpoint of the same task (its encoder and keypose head) and
    /// skip the keypose-only phase.
    pub init_from: Option<PathBuf>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainSummary {
    pub out_dir: String,
    pub steps_done: i64,
    pub resumed_from: i64,
    pub samples: usize,
    pub episodes: usize,
    pub data_hash: String,
    pub seconds: f64,
    pub last_losses: BTreeMap<String, f64>,
    pub workspace: Workspace,
    /// Whether this call read the demos' samples; false when the checkpoint was already
    /// trained to the steps asked and was only checked against the config and demo files.
    pub loaded_samples: bool,
}

/// Load the encoder and keypose head of a keypose checkpoint of the same task into a
/// policy of another method; the architecture of those parts and the demos must match.
fn init_from_keypose_checkpoint(policy: &mut Policy, dir: &Path, cfg: &Config, info: &DataInfo) -> Result<String, PolicyError> {
    let meta = checkpoint::load_meta(dir)?;
    if !meta.config.has_keypose_head() {
        return Err(PolicyError::Checkpoint(format!(
            "{}: is a {} checkpoint, whose keypose weights are never trained; start from an act3d_planner (or chained_diffuser) checkpoint",
            dir.display(),
            meta.config.method
        )));
    }
    if let Some(key) = meta.config.keypose_architecture_difference(cfg) {
        return Err(PolicyError::Checkpoint(format!(
            "{}: its encoder/keypose architecture differs from this config in {key} (preset {} vs {}; cameras, image size, widths, layers, trunk and ghost.language_layers must agree); train the keypose checkpoint with the same preset and overrides",
            dir.display(),
            meta.config.preset,
            cfg.preset
        )));
    }
    if meta.data.as_ref().map(|d| &d.hash) != Some(&info.hash) {
        return Err(PolicyError::Checkpoint(format!("{}: was trained on other demos; reuse a keypose checkpoint of the same demos", dir.display())));
    }
    let tensors = checkpoint::read_tensors(&checkpoint::weights_path(dir), meta.format, true)?;
    let missing: Vec<String> = checkpoint::copy_into(&policy.vs, &tensors)?.missing.into_iter().filter(|n| !is_denoiser(n)).collect();
    if !missing.is_empty() {
        return Err(PolicyError::Checkpoint(format!("{}: lacks keypose tensors {:?}", dir.display(), &missing[..missing.len().min(5)])));
    }
    Ok(dir.display().to_string())
}

/// The indices of batch `step`: consecutive slices of per-epoch seeded permutations.
pub fn batch_indices(seed: u64, step: i64, batch_size: usize, n: usize) -> Vec<usize> {
    let first = step as usize * batch_size;
    let mut out = Vec::with_capacity(batch_size);
    let mut cached: Option<(usize, Vec<usize>)> = None;
    for k in first..first + batch_size {
        let epoch = k / n;
        if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
            cached = Some((epoch, Rng::new(seed, 1_000_000 + epoch as u64).permutation(n)));
        }
        out.push(cached.as_ref().expect("just set").1[k % n]);
    }
    out
}

/// Batch `step` of `batch_size` indices into `n` samples with round(share x batch_size) of
/// them drawn from `with_segment` (see `TrainSet::batch_indices`).
pub fn shared_batch_indices(seed: u64, step: i64, batch_size: usize, n: usize, with_segment: &[usize], share: f64) -> Vec<usize> {
    let m = with_segment.len();
    let from_segments = if m > 0 && m < n { ((share * batch_size as f64).round() as usize).min(batch_size) } else { 0 };
    let mut idx: Vec<usize> = batch_indices(seed ^ SEGMENT_SHARE_STREAM, step, from_segments, m).into_iter().map(|i| with_segment[i]).collect();
    idx.extend(batch_indices(seed, step, batch_size - from_segments, n));
    idx
}

/// The stream of the segment share's permutations (`TrainSet::batch_indices`), apart from
/// the all-samples stream.
const SEGMENT_SHARE_STREAM: u64 = 0x5e9_5ea5;

/// What the steps of one training run read, built once from the demo samples and stacked
/// so that a batch is an index_select of its rows (`TrainRows`).
pub struct TrainSet {
    rows: TrainRows,
    len: usize,
    /// The samples whose segment trains the denoiser (not keypose-only).
    with_segment: Vec<usize>,
    pub workspace: Workspace,
}

/// Samples as stacked rows: images (N, C, H, W, 3) uint8, the token positions lifted from
/// depth (which depend on the sample only, so they are not recomputed per step), proprio
/// (N, 8), instruction tokens (N, L, D) and mask (N, L), and each sample's target keypose
/// (N, 8) and segment (N, S, 8), and whether its segment trains (N,: 0 for a keypose-only
/// sample, a keyframe view). A training batch is the same with N = batch size. With crop
/// augmentation the raw views (`RawViews`) are kept too: a cropped view is lifted anew.
struct TrainRows {
    images: Tensor,
    lifted: LiftedPoints,
    views: Option<RawViews>,
    proprio: Tensor,
    instruction: Tensor,
    instruction_mask: Tensor,
    keyposes: Tensor,
    segments: Tensor,
    segment_weights: Tensor,
}

/// Depth (N, C, H, W), intrinsics (N, C, 3, 3) and camera_to_world (N, C, 4, 4).
struct RawViews {
    depth: Tensor,
    intrinsics: Tensor,
    camera_to_world: Tensor,
}

impl TrainRows {
    /// The rows `idx` on `device`.
    fn select(&self, idx: &[usize], device: Device) -> TrainRows {
        let idx = Tensor::from_slice(&idx.iter().map(|&i| i as i64).collect::<Vec<_>>());
        let pick = |t: &Tensor| t.index_select(0, &idx).to_device(device);
        TrainRows {
            images: pick(&self.images),
            lifted: self.lifted.index_select(&idx).to_device(device),
            views: self.views.as_ref().map(|v| RawViews { depth: pick(&v.depth), intrinsics: pick(&v.intrinsics), camera_to_world: pick(&v.camera_to_world) }),
            proprio: pick(&self.proprio),
            instruction: pick(&self.instruction),
            instruction_mask: pick(&self.instruction_mask),
            keyposes: pick(&self.keyposes),
            segments: pick(&self.segments),
            segment_weights: pick(&self.segment_weights),
        }
    }
}

impl TrainSet {
    pub fn load(cfg: &Config, folders: &[PathBuf]) -> Result<(TrainSet, DataInfo), PolicyError> {
        let segment_length = cfg.diffuser.as_ref().map_or(dataset::SEGMENT_LENGTH, |d| d.segment_length as usize);
        let (samples, info) = load_samples(folders, segment_length)?;
        let observations = samples.iter().map(|s| Observation::from_sample(s, cfg)).collect::<Result<Vec<_>, _>>()?;
        for (o, s) in observations.iter().zip(&samples) {
            o.validate(cfg).map_err(|e| PolicyError::Input(format!("{} (step {}): {e}", s.episode, s.start)))?;
        }
        let workspace = workspace_of(&samples).ok_or_else(|| PolicyError::Input("dataset: no samples".into()))?;
        let n = samples.len() as i64;
        let keyposes: Vec<f32> = samples.iter().flat_map(|s| s.keypose.map(|v| v as f32)).collect();
        let segments: Vec<f32> = samples.iter().flat_map(|s| s.segment.iter().flat_map(|p| p.map(|v| v as f32))).collect();
        let segment_weights: Vec<f32> = samples.iter().map(|s| if s.keypose_only { 0.0 } else { 1.0 }).collect();
        // stacked in chunks: lifting holds every pixel's xyz of a chunk at once
        let (mut images, mut lifted, mut proprio, mut instruction, mut mask) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut depth, mut intrinsics, mut camera_to_world) = (Vec::new(), Vec::new(), Vec::new());
        let keep_views = cfg.training.augment.crops();
        for chunk in observations.chunks(16) {
            let refs: Vec<&Observation> = chunk.iter().collect();
            let b = batch(&refs, Device::Cpu);
            lifted.push(LiftedPoints::of(&b.depth, &b.intrinsics, &b.camera_to_world, cfg.coarse_stride));
            if keep_views {
                depth.push(b.depth);
                intrinsics.push(b.intrinsics);
                camera_to_world.push(b.camera_to_world);
            }
            images.push(b.images);
            proprio.push(b.proprio);
            instruction.push(b.instruction);
            mask.push(b.instruction_mask);
        }
        let rows = TrainRows {
            images: Tensor::cat(&images, 0),
            lifted: LiftedPoints::cat(&lifted),
            views: keep_views.then(|| RawViews { depth: Tensor::cat(&depth, 0), intrinsics: Tensor::cat(&intrinsics, 0), camera_to_world: Tensor::cat(&camera_to_world, 0) }),
            proprio: Tensor::cat(&proprio, 0),
            instruction: Tensor::cat(&instruction, 0),
            instruction_mask: Tensor::cat(&mask, 0),
            keyposes: Tensor::from_slice(&keyposes).view([n, 8]),
            segments: Tensor::from_slice(&segments).view([n, segment_length as i64, 8]),
            segment_weights: Tensor::from_slice(&segment_weights),
        };
        let with_segment = samples.iter().enumerate().filter(|(_, s)| !s.keypose_only).map(|(i, _)| i).collect();
        let set = TrainSet { rows, len: samples.len(), with_segment, workspace };
        Ok((set, info))
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The sample indices of batch `step`. Without a denoiser, or with `segment_share` 0, or
    /// when every sample (or none) has a segment: consecutive slices of seeded per-epoch
    /// permutations of all samples (`batch_indices`). Otherwise round(share x batch) of them
    /// come from permutations of the samples with a segment, on a stream of their own, and
    /// the rest from the all-samples permutations, so that a batch's segment count does not
    /// depend on how many keypose-only views the demos carry.
    pub fn batch_indices(&self, training: &TrainConfig, has_denoiser: bool, step: i64) -> Vec<usize> {
        let share = if has_denoiser { training.segment_share } else { 0.0 };
        shared_batch_indices(training.seed, step, training.batch_size as usize, self.len, &self.with_segment, share)
    }

    /// The samples `idx` as one batch on `device`.
    fn batch(&self, idx: &[usize], device: Device) -> TrainRows {
        self.rows.select(idx, device)
    }
}

/// What `training.denoiser_only` trains on: for every sample whose segment trains the
/// denoiser, the tokens it reads (`SceneTokens`) and the keypose the frozen head predicts
/// for it, computed once before the first step (on the CPU, in sample order), and its
/// target segment. The keypose is predicted as the joint schedule does (the training
/// ghost-point counts), from a stream of its own: one draw per sample, where joint training
/// draws anew at each step.
struct DenoiserSet {
    tokens: SceneTokens,
    keyposes: Option<Tensor>, // (N, 8) xyz, wxyz, gripper
    segments: Tensor,         // (N, S, 8)
    proprio: Tensor,          // (N, 8): `training.start_noise` perturbs it and recomputes its token
}

/// The stream of the keyposes `DenoiserSet` conditions on.
const DENOISER_SET_STREAM: u64 = 0xD0_5E70;

impl DenoiserSet {
    fn build(cfg: &Config, policy: &Policy, set: &TrainSet) -> Result<DenoiserSet, PolicyError> {
        let device = policy.vs.device();
        let (mut tokens, mut keyposes, mut segments, mut proprio) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        tch::no_grad(|| {
            for (i, chunk) in set.with_segment.chunks(16).enumerate() {
                let b = set.batch(chunk, device);
                let scene = policy.model.encode_lifted(&b.images, b.lifted, &b.proprio, &b.instruction, &b.instruction_mask, &mut Laps::off());
                if cfg.has_keypose_head() {
                    let mut rng = Rng::new(cfg.training.seed ^ DENOISER_SET_STREAM, i as u64);
                    let p = policy.model.predict(&mut rng, &scene, &set.workspace, cfg.ghost.train_points, &mut Default::default());
                    keyposes.push(Tensor::cat(&[p.position, p.quaternion, p.gripper.unsqueeze(1)], 1).to_device(Device::Cpu));
                }
                tokens.push(SceneTokens::of(&scene).detached_cpu());
                segments.push(b.segments.to_device(Device::Cpu));
                proprio.push(b.proprio.to_device(Device::Cpu));
            }
        });
        if tokens.is_empty() {
            return Err(PolicyError::Input("training.denoiser_only: no sample of these demos has a segment (all are keyframe views)".into()));
        }
        Ok(DenoiserSet {
            tokens: SceneTokens::cat(&tokens),
            keyposes: (!keyposes.is_empty()).then(|| Tensor::cat(&keyposes, 0)),
            segments: Tensor::cat(&segments, 0),
            proprio: Tensor::cat(&proprio, 0),
        })
    }

    fn len(&self) -> usize {
        self.segments.size()[0] as usize
    }
}

/// The variables of the backbone slot (what a pretrained trunk loads into, and what
/// `backbone.frozen` freezes).
pub const BACKBONE_SLOT: &str = "encoder.backbone.";

fn is_denoiser(name: &str) -> bool {
    name.split('.').next() == Some(checkpoint::DIFFUSER)
}

/// The variables whose names `frozen` accepts get no gradient, so the optimizer (built
/// after) holds none of their state.
fn freeze_where(policy: &Policy, frozen: impl Fn(&str) -> bool) {
    for (name, var) in policy.vs.variables() {
        if frozen(&name) {
            let _ = var.shallow_clone().set_requires_grad(false);
        }
    }
}

/// Only the denoiser's weights train (`training.denoiser_only`): the encoder and the
/// keypose head are frozen.
fn freeze_all_but_the_denoiser(policy: &Policy) {
    freeze_where(policy, |name| !is_denoiser(name));
}

/// A freshly initialised policy for training `cfg`: with the pretrained backbone if the
/// config names one, frozen if it says so.
fn initial_policy(cfg: &Config, workspace: Workspace) -> Result<Policy, PolicyError> {
    let policy = Policy::untrained(cfg.clone(), workspace, crate::policy::default_device())?;
    if let Some(path) = &cfg.backbone.weights {
        load_backbone(&policy.vs, Path::new(path))?;
    }
    if cfg.backbone.frozen {
        freeze_where(&policy, |name| name.starts_with(BACKBONE_SLOT));
    }
    Ok(policy)
}

/// Eq. 7's schedule: keypose terms alone, then the diffusion term joins (conditioned on
/// predicted keyposes); a method without a keypose head trains the diffuser throughout, and
/// a run that starts from a keypose checkpoint skips the keypose-only phase.
fn keypose_only_steps(cfg: &Config, from_keypose_checkpoint: bool) -> i64 {
    match &cfg.diffuser {
        Some(d) if cfg.has_keypose_head() && cfg.has_diffuser() && !from_keypose_checkpoint => d.keypose_steps,
        _ => 0,
    }
}

/// Augmentation draws from its own stream, so turning it on leaves batch order and ghost
/// points as they were.
const AUGMENT_STREAM: u64 = 0xA060_0000_0000_0000;

/// `training.augment` applied to a batch (crate::augment): cropped views lifted anew,
/// perturbed proprioception; targets untouched.
fn augment_batch(b: &mut TrainRows, a: &AugmentConfig, coarse_stride: i64, rng: &mut Rng) {
    if let Some(v) = &b.views {
        let s = v.depth.size();
        let (n, c, h, w) = (s[0], s[1], s[2], s[3]);
        let crops = augment::draw_crops(rng, (n * c) as usize, a.crop_scale);
        let (images, depth, intrinsics) = augment::crop_views(&b.images.view([n * c, h, w, 3]), &v.depth.view([n * c, h, w]), &v.intrinsics.view([n * c, 3, 3]), &crops);
        let depth = depth.view([n, c, h, w]);
        b.lifted = LiftedPoints::of(&depth, &intrinsics.view([n, c, 3, 3]), &v.camera_to_world, coarse_stride);
        b.images = images.view([n, c, h, w, 3]);
    }
    if a.perturbs_proprio() {
        b.proprio = augment::perturb_poses(&b.proprio, rng, a.proprio_position_std, a.proprio_rotation_std_deg);
    }
}

/// One training step after another over a `TrainSet`.
struct Trainer<'a> {
    cfg: &'a Config,
    policy: &'a Policy,
    opt: &'a mut AdamW,
    set: &'a TrainSet,
    keypose_only_steps: i64,
    /// With `training.denoiser_only`: what each step reads instead of `set`.
    denoiser_set: Option<&'a DenoiserSet>,
}

impl Trainer<'_> {
    /// Step `step` (0-based): the batch, the losses of Eq. 7, backward, AdamW. Returns the
    /// loss terms (last: "total"). With `split_backward` (benchmarks only) the backward pass
    /// runs part by part through detached copies of the encoder's outputs, so `laps` can
    /// time each part's backward; the gradients are the same.
    fn step(&mut self, step: i64, laps: &mut Laps, split_backward: bool) -> Result<Vec<(&'static str, Tensor)>, PolicyError> {
        if let Some(ds) = self.denoiser_set {
            return self.denoiser_step(ds, step, laps);
        }
        let (cfg, policy, set) = (self.cfg, self.policy, self.set);
        let workspace = set.workspace;
        let device = policy.vs.device();
        let idx = set.batch_indices(&cfg.training, policy.diffuser.is_some(), step);
        let mut b = set.batch(&idx, device);
        laps.lap("data assembly");
        augment_batch(&mut b, &cfg.training.augment, cfg.coarse_stride, &mut Rng::new(cfg.training.seed ^ AUGMENT_STREAM, step as u64));
        laps.lap("augmentation");
        let start = perturbed_start(&cfg.training, policy.diffuser.is_some(), &b.proprio, step);
        if let Some(p) = &start {
            b.proprio = p.shallow_clone();
        }
        let target = &b.keyposes;
        let mut rng = Rng::new(cfg.training.seed, step as u64);
        let encoded = policy.model.encode_lifted(&b.images, b.lifted, &b.proprio, &b.instruction, &b.instruction_mask, laps);
        let (scene, leaves) = if split_backward { encoded.detached() } else { (encoded, Vec::new()) };
        let mut parts: Vec<(&'static str, Tensor)> = Vec::new();
        let mut loss = Tensor::zeros([], (tch::Kind::Float, device));
        let mut backward_parts: Vec<(&'static str, Tensor)> = Vec::new();
        let mut predicted_keypose = None;
        if cfg.has_keypose_head() {
            let l = policy.model.losses(&mut rng, &scene, target, &workspace, cfg.ghost.train_points, cfg.training.rotation_weight, cfg.training.gripper_weight, laps);
            loss = loss + &l.total;
            backward_parts.push(("keypose head backward", l.total.shallow_clone()));
            let [g1, g2, g3] = l.ghost;
            parts.extend([("ghost_1", g1), ("ghost_2", g2), ("ghost_3", g3), ("rotation", l.rotation), ("gripper", l.gripper)]);
        }
        if let (Some(d), Some(dcfg)) = (&policy.diffuser, &cfg.diffuser) {
            if step >= self.keypose_only_steps {
                if cfg.has_keypose_head() {
                    // condition on the keypose head's own prediction so the diffuser learns
                    // to recover from keypose errors
                    let mut t = crate::act3d::KeyposeTimings::default();
                    let k = tch::no_grad(|| {
                        let p = policy.model.predict(&mut rng, &scene, &workspace, cfg.ghost.train_points, &mut t);
                        Tensor::cat(&[p.position, p.quaternion, p.gripper.unsqueeze(1)], 1)
                    });
                    predicted_keypose = Some(k);
                    laps.lap("keypose prediction for the denoiser (no grad)");
                }
                let (keypose, seg) = noisy_conditioning(&cfg.training, predicted_keypose, &b.segments, start.as_ref(), step);
                let ctx = d.context(&SceneTokens::of(&scene), keypose.as_ref(), &workspace);
                let (mse, grip) = d.loss(&mut rng, &ctx, &seg, &b.segment_weights, &workspace, cfg.method == Method::Act3dRegression);
                let term = &mse * dcfg.diffusion_weight + &grip * dcfg.gripper_weight;
                loss = loss + &term;
                backward_parts.push(("denoiser backward", term));
                parts.extend([("diffusion", mse), ("segment_gripper", grip)]);
                laps.lap("denoiser forward + loss");
            }
        }
        parts.push(("total", loss.shallow_clone()));
        finite(&loss, step)?;
        laps.lap("losses");
        self.opt.zero_grad();
        if split_backward {
            for (part, term) in backward_parts {
                term.f_backward()?;
                laps.lap(part);
            }
            // the encoder's backward: its outputs times the gradients that reached their copies
            let mut surrogate = Tensor::zeros([], (tch::Kind::Float, device));
            for (out, leaf) in &leaves {
                let g = leaf.grad();
                if g.defined() {
                    surrogate = surrogate + (out * g).sum(tch::Kind::Float);
                }
            }
            if surrogate.requires_grad() {
                surrogate.f_backward()?;
            }
            laps.lap("backbone + FPN + tokens backward");
        } else {
            loss.f_backward()?;
            laps.lap("backward");
        }
        self.opt.step();
        laps.lap("optimizer step");
        Ok(parts)
    }

    /// A step of `training.denoiser_only`: a batch of `ds`'s rows (seeded per-epoch
    /// permutations of them), the diffusion loss and its backward through the denoiser alone.
    fn denoiser_step(&mut self, ds: &DenoiserSet, step: i64, laps: &mut Laps) -> Result<Vec<(&'static str, Tensor)>, PolicyError> {
        let (cfg, policy) = (self.cfg, self.policy);
        let (d, dcfg) = (policy.diffuser.as_ref().expect("validated: denoiser_only needs a denoiser"), cfg.diffuser.as_ref().expect("validated"));
        let device = policy.vs.device();
        let workspace = self.set.workspace;
        let idx = batch_indices(cfg.training.seed, step, cfg.training.batch_size as usize, ds.len());
        let idx = Tensor::from_slice(&idx.iter().map(|&i| i as i64).collect::<Vec<_>>());
        let mut tokens = ds.tokens.select(&idx, device);
        let start = perturbed_start(&cfg.training, true, &ds.proprio.index_select(0, &idx).to_device(device), step);
        if let Some(p) = &start {
            let token = tch::no_grad(|| policy.model.proprio_token(p));
            tokens = tokens.with_proprio(token, p.narrow(1, 0, 3).unsqueeze(1));
        }
        let keypose = ds.keyposes.as_ref().map(|k| k.index_select(0, &idx).to_device(device));
        let (keypose, segments) = noisy_conditioning(&cfg.training, keypose, &ds.segments.index_select(0, &idx).to_device(device), start.as_ref(), step);
        let weights = Tensor::ones([idx.size()[0]], (tch::Kind::Float, device));
        laps.lap("data assembly");
        let mut rng = Rng::new(cfg.training.seed, step as u64);
        let ctx = d.context(&tokens, keypose.as_ref(), &workspace);
        let (mse, grip) = d.loss(&mut rng, &ctx, &segments, &weights, &workspace, cfg.method == Method::Act3dRegression);
        let loss = &mse * dcfg.diffusion_weight + &grip * dcfg.gripper_weight;
        finite(&loss, step)?;
        laps.lap("denoiser forward + loss");
        self.opt.zero_grad();
        loss.f_backward()?;
        laps.lap("backward");
        self.opt.step();
        laps.lap("optimizer step");
        Ok(vec![("diffusion", mse), ("segment_gripper", grip), ("total", loss)])
    }
}

/// The stream of `training.keypose_noise`'s draws.
const KEYPOSE_NOISE_STREAM: u64 = 0x4E01_5E00;

/// The stream of `training.start_noise`'s draws.
const START_NOISE_STREAM: u64 = 0x57A7_0000;

/// With `training.start_noise` on (and a denoiser), the proprioception (B, 8) perturbed
/// (augment::perturb_poses): the pose the segments then start from.
fn perturbed_start(training: &TrainConfig, has_denoiser: bool, proprio: &Tensor, step: i64) -> Option<Tensor> {
    let [position_std, rotation_std_deg] = training.start_noise;
    (has_denoiser && training.start_noise != [0.0, 0.0]).then(|| {
        let mut rng = Rng::new(training.seed ^ START_NOISE_STREAM, step as u64);
        augment::perturb_poses(proprio, &mut rng, position_std, rotation_std_deg)
    })
}

/// The keypose (B, 8) the denoiser is conditioned on and its target segments (B, S, 8): with
/// `training.keypose_noise` on, the keypose perturbed (augment::perturb_poses) and the
/// segments bent to end at it, and with a perturbed `start` (`perturbed_start`) bent to start
/// there (augment::retarget_segments); else both as given.
fn noisy_conditioning(training: &TrainConfig, keypose: Option<Tensor>, segments: &Tensor, start: Option<&Tensor>, step: i64) -> (Option<Tensor>, Tensor) {
    let [position_std, rotation_std_deg] = training.keypose_noise;
    let noisy = keypose.as_ref().filter(|_| training.keypose_noise != [0.0, 0.0]).map(|k| {
        let mut rng = Rng::new(training.seed ^ KEYPOSE_NOISE_STREAM, step as u64);
        augment::perturb_poses(k, &mut rng, position_std, rotation_std_deg)
    });
    let segments = if start.is_some() || noisy.is_some() { augment::retarget_segments(segments, start, noisy.as_ref()) } else { segments.shallow_clone() };
    (noisy.or(keypose), segments)
}

/// A loss that is not finite stops training with what to change.
fn finite(loss: &Tensor, step: i64) -> Result<(), PolicyError> {
    let total = loss.double_value(&[]);
    if total.is_finite() {
        Ok(())
    } else {
        Err(PolicyError::Diverged(format!("loss is {total} at step {step}; lower training.learning_rate")))
    }
}

/// What `harness bench train` measures: steps/s over plain training steps and, from a few
/// more steps with the backward pass split, the time of each part of one step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainBench {
    pub steps: i64,
    pub warmup_steps: i64,
    pub seconds: f64,
    pub steps_per_s: f64,
    pub samples: usize,
    pub threads: i32,
    /// Median seconds per part over the split steps, in the order the parts ran.
    pub split_s: Vec<(String, f64)>,
    pub split_steps: i64,
    pub last_losses: BTreeMap<String, f64>,
    /// With `training.denoiser_only`: seconds spent computing the denoiser's inputs of
    /// every sample before the first step (not in `seconds`).
    pub denoiser_set_s: Option<f64>,
}

/// Time training steps of `cfg` on the demo folders, writing nothing: `warmup` steps, then
/// `steps` timed steps, then `split_steps` steps with each part timed.
pub fn bench(cfg: &Config, folders: &[PathBuf], steps: i64, warmup: i64, split_steps: i64) -> Result<TrainBench, PolicyError> {
    cfg.validate()?;
    if steps <= 0 || warmup < 0 || split_steps < 0 {
        return Err(PolicyError::Input(format!("bench train: steps must be positive and warmup, split steps >= 0, got {steps}, {warmup}, {split_steps}")));
    }
    let (set, _) = TrainSet::load(cfg, folders)?;
    let policy = initial_policy(cfg, set.workspace)?;
    let t0 = Instant::now();
    let denoiser_set = if cfg.training.denoiser_only {
        freeze_all_but_the_denoiser(&policy);
        Some(DenoiserSet::build(cfg, &policy, &set)?)
    } else {
        None
    };
    let denoiser_set_s = denoiser_set.is_some().then(|| t0.elapsed().as_secs_f64());
    let mut opt = AdamW::new(&policy.vs, cfg.training.learning_rate, cfg.training.weight_decay);
    // the diffuser trains from the first step, as after `--init-from` in the sweep
    let mut trainer = Trainer { cfg, policy: &policy, opt: &mut opt, set: &set, keypose_only_steps: 0, denoiser_set: denoiser_set.as_ref() };
    for step in 0..warmup {
        trainer.step(step, &mut Laps::off(), false)?;
    }
    let t0 = Instant::now();
    let mut parts = Vec::new();
    for step in warmup..warmup + steps {
        parts = trainer.step(step, &mut Laps::off(), false)?;
    }
    let seconds = t0.elapsed().as_secs_f64();
    let mut per_part: Vec<(&'static str, Vec<f64>)> = Vec::new();
    for step in warmup + steps..warmup + steps + split_steps {
        let mut laps = Laps::on();
        trainer.step(step, &mut laps, true)?;
        for (p, s) in laps.parts {
            match per_part.iter_mut().find(|(q, _)| *q == p) {
                Some((_, v)) => v.push(s),
                None => per_part.push((p, vec![s])),
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    Ok(TrainBench {
        steps,
        warmup_steps: warmup,
        seconds,
        steps_per_s: steps as f64 / seconds,
        samples: set.len(),
        threads: tch::get_num_threads(),
        split_s: per_part.into_iter().map(|(p, mut v)| (p.to_string(), median(&mut v))).collect(),
        split_steps,
        last_losses: parts.iter().map(|(k, v)| (k.to_string(), v.double_value(&[]))).collect(),
        denoiser_set_s,
    })
}

/// Train `cfg` on the demo folders into `out_dir`.
pub fn train(
    cfg: &Config,
    folders: &[PathBuf],
    out_dir: &Path,
    options: &TrainOptions,
    progress: &mut dyn FnMut(&Progress) -> Result<(), String>,
) -> Result<TrainSummary, PolicyError> {
    cfg.validate()?;
    let resuming = options.resume && out_dir.join(checkpoint::META).exists();
    if cfg.training.denoiser_only && options.init_from.is_none() && !resuming {
        return Err(PolicyError::Input(
            "training.denoiser_only: trains the denoiser under a frozen, trained encoder and keypose head; start from a keypose checkpoint of these demos (--init-from)".into(),
        ));
    }
    if cfg.backbone.frozen && cfg.backbone.weights.is_none() && options.init_from.is_none() && !resuming {
        return Err(PolicyError::Input(
            "backbone.frozen: a frozen backbone keeps the weights it starts with, and without backbone.weights they are random; pass \
             pretrained ones (--backbone-weights FILE: CLIP's ResNet-50 converted by scripts/convert_clip_weights.py for \
             backbone.kind = clip_rn50), or train the trunk (--set backbone.frozen=false)"
                .into(),
        ));
    }
    let end = options.stop_after.map_or(cfg.training.steps, |s| s.min(cfg.training.steps));
    // the checkpoint already in out_dir, read once
    let existing = if out_dir.join(checkpoint::META).exists() || out_dir.join("config.next.json").exists() {
        let meta = checkpoint::load_meta(out_dir)?;
        if !options.resume {
            return Err(PolicyError::Checkpoint(format!(
                "{}: already holds a checkpoint ({} steps); resume it or train into another folder",
                out_dir.display(),
                meta.steps_done
            )));
        }
        Some(meta)
    } else {
        None
    };
    let existing = match existing {
        // a training already done (a sweep's rerun): checked against its config and the demo
        // files, without decoding the demos (seconds, not the minutes and gigabytes of a load)
        Some(meta) if meta.steps_done >= end => {
            check_resumable(&meta, cfg, &demo_files_hash(folders)?.0, out_dir)?;
            let data = meta.data.expect("check_resumable: the checkpoint records its demos");
            return Ok(TrainSummary {
                out_dir: out_dir.display().to_string(),
                steps_done: meta.steps_done,
                resumed_from: meta.steps_done,
                samples: data.samples,
                episodes: data.episodes,
                data_hash: data.hash,
                seconds: 0.0,
                last_losses: meta.last_losses.unwrap_or_default(),
                workspace: meta.workspace,
                loaded_samples: false,
            });
        }
        unfinished => unfinished,
    };
    let (set, info) = TrainSet::load(cfg, folders)?;
    let workspace = set.workspace;

    // Resume or start.
    let mut policy = initial_policy(cfg, workspace)?;
    let mut init_from = None;
    if let Some(dir) = &options.init_from {
        init_from = Some(init_from_keypose_checkpoint(&mut policy, dir, cfg, &info)?);
    }
    if cfg.training.denoiser_only {
        freeze_all_but_the_denoiser(&policy);
    }
    let mut opt = AdamW::new(&policy.vs, cfg.training.learning_rate, cfg.training.weight_decay);
    let mut start_step = 0;
    if let Some(meta) = existing {
        check_resumable(&meta, cfg, &info.hash, out_dir)?;
        let has_head = cfg.has_keypose_head();
        let unmatched = checkpoint::copy_into(&policy.vs, &checkpoint::read_tensors(&checkpoint::weights_path(out_dir), meta.format, has_head)?)?;
        if !unmatched.missing.is_empty() {
            return Err(PolicyError::Checkpoint(format!("{}: lacks tensors {:?}", out_dir.display(), &unmatched.missing[..unmatched.missing.len().min(5)])));
        }
        let opt_path = checkpoint::optimizer_path(out_dir);
        opt.load(&checkpoint::read_tensors(&opt_path, meta.format, has_head)?, &opt_path)?;
        start_step = meta.steps_done;
        init_from = meta.init_from.clone();
    }
    std::fs::create_dir_all(out_dir).map_err(|e| PolicyError::io(out_dir, e))?;
    let log_path = out_dir.join("train_log.jsonl");

    let t0 = Instant::now();
    let mut last = BTreeMap::new();
    let mut meta = CheckpointMeta {
        format: checkpoint::FORMAT,
        config: cfg.clone(),
        workspace,
        data: Some(info.clone()),
        steps_done: start_step,
        commit: options.commit.clone(),
        weights_crc32: String::new(),
        init_from: init_from.clone(),
        last_losses: None,
    };
    // Eq. 7's schedule: keypose terms alone, then the diffusion term joins (conditioned on
    // predicted keyposes); a method without a keypose head trains the diffuser throughout.
    let keypose_only_steps = keypose_only_steps(cfg, init_from.is_some());
    let save = |meta: &mut CheckpointMeta, policy: &Policy, opt: &AdamW| {
        checkpoint::save(out_dir, meta, |w, o| {
            policy.vs.save(w)?;
            opt.save(o)
        })
    };
    let denoiser_set = if cfg.training.denoiser_only && start_step < end { Some(DenoiserSet::build(cfg, &policy, &set)?) } else { None };
    let mut trainer = Trainer { cfg, policy: &policy, opt: &mut opt, set: &set, keypose_only_steps, denoiser_set: denoiser_set.as_ref() };
    for step in start_step..end {
        let parts = trainer.step(step, &mut Laps::off(), false)?;
        let done = step + 1;
        let is_log = done % cfg.training.log_every == 0 || done == end;
        let is_ckpt = done % cfg.training.checkpoint_every == 0 || done == end;
        if is_log {
            last = parts.iter().map(|(k, v)| (k.to_string(), v.double_value(&[]))).collect();
        }
        if is_ckpt {
            meta.steps_done = done;
            meta.last_losses = Some(last.clone());
            save(&mut meta, trainer.policy, trainer.opt)?;
        }
        if is_log {
            let report = Progress { step: done, steps: cfg.training.steps, losses: last.clone(), seconds: t0.elapsed().as_secs_f64(), checkpoint: is_ckpt };
            let line = serde_json::to_string(&report).expect("progress serialises");
            let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&log_path).map_err(|e| PolicyError::io(&log_path, e))?;
            writeln!(f, "{line}").map_err(|e| PolicyError::io(&log_path, e))?;
            if let Err(why) = progress(&report) {
                if !is_ckpt {
                    meta.steps_done = done;
                    meta.last_losses = Some(last.clone());
                    save(&mut meta, trainer.policy, trainer.opt)?;
                }
                return Err(PolicyError::Interrupted(format!("{why} (checkpoint saved at step {done})")));
            }
        }
    }
    Ok(TrainSummary {
        out_dir: out_dir.display().to_string(),
        steps_done: end.max(start_step),
        resumed_from: start_step,
        samples: set.len(),
        episodes: info.episodes,
        data_hash: info.hash,
        seconds: t0.elapsed().as_secs_f64(),
        last_losses: last,
        workspace,
        loaded_samples: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_share_draws_its_part_of_every_batch_from_the_samples_with_segments() {
        // 40 samples, every fourth with a segment (as with three keyframe views per keyframe)
        let with_segment: Vec<usize> = (0..40).step_by(4).collect();
        for step in 0..50 {
            let plain = shared_batch_indices(7, step, 8, 40, &with_segment, 0.0);
            assert_eq!(plain, batch_indices(7, step, 8, 40), "share 0 is the plain permutation");
            let shared = shared_batch_indices(7, step, 8, 40, &with_segment, 0.5);
            assert_eq!(shared.len(), 8);
            assert!(shared[..4].iter().all(|i| i % 4 == 0), "step {step}: {shared:?}");
            assert!(shared.iter().all(|&i| i < 40));
            assert_eq!(shared, shared_batch_indices(7, step, 8, 40, &with_segment, 0.5), "a function of the step");
        }
        // every sample with a segment comes once per pass over them (10 samples, 4 per batch)
        let seen: Vec<usize> = (0..5).flat_map(|s| shared_batch_indices(7, s, 8, 40, &with_segment, 0.5)[..4].to_vec()).collect();
        let mut first_pass = seen[..10].to_vec();
        first_pass.sort();
        assert_eq!(first_pass, with_segment);
        // nothing to mix when every sample, or none, has a segment
        let all: Vec<usize> = (0..40).collect();
        assert_eq!(shared_batch_indices(7, 3, 8, 40, &all, 0.5), batch_indices(7, 3, 8, 40));
        assert_eq!(shared_batch_indices(7, 3, 8, 40, &[], 0.5), batch_indices(7, 3, 8, 40));
        assert_eq!(shared_batch_indices(7, 3, 8, 40, &with_segment, 1.0).len(), 8);
    }
}
