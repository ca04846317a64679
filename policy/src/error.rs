//! The crate's error type: each variant says what was wrong and, where it can, what to do.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// A bad observation or argument: names the input and the problem.
    #[error("{0}")]
    Input(String),
    /// A checkpoint folder or one of its files is not there.
    #[error("checkpoint: {0}")]
    MissingCheckpoint(String),
    /// A checkpoint that is there but does not fit: another config or method, other demos,
    /// damaged or mismatched files.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("{path}: {what}")]
    Io { path: String, what: String },
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// Training stopped on request (the progress callback or a signal), a checkpoint saved.
    #[error("training stopped: {0}")]
    Interrupted(String),
    /// Training diverged: the loss went non-finite.
    #[error("training diverged: {0}")]
    Diverged(String),
}

impl PolicyError {
    pub fn io(path: &Path, e: std::io::Error) -> PolicyError {
        PolicyError::Io { path: path.display().to_string(), what: e.to_string() }
    }
}
