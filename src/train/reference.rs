//! The large reference: all-MiniLM-L6-v2 (a 6-layer, 384-wide BERT) with a linear head on the
//! masked mean of its final states, fine-tuned on the same text input as the student
//! (`[CLS] user [SEP] said tail [SEP] unsaid head [SEP]`, the same [`LexicalEncoder`] recipe, with
//! MiniLM's full vocabulary; token types: 0 for the user segment, 1 for the robot's). No timing
//! or acoustic tokens. It is not shipped: it measures what a 22M-parameter pretrained encoder
//! reaches on this corpus, and how much slower it decides (`bargein bench`).
//!
//! The BERT forward is written with candle-nn on the checkpoint's own tensor names
//! (`embeddings.*`, `encoder.layer.N.*`), post-norm as in BERT, with differentiable layer norms
//! and seeded dropout so fine-tuning is reproducible. A reference directory holds `config.json`
//! ([`ReferenceConfig`]), `model.safetensors` and `tokenizer.json`; a pretrained MiniLM folder
//! (Hugging Face `config.json` of a BERT) also loads, with a seeded untrained head, which times
//! the same.

use super::{nll, soft_target, TrainError};
use crate::classify::student::model::DropoutRng;
use crate::classify::student::{model_input, ModelInput};
use crate::classify::{Classifier, ClassifyError, Input, Intent, Probs};
use crate::data::{atomic_write, read_cases};
use crate::features::lexical::{load_tokenizer_file, LexicalConfig, LexicalEncoder};
use candle_core::{DType, Device, Module, Result as CResult, Tensor, D};
use candle_nn::{embedding, linear, Embedding, Linear, Optimizer, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The BERT fields of a Hugging Face `config.json` that the forward needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BertConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub max_position_embeddings: usize,
    pub type_vocab_size: usize,
    pub layer_norm_eps: f64,
}

/// `config.json` of a fine-tuned reference directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceConfig {
    pub model_type: String,
    pub bert: BertConfig,
    pub lexical: LexicalConfig,
    pub temperature: f64,
    pub labels: Vec<String>,
    /// Where the pretrained weights came from.
    pub pretrained: String,
}

pub const MODEL_TYPE: &str = "bargein-minilm-reference";

/// `training/minilm-ref.toml` (`kind = "minilm-reference"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceTrainConfig {
    pub kind: String,
    pub name: String,
    pub seed: u64,
    pub train: PathBuf,
    pub dev: PathBuf,
    /// Folder with the pretrained `config.json`, `model.safetensors`, `tokenizer.json`.
    pub pretrained: PathBuf,
    #[serde(default)]
    pub lexical: LexicalConfig,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_frac: f64,
    pub weight_decay: f64,
    pub distill_weight: f64,
    pub class_weighting: bool,
    pub dropout: f32,
    /// The embeddings and this many lowest encoder layers stay frozen (no gradients, no
    /// dropout): cheaper fine-tuning on a small CPU. 0 fine-tunes everything.
    #[serde(default)]
    pub freeze_layers: usize,
    /// Dev evaluations per epoch (early stopping looks at each).
    pub evals_per_epoch: usize,
    /// Stop after this many dev evaluations without improvement.
    pub patience: usize,
    /// Stop training (at the next dev evaluation) once this much time has passed; 0: no limit.
    #[serde(default)]
    pub max_seconds: f64,
    /// Evaluation sets for metrics.json (text only).
    #[serde(default)]
    pub report: Vec<PathBuf>,
}

impl ReferenceTrainConfig {
    pub fn load(path: &Path) -> std::result::Result<ReferenceTrainConfig, TrainError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
        toml::from_str(&text).map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })
    }
}

/// The `kind` of a training config file: `minilm-reference`, or `student` when it has none.
pub fn config_kind(path: &Path) -> std::result::Result<String, TrainError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
    let v: toml::Value =
        toml::from_str(&text).map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
    Ok(v.get("kind").and_then(|k| k.as_str()).unwrap_or("student").to_string())
}

fn dropout(x: &Tensor, d: &mut Option<DropoutRng<'_>>) -> CResult<Tensor> {
    let Some(d) = d.as_mut().filter(|d| d.p > 0.0) else { return Ok(x.clone()) };
    let scale = 1.0 / (1.0 - d.p);
    let mask: Vec<f32> = (0..x.elem_count()).map(|_| if d.rng.random::<f32>() < d.p { 0.0 } else { scale }).collect();
    x * Tensor::from_vec(mask, x.shape(), x.device())?
}

