//! The dataset reader: a folder of MCAP episode files (written by `harness demos record`,
//! schemas in harness/mcap_schemas.py) into training samples. Every record is validated;
//! a truncated or malformed file is reported by name and byte offset, never a panic.
//!
//! A sample (MODEL.md, "Training"): the observation at keyframe k_i, the proprio at k_i,
//! the target keypose at k_{i+1}, and the dense segment k_i..k_{i+1} resampled to S poses.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use base64::Engine;
use nalgebra::{Quaternion, UnitQuaternion};
use serde::Deserialize;

pub const SEGMENT_LENGTH: usize = 50;
const TOPIC_EPISODE: &str = "/episode";
const TOPIC_ROBOT_STATE: &str = "/robot_state";
const TOPIC_KEYFRAMES: &str = "/keyframes";
const TOPIC_INSTRUCTION: &str = "/instruction";
const TOPIC_END: &str = "/episode_end";
const TOPIC_VIEW_STATE: &str = "/keyframe_view/state";
const CAMERA_GROUP: &str = "camera";
const VIEW_GROUP: &str = "keyframe_view";

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: cannot read ({source})")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: truncated or not an MCAP file: {what} (file is {len} bytes); re-record it")]
    Truncated { path: PathBuf, what: String, len: usize },
    #[error("{path}: malformed record at byte offset {offset}: {what}")]
    Malformed { path: PathBuf, offset: u64, what: String },
    #[error("{path}: {what}")]
    Invalid { path: PathBuf, what: String },
    #[error("{0}: no .mcap episode files")]
    Empty(PathBuf),
}

#[derive(Deserialize)]
struct EpisodeKey {
    task: String,
    variation: i64,
    seed: i64,
    control_freq: f64,
    cameras: Vec<String>,
}

#[derive(Deserialize)]
struct RobotState {
    step: usize,
    tcp_pose: Vec<f64>,
    gripper_target: f64,
}

/// A perturbed arm state rendered at a keyframe (`harness demos record --keyframe-views`).
#[derive(Deserialize)]
struct ViewState {
    step: usize,
    view: usize,
    tcp_pose: Vec<f64>,
    gripper_target: f64,
}

#[derive(Deserialize)]
struct Keyframes {
    indices: Vec<usize>,
}

#[derive(Deserialize)]
struct Instruction {
    tokens: usize,
    features: usize,
    token_features: String,
    mask: Vec<bool>,
}

#[derive(Deserialize)]
struct RawImage {
    width: usize,
    height: usize,
    encoding: String,
    data: String,
}

#[derive(Deserialize)]
struct Calibration {
    #[serde(rename = "K")]
    k: Vec<f64>,
}

#[derive(Deserialize)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Deserialize)]
struct Xyzw {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Deserialize)]
struct PoseBody {
    position: Xyz,
    orientation: Xyzw,
}

#[derive(Deserialize)]
struct PoseInFrame {
    pose: PoseBody,
}

#[derive(Default)]
struct CameraFrame {
    image: Option<RawImage>,
    depth: Option<RawImage>,
    calibration: Option<Calibration>,
    pose: Option<PoseInFrame>,
}

/// One parsed episode file.
pub struct Episode {
    pub path: PathBuf,
    pub task: String,
    pub variation: i64,
    pub seed: i64,
    pub cameras: Vec<String>,
    pub tcp_pose: Vec<[f64; 7]>,
    pub gripper_target: Vec<f64>,
    pub keyframes: Vec<usize>,
    pub instruction_tokens: Vec<f32>,
    pub instruction_shape: (usize, usize),
    pub instruction_mask: Vec<bool>,
    control_freq: f64,
    frames: BTreeMap<u64, BTreeMap<String, CameraFrame>>,
    /// Keyframe views (sorted by step, then view) and their camera frames, keyed by log time.
    views: Vec<ViewState>,
    view_frames: BTreeMap<u64, BTreeMap<String, CameraFrame>>,
}

/// One training sample; arrays are row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub episode: String,
    /// Camera names, in the order of the camera arrays.
    pub cameras: Vec<String>,
    pub start: usize,
    pub end: usize,
    pub height: usize,
    pub width: usize,
    pub images: Vec<u8>,           // (ncam, H, W, 3)
    pub depth: Vec<f32>,           // (ncam, H, W)
    pub intrinsics: Vec<f64>,      // (ncam, 3, 3)
    pub camera_to_world: Vec<f64>, // (ncam, 4, 4)
    pub proprio: [f64; 8],
    pub keypose: [f64; 8],
    pub segment: Vec<[f64; 8]>, // (S, 8)
    pub instruction_tokens: Vec<f32>,
    pub instruction_shape: (usize, usize),
    pub instruction_mask: Vec<bool>,
    /// None: the recorded observation at `start`; Some(j): keyframe view j of it (a perturbed
    /// arm state with the same target keypose).
    pub view: Option<usize>,
    /// Train the keypose head only: a view's segment is the recorded one, never executed from its state.
    pub keypose_only: bool,
}

