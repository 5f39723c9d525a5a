//! The distilled student classifier: a small transformer over words, timing and acoustic tokens
//! (see [`model`]), loaded from a model directory (`config.json`, `model.safetensors`,
//! `tokenizer.json`) and calibrated by a temperature fitted on dev.

pub mod fast;
pub mod hub;
pub mod inputs;
pub mod model;

pub use inputs::{model_input, model_input_with, InputConfig, ModelInput};
pub use model::{make_batch, Batch, ModelConfig, Student};

use super::{Classifier, ClassifyError, Input, Intent, Probs};
use crate::features::lexical::{load_tokenizer_file, LexicalConfig, LexicalEncoder};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The newest `format_version` this build reads.
pub const FORMAT_VERSION: u32 = 1;

/// The acoustic and lexical recipe, written into `config.json` so that another runtime can
/// rebuild the inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureRecipe {
    pub sample_rate: u32,
    pub frame_samples: usize,
    pub hop_samples: usize,
    pub n_fft: usize,
    pub window: String,
    pub n_mels: usize,
    pub mel_scale: String,
    pub mel_normalisation: String,
    pub log: String,
    pub acoustic_summary: String,
    pub timing: Vec<String>,
    pub text_normalisation: String,
    pub input_layout: String,
}

impl Default for FeatureRecipe {
    fn default() -> Self {
        FeatureRecipe {
            sample_rate: 16_000,
            frame_samples: 400,
            hop_samples: 160,
            n_fft: 1024,
            window: "periodic hann".into(),
            n_mels: 80,
            mel_scale: "htk (2595 log10(1 + f/700)), 0-8000 Hz, triangular, peak 1".into(),
            mel_normalisation: "none".into(),
            log: "ln(max(mel_power, 1e-10))".into(),
            acoustic_summary: "4 tokens x 32 values, src/features/summary.rs (v1)".into(),
            timing: vec![
                "elapsed_s/10".into(),
                "remaining_s/10".into(),
                "overlap_s/3 (0 without audio)".into(),
                "user_words/10".into(),
                "robot_words_per_s/3".into(),
                "said_fraction".into(),
            ],
            text_normalisation: "lower case, punctuation dropped, fillers kept (src/features/text.rs)".into(),
            input_layout: "[CLS] user [SEP] said tail [SEP] unsaid head [SEP], then timing token, then acoustic tokens"
                .into(),
        }
    }
}

impl FeatureRecipe {
    /// The recipe of a model with this lexical configuration and these inputs (the text
    /// normalisation says whether a question mark is kept; the timing list has the overlap
    /// features when they are on).
    pub fn for_model(lexical: &LexicalConfig, inputs: &InputConfig) -> FeatureRecipe {
        let mut r = FeatureRecipe::default();
        if inputs.overlap {
            r.timing.extend(crate::features::overlap::NAMES.iter().map(|n| format!("{n} (src/features/overlap.rs)")));
        }
        if lexical.question_mark {
            r.text_normalisation = "lower case, punctuation dropped, fillers kept (src/features/text.rs); when the \
                                    user's transcript has a '?', one '?' token ends the user's words"
                .into();
        }
        r
    }
}

/// `config.json` of a student model directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudentConfig {
    pub format_version: u32,
    pub model_type: String,
    pub model: ModelConfig,
    pub lexical: LexicalConfig,
    /// Calibration temperature: probabilities are softmax(logits / temperature).
    pub temperature: f64,
    /// The cascade asks the LLM when the calibrated confidence is below this.
    pub fallback_below: f64,
    pub labels: Vec<String>,
    pub features: FeatureRecipe,
    /// The parts of the interruption the model sees (all, unless an ablation switched some off).
    #[serde(default)]
    pub inputs: InputConfig,
}

/// A model directory that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: missing file")]
    Missing { path: PathBuf },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("model {model}: {reason}")]
    Hub { model: String, reason: String },
    #[error("{path}: format_version {found} is newer than this build reads ({FORMAT_VERSION}); upgrade bargein")]
    TooNew { path: PathBuf, found: u32 },
}

/// The student as a [`Classifier`].
pub struct StudentClassifier {
    pub config: StudentConfig,
    pub model: Student,
    /// The same weights in the fast single-example path, used by `classify`.
    pub fast: fast::FastStudent,
    pub encoder: LexicalEncoder,
    pub device: Device,
    pub dir: PathBuf,
}

