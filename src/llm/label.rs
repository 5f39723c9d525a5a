//! `bargein label`: the LLM teacher labels a case file.
//!
//! Several requests are in flight at once. Every finished label is appended (one line, flushed
//! and synced) to a cache keyed by case id and prompt hash before it counts as done, so a run
//! that is killed resumes where it stopped without losing or repeating a label; a half-written
//! last line (from a kill mid-write) is cut off on the next start. The labelled file is written
//! atomically at the end.

use super::{ask_label, classify_request, LlmClient, LlmError};
use crate::classify::{Intent, Probs};
use crate::data::{Case, DataError};
use crate::features::text::robot_words;
use crate::features::timing::DEFAULT_WORDS_PER_S;
use crate::pipeline::Query;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

/// Why labelling could not run.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    #[error("label cache {path}: {reason}")]
    Cache { path: PathBuf, reason: String },
    #[error(transparent)]
    Data(#[from] DataError),
}

/// How to label.
#[derive(Debug, Clone)]
pub struct LabelOptions {
    /// Requests in flight at once.
    pub concurrency: usize,
    /// Deadline of each request, retries included.
    pub deadline: Duration,
    /// The append-only cache file.
    pub cache: PathBuf,
    /// Speaking rate for cases without `said_words`.
    pub words_per_s: f64,
}

impl LabelOptions {
    /// Defaults, with the cache beside `out` (`OUT.cache.jsonl`).
    pub fn for_output(out: &Path) -> LabelOptions {
        let mut cache = out.as_os_str().to_owned();
        cache.push(".cache.jsonl");
        LabelOptions {
            concurrency: 4,
            deadline: Duration::from_secs(30),
            cache: PathBuf::from(cache),
            words_per_s: DEFAULT_WORDS_PER_S,
        }
    }
}

/// One cached label.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheEntry {
    pub key: String,
    pub id: String,
    pub label: Intent,
    /// In `Intent::ALL` order.
    pub probs: [f32; 4],
    pub from_logprobs: bool,
    pub latency_ms: f64,
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    pub attempts: u32,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LabelSummary {
    pub cases: usize,
    /// Labelled in this run.
    pub labelled_now: usize,
    /// Found in the cache from an earlier run.
    pub from_cache: usize,
    pub failed: usize,
    /// Failure reason -> count.
    pub failures: HashMap<String, usize>,
    /// Label -> count over all labelled cases.
    pub counts: HashMap<String, usize>,
    pub with_logprobs: usize,
    /// Latency of this run's requests: p50, p99, max (ms).
    pub latency_ms: [f64; 3],
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
}

/// Progress of a run: labels done (cached, new or failed) out of all cases.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
    pub failed: usize,
}

/// Stable 64-bit FNV-1a hash, as 16 hex digits.
pub fn fnv64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    format!("{h:016x}")
}

/// The request for a case, and its cache key (case id, model and prompt hash).
fn request_for(case: &Case, model: &str, words_per_s: f64) -> (crate::respond::LlmRequest, String) {
    let mut q = Query::from_case(case);
    q.said_words = Some(case.said_words_at(words_per_s));
    let words = robot_words(&case.robot_text);
    let said = q.said_words.unwrap_or(0);
    let req = classify_request(&q.input(&words, said, case.remaining_s_at(words_per_s)));
    let hash = fnv64(
        serde_json::to_string(&(model, &req.messages.iter().map(|m| (m.role, &m.content)).collect::<Vec<_>>()))
            .expect("strings serialise")
            .as_bytes(),
    );
    let key = format!("{}:{hash}", case.id);
    (req, key)
}

/// Reads the cache, cutting off a half-written last line; returns the entries by key and the
/// file opened for appending.
pub fn open_cache(path: &Path) -> Result<(HashMap<String, CacheEntry>, File), LabelError> {
    let err = |reason: String| LabelError::Cache { path: path.to_path_buf(), reason };
    let mut file = OpenOptions::new()
        .read(true)
        .append(true)
        .create(true)
        .open(path)
        .map_err(|e| err(format!("cannot open: {e}")))?;
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes).map_err(|e| err(format!("cannot read: {e}")))?;
    let keep = bytes.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
    if keep < bytes.len() {
        file.set_len(keep as u64).map_err(|e| err(format!("cannot cut the unfinished last line: {e}")))?;
        file.seek(SeekFrom::End(0)).map_err(|e| err(e.to_string()))?;
    }
    let mut entries = HashMap::new();
    for (n, line) in bytes[..keep].split(|b| *b == b'\n').enumerate() {
        if line.iter().all(|b| b.is_ascii_whitespace()) {
            continue;
        }
        let e: CacheEntry =
            serde_json::from_slice(line).map_err(|e| err(format!("line {}: not a cache entry: {e}", n + 1)))?;
        entries.insert(e.key.clone(), e);
    }
    Ok((entries, file))
}

