//! Checkpoints (ARCHITECTURE.md): `model.safetensors` + `config.json` (architecture,
//! method, cameras, image size, workspace bounds, training data hash, steps, commit), plus
//! `optimizer.safetensors` so training resumes exactly. A checkpoint alone rebuilds its
//! policy.
//!
//! Writing is journalled so a crash at any moment leaves a loadable checkpoint: all new
//! files are written as `*.next` and fsynced, `config.next.json` last; then each is renamed
//! into place. On load, a complete journal (`config.next.json` present) is finished and an
//! incomplete one (no `config.next.json`) is discarded, leaving the previous checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::workspace::Workspace;
use crate::config::Config;
use crate::error::PolicyError;

pub const FORMAT: u32 = 1;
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
    if meta.format != FORMAT {
        return Err(PolicyError::Checkpoint(format!("{}: format {} (this build reads {FORMAT})", path.display(), meta.format)));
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
