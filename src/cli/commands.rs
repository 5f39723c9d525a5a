//! The subcommands.

use super::{bad, ClassifierKind, Command, Failure, RuleArgs};
use anyhow::anyhow;
use bargein::classify::{Classifier, RulesClassifier};
use bargein::data::read_cases;
use bargein::detect::DetectConfig;
use bargein::eval::evaluate;
use bargein::pipeline::{Decider, Query};
use bargein::policy::PolicyConfig;
use bargein::session::{simulate, Script, TimelineEntry};
use serde_json::json;

pub fn dispatch(cmd: Command) -> Result<(), Failure> {
    match cmd {
        Command::Classify {
            robot_text,
            elapsed,
            user_text,
            said_words,
            remaining,
            context,
            classifier,
            rules,
            json,
        } => {
            let decider = decider(classifier, &rules)?;
            if !elapsed.is_finite() || elapsed < 0.0 {
                return Err(bad(anyhow!("--elapsed must be a finite number >= 0, got {elapsed}")));
            }
            if let Some(r) = remaining {
                if !r.is_finite() || r < 0.0 {
                    return Err(bad(anyhow!("--remaining must be a finite number >= 0, got {r}")));
                }
            }
            let total = bargein::features::text::robot_words(&robot_text).len();
            if total == 0 {
                return Err(bad(anyhow!("--robot-text has no words")));
            }
            if let Some(n) = said_words {
                if n > total {
                    return Err(bad(anyhow!("--said-words {n} is more than the {total} words of --robot-text")));
                }
            }
            let q = Query { context, said_words, remaining_s: remaining, ..Query::new(robot_text, elapsed, user_text) };
            let d = decider.decide_with_intent(&q).map_err(super::internal)?;
            let probs = d.probs.expect("decide_with_intent gives probabilities");
            let (intent, confidence) = probs.top();
            if json {
                let out = json!({
                    "intent": intent.as_str(),
                    "confidence": confidence,
                    "probs": probs.to_map(),
                    "strategy": d.strategy.as_str(),
                    "decided_by": String::from(d.decided_by.clone()),
                    "detection": d.detection,
                    "said_words": d.said_words,
                    "remaining_s": d.remaining_s,
                    "user_words": d.user_words,
                });
                println!("{out}");
            } else {
                println!("intent:     {intent} ({confidence:.2})");
                println!("strategy:   {}", d.strategy);
                println!("decided by: {}", String::from(d.decided_by));
                println!("timing:     {} words said, {:.2} s left", d.said_words, d.remaining_s);
            }
            Ok(())
        }
        Command::Eval { data, classifier, rules, json } => {
            let decider = decider(classifier, &rules)?;
            let cases = read_cases(&data).map_err(bad)?;
            let report = evaluate(&decider, &cases).map_err(|e| bad(anyhow!("{}: {e}", data.display())))?;
            if json {
                println!("{}", serde_json::to_string(&report).map_err(super::internal)?);
            } else {
                println!("{}: {} cases, classifier {}", data.display(), report.n, report.classifier);
                println!("accuracy {:.4}  macro-F1 {:.4}", report.accuracy, report.macro_f1);
                for (label, c) in &report.per_class {
                    println!("  {label:<27} P {:.3}  R {:.3}  F1 {:.3}  n {}", c.precision, c.recall, c.f1, c.support);
                }
                let ps = &report.policy_success;
                println!(
                    "successful handling: model {:.4}, ignore {:.4}, always yield {:.4}",
                    ps["model"], ps["ignore"], ps["always_yield"]
                );
                println!(
                    "stop detection: precision {:.4}, recall {:.4}",
                    report.stop_detection.precision, report.stop_detection.recall
                );
                println!("latency per case: p50 {:.4} ms, p99 {:.4} ms", report.latency_ms.p50, report.latency_ms.p99);
                for (s, sc) in &report.per_setting {
                    println!("  setting {s:<26} n {:<5} acc {:.3}  macro-F1 {:.3}", sc.n, sc.accuracy, sc.macro_f1);
                }
            }
            Ok(())
        }
        Command::Render { data, out, seed, limit, threads, negatives, negative_seconds, negative_snr } => {
            render(&data, &out, seed, limit, threads, negatives, negative_seconds, negative_snr)
        }
        Command::EvalVad { data, negatives, vad, json } => {
            let cfg: bargein::detect::vad::VadConfig = match vad {
                Some(j) => serde_json::from_str(&j).map_err(|e| bad(anyhow!("--vad: {e}")))?,
                None => bargein::detect::vad::VadConfig::default(),
            };
            let mut clips = manifest_clips(&data, true)?;
            if let Some(n) = &negatives {
                clips.extend(manifest_clips(n, false)?);
            }
            let report = bargein::eval::vad::evaluate_vad(&clips, &cfg).map_err(bad)?;
            if json {
                println!("{}", serde_json::to_string(&report).map_err(super::internal)?);
            } else {
                println!(
                    "{} clips: {} onsets found, {} missed, {} early false onsets",
                    report.clips, report.detected, report.missed, report.early_false_onsets
                );
                let e = &report.onset_error_ms;
                println!(
                    "onset error: median {:.1} ms, p90 {:.1} ms (median signed {:+.1} ms)",
                    e.median_abs, e.p90_abs, e.median_signed
                );
                println!(
                    "negatives: {} clips, {:.1} min, {:.2} false onsets per minute",
                    report.negative_clips, report.negative_minutes, report.false_onsets_per_minute
                );
            }
            Ok(())
        }
        Command::Bench { audio, data, tokenizer, iterations, json } => {
            let wav = std::fs::read(&audio).map_err(|e| bad(anyhow!("{}: {e}", audio.display())))?;
            let cases = read_cases(&data).map_err(bad)?;
            let queries: Vec<Query> = cases.iter().map(Query::from_case).collect();
            let tok = bargein::features::lexical::load_tokenizer(&tokenizer).map_err(bad)?;
            let encoder = bargein::features::lexical::LexicalEncoder::new(tok, Default::default()).map_err(bad)?;
            let d = Decider::new(Box::new(RulesClassifier));
            let r = bargein::eval::bench::run(&d, &encoder, &queries, &wav, iterations)
                .map_err(|e| bad(anyhow!("{}: {e}", audio.display())))?;
            if json {
                println!("{}", serde_json::to_string(&r).map_err(super::internal)?);
            } else {
                println!(
                    "classifier {}, {} iterations, clip {:.2} s at {} Hz, single thread",
                    r.classifier, r.iterations, r.clip_seconds, r.clip_rate
                );
                println!("text decision   p50 {:.4} ms  p99 {:.4} ms", r.text_decision_ms.p50, r.text_decision_ms.p99);
                println!(
                    "audio decision  p50 {:.4} ms  p99 {:.4} ms",
                    r.audio_decision_ms.p50, r.audio_decision_ms.p99
                );
                println!("all features    p50 {:.4} ms  p99 {:.4} ms", r.features_ms.p50, r.features_ms.p99);
                for (k, v) in &r.stages_ms {
                    println!("  {k:<30} p50 {:.4} ms  p99 {:.4} ms", v.p50, v.p99);
                }
                println!("throughput      {:.0} text decisions/s", r.throughput_per_s);
            }
            Ok(())
        }
        Command::Simulate { file, json, events } => {
            let script = Script::load(&file).map_err(bad)?;
            let classifier: Box<dyn Classifier> = Box::new(RulesClassifier);
            let timeline = simulate(&script, classifier).map_err(bad)?;
            if !script.title.is_empty() && !json {
                println!("# {}", script.title);
            }
            for entry in &timeline {
                let is_event = matches!(entry, TimelineEntry::Event { .. });
                if is_event && !events {
                    continue;
                }
                if json {
                    println!("{}", serde_json::to_string(entry).map_err(super::internal)?);
                } else {
                    println!("{entry}");
                }
            }
            Ok(())
        }
    }
}

