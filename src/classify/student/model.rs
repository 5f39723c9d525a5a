//! The student: a small pre-norm transformer encoder in candle over the lexical tokens, one
//! timing token and a few acoustic tokens, classifying from the masked mean of the
//! final states.
//!
//! Sequence: `[CLS] user [SEP] said [SEP] unsaid [SEP]` (lexical, with learned positions and type
//! ids 0-2), then the timing token (type 3), then `acoustic_tokens` acoustic tokens (types 4..).
//! Padding positions and, without audio, the acoustic tokens are masked out of attention. Tensor
//! names are the checkpoint keys.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{embedding, linear, Embedding, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// Architecture, mirrored by `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub vocab_size: usize,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub ffn: usize,
    /// Most lexical tokens (learned positions).
    pub max_tokens: usize,
    pub acoustic_tokens: usize,
    pub acoustic_dim: usize,
    pub timing_dim: usize,
    pub layer_norm_eps: f64,
    pub labels: usize,
    /// A linear head straight on the lexical tokens beside the encoder: each token adds the
    /// row of `lexical_head.weight` `[3 * vocab_size, labels]` for its (type, id) to the logits
    /// (a bag of words per segment, the part of the evidence a linear model reads best). Off
    /// in models from before it existed.
    #[serde(default)]
    pub lexical_head: bool,
}

impl ModelConfig {
    /// Types: 0 user, 1 said, 2 unsaid, 3 timing, 4.. acoustic.
    pub fn type_vocab(&self) -> usize {
        4 + self.acoustic_tokens
    }

    /// Sequence length for `lexical` lexical tokens.
    pub fn seq_len(&self, lexical: usize) -> usize {
        lexical + 1 + self.acoustic_tokens
    }
}