struct Norm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl Norm {
    fn load(size: usize, eps: f64, vb: VarBuilder) -> CResult<Norm> {
        Ok(Norm {
            weight: vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))?,
            eps: eps as f32,
        })
    }
    fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps)
    }
}

struct BertLayer {
    query: Linear,
    key: Linear,
    value: Linear,
    attn_out: Linear,
    attn_norm: Norm,
    up: Linear,
    down: Linear,
    out_norm: Norm,
    heads: usize,
}

impl BertLayer {
    fn load(cfg: &BertConfig, vb: VarBuilder) -> CResult<BertLayer> {
        let h = cfg.hidden_size;
        let a = vb.pp("attention");
        Ok(BertLayer {
            query: linear(h, h, a.pp("self").pp("query"))?,
            key: linear(h, h, a.pp("self").pp("key"))?,
            value: linear(h, h, a.pp("self").pp("value"))?,
            attn_out: linear(h, h, a.pp("output").pp("dense"))?,
            attn_norm: Norm::load(h, cfg.layer_norm_eps, a.pp("output").pp("LayerNorm"))?,
            up: linear(h, cfg.intermediate_size, vb.pp("intermediate").pp("dense"))?,
            down: linear(cfg.intermediate_size, h, vb.pp("output").pp("dense"))?,
            out_norm: Norm::load(h, cfg.layer_norm_eps, vb.pp("output").pp("LayerNorm"))?,
            heads: cfg.num_attention_heads,
        })
    }

    fn forward(&self, x: &Tensor, bias: &Tensor, d: &mut Option<DropoutRng<'_>>) -> CResult<Tensor> {
        let (b, l, h) = x.dims3()?;
        let hd = h / self.heads;
        let split = |t: Tensor| t.reshape((b, l, self.heads, hd))?.transpose(1, 2)?.contiguous();
        let q = (split(self.query.forward(x)?)? * (1.0 / (hd as f64).sqrt()))?;
        let k = split(self.key.forward(x)?)?;
        let v = split(self.value.forward(x)?)?;
        let scores = q.matmul(&k.t()?)?.broadcast_add(bias)?;
        let probs = dropout(&candle_nn::ops::softmax_last_dim(&scores)?, d)?;
        let ctx = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, l, h))?;
        let x = self.attn_norm.forward(&(x + dropout(&self.attn_out.forward(&ctx)?, d)?)?)?;
        let f = self.down.forward(&self.up.forward(&x)?.gelu_erf()?)?;
        self.out_norm.forward(&(x + dropout(&f, d)?)?)
    }
}

/// MiniLM (BERT) with a four-way head on the masked mean of the final states.
pub struct MiniLm {
    words: Embedding,
    positions: Embedding,
    types: Embedding,
    embed_norm: Norm,
    layers: Vec<BertLayer>,
    head: Linear,
    pub config: BertConfig,
}

impl MiniLm {
    /// The checkpoint's names (`embeddings.*`, `encoder.layer.N.*`) and `classifier.*`.
    pub fn load(vb: VarBuilder, cfg: &BertConfig) -> CResult<MiniLm> {
        let e = vb.pp("embeddings");
        Ok(MiniLm {
            words: embedding(cfg.vocab_size, cfg.hidden_size, e.pp("word_embeddings"))?,
            positions: embedding(cfg.max_position_embeddings, cfg.hidden_size, e.pp("position_embeddings"))?,
            types: embedding(cfg.type_vocab_size, cfg.hidden_size, e.pp("token_type_embeddings"))?,
            embed_norm: Norm::load(cfg.hidden_size, cfg.layer_norm_eps, e.pp("LayerNorm"))?,
            layers: (0..cfg.num_hidden_layers)
                .map(|i| BertLayer::load(cfg, vb.pp("encoder").pp("layer").pp(i.to_string())))
                .collect::<CResult<_>>()?,
            head: linear(cfg.hidden_size, 4, vb.pp("classifier"))?,
            config: cfg.clone(),
        })
    }

