//! The student model: a short training run learns, save -> load gives identical probabilities,
//! bad model directories give errors that name the file, and the shipped default scores as its
//! model card says.

use bargein::classify::StudentClassifier;
use bargein::data::{read_cases, write_cases};
use bargein::eval::evaluate;
use bargein::pipeline::{Decider, Query};
use bargein::train::{train, TrainConfig};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tiny_model(dir: &Path) -> bargein::train::TrainReport {
    tiny_data(dir);
    train(&tiny_config(dir), &dir.join("model"), |_| {}).unwrap()
}

/// `train.jsonl` and `dev.jsonl` of the tiny runs in `dir`.
fn tiny_data(dir: &Path) {
    let train_cases = read_cases(root().join("data/train.jsonl")).unwrap();
    let dev_cases = read_cases(root().join("data/dev.jsonl")).unwrap();
    // a spread of settings: every 10th case
    let tr: Vec<_> = train_cases.into_iter().step_by(10).collect();
    let dv: Vec<_> = dev_cases.into_iter().step_by(4).collect();
    std::fs::create_dir_all(dir).unwrap();
    write_cases(dir.join("train.jsonl"), &tr).unwrap();
    write_cases(dir.join("dev.jsonl"), &dv).unwrap();
}

fn tiny_config(dir: &Path) -> TrainConfig {
    TrainConfig {
        name: "tiny".into(),
        seed: 3,
        train: dir.join("train.jsonl"),
        dev: dir.join("dev.jsonl"),
        audio: vec![],
        tokenizer: root().join("models/minilm-l6-tokenizer"),
        prune_vocab: true,
        train_vocab: None,
        hidden: 32,
        layers: 1,
        heads: 2,
        ffn: 64,
        lexical: bargein::features::lexical::LexicalConfig {
            max_len: 32,
            max_user: 16,
            said_share: 0.6,
            question_mark: true,
        },
        epochs: 6,
        batch_size: 16,
        lr: 3e-3,
        warmup_frac: 0.05,
        weight_decay: 0.01,
        distill_weight: 0.5,
        class_weighting: true,
        patience: 6,
        audio_dropout: 0.5,
        report: vec![],
        fallback_below: 0.6,
        init_embeddings: None,
        dropout: 0.1,
        asr_noise: 0.1,
        asr_noise_copies: 2,
        ema: 0.99,
        question_dropout: 0.5,
        freeze_token_embeddings: false,
        learned_projection: false,
        head_projection: false,
        residual_weight_decay: None,
        lexical_head: true,
        sentence_teacher: None,
        sentence_distill: 0.0,
        inputs: bargein::classify::student::InputConfig { overlap: true, ..Default::default() },
        wide: false,
        wide_iterations: 300,
        wide_l2: 1e-4,
        wide_min_count: 2,
    }
}

/// A decider without wakewords: every case goes through the classifier.
fn classifier_only(student: StudentClassifier) -> Decider {
    let no_wakewords = bargein::detect::DetectConfig {
        robot_names: vec![],
        stop_words: vec![],
        asr_spellings: vec![],
        ..Default::default()
    };
    Decider::with_config(Box::new(student), no_wakewords, Default::default())
}

/// The decider's probabilities for `case`, asserted equal to `want` to 1e-6.
fn assert_probs(decider: &Decider, case: &bargein::data::Case, want: &[f32; 4]) -> [f32; 4] {
    let got = decider.decide_with_intent(&Query::from_case(case)).unwrap().probs.unwrap().0;
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{}: {got:?} vs {want:?}", case.id);
    }
    got
}

