//! The chat-completions client: one blocking call with a deadline, bounded retries with backoff
//! on 429 and 5xx inside that deadline, TLS through ureq's rustls.

use super::LlmError;
use crate::respond::LlmRequest;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// Where the LLM is and how to call it.
#[derive(Debug, Clone, PartialEq)]
pub struct LlmConfig {
    /// Base URL of an OpenAI-compatible server, e.g. `http://localhost:11434/v1`;
    /// `/chat/completions` is appended unless the URL already ends with it.
    pub base_url: String,
    pub model: String,
    pub api_key: Option<String>,
    /// Retries after the first attempt (on 429, 5xx and connection failures).
    pub max_retries: u32,
    /// First backoff; doubles on every retry.
    pub backoff: Duration,
    /// Largest response body read (bytes).
    pub max_body: u64,
}

impl LlmConfig {
    pub fn new(base_url: impl Into<String>, model: impl Into<String>) -> LlmConfig {
        LlmConfig {
            base_url: base_url.into(),
            model: model.into(),
            api_key: None,
            max_retries: 3,
            backoff: Duration::from_millis(100),
            max_body: 1 << 20,
        }
    }

    /// From `BARGEIN_LLM_URL`, `BARGEIN_LLM_MODEL` and `BARGEIN_LLM_API_KEY` (or
    /// `OPENAI_API_KEY`). `Ok(None)` when no URL is set: there is no LLM.
    pub fn from_env() -> Result<Option<LlmConfig>, LlmError> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// As [`LlmConfig::from_env`], reading variables through `get`.
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<Option<LlmConfig>, LlmError> {
        let Some(url) = get("BARGEIN_LLM_URL").filter(|u| !u.trim().is_empty()) else {
            return Ok(None);
        };
        let url = url.trim().to_string();
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            return Err(LlmError::Config(format!("BARGEIN_LLM_URL must start with http:// or https://, got {url:?}")));
        }
        let model = get("BARGEIN_LLM_MODEL")
            .filter(|m| !m.trim().is_empty())
            .ok_or_else(|| LlmError::Config("BARGEIN_LLM_URL is set but BARGEIN_LLM_MODEL is not".into()))?;
        let mut cfg = LlmConfig::new(url, model.trim());
        cfg.api_key = get("BARGEIN_LLM_API_KEY").or_else(|| get("OPENAI_API_KEY")).filter(|k| !k.trim().is_empty());
        Ok(Some(cfg))
    }

    /// The chat-completions endpoint.
    pub fn endpoint(&self) -> String {
        let base = self.base_url.trim_end_matches('/');
        if base.ends_with("/chat/completions") {
            base.to_string()
        } else {
            format!("{base}/chat/completions")
        }
    }
}

/// Settings of one call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CallOptions {
    /// Everything, retries included, ends by then.
    pub deadline: Duration,
    pub max_tokens: u32,
    pub temperature: f32,
    /// Ask for the top log-probabilities of each generated token.
    pub logprobs: bool,
}

impl CallOptions {
    /// A label: a few tokens, greedy, with log-probabilities.
    pub fn label(deadline: Duration) -> CallOptions {
        CallOptions { deadline, max_tokens: 12, temperature: 0.0, logprobs: true }
    }

    /// A spoken reply of a few sentences.
    pub fn reply(deadline: Duration) -> CallOptions {
        CallOptions { deadline, max_tokens: 160, temperature: 0.3, logprobs: false }
    }
}

/// Token use of a call, as the server reports it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Usage {
    #[serde(default)]
    pub prompt_tokens: u64,
    #[serde(default)]
    pub completion_tokens: u64,
}

/// One generated token with its log-probability and the top alternatives at its position.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TokenLogprob {
    pub token: String,
    pub logprob: f64,
    #[serde(default)]
    pub top_logprobs: Vec<TopLogprob>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TopLogprob {
    pub token: String,
    pub logprob: f64,
}

/// The server's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub content: String,
    /// Per-token log-probabilities, when the server gave them.
    pub logprobs: Option<Vec<TokenLogprob>>,
    pub usage: Usage,
    /// Attempts made (1 = no retry).
    pub attempts: u32,
    pub latency: Duration,
}

