//! The subcommands.

use super::{bad, ClassifierKind, Command, Failure, LlmArgs, RuleArgs};
use anyhow::anyhow;
use bargein::classify::{Classifier, RulesClassifier};
use bargein::data::read_cases;
use bargein::detect::DetectConfig;
use bargein::eval::evaluate;
use bargein::pipeline::{Decider, Query};
use bargein::policy::PolicyConfig;
use bargein::session::{Script, TimelineEntry};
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
            audio,
            classifier,
            model,
            rules,
            llm,
            json,
        } => {
            let (decider, _) = decider(classifier, &model, &rules, &llm)?;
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
            let acoustic = match &audio {
                Some(path) => acoustic_of(path)?,
                None => None,
            };
            let speech_found = audio.as_ref().map(|_| acoustic.is_some());
            let q = Query {
                context,
                said_words,
                remaining_s: remaining,
                acoustic,
                ..Query::new(robot_text, elapsed, user_text)
            };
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
                    "audio_speech_found": speech_found,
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
        Command::Eval { data, noise, noise_seed, audio, classifier, model, rules, llm, json, predictions } => {
            let (decider, cascade) = decider(classifier, &model, &rules, &llm)?;
            let mut cases = read_cases(&data).map_err(bad)?;
            if !(0.0..=1.0).contains(&noise) {
                return Err(bad(anyhow!("--noise must be a word error rate in [0, 1], got {noise}")));
            }
            bargein::eval::add_asr_noise(&mut cases, noise, noise_seed);
            for m in &audio {
                if !m.is_file() {
                    return Err(bad(anyhow!("--audio {}: missing file", m.display())));
                }
            }
            let summaries =
                if audio.is_empty() { None } else { Some(bargein::train::load_audio(&audio).map_err(bad)?) };
            let report = bargein::eval::evaluate_with_audio(&decider, &cases, summaries.as_ref())
                .map_err(|e| bad(anyhow!("{}: {e}", data.display())))?;
            if let Some(path) = &predictions {
                let mut out = String::new();
                for p in &report.predictions {
                    out.push_str(&serde_json::to_string(p).map_err(super::internal)?);
                    out.push('\n');
                }
                bargein::data::atomic_write(path, out.as_bytes())
                    .map_err(|e| bad(anyhow!("--predictions {}: {e}", path.display())))?;
            }
            let cascade = cascade.map(|c| {
                let (decisions, asked) = c.stats.get();
                let answered = report.classified_by.get("llm").copied().unwrap_or(0);
                json!({
                    "threshold": c.threshold,
                    "llm": c.llm_configured,
                    "decisions": decisions,
                    "asked_llm": asked,
                    "fallback_rate": if decisions == 0 { 0.0 } else { asked as f64 / decisions as f64 },
                    "llm_answered_in_time": answered,
                })
            });
            if json {
                let mut v = serde_json::to_value(&report).map_err(super::internal)?;
                if let Some(c) = &cascade {
                    v["cascade"] = c.clone();
                }
                println!("{v}");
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
                println!("intent given by: {:?}", report.classified_by);
                if let Some(c) = &cascade {
                    println!(
                        "cascade: threshold {}, LLM {}, asked the LLM for {} of {} ({:.1}%), {} answered in time",
                        c["threshold"],
                        if c["llm"].as_bool() == Some(true) { "configured" } else { "not configured" },
                        c["asked_llm"],
                        c["decisions"],
                        c["fallback_rate"].as_f64().unwrap_or(0.0) * 100.0,
                        c["llm_answered_in_time"]
                    );
                }
            }
            Ok(())
        }
        Command::Train { config, out, plots_only: true, .. } => {
            let cfg = bargein::train::TrainConfig::load(&config).map_err(bad)?;
            let plots = bargein::train::replot(&cfg, &out).map_err(bad)?;
            report_plots(&plots);
            Ok(())
        }
        Command::Train { config, out, wide_only: true, .. } => train_wide_only(&config, &out),
        Command::Train { config, out, .. } => train(&config, &out),
        Command::Label { data, out, concurrency, deadline_ms, cache, json } => {
            label(&data, &out, concurrency, deadline_ms, cache, json)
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
        Command::Bench {
            audio,
            data,
            tokenizer,
            iterations,
            classifier: kind,
            model,
            reference,
            reference_iterations,
            json,
        } => {
            // single thread, as the targets are stated; the pool reads this when it starts
            if std::env::var_os("RAYON_NUM_THREADS").is_none() {
                std::env::set_var("RAYON_NUM_THREADS", "1");
            }
            let wav = std::fs::read(&audio).map_err(|e| bad(anyhow!("{}: {e}", audio.display())))?;
            let cases = read_cases(&data).map_err(bad)?;
            let queries: Vec<Query> = cases.iter().map(Query::from_case).collect();
            let tok = bargein::features::lexical::load_tokenizer(&tokenizer).map_err(bad)?;
            let encoder = bargein::features::lexical::LexicalEncoder::new(tok, Default::default()).map_err(bad)?;
            let d = Decider::new(classifier(kind, &model)?);
            let mut r = bargein::eval::bench::run(&d, &encoder, &queries, &wav, iterations)
                .map_err(|e| bad(anyhow!("{}: {e}", audio.display())))?;
            let missing: Vec<String> = ["config.json", "model.safetensors", "tokenizer.json"]
                .iter()
                .map(|f| reference.join(f))
                .filter(|p| !p.is_file())
                .map(|p| p.display().to_string())
                .collect();
            if missing.is_empty() {
                let rc = bargein::train::reference::ReferenceClassifier::load(&reference).map_err(bad)?;
                let name = format!(
                    "{} ({})",
                    reference.display(),
                    if rc.fine_tuned { "fine-tuned" } else { "pretrained, untrained head: timing only" }
                );
                let rd = Decider::new(Box::new(rc));
                let ms = bargein::eval::bench::time_decisions(&rd, &queries, reference_iterations)
                    .map_err(|e| super::internal(anyhow!("reference: {e}")))?;
                r = r.with_reference(name, ms);
            } else {
                eprintln!(
                    "bargein: note: no MiniLM-L6 reference timed ({} missing; training/fetch_minilm.sh fetches it): \
                     reference_ms and speedup_vs_reference left out",
                    missing.join(", ")
                );
            }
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
                if let (Some(name), Some(ms), Some(x)) = (&r.reference, &r.reference_ms, r.speedup_vs_reference) {
                    println!("reference       p50 {:.4} ms  p99 {:.4} ms  ({name})", ms.p50, ms.p99);
                    println!("speed-up        {x:.1}x (reference p50 / student text p50)");
                }
            }
            Ok(())
        }
        Command::Export { model, format, out } => super::extra::export(&model, &format, &out),
        Command::Serve { listen, classifier: kind, model, llm } => {
            let (c, _) = classifier_with_llm(kind, &model, &llm)?;
            super::extra::serve(&listen, c, &model)
        }
        Command::Simulate { file, json, events, classifier: kind, model, llm } => {
            let script = Script::load(&file).map_err(bad)?;
            let (classifier, _) = classifier_with_llm(kind, &model, &llm)?;
            let timeline = bargein::session::simulate_with_llm(&script, classifier, llm_client()?).map_err(bad)?;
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

/// The acoustic summary of the speech in a WAV (any rate), or `None` when the VAD finds none.
fn acoustic_of(path: &std::path::Path) -> Result<Option<bargein::features::summary::AcousticSummary>, Failure> {
    let audio = bargein::features::audio::read_wav(path).map_err(bad)?;
    let s16 = bargein::features::audio::resample_to_16k(&audio.samples, audio.rate)
        .map_err(|e| bad(anyhow!("{}: {e}", path.display())))?;
    Ok(bargein::pipeline::audio_input(&s16, &Default::default(), None).map(|a| a.summary))
}

/// What the CLI knows of a cascade it built, for reports.
pub struct CascadeInfo {
    pub threshold: f32,
    pub llm_configured: bool,
    pub stats: std::sync::Arc<bargein::classify::CascadeStats>,
}

fn decider(
    kind: ClassifierKind,
    model: &std::path::Path,
    rules: &RuleArgs,
    llm: &LlmArgs,
) -> Result<(Decider, Option<CascadeInfo>), Failure> {
    for (name, v) in [("--finish-up", rules.finish_up), ("--min-elapsed", rules.min_elapsed)] {
        if !v.is_finite() || v < 0.0 {
            return Err(bad(anyhow!("{name} must be a finite number >= 0, got {v}")));
        }
    }
    if !rules.words_per_s.is_finite() || rules.words_per_s <= 0.0 {
        return Err(bad(anyhow!("--words-per-s must be a positive number, got {}", rules.words_per_s)));
    }
    let (classifier, cascade) = classifier_with_llm(kind, model, llm)?;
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
    Ok((d, cascade))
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

/// The classifier a command asked for.
pub fn classifier(kind: ClassifierKind, model: &std::path::Path) -> Result<Box<dyn Classifier>, Failure> {
    let llm = LlmArgs { fallback_below: None, llm_deadline_ms: 800 };
    Ok(classifier_with_llm(kind, model, &llm)?.0)
}

/// The LLM client from the environment; `None` when BARGEIN_LLM_URL is unset.
fn llm_client() -> Result<Option<std::sync::Arc<bargein::llm::LlmClient>>, Failure> {
    Ok(bargein::llm::LlmClient::from_env().map_err(bad)?.map(std::sync::Arc::new))
}

pub fn classifier_with_llm(
    kind: ClassifierKind,
    model: &std::path::Path,
    llm: &LlmArgs,
) -> Result<(Box<dyn Classifier>, Option<CascadeInfo>), Failure> {
    use bargein::classify::{Cascade, StudentClassifier};
    if let Some(p) = llm.fallback_below {
        if !(0.0..=1.0).contains(&p) {
            return Err(bad(anyhow!("--fallback-below must be in [0, 1], got {p}")));
        }
    }
    if llm.llm_deadline_ms == 0 {
        return Err(bad(anyhow!("--llm-deadline-ms must be at least 1")));
    }
    let deadline = std::time::Duration::from_millis(llm.llm_deadline_ms);
    Ok(match kind {
        ClassifierKind::Rules => (Box::new(RulesClassifier), None),
        ClassifierKind::Student => (Box::new(StudentClassifier::open(&model.to_string_lossy()).map_err(bad)?), None),
        ClassifierKind::Llm => {
            let client = llm_client()?.ok_or_else(|| {
                bad(anyhow!("--classifier llm needs an LLM: set BARGEIN_LLM_URL and BARGEIN_LLM_MODEL"))
            })?;
            (Box::new(bargein::llm::LlmClassifier::new(client, deadline)), None)
        }
        ClassifierKind::Cascade => {
            let student = StudentClassifier::open(&model.to_string_lossy()).map_err(bad)?;
            let threshold = llm.fallback_below.unwrap_or(student.config.fallback_below) as f32;
            let client = llm_client()?;
            let mut c = Cascade::new(Box::new(student), client, threshold);
            c.deadline = deadline;
            let info = CascadeInfo { threshold, llm_configured: c.llm.is_some(), stats: c.stats.clone() };
            (Box::new(c), Some(info))
        }
    })
}

pub fn label(
    data: &std::path::Path,
    out: &std::path::Path,
    concurrency: usize,
    deadline_ms: u64,
    cache: Option<std::path::PathBuf>,
    json: bool,
) -> Result<(), Failure> {
    use bargein::llm::label::{label_cases, write_labelled, LabelOptions};
    use indicatif::{ProgressBar, ProgressStyle};
    let client =
        llm_client()?.ok_or_else(|| bad(anyhow!("label needs an LLM: set BARGEIN_LLM_URL and BARGEIN_LLM_MODEL")))?;
    if concurrency == 0 || deadline_ms == 0 {
        return Err(bad(anyhow!("--concurrency and --deadline-ms must be at least 1")));
    }
    let cases = read_cases(data).map_err(bad)?;
    let mut opts = LabelOptions::for_output(out);
    opts.concurrency = concurrency;
    opts.deadline = std::time::Duration::from_millis(deadline_ms);
    if let Some(c) = cache {
        opts.cache = c;
    }
    let bar = ProgressBar::new(cases.len() as u64);
    bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} labelled {msg} ({eta})").expect("template"));
    let (labelled, summary) = label_cases(&cases, &client, &opts, &|p| {
        bar.set_position(p.done as u64);
        if p.failed > 0 {
            bar.set_message(format!("{} failed", p.failed));
        }
    })
    .map_err(super::internal)?;
    bar.finish_and_clear();
    // OUT only when every case is labelled: a partial labelling stays in the cache
    if summary.failed == 0 {
        write_labelled(out, &labelled).map_err(super::internal)?;
    }
    if json {
        println!("{}", serde_json::to_string(&summary).map_err(super::internal)?);
    } else {
        println!(
            "{}: {} cases, {} labelled now, {} from the cache ({}), {} failed",
            out.display(),
            summary.cases,
            summary.labelled_now,
            summary.from_cache,
            opts.cache.display(),
            summary.failed
        );
        let mut counts: Vec<_> = summary.counts.iter().collect();
        counts.sort();
        for (label, n) in counts {
            println!("  {label:<27} {n}");
        }
        for (why, n) in &summary.failures {
            println!("  failed ({why}): {n}");
        }
        println!(
            "latency p50 {:.0} ms, p99 {:.0} ms, max {:.0} ms; tokens: {} prompt, {} completion; {} with logprobs",
            summary.latency_ms[0],
            summary.latency_ms[1],
            summary.latency_ms[2],
            summary.prompt_tokens,
            summary.completion_tokens,
            summary.with_logprobs
        );
    }
    if summary.failed > 0 {
        return Err(super::internal(anyhow!(
            "{} of {} cases not labelled (see the failures above), so {} was not written; run again to retry them, finished labels are kept in {}",
            summary.failed,
            summary.cases,
            out.display(),
            opts.cache.display()
        )));
    }
    Ok(())
}

pub fn train(config: &std::path::Path, out: &std::path::Path) -> Result<(), Failure> {
    use bargein::train::{train, Progress, TrainConfig};
    if bargein::train::reference::config_kind(config).map_err(bad)? == "minilm-reference" {
        return train_reference(config, out);
    }
    use indicatif::{ProgressBar, ProgressStyle};
    let cfg = TrainConfig::load(config).map_err(bad)?;
    let bar = ProgressBar::new(1);
    bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} steps {msg}").expect("template"));
    let mut last_dev = String::new();
    let report = train(&cfg, out, |p| match p {
        Progress::Step { step, total, loss } => {
            if bar.is_hidden() && step % 50 == 0 {
                eprintln!("step {step}/{total} loss {loss:.4}");
            }
            bar.set_length(total as u64);
            bar.set_position(step as u64);
            bar.set_message(format!("loss {loss:.3}{last_dev}"));
        }
        Progress::Epoch(e) => {
            last_dev = format!("  dev macro-F1 {:.4} (epoch {})", e.dev_macro_f1, e.epoch);
            let line = format!(
                "epoch {:>2}: train loss {:.4}, dev macro-F1 {:.4}, accuracy {:.4} ({:.1} s)",
                e.epoch, e.train_loss, e.dev_macro_f1, e.dev_accuracy, e.seconds
            );
            if bar.is_hidden() {
                eprintln!("{line}");
            } else {
                bar.println(line);
            }
        }
    })
    .map_err(train_failure)?;
    bar.finish_and_clear();
    finish_training(&cfg, out, report)
}

fn train_failure(e: bargein::train::TrainError) -> Failure {
    match e {
        bargein::train::TrainError::Config { .. } | bargein::train::TrainError::Data(_) => bad(e),
        other => super::internal(other),
    }
}

/// `bargein train --wide-only`: the linear companion of a trained student, then the report.
fn train_wide_only(config: &std::path::Path, out: &std::path::Path) -> Result<(), Failure> {
    let cfg = bargein::train::TrainConfig::load(config).map_err(bad)?;
    let metrics_path = out.join("metrics.json");
    let text = std::fs::read_to_string(&metrics_path).map_err(|e| bad(anyhow!("{}: {e}", metrics_path.display())))?;
    let metrics: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(anyhow!("{}: {e}", metrics_path.display())))?;
    let report: bargein::train::TrainReport = serde_json::from_value(metrics["training"].clone())
        .map_err(|e| bad(anyhow!("{}: field `training`: {e}", metrics_path.display())))?;
    let mut cfg = cfg;
    cfg.wide = true;
    finish_training(&cfg, out, report)
}

