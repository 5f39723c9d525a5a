//! From one interruption to the student's inputs: tokens, timing features, acoustic tokens.

use crate::classify::Input;
use crate::features::lexical::{LexicalEncoder, LexicalError};
use crate::features::summary::{AcousticSummary, N_TOKENS, TOKEN_DIM};
use crate::features::text::counted_words;
use crate::features::timing::{timing_features, N_TIMING};

/// The model's inputs for one example.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInput {
    pub ids: Vec<u32>,
    pub type_ids: Vec<u32>,
    pub timing: [f32; N_TIMING],
    pub acoustic: Option<[[f32; TOKEN_DIM]; N_TOKENS]>,
}

/// Builds the inputs of one interruption. The robot's speaking rate is taken from the words said
/// and the time elapsed (3 words/s when nothing was said yet); the overlap duration from the
/// audio when there is some.
pub fn model_input(enc: &LexicalEncoder, input: &Input<'_>) -> Result<ModelInput, LexicalError> {
    let said = input.said.join(" ");
    let unsaid = input.unsaid.join(" ");
    let e = enc.encode(input.user_text, &said, &unsaid)?;
    let n_said = input.said.len();
    let rate = if input.elapsed_s > 0.2 && n_said > 0 { n_said as f64 / input.elapsed_s } else { 3.0 };
    let timing = timing_features(
        input.elapsed_s,
        input.remaining_s,
        input.acoustic.map(|a| a.prosody.duration_s as f64),
        counted_words(input.user_text),
        rate,
        n_said,
        n_said + input.unsaid.len(),
    );
    Ok(ModelInput {
        ids: e.ids,
        type_ids: e.type_ids,
        timing,
        acoustic: input.acoustic.map(|a: &AcousticSummary| a.tokens),
    })
}
