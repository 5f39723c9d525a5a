//! Latency of one decision, per stage and end to end, single thread (`bargein bench`).

use super::{percentile, Percentiles};
use crate::detect::vad::VadConfig;
use crate::features::audio::{decode_wav, resample_to_16k};
use crate::features::lexical::LexicalEncoder;
use crate::features::text::robot_words;
use crate::pipeline::{audio_input, Decider, Query};
use serde::Serialize;
use std::collections::BTreeMap;
use std::hint::black_box;
use std::time::Instant;

/// The `bench --json` report.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub classifier: String,
    pub iterations: usize,
    pub clip_seconds: f64,
    pub clip_rate: u32,
    /// Tokenise + classify + policy, one query.
    pub text_decision_ms: Percentiles,
    /// Decode + resample + frames + VAD + summary + tokenise + classify + policy.
    pub audio_decision_ms: Percentiles,
    /// All acoustic and lexical features of the clip (decode to tokens), without the classifier.
    pub features_ms: Percentiles,
    pub stages_ms: BTreeMap<&'static str, Percentiles>,
    /// Text decisions per second, one after another on one thread.
    pub throughput_per_s: f64,
    /// The reference model timed (directory, fine-tuned or pretrained), when it was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference: Option<String>,
    /// One text decision of the MiniLM-L6 reference (tokenise + forward + policy), same run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference_ms: Option<Percentiles>,
    /// Reference p50 / student text-decision p50.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speedup_vs_reference: Option<f64>,
}

impl BenchReport {
    /// Adds the reference's timing (from [`time_decisions`]) and the speed-up.
    pub fn with_reference(mut self, name: String, ms: Percentiles) -> BenchReport {
        self.speedup_vs_reference = Some(ms.p50 / self.text_decision_ms.p50.max(1e-9));
        self.reference = Some(name);
        self.reference_ms = Some(ms);
        self
    }
}

/// Latency of `iterations` text decisions (tokenise + classify + policy) on `queries` (cycled),
/// after 3 warm-up decisions.
pub fn time_decisions(decider: &Decider, queries: &[Query], iterations: usize) -> Result<Percentiles, String> {
    if queries.is_empty() {
        return Err("no queries".into());
    }
    let mut v = Vec::with_capacity(iterations);
    for i in 0..iterations.max(1) + 3 {
        let (d, t) = time(|| decider.decide(&queries[i % queries.len()]));
        d.map_err(|e| e.to_string())?;
        if i >= 3 {
            v.push(t);
        }
    }
    Ok(stats(&v))
}

fn stats(v: &[f64]) -> Percentiles {
    Percentiles { p50: percentile(v, 50.0), p99: percentile(v, 99.0) }
}

fn time<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let out = f();
    (out, t.elapsed().as_secs_f64() * 1e3)
}

/// Runs the benchmark: `iterations` decisions on `queries` (cycled) with the clip `wav`.
pub fn run(
    decider: &Decider,
    encoder: &LexicalEncoder,
    queries: &[Query],
    wav: &[u8],
    iterations: usize,
) -> Result<BenchReport, String> {
    if queries.is_empty() {
        return Err("no queries".into());
    }
    let vad = VadConfig::default();
    let iterations = iterations.max(10);
    let mut st: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let (mut text, mut audio, mut feats) = (Vec::new(), Vec::new(), Vec::new());
    let clip = decode_wav(wav)?;
    for i in 0..iterations + 5 {
        let q = &queries[i % queries.len()];
        let words = robot_words(&q.robot_text);
        let said = q.said_words.unwrap_or(words.len() / 2).min(words.len());
        let (said_text, unsaid_text) = (words[..said].join(" "), words[said..].join(" "));
        // text only
        let (enc, t_tok) = time(|| encoder.encode(&q.user_text, &said_text, &unsaid_text));
        let (dec, t_cls) = time(|| decider.decide(q));
        black_box((enc.ok(), dec.ok()));
        // audio, stage by stage
        let (a, t_dec) = time(|| decode_wav(wav));
        let a = a?;
        let (x, t_res) = time(|| resample_to_16k(&a.samples, a.rate));
        let x = x.map_err(|e| e.to_string())?;
        let (fr, t_frames) = time(|| crate::features::acoustic::frames(&x));
        let (_, t_vad) = time(|| {
            let mut v = crate::detect::vad::Vad::new(vad.clone());
            fr.iter().filter_map(|f| v.push(f).1).count()
        });
        let (s, t_sum) = time(|| crate::features::summary::summarize(&fr, None));
        black_box(s);
        // end to end with audio
        let (_, t_audio) = time(|| {
            let a = decode_wav(wav).ok()?;
            let x = resample_to_16k(&a.samples, a.rate).ok()?;
            let ai = audio_input(&x, &vad, None);
            let e = encoder.encode(&q.user_text, &said_text, &unsaid_text).ok();
            let d = decider.decide(q).ok();
            black_box((ai, e, d));
            Some(())
        });
        if i < 5 {
            continue; // warm-up
        }
        st.entry("decode").or_default().push(t_dec);
        st.entry("resample").or_default().push(t_res);
        st.entry("frames (spectra, mel, pitch)").or_default().push(t_frames);
        st.entry("vad").or_default().push(t_vad);
        st.entry("summary").or_default().push(t_sum);
        st.entry("tokenise").or_default().push(t_tok);
        st.entry("classify + policy").or_default().push(t_cls);
        text.push(t_tok + t_cls);
        feats.push(t_dec + t_res + t_frames + t_vad + t_sum + t_tok);
        audio.push(t_audio);
    }
    // throughput: text decisions back to back
    let n = iterations * 4;
    let started = Instant::now();
    for i in 0..n {
        let q = &queries[i % queries.len()];
        let words = robot_words(&q.robot_text);
        let said = q.said_words.unwrap_or(words.len() / 2).min(words.len());
        black_box(encoder.encode(&q.user_text, &words[..said].join(" "), &words[said..].join(" ")).ok());
        black_box(decider.decide(q).ok());
    }
    let throughput = n as f64 / started.elapsed().as_secs_f64();
    Ok(BenchReport {
        classifier: decider.classifier.name().to_string(),
        iterations,
        clip_seconds: clip.duration_s(),
        clip_rate: clip.rate,
        text_decision_ms: stats(&text),
        audio_decision_ms: stats(&audio),
        features_ms: stats(&feats),
        stages_ms: st.iter().map(|(k, v)| (*k, stats(v))).collect(),
        throughput_per_s: throughput,
        reference: None,
        reference_ms: None,
        speedup_vs_reference: None,
    })
}
