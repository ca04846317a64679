//! The policy protocol (docs/POLICY_PROTOCOL.md): one request per macro step over a
//! byte stream, each message a frame of a 4-byte big-endian length and a msgpack map with
//! a `type`. Arrays travel as `{dtype, shape, data}` maps with little-endian bytes.
//!
//! The server side lives here (`serve_connection`), so the `policy-server` binary is a
//! command-line front and the tests can drive a connection in process.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

use crate::config::{Method, Preset};
use crate::error::PolicyError;
use crate::policy::{KeyposeAction, Observation, Policy};

/// Bumped when a message changes incompatibly; the handshake refuses another version.
pub const PROTOCOL_VERSION: u32 = 1;
/// The largest frame either side accepts (an observation of four 512x512 RGB-D views is ~7 MiB).
pub const MAX_FRAME_BYTES: u32 = 256 << 20;

/// A frame that could not be read: the stream ended, or its header is unusable (after
/// which the stream cannot be resynchronised, so the connection closes).
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("connection closed")]
    Closed,
    #[error("frame of {0} bytes is larger than the protocol's {MAX_FRAME_BYTES}")]
    TooLarge(u32),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

pub fn read_frame(r: &mut impl Read) -> Result<Vec<u8>, FrameError> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Err(FrameError::Closed),
        Err(e) => return Err(e.into()),
    }
    let n = u32::from_be_bytes(len);
    if n > MAX_FRAME_BYTES {
        return Err(FrameError::TooLarge(n));
    }
    let mut buf = vec![0u8; n as usize];
    r.read_exact(&mut buf)?;
    Ok(buf)
}

pub fn write_frame(w: &mut impl Write, payload: &[u8]) -> std::io::Result<()> {
    let n = u32::try_from(payload.len()).ok().filter(|&n| n <= MAX_FRAME_BYTES).ok_or_else(|| {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("reply of {} bytes exceeds the frame limit", payload.len()))
    })?;
    w.write_all(&n.to_be_bytes())?;
    w.write_all(payload)?;
    w.flush()
}

/// An n-dimensional array on the wire: little-endian `data` of `dtype` ("uint8",
/// "float32", "float64" or "bool") in row-major `shape`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WireArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: ByteBuf,
}

impl WireArray {
    pub fn f64(shape: Vec<usize>, values: &[f64]) -> WireArray {
        WireArray { dtype: "float64".into(), shape, data: ByteBuf::from(values.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()) }
    }

    /// Check the dtype and the shape against `expected` (None: any size on that axis) and
    /// that the bytes fill it; returns the shape.
    fn checked(&self, name: &str, dtypes: &[&str], expected: &[Option<usize>]) -> Result<Vec<usize>, String> {
        if !dtypes.contains(&self.dtype.as_str()) {
            return Err(format!("{name}: dtype {:?}, expected {}", self.dtype, dtypes.join(" or ")));
        }
        let fits = self.shape.len() == expected.len() && self.shape.iter().zip(expected).all(|(s, e)| e.is_none_or(|e| *s == e));
        if !fits {
            let want: Vec<String> = expected.iter().map(|e| e.map_or("N".into(), |v| v.to_string())).collect();
            return Err(format!("{name}: shape {:?}, expected ({})", self.shape, want.join(", ")));
        }
        let width = match self.dtype.as_str() {
            "uint8" | "bool" => 1,
            "float32" => 4,
            _ => 8,
        };
        let n: usize = self.shape.iter().product();
        if self.data.len() != n * width {
            return Err(format!("{name}: {} bytes of data for shape {:?} of {} (needs {})", self.data.len(), self.shape, self.dtype, n * width));
        }
        Ok(self.shape.clone())
    }

    fn floats(&self) -> Vec<f64> {
        match self.dtype.as_str() {
            "float32" => self.data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64).collect(),
            _ => self.data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect(),
        }
    }
}

