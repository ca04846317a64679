//! Checkpoints (ARCHITECTURE.md): `model.safetensors` + `config.json` (architecture,
//! method, cameras, image size, workspace bounds, training data hash, steps, commit), plus
//! `optimizer.safetensors` so training resumes exactly. A checkpoint alone rebuilds its
//! policy.
//!
//! Writing is journalled so a crash at any moment leaves a loadable checkpoint: all new
//! files are written as `*.next` and fsynced, `config.next.json` last; then each is renamed
//! into place. On load, a complete journal (`config.next.json` present) is finished and an
//! incomplete one (no `config.next.json`) is discarded, leaving the previous checkpoint.
//!
//! Tensor names (format 2): `encoder.*` (image trunk, FPN, proprio and instruction
//! projections), `keypose.*` (ghost stages, rotation + gripper MLP; only methods with a
//! keypose head) and `diffuser.*` (the trajectory denoiser). Format 1 (checkpoints written
//! before 2026-12-20) kept the encoder's and the keypose head's tensors at the root
//! (`backbone.*`, `fpn.*`, `proprio.*`, `instruction.*`, `ghost_stages.*`,
//! `rotation_gripper.*`), and its openloop_diffusion checkpoints carried a keypose head they
//! never trained. Both formats load: `read_tensors` gives a file's tensors under format-2
//! names (dropping those untrained heads), and the next save of a resumed run writes format 2.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::workspace::Workspace;
use crate::config::Config;
use crate::error::PolicyError;

pub const FORMAT: u32 = 2;
/// The formats this build reads (see the module docs).
pub const READABLE: [u32; 2] = [1, 2];
/// The top-level groups of tensor names (format 2).
pub const ENCODER: &str = "encoder";
pub const KEYPOSE: &str = "keypose";
pub const DIFFUSER: &str = "diffuser";
/// Format 1's top-level names of the encoder's and of the keypose head's tensors.
const FORMAT1_ENCODER: [&str; 4] = ["backbone", "fpn", "proprio", "instruction"];
const FORMAT1_KEYPOSE: [&str; 2] = ["ghost_stages", "rotation_gripper"];
pub const WEIGHTS: &str = "model.safetensors";
pub const OPTIMIZER: &str = "optimizer.safetensors";
pub const META: &str = "config.json";
const NEXT: [(&str, &str); 3] = [
    ("model.next.safetensors", WEIGHTS),
    ("optimizer.next.safetensors", OPTIMIZER),
    ("config.next.json", META), // renamed last: its presence marks a complete journal
];

/// What the training data was: enough to refuse resuming on other data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataInfo {
    /// CRC32 over every episode file's name and bytes, in name order.
    pub hash: String,
    pub folders: Vec<String>,
    pub episodes: usize,
    pub samples: usize,
}

/// `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    pub format: u32,
    pub config: Config,
    pub workspace: Workspace,
    pub data: Option<DataInfo>,
    pub steps_done: i64,
    pub commit: Option<String>,
    /// CRC32 of model.safetensors, checked on load.
    pub weights_crc32: String,
    /// The keypose checkpoint this training started from, if any.
    #[serde(default)]
    pub init_from: Option<String>,
    /// Losses at the last logged step.
    pub last_losses: Option<std::collections::BTreeMap<String, f64>>,
}

pub fn crc32_file(path: &Path) -> Result<String, PolicyError> {
    let bytes = std::fs::read(path).map_err(|e| PolicyError::io(path, e))?;
    Ok(format!("{:08x}", crc32fast::hash(&bytes)))
}

fn fsync(path: &Path) -> Result<(), PolicyError> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| PolicyError::io(path, e))
}

