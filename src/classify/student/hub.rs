//! Loading a student by local directory or by Hugging Face hub id (`org/name`,
//! `org/name@revision`): a local directory wins when it exists; otherwise the three model files
//! come from the hf-hub cache (`HF_HOME` / `HF_HUB_CACHE`, default `~/.cache/huggingface/hub`)
//! and, unless `HF_HUB_OFFLINE=1`, from the hub into that cache (see
//! [`crate::features::lexical::resolve_file`]).

use super::{ModelError, StudentClassifier};
use crate::features::lexical::{resolve_file, LexicalError};
use std::path::{Path, PathBuf};

/// The files of a model directory, in the order they are fetched.
pub const MODEL_FILES: [&str; 3] = ["config.json", "tokenizer.json", "model.safetensors"];

fn hub_error(model: &str, e: LexicalError) -> ModelError {
    match e {
        LexicalError::Missing { path } => ModelError::Missing { path },
        other => ModelError::Hub { model: model.to_string(), reason: other.to_string() },
    }
}

/// The local directory holding the model `spec` (a directory, or a hub id resolved into the
/// cache's snapshot folder, fetching what is missing unless offline).
pub fn resolve_model_dir(spec: &str) -> Result<PathBuf, ModelError> {
    let local = Path::new(spec);
    if local.is_dir() {
        return Ok(local.to_path_buf());
    }
    let mut dir: Option<PathBuf> = None;
    for file in MODEL_FILES {
        let p = resolve_file(spec, file).map_err(|e| hub_error(spec, e))?;
        let parent = p.parent().map(Path::to_path_buf).unwrap_or_default();
        match &dir {
            None => dir = Some(parent),
            Some(d) if *d != parent => {
                return Err(ModelError::Hub {
                    model: spec.to_string(),
                    reason: format!("{file} resolved to {}, outside {}", p.display(), d.display()),
                })
            }
            Some(_) => {}
        }
    }
    Ok(dir.expect("three files resolved"))
}

impl StudentClassifier {
    /// Loads a model given as a local directory or a hub id (see the module docs).
    pub fn open(spec: &str) -> Result<StudentClassifier, ModelError> {
        StudentClassifier::load(resolve_model_dir(spec)?)
    }
}