    /// Logits `[B, 4]` for `ids`, `types` (`[B, L]` u32) and `mask` (`[B, L]` f32); with dropout
    /// `d` when training, the embeddings and the lowest `frozen` layers without it, detached.
    pub fn forward_t(
        &self,
        ids: &Tensor,
        types: &Tensor,
        mask: &Tensor,
        mut d: Option<DropoutRng<'_>>,
        frozen: usize,
    ) -> CResult<Tensor> {
        let pooled = self.pooled_t(ids, types, mask, &mut d, frozen)?;
        self.head.forward(&dropout(&pooled, &mut d)?)
    }

    /// The masked mean of the final states `[B, hidden]` (the sentence embedding of
    /// all-MiniLM-L6-v2 before its normalisation), without dropout.
    pub fn pooled(&self, ids: &Tensor, types: &Tensor, mask: &Tensor) -> CResult<Tensor> {
        self.pooled_t(ids, types, mask, &mut None, 0)
    }

    fn pooled_t(
        &self,
        ids: &Tensor,
        types: &Tensor,
        mask: &Tensor,
        d: &mut Option<DropoutRng<'_>>,
        frozen: usize,
    ) -> CResult<Tensor> {
        let (_, l) = ids.dims2()?;
        let pos = Tensor::arange(0u32, l as u32, ids.device())?;
        let x =
            self.words.forward(ids)?.broadcast_add(&self.positions.forward(&pos)?)?.add(&self.types.forward(types)?)?;
        let bias = ((mask - 1.0)? * 1e9)?.unsqueeze(1)?.unsqueeze(1)?;
        let mut x = self.embed_norm.forward(&x)?;
        if frozen == 0 {
            x = dropout(&x, d)?;
        }
        for (i, layer) in self.layers.iter().enumerate() {
            if i < frozen {
                x = layer.forward(&x, &bias, &mut None)?;
                if i + 1 == frozen {
                    x = x.detach();
                }
            } else {
                x = layer.forward(&x, &bias, d)?;
            }
        }
        let m = mask.unsqueeze(2)?;
        x.broadcast_mul(&m)?.sum(1)?.broadcast_div(&m.sum(1)?)
    }
}

/// A batch of reference inputs: ids, types (0 user, 1 robot), mask.
pub(super) fn batch(inputs: &[&ModelInput], pad: u32, dev: &Device) -> CResult<(Tensor, Tensor, Tensor)> {
    let b = inputs.len();
    let l = inputs.iter().map(|e| e.ids.len()).max().unwrap_or(1).max(1);
    let (mut ids, mut types, mut mask) = (vec![pad; b * l], vec![0u32; b * l], vec![0f32; b * l]);
    for (i, e) in inputs.iter().enumerate() {
        for (j, (&id, &t)) in e.ids.iter().zip(&e.type_ids).enumerate() {
            ids[i * l + j] = id;
            types[i * l + j] = t.min(1);
            mask[i * l + j] = 1.0;
        }
    }
    Ok((
        Tensor::from_vec(ids, (b, l), dev)?,
        Tensor::from_vec(types, (b, l), dev)?,
        Tensor::from_vec(mask, (b, l), dev)?,
    ))
}

fn logits(model: &MiniLm, inputs: &[&ModelInput], pad: u32) -> CResult<Vec<[f32; 4]>> {
    let mut out = Vec::with_capacity(inputs.len());
    for chunk in inputs.chunks(64) {
        let (ids, types, mask) = batch(chunk, pad, &Device::Cpu)?;
        let l = model.forward_t(&ids, &types, &mask, None, 0)?.to_vec2::<f32>()?;
        out.extend(l.into_iter().map(|r| [r[0], r[1], r[2], r[3]]));
    }
    Ok(out)
}

/// The fine-tuned (or pretrained) reference as a [`Classifier`] (text only).
pub struct ReferenceClassifier {
    pub model: MiniLm,
    pub encoder: LexicalEncoder,
    pub temperature: f64,
    /// Whether the head was fine-tuned (false: a pretrained folder with a seeded head).
    pub fine_tuned: bool,
}

fn need(path: PathBuf) -> std::result::Result<PathBuf, TrainError> {
    if path.is_file() {
        Ok(path)
    } else {
        Err(TrainError::Config { path, reason: "missing file".into() })
    }
}

