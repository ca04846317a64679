//! The method-level API on top of the network: `Policy::load(dir)` and `act(observation)`
//! return the next keypose (xyz, quaternion wxyz, gripper) with timings per part.

use std::path::Path;
use std::time::Instant;

use tch::{nn, Device, Kind, Tensor};

use crate::act3d::{Act3d, KeyposeTimings, ObservationBatch};
use crate::workspace::Workspace;
use crate::denoiser::{decode_segments, Denoiser, SceneTokens};
use crate::checkpoint::{self, CheckpointMeta};
use crate::config::{Config, Method};
use crate::dataset::Sample;
use crate::error::PolicyError;
use crate::rng::Rng;

/// The farthest depth (m) and TCP coordinate an observation may hold: far beyond any scene.
pub const MAX_DEPTH_M: f32 = 100.0;

/// One observation, row-major buffers (ARCHITECTURE.md, "The Rust/Python boundary").
#[derive(Debug, Clone)]
pub struct Observation {
    pub ncam: usize,
    pub height: usize,
    pub width: usize,
    pub images: Vec<u8>,           // (ncam, H, W, 3)
    pub depth: Vec<f32>,           // (ncam, H, W) metres, 0 = no return
    pub intrinsics: Vec<f64>,      // (ncam, 3, 3)
    pub camera_to_world: Vec<f64>, // (ncam, 4, 4)
    pub proprio: [f64; 8],         // xyz, quaternion wxyz, gripper
    pub instruction: Vec<f32>,     // (L, D)
    pub instruction_shape: (usize, usize),
    pub instruction_mask: Vec<bool>, // (L,)
}

impl Observation {
    /// Check the observation against what the policy was built for.
    pub fn validate(&self, cfg: &Config) -> Result<(), PolicyError> {
        let bad = |m: String| Err(PolicyError::Input(m));
        let (n, h, w) = (self.ncam, self.height, self.width);
        if n != cfg.cameras.len() {
            return bad(format!("images: {n} cameras, but the policy reads {} ({})", cfg.cameras.len(), cfg.cameras.join(", ")));
        }
        if h as i64 != cfg.image_size || w as i64 != cfg.image_size {
            return bad(format!("images: {h}x{w} pixels, but the policy was built for {0}x{0}", cfg.image_size));
        }
        if self.images.len() != n * h * w * 3 || self.depth.len() != n * h * w {
            return bad(format!("images/depth: buffer sizes do not match ({n}, {h}, {w})"));
        }
        if self.intrinsics.len() != n * 9 || self.camera_to_world.len() != n * 16 {
            return bad(format!("intrinsics/camera_to_world: expected ({n}, 3, 3) and ({n}, 4, 4)"));
        }
        if let Some(i) = self.depth.iter().position(|v| !v.is_finite()) {
            return bad(format!("depth: non-finite value {} at flat index {i}; mark pixels without a return with 0", self.depth[i]));
        }
        if let Some(i) = self.depth.iter().position(|v| *v < 0.0) {
            return bad(format!("depth: negative value {} at flat index {i}", self.depth[i]));
        }
        if !self.depth.iter().any(|v| *v > 0.0) {
            return bad("depth: no pixel has a depth return; the scene cannot be lifted to 3D".into());
        }
        if let Some(i) = self.depth.iter().position(|v| *v > MAX_DEPTH_M) {
            return bad(format!("depth: {} m at flat index {i}, beyond {MAX_DEPTH_M} m; depth is in metres (mark no return with 0)", self.depth[i]));
        }
        // the checks unproject_depth makes: a pinhole matrix and a rigid camera pose per camera
        for (c, name) in cfg.cameras.iter().enumerate() {
            crate::geometry::camera_from_rows(&self.intrinsics, &self.camera_to_world, c)
                .map_err(|e| PolicyError::Input(format!("camera {c} ({name}): {e}")))?;
        }
        crate::geometry::check_finite("proprio", &self.proprio).map_err(|e| PolicyError::Input(e.to_string()))?;
        let qn: f64 = self.proprio[3..7].iter().map(|v| v * v).sum::<f64>().sqrt();
        if (qn - 1.0).abs() > 1e-3 {
            return bad(format!("proprio: quaternion (indices 3..7, wxyz) has norm {qn:.4}, expected 1"));
        }
        if !(-0.05..=1.05).contains(&self.proprio[7]) {
            return bad(format!("proprio: gripper (index 7) is {}, expected an openness in [0, 1]", self.proprio[7]));
        }
        if let Some(i) = self.proprio[..3].iter().position(|v| v.abs() > f64::from(MAX_DEPTH_M)) {
            return bad(format!("proprio: position coordinate {i} is {} m, beyond {MAX_DEPTH_M} m", self.proprio[i]));
        }
        let (l, d) = self.instruction_shape;
        if l as i64 != cfg.instruction_tokens || d as i64 != cfg.instruction_dim {
            return bad(format!(
                "instruction: tokens of shape ({l}, {d}), but the policy reads ({}, {}) from the frozen text encoder",
                cfg.instruction_tokens, cfg.instruction_dim
            ));
        }
        if self.instruction.len() != l * d || self.instruction_mask.len() != l {
            return bad("instruction: token buffer or mask does not match its shape".into());
        }
        if !self.instruction_mask.iter().any(|&m| m) {
            return bad("instruction_mask: no token is valid; encode the task instruction with harness.text".into());
        }
        if self.instruction.iter().any(|v| !v.is_finite()) {
            return bad("instruction: non-finite token features".into());
        }
        Ok(())
    }

    pub fn from_sample(s: &Sample, cfg: &Config) -> Result<Observation, PolicyError> {
        let idx = camera_indices(&s.cameras, cfg, &s.episode)?;
        let (h, w) = (s.height, s.width);
        let pick = |buf: &[u8], per: usize| idx.iter().flat_map(|&c| buf[c * per..(c + 1) * per].to_vec()).collect::<Vec<_>>();
        Ok(Observation {
            ncam: idx.len(),
            height: h,
            width: w,
            images: pick(&s.images, h * w * 3),
            depth: idx.iter().flat_map(|&c| s.depth[c * h * w..(c + 1) * h * w].to_vec()).collect(),
            intrinsics: idx.iter().flat_map(|&c| s.intrinsics[c * 9..(c + 1) * 9].to_vec()).collect(),
            camera_to_world: idx.iter().flat_map(|&c| s.camera_to_world[c * 16..(c + 1) * 16].to_vec()).collect(),
            proprio: s.proprio,
            instruction: s.instruction_tokens.clone(),
            instruction_shape: s.instruction_shape,
            instruction_mask: s.instruction_mask.clone(),
        })
    }
}

