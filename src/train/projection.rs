//! Factorised lexical tables for training (`TrainConfig::learned_projection`,
//! `TrainConfig::head_projection`).
//!
//! A small corpus trains a free embedding row only for the tokens it shows, and rarely enough
//! for most of them; a word of an unseen setting keeps its starting row. Here a token's embedding
//! is its pretrained row (frozen, centred) times a projection learned from every token, plus the
//! student's own row as a residual that starts at zero, so what the frequent words teach the
//! projection moves the rare and unseen ones too. The lexical head's rows can be factorised the
//! same way (a projection to the four logits of each segment, zero at the start).
//!
//! The projections exist only in training: dev scoring, snapshots and the saved model see the
//! tables folded (residual + rows · projection), so the model's keys, size, speed and every
//! inference path are unchanged.

use crate::classify::student::model::{Batch, Offsets};
use candle_core::{DType, Result, Tensor, Var};

/// The frozen rows, the trained projections and the student tables they add to.
pub struct Projections {
    /// `[V, width]`, the pretrained rows of the vocabulary, centred.
    rows: Tensor,
    /// `[width, hidden]` and the student's `embeddings.tokens.weight`.
    tokens: Option<(Var, Var)>,
    /// `[width, 3 x labels]` and the student's `lexical_head.weight` (`[3V, labels]`).
    head: Option<(Var, Var)>,
    labels: usize,
}

/// The residual tables, put aside while the folded ones are in place.
pub struct Residuals {
    tokens: Option<Tensor>,
    head: Option<Tensor>,
}

/// What a step adds to the tables' rows (see [`Offsets`]).
pub struct StepOffsets {
    tokens: Option<Tensor>,
    head: Option<Tensor>,
}

impl StepOffsets {
    pub fn as_offsets(&self) -> Offsets<'_> {
        Offsets { tokens: self.tokens.as_ref(), head: self.head.as_ref() }
    }
}

impl Projections {
    /// `token_table` (with its projection's start `[width, hidden]`) is zeroed to become the
    /// residual; `head_table`'s projection starts at zero (the head is zero at the start).
    pub fn new(
        rows: Tensor,
        token_table: Option<(Var, &Tensor)>,
        head_table: Option<Var>,
        labels: usize,
    ) -> Result<Projections> {
        let tokens = match token_table {
            Some((table, start)) => {
                table.set(&table.zeros_like()?)?;
                Some((Var::from_tensor(start)?, table))
            }
            None => None,
        };
        let head = match head_table {
            Some(table) => Some((Var::zeros((rows.dim(1)?, 3 * labels), DType::F32, rows.device())?, table)),
            None => None,
        };
        Ok(Projections { rows, tokens, head, labels })
    }

    /// The trained projections (for the optimiser and the moving average).
    pub fn vars(&self) -> Vec<Var> {
        self.tokens.iter().chain(&self.head).map(|(p, _)| p.clone()).collect()
    }

    /// The residual tables (the student's own, trained beside the projections).
    pub fn residuals(&self) -> Vec<Var> {
        self.tokens.iter().chain(&self.head).map(|(_, t)| t.clone()).collect()
    }

    /// The rows' contributions for `batch`.
    pub fn offsets(&self, batch: &Batch) -> Result<StepOffsets> {
        let (b, l) = batch.ids.dims2()?;
        let g = self.rows.index_select(&batch.ids.flatten_all()?, 0)?; // [B L, width]
        let tokens = match &self.tokens {
            Some((p, _)) => Some(g.matmul(p.as_tensor())?.reshape((b, l, ()))?),
            None => None,
        };
        let head = match &self.head {
            Some((q, _)) => {
                // each token's row for its own segment (type 0-2) of [B, L, 3, labels]
                let all = g.matmul(q.as_tensor())?.reshape((b, l, 3, self.labels))?;
                let segments = Tensor::arange(0u32, 3, g.device())?.reshape((1, 1, 3))?;
                let pick = batch.type_ids.unsqueeze(2)?.broadcast_eq(&segments)?.to_dtype(DType::F32)?;
                Some(all.broadcast_mul(&pick.unsqueeze(3)?)?.sum(2)?)
            }
            None => None,
        };
        Ok(StepOffsets { tokens, head })
    }

