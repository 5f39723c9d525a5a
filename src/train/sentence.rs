//! Sentence-embedding targets for training: a pretrained sentence encoder's (all-MiniLM-L6-v2)
//! mean-pooled embedding of each training case's user words, standardised per dimension.
//!
//! The student's final states over the user's tokens are pooled, projected by a training-only
//! linear layer and regressed onto these targets beside the classification loss
//! (`TrainConfig::sentence_distill`), so that the small encoder learns what a large one knows of
//! the words' meaning. The projection is not part of the model: inference is unchanged.

use super::reference::{batch, ReferenceClassifier};
use super::TrainError;
use crate::classify::student::ModelInput;
use candle_core::Device;
use std::collections::HashMap;
use std::path::Path;

/// Longest user transcript, in the teacher's tokens (special tokens included).
const MAX_TOKENS: usize = 64;

/// One standardised target row per training case.
pub struct SentenceTargets {
    pub dim: usize,
    pub rows: Vec<Vec<f32>>,
}

/// The targets of `texts` (one per case; duplicates are encoded once) from the MiniLM folder
/// `dir` (`config.json`, `tokenizer.json`, `model.safetensors`).
pub fn sentence_targets(dir: &Path, texts: &[&str]) -> Result<SentenceTargets, TrainError> {
    let teacher = ReferenceClassifier::load(dir)?;
    let tok = &teacher.encoder.tokenizer;
    let pad = teacher.encoder.pad;
    let mut unique: Vec<&str> = texts.to_vec();
    unique.sort_unstable();
    unique.dedup();
    let mut encoded: Vec<(usize, ModelInput)> = Vec::with_capacity(unique.len());
    for (k, text) in unique.iter().enumerate() {
        let e = tok.encode(*text, true).map_err(|e| TrainError::Other(format!("sentence teacher: {e}")))?;
        let mut ids = e.get_ids().to_vec();
        if ids.len() > MAX_TOKENS {
            let last = ids[ids.len() - 1];
            ids.truncate(MAX_TOKENS - 1);
            ids.push(last);
        }
        let type_ids = vec![0; ids.len()];
        encoded.push((k, ModelInput { ids, type_ids, timing: Vec::new(), acoustic: None, wide: Vec::new() }));
    }
    // batches of similar lengths pad least
    encoded.sort_by_key(|(_, e)| e.ids.len());
    let dim = teacher.model.config.hidden_size;
    let mut by_text: Vec<Vec<f32>> = vec![Vec::new(); unique.len()];
    for chunk in encoded.chunks(64) {
        let inputs: Vec<&ModelInput> = chunk.iter().map(|(_, e)| e).collect();
        let (ids, types, mask) = batch(&inputs, pad, &Device::Cpu)?;
        let pooled = teacher.model.pooled(&ids, &types, &mask)?.to_vec2::<f32>()?;
        for ((k, _), row) in chunk.iter().zip(pooled) {
            by_text[*k] = row;
        }
    }
    let index: HashMap<&str, usize> = unique.iter().enumerate().map(|(k, t)| (*t, k)).collect();
    let mut rows: Vec<Vec<f32>> = texts.iter().map(|t| by_text[index[t]].clone()).collect();
    // standardise each dimension over the cases
    let n = rows.len().max(1) as f64;
    for j in 0..dim {
        let mean = rows.iter().map(|r| r[j] as f64).sum::<f64>() / n;
        let var = rows.iter().map(|r| (r[j] as f64 - mean).powi(2)).sum::<f64>() / n;
        let sd = var.sqrt().max(1e-6);
        for r in rows.iter_mut() {
            r[j] = ((r[j] as f64 - mean) / sd) as f32;
        }
    }
    Ok(SentenceTargets { dim, rows })
}