/// Positions of the config's cameras among a demo's cameras.
pub fn camera_indices(available: &[String], cfg: &Config, source: &str) -> Result<Vec<usize>, PolicyError> {
    cfg.cameras
        .iter()
        .map(|name| {
            available.iter().position(|c| c == name).ok_or_else(|| {
                PolicyError::Input(format!("{source}: has cameras [{}], the policy needs '{name}'", available.join(", ")))
            })
        })
        .collect()
}

/// Stack observations into a batch on a device.
pub fn batch(observations: &[&Observation], device: Device) -> ObservationBatch {
    let o0 = observations[0];
    let (b, c, h, w) = (observations.len() as i64, o0.ncam as i64, o0.height as i64, o0.width as i64);
    let (l, d) = (o0.instruction_shape.0 as i64, o0.instruction_shape.1 as i64);
    let cat_u8: Vec<u8> = observations.iter().flat_map(|o| o.images.iter().copied()).collect();
    let f32s = |f: &dyn Fn(&Observation) -> Vec<f32>| observations.iter().flat_map(|o| f(o)).collect::<Vec<f32>>();
    let t = |v: Vec<f32>, shape: &[i64]| Tensor::from_slice(&v).view(shape).to_device(device);
    let mask: Vec<bool> = observations.iter().flat_map(|o| o.instruction_mask.iter().copied()).collect();
    ObservationBatch {
        images: Tensor::from_slice(&cat_u8).view([b, c, h, w, 3]).to_device(device),
        depth: t(f32s(&|o| o.depth.clone()), &[b, c, h, w]),
        intrinsics: t(f32s(&|o| o.intrinsics.iter().map(|&v| v as f32).collect()), &[b, c, 3, 3]),
        camera_to_world: t(f32s(&|o| o.camera_to_world.iter().map(|&v| v as f32).collect()), &[b, c, 4, 4]),
        proprio: t(f32s(&|o| o.proprio.iter().map(|&v| v as f32).collect()), &[b, 8]),
        instruction: t(f32s(&|o| o.instruction.clone()), &[b, l, d]),
        instruction_mask: Tensor::from_slice(&mask).view([b, l]).to_device(device),
    }
}

/// A predicted keypose (and, for methods with a trajectory network, the segment from the
/// current pose to it) with the wall time of each part.
#[derive(Debug, Clone, serde::Serialize)]
pub struct KeyposeAction {
    pub position: [f64; 3],
    pub quaternion: [f64; 4],
    pub gripper: f64,
    /// S x 8 (xyz, quaternion wxyz, gripper); None for act3d_planner.
    pub segment: Option<Vec<[f64; 8]>>,
    /// Per ghost stage, its best ghost points (xyz) and their probabilities, best first;
    /// empty for a method without a keypose head.
    pub ghosts: Vec<GhostStageTop>,
    pub timings: KeyposeTimings,
    pub total_s: f64,
}

/// One ghost stage's best-scoring points of a prediction.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GhostStageTop {
    pub positions: Vec<[f64; 3]>,
    pub probabilities: Vec<f64>,
}

/// Row i of a (B, K, 3) position and (B, K) probability tensor pair.
fn stage_tops(tops: &[(Tensor, Tensor); 3], n: usize) -> Result<Vec<Vec<GhostStageTop>>, PolicyError> {
    let mut out = vec![Vec::new(); n];
    for (pos, prob) in tops {
        let k = prob.size()[1] as usize;
        let p = Vec::<f32>::try_from(pos.to_kind(Kind::Float).flatten(0, -1).to_device(Device::Cpu))?;
        let q = Vec::<f32>::try_from(prob.to_kind(Kind::Float).flatten(0, -1).to_device(Device::Cpu))?;
        for (i, row) in out.iter_mut().enumerate() {
            row.push(GhostStageTop {
                positions: (0..k).map(|j| std::array::from_fn(|c| p[(i * k + j) * 3 + c] as f64)).collect(),
                probabilities: (0..k).map(|j| q[i * k + j] as f64).collect(),
            });
        }
    }
    Ok(out)
}

/// The device the policy runs on: CUDA where present, else CPU.
pub fn default_device() -> Device {
    Device::cuda_if_available()
}

/// A keypose policy rebuilt from a checkpoint (or untrained, for benchmarks).
pub struct Policy {
    pub meta: CheckpointMeta,
    pub vs: nn::VarStore,
    pub model: Act3d,
    pub diffuser: Option<Denoiser>,
    /// Ghost points per stage at inference (config default; the paper uses 10 000+).
    pub inference_points: [i64; 3],
    rng: std::cell::RefCell<Rng>,
}

/// The random stream of inference sampling (training's streams are others).
const SAMPLING_STREAM: u64 = u64::MAX;