/// After the transformer: the linear companion when the recipe has one, the plots, the
/// evaluations on the report sets, the model card and metrics.json.
fn finish_training(
    cfg: &bargein::train::TrainConfig,
    out: &std::path::Path,
    mut report: bargein::train::TrainReport,
) -> Result<(), Failure> {
    if cfg.wide {
        bargein::train::wide::attach(cfg, out, &mut report).map_err(train_failure)?;
        let w = report.wide.as_ref().expect("attach reports");
        println!(
            "linear companion: {} features, dev macro-F1 alone {:.4}, transformer {:.4}, joined {:.4} (weight {:.2}, {:.1} s)",
            w.features, w.dev_macro_f1_wide, w.dev_macro_f1_transformer, w.dev_macro_f1_combined, w.weight, w.seconds
        );
        bargein::train::write_report_plots(out, &report).map_err(super::internal)?;
    }
    report_plots(&bargein::train::plots::Plots {
        files: [bargein::train::plots::LEARNING_CURVES, bargein::train::plots::CONFUSION]
            .iter()
            .map(|f| out.join(f))
            .collect(),
        font: bargein::train::plots::font_path(),
    });
    // evaluate the saved model on the report sets
    let student = bargein::classify::StudentClassifier::load(out).map_err(super::internal)?;
    let decider = Decider::new(Box::new(student));
    let audio = bargein::train::load_audio(&cfg.audio).map_err(super::internal)?;
    let evals = report_evals(&decider, &cfg.report, Some(&audio))?;
    let card = bargein::train::model_card(cfg, &report, &evals);
    bargein::data::atomic_write(out.join("README.md"), card.as_bytes()).map_err(super::internal)?;
    let metrics = serde_json::json!({ "training": report, "eval": evals });
    bargein::data::atomic_write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics).map_err(super::internal)?.as_bytes(),
    )
    .map_err(super::internal)?;
    println!(
        "trained {} in {:.0} s: best epoch {}, temperature {:.2}, dev ECE {:.4} -> {:.4}; wrote {}",
        report.name,
        report.seconds,
        report.best_epoch,
        report.temperature,
        report.dev_ece_before,
        report.dev_ece_after,
        out.display()
    );
    Ok(())
}