fn decider(kind: ClassifierKind, rules: &RuleArgs) -> Result<Decider, Failure> {
    for (name, v) in [("--finish-up", rules.finish_up), ("--min-elapsed", rules.min_elapsed)] {
        if !v.is_finite() || v < 0.0 {
            return Err(bad(anyhow!("{name} must be a finite number >= 0, got {v}")));
        }
    }
    if !rules.words_per_s.is_finite() || rules.words_per_s <= 0.0 {
        return Err(bad(anyhow!("--words-per-s must be a positive number, got {}", rules.words_per_s)));
    }
    let classifier: Box<dyn Classifier> = match kind {
        ClassifierKind::Rules => Box::new(RulesClassifier),
    };
    let mut detect =
        DetectConfig { finish_up_s: rules.finish_up, min_elapsed_s: rules.min_elapsed, ..DetectConfig::default() };
    if !rules.robot_names.is_empty() {
        detect.robot_names = rules.robot_names.clone();
        detect.asr_spellings.clear();
    }
    detect.asr_spellings.extend(rules.wakewords.iter().cloned());
    let policy =
        PolicyConfig { backchannel_max_words: rules.backchannel_max_words, wrap_up_before_s: rules.wrap_up_before };
    let mut d = Decider::with_config(classifier, detect, policy);
    d.words_per_s = rules.words_per_s;
    Ok(d)
}