impl Policy {
    /// A freshly initialised network (seeded by the config's training seed).
    pub fn untrained(config: Config, workspace: Workspace, device: Device) -> Result<Policy, PolicyError> {
        config.validate()?;
        workspace.validate().map_err(|e| PolicyError::Input(format!("workspace: {e}")))?;
        tch::manual_seed(config.training.seed as i64);
        let vs = nn::VarStore::new(device);
        let model = Act3d::new(&vs.root(), &config);
        let diffuser = config.has_diffuser().then(|| Denoiser::new(&(vs.root() / checkpoint::DIFFUSER), &config));
        let inference_points = config.ghost.inference_points;
        let seed = config.training.seed;
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT,
            config,
            workspace,
            data: None,
            steps_done: 0,
            commit: None,
            weights_crc32: String::new(),
            init_from: None,
            last_losses: None,
        };
        Ok(Policy { meta, vs, model, diffuser, inference_points, rng: std::cell::RefCell::new(Rng::new(seed, SAMPLING_STREAM)) })
    }

    pub fn load(dir: &Path) -> Result<Policy, PolicyError> {
        let meta = checkpoint::load_meta(dir)?;
        let mut policy = Policy::untrained(meta.config.clone(), meta.workspace, default_device())?;
        let file = checkpoint::weights_path(dir);
        let tensors = checkpoint::read_tensors(&file, meta.format, meta.config.has_keypose_head())?;
        let fit = |e: PolicyError| PolicyError::Checkpoint(format!("{}: weights do not fit the config's architecture ({e})", dir.display()));
        let unmatched = checkpoint::copy_into(&policy.vs, &tensors).map_err(fit)?;
        // a file with tensors the network lacks (e.g. another method's weights copied into
        // this folder) is not this checkpoint's
        if !unmatched.extra.is_empty() {
            return Err(PolicyError::Checkpoint(format!(
                "{}: holds {} tensors a {} network does not have (e.g. {:?}): the weights are another method's",
                file.display(),
                unmatched.extra.len(),
                policy.config().method,
                &unmatched.extra[..unmatched.extra.len().min(3)]
            )));
        }
        if !unmatched.missing.is_empty() {
            return Err(fit(PolicyError::Checkpoint(format!(
                "it lacks {} of the network's tensors, e.g. {:?}",
                unmatched.missing.len(),
                &unmatched.missing[..unmatched.missing.len().min(3)]
            ))));
        }
        policy.meta = meta;
        Ok(policy)
    }

    pub fn config(&self) -> &Config {
        &self.meta.config
    }

    pub fn set_inference_points(&mut self, points: [i64; 3]) -> Result<(), PolicyError> {
        if points.iter().any(|&n| n <= 0 || n > crate::config::limits::GHOST_POINTS) {
            return Err(PolicyError::Input(format!(
                "ghost_points: every stage needs 1 to {} points, got {points:?}",
                crate::config::limits::GHOST_POINTS
            )));
        }
        self.inference_points = points;
        Ok(())
    }

    /// The denoiser's sampler at inference: None for the paper's DDPM over all K steps,
    /// Some(n) for n deterministic DDIM steps (2..=K). The same weights either way.
    pub fn set_sampling_steps(&mut self, steps: Option<i64>) -> Result<(), PolicyError> {
        let Some(d) = self.diffuser.as_mut() else {
            return Err(PolicyError::Input(format!("sampling_steps: a {} checkpoint has no denoiser", self.meta.config.method)));
        };
        let mut cfg = self.meta.config.clone();
        let mut dc = cfg.diffuser.take().expect("a policy with a denoiser has its config");
        dc.sampler = if steps.is_some() { crate::config::Sampler::Ddim } else { crate::config::Sampler::Ddpm };
        dc.sampling_steps = steps;
        cfg.diffuser = Some(dc.clone());
        cfg.validate()?;
        d.cfg = dc;
        self.meta.config = cfg;
        Ok(())
    }

    /// Whether sampled segments are bent to their known ends (`diffuser.blend_ends`), an
    /// inference setting: the same weights either way.
    pub fn set_blend_ends(&mut self, on: bool) -> Result<(), PolicyError> {
        let Some(d) = self.diffuser.as_mut() else {
            return Err(PolicyError::Input(format!("blend_ends: a {} checkpoint has no denoiser", self.meta.config.method)));
        };
        d.cfg.blend_ends = on;
        self.meta.config.diffuser.as_mut().expect("a policy with a denoiser has its config").blend_ends = on;
        Ok(())
    }

    /// Keyposes of a batch of validated observations.
    pub fn predict(&self, observations: &[&Observation]) -> Result<(Vec<KeyposeAction>, KeyposeTimings), PolicyError> {
        for o in observations {
            o.validate(self.config())?;
        }
        let start = Instant::now();
        let cfg = self.config();
        let ws = self.meta.workspace;
        let n = observations.len();
        let (position, quaternion, gripper, segments, ghosts, timings) = tch::no_grad(|| -> Result<_, PolicyError> {
            let b = batch(observations, self.vs.device());
            let mut timings = KeyposeTimings::default();
            let t = Instant::now();
            let scene = self.model.encode(&b);
            let _ = scene.coarse.sum(Kind::Float).double_value(&[]); // finish the work before timing
            timings.encoder_s = t.elapsed().as_secs_f64();
            let mut rng = self.rng.borrow_mut();
            let mut ghosts = vec![Vec::new(); n];
            let keypose = if cfg.has_keypose_head() {
                let pred = self.model.predict(&mut rng, &scene, &ws, self.inference_points, &mut timings);
                ghosts = stage_tops(&pred.top_ghosts, n)?;
                Some(Tensor::cat(&[pred.position, pred.quaternion, pred.gripper.unsqueeze(1)], 1))
            } else {
                None
            };
            let segments = match &self.diffuser {
                None => None,
                Some(d) => {
                    let t = Instant::now();
                    let ctx = d.context(&SceneTokens::of(&scene), keypose.as_ref(), &ws);
                    let known = d.known_ends(&b.proprio, keypose.as_ref(), &ws);
                    let (x0, grip) = d.sample(&mut rng, &ctx, cfg.method == Method::Act3dRegression, &known);
                    let mut segs = decode_segments(&x0, &grip, &known.frame, &ws)?;
                    if d.cfg.blend_ends {
                        segs = blend_ends(segs, &b.proprio, keypose.as_ref())?;
                    }
                    timings.denoising_s = t.elapsed().as_secs_f64();
                    if let Some(k) = &keypose {
                        // the last waypoint's gripper comes from the keypose head (MODEL.md)
                        let g = Vec::<f32>::try_from(k.select(1, 7).to_device(Device::Cpu))?;
                        for (seg, gi) in segs.iter_mut().zip(g) {
                            if let Some(last) = seg.last_mut() {
                                last[7] = gi as f64;
                            }
                        }
                    }
                    Some(segs)
                }
            };
            let kp: Vec<[f64; 8]> = match &keypose {
                Some(k) => {
                    let v = Vec::<f32>::try_from(k.to_kind(Kind::Float).flatten(0, -1).to_device(Device::Cpu))?;
                    (0..n).map(|i| std::array::from_fn(|c| v[i * 8 + c] as f64)).collect()
                }
                // open-loop diffusion: the keypose is where the segment ends
                None => segments.as_ref().expect("a method without a keypose head has a diffuser").iter().map(|s| s[s.len() - 1]).collect(),
            };
            Ok((
                kp.iter().map(|k| [k[0], k[1], k[2]]).collect::<Vec<_>>(),
                kp.iter().map(|k| [k[3], k[4], k[5], k[6]]).collect::<Vec<_>>(),
                kp.iter().map(|k| k[7]).collect::<Vec<_>>(),
                segments,
                ghosts,
                timings,
            ))
        })?;
        let total_s = start.elapsed().as_secs_f64();
        let actions = (0..n)
            .map(|i| KeyposeAction {
                position: position[i],
                quaternion: quaternion[i],
                gripper: gripper[i],
                segment: segments.as_ref().map(|s| s[i].clone()),
                ghosts: ghosts[i].clone(),
                timings: timings.clone(),
                total_s,
            })
            .collect::<Vec<_>>();
        if actions.iter().any(|a| a.position.iter().chain(&a.quaternion).any(|v| !v.is_finite()) || !a.gripper.is_finite()) {
            return Err(PolicyError::Input("the network produced a non-finite keypose (damaged weights?)".into()));
        }
        Ok((actions, timings))
    }

    /// Restart the sampling stream (ghost points, diffusion noise) from `seed`: an episode
    /// that reseeds at its start gets the same actions whichever episodes ran before it
    /// in this process.
    pub fn reseed(&self, seed: u64) {
        *self.rng.borrow_mut() = Rng::new(seed, SAMPLING_STREAM);
    }

    pub fn act(&self, observation: &Observation) -> Result<KeyposeAction, PolicyError> {
        Ok(self.predict(&[observation])?.0.remove(0))
    }
}