fn step_ns(step: usize, freq: f64) -> u64 {
    (step as f64 * 1e9 / freq).round() as u64
}

/// The log time of keyframe view `view` of the keyframe at `step` (harness/mcap_schemas.py, view_ns).
fn view_ns(step: usize, view: usize, freq: f64) -> u64 {
    step_ns(step, freq) + view as u64 + 1
}

fn decode_b64(path: &Path, what: &str, text: &str) -> Result<Vec<u8>, DatasetError> {
    base64::engine::general_purpose::STANDARD
        .decode(text)
        .map_err(|e| DatasetError::Invalid { path: path.into(), what: format!("{what}: bad base64 ({e})") })
}

fn parse<T: for<'de> Deserialize<'de>>(path: &Path, offset: u64, topic: &str, data: &[u8]) -> Result<T, DatasetError> {
    serde_json::from_slice(data).map_err(|e| DatasetError::Malformed {
        path: path.into(),
        offset,
        what: format!("message on {topic} does not match its schema ({e})"),
    })
}

/// Read and validate one episode file.
pub fn read_episode(path: &Path) -> Result<Episode, DatasetError> {
    let buf = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.into(), source })?;
    read_episode_bytes(path, &buf)
}

/// The same from bytes in memory (`path` names them in errors); the fuzz target's entry.
pub fn read_episode_bytes(path: &Path, buf: &[u8]) -> Result<Episode, DatasetError> {
    let truncated = |what: String| DatasetError::Truncated { path: path.into(), what, len: buf.len() };
    mcap::read::footer(buf).map_err(|e| truncated(e.to_string()))?;
    let summary = mcap::Summary::read(buf)
        .map_err(|e| truncated(format!("summary section: {e}")))?
        .ok_or_else(|| truncated("no summary section".into()))?;
    let mut key: Option<EpisodeKey> = None;
    let mut states: Vec<RobotState> = Vec::new();
    let mut keyframes: Option<Keyframes> = None;
    let mut instruction: Option<Instruction> = None;
    let mut ended = false;
    let mut frames: BTreeMap<u64, BTreeMap<String, CameraFrame>> = BTreeMap::new();
    let mut views: Vec<ViewState> = Vec::new();
    let mut view_frames: BTreeMap<u64, BTreeMap<String, CameraFrame>> = BTreeMap::new();
    let mut chunks = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    for chunk in &chunks {
        let offset = chunk.chunk_start_offset;
        check_chunk_crc(path, buf, chunk)?;
        let messages = summary.stream_chunk(buf, chunk).map_err(|e| DatasetError::Malformed {
            path: path.into(),
            offset,
            what: format!("chunk: {e}"),
        })?;
        for message in messages {
            let m = message.map_err(|e| DatasetError::Malformed { path: path.into(), offset, what: format!("message: {e}") })?;
            let topic = m.channel.topic.as_str();
            match topic {
                TOPIC_EPISODE => key = Some(parse(path, offset, topic, &m.data)?),
                TOPIC_ROBOT_STATE => states.push(parse(path, offset, topic, &m.data)?),
                TOPIC_KEYFRAMES => keyframes = Some(parse(path, offset, topic, &m.data)?),
                TOPIC_INSTRUCTION => instruction = Some(parse(path, offset, topic, &m.data)?),
                TOPIC_END => ended = true,
                TOPIC_VIEW_STATE => views.push(parse(path, offset, topic, &m.data)?),
                t => {
                    // /camera/<camera>/<kind> (the recorded observation) or /keyframe_view/<camera>/<kind>
                    let parts: Vec<&str> = t.split('/').collect();
                    let (store, camera, kind) = match parts.as_slice() {
                        ["", CAMERA_GROUP, camera, kind] => (&mut frames, camera, kind),
                        ["", VIEW_GROUP, camera, kind] => (&mut view_frames, camera, kind),
                        _ => continue,
                    };
                    let frame = store.entry(m.log_time).or_default().entry(camera.to_string()).or_default();
                    match *kind {
                        "image" => frame.image = Some(parse(path, offset, topic, &m.data)?),
                        "depth" => frame.depth = Some(parse(path, offset, topic, &m.data)?),
                        "calibration" => frame.calibration = Some(parse(path, offset, topic, &m.data)?),
                        "pose" => frame.pose = Some(parse(path, offset, topic, &m.data)?),
                        _ => {}
                    }
                }
            }
        }
    }
    let invalid = |what: &str| DatasetError::Invalid { path: path.into(), what: what.to_string() };
    let key = key.ok_or_else(|| invalid("no /episode record; the file is incomplete, re-record it"))?;
    let keyframes = keyframes.ok_or_else(|| invalid("no /keyframes record; re-record it"))?;
    let instruction = instruction.ok_or_else(|| invalid("no /instruction record; re-record it"))?;
    if !ended {
        return Err(invalid("no /episode_end record: the recording did not finish; re-record it"));
    }
    states.sort_by_key(|s| s.step);
    if states.is_empty() || states.iter().enumerate().any(|(i, s)| s.step != i) {
        return Err(invalid("robot_state steps are not 0..T-1"));
    }
    let mut tcp_pose = Vec::with_capacity(states.len());
    for s in &states {
        if s.tcp_pose.len() != 7 || s.tcp_pose.iter().any(|v| !v.is_finite()) || !s.gripper_target.is_finite() {
            return Err(invalid(&format!("robot_state step {}: tcp_pose must be 7 finite values", s.step)));
        }
        tcp_pose.push([s.tcp_pose[0], s.tcp_pose[1], s.tcp_pose[2], s.tcp_pose[3], s.tcp_pose[4], s.tcp_pose[5], s.tcp_pose[6]]);
    }
    let n = tcp_pose.len();
    let mut last = 0;
    for &k in &keyframes.indices {
        if k <= last || k >= n {
            return Err(invalid(&format!("keyframe {k} out of order or beyond the {n} control steps")));
        }
        last = k;
    }
    for v in &views {
        if v.step >= n || v.tcp_pose.len() != 7 || v.tcp_pose.iter().any(|x| !x.is_finite()) || !v.gripper_target.is_finite() {
            return Err(invalid(&format!("keyframe view {} of step {}: a step beyond the episode or a tcp_pose that is not 7 finite values", v.view, v.step)));
        }
    }
    views.sort_by_key(|v| (v.step, v.view));
    if views.windows(2).any(|w| (w[0].step, w[0].view) == (w[1].step, w[1].view)) {
        return Err(invalid("two keyframe views with the same step and view index"));
    }
    let raw = decode_b64(path, "instruction token_features", &instruction.token_features)?;
    if raw.len() != 4 * instruction.tokens * instruction.features || instruction.mask.len() != instruction.tokens {
        return Err(invalid("instruction: token_features or mask do not match tokens x features"));
    }
    let instruction_tokens = raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok(Episode {
        path: path.into(),
        task: key.task,
        variation: key.variation,
        seed: key.seed,
        cameras: key.cameras,
        gripper_target: states.iter().map(|s| s.gripper_target).collect(),
        tcp_pose,
        keyframes: keyframes.indices,
        instruction_tokens,
        instruction_shape: (instruction.tokens, instruction.features),
        instruction_mask: instruction.mask,
        control_freq: key.control_freq,
        frames,
        views,
        view_frames,
    })
}

