//! The student's vocabulary: the pretrained MiniLM WordPiece vocabulary pruned to the pieces the
//! training corpus uses, plus every single ASCII character piece (so any English word still splits
//! into known pieces) and the special tokens. Ids are renumbered in the original order; the tokenizer's
//! normaliser and pre-tokeniser stay as they were.

use crate::features::text::normalize;
use serde_json::Value;
use std::collections::BTreeSet;
use std::str::FromStr;
use tokenizers::Tokenizer;

/// The pruned `tokenizer.json` text and the original id of every kept token (new id order).
pub fn prune(base_json: &str, texts: &[String]) -> Result<(String, Vec<u32>), String> {
    let base = Tokenizer::from_str(base_json).map_err(|e| e.to_string())?;
    let mut used: BTreeSet<u32> = BTreeSet::new();
    for t in texts {
        let enc = base.encode(normalize(t), false).map_err(|e| e.to_string())?;
        used.extend(enc.get_ids());
    }
    let mut json: Value = serde_json::from_str(base_json).map_err(|e| e.to_string())?;
    let vocab = json["model"]["vocab"].as_object().ok_or("tokenizer.json has no model.vocab")?.clone();
    let mut entries: Vec<(String, u32)> =
        vocab.iter().map(|(k, v)| (k.clone(), v.as_u64().unwrap_or(0) as u32)).collect();
    entries.sort_by_key(|(_, id)| *id);
    let keep = |tok: &str, id: u32| {
        used.contains(&id)
            || tok.starts_with('[')
                && tok.ends_with(']')
                && matches!(tok, "[PAD]" | "[UNK]" | "[CLS]" | "[SEP]" | "[MASK]")
            || (tok.len() == 1 && tok.is_ascii())
            || (tok.starts_with("##") && tok.len() == 3 && tok.is_ascii())
    };
    let kept: Vec<(String, u32)> = entries.into_iter().filter(|(t, id)| keep(t, *id)).collect();
    let mut new_vocab = serde_json::Map::new();
    for (i, (t, _)) in kept.iter().enumerate() {
        new_vocab.insert(t.clone(), Value::from(i as u64));
    }
    json["model"]["vocab"] = Value::Object(new_vocab.clone());
    json["padding"] = Value::Null;
    json["truncation"] = Value::Null;
    // special-token ids in the post-processor and added tokens follow the new numbering
    if let Some(added) = json["added_tokens"].as_array_mut() {
        for a in added.iter_mut() {
            if let Some(c) = a["content"].as_str().and_then(|c| new_vocab.get(c)).cloned() {
                a["id"] = c;
            }
        }
    }
    if let Some(pp) = json.get_mut("post_processor") {
        if let Some(st) = pp.get_mut("special_tokens").and_then(|s| s.as_object_mut()) {
            for (name, v) in st.iter_mut() {
                if let Some(id) = new_vocab.get(name).cloned() {
                    v["ids"] = Value::Array(vec![id]);
                }
            }
        }
    }
    let text = serde_json::to_string(&json).map_err(|e| e.to_string())?;
    Tokenizer::from_str(&text).map_err(|e| format!("pruned tokenizer does not load: {e}"))?;
    Ok((text, kept.into_iter().map(|(_, id)| id).collect()))
}

/// A WordPiece vocabulary of at most `size` pieces trained on `texts` (the tokenizers trainer),
/// with the base tokenizer's normaliser and pre-tokeniser, the special tokens first and every
/// printable ASCII character (alone and as a `##` continuation) added: the `tokenizer.json` text.
/// The result can exceed `size` by those character pieces.
pub fn train_wordpiece(base_json: &str, texts: &[String], size: usize) -> Result<String, String> {
    use tokenizers::models::wordpiece::{WordPiece, WordPieceTrainer};
    use tokenizers::models::{ModelWrapper, TrainerWrapper};
    use tokenizers::AddedToken;
    let mut tok = Tokenizer::from_str(base_json).map_err(|e| e.to_string())?;
    tok.with_padding(None);
    tok.with_truncation(None).map_err(|e| e.to_string())?;
    tok.with_model(ModelWrapper::WordPiece(WordPiece::default()));
    let specials = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"];
    let alphabet: std::collections::HashSet<char> = (' '..='~').filter(|c| !c.is_ascii_uppercase()).collect();
    let mut trainer: TrainerWrapper = WordPieceTrainer::builder()
        .vocab_size(size)
        .min_frequency(1)
        .show_progress(false)
        .special_tokens(specials.iter().map(|s| AddedToken::from(*s, true)).collect())
        .initial_alphabet(alphabet.clone())
        .build()
        .into();
    let normalized: Vec<String> = texts.iter().map(|t| normalize(t)).collect();
    tok.train(&mut trainer, normalized.iter()).map_err(|e| format!("WordPiece training: {e}"))?;
    let mut json: Value =
        serde_json::from_str(&tok.to_string(false).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
    let mut vocab = json["model"]["vocab"].as_object().ok_or("trained tokenizer has no model.vocab")?.clone();
    // every ASCII character, alone and as a continuation piece, so any word splits into known pieces
    let mut chars: Vec<char> = alphabet.into_iter().filter(|c| !c.is_whitespace()).collect();
    chars.sort();
    for c in chars {
        for piece in [c.to_string(), format!("##{c}")] {
            if !vocab.contains_key(&piece) {
                let id = vocab.len() as u64;
                vocab.insert(piece, Value::from(id));
            }
        }
    }
    json["model"]["vocab"] = Value::Object(vocab.clone());
    // the post-processor's special-token ids follow the trained numbering
    if let Some(st) = json.get_mut("post_processor").and_then(|pp| pp.get_mut("special_tokens")) {
        if let Some(st) = st.as_object_mut() {
            for (name, v) in st.iter_mut() {
                if let Some(id) = vocab.get(name).cloned() {
                    v["ids"] = Value::Array(vec![id]);
                }
            }
        }
    }
    let text = serde_json::to_string(&json).map_err(|e| e.to_string())?;
    Tokenizer::from_str(&text).map_err(|e| format!("trained tokenizer does not load: {e}"))?;
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> String {
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/models/minilm-l6-tokenizer/tokenizer.json"))
            .unwrap()
    }

    #[test]
    fn trained_vocabulary_covers_its_corpus_and_any_ascii() {
        let texts: Vec<String> = [
            "Could you say that again, please?",
            "Wait, which platform does the train leave from?",
            "Yeah, that sounds right to me.",
            "Stop, I need to ask something about the platform.",
        ]
        .iter()
        .cycle()
        .take(40)
        .map(|s| s.to_string())
        .collect();
        let json = train_wordpiece(&base(), &texts, 300).unwrap();
        let tok = Tokenizer::from_str(&json).unwrap();
        let n = tok.get_vocab_size(true);
        assert!(n > 100 && n <= 300 + 2 * 95, "{n} pieces");
        assert_eq!(tok.token_to_id("[PAD]"), Some(0));
        for s in ["[UNK]", "[CLS]", "[SEP]", "[MASK]"] {
            assert!(tok.token_to_id(s).is_some(), "{s}");
        }
        // corpus words are whole pieces; unseen words split into known pieces, never [UNK]
        let unk = tok.token_to_id("[UNK]").unwrap();
        let e = tok.encode("platform", false).unwrap();
        assert_eq!(e.get_ids().len(), 1, "{:?}", e.get_tokens());
        let e = tok.encode("zyxwvut qj 42", false).unwrap();
        assert!(!e.get_ids().contains(&unk), "{:?}", e.get_tokens());
    }
}
