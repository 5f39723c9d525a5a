//! The LLM: teacher for labels, fallback classifier for the cascade, and voice for clarify /
//! wrap-up / new-response utterances. One client for any OpenAI-compatible chat-completions
//! server (OpenAI, Ollama, llama.cpp server, vLLM), configured from the environment
//! (`BARGEIN_LLM_URL`, `BARGEIN_LLM_MODEL`, `BARGEIN_LLM_API_KEY` or `OPENAI_API_KEY`).
//!
//! Everything the LLM says is parsed strictly: a label that is not exactly one of the four is
//! "no answer" (never a fifth class), and a reply that is not plain speech is refused, so the
//! caller's fallback (the student's answer, the template utterance) stands.

mod client;
pub mod label;
mod pending;

pub use client::{parse_completion, CallOptions, LlmClient, LlmConfig, Reply, TokenLogprob, TopLogprob, Usage};
pub use pending::Pending;

use crate::classify::{Classifier, ClassifyError, Input, Intent, Probs};
use crate::respond::prompts::{quote, PromptKind};
use crate::respond::{format_history, LlmRequest};
use std::sync::Arc;
use std::time::Duration;

/// What went wrong with an LLM call.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LlmError {
    #[error("LLM configuration: {0}")]
    Config(String),
    #[error("LLM did not answer within the deadline ({after:?}, {attempts} attempt(s))")]
    Deadline { after: Duration, attempts: u32 },
    #[error("LLM server answered HTTP {status} after {attempts} attempt(s)")]
    Status { status: u16, attempts: u32 },
    #[error("LLM server refused the request: HTTP {status}: {body}")]
    Rejected { status: u16, body: String },
    #[error("cannot reach the LLM server: {0}")]
    Transport(String),
    #[error("LLM response: {0}")]
    Protocol(String),
    #[error("LLM answered {answer:?}, which is not one of the four labels")]
    NoAnswer { answer: String },
    #[error("LLM reply refused: {reason}: {reply:?}")]
    BadReply { reason: String, reply: String },
}

/// The label in an answer, when the answer is exactly one of the four labels: optionally in
/// quotes or backticks, with a final full stop, in any letter case, or as a JSON object with a
/// single `label` (or `intent`) field. Anything else (extra words, two labels, another label
/// name) is no answer.
pub fn parse_label(answer: &str) -> Option<Intent> {
    let mut s = answer.trim();
    if let Some(inner) = s.strip_prefix("```") {
        let inner = inner.strip_suffix("```")?;
        let inner = inner.trim_start_matches(|c: char| c.is_ascii_alphabetic());
        s = inner.trim();
    }
    let owned;
    if s.starts_with('{') {
        let v: serde_json::Value = serde_json::from_str(s).ok()?;
        let obj = v.as_object()?;
        if obj.len() != 1 {
            return None;
        }
        let (key, value) = obj.iter().next()?;
        if key != "label" && key != "intent" {
            return None;
        }
        owned = value.as_str()?.to_string();
        s = &owned;
    }
    let s = s.trim().trim_matches(|c| c == '"' || c == '\'' || c == '`').trim();
    let s = s.strip_suffix('.').unwrap_or(s).trim();
    Intent::ALL.into_iter().find(|i| i.as_str().eq_ignore_ascii_case(s))
}

