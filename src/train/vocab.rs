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