/// Verify a chunk's CRC of its uncompressed records (a flipped byte inside compressed
/// image data can otherwise decode into silently different pixels).
fn check_chunk_crc(path: &Path, buf: &[u8], index: &mcap::records::ChunkIndex) -> Result<(), DatasetError> {
    let offset = index.chunk_start_offset;
    let malformed = |what: String| DatasetError::Malformed { path: path.into(), offset, what };
    let start = offset as usize + 9; // opcode + record length
    let end = offset.checked_add(index.chunk_length).map(|e| e as usize).filter(|&e| e <= buf.len() && e >= start);
    let end = end.ok_or_else(|| malformed("chunk index points past the end of the file".into()))?;
    let (header, data) = match mcap::parse_record(mcap::records::op::CHUNK, &buf[start..end]) {
        Ok(mcap::records::Record::Chunk { header, data }) => (header, data),
        Ok(_) => return Err(malformed("chunk index does not point at a chunk".into())),
        Err(e) => return Err(malformed(format!("chunk header: {e}"))),
    };
    if header.uncompressed_crc == 0 {
        return Ok(()); // the writer did not compute one
    }
    let records = match header.compression.as_str() {
        "" => data.into_owned(),
        "zstd" => zstd::bulk::decompress(&data, header.uncompressed_size as usize)
            .map_err(|e| malformed(format!("chunk does not decompress ({e})")))?,
        _ => return Ok(()), // lz4: left to the mcap reader
    };
    let crc = crc32fast::hash(&records);
    if crc != header.uncompressed_crc {
        return Err(malformed(format!("chunk CRC mismatch (stored {:08x}, computed {crc:08x}): the file is corrupted", header.uncompressed_crc)));
    }
    Ok(())
}

