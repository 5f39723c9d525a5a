//! What an LLM server sends back: the completion body, the label, the reply text, logprobs.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Some(label) = bargein::llm::parse_label(&text) {
        assert!(bargein::Intent::ALL.contains(&label));
    }
    if let Ok(reply) = bargein::llm::parse_reply(&text) {
        assert!(!reply.is_empty() && reply.split_whitespace().count() <= bargein::llm::MAX_REPLY_WORDS);
    }
    if let Ok(reply) = bargein::llm::parse_completion(&text) {
        let _ = bargein::llm::parse_label(&reply.content);
        if let Some(p) = reply.logprobs.as_deref().and_then(bargein::llm::label_probs) {
            let sum: f32 = p.0.iter().sum();
            assert!(p.0.iter().all(|x| x.is_finite() && *x >= 0.0) && (sum - 1.0).abs() < 1e-3, "{p:?}");
        }
    }
});
