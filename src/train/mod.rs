//! `bargein train`: distilling the student from the teacher-labelled corpus.
//!
//! AdamW with linear warm-up and linear decay; the loss mixes distillation against `soft_label`
//! (cross-entropy to the vote distribution) with class-weighted cross-entropy on `label`; the
//! acoustic tokens are dropped at random so one model serves text-only and audio hosts; early
//! stopping on dev macro-F1; weights initialised from a seeded generator, batches shuffled by
//! it, so the same seed gives the same model on the same machine. At the end the temperature is
//! fitted on dev (NLL) and the model directory is written atomically.

pub mod plots;
pub mod projection;
pub mod reference;
pub mod sentence;
pub mod vocab;
pub mod wide;

use crate::classify::student::{
    make_batch, model_input_with, InputConfig, ModelConfig, ModelInput, Student, StudentConfig, FORMAT_VERSION,
};
use crate::classify::Intent;
use crate::data::{atomic_write, read_cases, Case};
use crate::eval::Tally;
use crate::features::lexical::{LexicalConfig, LexicalEncoder};
use crate::features::summary::AcousticSummary;
use crate::features::text::robot_words;
use candle_core::{DType, Device, Tensor, D};
use candle_nn::{linear, Module, Optimizer, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {reason}")]
    Config { path: PathBuf, reason: String },
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error("{0}")]
    Other(String),
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
}

/// `training/NAME.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub name: String,
    pub seed: u64,
    pub train: PathBuf,
    pub dev: PathBuf,
    /// `rendered.jsonl` manifests (from `bargein render`) with audio for train and dev cases.
    #[serde(default)]
    pub audio: Vec<PathBuf>,
    /// Base tokenizer folder; its vocabulary is pruned to what the training data uses.
    pub tokenizer: PathBuf,
    #[serde(default = "yes")]
    pub prune_vocab: bool,
    /// Train a WordPiece vocabulary of at most this many pieces on the training texts instead
    /// of using the base tokenizer's (which then gives only the normaliser and pre-tokeniser);
    /// not with `init_embeddings`.
    #[serde(default)]
    pub train_vocab: Option<usize>,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub ffn: usize,
    #[serde(default)]
    pub lexical: LexicalConfig,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_frac: f64,
    pub weight_decay: f64,
    /// Weight of the distillation term (the rest is the hard-label cross-entropy).
    pub distill_weight: f64,
    pub class_weighting: bool,
    pub patience: usize,
    /// Probability of dropping the acoustic tokens of an example that has them.
    pub audio_dropout: f64,
    /// Evaluation sets reported in metrics.json and the card (skipped when absent).
    #[serde(default)]
    pub report: Vec<PathBuf>,
    #[serde(default = "default_fallback")]
    pub fallback_below: f64,
    /// A pretrained encoder's `model.safetensors` (e.g. all-MiniLM-L6-v2) whose word embeddings
    /// initialise the token embeddings, projected to `hidden` by a fixed seeded random projection.
    #[serde(default)]
    pub init_embeddings: Option<PathBuf>,
    /// Dropout on the embeddings and after attention and feed-forward, during training.
    #[serde(default)]
    pub dropout: f32,
    /// Word error rate of the synthetic ASR noise put on the user's words of half the training
    /// examples (a seeded noisy copy of each; 0 disables).
    #[serde(default)]
    pub asr_noise: f64,
    /// With `asr_noise`: how many differently seeded noisy copies to make; epoch `e` uses copy
    /// `e % copies`, so the model meets new recognition errors on the same cases (1 = one fixed
    /// copy, as before this switch existed).
    #[serde(default = "one")]
    pub asr_noise_copies: usize,
    /// Decay of an exponential moving average of the trained weights, updated after every step
    /// (0 disables). With it, dev is scored, and the best epoch kept, on the averaged weights.
    #[serde(default)]
    pub ema: f64,
    /// With `lexical.question_mark`: probability that a training example whose transcript has a
    /// `?` is shown without it (drawn per example and epoch), so that the model learns the mark
    /// as evidence for a question without learning its absence as evidence against one (a
    /// recogniser that does not punctuate never gives it). 0 disables.
    #[serde(default)]
    pub question_dropout: f64,
    /// Keep the token embeddings as initialised (e.g. projected from MiniLM) instead of
    /// training them: the largest block of parameters, and the one a small corpus overfits.
    #[serde(default)]
    pub freeze_token_embeddings: bool,
    /// With `init_embeddings`: train the token embeddings as the frozen pretrained rows (centred)
    /// times a learned projection to `hidden`, plus a learned per-token residual that starts at
    /// zero, instead of as one free table. The projection is shared by every token, so what the
    /// frequent words teach it moves the rare and unseen ones too. It starts as the random
    /// projection (the same first model); the saved model holds the folded table, so its keys,
    /// size and speed do not change.
    #[serde(default)]
    pub learned_projection: bool,
    /// With `init_embeddings` and `lexical_head`: train the lexical head's rows as the frozen
    /// centred pretrained rows times a learned projection to the four logits (one per segment,
    /// starting at zero), plus the head's own rows as a residual, so that a word the corpus
    /// hardly has still scores by what it resembles. Folded into `lexical_head.weight` when saved.
    #[serde(default)]
    pub head_projection: bool,
    /// With `learned_projection` or `head_projection`: the weight decay of the residual tables
    /// (the rest keeps `weight_decay`). A stronger pull to zero makes each token lean on its
    /// projected pretrained row unless the corpus shows it often enough to differ. Unset: the
    /// residuals decay like everything else.
    #[serde(default)]
    pub residual_weight_decay: Option<f64>,
    /// Add the linear bag-of-tokens head beside the encoder (`ModelConfig::lexical_head`).
    #[serde(default)]
    pub lexical_head: bool,
    /// A pretrained sentence encoder's folder (all-MiniLM-L6-v2: `config.json`,
    /// `tokenizer.json`, `model.safetensors`) whose embeddings of the user's words are an
    /// auxiliary training target (see `sentence_distill`).
    #[serde(default)]
    pub sentence_teacher: Option<PathBuf>,
    /// Weight of the auxiliary loss that regresses the student's pooled user-token states,
    /// through a training-only projection, onto the standardised `sentence_teacher` embedding of
    /// the clean user words (the same target for the noisy and unmarked copies). 0 disables.
    #[serde(default)]
    pub sentence_distill: f64,
    /// The parts of the interruption the model sees (`[inputs]`: `user_words`, `unsaid_words`,
    /// `timing`; all on by default), for ablations; written into `config.json`.
    #[serde(default)]
    pub inputs: InputConfig,
    /// Train the linear companion ([`wide`]) after the transformer and join it (`wide.json`,
    /// `wide.safetensors`).
    #[serde(default)]
    pub wide: bool,
    /// Its full-batch gradient-descent iterations.
    #[serde(default = "wide_iterations")]
    pub wide_iterations: usize,
    /// Its L2 penalty (on the mean loss).
    #[serde(default = "wide_l2")]
    pub wide_l2: f64,
    /// Its features seen in fewer training examples than this are left out.
    #[serde(default = "two")]
    pub wide_min_count: usize,
}

fn wide_iterations() -> usize {
    300
}

fn wide_l2() -> f64 {
    1e-4
}

fn two() -> usize {
    2
}

fn one() -> usize {
    1
}

fn yes() -> bool {
    true
}
fn default_fallback() -> f64 {
    0.6
}