/// Keypose error of one sample.
#[derive(Debug, Clone, serde::Serialize)]
pub struct KeyposeError {
    pub episode: String,
    pub start: usize,
    /// The sample's keyframe view (None: the recorded observation).
    pub view: Option<usize>,
    pub position_error_m: f64,
    /// Per ghost stage, the distance of its best point from the target (empty without a
    /// keypose head): which stage loses a keypose (stage 1 cannot be refined past the
    /// balls of stages 2-3).
    pub stage_position_errors_m: Vec<f64>,
    pub rotation_error_deg: f64,
    pub gripper_correct: bool,
}

/// The policy's action for every sample, predicted in batches.
fn predict_samples(policy: &Policy, samples: &[Sample], batch_size: usize) -> Result<Vec<KeyposeAction>, PolicyError> {
    let obs = samples.iter().map(|s| Observation::from_sample(s, policy.config())).collect::<Result<Vec<_>, _>>()?;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in obs.chunks(batch_size.max(1)) {
        let refs: Vec<&Observation> = chunk.iter().collect();
        out.extend(policy.predict(&refs)?.0);
    }
    Ok(out)
}

fn keypose_error(a: &KeyposeAction, s: &Sample) -> KeyposeError {
    let k = s.keypose;
    let dot = (0..4).map(|i| a.quaternion[i] * k[3 + i]).sum::<f64>().abs().min(1.0);
    KeyposeError {
        episode: s.episode.clone(),
        start: s.start,
        view: s.view,
        position_error_m: position_distance(&a.position, &k),
        stage_position_errors_m: a.ghosts.iter().filter_map(|g| g.positions.first()).map(|p| position_distance(p, &k)).collect(),
        rotation_error_deg: (2.0 * dot.acos()).to_degrees(),
        gripper_correct: (a.gripper > 0.5) == (k[7] > 0.5),
    }
}

/// How a predicted segment relates to the keypose and to the demos, for one sample.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SegmentError {
    pub episode: String,
    pub start: usize,
    /// Distance from the segment's last waypoint to the keypose it was conditioned on
    /// (the predicted keypose; for open-loop diffusion, the demo's keypose).
    pub end_to_keypose_m: f64,
    /// Mean waypoint distance to this sample's own demo segment.
    pub to_own_demo_m: f64,
    /// Mean waypoint distance to the nearest demo segment of the whole dataset.
    pub to_nearest_demo_m: f64,
    /// Whether the segment is a path at all: its longest step between waypoints (a demo's
    /// steps a few mm to cm at 10 Hz; an untrained denoiser's jump tens of cm), and its
    /// path length over its own demo segment's.
    pub max_step_m: f64,
    pub path_length_ratio: f64,
    /// The largest turn between consecutive waypoints (degrees; at 10 Hz, 14.3 degrees is
    /// the Panda's 2.5 rad/s), whether it is the step off the start or onto the end (the
    /// waypoints inpainting holds), and the largest turn of its own demo segment.
    pub max_turn_deg: f64,
    pub max_turn_at_ends: bool,
    pub demo_max_turn_deg: f64,
}

/// The distance (m) between the positions (first three values) of two poses.
fn position_distance(a: &[f64], b: &[f64]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// Position steps between consecutive waypoints (m).
fn steps(seg: &[[f64; 8]]) -> impl Iterator<Item = f64> + '_ {
    seg.windows(2).map(|w| position_distance(&w[0], &w[1]))
}

/// Turns between consecutive waypoints (degrees): the angle of the relative rotation of
/// their quaternions (wxyz, values 3..7).
fn turns(seg: &[[f64; 8]]) -> impl Iterator<Item = f64> + '_ {
    seg.windows(2).map(|w| {
        let dot: f64 = (3..7).map(|i| w[0][i] * w[1][i]).sum();
        2.0 * dot.abs().min(1.0).acos().to_degrees()
    })
}

/// The largest value of `values` and its index (0 for none).
fn arg_max(values: impl Iterator<Item = f64>) -> (usize, f64) {
    values.enumerate().fold((0, 0.0), |best, (i, v)| if v > best.1 { (i, v) } else { best })
}

fn mean_distance(a: &[[f64; 8]], b: &[[f64; 8]]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(p, q)| position_distance(p, q)).sum();
    d / a.len().max(1) as f64
}