/// Natural cubic spline through (i, y_i), i = 0..n-1, evaluated at `ts` (the Thomas
/// algorithm on the tridiagonal system for the second derivatives).
fn natural_cubic(y: &[f64], ts: &[f64]) -> Vec<f64> {
    let n = y.len();
    if n < 3 {
        return ts.iter().map(|&t| if n == 1 { y[0] } else { y[0] + (y[1] - y[0]) * t }).collect();
    }
    // M_0 = M_{n-1} = 0; M_{i-1} + 4 M_i + M_{i+1} = 6 (y_{i+1} - 2 y_i + y_{i-1})
    let m = n - 2;
    let mut c = vec![0.0; m];
    let mut d = vec![0.0; m];
    for i in 0..m {
        let rhs = 6.0 * (y[i + 2] - 2.0 * y[i + 1] + y[i]);
        let (sub, diag) = (if i == 0 { 0.0 } else { 1.0 }, 4.0);
        let denom = diag - sub * if i == 0 { 0.0 } else { c[i - 1] };
        c[i] = 1.0 / denom;
        d[i] = (rhs - sub * if i == 0 { 0.0 } else { d[i - 1] }) / denom;
    }
    let mut second = vec![0.0; n];
    for i in (0..m).rev() {
        second[i + 1] = d[i] - c[i] * if i + 1 < m { second[i + 2] } else { 0.0 };
    }
    ts.iter()
        .map(|&t| {
            let i = (t.floor() as usize).min(n - 2);
            let (a, b) = (i as f64 + 1.0 - t, t - i as f64);
            a * y[i] + b * y[i + 1] + ((a * a * a - a) * second[i] + (b * b * b - b) * second[i + 1]) / 6.0
        })
        .collect()
}

fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.quaternion().coords;
    [c.w, c.x, c.y, c.z]
}

