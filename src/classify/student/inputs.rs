//! From one interruption to the student's inputs: tokens, timing features, acoustic tokens.

use crate::classify::Input;
use crate::features::lexical::{LexicalEncoder, LexicalError};
use crate::features::overlap::{overlap_features, N_OVERLAP};
use crate::features::summary::{AcousticSummary, N_TOKENS, TOKEN_DIM};
use crate::features::text::counted_words;
use crate::features::timing::{timing_features, N_TIMING};

/// The model's inputs for one example.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInput {
    pub ids: Vec<u32>,
    pub type_ids: Vec<u32>,
    /// The timing token's values: the [`N_TIMING`] timing features, then with
    /// [`InputConfig::overlap`] the [`N_OVERLAP`] overlap features.
    pub timing: Vec<f32>,
    pub acoustic: Option<[[f32; TOKEN_DIM]; N_TOKENS]>,
    /// Rows of the model's linear companion ([`super::wide`]) for this interruption's features;
    /// empty for a model without one (filled by [`super::StudentClassifier::input`]).
    pub wide: Vec<u32>,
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
    /// How the user's words overlap the robot's said tail and unsaid head
    /// ([`crate::features::overlap`]), appended to the timing token. Computed from the robot's
    /// words whether or not the unsaid words are a token segment. Off in models from before it
    /// existed.
    pub overlap: bool,
}

impl Default for InputConfig {
    fn default() -> Self {
        InputConfig { user_words: true, unsaid_words: true, timing: true, overlap: false }
    }
}

impl InputConfig {
    /// The inputs of the first models: words, unsaid words and timing on, no overlap features.
    pub fn is_full(&self) -> bool {
        *self == InputConfig::default()
    }

    /// Values of the timing token.
    pub fn timing_dim(&self) -> usize {
        N_TIMING + if self.overlap { N_OVERLAP } else { 0 }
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
    let mut timing = timing.to_vec();
    if parts.overlap {
        timing.extend(overlap_features(user, input.said, input.unsaid));
    }
    Ok(ModelInput {
        ids: e.ids,
        type_ids: e.type_ids,
        timing,
        acoustic: input.acoustic.map(|a: &AcousticSummary| a.tokens),
        wide: Vec::new(),
    })
}