/// What the executor observes at a macro step, in the policy's camera order.
#[derive(Debug, Deserialize)]
pub struct WireObservation {
    pub images: WireArray,          // (ncam, H, W, 3) uint8
    pub depth: WireArray,           // (ncam, H, W) float32 metres, 0 = no return
    pub intrinsics: WireArray,      // (ncam, 3, 3) float64 (or float32)
    pub camera_to_world: WireArray, // (ncam, 4, 4)
    pub proprio: WireArray,         // (8,) xyz, quaternion wxyz, gripper
    pub instruction_tokens: WireArray, // (L, D) float32 token features of the frozen text encoder
    pub instruction_mask: WireArray, // (L,) bool
    /// The instruction as text (for logs; the network reads the tokens).
    #[serde(default)]
    pub instruction: Option<String>,
}

const FLOAT: &[&str] = &["float32", "float64"];

impl WireObservation {
    /// The crate's observation, with every array's dtype and shape checked (the values are
    /// checked against the policy by `Observation::validate`).
    pub fn decode(&self) -> Result<Observation, String> {
        let s = self.images.checked("images", &["uint8"], &[None, None, None, Some(3)])?;
        let (ncam, h, w) = (s[0], s[1], s[2]);
        self.depth.checked("depth", &["float32"], &[Some(ncam), Some(h), Some(w)])?;
        self.intrinsics.checked("intrinsics", FLOAT, &[Some(ncam), Some(3), Some(3)])?;
        self.camera_to_world.checked("camera_to_world", FLOAT, &[Some(ncam), Some(4), Some(4)])?;
        self.proprio.checked("proprio", FLOAT, &[Some(8)])?;
        let t = self.instruction_tokens.checked("instruction_tokens", FLOAT, &[None, None])?;
        self.instruction_mask.checked("instruction_mask", &["bool"], &[Some(t[0])])?;
        let mut proprio = [0.0; 8];
        proprio.copy_from_slice(&self.proprio.floats());
        Ok(Observation {
            ncam,
            height: h,
            width: w,
            images: self.images.data.to_vec(),
            depth: self.depth.floats().into_iter().map(|v| v as f32).collect(),
            intrinsics: self.intrinsics.floats(),
            camera_to_world: self.camera_to_world.floats(),
            proprio,
            instruction: self.instruction_tokens.floats().into_iter().map(|v| v as f32).collect(),
            instruction_shape: (t[0], t[1]),
            instruction_mask: self.instruction_mask.data.iter().map(|&b| b != 0).collect(),
        })
    }
}

/// The scene an episode is run on (the harness's episode key).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeKey {
    pub task: String,
    pub variation: i64,
    pub episode_index: i64,
    pub seed: i64,
}

#[derive(Debug, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Request {
    /// The handshake; the first request of a connection.
    Hello { protocol: u32 },
    /// An episode starts: restart the policy's sampling from `sampling_seed`.
    Reset {
        sampling_seed: u64,
        #[serde(default)]
        episode: Option<EpisodeKey>,
        #[serde(default)]
        instruction: Option<String>,
    },
    /// The next keypose (and segment) for one observation.
    Act { observation: WireObservation },
}

/// What the policy wants and who it is, sent in the handshake's reply.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyInfo {
    /// The method the checkpoint trains (chained_diffuser, act3d_planner, ...).
    pub method: Method,
    /// The checkpoint's identity: the CRC32 of its weights (as the harness's results rows).
    pub checkpoint_hash: String,
    pub steps_done: i64,
    /// The config preset and training seed it was trained with (results rows record both).
    pub preset: Preset,
    pub train_seed: u64,
    /// Camera names in the order the observation's arrays must follow.
    pub cameras: Vec<String>,
    pub image_size: i64,
    /// "keypose": a keypose per macro step (the executor plans to it); "keypose+segment": a
    /// keypose and the trajectory segment to it.
    pub action: String,
    /// The instruction token features the policy reads: (tokens, dim).
    pub instruction_tokens: [i64; 2],
    /// Inference settings that differ from the checkpoint's config ("diffuser.sampling_steps"
    /// and so on), so a client can label its rows apart from the plain method's.
    pub settings: BTreeMap<String, serde_json::Value>,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct WireGhostStage {
    pub positions: WireArray,     // (K, 3)
    pub probabilities: Vec<f64>,  // (K,)
}