/// One batch of model inputs (all on the same device).
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, L]` u32 token ids (padded).
    pub ids: Tensor,
    /// `[B, L]` u32 type ids (0-2).
    pub type_ids: Tensor,
    /// `[B, L]` f32, 1 for real tokens.
    pub lex_mask: Tensor,
    /// `[B, timing_dim]` f32.
    pub timing: Tensor,
    /// `[B, acoustic_tokens, acoustic_dim]` f32 (zeros without audio).
    pub acoustic: Tensor,
    /// `[B]` f32, 1 when the acoustic tokens are present.
    pub acoustic_mask: Tensor,
}

/// Layer normalisation through differentiable tensor ops. (candle-nn 0.11's `LayerNorm` module
/// takes a fused kernel for contiguous inputs that has no backward pass: gradients silently stop
/// there, and nothing before the norm learns.)
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    fn load(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))?,
            eps: eps as f32,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps)
    }
}

struct Attention {
    qkv: Linear,
    out: Linear,
    heads: usize,
}

/// Seeded dropout for training; `None` is inference (no dropout). (candle's own dropout draws
/// from an unseedable generator, which would make training irreproducible.)
pub struct DropoutRng<'a> {
    pub p: f32,
    pub rng: &'a mut rand_chacha::ChaCha8Rng,
}

fn dropout(x: &Tensor, d: &mut Option<DropoutRng<'_>>) -> Result<Tensor> {
    use rand::Rng;
    let Some(d) = d.as_mut().filter(|d| d.p > 0.0) else { return Ok(x.clone()) };
    let scale = 1.0 / (1.0 - d.p);
    let mask: Vec<f32> = (0..x.elem_count()).map(|_| if d.rng.random::<f32>() < d.p { 0.0 } else { scale }).collect();
    x * Tensor::from_vec(mask, x.shape(), x.device())?
}

impl Attention {
    fn forward(&self, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let hd = d / self.heads;
        let qkv = self.qkv.forward(x)?.reshape((b, l, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)?.contiguous()? * (1.0 / (hd as f64).sqrt()))?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let scores = q.matmul(&k.t()?)?.broadcast_add(bias)?;
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs.matmul(&v)?.permute((0, 2, 1, 3))?.reshape((b, l, d))?;
        self.out.forward(&ctx)
    }
}

struct Layer {
    attn_norm: LayerNorm,
    attn: Attention,
    ffn_norm: LayerNorm,
    up: Linear,
    down: Linear,
}

impl Layer {
    fn forward(&self, x: &Tensor, bias: &Tensor, d: &mut Option<DropoutRng<'_>>) -> Result<Tensor> {
        let h = (x + dropout(&self.attn.forward(&self.attn_norm.forward(x)?, bias)?, d)?)?;
        let f = self.down.forward(&self.up.forward(&self.ffn_norm.forward(&h)?)?.gelu_erf()?)?;
        h + dropout(&f, d)?
    }
}

/// Training-time additions to the lexical tables' rows (see [`Student::forward_states_with`]).
#[derive(Clone, Copy, Default)]
pub struct Offsets<'a> {
    /// `[B, L, hidden]`, added to the token embeddings.
    pub tokens: Option<&'a Tensor>,
    /// `[B, L, labels]`, added to the lexical head's rows.
    pub head: Option<&'a Tensor>,
}

/// The student network.
pub struct Student {
    pub config: ModelConfig,
    tokens: Embedding,
    positions: Embedding,
    types: Embedding,
    timing: Linear,
    acoustic: Linear,
    embed_norm: LayerNorm,
    layers: Vec<Layer>,
    final_norm: LayerNorm,
    classifier: Linear,
    lexical_head: Option<Embedding>,
}

impl Student {
    /// Builds the network from `vb` (fresh variables for training, or a checkpoint).
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Student> {
        let d = cfg.hidden;
        let ln = |size, vb: VarBuilder| LayerNorm::load(size, cfg.layer_norm_eps, vb);
        let e = vb.pp("embeddings");
        let layers = (0..cfg.layers)
            .map(|i| {
                let l = vb.pp(format!("layers.{i}"));
                Ok(Layer {
                    attn_norm: ln(d, l.pp("attn_norm"))?,
                    attn: Attention {
                        qkv: linear(d, 3 * d, l.pp("attn.qkv"))?,
                        out: linear(d, d, l.pp("attn.out"))?,
                        heads: cfg.heads,
                    },
                    ffn_norm: ln(d, l.pp("ffn_norm"))?,
                    up: linear(d, cfg.ffn, l.pp("ffn.up"))?,
                    down: linear(cfg.ffn, d, l.pp("ffn.down"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Student {
            tokens: embedding(cfg.vocab_size, d, e.pp("tokens"))?,
            positions: embedding(cfg.max_tokens, d, e.pp("positions"))?,
            types: embedding(cfg.type_vocab(), d, e.pp("types"))?,
            timing: linear(cfg.timing_dim, d, e.pp("timing"))?,
            acoustic: linear(cfg.acoustic_dim, d, e.pp("acoustic"))?,
            embed_norm: ln(d, e.pp("norm"))?,
            layers,
            final_norm: ln(d, vb.pp("final_norm"))?,
            classifier: linear(d, cfg.labels, vb.pp("classifier"))?,
            lexical_head: if cfg.lexical_head {
                Some(embedding(3 * cfg.vocab_size, cfg.labels, vb.pp("lexical_head"))?)
            } else {
                None
            },
            config: cfg.clone(),
        })
    }

    /// Logits `[B, labels]` (before temperature), for inference.
    pub fn forward(&self, batch: &Batch) -> Result<Tensor> {
        self.forward_t(batch, None)
    }

    /// Logits, with seeded dropout when training.
    pub fn forward_t(&self, batch: &Batch, d: Option<DropoutRng<'_>>) -> Result<Tensor> {
        Ok(self.forward_states_t(batch, d)?.0)
    }

    /// Logits and the final (normalised) states `[B, S, hidden]`, with seeded dropout when
    /// training (the states feed training-only auxiliary losses).
    pub fn forward_states_t(&self, batch: &Batch, d: Option<DropoutRng<'_>>) -> Result<(Tensor, Tensor)> {
        self.forward_states_with(batch, Offsets::default(), d)
    }

    /// [`Student::forward_states_t`] with `offsets` added to what the tables give: training's
    /// way in for rows computed outside them (`learned_projection`, `head_projection`), which
    /// the saved model then holds folded into the tables.
    pub fn forward_states_with(
        &self,
        batch: &Batch,
        offsets: Offsets<'_>,
        mut d: Option<DropoutRng<'_>>,
    ) -> Result<(Tensor, Tensor)> {
        let cfg = &self.config;
        let dev = batch.ids.device();
        let (b, l) = batch.ids.dims2()?;
        let pos = Tensor::arange(0u32, l as u32, dev)?;
        let mut tokens = self.tokens.forward(&batch.ids)?;
        if let Some(offset) = offsets.tokens {
            tokens = (tokens + offset)?;
        }
        let lex = tokens.broadcast_add(&self.positions.forward(&pos)?)?.add(&self.types.forward(&batch.type_ids)?)?;
        let t_type = self.types.forward(&Tensor::new(&[3u32], dev)?)?; // [1, d]
        let timing = self.timing.forward(&batch.timing)?.broadcast_add(&t_type)?.unsqueeze(1)?; // [B,1,d]
        let a_types: Vec<u32> = (0..cfg.acoustic_tokens as u32).map(|k| 4 + k).collect();
        let a_type = self.types.forward(&Tensor::new(a_types.as_slice(), dev)?)?; // [A, d]
        let acoustic = self.acoustic.forward(&batch.acoustic)?.broadcast_add(&a_type)?; // [B,A,d]
        let x = Tensor::cat(&[&lex, &timing, &acoustic], 1)?;
        let mut x = dropout(&self.embed_norm.forward(&x)?, &mut d)?;
        let ones = Tensor::ones((b, 1), DType::F32, dev)?;
        let a_mask = batch.acoustic_mask.unsqueeze(1)?.repeat((1, cfg.acoustic_tokens))?;
        let mask = Tensor::cat(&[&batch.lex_mask, &ones, &a_mask], 1)?; // [B, S]
        let keep = mask.clone();
        // additive bias on the keys: 0 where attended, -1e9 where masked
        let bias = ((mask - 1.0)? * 1e9)?.unsqueeze(1)?.unsqueeze(1)?; // [B,1,1,S]
        for layer in &self.layers {
            x = layer.forward(&x, &bias, &mut d)?;
        }
        // masked mean over the attended positions
        let x = self.final_norm.forward(&x)?;
        let m = keep.unsqueeze(2)?; // [B, S, 1]
        let pooled = x.broadcast_mul(&m)?.sum(1)?.broadcast_div(&m.sum(1)?)?;
        let logits = self.classifier.forward(&pooled)?;
        let logits = match &self.lexical_head {
            None => logits,
            Some(head) => {
                // row of each lexical token: type * vocab + id (exact in f32 far beyond any vocabulary)
                let rows = ((batch.type_ids.to_dtype(DType::F32)? * cfg.vocab_size as f64)?
                    + batch.ids.to_dtype(DType::F32)?)?
                .to_dtype(DType::U32)?;
                let mut per_token = head.forward(&rows)?; // [B, L, labels]
                if let Some(offset) = offsets.head {
                    per_token = (per_token + offset)?;
                }
                let bag = per_token.broadcast_mul(&batch.lex_mask.unsqueeze(2)?)?.sum(1)?; // [B, labels]
                (logits + bag)?
            }
        };
        Ok((logits, x))
    }

    /// Calibrated probabilities `[B, labels]`.
    pub fn probs(&self, batch: &Batch, temperature: f64) -> Result<Tensor> {
        candle_nn::ops::softmax(&(self.forward(batch)? / temperature)?, D::Minus1)
    }
}

/// Builds a batch on `dev` from per-example inputs, padding lexical sequences to the longest.
pub fn make_batch(examples: &[&super::inputs::ModelInput], cfg: &ModelConfig, pad: u32, dev: &Device) -> Result<Batch> {
    let b = examples.len();
    let l = examples.iter().map(|e| e.ids.len()).max().unwrap_or(1).max(1);
    let mut ids = vec![pad; b * l];
    let mut types = vec![0u32; b * l];
    let mut mask = vec![0f32; b * l];
    let mut timing: Vec<f32> = Vec::with_capacity(b * cfg.timing_dim);
    let mut acoustic: Vec<f32> = Vec::with_capacity(b * cfg.acoustic_tokens * cfg.acoustic_dim);
    let mut a_mask: Vec<f32> = Vec::with_capacity(b);
    for (i, e) in examples.iter().enumerate() {
        for (j, (&id, &t)) in e.ids.iter().zip(&e.type_ids).enumerate() {
            ids[i * l + j] = id;
            types[i * l + j] = t;
            mask[i * l + j] = 1.0;
        }
        timing.extend_from_slice(&e.timing);
        match &e.acoustic {
            Some(a) => {
                acoustic.extend(a.iter().flatten());
                a_mask.push(1.0);
            }
            None => {
                acoustic.extend(std::iter::repeat_n(0.0, cfg.acoustic_tokens * cfg.acoustic_dim));
                a_mask.push(0.0);
            }
        }
    }
    Ok(Batch {
        ids: Tensor::from_vec(ids, (b, l), dev)?,
        type_ids: Tensor::from_vec(types, (b, l), dev)?,
        lex_mask: Tensor::from_vec(mask, (b, l), dev)?,
        timing: Tensor::from_vec(timing, (b, cfg.timing_dim), dev)?,
        acoustic: Tensor::from_vec(acoustic, (b, cfg.acoustic_tokens, cfg.acoustic_dim), dev)?,
        acoustic_mask: Tensor::from_vec(a_mask, b, dev)?,
    })
}
