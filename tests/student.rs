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
    let train_cases = read_cases(root().join("data/train.jsonl")).unwrap();
    let dev_cases = read_cases(root().join("data/dev.jsonl")).unwrap();
    // a spread of settings: every 10th case
    let tr: Vec<_> = train_cases.into_iter().step_by(10).collect();
    let dv: Vec<_> = dev_cases.into_iter().step_by(4).collect();
    std::fs::create_dir_all(dir).unwrap();
    write_cases(dir.join("train.jsonl"), &tr).unwrap();
    write_cases(dir.join("dev.jsonl"), &dv).unwrap();
    let cfg = TrainConfig {
        name: "tiny".into(),
        seed: 3,
        train: dir.join("train.jsonl"),
        dev: dir.join("dev.jsonl"),
        audio: vec![],
        tokenizer: root().join("models/minilm-l6-tokenizer"),
        prune_vocab: true,
        hidden: 32,
        layers: 1,
        heads: 2,
        ffn: 64,
        lexical: bargein::features::lexical::LexicalConfig { max_len: 32, max_user: 16, said_share: 0.6 },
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
    };
    train(&cfg, &dir.join("model"), |_| {}).unwrap()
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
    // save -> load: the same probabilities as in memory
    let student = StudentClassifier::load(dir.join("model")).unwrap();
    let dev_cases = read_cases(dir.join("dev.jsonl")).unwrap();
    // no wakewords: every case goes through the classifier
    let no_wakewords = bargein::detect::DetectConfig {
        robot_names: vec![],
        stop_words: vec![],
        asr_spellings: vec![],
        ..Default::default()
    };
    let decider = Decider::with_config(Box::new(student), no_wakewords, Default::default());
    for (case, want) in dev_cases.iter().zip(&report.dev_sample_probs) {
        let got = decider.decide_with_intent(&Query::from_case(case)).unwrap().probs.unwrap().0;
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{}: {got:?} vs {want:?}", case.id);
        }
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
    std::fs::write(broken.join("config.json"), "{\"format_version\": 1}").unwrap();
    assert!(err(&broken).contains("config.json"));
    std::fs::remove_dir_all(&dir).unwrap();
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
        let mi = bargein::train::case_input(&student.encoder, c, acoustic).unwrap();
        let reference = student.probs_batch(&[&mi]).unwrap()[0];
        let fast = student.fast.probs(&mi, student.config.temperature);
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