    /// Puts the folded tables (residual + rows · projection) in place and returns the residuals.
    pub fn fold(&self) -> Result<Residuals> {
        let tokens = match &self.tokens {
            Some((p, table)) => {
                let r = table.as_tensor().copy()?;
                table.set(&(&r + self.rows.matmul(p.as_tensor())?)?)?;
                Some(r)
            }
            None => None,
        };
        let head = match &self.head {
            Some((q, table)) => {
                // [V, 3 x labels] -> [3, V, labels]: row type * V + id, as the head indexes them
                let r = table.as_tensor().copy()?;
                let v = self.rows.dim(0)?;
                let folded = self.rows.matmul(q.as_tensor())?.reshape((v, 3, self.labels))?.transpose(0, 1)?;
                table.set(&(&r + folded.contiguous()?.reshape((3 * v, self.labels))?)?)?;
                Some(r)
            }
            None => None,
        };
        Ok(Residuals { tokens, head })
    }

    /// Puts the residual tables back (training goes on from them).
    pub fn unfold(&self, residuals: Residuals) -> Result<()> {
        if let (Some((_, table)), Some(r)) = (&self.tokens, residuals.tokens) {
            table.set(&r)?;
        }
        if let (Some((_, table)), Some(r)) = (&self.head, residuals.head) {
            table.set(&r)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::student::model::{ModelConfig, Student};
    use candle_core::Device;
    use candle_nn::{VarBuilder, VarMap};

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        // a fixed, seed-dependent pattern: enough to make every row different
        let n: usize = shape.iter().product();
        let v: Vec<f32> =
            (0..n).map(|i| (((i as u64 * 2_654_435_761 + seed * 97) % 1000) as f32 / 500.0) - 1.0).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn the_folded_tables_give_the_forward_the_offsets_gave() {
        let cfg = ModelConfig {
            vocab_size: 30,
            hidden: 16,
            layers: 1,
            heads: 2,
            ffn: 32,
            max_tokens: 8,
            acoustic_tokens: crate::features::summary::N_TOKENS,
            acoustic_dim: crate::features::summary::TOKEN_DIM,
            timing_dim: 3,
            layer_norm_eps: 1e-5,
            labels: 4,
            lexical_head: true,
        };
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let model = Student::load(VarBuilder::from_varmap(&varmap, DType::F32, &dev), &cfg).unwrap();
        crate::train::init_weights(&varmap, 5).unwrap();
        let (tokens, head) = {
            let data = varmap.data().lock().unwrap();
            (data["embeddings.tokens.weight"].clone(), data["lexical_head.weight"].clone())
        };
        let width = 12;
        let p = Projections::new(
            randn(&[30, width], 1),
            Some((tokens.clone(), &randn(&[width, 16], 2))),
            Some(head.clone()),
            4,
        )
        .unwrap();
        assert_eq!(tokens.as_tensor().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // residuals and the head's projection away from their starts, as after some training
        tokens.set(&(randn(&[30, 16], 3) * 0.1).unwrap()).unwrap();
        head.set(&randn(&[90, 4], 4)).unwrap();
        p.vars()[1].set(&(randn(&[width, 12], 5) * 0.5).unwrap()).unwrap();
        let (b, l) = (2, 6);
        let ids = Tensor::from_vec(vec![1u32, 5, 9, 2, 7, 3, 4, 29, 2, 11, 0, 0], (b, l), &dev).unwrap();
        let type_ids = Tensor::from_vec(vec![0u32, 0, 1, 1, 2, 2, 0, 1, 1, 2, 0, 0], (b, l), &dev).unwrap();
        let mut mask = vec![1f32; b * l];
        mask[10] = 0.0;
        mask[11] = 0.0;
        let batch = Batch {
            ids,
            type_ids,
            lex_mask: Tensor::from_vec(mask, (b, l), &dev).unwrap(),
            timing: randn(&[b, 3], 6),
            acoustic: Tensor::zeros((b, cfg.acoustic_tokens, cfg.acoustic_dim), DType::F32, &dev).unwrap(),
            acoustic_mask: Tensor::zeros(b, DType::F32, &dev).unwrap(),
        };
        let offsets = p.offsets(&batch).unwrap();
        let (with, _) = model.forward_states_with(&batch, offsets.as_offsets(), None).unwrap();
        let plain = model.forward(&batch).unwrap();
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff(&with, &plain) > 1e-3, "the offsets change nothing: the test would prove nothing");
        let residual_tokens = tokens.as_tensor().copy().unwrap();
        let residuals = p.fold().unwrap();
        let folded = model.forward(&batch).unwrap();
        assert!(diff(&with, &folded) < 1e-5, "folded forward differs by {}", diff(&with, &folded));
        p.unfold(residuals).unwrap();
        assert_eq!(diff(tokens.as_tensor(), &residual_tokens), 0.0);
        assert!(diff(&model.forward(&batch).unwrap(), &plain) < 1e-7);
    }
}