/// Clips listed in a render manifest; paths are relative to the manifest.
fn manifest_clips(path: &std::path::Path, positive: bool) -> Result<Vec<bargein::eval::vad::Clip>, Failure> {
    let text = std::fs::read_to_string(path).map_err(|e| bad(anyhow!("{}: {e}", path.display())))?;
    let dir = path.parent().unwrap_or(std::path::Path::new("."));
    let mut clips = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line)
            .map_err(|e| bad(anyhow!("{}:{}: not valid JSON: {e}", path.display(), i + 1)))?;
        let audio =
            v["audio"].as_str().ok_or_else(|| bad(anyhow!("{}:{}: field `audio`: missing", path.display(), i + 1)))?;
        let r = if positive { &v["render"] } else { &v };
        let onset = r["onset_s"].as_f64();
        if positive && onset.is_none() {
            return Err(bad(anyhow!("{}:{}: field `render.onset_s`: missing", path.display(), i + 1)));
        }
        clips.push(bargein::eval::vad::Clip { wav: dir.join(audio), onset_s: onset, end_s: r["end_s"].as_f64() });
    }
    Ok(clips)
}

#[allow(clippy::too_many_arguments)]
fn render(
    data: &std::path::Path,
    out: &std::path::Path,
    seed: u64,
    limit: Option<usize>,
    threads: usize,
    negatives: usize,
    negative_seconds: f64,
    negative_snr: f32,
) -> Result<(), Failure> {
    use bargein::render::{render_all, render_negative, RenderConfig};
    let mut cases = read_cases(data).map_err(bad)?;
    if let Some(n) = limit {
        cases.truncate(n);
    }
    if !(negative_seconds.is_finite() && negative_seconds > 0.0 && negative_seconds <= 600.0) {
        return Err(bad(anyhow!("--negative-seconds must be in (0, 600]")));
    }
    std::fs::create_dir_all(out).map_err(|e| bad(anyhow!("{}: {e}", out.display())))?;
    let cfg = RenderConfig { seed, ..RenderConfig::default() };
    let started = std::time::Instant::now();
    let results = render_all(&cases, &cfg, out, threads);
    let mut lines = Vec::with_capacity(cases.len());
    let mut failed = 0;
    for (case, r) in cases.iter().zip(results) {
        match r {
            Ok(rendered) => {
                let mut c = case.clone();
                c.audio = Some(rendered.audio.clone());
                c.extra.insert("render".into(), serde_json::to_value(&rendered).map_err(super::internal)?);
                lines.push(c);
            }
            Err(bargein::render::RenderError::NoEspeak(e)) => return Err(super::internal(anyhow!("espeak-ng: {e}"))),
            Err(e) => {
                failed += 1;
                eprintln!("bargein: warning: {e}");
            }
        }
    }
    bargein::data::write_cases(bargein::render::manifest_path(out), &lines).map_err(super::internal)?;
    let mut neg = Vec::new();
    for k in 0..negatives {
        let text: String =
            cases.iter().skip(k * 7).take(6).map(|c| c.robot_text.as_str()).collect::<Vec<_>>().join(" ");
        let robot = if text.is_empty() { "I think we should look at the next item on the list." } else { &text };
        for (kind, r) in [("robot", Some(robot)), ("noise", None)] {
            let id = format!("neg-{kind}-{k:03}");
            let rendered = render_negative(&id, r, negative_seconds, negative_snr, &cfg, out)
                .map_err(|e| super::internal(anyhow!(e)))?;
            let mut v = serde_json::to_value(&rendered).map_err(super::internal)?;
            v["kind"] = serde_json::json!(kind);
            neg.push(serde_json::to_string(&v).map_err(super::internal)?);
        }
    }
    if negatives > 0 {
        let mut bytes = neg.join("\n").into_bytes();
        bytes.push(b'\n');
        bargein::data::atomic_write(out.join("negatives.jsonl"), &bytes).map_err(super::internal)?;
    }
    eprintln!(
        "rendered {} cases ({} failed) and {} negative clips into {} in {:.1} s",
        lines.len(),
        failed,
        neg.len(),
        out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