impl TrainConfig {
    pub fn load(path: &Path) -> Result<TrainConfig, TrainError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
        let cfg: TrainConfig =
            toml::from_str(&text).map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
        cfg.check().map_err(|reason| TrainError::Config { path: path.into(), reason })?;
        Ok(cfg)
    }

    /// Ranges `serde` cannot express.
    fn check(&self) -> Result<(), String> {
        if !(0.0..1.0).contains(&self.ema) {
            return Err(format!("ema = {}: the decay must be in [0, 1) (0 = off)", self.ema));
        }
        if self.asr_noise_copies == 0 {
            return Err("asr_noise_copies = 0: at least one noisy copy".into());
        }
        if !(self.sentence_distill >= 0.0 && self.sentence_distill.is_finite()) {
            return Err(format!("sentence_distill = {}: the weight must be 0 or more", self.sentence_distill));
        }
        if self.learned_projection && self.init_embeddings.is_none() {
            return Err("learned_projection without init_embeddings: it projects the pretrained rows".into());
        }
        if self.learned_projection && self.freeze_token_embeddings {
            return Err(
                "learned_projection with freeze_token_embeddings: the projection and residual are trained".into()
            );
        }
        if self.head_projection && !(self.init_embeddings.is_some() && self.lexical_head) {
            return Err("head_projection without init_embeddings and lexical_head: it projects the pretrained \
                        rows onto the lexical head"
                .into());
        }
        if let Some(d) = self.residual_weight_decay {
            if !(d >= 0.0 && d.is_finite()) {
                return Err(format!("residual_weight_decay = {d}: the decay must be 0 or more"));
            }
            if !(self.learned_projection || self.head_projection) {
                return Err("residual_weight_decay without learned_projection or head_projection: there is no \
                            residual table"
                    .into());
            }
        }
        if self.wide_l2 < 0.0 || !self.wide_l2.is_finite() {
            return Err(format!("wide_l2 = {}: the penalty must be 0 or more", self.wide_l2));
        }
        if self.sentence_distill > 0.0 && self.sentence_teacher.is_none() {
            return Err("sentence_distill without sentence_teacher: name the sentence encoder's folder".into());
        }
        Ok(())
    }

    /// The sentence encoder's folder when the auxiliary sentence-embedding loss is on.
    pub fn sentence_teacher_on(&self) -> Option<&Path> {
        self.sentence_teacher.as_deref().filter(|_| self.sentence_distill > 0.0)
    }

    /// Whether the moving average of the weights is on.
    pub fn ema_on(&self) -> bool {
        self.ema > 0.0 && self.ema < 1.0
    }
}

/// One epoch's figures.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    pub dev_macro_f1: f64,
    pub dev_accuracy: f64,
    pub seconds: f64,
}

/// What `train` returns and writes to `metrics.json` (with the evaluation reports added by the
/// caller).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    pub name: String,
    pub best_epoch: usize,
    pub epochs: Vec<EpochLog>,
    pub temperature: f64,
    pub dev_nll_before: f64,
    pub dev_nll_after: f64,
    pub dev_ece_before: f64,
    pub dev_ece_after: f64,
    pub parameters: usize,
    pub vocab_size: usize,
    pub train_examples: usize,
    pub train_with_audio: usize,
    pub seconds: f64,
    /// Calibrated probabilities of the first dev cases (text only), computed in memory before
    /// saving: a saved and reloaded model must give the same.
    pub dev_sample_probs: Vec<[f32; 4]>,
    /// Dev confusion of the selected model (argmax, rows = true label), text only.
    #[serde(default)]
    pub dev_confusion_text: plots::Confusion,
    /// The same with the acoustic tokens, where dev has rendered audio.
    #[serde(default)]
    pub dev_confusion_audio: Option<plots::Confusion>,
    /// The linear companion, when the recipe has one ([`wide::attach`]); the temperature, the
    /// calibration, the sample probabilities and the confusions above are then the joined
    /// model's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wide: Option<wide::WideReport>,
}

/// Acoustic summaries by case id, from render manifests.
pub fn load_audio(manifests: &[PathBuf]) -> Result<HashMap<String, AcousticSummary>, TrainError> {
    load_audio_of(manifests, |_| true)
}

