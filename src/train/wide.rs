//! Training the student's linear companion ([`crate::classify::student::wide`]) and joining it
//! to a trained transformer.
//!
//! The linear model is a multinomial logistic regression over the named features of
//! [`crate::features::wide`], fitted by full-batch gradient descent (deterministic: no sampling)
//! on the training cases, plus the same kinds of copies the transformer trains on: one seeded
//! copy with synthetic ASR noise at `asr_noise` WER, and the cases with a `?` without it (with
//! `question_dropout`). Features seen in fewer than `wide_min_count` examples are left out.
//!
//! The weight of its logits beside the transformer's and the temperature of the sum are then
//! fitted together on dev, by the negative log-likelihood of the text-only and text+audio dev
//! inputs (the transformer's own temperature was fitted the same way).

use super::{case_input_with, confusion_of, ece, load_audio_of, nll, TrainConfig, TrainError, TrainReport};
use crate::classify::student::wide::{WideConfig, WideFile, WideModel, FORMAT};
use crate::classify::{Intent, StudentClassifier};
use crate::data::{read_cases, Case};
use crate::features::text::robot_words;
use crate::features::wide::{wide_features, RECIPE};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Step size of the gradient descent (on the mean loss).
const LR: f64 = 2.0;
/// Seed offset of the linear model's noisy copy (the transformer's copies use the run's seed).
const NOISE_SALT: u64 = 0x5769_6465;

/// What joining the linear model did, for `metrics.json` and the model card.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct WideReport {
    pub recipe: String,
    pub features: usize,
    /// Training examples: the cases and their noisy and unmarked copies.
    pub examples: usize,
    pub iterations: usize,
    /// Mean cross-entropy on the training examples before and after.
    pub train_loss_start: f64,
    pub train_loss_end: f64,
    /// The fitted weight of the linear logits, and the temperature of the sum.
    pub weight: f64,
    pub temperature: f64,
    /// The transformer's temperature before the linear model joined.
    pub transformer_temperature: f64,
    /// Dev macro-F1, text only: the linear model alone, the transformer alone, the two together.
    pub dev_macro_f1_wide: f64,
    pub dev_macro_f1_transformer: f64,
    pub dev_macro_f1_combined: f64,
    /// Dev NLL (text-only and text+audio inputs together) of the transformer at its temperature
    /// and of the sum at its.
    pub dev_nll_transformer: f64,
    pub dev_nll_combined: f64,
    pub seconds: f64,
}

/// The features of one case, as the decision path computes them.
pub fn case_features(case: &Case) -> Vec<String> {
    let words = robot_words(&case.robot_text);
    let q = crate::pipeline::Query::from_case(case);
    let input = q.input(&words, case.said(), case.remaining());
    wide_features(input.user_text, input.said, input.unsaid, input.remaining_s)
}

/// The training examples of the linear model: the cases, a noisy copy, the unmarked copies.
fn examples(cfg: &TrainConfig, cases: &[Case]) -> Vec<(Vec<String>, Intent)> {
    let mut all: Vec<Case> = cases.to_vec();
    if cfg.asr_noise > 0.0 {
        let mut noisy = cases.to_vec();
        crate::eval::add_asr_noise(&mut noisy, cfg.asr_noise, cfg.seed ^ NOISE_SALT);
        all.extend(noisy);
    }
    if cfg.question_dropout > 0.0 && cfg.lexical.question_mark {
        all.extend(cases.iter().filter(|c| c.user_text.contains('?')).map(|c| {
            let mut c = c.clone();
            c.user_text = c.user_text.replace('?', " ");
            c
        }));
    }
    all.iter().filter_map(|c| c.label.map(|l| (case_features(c), l))).collect()
}

fn softmax(z: &[f64; 4]) -> [f64; 4] {
    let m = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e = z.map(|v| (v - m).exp());
    let s: f64 = e.iter().sum();
    e.map(|v| v / s)
}