impl ReferenceClassifier {
    /// A fine-tuned reference directory, or a pretrained MiniLM folder (seeded head).
    pub fn load(dir: &Path) -> std::result::Result<ReferenceClassifier, TrainError> {
        let cfg_path = need(dir.join("config.json"))?;
        let bad = |reason: String| TrainError::Config { path: cfg_path.clone(), reason };
        let raw: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&cfg_path).map_err(|e| bad(e.to_string()))?)
                .map_err(|e| bad(e.to_string()))?;
        let (bert, lexical, temperature, fine_tuned) = if raw["model_type"] == MODEL_TYPE {
            let c: ReferenceConfig = serde_json::from_value(raw).map_err(|e| bad(e.to_string()))?;
            (c.bert, c.lexical, c.temperature, true)
        } else {
            let b: BertConfig = serde_json::from_value(raw).map_err(|e| bad(e.to_string()))?;
            (b, LexicalConfig::default(), 1.0, false)
        };
        let tok_path = need(dir.join("tokenizer.json"))?;
        let tok = load_tokenizer_file(&tok_path)
            .map_err(|e| TrainError::Config { path: tok_path.clone(), reason: e.to_string() })?;
        let encoder = LexicalEncoder::new(tok, lexical)
            .map_err(|e| TrainError::Config { path: tok_path.clone(), reason: e.to_string() })?;
        let weights = need(dir.join("model.safetensors"))?;
        let model = load_weights(&weights, &bert, 0)?.0;
        Ok(ReferenceClassifier { model, encoder, temperature, fine_tuned })
    }
}

/// A model whose variables are the tensors of `path` (where named there; the head, when
/// absent, from a seeded initialisation), with its variable map for training.
fn load_weights(path: &Path, cfg: &BertConfig, seed: u64) -> std::result::Result<(MiniLm, VarMap), TrainError> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
    let varmap = VarMap::new();
    let model = MiniLm::load(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu), cfg)
        .map_err(|e| TrainError::Config { path: path.into(), reason: e.to_string() })?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4e4d);
    let data = varmap.data().lock().expect("varmap");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        match tensors.get(name.as_str()) {
            Some(t) if t.dims() == var.dims() => var.set(&t.to_dtype(DType::F32)?)?,
            Some(t) => {
                return Err(TrainError::Config {
                    path: path.into(),
                    reason: format!("{name}: shape {:?}, the config needs {:?}", t.dims(), var.dims()),
                })
            }
            None if name.starts_with("classifier.") => {
                let bound = 1.0 / (cfg.hidden_size as f32).sqrt();
                let v: Vec<f32> = (0..var.elem_count()).map(|_| rng.random_range(-bound..bound)).collect();
                var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu)?)?;
            }
            None => return Err(TrainError::Config { path: path.into(), reason: format!("no tensor {name}") }),
        }
    }
    drop(data);
    Ok((model, varmap))
}

impl Classifier for ReferenceClassifier {
    fn name(&self) -> &str {
        "minilm-reference"
    }

    fn classify(&self, input: &Input<'_>) -> std::result::Result<Probs, ClassifyError> {
        let fail = |reason: String| ClassifyError::Failed { name: "minilm-reference".into(), reason };
        let mi = model_input(&self.encoder, input).map_err(|e| fail(e.to_string()))?;
        let l = logits(&self.model, &[&mi], self.encoder.pad).map_err(|e| fail(e.to_string()))?[0];
        let p = super::softmax_t(&l, self.temperature);
        Ok(Probs(p.map(|x| x as f32)))
    }
}

/// What fine-tuning reports (into metrics.json).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReferenceReport {
    pub name: String,
    /// (fraction of an epoch done, dev macro-F1, dev accuracy, train loss since the last check)
    pub checks: Vec<(f64, f64, f64, f64)>,
    pub best_check: usize,
    pub temperature: f64,
    pub dev_nll_before: f64,
    pub dev_nll_after: f64,
    pub dev_ece_before: f64,
    pub dev_ece_after: f64,
    pub steps: usize,
    pub stopped_by_time: bool,
    pub seconds: f64,
    pub parameters: usize,
    /// Parameters updated (all but the frozen embeddings and layers).
    pub trained_parameters: usize,
}