#[test]
fn short_training_learns_and_reloads_identically() {
    let dir = std::env::temp_dir().join(format!("bargein-student-{}", std::process::id()));
    let report = tiny_model(&dir);
    let first = &report.epochs[0];
    let last = report.epochs.last().unwrap();
    assert!(last.train_loss < first.train_loss * 0.9, "loss {} -> {}", first.train_loss, last.train_loss);
    let best = report.epochs.iter().map(|e| e.dev_accuracy).fold(0.0, f64::max);
    assert!(best > 0.4, "dev accuracy {best} (chance 0.25)");
    check_plots(&dir.join("model"), &report);
    // the lexical head was trained (it starts at zero) and is saved under its checkpoint key
    let saved = checkpoint(&dir.join("model"));
    let head = saved["lexical_head.weight"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(head.iter().any(|v| v.abs() > 1e-4), "lexical head never trained");
    // save -> load: the same probabilities as in memory (the reloaded model decides on the fast
    // path, training measured with the candle forward, so this also checks the two agree)
    let student = StudentClassifier::load(dir.join("model")).unwrap();
    let dev_cases = read_cases(dir.join("dev.jsonl")).unwrap();
    let decider = classifier_only(student);
    for (case, want) in dev_cases.iter().zip(&report.dev_sample_probs) {
        assert_probs(&decider, case, want);
    }
    // bad model directories
    let model = dir.join("model");
    let broken = dir.join("broken");
    let reset = || {
        let _ = std::fs::remove_dir_all(&broken);
        std::fs::create_dir_all(&broken).unwrap();
        for f in ["config.json", "model.safetensors", "tokenizer.json"] {
            std::fs::copy(model.join(f), broken.join(f)).unwrap();
        }
    };
    let err = |dir: &Path| StudentClassifier::load(dir).err().expect("load fails").to_string();
    for f in ["config.json", "model.safetensors", "tokenizer.json"] {
        reset();
        std::fs::remove_file(broken.join(f)).unwrap();
        let e = err(&broken);
        assert!(e.contains(f) && e.contains("missing"), "{e}");
    }
    reset();
    std::fs::write(broken.join("model.safetensors"), b"\x10\x00\x00\x00\x00\x00\x00\x00{not safetensors").unwrap();
    assert!(err(&broken).contains("model.safetensors"), "{}", err(&broken));
    reset();
    let cfg = std::fs::read_to_string(broken.join("config.json")).unwrap();
    std::fs::write(broken.join("config.json"), cfg.replace("\"hidden\": 32", "\"hidden\": 48")).unwrap();
    let e = err(&broken);
    assert!(e.contains("model.safetensors") && e.contains("shape"), "{e}");
    reset();
    std::fs::write(broken.join("config.json"), cfg.replace("\"format_version\": 1", "\"format_version\": 99")).unwrap();
    let e = err(&broken);
    assert!(e.contains("config.json") && e.contains("99"), "{e}");
    reset();
    // the overlap features switched off: one timing value per feature no longer fits the weights
    assert!(cfg.contains("\"overlap\": true"), "the tiny model has the overlap features");
    std::fs::write(broken.join("config.json"), cfg.replace("\"overlap\": true", "\"overlap\": false")).unwrap();
    let e = err(&broken);
    assert!(e.contains("config.json") && e.contains("timing_dim"), "{e}");
    reset();
    std::fs::write(broken.join("config.json"), "{\"format_version\": 1}").unwrap();
    assert!(err(&broken).contains("config.json"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Decodes a PNG: (width, height, RGB pixels).
fn decode_png(path: &Path) -> (u32, u32, Vec<[u8; 3]>) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(file)).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb, "{}", path.display());
    let px = buf[..info.buffer_size()].chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    (info.width, info.height, px)
}

/// The learning curves and the dev confusion matrix are PNGs with the curves and cells drawn in;
/// the redrawn plots (from metrics.json and the saved model, no training) match.
fn check_plots(model: &Path, report: &bargein::train::TrainReport) {
    use bargein::train::plots::{cell_colour, ACC_COLOUR, CONFUSION, F1_COLOUR, LEARNING_CURVES, LOSS_COLOUR};
    let (w, h, px) = decode_png(&model.join(LEARNING_CURVES));
    assert!(w >= 600 && h >= 300, "{w}x{h}");
    let count = |px: &[[u8; 3]], c: [u8; 3]| px.iter().filter(|p| **p == c).count();
    for (name, c) in [("loss", LOSS_COLOUR), ("macro-F1", F1_COLOUR), ("accuracy", ACC_COLOUR)] {
        let n = count(&px, [c.0, c.1, c.2]);
        assert!(n > 150, "{name} curve: {n} pixels of its colour");
    }
    let not_white = px.iter().filter(|p| **p != [255, 255, 255]).count();
    assert!(not_white * 20 > px.len(), "learning curves: {not_white} of {} pixels drawn", px.len());
    // confusion: every cell's colour (share of its row) fills a block of the image
    let (_, _, px) = decode_png(&model.join(CONFUSION));
    let m = report.dev_confusion_text;
    let total: usize = m.iter().flatten().sum();
    assert!(total > 0);
    let correct: usize = (0..4).map(|i| m[i][i]).sum();
    assert!(correct * 4 > total, "dev confusion {m:?} no better than chance");
    for (r, row) in m.iter().enumerate() {
        let row_sum: usize = row.iter().sum();
        for (c, &v) in row.iter().enumerate() {
            let k = cell_colour(v as f64 / row_sum.max(1) as f64);
            let n = count(&px, [k.0, k.1, k.2]);
            assert!(n > 2000, "cell ({r}, {c}) = {v}: {n} pixels of its colour");
        }
    }
    // redrawn without training: the same confusion from the saved model, the same PNG bytes
    let before: Vec<Vec<u8>> =
        [LEARNING_CURVES, CONFUSION].iter().map(|f| std::fs::read(model.join(f)).unwrap()).collect();
    let metrics = serde_json::json!({ "training": report, "eval": {} });
    std::fs::write(model.join("metrics.json"), serde_json::to_string(&metrics).unwrap()).unwrap();
    for f in [LEARNING_CURVES, CONFUSION] {
        std::fs::remove_file(model.join(f)).unwrap();
    }
    let cfg = TrainConfig { dev: model.parent().unwrap().join("dev.jsonl"), ..tiny_config(model.parent().unwrap()) };
    bargein::train::replot(&cfg, model).unwrap();
    for (f, b) in [LEARNING_CURVES, CONFUSION].iter().zip(&before) {
        assert!(std::fs::read(model.join(f)).unwrap() == *b, "{f} redrawn differs");
    }
}

#[test]
fn fast_path_matches_the_candle_forward() {
    let student = StudentClassifier::load(root().join("models/default")).unwrap();
    let cases = read_cases(root().join("data/test.jsonl")).unwrap();
    // an acoustic summary from a real fixture clip, for the audio inputs
    let a = bargein::features::audio::read_wav(root().join("tests/fixtures/audio/fx-03.wav")).unwrap();
    let x = bargein::features::audio::resample_to_16k(&a.samples, a.rate).unwrap();
    let summary = bargein::pipeline::audio_input(&x, &Default::default(), None).unwrap().summary;
    let mut worst = 0f32;
    let mut n = 0;
    for (i, c) in cases.iter().step_by(15).take(120).enumerate() {
        let acoustic = (i % 2 == 1).then_some(&summary);
        let mi = bargein::train::student_case_input(&student, c, acoustic).unwrap();
        // both with the linear companion's logits (the same sum on either path)
        let reference = student.probs_batch(&[&mi]).unwrap()[0];
        let fast = student.probs(&mi);
        for (r, f) in reference.iter().zip(&fast) {
            worst = worst.max((r - f).abs());
        }
        n += 1;
    }
    assert!(n >= 100);
    assert!(worst <= 1e-5, "fast path differs from candle by {worst}");
}

#[test]
fn shipped_default_scores_as_its_model_card_says() {
    let dir = root().join("models/default");
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    let card =
        metrics["eval"]["data/test.jsonl"]["text"]["macro_f1"].as_f64().expect("metrics.json reports data/test.jsonl");
    let student = StudentClassifier::load(&dir).unwrap();
    let cases = read_cases(root().join("data/test.jsonl")).unwrap();
    let report = evaluate(&Decider::new(Box::new(student)), &cases).unwrap();
    assert!((report.macro_f1 - card).abs() <= 0.01, "test macro-F1 {} vs model card {card}", report.macro_f1);
    let size: u64 = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
    assert!(size <= 10 << 20, "models/default is {size} bytes");
}

/// A small BERT folder in the Hugging Face layout (random weights, the MiniLM tokenizer).
/// The tensors of `dir/model.safetensors`.
fn checkpoint(dir: &Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(dir.join("model.safetensors"), &candle_core::Device::Cpu).unwrap()
}

/// A checkpoint's keys, sorted.
fn sorted_keys(t: &std::collections::HashMap<String, candle_core::Tensor>) -> Vec<&String> {
    let mut keys: Vec<&String> = t.keys().collect();
    keys.sort();
    keys
}

/// The largest absolute difference of two tensors of one shape.
fn max_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

fn tiny_bert(dir: &Path) {
    use bargein::train::reference::{BertConfig, MiniLm};
    std::fs::create_dir_all(dir).unwrap();
    let tok = root().join("models/minilm-l6-tokenizer/tokenizer.json");
    let vocab = bargein::features::lexical::load_tokenizer_file(&tok).unwrap().get_vocab_size(true);
    let cfg = BertConfig {
        vocab_size: vocab,
        hidden_size: 32,
        num_hidden_layers: 2,
        num_attention_heads: 2,
        intermediate_size: 64,
        max_position_embeddings: 64,
        type_vocab_size: 2,
        layer_norm_eps: 1e-12,
    };
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &candle_core::Device::Cpu);
    MiniLm::load(vb, &cfg).unwrap();
    varmap.save(dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::to_string(&cfg).unwrap()).unwrap();
    std::fs::copy(tok, dir.join("tokenizer.json")).unwrap();
}