/// Fits the linear model on `cases` (labelled) as `cfg` says.
pub fn fit(cfg: &TrainConfig, cases: &[Case]) -> Result<(WideModel, f64, f64, usize), TrainError> {
    let ex = examples(cfg, cases);
    if ex.is_empty() {
        return Err(TrainError::Other("the linear model has no labelled training case".into()));
    }
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for (f, _) in &ex {
        for s in f {
            *counts.entry(s.as_str()).or_default() += 1;
        }
    }
    let features: Vec<String> =
        counts.iter().filter(|(_, &n)| n >= cfg.wide_min_count.max(1)).map(|(s, _)| s.to_string()).collect();
    let index: HashMap<&str, usize> = features.iter().enumerate().map(|(i, s)| (s.as_str(), i)).collect();
    let rows: Vec<Vec<usize>> =
        ex.iter().map(|(f, _)| f.iter().filter_map(|s| index.get(s.as_str()).copied()).collect()).collect();
    let n = ex.len() as f64;
    let mut w = vec![[0f64; 4]; features.len()];
    let mut b = [0f64; 4];
    let loss = |w: &[[f64; 4]], b: &[f64; 4], grads: Option<(&mut Vec<[f64; 4]>, &mut [f64; 4])>| -> f64 {
        let mut total = 0.0;
        let mut grads = grads;
        for (r, (_, y)) in rows.iter().zip(&ex) {
            let mut z = *b;
            for &i in r {
                for k in 0..4 {
                    z[k] += w[i][k];
                }
            }
            let p = softmax(&z);
            total -= p[y.index()].max(1e-300).ln();
            if let Some((gw, gb)) = grads.as_mut() {
                let mut g = p;
                g[y.index()] -= 1.0;
                for k in 0..4 {
                    gb[k] += g[k] / n;
                }
                for &i in r {
                    for k in 0..4 {
                        gw[i][k] += g[k] / n;
                    }
                }
            }
        }
        total / n
    };
    let start = loss(&w, &b, None);
    let mut gw = vec![[0f64; 4]; features.len()];
    for _ in 0..cfg.wide_iterations {
        gw.iter_mut().for_each(|g| *g = [0.0; 4]);
        let mut gb = [0f64; 4];
        loss(&w, &b, Some((&mut gw, &mut gb)));
        for (wi, gi) in w.iter_mut().zip(&gw) {
            for k in 0..4 {
                wi[k] -= LR * (gi[k] + cfg.wide_l2 * wi[k]);
            }
        }
        for k in 0..4 {
            b[k] -= LR * gb[k];
        }
    }
    let end = loss(&w, &b, None);
    let file = WideFile {
        format: FORMAT.into(),
        recipe: RECIPE.into(),
        labels: Intent::ALL.iter().map(|i| i.as_str().to_string()).collect(),
        bias: b.map(|v| v as f32),
        weights: w.iter().map(|r| r.map(|v| v as f32)).collect(),
        features,
    };
    Ok((WideModel::new(file).map_err(TrainError::Other)?, start, end, ex.len()))
}

fn macro_f1(logits: &[[f32; 4]], labels: &[Intent]) -> f64 {
    let mut t = crate::eval::Tally::default();
    for (l, y) in logits.iter().zip(labels) {
        t.add(*y, crate::classify::Probs(*l).top().0);
    }
    t.macro_f1()
}

fn add(a: &[[f32; 4]], b: &[[f32; 4]], weight: f64) -> Vec<[f32; 4]> {
    a.iter().zip(b).map(|(x, y)| std::array::from_fn(|k| x[k] + weight as f32 * y[k])).collect()
}

/// The temperature (0.5-5, steps of 0.05; 1 unless another is better) of least NLL.
fn best_temperature(logits: &[[f32; 4]], labels: &[Intent]) -> (f64, f64) {
    let (mut best_t, mut best) = (1.0, nll(logits, labels, 1.0));
    let mut t = 0.5;
    while t <= 5.0 + 1e-9 {
        let v = nll(logits, labels, t);
        if v < best {
            best = v;
            best_t = t;
        }
        t += 0.05;
    }
    (best_t, best)
}