#[derive(Debug, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Reply {
    Hello { protocol: u32, server: String, policy: PolicyInfo },
    Ready {},
    Action {
        /// xyz, quaternion wxyz, gripper openness
        keypose: [f64; 8],
        /// (S, 8) waypoints, or nil for a keypose-only policy
        segment: Option<WireArray>,
        ghosts: Vec<WireGhostStage>,
        /// seconds: encoder_s, ghost_stage_N_s, denoising_s, total_s
        timings: BTreeMap<String, f64>,
    },
    /// The request failed; the connection stays open (except after a frame error).
    Error { message: String },
}

/// Inference settings a server applies on top of the checkpoint's config.
#[derive(Debug, Clone, Default)]
pub struct ServeSettings {
    pub ghost_points: Option<[i64; 3]>,
    /// Some(None): DDPM over all K steps; Some(Some(n)): n DDIM steps.
    pub sampling_steps: Option<Option<i64>>,
    pub blend_ends: bool,
}

impl ServeSettings {
    /// The checkpoint's policy with these settings applied.
    pub fn load(&self, checkpoint: &Path) -> Result<Policy, PolicyError> {
        let mut p = Policy::load(checkpoint)?;
        if let Some(g) = self.ghost_points {
            p.set_inference_points(g)?;
        }
        if let Some(s) = self.sampling_steps {
            p.set_sampling_steps(s)?;
        }
        if self.blend_ends {
            p.set_blend_ends(true)?;
        }
        Ok(p)
    }

    fn labels(&self) -> BTreeMap<String, serde_json::Value> {
        let mut m = BTreeMap::new();
        if let Some(g) = self.ghost_points {
            m.insert("ghost_points".into(), serde_json::json!(g));
        }
        if let Some(s) = self.sampling_steps {
            m.insert("diffuser.sampling_steps".into(), s.map_or(serde_json::json!("ddpm"), |n| serde_json::json!(n)));
        }
        if self.blend_ends {
            m.insert("diffuser.blend_ends".into(), serde_json::json!(true));
        }
        m
    }
}

pub fn policy_info(policy: &Policy, settings: &ServeSettings) -> PolicyInfo {
    let cfg = policy.config();
    PolicyInfo {
        method: cfg.method,
        checkpoint_hash: policy.meta.weights_crc32.clone(),
        steps_done: policy.meta.steps_done,
        preset: cfg.preset,
        train_seed: cfg.training.seed,
        cameras: cfg.cameras.clone(),
        image_size: cfg.image_size,
        action: if policy.diffuser.is_some() { "keypose+segment" } else { "keypose" }.into(),
        instruction_tokens: [cfg.instruction_tokens, cfg.instruction_dim],
        settings: settings.labels(),
    }
}

fn action_reply(a: &KeyposeAction) -> Reply {
    let p = a.position;
    let q = a.quaternion;
    let mut timings = BTreeMap::from([("encoder_s".to_string(), a.timings.encoder_s), ("total_s".to_string(), a.total_s)]);
    if !a.ghosts.is_empty() {
        for (i, s) in a.timings.stages_s.iter().enumerate() {
            timings.insert(format!("ghost_stage_{}_s", i + 1), *s);
        }
    }
    if a.segment.is_some() {
        timings.insert("denoising_s".into(), a.timings.denoising_s);
    }
    Reply::Action {
        keypose: [p[0], p[1], p[2], q[0], q[1], q[2], q[3], a.gripper],
        segment: a.segment.as_ref().map(|s| WireArray::f64(vec![s.len(), 8], &s.iter().flatten().copied().collect::<Vec<_>>())),
        ghosts: a
            .ghosts
            .iter()
            .map(|g| WireGhostStage {
                positions: WireArray::f64(vec![g.positions.len(), 3], &g.positions.iter().flatten().copied().collect::<Vec<_>>()),
                probabilities: g.probabilities.clone(),
            })
            .collect(),
        timings,
    }
}

fn encode(reply: &Reply) -> Vec<u8> {
    rmp_serde::to_vec_named(reply).expect("replies serialise")
}