/// [`load_audio`] for the cases whose id `keep` accepts.
pub fn load_audio_of(
    manifests: &[PathBuf],
    keep: impl Fn(&str) -> bool,
) -> Result<HashMap<String, AcousticSummary>, TrainError> {
    let mut jobs: Vec<(String, PathBuf)> = Vec::new();
    for m in manifests {
        if !m.is_file() {
            continue;
        }
        let dir = m.parent().unwrap_or(Path::new("."));
        for c in read_cases(m)? {
            if let Some(a) = c.audio.as_ref().filter(|_| keep(&c.id)) {
                jobs.push((c.id.clone(), dir.join(a)));
            }
        }
    }
    let results: Vec<Option<(String, AcousticSummary)>> = std::thread::scope(|s| {
        let half = jobs.len().div_ceil(2).max(1);
        let handles: Vec<_> = jobs
            .chunks(half)
            .map(|chunk| {
                s.spawn(move || {
                    chunk
                        .iter()
                        .map(|(id, p)| {
                            let a = crate::features::audio::read_wav(p).ok()?;
                            let x = crate::features::audio::resample_to_16k(&a.samples, a.rate).ok()?;
                            let ai = crate::pipeline::audio_input(&x, &Default::default(), None)?;
                            Some((id.clone(), ai.summary))
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("audio worker")).collect()
    });
    Ok(results.into_iter().flatten().collect())
}

/// Class weights of the cross-entropy: inverse label frequency in `cases`, mean 1 (all 1 when
/// `enabled` is false). Every case must have a label.
pub(crate) fn class_weights(cases: &[Case], enabled: bool) -> [f32; 4] {
    if !enabled {
        return [1.0; 4];
    }
    let mut freq = [0f64; 4];
    for c in cases {
        freq[c.label.expect("training cases are labelled").index()] += 1.0;
    }
    let inv = freq.map(|f| if f > 0.0 { 1.0 / f } else { 0.0 });
    let mean = inv.iter().sum::<f64>() / 4.0;
    inv.map(|w| (w / mean) as f32)
}

/// The model input of a case (text only, or with its acoustic summary).
pub fn case_input(
    enc: &LexicalEncoder,
    case: &Case,
    acoustic: Option<&AcousticSummary>,
) -> Result<ModelInput, TrainError> {
    case_input_with(enc, case, acoustic, &InputConfig::default())
}

/// [`case_input`] with some parts of the input switched off.
pub fn case_input_with(
    enc: &LexicalEncoder,
    case: &Case,
    acoustic: Option<&AcousticSummary>,
    parts: &InputConfig,
) -> Result<ModelInput, TrainError> {
    let words = robot_words(&case.robot_text);
    let mut q = crate::pipeline::Query::from_case(case);
    q.acoustic = acoustic.cloned();
    model_input_with(enc, &q.input(&words, case.said(), case.remaining()), parts)
        .map_err(|e| TrainError::Other(format!("{}: {e}", case.id)))
}

/// The inputs a trained model builds for `case` (with its linear companion's rows, when it has
/// one): what [`crate::classify::StudentClassifier`]'s `classify` feeds it.
pub fn student_case_input(
    student: &crate::classify::StudentClassifier,
    case: &Case,
    acoustic: Option<&AcousticSummary>,
) -> Result<ModelInput, TrainError> {
    let words = robot_words(&case.robot_text);
    let mut q = crate::pipeline::Query::from_case(case);
    q.acoustic = acoustic.cloned();
    student
        .input(&q.input(&words, case.said(), case.remaining()))
        .map_err(|e| TrainError::Other(format!("{}: {e}", case.id)))
}

fn soft_target(c: &Case) -> [f32; 4] {
    c.soft_label.unwrap_or_else(|| {
        let mut p = [0.0; 4];
        p[c.label.expect("training cases are labelled").index()] = 1.0;
        p
    })
}

/// Seeded initialisation, as PyTorch's defaults: embeddings N(0, 1), linear weights and biases
/// U(-1/sqrt(fan_in), 1/sqrt(fan_in)), layer-norm scales 1 and shifts 0.
pub fn init_weights(varmap: &VarMap, seed: u64) -> Result<(), TrainError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let dims = shape.dims().to_vec();
        let values: Vec<f32> = if name.starts_with("lexical_head") {
            vec![0.0; n] // starts as the plain encoder
        } else if name.contains("norm") {
            vec![if name.ends_with("weight") { 1.0 } else { 0.0 }; n]
        } else if name.starts_with("embeddings.") && !name.contains("timing") && !name.contains("acoustic") {
            (0..n)
                .map(|_| {
                    // Box-Muller
                    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
                    let u2: f32 = rng.random();
                    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
                })
                .collect()
        } else {
            // linear: weight [out, in], bias [out]; the bound uses fan_in of the layer
            let fan_in = if name.ends_with("weight") { dims[dims.len() - 1] } else { fan_in_of(&data, name) };
            let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        var.set(&Tensor::from_vec(values, shape, var.device())?)?;
    }
    Ok(())
}

/// Token embeddings from a pretrained encoder's word embeddings (rows of the kept vocabulary),
/// projected to `hidden` with a seeded Gaussian matrix and scaled to unit variance.
pub fn init_from_pretrained(
    varmap: &VarMap,
    path: &Path,
    kept: &[u32],
    hidden: usize,
    seed: u64,
) -> Result<(), TrainError> {
    let (rows, proj) = pretrained_rows(path, kept, hidden, seed)?;
    let projected = rows.matmul(&proj)?;
    let centred = projected.broadcast_sub(&projected.mean_keepdim(0)?)?;
    let std = centred.sqr()?.mean_all()?.sqrt()?.to_scalar::<f32>()?;
    let scaled = (centred / std.max(1e-6) as f64)?;
    let data = varmap.data().lock().expect("varmap lock");
    data["embeddings.tokens.weight"].set(&scaled)?;
    Ok(())
}

/// For `learned_projection`: the pretrained rows of the kept vocabulary, centred (`[V, width]`,
/// frozen), and the projection `[width, hidden]` that starts training, the random projection
/// of [`init_from_pretrained`] with its scale folded in (so the first table is the same).
pub fn projection_start(path: &Path, kept: &[u32], hidden: usize, seed: u64) -> Result<(Tensor, Tensor), TrainError> {
    let (rows, proj) = pretrained_rows(path, kept, hidden, seed)?;
    let centred_rows = rows.broadcast_sub(&rows.mean_keepdim(0)?)?;
    let projected = centred_rows.matmul(&proj)?;
    let std = projected.sqr()?.mean_all()?.sqrt()?.to_scalar::<f32>()?;
    Ok((centred_rows, (proj / std.max(1e-6) as f64)?))
}

/// The pretrained word embeddings' rows of `kept` (`[V, width]`) and the seeded Gaussian
/// projection `[width, hidden]`.
fn pretrained_rows(path: &Path, kept: &[u32], hidden: usize, seed: u64) -> Result<(Tensor, Tensor), TrainError> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
    let emb =
        tensors.iter().find(|(k, _)| k.ends_with("word_embeddings.weight")).map(|(_, t)| t.clone()).ok_or_else(
            || TrainError::Config { path: path.into(), reason: "no word_embeddings.weight tensor".into() },
        )?;
    let (_, width) = emb.dims2()?;
    let idx = Tensor::new(kept, &Device::Cpu)?;
    let rows = emb.to_dtype(DType::F32)?.index_select(&idx, 0)?; // [V, width]
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe11b);
    let proj: Vec<f32> = (0..width * hidden)
        .map(|_| {
            let u1: f32 = rng.random_range(f32::EPSILON..1.0);
            let u2: f32 = rng.random();
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
        })
        .collect();
    Ok((rows, Tensor::from_vec(proj, (width, hidden), &Device::Cpu)?))
}

/// One backward pass and a step of each optimiser (the second one, when there is one, holds
/// variables of its own).
fn step_all(opt: &mut candle_nn::AdamW, other: Option<&mut candle_nn::AdamW>, loss: &Tensor) -> Result<(), TrainError> {
    let grads = loss.backward()?;
    opt.step(&grads)?;
    if let Some(o) = other {
        o.step(&grads)?;
    }
    Ok(())
}

fn fan_in_of(data: &HashMap<String, candle_core::Var>, bias_name: &str) -> usize {
    let w = bias_name.trim_end_matches("bias").to_string() + "weight";
    data.get(&w).map_or(1, |v| *v.shape().dims().last().unwrap_or(&1))
}

/// Predicted probabilities (softmax of logits / t) for `inputs`, in batches.
fn predict(model: &Student, inputs: &[&ModelInput], pad: u32, t: f64) -> Result<Vec<[f32; 4]>, TrainError> {
    Ok(logits_of(model, inputs, pad)?.iter().map(|l| softmax_t(l, t).map(|p| p as f32)).collect())
}

fn logits_of(model: &Student, inputs: &[&ModelInput], pad: u32) -> Result<Vec<[f32; 4]>, TrainError> {
    let mut out = Vec::with_capacity(inputs.len());
    for chunk in inputs.chunks(256) {
        let batch = make_batch(chunk, &model.config, pad, &Device::Cpu)?;
        out.extend(model.forward(&batch)?.to_vec2::<f32>()?.into_iter().map(|r| [r[0], r[1], r[2], r[3]]));
    }
    Ok(out)
}

fn scores(probs: &[[f32; 4]], labels: &[Intent]) -> (f64, f64) {
    let mut t = Tally::default();
    for (p, l) in probs.iter().zip(labels) {
        t.add(*l, crate::classify::Probs(*p).top().0);
    }
    (t.macro_f1(), t.accuracy())
}

/// Confusion matrix (rows = true label) of the argmax of `probs`.
pub fn confusion_of(probs: &[[f32; 4]], labels: &[Intent]) -> plots::Confusion {
    let mut m = [[0usize; 4]; 4];
    for (p, l) in probs.iter().zip(labels) {
        m[l.index()][crate::classify::Probs(*p).top().0.index()] += 1;
    }
    m
}

fn softmax_t(l: &[f32; 4], t: f64) -> [f64; 4] {
    let m = l.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let e = l.map(|x| ((x as f64 - m) / t).exp());
    let s: f64 = e.iter().sum();
    e.map(|x| x / s)
}

/// Mean negative log-likelihood of the labels at temperature `t`.
pub fn nll(logits: &[[f32; 4]], labels: &[Intent], t: f64) -> f64 {
    logits.iter().zip(labels).map(|(l, y)| -softmax_t(l, t)[y.index()].max(1e-12).ln()).sum::<f64>()
        / logits.len().max(1) as f64
}

/// Expected calibration error over 10 confidence bins.
pub fn ece(logits: &[[f32; 4]], labels: &[Intent], t: f64) -> f64 {
    let mut bins = [(0.0f64, 0.0f64, 0usize); 10];
    for (l, y) in logits.iter().zip(labels) {
        let p = softmax_t(l, t);
        let (k, conf) = p.iter().enumerate().fold((0, 0.0), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
        let bin = ((conf * 10.0) as usize).min(9);
        bins[bin].0 += conf;
        bins[bin].1 += (k == y.index()) as u8 as f64;
        bins[bin].2 += 1;
    }
    let n = logits.len().max(1) as f64;
    bins.iter().map(|(c, a, k)| if *k == 0 { 0.0 } else { (*k as f64 / n) * ((c - a) / *k as f64).abs() }).sum()
}

/// Trains a student as `cfg` says and writes the model directory `out`. `progress` gets one call
/// per step (step, total steps, running loss) and one per epoch.
pub fn train(cfg: &TrainConfig, out: &Path, mut progress: impl FnMut(Progress)) -> Result<TrainReport, TrainError> {
    let started = std::time::Instant::now();
    let train_cases = read_cases(&cfg.train)?;
    let dev_cases = read_cases(&cfg.dev)?;
    for c in train_cases.iter().chain(&dev_cases) {
        if c.label.is_none() {
            return Err(TrainError::Other(format!("case {} has no label", c.id)));
        }
    }
    // vocabulary
    let base_path = cfg.tokenizer.join("tokenizer.json");
    let base_json = std::fs::read_to_string(&base_path)
        .map_err(|e| TrainError::Config { path: base_path.clone(), reason: e.to_string() })?;
    if cfg.train_vocab.is_some() && cfg.init_embeddings.is_some() {
        return Err(TrainError::Other(
            "train_vocab and init_embeddings together: pretrained embeddings need the pretrained vocabulary".into(),
        ));
    }
    let (tok_json, kept_ids) = if let Some(size) = cfg.train_vocab {
        let mut texts: Vec<String> = Vec::new();
        for c in &train_cases {
            texts.push(c.robot_text.clone());
            texts.push(c.user_text.clone());
        }
        (vocab::train_wordpiece(&base_json, &texts, size).map_err(TrainError::Other)?, Vec::new())
    } else if cfg.prune_vocab {
        let mut texts: Vec<String> = Vec::new();
        for c in &train_cases {
            texts.push(c.robot_text.clone());
            texts.push(c.user_text.clone());
        }
        vocab::prune(&base_json, &texts).map_err(TrainError::Other)?
    } else {
        let n = <tokenizers::Tokenizer as std::str::FromStr>::from_str(&base_json)
            .map_err(|e| TrainError::Other(e.to_string()))?
            .get_vocab_size(true);
        (base_json, (0..n as u32).collect())
    };
    let mut tokenizer = <tokenizers::Tokenizer as std::str::FromStr>::from_str(&tok_json)
        .map_err(|e| TrainError::Other(e.to_string()))?;
    tokenizer.with_padding(None);
    tokenizer.with_truncation(None).map_err(|e| TrainError::Other(e.to_string()))?;
    let vocab_size = tokenizer.get_vocab_size(true);
    let enc = LexicalEncoder::new(tokenizer, cfg.lexical.clone()).map_err(|e| TrainError::Other(e.to_string()))?;
    // inputs
    let audio = load_audio(&cfg.audio)?;
    let inputs_of = |cases: &[Case]| -> Result<(Vec<ModelInput>, Vec<Option<ModelInput>>), TrainError> {
        let text = cases.iter().map(|c| case_input_with(&enc, c, None, &cfg.inputs)).collect::<Result<_, _>>()?;
        let with_audio = cases
            .iter()
            .map(|c| audio.get(&c.id).map(|a| case_input_with(&enc, c, Some(a), &cfg.inputs)).transpose())
            .collect::<Result<_, _>>()?;
        Ok((text, with_audio))
    };
    let (train_text, train_audio) = inputs_of(&train_cases)?;
    // seeded noisy copies of every training example, one of them used for half of the examples
    // each epoch (copy 0 has the run's seed, so one copy is what the switch always gave)
    let mut noisy_copies: Vec<(Vec<ModelInput>, Vec<Option<ModelInput>>)> = Vec::new();
    if cfg.asr_noise > 0.0 {
        for k in 0..cfg.asr_noise_copies.max(1) as u64 {
            let mut noisy_cases = train_cases.clone();
            crate::eval::add_asr_noise(&mut noisy_cases, cfg.asr_noise, cfg.seed.wrapping_add(k * 0x9e37_79b9));
            noisy_copies.push(inputs_of(&noisy_cases)?);
        }
    }
    // for question_dropout: which examples have a question mark, and their inputs without it
    let marked: Vec<bool> = if cfg.question_dropout > 0.0 && cfg.lexical.question_mark {
        train_cases.iter().map(|c| c.user_text.contains('?')).collect()
    } else {
        Vec::new()
    };
    let (unmarked_text, unmarked_audio) = if marked.contains(&true) {
        let mut plain = train_cases.clone();
        plain.iter_mut().for_each(|c| c.user_text = c.user_text.replace('?', " "));
        inputs_of(&plain)?
    } else {
        (Vec::new(), Vec::new())
    };
    let dev_text: Vec<ModelInput> =
        dev_cases.iter().map(|c| case_input_with(&enc, c, None, &cfg.inputs)).collect::<Result<_, _>>()?;
    let dev_audio: Vec<ModelInput> = dev_cases
        .iter()
        .zip(&dev_text)
        .map(|(c, t)| match audio.get(&c.id) {
            Some(a) => case_input_with(&enc, c, Some(a), &cfg.inputs),
            None => Ok(t.clone()),
        })
        .collect::<Result<_, _>>()?;
    let dev_labels: Vec<Intent> = dev_cases.iter().map(|c| c.label.unwrap()).collect();
    let with_audio = train_audio.iter().filter(|a| a.is_some()).count();
    // model
    let mcfg = ModelConfig {
        vocab_size,
        hidden: cfg.hidden,
        layers: cfg.layers,
        heads: cfg.heads,
        ffn: cfg.ffn,
        max_tokens: cfg.lexical.max_len,
        acoustic_tokens: crate::features::summary::N_TOKENS,
        acoustic_dim: crate::features::summary::TOKEN_DIM,
        timing_dim: cfg.inputs.timing_dim(),
        layer_norm_eps: 1e-5,
        labels: 4,
        lexical_head: cfg.lexical_head,
    };
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = Student::load(VarBuilder::from_varmap(&varmap, DType::F32, &dev), &mcfg)?;
    init_weights(&varmap, cfg.seed)?;
    // with learned_projection the table starts as a zero residual instead (below)
    if let Some(path) = cfg.init_embeddings.as_ref().filter(|_| !cfg.learned_projection) {
        init_from_pretrained(&varmap, path, &kept_ids, cfg.hidden, cfg.seed)?;
    }
    let parameters: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    // learned_projection / head_projection: frozen centred pretrained rows, trained projections
    // (training only, averaged with the rest) and the student's own tables as the residuals
    let projections = match &cfg.init_embeddings {
        Some(path) if cfg.learned_projection || cfg.head_projection => {
            let (rows, start) = projection_start(path, &kept_ids, cfg.hidden, cfg.seed)?;
            let data = varmap.data().lock().expect("varmap lock");
            let tokens = Some(data["embeddings.tokens.weight"].clone()).filter(|_| cfg.learned_projection);
            let head = data.get("lexical_head.weight").cloned().filter(|_| cfg.head_projection);
            Some(projection::Projections::new(rows, tokens.map(|t| (t, &start)), head, mcfg.labels)?)
        }
        _ => None,
    };
    let trained: Vec<candle_core::Var> = {
        let data = varmap.data().lock().expect("varmap lock");
        let mut named: Vec<(&String, &candle_core::Var)> = data
            .iter()
            .filter(|(k, _)| !(cfg.freeze_token_embeddings && k.as_str() == "embeddings.tokens.weight"))
            .collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        named.into_iter().map(|(_, v)| v.clone()).chain(projections.iter().flat_map(|p| p.vars())).collect()
    };
    let ema_vars: Vec<candle_core::Var> = if cfg.ema_on() { trained.clone() } else { Vec::new() };
    // the auxiliary sentence-embedding target and its training-only projection (not saved)
    let aux_map = VarMap::new();
    let sentence = match cfg.sentence_teacher_on() {
        Some(dir) => {
            let texts: Vec<&str> = train_cases.iter().map(|c| c.user_text.as_str()).collect();
            let targets = sentence::sentence_targets(dir, &texts)?;
            let proj = linear(
                cfg.hidden,
                targets.dim,
                VarBuilder::from_varmap(&aux_map, DType::F32, &dev).pp("sentence_proj"),
            )?;
            init_weights(&aux_map, cfg.seed ^ 0x5e47)?;
            Some((targets, proj))
        }
        None => None,
    };
    let trained: Vec<candle_core::Var> = {
        let data = aux_map.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        trained.into_iter().chain(names.into_iter().map(|k| data[k].clone())).collect()
    };
    let mut ema: Vec<Tensor> = ema_vars.iter().map(|v| v.as_tensor().detach().copy()).collect::<Result<_, _>>()?;
    // residual_weight_decay: the residual tables get an optimiser of their own (AdamW is per
    // variable, so the split changes nothing else)
    let residual_vars: Vec<candle_core::Var> = match (&projections, cfg.residual_weight_decay) {
        (Some(p), Some(_)) => p.residuals(),
        _ => Vec::new(),
    };
    let is_residual = |v: &candle_core::Var| residual_vars.iter().any(|r| r.as_tensor().id() == v.as_tensor().id());
    let (residual_trained, trained): (Vec<_>, Vec<_>) = trained.into_iter().partition(|v| is_residual(v));
    let mut opt = candle_nn::AdamW::new(
        trained,
        candle_nn::ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() },
    )?;
    let mut residual_opt = match cfg.residual_weight_decay {
        Some(decay) if !residual_trained.is_empty() => Some(candle_nn::AdamW::new(
            residual_trained,
            candle_nn::ParamsAdamW { lr: cfg.lr, weight_decay: decay, ..Default::default() },
        )?),
        _ => None,
    };
    let weights = class_weights(&train_cases, cfg.class_weighting);
    let class_w = Tensor::new(&weights, &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed);
    let mut drop_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xd409);
    let steps_per_epoch = train_cases.len().div_ceil(cfg.batch_size.max(1));
    let total = steps_per_epoch * cfg.epochs.max(1);
    let warmup = ((total as f64) * cfg.warmup_frac).round().max(1.0) as usize;
    let mut step = 0usize;
    let mut logs = Vec::new();
    // (dev score, epoch, weights)
    let mut best: Option<(f64, usize, Snapshot)> = None;
    let mut since_best = 0;
    for epoch in 1..=cfg.epochs {
        let t0 = std::time::Instant::now();
        let mut order: Vec<usize> = (0..train_cases.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let mut loss_sum = 0.0;
        let copy = noisy_copies.get(epoch % noisy_copies.len().max(1));
        let (noisy_text, noisy_audio) = (copy.map(|n| &n.0), copy.map(|n| &n.1));
        for chunk in order.chunks(cfg.batch_size.max(1)) {
            let lr = if step < warmup {
                cfg.lr * (step + 1) as f64 / warmup as f64
            } else {
                cfg.lr * (1.0 - (step - warmup) as f64 / (total - warmup).max(1) as f64).max(0.02)
            };
            opt.set_learning_rate(lr);
            if let Some(o) = residual_opt.as_mut() {
                o.set_learning_rate(lr);
            }
            let examples: Vec<&ModelInput> = chunk
                .iter()
                .map(|&i| {
                    let noisy = noisy_text.is_some() && rng.random_bool(0.5);
                    let (text, with_audio) = match (noisy, noisy_text, noisy_audio) {
                        (true, Some(t), Some(a)) => (&t[i], &a[i]),
                        _ if marked.get(i) == Some(&true) && rng.random_bool(cfg.question_dropout.min(1.0)) => {
                            (&unmarked_text[i], &unmarked_audio[i])
                        }
                        _ => (&train_text[i], &train_audio[i]),
                    };
                    match with_audio {
                        Some(a) if rng.random::<f64>() >= cfg.audio_dropout => a,
                        _ => text,
                    }
                })
                .collect();
            let batch = make_batch(&examples, &mcfg, enc.pad, &dev)?;
            let offsets = projections.as_ref().map(|p| p.offsets(&batch)).transpose()?;
            let (logits, states) = model.forward_states_with(
                &batch,
                offsets.as_ref().map(|o| o.as_offsets()).unwrap_or_default(),
                Some(crate::classify::student::model::DropoutRng { p: cfg.dropout, rng: &mut drop_rng }),
            )?;
            let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
            let soft: Vec<f32> = chunk.iter().flat_map(|&i| soft_target(&train_cases[i])).collect();
            let soft = Tensor::from_vec(soft, (chunk.len(), 4), &dev)?;
            let hard: Vec<f32> = chunk
                .iter()
                .flat_map(|&i| {
                    let mut o = [0f32; 4];
                    o[train_cases[i].label.unwrap().index()] = 1.0;
                    o
                })
                .collect();
            let hard = Tensor::from_vec(hard, (chunk.len(), 4), &dev)?.broadcast_mul(&class_w)?;
            let distill = (soft * &logp)?.sum(1)?.mean(0)?.neg()?;
            let ce = ((hard.clone() * &logp)?.sum_all()? / hard.sum_all()?)?.neg()?;
            let loss = ((distill * cfg.distill_weight)? + (ce * (1.0 - cfg.distill_weight))?)?;
            match &sentence {
                Some((targets, proj)) => {
                    // the mean of the final states over the user's tokens ([CLS], words, [SEP]: type 0)
                    let (b, l) = batch.ids.dims2()?;
                    let user: Vec<f32> = examples
                        .iter()
                        .flat_map(|e| (0..l).map(|j| if e.type_ids.get(j) == Some(&0) { 1.0 } else { 0.0 }))
                        .collect();
                    let user = Tensor::from_vec(user, (b, l, 1), &dev)?;
                    let pooled = states.narrow(1, 0, l)?.broadcast_mul(&user)?.sum(1)?.broadcast_div(&user.sum(1)?)?;
                    let target: Vec<f32> = chunk.iter().flat_map(|&i| targets.rows[i].iter().copied()).collect();
                    let target = Tensor::from_vec(target, (b, targets.dim), &dev)?;
                    let mse = (proj.forward(&pooled)? - target)?.sqr()?.mean_all()?;
                    step_all(&mut opt, residual_opt.as_mut(), &(&loss + (mse * cfg.sentence_distill)?)?)?;
                }
                None => step_all(&mut opt, residual_opt.as_mut(), &loss)?,
            }
            if cfg.ema_on() {
                // warm-up of the average: early steps weigh the young weights less
                let d = cfg.ema.min((1 + step) as f64 / (10 + step) as f64);
                for (e, v) in ema.iter_mut().zip(&ema_vars) {
                    *e = (e.affine(d, 0.0)? + v.as_tensor().detach().affine(1.0 - d, 0.0)?)?;
                }
            }
            let l = loss.to_scalar::<f32>()? as f64;
            loss_sum += l;
            step += 1;
            progress(Progress::Step { step, total, loss: l });
        }
        // with the average on, dev sees (and a snapshot keeps) the averaged weights
        let raw: Vec<Tensor> = ema_vars.iter().map(|v| v.as_tensor().copy()).collect::<Result<_, _>>()?;
        for (v, e) in ema_vars.iter().zip(&ema) {
            v.set(e)?;
        }
        // with the projections, dev (and a snapshot) see the folded tables: residual + rows . projection
        let residuals = projections.as_ref().map(|p| p.fold()).transpose()?;
        let dev_refs: Vec<&ModelInput> = dev_text.iter().collect();
        let dev_audio_refs: Vec<&ModelInput> = dev_audio.iter().collect();
        let (f1_text, acc_text) = scores(&predict(&model, &dev_refs, enc.pad, 1.0)?, &dev_labels);
        let (f1_audio, acc_audio) = scores(&predict(&model, &dev_audio_refs, enc.pad, 1.0)?, &dev_labels);
        // one model serves both hosts: select on the mean of text-only and text+audio
        let f1 = (f1_text + f1_audio) / 2.0;
        let log = EpochLog {
            epoch,
            train_loss: loss_sum / steps_per_epoch as f64,
            dev_macro_f1: f1,
            dev_accuracy: (acc_text + acc_audio) / 2.0,
            seconds: t0.elapsed().as_secs_f64(),
        };
        progress(Progress::Epoch(log.clone()));
        logs.push(log);
        if best.as_ref().is_none_or(|(b, _, _)| f1 > *b) {
            let snapshot = varmap
                .data()
                .lock()
                .expect("varmap")
                .iter()
                .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
                .collect::<Result<Vec<_>, candle_core::Error>>()?;
            best = Some((f1, epoch, snapshot));
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= cfg.patience {
                break;
            }
        }
        // training goes on from the raw weights (and the residual tables, unfolded)
        if let (Some(p), Some(r)) = (&projections, residuals) {
            p.unfold(r)?;
        }
        for (v, r) in ema_vars.iter().zip(&raw) {
            v.set(r)?;
        }
    }
    let (_, best_epoch, snapshot) = best.ok_or_else(|| TrainError::Other("no epoch ran".into()))?;
    {
        let data = varmap.data().lock().expect("varmap");
        for (k, t) in &snapshot {
            data[k].set(t)?;
        }
    }
    // temperature on dev (text-only and audio inputs together)
    let dev_all: Vec<&ModelInput> = dev_text.iter().chain(dev_audio.iter()).collect();
    let dev_all_labels: Vec<Intent> = dev_labels.iter().chain(dev_labels.iter()).copied().collect();
    let logits = logits_of(&model, &dev_all, enc.pad)?;
    let (mut best_t, mut best_nll) = (1.0, nll(&logits, &dev_all_labels, 1.0));
    let mut t = 0.5;
    while t <= 5.0 + 1e-9 {
        let v = nll(&logits, &dev_all_labels, t);
        if v < best_nll {
            best_nll = v;
            best_t = t;
        }
        t += 0.05;
    }
    let sample: Vec<&ModelInput> = dev_text.iter().take(8).collect();
    let dev_sample_probs = predict(&model, &sample, enc.pad, (best_t * 100.0).round() / 100.0)?;
    let dev_refs: Vec<&ModelInput> = dev_text.iter().collect();
    let dev_confusion_text = confusion_of(&predict(&model, &dev_refs, enc.pad, 1.0)?, &dev_labels);
    let dev_confusion_audio = if dev_cases.iter().any(|c| audio.contains_key(&c.id)) {
        let refs: Vec<&ModelInput> = dev_audio.iter().collect();
        Some(confusion_of(&predict(&model, &refs, enc.pad, 1.0)?, &dev_labels))
    } else {
        None
    };
    let report = TrainReport {
        dev_sample_probs,
        dev_confusion_text,
        dev_confusion_audio,
        name: cfg.name.clone(),
        best_epoch,
        epochs: logs,
        temperature: (best_t * 100.0).round() / 100.0,
        dev_nll_before: nll(&logits, &dev_all_labels, 1.0),
        dev_nll_after: best_nll,
        dev_ece_before: ece(&logits, &dev_all_labels, 1.0),
        dev_ece_after: ece(&logits, &dev_all_labels, best_t),
        parameters,
        vocab_size,
        train_examples: train_cases.len(),
        train_with_audio: with_audio,
        seconds: started.elapsed().as_secs_f64(),
        wide: None,
    };
    // the model directory
    std::fs::create_dir_all(out).map_err(|e| TrainError::Other(format!("{}: {e}", out.display())))?;
    let scfg = StudentConfig {
        format_version: FORMAT_VERSION,
        model_type: "bargein-student".into(),
        model: mcfg,
        lexical: cfg.lexical.clone(),
        temperature: report.temperature,
        fallback_below: cfg.fallback_below,
        labels: Intent::ALL.iter().map(|i| i.as_str().to_string()).collect(),
        features: crate::classify::student::FeatureRecipe::for_model(&cfg.lexical, &cfg.inputs),
        inputs: cfg.inputs,
        wide: None,
    };
    let tmp = out.join(".model.safetensors.tmp");
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, out.join("model.safetensors")).map_err(|e| TrainError::Other(e.to_string()))?;
    atomic_write(out.join("config.json"), serde_json::to_string_pretty(&scfg).expect("config serialises").as_bytes())?;
    atomic_write(out.join("tokenizer.json"), tok_json.as_bytes())?;
    write_report_plots(out, &report)?;
    Ok(report)
}

/// Writes the plots of a training report (its learning curves and dev confusions) into `dir`.
pub fn write_report_plots(dir: &Path, report: &TrainReport) -> Result<plots::Plots, TrainError> {
    plots::write_plots(
        dir,
        &report.name,
        &report.epochs,
        report.best_epoch,
        &report.dev_confusion_text,
        report.dev_confusion_audio.as_ref(),
    )
}

/// A copy of every variable, by name.
type Snapshot = Vec<(String, Tensor)>;

/// Training progress.
#[derive(Debug, Clone)]
pub enum Progress {
    Step { step: usize, total: usize, loss: f64 },
    Epoch(EpochLog),
}

/// The model card (`README.md` of a model directory) from its training report and evaluations.
pub fn model_card(
    cfg: &TrainConfig,
    report: &TrainReport,
    evals: &serde_json::Map<String, serde_json::Value>,
) -> String {
    let mut s = String::new();
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    s.push_str(&format!("# bargein student: {}\n\n", report.name));
    s.push_str(
        "Classifies why a user talks over a speaking robot (cooperative-agreement, cooperative-assistance, \
         cooperative-clarification, disruptive) from what the robot had said, what it was about to say, what the user \
         said, the timing, and (when there is audio) four acoustic tokens of the user's speech. It replaces the \
         paper's GPT-4o-mini call; the handling policy stays the paper's.\n\n",
    );
    s.push_str("## Model\n\n");
    s.push_str(&format!(
        "Pre-norm transformer encoder in candle: hidden {}, {} layers, {} heads, FFN {}, {} parameters; vocabulary {} \
         WordPiece tokens ({}); at most {} word tokens (`[CLS] user [SEP] said tail [SEP] unsaid head [SEP]`), one \
         timing token, four acoustic tokens (masked without audio).{}{} {} Probabilities are calibrated with \
         temperature {:.2} fitted on dev.{}\n\n",
        cfg.hidden,
        cfg.layers,
        cfg.heads,
        cfg.ffn,
        report.parameters,
        report.vocab_size,
        if cfg.train_vocab.is_some() {
            "trained on the training texts with the tokenizers WordPiece trainer, plus every ASCII character piece"
        } else if cfg.prune_vocab {
            "the all-MiniLM-L6-v2 uncased vocabulary pruned to the pieces the training data uses, plus every ASCII \
             character piece"
        } else {
            "the base tokenizer's vocabulary"
        },
        cfg.lexical.max_len,
        if cfg.lexical.question_mark {
            " A `?` in the user's transcript is kept as one token at the end of the user's words (recognisers \
             that punctuate give it from the intonation); everything else is lower-cased and unpunctuated."
        } else {
            ""
        },
        if cfg.lexical_head {
            " Beside the encoder, a linear head on the lexical tokens (`lexical_head.weight`, one row of four \
             logits per token and segment, summed over the real tokens, zero at the start) adds to the logits: \
             a bag of words the small corpus fits without overfitting the encoder."
        } else {
            ""
        },
        match &cfg.init_embeddings {
            Some(p) => format!(
                "Token embeddings initialised from the pretrained word embeddings in `{}` (rows of the kept \
                 vocabulary, a fixed seeded random projection to the model width), everything else from a seeded \
                 initialisation.{}",
                p.display(),
                match (cfg.learned_projection, cfg.head_projection && cfg.lexical_head) {
                    (true, false) => {
                        " The token embeddings were trained as those rows (frozen, centred) times a learned \
                         projection that starts as the random one, plus a learned per-token residual that starts \
                         at zero; the saved table is the two folded together."
                    }
                    (true, true) => {
                        " The token embeddings were trained as those rows (frozen, centred) times a learned \
                         projection that starts as the random one, plus a learned per-token residual that starts \
                         at zero, and the lexical head's rows as the same pretrained rows times a learned \
                         projection to the four logits per segment (starting at zero) plus their own residual; \
                         the saved tables are the sums, folded."
                    }
                    (false, true) => {
                        " The lexical head's rows were trained as those rows (frozen, centred) times a learned \
                         projection to the four logits per segment (starting at zero) plus their own residual; \
                         the saved head is the sum, folded."
                    }
                    (false, false) => "",
                }
            ),
            None => "Trained from scratch (seeded initialisation).".to_string(),
        },
        report.temperature,
        if cfg.inputs.is_full() {
            String::new()
        } else {
            format!(
                " Inputs: user words {}, unsaid words {}, robot timing {}, overlap features {}.{}",
                if cfg.inputs.user_words { "on" } else { "off" },
                if cfg.inputs.unsaid_words { "on" } else { "off" },
                if cfg.inputs.timing { "on" } else { "off" },
                if cfg.inputs.overlap { "on" } else { "off" },
                if cfg.inputs.overlap {
                    " The overlap features (how many of the user's words are in the robot's said tail and unsaid \
                     head, and the longest shared runs; `src/features/overlap.rs`) join the timing token."
                } else {
                    ""
                }
            )
        }
    ));
    if let Some(w) = &report.wide {
        s.push_str(&format!(
            "Beside the transformer, a linear companion (`wide.json`: the feature names, `wide.safetensors`: one row of \
             four logits per feature and a bias): a logistic regression over {} named sparse features of the \
             interruption (the user's words and word pairs, first and last word and length, the robot's last {} said \
             and next {} unsaid words, whether it had just asked a question, how many user words it said or was about \
             to say, the planned speech left; `src/features/wide.rs`, recipe `{}`), trained apart from the \
             transformer. The logits are the transformer's plus {:.2} times the linear model's (the weight and the \
             temperature fitted together on dev, by the NLL); the two make different mistakes, so the sum corrects \
             part of each one's.\n\n",
            w.features,
            crate::features::wide::SAID,
            crate::features::wide::UNSAID,
            w.recipe,
            w.weight
        ));
    }
    s.push_str("## Data and teachers\n\n");
    s.push_str(&format!(
        "`{}` ({} cases, {} with rendered audio) and `{}` for model selection: the project's corpus (see \
         `data/README.md`), written by independent LLM writers and labelled by two independent LLM teacher passes \
         with the prompt `prompts/classify.md`; the targets are the vote distributions (`soft_label`, distillation \
         weight {}) and the majority labels (class-weighted cross-entropy). Audio: espeak-ng renders with robot \
         crosstalk and noise; acoustic tokens dropped at random (p = {}) so one model serves text-only and audio \
         hosts. The test settings never appear in training.\n\n",
        cfg.train.display(),
        report.train_examples,
        report.train_with_audio,
        cfg.dev.display(),
        cfg.distill_weight,
        cfg.audio_dropout
    ));
    s.push_str("## Training\n\n");
    s.push_str(&format!(
        "`bargein train --config training/{}.toml`: AdamW (lr {}, weight decay {}, {:.0}% linear warm-up then linear \
         decay), batch {}, early stopping on dev macro-F1 (mean of text-only and text+audio, patience {}), seed {}. \
         {}Best epoch {} of {}; {:.0} s on this machine (2 cores).\n\n",
        report.name,
        cfg.lr,
        cfg.weight_decay,
        cfg.warmup_frac * 100.0,
        cfg.batch_size,
        cfg.patience,
        cfg.seed,
        {
            let mut aug = String::new();
            if cfg.lexical.question_mark && cfg.question_dropout > 0.0 {
                aug.push_str(&format!(
                    "Examples whose transcript has a `?` are shown without it with probability {} (drawn per example \
                     and epoch), so its absence is not learned as evidence against a question. ",
                    cfg.question_dropout
                ));
            }
            if cfg.asr_noise > 0.0 {
                aug.push_str(&format!(
                    "Half the examples each epoch are a seeded copy with synthetic ASR noise at {:.0}% WER{}. ",
                    cfg.asr_noise * 100.0,
                    if cfg.asr_noise_copies > 1 {
                        format!(" ({} differently seeded copies, one per epoch in turn)", cfg.asr_noise_copies)
                    } else {
                        String::new()
                    }
                ));
            }
            if cfg.ema_on() {
                aug.push_str(&format!(
                    "Dev scoring, epoch selection and the saved weights use an exponential moving average of \
                     the weights (decay {}, updated every step). ",
                    cfg.ema
                ));
            }
            if let Some(dir) = cfg.sentence_teacher_on() {
                aug.push_str(&format!(
                    "An auxiliary loss (weight {}) regresses the mean of the final states over the user's tokens, \
                     through a training-only projection, onto the standardised sentence embedding of the clean \
                     user words by the pretrained encoder in `{}` (its masked mean of final states; the same \
                     target for the noisy and unmarked copies); the train loss below is the classification \
                     loss alone. ",
                    cfg.sentence_distill,
                    dir.display()
                ));
            }
            aug
        },
        report.best_epoch,
        report.epochs.len(),
        report.seconds
    ));
    s.push_str("| epoch | train loss | dev macro-F1 | dev accuracy |\n|---|---|---|---|\n");
    for e in &report.epochs {
        s.push_str(&format!("| {} | {:.4} | {:.4} | {:.4} |\n", e.epoch, e.train_loss, e.dev_macro_f1, e.dev_accuracy));
    }
    if let Some(w) = &report.wide {
        s.push_str(&format!(
            "\nThe linear companion: {} features seen in at least {} of its {} training examples (the cases{}{}), {} \
             iterations of full-batch gradient descent (L2 {}), train cross-entropy {:.4} -> {:.4}, {:.0} s. Dev \
             macro-F1 (text only): the linear model alone {:.4}, the transformer alone {:.4}, the two joined {:.4}; \
             dev NLL {:.4} -> {:.4} (the transformer at its temperature {:.2}, the sum at {:.2}).\n",
            w.features,
            cfg.wide_min_count,
            w.examples,
            if cfg.asr_noise > 0.0 {
                format!(", a seeded copy with synthetic ASR noise at {:.0}% WER", cfg.asr_noise * 100.0)
            } else {
                String::new()
            },
            if cfg.question_dropout > 0.0 && cfg.lexical.question_mark {
                ", and the cases with a `?` without it"
            } else {
                ""
            },
            w.iterations,
            cfg.wide_l2,
            w.train_loss_start,
            w.train_loss_end,
            w.seconds,
            w.dev_macro_f1_wide,
            w.dev_macro_f1_transformer,
            w.dev_macro_f1_combined,
            w.dev_nll_transformer,
            w.dev_nll_combined,
            w.transformer_temperature,
            w.temperature
        ));
    }
    s.push_str(&format!(
        "\nCalibration on dev (text-only and text+audio inputs together): NLL {:.4} -> {:.4}, ECE {:.4} -> {:.4} \
         (10 bins).\n\n",
        report.dev_nll_before, report.dev_nll_after, report.dev_ece_before, report.dev_ece_after
    ));
    s.push_str(&format!(
        "Plots: [`{}`]({}) (train loss, dev macro-F1 and accuracy per epoch) and [`{}`]({}) (dev confusion of the \
         selected model, text only and text + audio).\n\n",
        plots::LEARNING_CURVES,
        plots::LEARNING_CURVES,
        plots::CONFUSION,
        plots::CONFUSION
    ));
    s.push_str("## Evaluation\n\n");
    s.push_str(
        "| set | input | n | accuracy | macro-F1 | policy success | stop precision | stop recall |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (name, e) in evals {
        for kind in ["text", "text_audio"] {
            let r = &e[kind];
            if r.is_null() {
                continue;
            }
            s.push_str(&format!(
                "| `{name}` | {} | {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
                if kind == "text" { "text" } else { "text + audio" },
                r["n"],
                f(r, "accuracy"),
                f(r, "macro_f1"),
                f(&r["policy_success"], "model"),
                f(&r["stop_detection"], "precision"),
                f(&r["stop_detection"], "recall")
            ));
        }
    }
    for (name, e) in evals {
        if let (Some(i), Some(o)) = (e["text_by_domain"].get("in"), e["text_by_domain"].get("out")) {
            s.push_str(&format!(
                "\n`{name}` by `domain` (text only): in-domain (held-out turns of training settings, {} cases) \
                 macro-F1 {:.4}; out-of-domain (settings never seen in training, {} cases) {:.4}: a {:.1}-point gap.\n",
                i["n"],
                f(i, "macro_f1"),
                o["n"],
                f(o, "macro_f1"),
                (f(i, "macro_f1") - f(o, "macro_f1")) * 100.0
            ));
        }
    }
    s.push_str("\nPer setting (text only):\n\n| set | setting | n | macro-F1 |\n|---|---|---|---|\n");
    for (name, e) in evals {
        if let Some(ps) = e["text"]["per_setting"].as_object() {
            for (setting, v) in ps {
                s.push_str(&format!("| `{name}` | {setting} | {} | {:.4} |\n", v["n"], f(v, "macro_f1")));
            }
        }
    }
    s.push_str(
        "\n## Limits\n\n- Trained on written, LLM-labelled interruptions and synthetic (espeak-ng) audio; real \
         speech, real ASR errors and real meetings differ (see the MRDA figures in the project notes).\n- English \
         only; the vocabulary covers the training settings, other words fall back to sub-word pieces.\n- The corpus is \
         balanced across the four intents; deployment priors are far from it (the paper's study: 76% disruptive).\n",
    );
    s
}

/// Redraws the plots of a trained model directory without training: the learning curves from its
/// `metrics.json` history, the dev confusion from the saved model on `cfg.dev` (and its audio);
/// the confusion matrices are added to `metrics.json` too.
pub fn replot(cfg: &TrainConfig, dir: &Path) -> Result<plots::Plots, TrainError> {
    let metrics_path = dir.join("metrics.json");
    let text = std::fs::read_to_string(&metrics_path)
        .map_err(|e| TrainError::Config { path: metrics_path.clone(), reason: e.to_string() })?;
    let mut metrics: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| TrainError::Config { path: metrics_path.clone(), reason: e.to_string() })?;
    let mut report: TrainReport = serde_json::from_value(metrics["training"].clone())
        .map_err(|e| TrainError::Config { path: metrics_path.clone(), reason: format!("field `training`: {e}") })?;
    let student = crate::classify::StudentClassifier::load(dir).map_err(|e| TrainError::Other(e.to_string()))?;
    let dev_cases = read_cases(&cfg.dev)?;
    let labels: Vec<Intent> = dev_cases
        .iter()
        .map(|c| c.label.ok_or_else(|| TrainError::Other(format!("case {} has no label", c.id))))
        .collect::<Result<_, _>>()?;
    let audio = load_audio(&cfg.audio)?;
    let probs_of = |with_audio: bool| -> Result<Vec<[f32; 4]>, TrainError> {
        let inputs: Vec<ModelInput> = dev_cases
            .iter()
            .map(|c| student_case_input(&student, c, if with_audio { audio.get(&c.id) } else { None }))
            .collect::<Result<_, _>>()?;
        let refs: Vec<&ModelInput> = inputs.iter().collect();
        let mut out = Vec::with_capacity(refs.len());
        for chunk in refs.chunks(256) {
            out.extend(student.probs_batch(chunk)?);
        }
        Ok(out)
    };
    report.dev_confusion_text = confusion_of(&probs_of(false)?, &labels);
    report.dev_confusion_audio = if dev_cases.iter().any(|c| audio.contains_key(&c.id)) {
        Some(confusion_of(&probs_of(true)?, &labels))
    } else {
        None
    };
    metrics["training"]["dev_confusion_text"] = serde_json::json!(report.dev_confusion_text);
    metrics["training"]["dev_confusion_audio"] = serde_json::json!(report.dev_confusion_audio);
    atomic_write(&metrics_path, serde_json::to_string_pretty(&metrics).expect("metrics serialise").as_bytes())?;
    write_report_plots(dir, &report)
}