fn report_plots(plots: &bargein::train::plots::Plots) {
    let files: Vec<String> = plots.files.iter().map(|f| f.display().to_string()).collect();
    println!("plots: {}", files.join(", "));
    if plots.font.is_none() {
        eprintln!(
            "bargein: note: no TrueType font found (BARGEIN_FONT or e.g. {}): the plots have no text",
            bargein::train::plots::FONT_PATHS[0]
        );
    }
}

/// Evaluations of a trained model on the report sets, text only (and with audio where given), with
/// the in-domain and out-of-domain slices where the cases have a `domain` field.
fn report_evals(
    decider: &Decider,
    report: &[std::path::PathBuf],
    audio: Option<&std::collections::HashMap<String, bargein::features::summary::AcousticSummary>>,
) -> Result<serde_json::Map<String, serde_json::Value>, Failure> {
    let mut evals = serde_json::Map::new();
    for path in report {
        if !path.is_file() {
            eprintln!("bargein: note: {} not found, not reported", path.display());
            continue;
        }
        let cases = read_cases(path).map_err(bad)?;
        let text = evaluate(decider, &cases).map_err(|e| bad(anyhow!("{}: {e}", path.display())))?;
        let mut entry = serde_json::json!({ "text": text });
        if let Some(audio) = audio.filter(|a| cases.iter().any(|c| a.contains_key(&c.id))) {
            let with =
                bargein::eval::evaluate_with_audio(decider, &cases, Some(audio)).map_err(|e| bad(anyhow!("{e}")))?;
            entry["text_audio"] = serde_json::to_value(with).map_err(super::internal)?;
        }
        let domain = |c: &bargein::data::Case| c.extra.get("domain").and_then(|d| d.as_str()).map(str::to_string);
        let mut domains: Vec<String> = cases.iter().filter_map(domain).collect();
        domains.sort();
        domains.dedup();
        if domains.len() > 1 {
            let mut by = serde_json::Map::new();
            for d in &domains {
                let slice: Vec<_> = cases.iter().filter(|c| domain(c).as_deref() == Some(d)).cloned().collect();
                let r = evaluate(decider, &slice).map_err(|e| bad(anyhow!("{}: {e}", path.display())))?;
                by.insert(d.clone(), serde_json::json!({ "n": r.n, "macro_f1": r.macro_f1, "accuracy": r.accuracy }));
            }
            entry["text_by_domain"] = serde_json::Value::Object(by);
        }
        println!("{}: macro-F1 {:.4} text only", path.display(), text.macro_f1);
        evals.insert(path.display().to_string(), entry);
    }
    Ok(evals)
}