/// Segments bent to start at `current` (B, 8) and, when given, end at `keypose` (B, 8)
/// (`diffuser.blend_ends`): each segment's first (and, with a keypose, last) waypoint is
/// first replaced by its neighbour, so the offsets spread are those between the interior and
/// the ends.
fn blend_ends(segs: Vec<Vec<[f64; 8]>>, current: &Tensor, keypose: Option<&Tensor>) -> Result<Vec<Vec<[f64; 8]>>, PolicyError> {
    let (b, s) = (segs.len(), segs.first().map_or(0, |x| x.len()));
    if s < 4 {
        return Ok(segs);
    }
    let mut flat = Vec::with_capacity(b * s * 8);
    for seg in &segs {
        for (i, w) in seg.iter().enumerate() {
            let from = if i == 0 {
                &seg[1]
            } else if i == s - 1 && keypose.is_some() {
                &seg[s - 2]
            } else {
                w
            };
            flat.extend(from.iter().map(|&v| v as f32));
        }
    }
    let t = Tensor::from_slice(&flat).view([b as i64, s as i64, 8]);
    let cpu = |x: &Tensor| x.to_kind(Kind::Float).to_device(Device::Cpu);
    let bent = crate::augment::retarget_segments(&t, Some(&cpu(current)), keypose.map(cpu).as_ref());
    let v = Vec::<f32>::try_from(bent.flatten(0, -1))?;
    Ok((0..b)
        .map(|i| {
            (0..s)
                .map(|j| {
                    let mut w: [f64; 8] = std::array::from_fn(|c| v[(i * s + j) * 8 + c] as f64);
                    w[7] = segs[i][j][7]; // the sampled gripper, waypoint for waypoint
                    w
                })
                .collect()
        })
        .collect())
}

fn segment_error(a: &KeyposeAction, s: &Sample, samples: &[Sample], has_keypose_head: bool) -> Option<SegmentError> {
    let seg = a.segment.as_ref()?;
    let last = seg[seg.len() - 1];
    let k = if has_keypose_head { a.position } else { [s.keypose[0], s.keypose[1], s.keypose[2]] };
    let (max_turn_from, max_turn_deg) = arg_max(turns(seg));
    Some(SegmentError {
        episode: s.episode.clone(),
        start: s.start,
        end_to_keypose_m: position_distance(&last, &k),
        to_own_demo_m: mean_distance(seg, &s.segment),
        to_nearest_demo_m: samples.iter().map(|d| mean_distance(seg, &d.segment)).fold(f64::INFINITY, f64::min),
        max_step_m: steps(seg).fold(0.0, f64::max),
        // a demo segment that stays put (a grip in place) has no length to compare with
        path_length_ratio: steps(seg).sum::<f64>() / steps(&s.segment).sum::<f64>().max(1e-3),
        max_turn_deg,
        max_turn_at_ends: max_turn_from == 0 || max_turn_from + 2 == seg.len(),
        demo_max_turn_deg: arg_max(turns(&s.segment)).1,
    })
}