/// Fine-tunes the reference as `cfg` says and writes its directory `out`.
pub fn train_reference(
    cfg: &ReferenceTrainConfig,
    out: &Path,
    mut progress: impl FnMut(&str),
) -> std::result::Result<ReferenceReport, TrainError> {
    let started = std::time::Instant::now();
    let train_cases = read_cases(&cfg.train)?;
    let dev_cases = read_cases(&cfg.dev)?;
    for c in train_cases.iter().chain(&dev_cases) {
        if c.label.is_none() {
            return Err(TrainError::Other(format!("case {} has no label", c.id)));
        }
    }
    let bert_path = need(cfg.pretrained.join("config.json"))?;
    let bert: BertConfig = serde_json::from_str(
        &std::fs::read_to_string(&bert_path)
            .map_err(|e| TrainError::Config { path: bert_path.clone(), reason: e.to_string() })?,
    )
    .map_err(|e| TrainError::Config { path: bert_path.clone(), reason: e.to_string() })?;
    let tok_path = need(cfg.pretrained.join("tokenizer.json"))?;
    let tok = load_tokenizer_file(&tok_path)
        .map_err(|e| TrainError::Config { path: tok_path.clone(), reason: e.to_string() })?;
    let enc = LexicalEncoder::new(tok, cfg.lexical.clone()).map_err(|e| TrainError::Other(e.to_string()))?;
    let input = |c| super::case_input(&enc, c, None);
    let train_in: Vec<ModelInput> = train_cases.iter().map(input).collect::<std::result::Result<_, _>>()?;
    let dev_in: Vec<ModelInput> = dev_cases.iter().map(input).collect::<std::result::Result<_, _>>()?;
    let dev_labels: Vec<Intent> = dev_cases.iter().map(|c| c.label.unwrap()).collect();
    let (model, varmap) = load_weights(&need(cfg.pretrained.join("model.safetensors"))?, &bert, cfg.seed)?;
    let parameters: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    let trainable: Vec<candle_core::Var> = {
        let data = varmap.data().lock().expect("varmap");
        let frozen = |name: &str| {
            cfg.freeze_layers > 0
                && (name.starts_with("embeddings.")
                    || (0..cfg.freeze_layers).any(|i| name.starts_with(&format!("encoder.layer.{i}."))))
        };
        let mut names: Vec<&String> = data.keys().filter(|n| !frozen(n)).collect();
        names.sort();
        names.into_iter().map(|n| data[n].clone()).collect()
    };
    let trained_parameters: usize = trainable.iter().map(|v| v.elem_count()).sum();
    let mut opt = candle_nn::AdamW::new(
        trainable,
        candle_nn::ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() },
    )?;
    let weights = super::class_weights(&train_cases, cfg.class_weighting);
    let class_w = Tensor::new(&weights, &Device::Cpu)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed);
    let mut drop_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xd409);
    let bs = cfg.batch_size.max(1);
    let steps_per_epoch = train_cases.len().div_ceil(bs);
    let total = steps_per_epoch * cfg.epochs.max(1);
    let warmup = ((total as f64) * cfg.warmup_frac).round().max(1.0) as usize;
    let check_every = steps_per_epoch.div_ceil(cfg.evals_per_epoch.max(1));
    let mut step = 0usize;
    let mut checks = Vec::new();
    let mut best: Option<(f64, usize, super::Snapshot)> = None;
    let mut since_best = 0;
    let mut stopped_by_time = false;
    let (mut loss_sum, mut loss_n) = (0.0, 0usize);
    'outer: for _epoch in 0..cfg.epochs {
        let mut order: Vec<usize> = (0..train_cases.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        for (k, chunk) in order.chunks(bs).enumerate() {
            let lr = if step < warmup {
                cfg.lr * (step + 1) as f64 / warmup as f64
            } else {
                cfg.lr * (1.0 - (step - warmup) as f64 / (total - warmup).max(1) as f64).max(0.0)
            };
            opt.set_learning_rate(lr);
            let ex: Vec<&ModelInput> = chunk.iter().map(|&i| &train_in[i]).collect();
            let (ids, types, mask) = batch(&ex, enc.pad, &Device::Cpu)?;
            let d = Some(DropoutRng { p: cfg.dropout, rng: &mut drop_rng });
            let lg = model.forward_t(&ids, &types, &mask, d, cfg.freeze_layers)?;
            let logp = candle_nn::ops::log_softmax(&lg, D::Minus1)?;
            let soft: Vec<f32> = chunk.iter().flat_map(|&i| soft_target(&train_cases[i])).collect();
            let soft = Tensor::from_vec(soft, (chunk.len(), 4), &Device::Cpu)?;
            let hard: Vec<f32> = chunk
                .iter()
                .flat_map(|&i| {
                    let mut o = [0f32; 4];
                    o[train_cases[i].label.unwrap().index()] = 1.0;
                    o
                })
                .collect();
            let hard = Tensor::from_vec(hard, (chunk.len(), 4), &Device::Cpu)?.broadcast_mul(&class_w)?;
            let distill = (soft * &logp)?.sum(1)?.mean(0)?.neg()?;
            let ce = ((hard.clone() * &logp)?.sum_all()? / hard.sum_all()?)?.neg()?;
            let loss = ((distill * cfg.distill_weight)? + (ce * (1.0 - cfg.distill_weight))?)?;
            opt.backward_step(&loss)?;
            loss_sum += loss.to_scalar::<f32>()? as f64;
            loss_n += 1;
            step += 1;
            if step % 10 == 0 {
                progress(&format!(
                    "step {step}/{total} loss {:.4} ({:.0} s)",
                    loss_sum / loss_n as f64,
                    started.elapsed().as_secs_f64()
                ));
            }
            let last = k + 1 == steps_per_epoch;
            if (k + 1) % check_every == 0 || last {
                let dev_refs: Vec<&ModelInput> = dev_in.iter().collect();
                let l = logits(&model, &dev_refs, enc.pad)?;
                let probs: Vec<[f32; 4]> = l.iter().map(|x| super::softmax_t(x, 1.0).map(|p| p as f32)).collect();
                let (f1, acc) = super::scores(&probs, &dev_labels);
                let done = step as f64 / steps_per_epoch as f64;
                checks.push((done, f1, acc, loss_sum / loss_n.max(1) as f64));
                (loss_sum, loss_n) = (0.0, 0);
                progress(&format!("dev after {done:.2} epochs: macro-F1 {f1:.4}, accuracy {acc:.4}"));
                if best.as_ref().is_none_or(|(b, _, _)| f1 > *b) {
                    let snap = varmap
                        .data()
                        .lock()
                        .expect("varmap")
                        .iter()
                        .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
                        .collect::<CResult<Vec<_>>>()?;
                    best = Some((f1, checks.len() - 1, snap));
                    since_best = 0;
                } else {
                    since_best += 1;
                    if since_best >= cfg.patience {
                        break 'outer;
                    }
                }
                if cfg.max_seconds > 0.0 && started.elapsed().as_secs_f64() > cfg.max_seconds {
                    stopped_by_time = true;
                    break 'outer;
                }
            }
        }
    }
    let (_, best_check, snap) = best.ok_or_else(|| TrainError::Other("no dev evaluation ran".into()))?;
    {
        let data = varmap.data().lock().expect("varmap");
        for (k, t) in &snap {
            data[k].set(t)?;
        }
    }
    let dev_refs: Vec<&ModelInput> = dev_in.iter().collect();
    let l = logits(&model, &dev_refs, enc.pad)?;
    let (mut best_t, mut best_nll) = (1.0, nll(&l, &dev_labels, 1.0));
    let mut t = 0.5;
    while t <= 5.0 + 1e-9 {
        let v = nll(&l, &dev_labels, t);
        if v < best_nll {
            (best_nll, best_t) = (v, t);
        }
        t += 0.05;
    }
    let temperature = (best_t * 100.0).round() / 100.0;
    std::fs::create_dir_all(out).map_err(|e| TrainError::Other(format!("{}: {e}", out.display())))?;
    let tmp = out.join(".model.safetensors.tmp");
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, out.join("model.safetensors")).map_err(|e| TrainError::Other(e.to_string()))?;
    let rc = ReferenceConfig {
        model_type: MODEL_TYPE.into(),
        bert,
        lexical: cfg.lexical.clone(),
        temperature,
        labels: Intent::ALL.iter().map(|i| i.as_str().to_string()).collect(),
        pretrained: cfg.pretrained.display().to_string(),
    };
    atomic_write(out.join("config.json"), serde_json::to_string_pretty(&rc).expect("config").as_bytes())?;
    std::fs::copy(&tok_path, out.join("tokenizer.json"))
        .map_err(|e| TrainError::Other(format!("{}: {e}", out.display())))?;
    Ok(ReferenceReport {
        name: cfg.name.clone(),
        checks,
        best_check,
        temperature,
        dev_nll_before: nll(&l, &dev_labels, 1.0),
        dev_nll_after: best_nll,
        dev_ece_before: super::ece(&l, &dev_labels, 1.0),
        dev_ece_after: super::ece(&l, &dev_labels, best_t),
        steps: step,
        stopped_by_time,
        seconds: started.elapsed().as_secs_f64(),
        parameters,
        trained_parameters,
    })
}
