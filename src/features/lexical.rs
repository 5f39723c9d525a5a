//! Lexical input: the tokenizer (tokenizers crate) and the token sequence of one interruption.
//!
//! The model reads `[CLS] user words [SEP] tail of what the robot said [SEP] head of what it had
//! yet to say [SEP]`, every piece normalised the same way in training and at run time (ASR
//! style: lower case, punctuation dropped, fillers kept as words; see
//! [`crate::features::text::normalize`]; with [`LexicalConfig::question_mark`] a `?` in the
//! user's transcript is kept as one token ending the user's words). The user's words come first
//! and are kept whole up to `max_user` tokens; the rest of the budget goes to the robot's said
//! tail and unsaid head in the ratio `said_share`. Type ids mark the three parts (0 user, 1 said, 2 unsaid).

use super::text::normalize;
use hf_hub::{Repo, RepoType};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tokenizers::Tokenizer;

/// Where a tokenizer could not be loaded from.
#[derive(Debug, thiserror::Error)]
pub enum LexicalError {
    #[error("{path}: missing file")]
    Missing { path: PathBuf },
    #[error("{path}: not a usable tokenizer: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("{repo}: {file} is not in the hub cache and HF_HUB_OFFLINE is set")]
    NotCached { repo: String, file: String },
    #[error("{repo}: could not fetch {file} from the hub: {reason}")]
    Hub { repo: String, file: String, reason: String },
    #[error("tokenizer has no {0} token")]
    NoSpecial(String),
    #[error("tokenizing failed: {0}")]
    Encode(String),
}

/// Finds `file` for a model given as a local directory, else as a hub repo id
/// (`org/name` or `org/name@revision`): first the local directory, then the hf-hub cache
/// (`HF_HUB_CACHE`, else `HF_HOME/hub`, default `~/.cache/huggingface/hub`), then — unless `HF_HUB_OFFLINE=1` — the hub.
pub fn resolve_file(model: &str, file: &str) -> Result<PathBuf, LexicalError> {
    let local = Path::new(model);
    if local.is_dir() {
        let p = local.join(file);
        return if p.is_file() { Ok(p) } else { Err(LexicalError::Missing { path: p }) };
    }
    let looks_like_repo = model
        .split('@')
        .next()
        .is_some_and(|id| id.split('/').count() == 2 && !id.starts_with('.') && !id.starts_with('/'));
    if !looks_like_repo {
        return Err(LexicalError::Missing { path: local.join(file) });
    }
    let (id, revision) = match model.split_once('@') {
        Some((id, rev)) => (id.to_string(), rev.to_string()),
        None => (model.to_string(), "main".to_string()),
    };
    let repo = Repo::with_revision(id.clone(), RepoType::Model, revision);
    let cache = hub_cache();
    if let Some(p) = cache.repo(repo.clone()).get(file) {
        return Ok(p);
    }
    // a full commit hash as the revision names a snapshot folder directly (no ref file)
    if repo.revision().len() == 40 && repo.revision().chars().all(|c| c.is_ascii_hexdigit()) {
        let p = cache.path().join(repo.folder_name()).join("snapshots").join(repo.revision()).join(file);
        if p.is_file() {
            return Ok(p);
        }
    }
    let offline =
        std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| !v.is_empty() && v != "0" && !v.eq_ignore_ascii_case("false"));
    if offline {
        return Err(LexicalError::NotCached { repo: model.to_string(), file: file.to_string() });
    }
    let mut builder = hf_hub::api::sync::ApiBuilder::from_cache(cache);
    if let Some(endpoint) = std::env::var("HF_ENDPOINT").ok().filter(|v| !v.is_empty()) {
        builder = builder.with_endpoint(endpoint);
    }
    let api = builder.with_progress(false).build().map_err(|e| LexicalError::Hub {
        repo: model.to_string(),
        file: file.to_string(),
        reason: e.to_string(),
    })?;
    api.repo(repo).get(file).map_err(|e| LexicalError::Hub {
        repo: model.to_string(),
        file: file.to_string(),
        reason: e.to_string(),
    })
}

/// The hf-hub cache: `HF_HUB_CACHE` when set (as the Python `huggingface_hub` reads it), else
/// `HF_HOME/hub`, else `~/.cache/huggingface/hub`.
pub fn hub_cache() -> hf_hub::Cache {
    match std::env::var_os("HF_HUB_CACHE").filter(|v| !v.is_empty()) {
        Some(dir) => hf_hub::Cache::new(PathBuf::from(dir)),
        None => hf_hub::Cache::from_env(),
    }
}

/// Loads `tokenizer.json` of a model (directory or hub id, as [`resolve_file`]) with padding
/// and truncation turned off.
pub fn load_tokenizer(model: &str) -> Result<Tokenizer, LexicalError> {
    let path = resolve_file(model, "tokenizer.json")?;
    load_tokenizer_file(&path)
}