/// One connection's session: the handshake, then resets and actions, until the peer
/// closes. Every bad request gets an `error` reply and the session goes on; only a frame
/// that cannot be read (a closed stream, an oversized header) ends it. A panic inside the
/// policy becomes an error reply and the policy is loaded afresh.
pub fn serve_connection(stream: &mut (impl Read + Write), checkpoint: &Path, settings: &ServeSettings, server: &str) -> Result<(), FrameError> {
    let mut policy: Option<Policy> = None; // Some once the handshake loaded it
    loop {
        let frame = match read_frame(stream) {
            Ok(f) => f,
            Err(FrameError::Closed) => return Ok(()),
            Err(e @ FrameError::TooLarge(_)) => {
                let _ = write_frame(stream, &encode(&Reply::Error { message: format!("{e}; closing the connection") }));
                return Err(e);
            }
            Err(e) => return Err(e),
        };
        let reply = match rmp_serde::from_slice::<Request>(&frame) {
            Err(e) => Reply::Error {
                message: format!("bad request ({e}); a request is a msgpack map with type hello, reset or act (docs/POLICY_PROTOCOL.md)"),
            },
            Ok(Request::Hello { protocol }) if protocol != PROTOCOL_VERSION => Reply::Error {
                message: format!("protocol version {protocol} is not this server's {PROTOCOL_VERSION}"),
            },
            Ok(Request::Hello { .. }) => match policy.take().map_or_else(|| settings.load(checkpoint), Ok) {
                Ok(p) => {
                    let info = policy_info(&p, settings);
                    policy = Some(p);
                    Reply::Hello { protocol: PROTOCOL_VERSION, server: server.into(), policy: info }
                }
                Err(e) => Reply::Error { message: format!("cannot load {}: {e}", checkpoint.display()) },
            },
            Ok(_) if policy.is_none() => Reply::Error { message: "send hello first (the handshake states the protocol version)".into() },
            Ok(Request::Reset { sampling_seed, .. }) => {
                policy.as_ref().expect("checked above").reseed(sampling_seed);
                Reply::Ready {}
            }
            Ok(Request::Act { observation }) => match observation.decode() {
                Err(m) => Reply::Error { message: format!("observation: {m}") },
                Ok(obs) => {
                    let p = policy.as_ref().expect("checked above");
                    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| p.act(&obs))) {
                        Ok(Ok(a)) => action_reply(&a),
                        Ok(Err(e)) => Reply::Error { message: e.to_string() },
                        Err(_) => {
                            policy = settings.load(checkpoint).ok(); // None: the next request asks for a new hello
                            Reply::Error { message: "the policy panicked on this observation (see the server's log); it was reloaded".into() }
                        }
                    }
                }
            },
        };
        write_frame(stream, &encode(&reply))?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_oversized_headers_are_refused() {
        let mut buf = Vec::new();
        write_frame(&mut buf, b"abc").unwrap();
        assert_eq!(&buf[..4], &[0, 0, 0, 3]);
        let mut r = &buf[..];
        assert_eq!(read_frame(&mut r).unwrap(), b"abc");
        assert!(matches!(read_frame(&mut r), Err(FrameError::Closed)));
        let big = (MAX_FRAME_BYTES + 1).to_be_bytes();
        assert!(matches!(read_frame(&mut &big[..]), Err(FrameError::TooLarge(_))));
    }

    #[test]
    fn wire_arrays_are_checked_before_use() {
        let a = WireArray::f64(vec![2, 3], &[0.0; 6]);
        assert_eq!(a.checked("x", FLOAT, &[Some(2), None]).unwrap(), vec![2, 3]);
        assert!(a.checked("x", &["uint8"], &[Some(2), Some(3)]).unwrap_err().contains("dtype"));
        assert!(a.checked("x", FLOAT, &[Some(3), Some(3)]).unwrap_err().contains("shape"));
        let short = WireArray { data: ByteBuf::from(vec![0u8; 5]), ..a };
        assert!(short.checked("x", FLOAT, &[Some(2), Some(3)]).unwrap_err().contains("bytes"));
    }

    #[test]
    fn requests_decode_from_msgpack_maps() {
        #[derive(Serialize)]
        struct Hello {
            r#type: &'static str,
            protocol: u32,
        }
        let bytes = rmp_serde::to_vec_named(&Hello { r#type: "hello", protocol: 1 }).unwrap();
        assert!(matches!(rmp_serde::from_slice::<Request>(&bytes).unwrap(), Request::Hello { protocol: 1 }));
        assert!(rmp_serde::from_slice::<Request>(b"\x81\xa4type\xa3bye").is_err());
    }
}