fn dot4(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Quaternions normalised, the first with w >= 0, each next on the previous hemisphere.
fn continuous(qs: &[[f64; 4]]) -> Vec<[f64; 4]> {
    let mut out: Vec<[f64; 4]> = Vec::with_capacity(qs.len());
    for q in qs {
        let norm = dot4(q, q).sqrt();
        let mut v = [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm];
        let flip = match out.last() {
            None => v[0] < 0.0,
            Some(prev) => dot4(&v, prev) < 0.0,
        };
        if flip {
            v = [-v[0], -v[1], -v[2], -v[3]];
        }
        out.push(v);
    }
    out
}

/// The segment between frames a..=b resampled to `length` rows of [xyz, wxyz, gripper]:
/// uniform in time, natural cubic for xyz, slerp for rotation, linear for the gripper.
/// Matches harness/segments.py.
pub fn resample_segment(poses: &[[f64; 7]], gripper: &[f64], length: usize) -> Vec<[f64; 8]> {
    let n = poses.len();
    let ts: Vec<f64> = (0..length).map(|i| (n - 1) as f64 * i as f64 / (length - 1) as f64).collect();
    let axis = |k: usize| natural_cubic(&poses.iter().map(|p| p[k]).collect::<Vec<_>>(), &ts);
    let (xs, ys, zs) = (axis(0), axis(1), axis(2));
    let raw: Vec<[f64; 4]> = poses.iter().map(|p| [p[3], p[4], p[5], p[6]]).collect();
    let q = continuous(&raw);
    let rots: Vec<UnitQuaternion<f64>> = q.iter().map(|v| UnitQuaternion::from_quaternion(Quaternion::new(v[0], v[1], v[2], v[3]))).collect();
    let mut qs = Vec::with_capacity(length);
    let mut gs = Vec::with_capacity(length);
    for &t in &ts {
        let i = (t.floor() as usize).min(n - 2);
        let f = t - i as f64;
        qs.push(wxyz(&rots[i].slerp(&rots[i + 1], f)));
        gs.push(gripper[i] + (gripper[i + 1] - gripper[i]) * f);
    }
    let qs = continuous(&qs);
    let mut out: Vec<[f64; 8]> = (0..length)
        .map(|j| [xs[j], ys[j], zs[j], qs[j][0], qs[j][1], qs[j][2], qs[j][3], gs[j]])
        .collect();
    // exact endpoints, on the hemisphere of their neighbours
    let (first, lastq) = (q[0], q[n - 1]);
    out[0][..3].copy_from_slice(&poses[0][..3]);
    let s0 = if dot4(&first, &qs[0]) >= 0.0 { 1.0 } else { -1.0 };
    for k in 0..4 {
        out[0][3 + k] = s0 * first[k];
    }
    out[0][7] = gripper[0];
    let l = length - 1;
    out[l][..3].copy_from_slice(&poses[n - 1][..3]);
    let sl = if dot4(&lastq, &qs[l - 1]) >= 0.0 { 1.0 } else { -1.0 };
    for k in 0..4 {
        out[l][3 + k] = sl * lastq[k];
    }
    out[l][7] = gripper[n - 1];
    out
}

impl Episode {
    /// The cameras' arrays of the observation at `step` (view None) or of its keyframe view.
    fn camera_arrays(&self, step: usize, view: Option<usize>) -> Result<(usize, usize, Vec<u8>, Vec<f32>, Vec<f64>, Vec<f64>), DatasetError> {
        let invalid = |what: String| DatasetError::Invalid { path: self.path.clone(), what };
        let frame = match view {
            None => self.frames.get(&step_ns(step, self.control_freq)),
            Some(j) => self.view_frames.get(&view_ns(step, j, self.control_freq)),
        }
        .ok_or_else(|| invalid(format!("no camera frame at step {step}{}", view.map_or(String::new(), |j| format!(", view {j}")))))?;
        let (mut images, mut depth, mut ks, mut c2w) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut h, mut w) = (0, 0);
        for cam in &self.cameras {
            let f = frame.get(cam).ok_or_else(|| invalid(format!("camera {cam} missing at step {step}")))?;
            let (img, dep, cal, pose) = match (&f.image, &f.depth, &f.calibration, &f.pose) {
                (Some(a), Some(b), Some(c), Some(d)) => (a, b, c, d),
                _ => return Err(invalid(format!("camera {cam} at step {step}: image, depth, calibration or pose missing"))),
            };
            if img.encoding != "rgb8" || dep.encoding != "32FC1" {
                return Err(invalid(format!("camera {cam}: encodings {} / {} (expected rgb8 / 32FC1)", img.encoding, dep.encoding)));
            }
            if (h, w) != (0, 0) && (img.height, img.width) != (h, w) {
                return Err(invalid(format!("camera {cam}: {}x{} differs from the other cameras", img.height, img.width)));
            }
            (h, w) = (img.height, img.width);
            let rgb = decode_b64(&self.path, "image", &img.data)?;
            let d = decode_b64(&self.path, "depth", &dep.data)?;
            if rgb.len() != h * w * 3 || d.len() != h * w * 4 || dep.height != h || dep.width != w || cal.k.len() != 9 {
                return Err(invalid(format!("camera {cam} at step {step}: data sizes do not match {h}x{w}")));
            }
            images.extend_from_slice(&rgb);
            depth.extend(d.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
            ks.extend_from_slice(&cal.k);
            let o = &pose.pose.orientation;
            let r = UnitQuaternion::from_quaternion(Quaternion::new(o.w, o.x, o.y, o.z)).to_rotation_matrix();
            let p = &pose.pose.position;
            let t = [p.x, p.y, p.z];
            for row in 0..3 {
                for col in 0..3 {
                    c2w.push(r[(row, col)]);
                }
                c2w.push(t[row]);
            }
            c2w.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
        }
        Ok((h, w, images, depth, ks, c2w))
    }

    /// Training samples of this episode (frame 0 and every keyframe with a successor), each
    /// followed by one sample per keyframe view of its start (keypose only).
    pub fn samples(&self, segment_length: usize) -> Result<Vec<Sample>, DatasetError> {
        let mut bounds = vec![0usize];
        bounds.extend(&self.keyframes);
        let name = self.path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let mut out = Vec::new();
        for pair in bounds.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let pose8 = |i: usize| {
                let p = self.tcp_pose[i];
                [p[0], p[1], p[2], p[3], p[4], p[5], p[6], self.gripper_target[i]]
            };
            let segment = resample_segment(&self.tcp_pose[a..=b], &self.gripper_target[a..=b], segment_length);
            let views = self.views.iter().filter(|v| v.step == a);
            let starts = std::iter::once((None, pose8(a))).chain(views.map(|v| {
                let p = &v.tcp_pose;
                (Some(v.view), [p[0], p[1], p[2], p[3], p[4], p[5], p[6], v.gripper_target])
            }));
            for (view, proprio) in starts {
                let (height, width, images, depth, intrinsics, camera_to_world) = self.camera_arrays(a, view)?;
                out.push(Sample {
                    episode: name.clone(),
                    cameras: self.cameras.clone(),
                    start: a,
                    end: b,
                    height,
                    width,
                    images,
                    depth,
                    intrinsics,
                    camera_to_world,
                    proprio,
                    keypose: pose8(b),
                    segment: segment.clone(),
                    instruction_tokens: self.instruction_tokens.clone(),
                    instruction_shape: self.instruction_shape,
                    instruction_mask: self.instruction_mask.clone(),
                    view,
                    keypose_only: view.is_some(),
                });
            }
        }
        Ok(out)
    }
}

