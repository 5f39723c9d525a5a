//! Loading a student by local directory or by Hugging Face hub id (`org/name`,
//! `org/name@revision`): a local directory wins when it exists; otherwise the three model files
//! (and the linear companion's two when `config.json` names one) come from the hf-hub cache (`HF_HOME` / `HF_HUB_CACHE`, default `~/.cache/huggingface/hub`)
//! and, unless `HF_HUB_OFFLINE=1`, from the hub into that cache (see
//! [`crate::features::lexical::resolve_file`]).

use super::{ModelError, StudentClassifier};
use crate::features::lexical::{resolve_file, LexicalError};
use std::path::{Path, PathBuf};

/// The files of a model directory, in the order they are fetched.
pub const MODEL_FILES: [&str; 3] = ["config.json", "tokenizer.json", "model.safetensors"];
/// The files of the linear companion, fetched when `config.json` has a `wide` entry.
pub const WIDE_FILES: [&str; 2] = [super::wide::NAMES, super::wide::WEIGHTS];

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
    let mut files: Vec<&str> = MODEL_FILES.to_vec();
    let mut i = 0;
    while i < files.len() {
        let file = files[i];
        i += 1;
        let p = resolve_file(spec, file).map_err(|e| hub_error(spec, e))?;
        if file == "config.json" && has_wide(&p) {
            files.extend(WIDE_FILES);
        }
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

/// Whether the `config.json` at `path` names a linear companion (an unreadable one is left to
/// the loader to report).
fn has_wide(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| v.get("wide").is_some_and(|w| !w.is_null()))
}

impl StudentClassifier {
    /// Loads a model given as a local directory or a hub id (see the module docs).
    pub fn open(spec: &str) -> Result<StudentClassifier, ModelError> {
        StudentClassifier::load(resolve_model_dir(spec)?)
    }
}