/// The four label probabilities from the per-token log-probabilities of a label answer.
///
/// Walks the generated tokens; at each position, the probability mass of the alternatives that
/// keep a label possible multiplies that label's probability. A label stops collecting factors
/// once the generated text has left it (its remaining tokens are taken as certain) or completed
/// it. `None` when the tokens do not spell a label path (e.g. a JSON answer).
pub fn label_probs(tokens: &[TokenLogprob]) -> Option<Probs> {
    let labels: Vec<String> = Intent::ALL.iter().map(|i| i.as_str().to_string()).collect();
    let norm = |s: &str| s.trim_start().trim_start_matches(['"', '\'', '`']).to_ascii_lowercase();
    let consistent = |text: &str, label: &str| {
        let c = norm(text);
        !c.is_empty() && (label.starts_with(&c) || c.starts_with(label))
    };
    let mut mass = [1.0f64; 4];
    let mut alive = [true; 4];
    let mut prefix = String::new();
    for tok in tokens {
        if !alive.iter().any(|a| *a) {
            break;
        }
        let mut alts: Vec<(&str, f64)> = tok.top_logprobs.iter().map(|t| (t.token.as_str(), t.logprob)).collect();
        if !alts.iter().any(|(t, _)| *t == tok.token) {
            alts.push((tok.token.as_str(), tok.logprob));
        }
        let chosen = format!("{prefix}{}", tok.token);
        if norm(&chosen).is_empty() {
            prefix = chosen; // leading whitespace or quote: no information yet
            continue;
        }
        for (k, label) in labels.iter().enumerate() {
            if !alive[k] {
                continue;
            }
            let p: f64 =
                alts.iter().filter(|(t, _)| consistent(&format!("{prefix}{t}"), label)).map(|(_, lp)| lp.exp()).sum();
            mass[k] *= p.min(1.0);
            let c = norm(&chosen);
            if !label.starts_with(&c) || c.len() >= label.len() {
                alive[k] = false; // left the label, or finished it
            }
        }
        prefix = chosen;
    }
    let total: f64 = mass.iter().sum();
    if !(total.is_finite() && total > 0.0) || alive.iter().all(|a| *a) {
        return None;
    }
    Some(Probs(mass.map(|m| (m / total) as f32)))
}

/// The classification request for one interruption, from `prompts/classify.md`. Every value
/// from the conversation is inserted as one quoted JSON string, so user speech stays data: it
/// cannot add lines, close the `<case>` block or fill another placeholder.
pub fn classify_request(input: &Input<'_>) -> LlmRequest {
    let context = if input.context.is_empty() { "(not given)" } else { input.context };
    let history = if input.history.is_empty() { "(none)".to_string() } else { format_history(input.history) };
    PromptKind::Classify.template().render(&[
        ("context", &quote(context)),
        ("history", &history),
        ("said", &quote(&input.said.join(" "))),
        ("unsaid", &quote(&input.unsaid.join(" "))),
        ("elapsed_s", &format!("{:.1}", input.elapsed_s)),
        ("user_text", &quote(input.user_text)),
    ])
}

/// A label from the LLM, with where its probabilities came from.
#[derive(Debug, Clone, PartialEq)]
pub struct LlmLabel {
    pub intent: Intent,
    /// From the token log-probabilities when the server gave them; else all mass on `intent`.
    pub probs: Probs,
    pub from_logprobs: bool,
    pub reply: Reply,
}

/// Asks for the label of `request` within `deadline`.
pub fn ask_label(client: &LlmClient, request: &LlmRequest, deadline: Duration) -> Result<LlmLabel, LlmError> {
    let reply = client.chat(request, CallOptions::label(deadline))?;
    let intent = parse_label(&reply.content).ok_or_else(|| LlmError::NoAnswer { answer: reply.content.clone() })?;
    let soft = reply.logprobs.as_deref().and_then(label_probs).filter(|p| p.top().0 == intent);
    Ok(LlmLabel { intent, probs: soft.unwrap_or_else(|| Probs::certain(intent)), from_logprobs: soft.is_some(), reply })
}

/// The LLM as a classifier (`--classifier llm`): every interruption goes to the server.
#[derive(Debug, Clone)]
pub struct LlmClassifier {
    pub client: Arc<LlmClient>,
    pub deadline: Duration,
}

impl LlmClassifier {
    pub fn new(client: Arc<LlmClient>, deadline: Duration) -> LlmClassifier {
        LlmClassifier { client, deadline }
    }
}

impl Classifier for LlmClassifier {
    fn name(&self) -> &str {
        "llm"
    }

    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        ask_label(&self.client, &classify_request(input), self.deadline)
            .map(|l| l.probs)
            .map_err(|e| ClassifyError::Failed { name: "llm".into(), reason: e.to_string() })
    }
}

/// Most words a spoken reply may have.
pub const MAX_REPLY_WORDS: usize = 80;