/// Every sample of every `.mcap` file in a folder, files in name order.
pub fn folder_samples(folder: &Path, segment_length: usize) -> Result<Vec<Sample>, DatasetError> {
    let entries = std::fs::read_dir(folder).map_err(|source| DatasetError::Io { path: folder.into(), source })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(DatasetError::Empty(folder.into()));
    }
    let mut out = Vec::new();
    for f in files {
        out.extend(read_episode(&f)?.samples(segment_length)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_cubic_reproduces_lines_and_knots() {
        let y: Vec<f64> = (0..6).map(|i| 2.0 * i as f64 + 1.0).collect();
        let ts = [0.0, 0.5, 2.25, 5.0];
        for (t, v) in ts.iter().zip(natural_cubic(&y, &ts)) {
            assert!((v - (2.0 * t + 1.0)).abs() < 1e-12);
        }
        let y = [0.0, 1.0, 0.0, 2.0, 1.5];
        let knots: Vec<f64> = (0..5).map(|i| i as f64).collect();
        for (a, b) in natural_cubic(&y, &knots).iter().zip(y.iter()) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn segment_endpoints_exact_and_unit_quaternions() {
        let poses: Vec<[f64; 7]> = (0..9)
            .map(|i| {
                let q = UnitQuaternion::from_euler_angles(0.1 * i as f64, -0.05 * i as f64, 0.2 * i as f64);
                let c = wxyz(&q);
                let s = if i % 2 == 0 { 1.0 } else { -1.0 }; // raw sign flips
                [0.01 * i as f64, 0.0, 0.3, s * c[0], s * c[1], s * c[2], s * c[3]]
            })
            .collect();
        let g: Vec<f64> = (0..9).map(|i| if i < 4 { 1.0 } else { 0.0 }).collect();
        let seg = resample_segment(&poses, &g, 50);
        assert_eq!(seg.len(), 50);
        assert_eq!(seg[0][0], poses[0][0]);
        assert_eq!(seg[49][0], poses[8][0]);
        for w in seg.windows(2) {
            let (a, b) = ([w[0][3], w[0][4], w[0][5], w[0][6]], [w[1][3], w[1][4], w[1][5], w[1][6]]);
            assert!(dot4(&a, &b) > 0.0, "sign flip in the segment");
        }
        for r in &seg {
            let q = [r[3], r[4], r[5], r[6]];
            assert!((dot4(&q, &q) - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn garbage_and_truncation_are_errors_not_panics() {
        let p = Path::new("x.mcap");
        assert!(matches!(read_episode_bytes(p, b""), Err(DatasetError::Truncated { .. })));
        assert!(matches!(read_episode_bytes(p, &[0x89u8; 300]), Err(DatasetError::Truncated { .. })));
        // deterministic pseudo-random bytes, with and without the MCAP magic at both ends
        let mut x: u64 = 0x9E3779B97F4A7C15;
        for len in [0usize, 7, 64, 500, 4096] {
            let mut buf: Vec<u8> = (0..len)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 24) as u8
                })
                .collect();
            assert!(read_episode_bytes(p, &buf).is_err());
            if len > 16 {
                buf[..8].copy_from_slice(b"\x89MCAP0\r\n");
                let l = buf.len();
                buf[l - 8..].copy_from_slice(b"\x89MCAP0\r\n");
                assert!(read_episode_bytes(p, &buf).is_err());
            }
        }
    }
}