/// Labels `cases`; returns them with `label` and `soft_label` from the teacher (cases that
/// failed keep what they had) and the summary. `progress` is called after every case.
pub fn label_cases(
    cases: &[Case],
    client: &Arc<LlmClient>,
    opts: &LabelOptions,
    progress: &dyn Fn(Progress),
) -> Result<(Vec<Case>, LabelSummary), LabelError> {
    let model = client.config().model.clone();
    let (mut cache, mut file) = open_cache(&opts.cache)?;
    let requests: Vec<_> = cases.iter().map(|c| request_for(c, &model, opts.words_per_s)).collect();
    let mut summary = LabelSummary { cases: cases.len(), ..Default::default() };
    let todo: Vec<usize> = (0..cases.len()).filter(|&i| !cache.contains_key(&requests[i].1)).collect();
    summary.from_cache = cases.len() - todo.len();
    let total = cases.len();
    progress(Progress { done: summary.from_cache, total, failed: 0 });

    let next = Arc::new(AtomicUsize::new(0));
    let todo = Arc::new(todo);
    let requests = Arc::new(requests);
    let (tx, rx) = mpsc::channel::<(usize, Result<CacheEntry, LlmError>)>();
    let workers = opts.concurrency.clamp(1, 64).min(todo.len().max(1));
    let mut handles = Vec::new();
    for _ in 0..workers {
        let (next, todo, requests, tx, client) =
            (next.clone(), todo.clone(), requests.clone(), tx.clone(), client.clone());
        let deadline = opts.deadline;
        handles.push(std::thread::spawn(move || loop {
            let k = next.fetch_add(1, Ordering::SeqCst);
            let Some(&i) = todo.get(k) else { break };
            let (req, key) = &requests[i];
            let out = ask_label(&client, req, deadline).map(|l| CacheEntry {
                key: key.clone(),
                id: key.rsplit_once(':').map(|(id, _)| id.to_string()).unwrap_or_default(),
                label: l.intent,
                probs: l.probs.0,
                from_logprobs: l.from_logprobs,
                latency_ms: l.reply.latency.as_secs_f64() * 1e3,
                prompt_tokens: l.reply.usage.prompt_tokens,
                completion_tokens: l.reply.usage.completion_tokens,
                attempts: l.reply.attempts,
            });
            if tx.send((i, out)).is_err() {
                break;
            }
        }));
    }
    drop(tx);
    let mut latencies = Vec::new();
    let mut write_error = None;
    for (done, (_, result)) in (summary.from_cache + 1..).zip(rx) {
        match result {
            Ok(entry) => {
                let mut line = serde_json::to_vec(&entry).expect("entries serialise");
                line.push(b'\n');
                if let Err(e) = file.write_all(&line).and_then(|_| file.sync_data()) {
                    write_error = Some(e.to_string());
                    break;
                }
                latencies.push(entry.latency_ms);
                summary.prompt_tokens += entry.prompt_tokens;
                summary.completion_tokens += entry.completion_tokens;
                summary.labelled_now += 1;
                cache.insert(entry.key.clone(), entry);
            }
            Err(e) => {
                summary.failed += 1;
                *summary.failures.entry(failure_kind(&e)).or_default() += 1;
            }
        }
        progress(Progress { done, total, failed: summary.failed });
    }
    if let Some(reason) = write_error {
        next.store(usize::MAX / 2, Ordering::SeqCst);
        return Err(LabelError::Cache { path: opts.cache.clone(), reason: format!("cannot append: {reason}") });
    }
    for h in handles {
        let _ = h.join();
    }
    latencies.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        if latencies.is_empty() {
            0.0
        } else {
            latencies[((latencies.len() - 1) as f64 * q).round() as usize]
        }
    };
    summary.latency_ms = [pct(0.5), pct(0.99), latencies.last().copied().unwrap_or(0.0)];
    let mut out = cases.to_vec();
    for (case, (_, key)) in out.iter_mut().zip(requests.iter()) {
        if let Some(e) = cache.get(key) {
            case.label = Some(e.label);
            case.soft_label = Some(Probs(e.probs).0);
            case.extra.insert("teacher".into(), serde_json::json!({ "model": model, "key": e.key }));
            *summary.counts.entry(e.label.as_str().to_string()).or_default() += 1;
            summary.with_logprobs += e.from_logprobs as usize;
        }
    }
    Ok((out, summary))
}

fn failure_kind(e: &LlmError) -> String {
    match e {
        LlmError::Config(_) => "config",
        LlmError::Deadline { .. } => "deadline",
        LlmError::Status { .. } => "http-status",
        LlmError::Rejected { .. } => "rejected",
        LlmError::Transport(_) => "unreachable",
        LlmError::Protocol(_) => "protocol",
        LlmError::NoAnswer { .. } => "no-answer",
        LlmError::BadReply { .. } => "bad-reply",
    }
    .to_string()
}

/// Writes the labelled cases atomically.
pub fn write_labelled(out: &Path, cases: &[Case]) -> Result<(), LabelError> {
    crate::data::write_cases(out, cases)?;
    Ok(())
}