#[test]
fn bench_times_the_reference_in_the_same_run_or_says_it_is_absent() {
    let dir = std::env::temp_dir().join(format!("bargein-bench-ref-{}", std::process::id()));
    let bert = dir.join("bert");
    tiny_bert(&bert);
    let bench = |reference: &Path| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_bargein"))
            .current_dir(root())
            .args(["bench", "--json", "--iterations", "20", "--reference-iterations", "10", "--reference"])
            .arg(reference)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (v, String::from_utf8_lossy(&out.stderr).to_string())
    };
    let (v, _) = bench(&bert);
    let r = &v["reference_ms"];
    let (p50, p99) = (r["p50"].as_f64().unwrap(), r["p99"].as_f64().unwrap());
    assert!(p50 > 0.0 && p99 >= p50, "{r}");
    let student = v["text_decision_ms"]["p50"].as_f64().unwrap();
    let speedup = v["speedup_vs_reference"].as_f64().unwrap();
    assert!((speedup - p50 / student).abs() <= 1e-9 * speedup.max(1.0), "{speedup} vs {p50} / {student}");
    assert!(v["reference"].as_str().unwrap().contains("pretrained"), "{}", v["reference"]);
    // absent: said so, and the keys are left out rather than made up
    std::fs::remove_file(bert.join("model.safetensors")).unwrap();
    let (v, err) = bench(&bert);
    for k in ["reference_ms", "speedup_vs_reference", "reference"] {
        assert!(v.get(k).is_none(), "{k} present without a reference: {v}");
    }
    assert!(err.contains("model.safetensors") && err.contains("reference"), "{err}");
    assert!(v["text_decision_ms"]["p50"].as_f64().unwrap() > 0.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn train_config_ranges_are_checked_and_the_error_names_the_file() {
    let shipped = TrainConfig::load(Path::new("training/default.toml")).unwrap();
    assert!(shipped.ema_on() && (shipped.ema - 0.998).abs() < 1e-12, "ema {}", shipped.ema);
    assert_eq!(shipped.asr_noise_copies, 1);
    assert_eq!(shipped.sentence_distill, 0.5);
    assert!(shipped.learned_projection && !shipped.head_projection && shipped.residual_weight_decay.is_none());
    assert!(shipped.wide && shipped.wide_iterations == 3000 && shipped.wide_min_count == 2);
    let text = std::fs::read_to_string("training/default.toml").unwrap();
    let dir = std::env::temp_dir().join(format!("bargein-trainconfig-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (from, to, field) in [
        ("ema = 0.998", "ema = 1.5", "ema"),
        ("ema = 0.998", "ema = -0.1", "ema"),
        ("asr_noise = 0.15", "asr_noise = 0.15\nasr_noise_copies = 0", "asr_noise_copies"),
        ("sentence_teacher = \"data/cache/all-minilm-l6-v2\"\n", "", "sentence_teacher"),
        ("sentence_distill = 0.5", "sentence_distill = -1.0", "sentence_distill"),
        // the shipped recipe has learned_projection on, which needs the rows and trains the table
        ("init_embeddings = \"data/cache/all-minilm-l6-v2/model.safetensors\"\n", "", "init_embeddings"),
        ("lexical_head = true", "lexical_head = true\nfreeze_token_embeddings = true", "freeze"),
        ("lexical_head = true", "lexical_head = false\nhead_projection = true", "head_projection"),
        ("lexical_head = true", "lexical_head = true\nresidual_weight_decay = -1.0", "residual_weight_decay"),
        ("wide = true", "wide = true\nwide_l2 = -0.5", "wide_l2"),
    ] {
        assert_eq!(text.matches(from).count(), 1, "{from}");
        let path = dir.join("bad.toml");
        std::fs::write(&path, text.replace(from, to)).unwrap();
        let err = TrainConfig::load(&path).unwrap_err().to_string();
        assert!(err.contains("bad.toml") && err.contains(field), "{err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sentence_distill_trains_the_user_states_and_saves_no_projection() {
    let dir = std::env::temp_dir().join(format!("bargein-sentence-{}", std::process::id()));
    let bert = dir.join("bert");
    tiny_bert(&bert);
    // the targets: one row per case, duplicates alike, each dimension standardised
    let t =
        bargein::train::sentence::sentence_targets(&bert, &["yes", "no wait, the other one?", "yes", "stop"]).unwrap();
    assert_eq!((t.dim, t.rows.len()), (32, 4));
    assert_eq!(t.rows[0], t.rows[2]);
    assert!(t.rows[0] != t.rows[1] && t.rows[1] != t.rows[3]);
    for j in 0..t.dim {
        let mean: f32 = t.rows.iter().map(|r| r[j]).sum::<f32>() / 4.0;
        let var: f32 = t.rows.iter().map(|r| (r[j] - mean).powi(2)).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3, "dimension {j}: mean {mean}, variance {var}");
    }
    // a short run with and without the auxiliary loss, the same seed
    tiny_data(&dir);
    let plain = bargein::train::TrainConfig { epochs: 3, ..tiny_config(&dir) };
    let with =
        bargein::train::TrainConfig { sentence_teacher: Some(bert.clone()), sentence_distill: 1.0, ..plain.clone() };
    train(&plain, &dir.join("plain"), |_| {}).unwrap();
    let report = train(&with, &dir.join("sd"), |_| {}).unwrap();
    let best = report.epochs.iter().map(|e| e.dev_accuracy).fold(0.0, f64::max);
    assert!(best > 0.3, "dev accuracy {best} (chance 0.25)");
    let load = |d: &str| checkpoint(&dir.join(d));
    let (a, b) = (load("plain"), load("sd"));
    let keys = sorted_keys(&b);
    assert_eq!(keys, sorted_keys(&a), "the projection is training-only: the checkpoint keys are the model's");
    let moved = keys.iter().any(|k| k.starts_with("layers.") && max_diff(&a[*k], &b[*k]) > 1e-4);
    assert!(moved, "the auxiliary loss left the encoder as it was");
    assert!(StudentClassifier::load(dir.join("sd")).is_ok());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn learned_projection_moves_the_rows_training_never_shows_and_saves_one_table() {
    let dir = std::env::temp_dir().join(format!("bargein-projection-{}", std::process::id()));
    let bert = dir.join("bert");
    tiny_bert(&bert);
    tiny_data(&dir);
    let emb = bert.join("model.safetensors");
    // without weight decay (or the average), a row no training input uses keeps its first value in a
    // free table
    let plain = bargein::train::TrainConfig {
        epochs: 2,
        weight_decay: 0.0,
        ema: 0.0,
        init_embeddings: Some(emb.clone()),
        ..tiny_config(&dir)
    };
    let learned = bargein::train::TrainConfig { learned_projection: true, head_projection: true, ..plain.clone() };
    train(&plain, &dir.join("plain"), |_| {}).unwrap();
    let report = train(&learned, &dir.join("learned"), |_| {}).unwrap();
    let best = report.epochs.iter().map(|e| e.dev_accuracy).fold(0.0, f64::max);
    assert!(best > 0.3, "dev accuracy {best} (chance 0.25)");
    // the first table, as both runs start from it
    let cases = read_cases(dir.join("train.jsonl")).unwrap();
    let texts: Vec<String> = cases.iter().flat_map(|c| [c.robot_text.clone(), c.user_text.clone()]).collect();
    let base = std::fs::read_to_string(root().join("models/minilm-l6-tokenizer/tokenizer.json")).unwrap();
    let (_, kept) = bargein::train::vocab::prune(&base, &texts).unwrap();
    let varmap = candle_nn::VarMap::new();
    varmap
        .get(
            (kept.len(), 32),
            "embeddings.tokens.weight",
            candle_nn::Init::Const(0.0),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap();
    bargein::train::init_from_pretrained(&varmap, &emb, &kept, 32, plain.seed).unwrap();
    let first = varmap.data().lock().unwrap()["embeddings.tokens.weight"].as_tensor().to_vec2::<f32>().unwrap();
    let load = |d: &str| checkpoint(&dir.join(d));
    let (a, b) = (load("plain"), load("learned"));
    assert_eq!(
        sorted_keys(&b),
        sorted_keys(&a),
        "the projection is folded into the table: the checkpoint keys are the model's"
    );
    let (ta, tb) = (
        a["embeddings.tokens.weight"].to_vec2::<f32>().unwrap(),
        b["embeddings.tokens.weight"].to_vec2::<f32>().unwrap(),
    );
    let unseen: Vec<usize> = (0..first.len()).filter(|&i| ta[i] == first[i]).collect();
    assert!(!unseen.is_empty() && unseen.len() < first.len() / 2, "{} of {} rows unused", unseen.len(), first.len());
    let moved = |i: usize| tb[i].iter().zip(&first[i]).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let still = unseen.iter().filter(|&&i| moved(i) < 1e-4).count();
    assert_eq!(still, 0, "{still} of {} unused rows did not move with the projection", unseen.len());
    // the head starts at zero: its unused rows stay there in a free head, and score by the
    // pretrained rows with the head's projection
    let (ha, hb) =
        (a["lexical_head.weight"].to_vec2::<f32>().unwrap(), b["lexical_head.weight"].to_vec2::<f32>().unwrap());
    let v = first.len();
    for &i in &unseen {
        for seg in 0..3 {
            assert!(ha[seg * v + i].iter().all(|&x| x == 0.0), "free head row {i}, segment {seg} moved");
            assert!(hb[seg * v + i].iter().any(|&x| x.abs() > 1e-5), "projected head row {i}, segment {seg} is zero");
        }
    }
    assert!(StudentClassifier::load(dir.join("learned")).is_ok());
    // a decay of the residual tables of their own acts on them, and on nothing the optimiser
    // does not hold: the same seed gives another table
    let decayed = bargein::train::TrainConfig { residual_weight_decay: Some(50.0), ..learned.clone() };
    train(&decayed, &dir.join("decayed"), |_| {}).unwrap();
    let c = load("decayed");
    let change = |k: &str| max_diff(&b[k], &c[k]);
    assert!(change("embeddings.tokens.weight") > 1e-3 && change("lexical_head.weight") > 1e-4);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn wide_companion_trains_joins_and_reloads_identically() {
    let dir = std::env::temp_dir().join(format!("bargein-wide-{}", std::process::id()));
    let mut report = tiny_model(&dir);
    let model = dir.join("model");
    let alone = StudentClassifier::load(&model).unwrap();
    assert!(alone.wide.is_none() && !model.join("wide.json").exists());
    let mut cfg = tiny_config(&dir);
    cfg.wide = true;
    bargein::train::wide::attach(&cfg, &model, &mut report).unwrap();
    let w = report.wide.clone().expect("the report describes the linear model");
    // it learned: the training loss fell from ln 4, and it reads dev far above chance on its own
    assert!((w.train_loss_start - 4f64.ln()).abs() < 1e-9, "{}", w.train_loss_start);
    assert!(w.train_loss_end < 0.8 * w.train_loss_start, "loss {} -> {}", w.train_loss_start, w.train_loss_end);
    assert!(w.dev_macro_f1_wide > 0.4, "dev macro-F1 of the linear model {}", w.dev_macro_f1_wide);
    // the noisy copy and the copies without the `?` joined the cases
    let cases = read_cases(dir.join("train.jsonl")).unwrap();
    let marked = cases.iter().filter(|c| c.user_text.contains('?')).count();
    assert_eq!(w.examples, 2 * cases.len() + marked);
    // the dev fit chose a weight, and the saved model gives the joined probabilities
    let joined = StudentClassifier::load(&model).unwrap();
    let wc = joined.config.wide.clone().expect("config.json names the linear model");
    assert!(wc.weight > 0.0 && wc.features == w.features && w.features > 100, "{wc:?}");
    assert_eq!(joined.config.temperature, report.temperature);
    let dev_cases = read_cases(dir.join("dev.jsonl")).unwrap();
    let decider = classifier_only(joined);
    let mut moved = 0f32;
    for (case, want) in dev_cases.iter().zip(&report.dev_sample_probs) {
        let got = assert_probs(&decider, case, want);
        let mi = bargein::train::student_case_input(&alone, case, None).unwrap();
        let before = alone.probs(&mi);
        moved = moved.max(got.iter().zip(&before).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max));
    }
    assert!(moved > 0.01, "the linear model changed no probability ({moved})");
    // deterministic: a second fit writes the same file
    let first = std::fs::read(model.join("wide.json")).unwrap();
    bargein::train::wide::attach(&cfg, &model, &mut report).unwrap();
    assert_eq!(std::fs::read(model.join("wide.json")).unwrap(), first);
    // a missing or inconsistent wide.json is refused, naming it
    let err = |d: &Path| StudentClassifier::load(d).err().expect("load fails").to_string();
    std::fs::rename(model.join("wide.json"), dir.join("wide.json")).unwrap();
    let e = err(&model);
    assert!(e.contains("wide.json") && e.contains("missing"), "{e}");
    let text = String::from_utf8(first).unwrap();
    std::fs::write(model.join("wide.json"), text.replacen("\"features\":[", "\"features\":[\"u:extra\",", 1)).unwrap();
    let e = err(&model);
    assert!(e.contains("wide.json") && e.contains("config.json says"), "{e}");
    std::fs::write(model.join("wide.json"), &text).unwrap();
    std::fs::write(model.join("wide.safetensors"), b"not safetensors").unwrap();
    let e = err(&model);
    assert!(e.contains("wide.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