/// Loads a `tokenizer.json` file with padding and truncation turned off.
pub fn load_tokenizer_file(path: &Path) -> Result<Tokenizer, LexicalError> {
    if !path.is_file() {
        return Err(LexicalError::Missing { path: path.to_path_buf() });
    }
    let mut tok = Tokenizer::from_file(path)
        .map_err(|e| LexicalError::Invalid { path: path.to_path_buf(), reason: e.to_string() })?;
    tok.with_padding(None);
    tok.with_truncation(None).map_err(|e| LexicalError::Invalid { path: path.to_path_buf(), reason: e.to_string() })?;
    Ok(tok)
}

/// Token budget of the lexical input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LexicalConfig {
    /// Total tokens, special tokens included.
    pub max_len: usize,
    /// Most tokens of the user's words.
    pub max_user: usize,
    /// Share of the robot's budget for the said tail (the rest is the unsaid head).
    pub said_share: f32,
    /// Keep the user's question mark: when the transcript has a `?`, one `?` token ends the
    /// user's words. Recognisers that punctuate (Whisper, most cloud ASR) give it from the
    /// speech's intonation, and it separates a clarification ("the blue one?") from an
    /// assistance ("the blue one") that have the same words. Off in models from before it
    /// existed, so their inputs stay what they were trained on.
    pub question_mark: bool,
}

impl Default for LexicalConfig {
    fn default() -> Self {
        LexicalConfig { max_len: 64, max_user: 24, said_share: 0.6, question_mark: false }
    }
}

/// The token sequence of one interruption.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Encoded {
    pub ids: Vec<u32>,
    pub type_ids: Vec<u32>,
    /// Tokens of the user's words (not counting special tokens) before any cut.
    pub user_tokens: usize,
}

/// Encodes interruptions with a tokenizer and a budget.
pub struct LexicalEncoder {
    pub tokenizer: Tokenizer,
    pub config: LexicalConfig,
    cls: u32,
    sep: u32,
    pub pad: u32,
    /// The `?` piece when [`LexicalConfig::question_mark`] is on.
    question: Option<u32>,
}

fn special(tok: &Tokenizer, names: &[&str]) -> Result<u32, LexicalError> {
    names.iter().find_map(|n| tok.token_to_id(n)).ok_or_else(|| LexicalError::NoSpecial(names[0].to_string()))
}

impl LexicalEncoder {
    pub fn new(tokenizer: Tokenizer, config: LexicalConfig) -> Result<LexicalEncoder, LexicalError> {
        let cls = special(&tokenizer, &["[CLS]", "<s>"])?;
        let sep = special(&tokenizer, &["[SEP]", "</s>"])?;
        let pad = special(&tokenizer, &["[PAD]", "<pad>"])?;
        let question = if config.question_mark { Some(special(&tokenizer, &["?"])?) } else { None };
        Ok(LexicalEncoder { tokenizer, config, cls, sep, pad, question })
    }

    fn piece(&self, text: &str) -> Result<Vec<u32>, LexicalError> {
        let norm = normalize(text);
        if norm.is_empty() {
            return Ok(Vec::new());
        }
        let enc = self.tokenizer.encode(norm, false).map_err(|e| LexicalError::Encode(e.to_string()))?;
        Ok(enc.get_ids().to_vec())
    }