#[derive(Serialize)]
struct Body<'a> {
    model: &'a str,
    messages: &'a [crate::respond::Message],
    max_tokens: u32,
    temperature: f32,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    logprobs: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    top_logprobs: Option<u32>,
    stream: bool,
}

#[derive(Deserialize)]
struct Completion {
    choices: Vec<Choice>,
    #[serde(default)]
    usage: Option<Usage>,
}

#[derive(Deserialize)]
struct Choice {
    message: ChoiceMessage,
    #[serde(default)]
    logprobs: Option<ChoiceLogprobs>,
}

#[derive(Deserialize)]
struct ChoiceMessage {
    #[serde(default)]
    content: Option<String>,
}

#[derive(Deserialize)]
struct ChoiceLogprobs {
    #[serde(default)]
    content: Option<Vec<TokenLogprob>>,
}

/// A client for one OpenAI-compatible server; cheap to share between threads.
#[derive(Debug, Clone)]
pub struct LlmClient {
    config: LlmConfig,
    agent: ureq::Agent,
}

impl LlmClient {
    pub fn new(config: LlmConfig) -> LlmClient {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .max_redirects(0)
            .user_agent(concat!("bargein/", env!("CARGO_PKG_VERSION")))
            .build()
            .into();
        LlmClient { config, agent }
    }

    /// From the environment; `Ok(None)` when no LLM is configured.
    pub fn from_env() -> Result<Option<LlmClient>, LlmError> {
        Ok(LlmConfig::from_env()?.map(LlmClient::new))
    }

    pub fn config(&self) -> &LlmConfig {
        &self.config
    }

    /// Sends `request`; retries 429, 5xx and connection failures with doubling backoff (honouring
    /// `Retry-After` seconds) while the deadline allows, and gives up at the deadline.
    pub fn chat(&self, request: &LlmRequest, opts: CallOptions) -> Result<Reply, LlmError> {
        let start = Instant::now();
        let body = serde_json::to_vec(&Body {
            model: &self.config.model,
            messages: &request.messages,
            max_tokens: opts.max_tokens,
            temperature: opts.temperature,
            logprobs: opts.logprobs,
            top_logprobs: opts.logprobs.then_some(5),
            stream: false,
        })
        .map_err(|e| LlmError::Protocol(format!("request does not serialise: {e}")))?;
        let url = self.config.endpoint();
        let mut backoff = self.config.backoff;
        let mut attempt = 0;
        loop {
            attempt += 1;
            let left = opts.deadline.checked_sub(start.elapsed()).filter(|d| !d.is_zero());
            let Some(left) = left else {
                return Err(LlmError::Deadline { after: start.elapsed(), attempts: attempt - 1 });
            };
            let outcome = self.attempt(&url, &body, left);
            let retry_after = match outcome {
                Ok(Attempt::Done(mut reply)) => {
                    reply.attempts = attempt;
                    reply.latency = start.elapsed();
                    return Ok(reply);
                }
                Ok(Attempt::Retry { status, retry_after }) => {
                    if attempt > self.config.max_retries {
                        return Err(LlmError::Status { status, attempts: attempt });
                    }
                    retry_after
                }
                Err(AttemptError::Final(e)) => return Err(e),
                Err(AttemptError::Transport(e)) => {
                    if start.elapsed() >= opts.deadline {
                        return Err(LlmError::Deadline { after: start.elapsed(), attempts: attempt });
                    }
                    if attempt > self.config.max_retries {
                        return Err(e);
                    }
                    None
                }
            };
            let wait = retry_after.unwrap_or(backoff).max(backoff);
            backoff = backoff.saturating_mul(2);
            let left = opts.deadline.saturating_sub(start.elapsed());
            if wait >= left {
                return Err(LlmError::Deadline { after: start.elapsed(), attempts: attempt });
            }
            std::thread::sleep(wait);
        }
    }