/// Trains the linear model for the student in `dir` (its training and dev cases and audio as
/// `cfg` names them), fits its weight and the temperature on dev, and rewrites `wide.json`,
/// `wide.safetensors` and `config.json` there; a linear model the directory had already is
/// replaced. `report` (the
/// transformer's training report) then describes the joined model: its temperature,
/// calibration, dev sample probabilities and confusions, and `wide`.
pub fn attach(cfg: &TrainConfig, dir: &Path, report: &mut TrainReport) -> Result<(), TrainError> {
    let started = std::time::Instant::now();
    let student = StudentClassifier::load_transformer(dir).map_err(|e| TrainError::Other(e.to_string()))?;
    let train_cases = read_cases(&cfg.train)?;
    let dev_cases = read_cases(&cfg.dev)?;
    let labels: Vec<Intent> = dev_cases
        .iter()
        .map(|c| c.label.ok_or_else(|| TrainError::Other(format!("case {} has no label", c.id))))
        .collect::<Result<_, _>>()?;
    let (model, start, end, n_examples) = fit(cfg, &train_cases)?;
    // the transformer's logits on dev, text only and with audio (text only where a case has none)
    let dev_ids: std::collections::HashSet<&str> = dev_cases.iter().map(|c| c.id.as_str()).collect();
    let audio = load_audio_of(&cfg.audio, |id| dev_ids.contains(id))?;
    let mut text = Vec::with_capacity(dev_cases.len());
    let mut with_audio = Vec::with_capacity(dev_cases.len());
    for c in &dev_cases {
        let t = case_input_with(&student.encoder, c, None, &student.config.inputs)?;
        with_audio.push(match audio.get(&c.id) {
            Some(a) => case_input_with(&student.encoder, c, Some(a), &student.config.inputs)?,
            None => t.clone(),
        });
        text.push(t);
    }
    let transformer = |inputs: &[crate::classify::student::ModelInput]| -> Vec<[f32; 4]> {
        inputs.iter().map(|mi| student.fast.logits(mi)).collect()
    };
    let (s_text, s_audio) = (transformer(&text), transformer(&with_audio));
    let wide: Vec<[f32; 4]> = dev_cases.iter().map(|c| model.logits(&model.rows(&case_features(c)))).collect();
    let s_all: Vec<[f32; 4]> = s_text.iter().chain(&s_audio).copied().collect();
    let w_all: Vec<[f32; 4]> = wide.iter().chain(&wide).copied().collect();
    let all_labels: Vec<Intent> = labels.iter().chain(&labels).copied().collect();
    // weight 0-3 in steps of 0.05, each with its best temperature
    let (mut weight, mut temperature, mut best) = (0.0, 1.0, f64::INFINITY);
    for step in 0..=60 {
        let w = step as f64 * 0.05;
        let (t, v) = best_temperature(&add(&s_all, &w_all, w), &all_labels);
        if v < best - 1e-12 {
            (weight, temperature, best) = (w, t, v);
        }
    }
    // as written into config.json
    let weight = (weight * 100.0).round() / 100.0;
    let temperature = (temperature * 100.0).round() / 100.0;
    let joined_all = add(&s_all, &w_all, weight);
    let joined_text = add(&s_text, &wide, weight);
    let joined_audio = add(&s_audio, &wide, weight);
    // the transformer's own temperature, fitted the same way (the directory's config.json has the
    // joined model's when a linear model was there before)
    let (transformer_temperature, transformer_nll) = best_temperature(&s_all, &all_labels);
    let transformer_temperature = (transformer_temperature * 100.0).round() / 100.0;
    let wide_report = WideReport {
        recipe: RECIPE.into(),
        features: model.file.features.len(),
        examples: n_examples,
        iterations: cfg.wide_iterations,
        train_loss_start: start,
        train_loss_end: end,
        weight,
        temperature,
        transformer_temperature,
        dev_macro_f1_wide: macro_f1(&wide, &labels),
        dev_macro_f1_transformer: macro_f1(&s_text, &labels),
        dev_macro_f1_combined: macro_f1(&joined_text, &labels),
        dev_nll_transformer: transformer_nll,
        dev_nll_combined: nll(&joined_all, &all_labels, temperature),
        seconds: 0.0,
    };
    let mut config = student.config.clone();
    config.temperature = temperature;
    config.wide = Some(WideConfig { recipe: RECIPE.into(), weight, features: model.file.features.len() });
    model.save(dir)?;
    crate::data::atomic_write(
        dir.join("config.json"),
        serde_json::to_string_pretty(&config).expect("config serialises").as_bytes(),
    )?;
    let has_audio = dev_cases.iter().any(|c| audio.contains_key(&c.id));
    report.dev_confusion_text = confusion_of(&joined_text, &labels);
    report.dev_confusion_audio = has_audio.then(|| confusion_of(&joined_audio, &labels));
    report.temperature = temperature;
    report.dev_nll_before = nll(&joined_all, &all_labels, 1.0);
    report.dev_nll_after = wide_report.dev_nll_combined;
    report.dev_ece_before = ece(&joined_all, &all_labels, 1.0);
    report.dev_ece_after = ece(&joined_all, &all_labels, temperature);
    report.dev_sample_probs = joined_text
        .iter()
        .take(report.dev_sample_probs.len().max(8))
        .map(|l| crate::classify::student::softmax_t(*l, temperature))
        .collect();
    report.wide = Some(WideReport { seconds: started.elapsed().as_secs_f64(), ..wide_report });
    Ok(())
}