/// `bargein train` with a `kind = "minilm-reference"` config: fine-tunes the MiniLM reference.
fn train_reference(config: &std::path::Path, out: &std::path::Path) -> Result<(), Failure> {
    use bargein::train::reference::{train_reference, ReferenceClassifier, ReferenceTrainConfig};
    let cfg = ReferenceTrainConfig::load(config).map_err(bad)?;
    let report = train_reference(&cfg, out, |line| eprintln!("{line}")).map_err(|e| match e {
        bargein::train::TrainError::Config { .. } | bargein::train::TrainError::Data(_) => bad(e),
        other => super::internal(other),
    })?;
    let reference = ReferenceClassifier::load(out).map_err(super::internal)?;
    let decider = Decider::new(Box::new(reference));
    let evals = report_evals(&decider, &cfg.report, None)?;
    let metrics = serde_json::json!({ "training": report, "config": cfg, "eval": evals });
    bargein::data::atomic_write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics).map_err(super::internal)?.as_bytes(),
    )
    .map_err(super::internal)?;
    println!(
        "fine-tuned {} in {:.0} s ({} steps{}), temperature {:.2}, dev ECE {:.4} -> {:.4}; wrote {}",
        report.name,
        report.seconds,
        report.steps,
        if report.stopped_by_time { ", stopped by max_seconds" } else { "" },
        report.temperature,
        report.dev_ece_before,
        report.dev_ece_after,
        out.display()
    );
    Ok(())
}
