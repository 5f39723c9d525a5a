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

/// Which parts of an interruption the model sees (ablations switch them off; kept in
/// `config.json` so inference builds the inputs the model was trained on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InputConfig {
    /// The user's words (tokens and their count); off: "audio only" (with the acoustic tokens).
    pub user_words: bool,
    /// The robot's words it had yet to say (the `unsaid head` segment).
    pub unsaid_words: bool,
    /// The robot-side timing features: elapsed, remaining, speaking rate, said fraction (the
    /// overlap duration and the user's word count stay).
    pub timing: bool,
}

impl Default for InputConfig {
    fn default() -> Self {
        InputConfig { user_words: true, unsaid_words: true, timing: true }
    }
}

impl InputConfig {
    /// Everything on: the default model's inputs.
    pub fn is_full(&self) -> bool {
        *self == InputConfig::default()
    }
}

/// Builds the inputs of one interruption with every part on (see [`model_input_with`]).
pub fn model_input(enc: &LexicalEncoder, input: &Input<'_>) -> Result<ModelInput, LexicalError> {
    model_input_with(enc, input, &InputConfig::default())
}

/// Builds the inputs of one interruption. The robot's speaking rate is taken from the words said
/// and the time elapsed (3 words/s when nothing was said yet); the overlap duration from the
/// audio when there is some.
pub fn model_input_with(
    enc: &LexicalEncoder,
    input: &Input<'_>,
    parts: &InputConfig,
) -> Result<ModelInput, LexicalError> {
    let said = input.said.join(" ");
    let unsaid = if parts.unsaid_words { input.unsaid.join(" ") } else { String::new() };
    let user = if parts.user_words { input.user_text } else { "" };
    let e = enc.encode(user, &said, &unsaid)?;
    let n_said = input.said.len();
    let rate = if input.elapsed_s > 0.2 && n_said > 0 { n_said as f64 / input.elapsed_s } else { 3.0 };
    let mut timing = timing_features(
        input.elapsed_s,
        input.remaining_s,
        input.acoustic.map(|a| a.prosody.duration_s as f64),
        counted_words(user),
        rate,
        n_said,
        n_said + input.unsaid.len(),
    );
    if !parts.timing {
        for k in [0, 1, 4, 5] {
            timing[k] = 0.0;
        }
    }
    Ok(ModelInput {
        ids: e.ids,
        type_ids: e.type_ids,
        timing,
        acoustic: input.acoustic.map(|a: &AcousticSummary| a.tokens),
    })
}