    fn attempt(&self, url: &str, body: &[u8], left: Duration) -> Result<Attempt, AttemptError> {
        let mut req = self.agent.post(url).header("Content-Type", "application/json");
        if let Some(key) = &self.config.api_key {
            req = req.header("Authorization", &format!("Bearer {key}"));
        }
        let resp = req.config().timeout_global(Some(left)).build().send(body);
        let mut resp = match resp {
            Ok(r) => r,
            Err(ureq::Error::Timeout(_)) => {
                return Err(AttemptError::Final(LlmError::Deadline { after: left, attempts: 1 }))
            }
            Err(e) => return Err(AttemptError::Transport(LlmError::Transport(e.to_string()))),
        };
        let status = resp.status().as_u16();
        if status == 429 || (500..600).contains(&status) {
            let retry_after = resp
                .headers()
                .get("retry-after")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.trim().parse::<f64>().ok())
                .filter(|s| s.is_finite() && *s >= 0.0)
                .map(Duration::from_secs_f64);
            return Ok(Attempt::Retry { status, retry_after });
        }
        let text = resp.body_mut().with_config().limit(self.config.max_body).read_to_string();
        let text = match text {
            Ok(t) => t,
            Err(ureq::Error::Timeout(_)) => {
                return Err(AttemptError::Final(LlmError::Deadline { after: left, attempts: 1 }))
            }
            Err(e) => return Err(AttemptError::Final(LlmError::Protocol(format!("reading the response body: {e}")))),
        };
        if !(200..300).contains(&status) {
            let snippet: String = text.chars().take(200).collect();
            return Err(AttemptError::Final(LlmError::Rejected { status, body: snippet }));
        }
        parse_completion(&text).map(Attempt::Done).map_err(AttemptError::Final)
    }
}

/// The first choice of a chat-completions response body: its message content, token
/// log-probabilities and usage. Any other shape is a protocol error.
pub fn parse_completion(body: &str) -> Result<Reply, LlmError> {
    let completion: Completion = serde_json::from_str(body)
        .map_err(|e| LlmError::Protocol(format!("response is not a chat completion: {e}")))?;
    let choice =
        completion.choices.into_iter().next().ok_or_else(|| LlmError::Protocol("response has no choices".into()))?;
    let content =
        choice.message.content.ok_or_else(|| LlmError::Protocol("the choice has no message content".into()))?;
    Ok(Reply {
        content,
        logprobs: choice.logprobs.and_then(|l| l.content),
        usage: completion.usage.unwrap_or_default(),
        attempts: 1,
        latency: Duration::ZERO,
    })
}

enum Attempt {
    Done(Reply),
    Retry { status: u16, retry_after: Option<Duration> },
}

enum AttemptError {
    /// Worth another attempt (connection refused or reset).
    Transport(LlmError),
    /// Not worth another attempt.
    Final(LlmError),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_from_environment_variables() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
        };
        assert_eq!(LlmConfig::from_lookup(env(&[])).unwrap(), None);
        let cfg = LlmConfig::from_lookup(env(&[
            ("BARGEIN_LLM_URL", "http://127.0.0.1:8080/v1/"),
            ("BARGEIN_LLM_MODEL", "qwen"),
            ("OPENAI_API_KEY", "sk-x"),
        ]))
        .unwrap()
        .unwrap();
        assert_eq!(cfg.endpoint(), "http://127.0.0.1:8080/v1/chat/completions");
        assert_eq!(cfg.api_key.as_deref(), Some("sk-x"));
        let own = LlmConfig::from_lookup(env(&[
            ("BARGEIN_LLM_URL", "https://api.example.org/v1/chat/completions"),
            ("BARGEIN_LLM_MODEL", "m"),
            ("BARGEIN_LLM_API_KEY", "mine"),
            ("OPENAI_API_KEY", "theirs"),
        ]))
        .unwrap()
        .unwrap();
        assert_eq!(own.api_key.as_deref(), Some("mine"));
        assert_eq!(own.endpoint(), "https://api.example.org/v1/chat/completions");
        let no_model = LlmConfig::from_lookup(env(&[("BARGEIN_LLM_URL", "http://x")])).unwrap_err();
        assert!(no_model.to_string().contains("BARGEIN_LLM_MODEL"), "{no_model}");
        let bad = LlmConfig::from_lookup(env(&[("BARGEIN_LLM_URL", "ftp://x"), ("BARGEIN_LLM_MODEL", "m")]));
        assert!(bad.unwrap_err().to_string().contains("ftp://x"));
    }
}
