//! Export a student model directory for other runtimes: `onnx` (one `model.onnx` graph plus the
//! feature recipe in `config.json` and the tokenizer) or `safetensors` (a clean copy of the
//! checkpoint directory).

pub mod onnx;

use crate::classify::student::{ModelError, StudentClassifier, StudentConfig};
use std::path::{Path, PathBuf};

/// Export formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Onnx,
    Safetensors,
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Format, String> {
        match s {
            "onnx" => Ok(Format::Onnx),
            "safetensors" => Ok(Format::Safetensors),
            other => Err(format!("unknown export format {other:?} (onnx, safetensors)")),
        }
    }
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("{path}: could not build the ONNX graph: {reason}")]
    Graph { path: PathBuf, reason: String },
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    pub files: Vec<PathBuf>,
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), ExportError> {
    crate::data::atomic_write(path, bytes)
        .map_err(|e| ExportError::Write { path: path.to_path_buf(), reason: e.to_string() })
}

fn read(path: &Path) -> Result<Vec<u8>, ExportError> {
    std::fs::read(path)
        .map_err(|e| ExportError::Model(ModelError::Invalid { path: path.to_path_buf(), reason: e.to_string() }))
}

/// The `config.json` written next to `model.onnx`: the student's config (architecture,
/// lexical budget, temperature, labels, feature recipe) plus an `onnx` section naming the
/// graph's inputs and outputs and how to fill them.
pub fn onnx_config(config: &StudentConfig) -> serde_json::Value {
    let mut v = serde_json::to_value(config).expect("the config serialises");
    let m = &config.model;
    v["onnx"] = serde_json::json!({
        "file": "model.onnx",
        "opset": onnx::OPSET,
        "inputs": {
            "input_ids": {"dtype": "int64", "shape": ["batch", "tokens"],
                "fill": "tokenizer.json ids of the input_layout sequence (lexical.max_len tokens at most), padded with the [PAD] id"},
            "type_ids": {"dtype": "int64", "shape": ["batch", "tokens"], "fill": "0 user (with [CLS] and its [SEP]), 1 said tail (with its [SEP]), 2 unsaid head (with its [SEP])"},
            "lex_mask": {"dtype": "float32", "shape": ["batch", "tokens"], "fill": "1 for real tokens, 0 for padding"},
            "timing": {"dtype": "float32", "shape": ["batch", m.timing_dim], "fill": "features.timing, in order"},
            "acoustic": {"dtype": "float32", "shape": ["batch", m.acoustic_tokens, m.acoustic_dim],
                "fill": "features.acoustic_summary of the user's overlapping speech; zeros without audio"},
            "acoustic_mask": {"dtype": "float32", "shape": ["batch"], "fill": "1 with audio, 0 without"},
        },
        "outputs": {
            "logits": {"dtype": "float32", "shape": ["batch", m.labels], "meaning": "before calibration"},
            "probs": {"dtype": "float32", "shape": ["batch", m.labels],
                "meaning": "softmax(logits / temperature): the calibrated probabilities of `labels`, as the Rust StudentClassifier gives them"},
        },
        "tokenizer": "tokenizer.json (Hugging Face tokenizers format); turn its padding and truncation off, encode each normalised piece without special tokens",
    });
    if let Some(w) = &config.wide {
        v["onnx"]["inputs"]["wide_rows"] = serde_json::json!({
            "dtype": "int64", "shape": ["batch", "wide_features"],
            "fill": format!(
                "the rows in wide.json `features` of the interruption's features ({}), padded with {} (a row of zeros); at least one column",
                w.recipe, w.features
            ),
        });
    }
    v
}

/// Exports the model directory `model` to `out` (created if needed).
pub fn export(model: &Path, format: Format, out: &Path) -> Result<Exported, ExportError> {
    let student = StudentClassifier::load(model)?;
    std::fs::create_dir_all(out).map_err(|e| ExportError::Write { path: out.to_path_buf(), reason: e.to_string() })?;
    let mut files = Vec::new();
    let tokenizer = read(&model.join("tokenizer.json"))?;
    match format {
        Format::Safetensors => {
            let config = serde_json::to_vec_pretty(&student.config).expect("the config serialises");
            for (name, bytes) in [
                ("config.json", config),
                ("model.safetensors", read(&model.join("model.safetensors"))?),
                ("tokenizer.json", tokenizer),
            ] {
                let p = out.join(name);
                write(&p, &bytes)?;
                files.push(p);
            }
            for name in ["wide.json", "wide.safetensors", "metrics.json", "README.md"] {
                if model.join(name).is_file() {
                    let p = out.join(name);
                    write(&p, &read(&model.join(name))?)?;
                    files.push(p);
                }
            }
        }
        Format::Onnx => {
            let weights_path = model.join("model.safetensors");
            let weights = candle_core::safetensors::load(&weights_path, &candle_core::Device::Cpu).map_err(|e| {
                ExportError::Model(ModelError::Invalid { path: weights_path.clone(), reason: e.to_string() })
            })?;
            let config = onnx_config(&student.config);
            let config_text = serde_json::to_string_pretty(&config).expect("JSON serialises");
            let meta = vec![("bargein_config".to_string(), config_text.clone())];
            let onnx_path = out.join("model.onnx");
            let wide = student.wide.as_ref().zip(student.config.wide.as_ref().map(|w| w.weight));
            let graph = onnx::student_to_onnx(&weights, &student.config.model, student.config.temperature, wide, &meta)
                .map_err(|e| ExportError::Graph { path: weights_path.clone(), reason: e.to_string() })?;
            let bytes =
                onnx::to_bytes(&graph).map_err(|reason| ExportError::Graph { path: onnx_path.clone(), reason })?;
            write(&onnx_path, &bytes)?;
            files.push(onnx_path);
            let p = out.join("config.json");
            write(&p, config_text.as_bytes())?;
            files.push(p);
            let p = out.join("tokenizer.json");
            write(&p, &tokenizer)?;
            files.push(p);
            if student.wide.is_some() {
                for name in ["wide.json", "wide.safetensors"] {
                    let p = out.join(name);
                    write(&p, &read(&model.join(name))?)?;
                    files.push(p);
                }
            }
        }
    }
    Ok(Exported { files })
}