/// Write a checkpoint into `dir`: `write_tensors(weights_path, optimizer_path)` writes the
/// two safetensors files; the meta gets their CRC.
pub fn save(
    dir: &Path,
    meta: &mut CheckpointMeta,
    write_tensors: impl FnOnce(&Path, &Path) -> Result<(), PolicyError>,
) -> Result<(), PolicyError> {
    std::fs::create_dir_all(dir).map_err(|e| PolicyError::io(dir, e))?;
    let next = |i: usize| dir.join(NEXT[i].0);
    write_tensors(&next(0), &next(1))?;
    fsync(&next(0))?;
    if next(1).exists() {
        fsync(&next(1))?; // weights-only checkpoints (untrained policies) have none
    }
    meta.weights_crc32 = crc32_file(&next(0))?;
    let text = serde_json::to_string_pretty(meta).expect("meta serialises");
    let mut f = std::fs::File::create(next(2)).map_err(|e| PolicyError::io(&next(2), e))?;
    f.write_all(text.as_bytes()).and_then(|_| f.sync_all()).map_err(|e| PolicyError::io(&next(2), e))?;
    finish_journal(dir)
}

/// Complete or discard an interrupted write (see the module docs).
pub fn finish_journal(dir: &Path) -> Result<(), PolicyError> {
    let complete = dir.join(NEXT[2].0).exists();
    for (from, to) in NEXT {
        let from = dir.join(from);
        if !from.exists() {
            continue;
        }
        if complete {
            std::fs::rename(&from, dir.join(to)).map_err(|e| PolicyError::io(&from, e))?;
        } else {
            std::fs::remove_file(&from).map_err(|e| PolicyError::io(&from, e))?;
        }
    }
    Ok(())
}

/// Whether a journal left by an interrupted write can be completed with certainty: its
/// `config.next.json` parses and names the CRC of the weights it would install (the
/// `.next` file, or the one already renamed into place).
fn journal_is_certain(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join(NEXT[2].0)) else { return false };
    let Ok(meta) = serde_json::from_str::<CheckpointMeta>(&text) else { return false };
    let weights = if dir.join(NEXT[0].0).exists() { dir.join(NEXT[0].0) } else { dir.join(WEIGHTS) };
    crc32_file(&weights).is_ok_and(|crc| crc == meta.weights_crc32)
}

/// Before reading a checkpoint: complete an interrupted write only when that is certain
/// (`journal_is_certain`), saying so in a line on stderr; otherwise touch nothing.
fn recover_for_reading(dir: &Path) -> Result<(), PolicyError> {
    if !journal_is_certain(dir) {
        return Ok(()); // no journal, or an incomplete one: left for the writer (its next save replaces it)
    }
    finish_journal(dir)?;
    eprintln!("{}: completed a checkpoint write that was interrupted (its config and weights agree)", dir.display());
    Ok(())
}

/// Read `config.json` of a checkpoint folder and check the weights file against it.
/// Never modifies the folder, except to complete an interrupted write whose files agree.
pub fn load_meta(dir: &Path) -> Result<CheckpointMeta, PolicyError> {
    if !dir.is_dir() {
        return Err(PolicyError::MissingCheckpoint(format!("{}: no such checkpoint folder (train one with `harness train`)", dir.display())));
    }
    recover_for_reading(dir)?;
    let path = dir.join(META);
    if !path.exists() {
        return Err(PolicyError::MissingCheckpoint(format!(
            "{}: missing; a checkpoint folder holds {META} and {WEIGHTS} (train one with `harness train`)",
            path.display()
        )));
    }
    let text = std::fs::read_to_string(&path)
        .map_err(|e| PolicyError::Checkpoint(format!("{}: cannot read ({e}); a checkpoint folder holds {META} and {WEIGHTS}", path.display())))?;
    let meta: CheckpointMeta =
        serde_json::from_str(&text).map_err(|e| PolicyError::Checkpoint(format!("{}: not a checkpoint config ({e})", path.display())))?;
    if !READABLE.contains(&meta.format) {
        return Err(PolicyError::Checkpoint(format!(
            "{}: format {} (this build reads formats {READABLE:?}): written by a newer build of chained_policy; load it with that build",
            path.display(),
            meta.format
        )));
    }
    meta.config.validate().map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", path.display())))?;
    meta.workspace.validate().map_err(|e| PolicyError::Checkpoint(format!("{}: workspace {e}", path.display())))?;
    let weights = dir.join(WEIGHTS);
    if !weights.exists() {
        return Err(PolicyError::MissingCheckpoint(format!("{}: missing; the checkpoint is incomplete", weights.display())));
    }
    let crc = crc32_file(&weights)?;
    if crc != meta.weights_crc32 {
        return Err(PolicyError::Checkpoint(format!(
            "{}: CRC32 {crc} does not match {META} ({}): the file is damaged or from another checkpoint",
            weights.display(),
            meta.weights_crc32
        )));
    }
    Ok(meta)
}

pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join(WEIGHTS)
}

pub fn optimizer_path(dir: &Path) -> PathBuf {
    dir.join(OPTIMIZER)
}

/// The format-2 name of a tensor that a checkpoint of `format` names `name`; None for the
/// untrained keypose head of a format-1 checkpoint of a method without one.
pub fn current_name(format: u32, name: &str, has_keypose_head: bool) -> Option<String> {
    if format >= 2 {
        return Some(name.to_string());
    }
    let group = name.split('.').next().unwrap_or_default();
    if FORMAT1_ENCODER.contains(&group) {
        Some(format!("{ENCODER}.{name}"))
    } else if FORMAT1_KEYPOSE.contains(&group) {
        has_keypose_head.then(|| format!("{KEYPOSE}.{name}"))
    } else {
        Some(name.to_string())
    }
}

/// The tensors of a checkpoint's safetensors file (weights, or the optimizer's moments
/// `m.NAME` / `v.NAME` with its `step`), under format-2 names.
pub fn read_tensors(path: &Path, format: u32, has_keypose_head: bool) -> Result<BTreeMap<String, Tensor>, PolicyError> {
    let tensors = Tensor::read_safetensors(path).map_err(|e| PolicyError::Checkpoint(format!("{}: cannot read ({e})", path.display())))?;
    Ok(tensors
        .into_iter()
        .filter_map(|(name, t)| {
            let renamed = match name.split_once('.') {
                Some((moment @ ("m" | "v"), var)) if path.file_name() == Some(OPTIMIZER.as_ref()) => {
                    current_name(format, var, has_keypose_head).map(|n| format!("{moment}.{n}"))
                }
                _ => current_name(format, &name, has_keypose_head),
            };
            renamed.map(|n| (n, t))
        })
        .collect())
}

/// What `copy_into` did not match: variables of the network the tensors lack, and tensors
/// no variable has.
#[derive(Debug, Default)]
pub struct Unmatched {
    pub missing: Vec<String>,
    pub extra: Vec<String>,
}

/// Copy `tensors` into the variables of `vs` of the same name (a shape that differs is an
/// error, naming the tensor); returns what did not match.
pub fn copy_into(vs: &nn::VarStore, tensors: &BTreeMap<String, Tensor>) -> Result<Unmatched, PolicyError> {
    let vars = vs.variables();
    let mut unmatched = Unmatched::default();
    tch::no_grad(|| -> Result<(), PolicyError> {
        for (name, var) in &vars {
            match tensors.get(name) {
                None => unmatched.missing.push(name.clone()),
                Some(t) if t.size() != var.size() => {
                    return Err(PolicyError::Checkpoint(format!("tensor {name}: shape {:?}, the config's network has {:?}", t.size(), var.size())))
                }
                Some(t) => {
                    var.shallow_clone().copy_(t);
                }
            }
        }
        Ok(())
    })?;
    unmatched.extra = tensors.keys().filter(|n| !vars.contains_key(*n)).cloned().collect();
    unmatched.missing.sort();
    Ok(unmatched)
}
