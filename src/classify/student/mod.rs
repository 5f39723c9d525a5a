//! The distilled student classifier: a small transformer over words, timing and acoustic tokens
//! (see [`model`]), loaded from a model directory (`config.json`, `model.safetensors`,
//! `tokenizer.json`, and `wide.json` / `wide.safetensors` when it has a linear companion, see
//! [`wide`]) and calibrated by a temperature fitted on dev.

pub mod fast;
pub mod hub;
pub mod inputs;
pub mod model;
pub mod wide;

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
    /// The linear companion (`wide.json`, `wide.safetensors`) and its weight; absent in models
    /// without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wide: Option<wide::WideConfig>,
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
    /// The linear companion, when `config.json` has one.
    pub wide: Option<wide::WideModel>,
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
        Self::load_with(dir.as_ref(), true)
    }

    /// Loads the transformer of a model directory alone, without its linear companion (for
    /// training a new one).
    pub fn load_transformer(dir: impl AsRef<Path>) -> Result<StudentClassifier, ModelError> {
        Self::load_with(dir.as_ref(), false)
    }

    fn load_with(dir: &Path, with_wide: bool) -> Result<StudentClassifier, ModelError> {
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
        let mut config: StudentConfig = serde_json::from_value(raw)
            .map_err(|e| ModelError::Invalid { path: cfg_path.clone(), reason: e.to_string() })?;
        if !with_wide {
            config.wide = None;
        }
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
        let wide = match &config.wide {
            Some(w) => Some(wide::WideModel::load(dir, w)?),
            None => None,
        };
        Ok(StudentClassifier { config, model, fast, encoder, wide, device, dir: dir.to_path_buf() })
    }

    /// The model's inputs for one interruption (with the linear companion's rows when it has one).
    pub fn input(&self, input: &Input<'_>) -> Result<ModelInput, crate::features::lexical::LexicalError> {
        let mut mi = model_input_with(&self.encoder, input, &self.config.inputs)?;
        if let Some(w) = &self.wide {
            let f = crate::features::wide::wide_features(input.user_text, input.said, input.unsaid, input.remaining_s);
            mi.wide = w.rows(&f);
        }
        Ok(mi)
    }

    /// Adds the linear companion's weighted logits to the transformer's.
    fn with_wide(&self, mut logits: [f32; 4], input: &ModelInput) -> [f32; 4] {
        if let (Some(w), Some(c)) = (&self.wide, &self.config.wide) {
            let l = w.logits(&input.wide);
            for k in 0..4 {
                logits[k] += c.weight as f32 * l[k];
            }
        }
        logits
    }

    /// Logits (before temperature) of one example, by the fast path.
    pub fn logits(&self, input: &ModelInput) -> [f32; 4] {
        self.with_wide(self.fast.logits(input), input)
    }

    /// Calibrated probabilities of one example, by the fast path.
    pub fn probs(&self, input: &ModelInput) -> [f32; 4] {
        softmax_t(self.logits(input), self.config.temperature)
    }

    /// Logits (before temperature) for a batch of inputs, by the candle model.
    pub fn logits_batch(&self, inputs: &[&ModelInput]) -> candle_core::Result<Vec<[f32; 4]>> {
        let batch = make_batch(inputs, &self.config.model, self.encoder.pad, &self.device)?;
        let l = self.model.forward(&batch)?.to_vec2::<f32>()?;
        Ok(l.into_iter().zip(inputs).map(|(r, mi)| self.with_wide([r[0], r[1], r[2], r[3]], mi)).collect())
    }

    /// Calibrated probabilities for a batch of inputs, by the candle model.
    pub fn probs_batch(&self, inputs: &[&ModelInput]) -> candle_core::Result<Vec<[f32; 4]>> {
        Ok(self.logits_batch(inputs)?.into_iter().map(|l| softmax_t(l, self.config.temperature)).collect())
    }
}

/// softmax(logits / temperature).
pub fn softmax_t(logits: [f32; 4], temperature: f64) -> [f32; 4] {
    let t = temperature as f32;
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e = logits.map(|v| ((v - m) / t).exp());
    let sum: f32 = e.iter().sum();
    e.map(|v| v / sum)
}

impl Classifier for StudentClassifier {
    fn name(&self) -> &str {
        "student"
    }

    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        let fail = |reason: String| ClassifyError::Failed { name: "student".into(), reason };
        let mi = self.input(input).map_err(|e| fail(e.to_string()))?;
        Ok(Probs(self.probs(&mi)))
    }
}

/// A tensor's values as a flat f32 vector (for tests and the fast path).
pub fn flat(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}