fn need(path: PathBuf) -> Result<PathBuf, ModelError> {
    if path.is_file() {
        Ok(path)
    } else {
        Err(ModelError::Missing { path })
    }
}

impl StudentClassifier {
    /// Loads a model directory.
    pub fn load(dir: impl AsRef<Path>) -> Result<StudentClassifier, ModelError> {
        let dir = dir.as_ref();
        let cfg_path = need(dir.join("config.json"))?;
        let text = std::fs::read_to_string(&cfg_path)
            .map_err(|e| ModelError::Invalid { path: cfg_path.clone(), reason: e.to_string() })?;
        let raw: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| ModelError::Invalid { path: cfg_path.clone(), reason: e.to_string() })?;
        if let Some(v) = raw.get("format_version").and_then(|v| v.as_u64()) {
            if v as u32 > FORMAT_VERSION {
                return Err(ModelError::TooNew { path: cfg_path, found: v as u32 });
            }
        }
        let config: StudentConfig = serde_json::from_value(raw)
            .map_err(|e| ModelError::Invalid { path: cfg_path.clone(), reason: e.to_string() })?;
        if config.labels != Intent::ALL.iter().map(|i| i.as_str().to_string()).collect::<Vec<_>>() {
            return Err(ModelError::Invalid {
                path: cfg_path,
                reason: "labels must be the four intents in order".into(),
            });
        }
        if config.model.timing_dim != config.inputs.timing_dim() {
            return Err(ModelError::Invalid {
                path: cfg_path,
                reason: format!(
                    "model.timing_dim is {} but the inputs give {} timing values (overlap {})",
                    config.model.timing_dim,
                    config.inputs.timing_dim(),
                    if config.inputs.overlap { "on" } else { "off" }
                ),
            });
        }
        let tok_path = need(dir.join("tokenizer.json"))?;
        let tokenizer = load_tokenizer_file(&tok_path)
            .map_err(|e| ModelError::Invalid { path: tok_path.clone(), reason: e.to_string() })?;
        if tokenizer.get_vocab_size(true) != config.model.vocab_size {
            return Err(ModelError::Invalid {
                path: tok_path,
                reason: format!(
                    "{} tokens, config.json says {}",
                    tokenizer.get_vocab_size(true),
                    config.model.vocab_size
                ),
            });
        }
        let encoder = LexicalEncoder::new(tokenizer, config.lexical.clone())
            .map_err(|e| ModelError::Invalid { path: tok_path, reason: e.to_string() })?;
        let weights = need(dir.join("model.safetensors"))?;
        let device = Device::Cpu;
        let tensors = candle_core::safetensors::load(&weights, &device)
            .map_err(|e| ModelError::Invalid { path: weights.clone(), reason: e.to_string() })?;
        let fast = fast::FastStudent::new(&tensors, &config.model);
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &device);
        let model = Student::load(vb, &config.model)
            .map_err(|e| ModelError::Invalid { path: weights.clone(), reason: e.to_string() })?;
        let fast = fast.map_err(|e| ModelError::Invalid { path: weights, reason: e.to_string() })?;
        Ok(StudentClassifier { config, model, fast, encoder, device, dir: dir.to_path_buf() })
    }

    /// Calibrated probabilities for a batch of inputs.
    pub fn probs_batch(&self, inputs: &[&ModelInput]) -> candle_core::Result<Vec<[f32; 4]>> {
        let batch = make_batch(inputs, &self.config.model, self.encoder.pad, &self.device)?;
        let p = self.model.probs(&batch, self.config.temperature)?.to_vec2::<f32>()?;
        Ok(p.into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect())
    }
}

impl Classifier for StudentClassifier {
    fn name(&self) -> &str {
        "student"
    }

    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        let fail = |reason: String| ClassifyError::Failed { name: "student".into(), reason };
        let mi = model_input_with(&self.encoder, input, &self.config.inputs).map_err(|e| fail(e.to_string()))?;
        Ok(Probs(self.fast.probs(&mi, self.config.temperature)))
    }
}

/// A tensor's values as a flat f32 vector (for tests and the fast path).
pub fn flat(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}
