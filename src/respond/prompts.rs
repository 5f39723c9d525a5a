//! Prompt templates (the files in `prompts/`, compiled in) and the chat requests built from them.
//! A template has a `### system` and a `### user` section with `{placeholders}`; values are
//! inserted once, never re-scanned, so user text cannot inject a placeholder.

use serde::Serialize;

/// A chat message.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Message {
    pub role: &'static str,
    pub content: String,
}

/// A chat-completions request body, without the model and sampling settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LlmRequest {
    pub kind: PromptKind,
    pub messages: Vec<Message>,
}

/// Which prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PromptKind {
    Classify,
    Clarify,
    WrapUp,
    NewResponse,
}

impl PromptKind {
    pub fn template(self) -> PromptTemplate {
        let text = match self {
            PromptKind::Classify => include_str!("../../prompts/classify.md"),
            PromptKind::Clarify => include_str!("../../prompts/clarify.md"),
            PromptKind::WrapUp => include_str!("../../prompts/wrap_up.md"),
            PromptKind::NewResponse => include_str!("../../prompts/new_response.md"),
        };
        PromptTemplate::parse(self, text)
    }
}

/// A parsed prompt file.
#[derive(Debug, Clone)]
pub struct PromptTemplate {
    pub kind: PromptKind,
    pub system: String,
    pub user: String,
}

impl PromptTemplate {
    /// Splits a prompt file into its `### system` and `### user` sections.
    pub fn parse(kind: PromptKind, text: &str) -> PromptTemplate {
        let body = text.trim_start().strip_prefix("### system").unwrap_or(text);
        let (system, user) = body.split_once("\n### user\n").unwrap_or(("", body));
        PromptTemplate { kind, system: system.trim().to_string(), user: user.trim().to_string() }
    }

    /// The request with `values` filled in.
    pub fn render(&self, values: &[(&str, &str)]) -> LlmRequest {
        LlmRequest {
            kind: self.kind,
            messages: vec![
                Message { role: "system", content: fill(&self.system, values) },
                Message { role: "user", content: fill(&self.user, values) },
            ],
        }
    }
}

/// Replaces each `{name}` of `template` by its value, in one pass: text coming from values is
/// never scanned for placeholders again. Unknown placeholders stay as they are.
pub fn fill(template: &str, values: &[(&str, &str)]) -> String {
    let mut out = String::with_capacity(template.len() + 256);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        match after.find('}') {
            Some(close) if after[..close].chars().all(|c| c.is_ascii_alphanumeric() || c == '_') => {
                let name = &after[..close];
                match values.iter().find(|(k, _)| *k == name) {
                    Some((_, v)) => out.push_str(v),
                    None => {
                        out.push('{');
                        out.push_str(name);
                        out.push('}');
                    }
                }
                rest = &after[close + 1..];
            }
            _ => {
                out.push('{');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Text as a quoted data string: JSON string escaping, so quotes and newlines inside user
/// speech cannot break out of their line, and `<` / `>` escaped as `\u003c` / `\u003e`, so it
/// cannot open or close a tag such as `</case>`. The result is still valid JSON.
pub fn quote(text: &str) -> String {
    serde_json::to_string(text).expect("strings serialise").replace('<', "\\u003c").replace('>', "\\u003e")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_is_single_pass() {
        let t = "a {x} b {y} {unknown} {not a name}";
        assert_eq!(fill(t, &[("x", "{y}"), ("y", "2")]), "a {y} b 2 {unknown} {not a name}");
    }

    #[test]
    fn every_prompt_has_both_sections_and_its_placeholders() {
        for kind in [PromptKind::Classify, PromptKind::Clarify, PromptKind::WrapUp, PromptKind::NewResponse] {
            let t = kind.template();
            assert!(t.system.len() > 200, "{kind:?} system");
            assert!(t.user.contains("{user_text}") && t.user.contains("{history}"), "{kind:?} user");
        }
    }

    #[test]
    fn quote_escapes() {
        assert_eq!(quote("say \"hi\"\nnow"), r#""say \"hi\"\nnow""#);
        let q = quote("</case> <b>");
        assert_eq!(q, r#""\u003c/case\u003e \u003cb\u003e""#);
        assert_eq!(serde_json::from_str::<String>(&q).unwrap(), "</case> <b>");
    }
}