/// Open-loop errors of a policy on every sample, from one prediction pass: keypose errors,
/// and segment errors for methods with a trajectory network (None for act3d_planner), on
/// the recorded samples only (a keyframe view's segment is not a path from its state).
pub fn open_loop_errors(policy: &Policy, samples: &[Sample], batch_size: usize) -> Result<(Vec<KeyposeError>, Option<Vec<SegmentError>>), PolicyError> {
    let actions = predict_samples(policy, samples, batch_size)?;
    let keyposes = actions.iter().zip(samples).map(|(a, s)| keypose_error(a, s)).collect();
    let head = policy.config().has_keypose_head();
    let recorded: Vec<Sample> = samples.iter().filter(|s| s.view.is_none()).cloned().collect();
    let segments = policy.diffuser.as_ref().map(|_| {
        actions.iter().zip(samples).filter(|(_, s)| s.view.is_none()).filter_map(|(a, s)| segment_error(a, s, &recorded, head)).collect()
    });
    Ok((keyposes, segments))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        Config::preset("smoke", "act3d_planner").unwrap()
    }

    fn ws() -> Workspace {
        Workspace { min: [-0.3, -0.4, 0.0], max: [0.4, 0.4, 0.6] }
    }

    fn variables(vs: &nn::VarStore) -> BTreeMap<String, Vec<u8>> {
        vs.variables()
            .into_iter()
            .map(|(n, t)| {
                let bytes: Vec<f32> = Vec::try_from(t.flatten(0, -1)).unwrap();
                (n, bytes.iter().flat_map(|v| v.to_le_bytes()).collect())
            })
            .collect()
    }

    use std::collections::BTreeMap;

    #[test]
    fn checkpoint_round_trips_bit_for_bit_and_an_interrupted_write_keeps_the_old_one() {
        let dir = std::env::temp_dir().join(format!("ckpt-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let p = Policy::untrained(tiny(), ws(), Device::Cpu).unwrap();
        let mut meta = p.meta.clone();
        meta.steps_done = 7;
        checkpoint::save(&dir, &mut meta, |w, _o| Ok(p.vs.save(w)?)).unwrap();
        let q = Policy::load(&dir).unwrap();
        assert_eq!(variables(&p.vs), variables(&q.vs));
        assert_eq!(q.meta.steps_done, 7);
        assert_eq!(q.meta.workspace, ws());
        // a write that died before config.next.json: the old checkpoint loads, and loading
        // leaves the folder as it was (the next save overwrites the half-written file)
        std::fs::write(dir.join("model.next.safetensors"), b"half a file").unwrap();
        assert_eq!(Policy::load(&dir).unwrap().meta.steps_done, 7);
        assert_eq!(std::fs::read(dir.join("model.next.safetensors")).unwrap(), b"half a file");
        checkpoint::save(&dir, &mut meta, |w, _o| Ok(p.vs.save(w)?)).unwrap();
        assert!(!dir.join("model.next.safetensors").exists());
        assert_eq!(Policy::load(&dir).unwrap().meta.steps_done, 7);
        // a damaged weights file is named
        std::fs::write(dir.join(checkpoint::WEIGHTS), b"garbage").unwrap();
        let e = Policy::load(&dir).err().unwrap().to_string();
        assert!(e.contains("CRC32"), "{e}");
        assert!(Policy::load(Path::new("/nonexistent/ckpt")).err().unwrap().to_string().contains("harness train"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A format-1 checkpoint of `p` (crate::checkpoint's module docs): the encoder's and the
    /// keypose head's tensors at the root, and for a method without a keypose head the
    /// untrained head that format carried (`extra_head`: an act3d_planner policy's).
    fn save_format1(p: &Policy, dir: &Path, extra_head: Option<&Policy>) {
        let root_name = |n: &str| n.strip_prefix("encoder.").or_else(|| n.strip_prefix("keypose.")).unwrap_or(n).to_string();
        let mut named: Vec<(String, Tensor)> = p.vs.variables().into_iter().map(|(n, t)| (root_name(&n), t)).collect();
        if let Some(h) = extra_head {
            named.extend(h.vs.variables().into_iter().filter(|(n, _)| n.starts_with("keypose.")).map(|(n, t)| (root_name(&n), t)));
        }
        let mut meta = p.meta.clone();
        meta.format = 1;
        checkpoint::save(dir, &mut meta, |w, _o| Ok(Tensor::write_safetensors(&named, w)?)).unwrap();
    }

    #[test]
    fn format_1_checkpoints_load_under_the_current_names_and_act_alike() {
        let head = Policy::untrained(tiny(), ws(), Device::Cpu).unwrap();
        for method in ["act3d_planner", "chained_diffuser", "openloop_diffusion"] {
            let dir = std::env::temp_dir().join(format!("ckpt-format1-{method}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let cfg = Config::preset("smoke", method).unwrap();
            let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
            let names: Vec<String> = p.vs.variables().into_keys().collect();
            assert!(names.iter().all(|n| ["encoder.", "keypose.", "diffuser."].iter().any(|g| n.starts_with(g))), "{names:?}");
            assert_eq!(names.iter().any(|n| n.starts_with("keypose.")), method != "openloop_diffusion", "{method}: a keypose head only where it trains");
            save_format1(&p, &dir, (method == "openloop_diffusion").then_some(&head));
            let q = Policy::load(&dir).unwrap();
            assert_eq!(variables(&p.vs), variables(&q.vs), "{method}");
            let o = synthetic_observation(&cfg);
            p.reseed(3);
            q.reseed(3);
            let (a, b) = (p.act(&o).unwrap(), q.act(&o).unwrap());
            assert_eq!((a.position, a.quaternion, a.gripper), (b.position, b.quaternion, b.gripper), "{method}");
            assert_eq!(a.segment, b.segment, "{method}");
            let _ = std::fs::remove_dir_all(&dir);
        }
        // a format this build does not know is named
        let dir = std::env::temp_dir().join(format!("ckpt-format9-{}", std::process::id()));
        let mut meta = head.meta.clone();
        meta.format = 9;
        checkpoint::save(&dir, &mut meta, |w, _o| Ok(head.vs.save(w)?)).unwrap();
        let e = Policy::load(&dir).err().unwrap().to_string();
        assert!(e.contains("format 9") && e.contains("newer build"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn synthetic_observation(cfg: &Config) -> Observation {
        let (n, s) = (cfg.cameras.len(), cfg.image_size as usize);
        let f = s as f64; // focal length: 90 degree field of view
        let mut c2w = Vec::new();
        for c in 0..n {
            // cameras 1 m above the table looking down, shifted along x
            let x = 0.2 * c as f64 - 0.2;
            c2w.extend_from_slice(&[1.0, 0.0, 0.0, x, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        }
        Observation {
            ncam: n,
            height: s,
            width: s,
            images: (0..n * s * s * 3).map(|i| (i % 251) as u8).collect(),
            depth: vec![1.0; n * s * s],
            intrinsics: (0..n).flat_map(|_| [f / 2.0, 0.0, f / 2.0, 0.0, f / 2.0, f / 2.0, 0.0, 0.0, 1.0]).collect(),
            camera_to_world: c2w,
            proprio: [0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0],
            instruction: vec![0.1; 32 * 384],
            instruction_shape: (32, 384),
            instruction_mask: (0..32).map(|i| i < 5).collect(),
        }
    }

    #[test]
    fn untrained_trajectory_networks_decode_valid_segments() {
        for (method, inpaint) in ["chained_diffuser", "act3d_regression", "openloop_diffusion"].iter().flat_map(|m| [(*m, false), (*m, true)]) {
            let mut cfg = Config::preset("smoke", method).unwrap();
            cfg.diffuser.as_mut().unwrap().inpaint_endpoints = inpaint;
            let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
            let o = synthetic_observation(&cfg);
            let a = p.act(&o).unwrap();
            let seg = a.segment.expect("a trajectory network gives a segment");
            if inpaint {
                // the known ends are held: the segment starts at the current pose and, with
                // a keypose head, ends on the keypose
                let near = |w: &[f64; 8], xyz: [f64; 3], q: [f64; 4]| {
                    let dq: f64 = (0..4).map(|c| w[3 + c] * q[c]).sum();
                    (0..3).all(|c| (w[c] - xyz[c]).abs() < 1e-4) && dq.abs() > 1.0 - 1e-5
                };
                let (p0, q0) = ([o.proprio[0], o.proprio[1], o.proprio[2]], [o.proprio[3], o.proprio[4], o.proprio[5], o.proprio[6]]);
                assert!(near(&seg[0], p0, q0), "{method}: starts at {:?}", seg[0]);
                if method != "openloop_diffusion" {
                    assert!(near(&seg[49], a.position, a.quaternion), "{method}: ends at {:?}, keypose {:?}", seg[49], a.position);
                }
            }
            assert_eq!(seg.len(), 50, "{method}");
            for (i, w) in seg.iter().enumerate() {
                assert!(w.iter().all(|v| v.is_finite()), "{method} waypoint {i}: {w:?}");
                let n: f64 = w[3..7].iter().map(|v| v * v).sum();
                assert!((n - 1.0).abs() < 1e-6, "{method} waypoint {i}: quaternion norm {n}");
                assert!((0.0..=1.0).contains(&w[7]));
                if i > 0 {
                    let d: f64 = (3..7).map(|c| w[c] * seg[i - 1][c]).sum();
                    assert!(d >= 0.0, "{method}: hemisphere flip at {i}");
                }
            }
            if method != "openloop_diffusion" {
                assert_eq!(seg[49][7], a.gripper, "{method}: last gripper from the keypose head");
            }
            assert!(a.timings.denoising_s > 0.0);
        }
        assert!(Policy::untrained(Config::preset("smoke", "act3d_planner").unwrap(), ws(), Device::Cpu).unwrap().diffuser.is_none());
    }

    #[test]
    fn blended_segments_meet_their_ends_without_a_jump() {
        let step = |a: &[f64; 8], b: &[f64; 8]| (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>().sqrt();
        for method in ["chained_diffuser", "openloop_diffusion"] {
            let mut cfg = Config::preset("smoke", method).unwrap();
            cfg.diffuser.as_mut().unwrap().inpaint_endpoints = true;
            let mut p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
            let o = synthetic_observation(&cfg);
            p.reseed(3);
            let held = p.act(&o).unwrap();
            p.set_blend_ends(true).unwrap();
            assert!(p.config().diffuser.as_ref().unwrap().blend_ends);
            p.reseed(3);
            let bent = p.act(&o).unwrap();
            let (h, b) = (held.segment.unwrap(), bent.segment.unwrap());
            assert_eq!(held.position, bent.position, "{method}: the keypose is not touched");
            // the same ends: the current pose, and with a keypose head the keypose
            assert!(step(&b[0], &h[0]) < 1e-5, "{method}: starts at {:?}, not {:?}", b[0], h[0]);
            let last = if method == "chained_diffuser" { 1e-5 } else { f64::INFINITY };
            assert!(step(&b[49], &h[49]) < last, "{method}: ends at {:?}", b[49]);
            // an untrained interior is far from the held start: held, the first step jumps there;
            // bent, it moves 1/49 of the way plus the interior's own step
            let offset = step(&h[1], &h[0]);
            assert!(offset > 0.02, "{method}: the untrained interior sits at the start ({offset} m): no test");
            assert!(step(&b[1], &b[0]) < step(&h[2], &h[1]) + offset / 49.0 + 1e-4 + if method == "chained_diffuser" { step(&h[49], &h[48]) / 49.0 } else { 0.0 },
                    "{method}: bent first step {} m against the held jump {offset} m", step(&b[1], &b[0]));
            for (i, w) in b.iter().enumerate() {
                let n: f64 = w[3..7].iter().map(|v| v * v).sum();
                assert!(w.iter().all(|v| v.is_finite()) && (n - 1.0).abs() < 1e-5, "{method} waypoint {i}: {w:?}");
                assert_eq!(w[7], h[i][7], "{method} waypoint {i}: the sampled gripper");
            }
        }
        let mut keypose_only = Policy::untrained(Config::preset("smoke", "act3d_planner").unwrap(), ws(), Device::Cpu).unwrap();
        assert!(keypose_only.set_blend_ends(true).unwrap_err().to_string().contains("no denoiser"));
    }

    #[test]
    fn language_layers_make_the_visual_tokens_read_the_instruction() {
        let mut cfg = tiny();
        let o = synthetic_observation(&cfg);
        let mut other = o.clone();
        other.instruction = (0..32 * 384).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect();
        let plain = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let scene = plain.model.encode(&batch(&[&o], Device::Cpu));
        let same = plain.model.read_against_instruction(scene.coarse.shallow_clone(), &scene);
        assert!(same.equal(&scene.coarse), "no language layers: the visual tokens pass as they are");
        cfg.ghost.language_layers = 2;
        let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let names: Vec<String> = p.vs.variables().into_keys().filter(|n| n.starts_with("keypose.language.")).collect();
        assert!(names.iter().any(|n| n.starts_with("keypose.language.1.")) && !names.iter().any(|n| n.starts_with("keypose.language.2.")), "{names:?}");
        let read = |obs: &Observation| {
            let scene = p.model.encode(&batch(&[obs], Device::Cpu));
            p.model.read_against_instruction(scene.coarse.shallow_clone(), &scene)
        };
        let (a, b) = (read(&o), read(&other));
        assert_eq!(a.size(), scene.coarse.size());
        assert!(crate::test_util::max_abs(&(&a - &b)) > 1e-3, "the visual tokens do not depend on the instruction");
        let act = p.act(&o).unwrap();
        assert!(ws().contains(act.position));
        cfg.ghost.language_layers = -1;
        assert!(cfg.validate().unwrap_err().to_string().contains("ghost.language_layers"));
    }

    #[test]
    fn a_keypose_only_sample_leaves_the_segment_loss_untouched() {
        // weights 0 (a keyframe view's sample): its segment does not enter the denoiser's loss
        let cfg = Config::preset("smoke", "chained_diffuser").unwrap();
        let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let o = synthetic_observation(&cfg);
        let scene = p.model.encode(&batch(&[&o, &o], Device::Cpu));
        let d = p.diffuser.as_ref().unwrap();
        let ctx = d.context(&SceneTokens::of(&scene), None, &ws());
        let s = cfg.diffuser.as_ref().unwrap().segment_length;
        let seg = |shift: f64| {
            let rows: Vec<f32> = (0..s).flat_map(|i| [0.1 + 0.01 * i as f32, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0]).collect();
            let a = Tensor::from_slice(&rows).view([1, s, 8]);
            Tensor::cat(&[a.shallow_clone(), a + shift], 0)
        };
        let loss = |segment: &Tensor, w: [f32; 2]| {
            let (mse, grip) = d.loss(&mut Rng::new(3, 0), &ctx, segment, &Tensor::from_slice(&w), &ws(), false);
            (mse.double_value(&[]), grip.double_value(&[]))
        };
        let (a, b) = (seg(0.0), seg(0.05));
        assert_eq!(loss(&a, [1.0, 0.0]), loss(&b, [1.0, 0.0]), "a weight-0 sample's segment changed the loss");
        assert_ne!(loss(&a, [1.0, 1.0]), loss(&b, [1.0, 1.0]));
        assert_eq!(loss(&a, [0.0, 0.0]), (0.0, 0.0));
    }

    #[test]
    fn untrained_act_gives_a_valid_keypose_in_the_workspace_and_bad_inputs_are_named() {
        let cfg = tiny();
        let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let o = synthetic_observation(&cfg);
        let a = p.act(&o).unwrap();
        assert!(ws().contains(a.position));
        let qn: f64 = a.quaternion.iter().map(|v| v * v).sum();
        assert!((qn - 1.0).abs() < 1e-5 && a.quaternion[0] >= 0.0);
        assert!((0.0..=1.0).contains(&a.gripper));
        // each stage's best ghost points, best first; the keypose is the last stage's best
        assert_eq!(a.ghosts.len(), 3);
        for g in &a.ghosts {
            assert!(!g.positions.is_empty() && g.positions.len() == g.probabilities.len());
            assert!(g.probabilities.windows(2).all(|w| w[0] >= w[1]) && g.probabilities.iter().sum::<f64>() <= 1.0 + 1e-6);
        }
        let best = a.ghosts[2].positions[0];
        assert!((0..3).all(|c| (best[c] - a.position[c]).abs() < 1e-6), "{best:?} vs {:?}", a.position);
        let mut bad = o.clone();
        bad.depth[17] = f32::NAN;
        assert!(p.act(&bad).err().unwrap().to_string().contains("depth: non-finite"));
        let mut bad = o.clone();
        bad.ncam = 2;
        assert!(p.act(&bad).err().unwrap().to_string().contains("2 cameras"));
        let mut bad = o.clone();
        bad.instruction_mask = vec![false; 32];
        assert!(p.act(&bad).err().unwrap().to_string().contains("instruction_mask"));
    }

    #[test]
    fn reseeding_repeats_the_sampling_whatever_ran_before() {
        let cfg = Config::preset("smoke", "chained_diffuser").unwrap();
        let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let o = synthetic_observation(&cfg);
        p.reseed(7);
        let first = p.act(&o).unwrap();
        let other = p.act(&o).unwrap(); // the stream moved on: other ghost points, other noise
        assert_ne!(first.segment, other.segment);
        p.reseed(7);
        let again = p.act(&o).unwrap();
        assert_eq!((first.position, first.segment), (again.position, again.segment));
    }

    #[test]
    fn ddim_sampling_on_the_same_weights_gives_valid_segments_and_bad_steps_are_named() {
        let mut cfg = Config::preset("smoke", "chained_diffuser").unwrap();
        cfg.diffuser.as_mut().unwrap().inpaint_endpoints = true;
        let mut p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let o = synthetic_observation(&cfg);
        p.reseed(3);
        let ddpm = p.act(&o).unwrap();
        p.set_sampling_steps(Some(5)).unwrap();
        assert_eq!(p.config().diffuser.as_ref().unwrap().sampler, crate::config::Sampler::Ddim);
        p.reseed(3);
        let ddim = p.act(&o).unwrap();
        assert_eq!(ddpm.position, ddim.position, "the keypose head is untouched");
        let (a, b) = (ddpm.segment.unwrap(), ddim.segment.unwrap());
        assert_ne!(a, b);
        assert_eq!(b.len(), 50);
        for w in &b {
            let n: f64 = w[3..7].iter().map(|v| v * v).sum();
            assert!(w.iter().all(|v| v.is_finite()) && (n - 1.0).abs() < 1e-6, "{w:?}");
        }
        assert!((0..3).all(|c| (b[49][c] - ddim.position[c]).abs() < 1e-4), "the held end: {:?} vs {:?}", b[49], ddim.position);
        p.set_sampling_steps(None).unwrap();
        p.reseed(3);
        assert_eq!(p.act(&o).unwrap().segment.unwrap(), a, "back to DDPM");
        let k = cfg.diffuser.as_ref().unwrap().denoising_steps;
        for bad in [1, k + 1] {
            let e = p.set_sampling_steps(Some(bad)).err().unwrap().to_string();
            assert!(e.contains("sampling_steps") && e.contains(&format!("2..={k}")), "{e}");
        }
        let mut keypose_only = Policy::untrained(Config::preset("smoke", "act3d_planner").unwrap(), ws(), Device::Cpu).unwrap();
        assert!(keypose_only.set_sampling_steps(Some(5)).err().unwrap().to_string().contains("no denoiser"));
    }

    #[test]
    fn a_line_frame_denoiser_samples_segments_from_the_current_pose_to_the_keypose_and_trains() {
        let mut cfg = Config::preset("smoke", "chained_diffuser").unwrap();
        let d = cfg.diffuser.as_mut().unwrap();
        d.position_frame = crate::config::PositionFrame::Line;
        d.inpaint_endpoints = false;
        assert!(cfg.validate().unwrap_err().to_string().contains("inpaint_endpoints"));
        cfg.diffuser.as_mut().unwrap().inpaint_endpoints = true;
        cfg.validate().unwrap();
        let mut open_loop = Config::preset("smoke", "openloop_diffusion").unwrap();
        let d = open_loop.diffuser.as_mut().unwrap();
        (d.position_frame, d.inpaint_endpoints) = (crate::config::PositionFrame::Line, true);
        assert!(open_loop.validate().unwrap_err().to_string().contains("keypose head"));
        let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
        let o = synthetic_observation(&cfg);
        p.reseed(3);
        let a = p.act(&o).unwrap();
        let seg = a.segment.unwrap();
        assert_eq!(seg.len(), 50);
        for w in &seg {
            let n: f64 = w[3..7].iter().map(|v| v * v).sum();
            assert!(w.iter().all(|v| v.is_finite()) && (n - 1.0).abs() < 1e-6, "{w:?}");
        }
        assert!((0..3).all(|c| (seg[0][c] - o.proprio[c]).abs() < 1e-4), "the held start: {:?} vs {:?}", seg[0], o.proprio);
        assert!((0..3).all(|c| (seg[49][c] - a.position[c]).abs() < 1e-4), "the held end: {:?} vs {:?}", seg[49], a.position);
        // its loss on a segment is finite and trains the denoiser
        let d = p.diffuser.as_ref().unwrap();
        let scene = p.model.encode(&batch(&[&o], Device::Cpu));
        let k = Tensor::from_slice(&seg[49].map(|v| v as f32)).view([1, 8]);
        let ctx = d.context(&SceneTokens::of(&scene), Some(&k), &ws());
        let segment = Tensor::from_slice(&seg.iter().flat_map(|w| w.map(|v| v as f32)).collect::<Vec<_>>()).view([1, 50, 8]);
        let (mse, grip) = d.loss(&mut Rng::new(3, 0), &ctx, &segment, &Tensor::ones([1], (Kind::Float, Device::Cpu)), &ws(), false);
        assert!(mse.double_value(&[]).is_finite() && mse.double_value(&[]) > 0.0 && grip.double_value(&[]).is_finite());
        assert!(mse.requires_grad());
    }

    #[test]
    fn coarse_tokens_at_stride_4_are_four_times_as_many_and_the_policy_acts() {
        let mut cfg = tiny();
        let o = synthetic_observation(&cfg);
        let tokens = |cfg: &Config| {
            let p = Policy::untrained(cfg.clone(), ws(), Device::Cpu).unwrap();
            let scene = p.model.encode(&batch(&[&o], Device::Cpu));
            assert!(ws().contains(p.act(&o).unwrap().position));
            (scene.coarse.size()[1], scene.coarse_xyz.size()[1])
        };
        let (n8, x8) = tokens(&cfg);
        cfg.coarse_stride = 4;
        assert_eq!(tokens(&cfg), (4 * n8, 4 * x8));
        assert_eq!(n8, cfg.cameras.len() as i64 * (cfg.image_size / 8).pow(2));
    }
}