/// The reply as plain speech, or why it is refused: it must be non-empty, at most
/// [`MAX_REPLY_WORDS`] words, one paragraph, and free of markup, lists, role prefixes and
/// JSON. Surrounding quotes are removed.
pub fn parse_reply(reply: &str) -> Result<String, LlmError> {
    let bad =
        |reason: &str| Err(LlmError::BadReply { reason: reason.into(), reply: reply.chars().take(200).collect() });
    let s = reply.trim();
    let s = if s.len() >= 2 && s.starts_with('"') && s.ends_with('"') { s[1..s.len() - 1].trim() } else { s };
    if s.is_empty() {
        return bad("empty");
    }
    if s.contains("\n\n") || s.lines().count() > 3 {
        return bad("more than one paragraph");
    }
    if s.contains(['*', '#', '<', '>', '{', '}', '[', ']', '`', '|']) {
        return bad("markup");
    }
    let lower = s.to_ascii_lowercase();
    if ["robot:", "user:", "assistant:", "system:"].iter().any(|p| lower.starts_with(p))
        || s.lines().any(|l| l.trim_start().starts_with("- ") || l.trim_start().starts_with("1."))
    {
        return bad("role prefix or list");
    }
    let words = s.split_whitespace().count();
    if words > MAX_REPLY_WORDS {
        return bad(&format!("{words} words (at most {MAX_REPLY_WORDS})"));
    }
    Ok(s.split_whitespace().collect::<Vec<_>>().join(" "))
}

/// Asks for a spoken reply to `request` (clarify, wrap-up, new response) within `deadline`.
pub fn ask_reply(client: &LlmClient, request: &LlmRequest, deadline: Duration) -> Result<String, LlmError> {
    let reply = client.chat(request, CallOptions::reply(deadline))?;
    parse_reply(&reply.content)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok(token: &str, lp: f64, alts: &[(&str, f64)]) -> TokenLogprob {
        TokenLogprob {
            token: token.into(),
            logprob: lp,
            top_logprobs: alts.iter().map(|(t, l)| TopLogprob { token: t.to_string(), logprob: *l }).collect(),
        }
    }

    #[test]
    fn labels_parse_strictly() {
        assert_eq!(parse_label("disruptive"), Some(Intent::Disruptive));
        assert_eq!(parse_label("  \"Cooperative-Agreement.\"\n"), Some(Intent::Agreement));
        assert_eq!(parse_label("`cooperative-assistance`"), Some(Intent::Assistance));
        assert_eq!(parse_label("{\"label\": \"cooperative-clarification\"}"), Some(Intent::Clarification));
        assert_eq!(parse_label("```json\n{\"intent\": \"disruptive\"}\n```"), Some(Intent::Disruptive));
        for bad in [
            "",
            "agreement",
            "the label is disruptive",
            "disruptive, I think",
            "cooperative-agreement\ndisruptive",
            "{\"label\": \"disruptive\", \"why\": \"x\"}",
            "{\"answer\": \"disruptive\"}",
            "{\"label\": 3}",
            "cooperative",
            "neutral",
        ] {
            assert_eq!(parse_label(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn probabilities_from_token_logprobs() {
        // "cooperative" (0.8) vs "disruptive" (0.2), then "-", then "agreement" 0.7 / "ass" 0.2 / "clar" 0.1
        let tokens = [
            tok("cooperative", (0.8f64).ln(), &[("cooperative", (0.8f64).ln()), ("disruptive", (0.2f64).ln())]),
            tok("-", 0.0, &[("-", 0.0)]),
            tok(
                "agreement",
                (0.7f64).ln(),
                &[("agreement", (0.7f64).ln()), ("ass", (0.2f64).ln()), ("clar", (0.1f64).ln())],
            ),
        ];
        let p = label_probs(&tokens).unwrap();
        let want = [0.56, 0.16, 0.08, 0.2];
        for (got, want) in p.0.iter().zip(want) {
            assert!((*got as f64 - want).abs() < 1e-6, "{:?}", p.0);
        }
        // a JSON answer does not spell a label path
        assert_eq!(label_probs(&[tok("{\"", -0.01, &[("{\"", -0.01)])]), None);
    }

    #[test]
    fn replies_are_plain_speech() {
        assert_eq!(
            parse_reply(" \"Twelve square metres, about the size of a small room.\" ").unwrap(),
            "Twelve square metres, about the size of a small room."
        );
        for bad in [
            "",
            "**Answer:** twelve",
            "robot: twelve",
            "- one\n- two",
            "{\"text\": \"hi\"}",
            "a\n\nb",
            "<think>x</think> twelve",
        ] {
            assert!(parse_reply(bad).is_err(), "{bad:?}");
        }
        assert!(parse_reply(&"word ".repeat(81)).is_err());
    }
}