    /// The sequence for the user's words and the robot's said and unsaid words.
    pub fn encode(&self, user: &str, said: &str, unsaid: &str) -> Result<Encoded, LexicalError> {
        let c = &self.config;
        let mut user_ids = self.piece(user)?;
        let user_tokens = user_ids.len();
        let max_user = c.max_user.min(c.max_len.saturating_sub(4));
        match self.question.filter(|_| user.contains('?')) {
            Some(q) if max_user > 0 => {
                user_ids.truncate(max_user - 1);
                user_ids.push(q);
            }
            _ => user_ids.truncate(max_user),
        }
        let robot_budget = c.max_len.saturating_sub(4 + user_ids.len());
        let said_ids = self.piece(said)?;
        let unsaid_ids = self.piece(unsaid)?;
        // split the robot's budget; give any share one side cannot use to the other
        let mut n_said = ((robot_budget as f32) * c.said_share).round() as usize;
        let mut n_unsaid = robot_budget - n_said.min(robot_budget);
        if said_ids.len() < n_said {
            n_unsaid += n_said - said_ids.len();
            n_said = said_ids.len();
        }
        if unsaid_ids.len() < n_unsaid {
            n_said = (n_said + n_unsaid - unsaid_ids.len()).min(said_ids.len());
            n_unsaid = unsaid_ids.len();
        }
        let said_tail = &said_ids[said_ids.len() - n_said..];
        let unsaid_head = &unsaid_ids[..n_unsaid];
        let mut ids = Vec::with_capacity(c.max_len);
        let mut type_ids = Vec::with_capacity(c.max_len);
        let push = |slice: &[u32], t: u32, ids: &mut Vec<u32>, type_ids: &mut Vec<u32>| {
            ids.extend_from_slice(slice);
            type_ids.extend(std::iter::repeat_n(t, slice.len()));
        };
        push(&[self.cls], 0, &mut ids, &mut type_ids);
        push(&user_ids, 0, &mut ids, &mut type_ids);
        push(&[self.sep], 0, &mut ids, &mut type_ids);
        push(said_tail, 1, &mut ids, &mut type_ids);
        push(&[self.sep], 1, &mut ids, &mut type_ids);
        push(unsaid_head, 2, &mut ids, &mut type_ids);
        push(&[self.sep], 2, &mut ids, &mut type_ids);
        debug_assert!(ids.len() <= c.max_len);
        Ok(Encoded { ids, type_ids, user_tokens })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encoder(max_len: usize) -> LexicalEncoder {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/minilm-l6-tokenizer");
        let tok = load_tokenizer(path.to_str().unwrap()).unwrap();
        LexicalEncoder::new(tok, LexicalConfig { max_len, ..LexicalConfig::default() }).unwrap()
    }

    #[test]
    fn layout_and_normalisation() {
        let e = encoder(64);
        let a = e.encode("Twelve?", "It gives twelve square metres", "of shade.").unwrap();
        let b = e.encode("twelve", "it gives twelve square metres", "of shade").unwrap();
        assert_eq!(a, b, "case and punctuation do not matter");
        let words: Vec<String> = a.ids.iter().map(|i| e.tokenizer.id_to_token(*i).unwrap()).collect();
        assert_eq!(words.join(" "), "[CLS] twelve [SEP] it gives twelve square metres [SEP] of shade [SEP]");
        assert_eq!(a.type_ids, [0, 0, 0, 1, 1, 1, 1, 1, 1, 2, 2, 2]);
    }

    #[test]
    fn question_mark_ends_the_user_words_when_asked_for() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/minilm-l6-tokenizer");
        let tok = load_tokenizer(path.to_str().unwrap()).unwrap();
        let cfg = LexicalConfig { max_len: 64, max_user: 3, question_mark: true, ..LexicalConfig::default() };
        let e = LexicalEncoder::new(tok, cfg).unwrap();
        let words =
            |x: &Encoded| x.ids.iter().map(|i| e.tokenizer.id_to_token(*i).unwrap()).collect::<Vec<_>>().join(" ");
        let q = e.encode("The blue one?", "pick a", "colour").unwrap();
        // the mark survives the user budget (3 tokens): the last word gives way to it
        assert_eq!(words(&q), "[CLS] the blue ? [SEP] pick a [SEP] colour [SEP]");
        let plain = e.encode("the blue one", "pick a", "colour").unwrap();
        assert_eq!(words(&plain), "[CLS] the blue one [SEP] pick a [SEP] colour [SEP]");
        assert_eq!(q.type_ids[..5], [0, 0, 0, 0, 0]);
        assert_eq!(q.user_tokens, 3);
        // a mark anywhere counts once, at the end
        let mid = e.encode("what? the blue", "pick a", "colour").unwrap();
        assert_eq!(words(&mid), "[CLS] what the ? [SEP] pick a [SEP] colour [SEP]");
        // off (every model from before the option): punctuation is dropped as before
        let off = encoder(64);
        assert_eq!(off.encode("The blue one?", "", "").unwrap(), off.encode("the blue one", "", "").unwrap());
    }

    #[test]
    fn budget_keeps_user_words_and_the_nearest_robot_words() {
        let e = encoder(16);
        let said = "one two three four five six seven eight nine ten";
        let unsaid = "eleven twelve thirteen fourteen fifteen";
        let x = e.encode("wait what", said, unsaid).unwrap();
        assert_eq!(x.ids.len(), 16);
        let words: Vec<String> = x.ids.iter().map(|i| e.tokenizer.id_to_token(*i).unwrap()).collect();
        // 16 - 4 specials - 2 user = 10 robot tokens: 6 said (tail), 4 unsaid (head)
        assert_eq!(
            words.join(" "),
            "[CLS] wait what [SEP] five six seven eight nine ten [SEP] eleven twelve thirteen fourteen [SEP]"
        );
        let long_user = "word ".repeat(10_000);
        let y = e.encode(&long_user, said, unsaid).unwrap();
        assert_eq!(y.ids.len(), 16);
        assert_eq!(y.user_tokens, 10_000);
        let empty = e.encode("", "", "").unwrap();
        assert_eq!(empty.ids.len(), 4);
    }

    #[test]
    fn missing_files_are_named() {
        let err = load_tokenizer("/no/such/dir").unwrap_err().to_string();
        assert!(err.contains("/no/such/dir/tokenizer.json"), "{err}");
        let dir = std::env::temp_dir().join(format!("bargein-lex-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let err = load_tokenizer(dir.to_str().unwrap()).unwrap_err().to_string();
        assert!(err.contains("tokenizer.json: missing file"), "{err}");
        std::fs::write(dir.join("tokenizer.json"), "{not json").unwrap();
        let err = load_tokenizer(dir.to_str().unwrap()).unwrap_err().to_string();
        assert!(err.contains("not a usable tokenizer"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
