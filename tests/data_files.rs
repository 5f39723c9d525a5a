//! Validates every data file of the corpus: schema, labels, soft labels, split disjointness
//! (settings and robot utterances), the floors of the corpus issue, and the detection-rule edge
//! cases.

use bargein::classify::{Classifier, ClassifyError, Input, Intent, Probs};
use bargein::data::{read_cases, Case};
use bargein::pipeline::{Decider, Query};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::PathBuf;

fn data(name: &str) -> Vec<Case> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data").join(name);
    read_cases(&p).unwrap_or_else(|e| panic!("{e}"))
}

fn setting(c: &Case) -> &str {
    c.extra.get("setting").and_then(|v| v.as_str()).expect("every corpus case has a setting")
}

#[test]
fn corpus_files_are_valid_and_disjoint() {
    let splits = [("train", data("train.jsonl")), ("dev", data("dev.jsonl")), ("test", data("test.jsonl"))];
    let all: Vec<&Case> = splits.iter().flat_map(|(_, cs)| cs.iter()).collect();
    // schema: read_cases already checked types, label values and soft-label sums; check presence
    for c in &all {
        assert!(c.label.is_some(), "{}: no label", c.id);
        let soft = c.soft_label.unwrap_or_else(|| panic!("{}: no soft_label", c.id));
        assert!((soft.iter().sum::<f32>() - 1.0).abs() < 1e-3, "{}", c.id);
        let (_, p) = Probs(soft).top();
        assert!(soft[c.label.unwrap().index()] >= p - 1e-3, "{}: the label is not a majority vote", c.id);
        assert!(c.said_words.is_some() && c.remaining_s.is_some(), "{}", c.id);
        assert!(c.extra.get("teacher").and_then(|t| t.as_array()).is_some_and(|t| t.len() >= 2), "{}: teachers", c.id);
        let words = c.robot_text.split_whitespace().count();
        assert!(c.said_words.unwrap() < words, "{}", c.id);
    }
    let ids: HashSet<&str> = all.iter().map(|c| c.id.as_str()).collect();
    assert_eq!(ids.len(), all.len(), "ids unique across splits");
    // floors
    assert!(all.len() >= 6000, "{} cases", all.len());
    let robots: HashSet<&str> = all.iter().map(|c| c.robot_text.as_str()).collect();
    let users: HashSet<&str> = all.iter().map(|c| c.user_text.as_str()).collect();
    assert!(robots.len() >= 2000, "{} robot utterances", robots.len());
    assert!(users.len() >= 3500, "{} user utterances", users.len());
    let mut per_label: BTreeMap<Intent, usize> = BTreeMap::new();
    for c in &all {
        *per_label.entry(c.label.unwrap()).or_default() += 1;
    }
    for (l, n) in &per_label {
        assert!(*n as f64 >= 0.15 * all.len() as f64, "{l}: {n}");
    }
    let settings: HashSet<&str> = all.iter().map(|c| setting(c)).collect();
    assert!(settings.len() >= 16, "{} settings", settings.len());
    let with_history = all.iter().filter(|c| !c.history.is_empty()).count();
    assert!(with_history as f64 >= 0.3 * all.len() as f64);
    // disjointness: robot utterances never cross splits; out-of-domain settings only in test
    let mut robot_split: HashMap<&str, &str> = HashMap::new();
    for (name, cs) in &splits {
        for c in cs {
            let prev = robot_split.insert(c.robot_text.as_str(), name);
            assert!(prev.is_none_or(|p| p == *name), "{}: robot utterance in {} and {name}", c.id, prev.unwrap());
        }
    }
    let seen_in_training: HashSet<&str> = splits[..2].iter().flat_map(|(_, cs)| cs.iter().map(setting)).collect();
    let test = &splits[2].1;
    let ood: HashSet<&str> = test.iter().filter(|c| c.extra["domain"] == "out").map(setting).collect();
    assert!(ood.len() >= 3, "{ood:?}");
    for s in &ood {
        assert!(!seen_in_training.contains(s), "out-of-domain setting {s} in train or dev");
    }
    assert!(test.iter().any(|c| c.extra["domain"] == "in"), "test has an in-domain slice");
    for c in test.iter().filter(|c| c.extra["domain"] == "in") {
        assert!(seen_in_training.contains(setting(c)), "{}", c.id);
    }
}

/// Returns the case's own label, looked up by its words and timing: only the rules are tested.
struct Oracle(HashMap<String, Intent>);

fn key(user: &str, elapsed: f64, remaining: f64) -> String {
    format!("{user}|{elapsed}|{remaining}")
}

impl Classifier for Oracle {
    fn name(&self) -> &str {
        "oracle"
    }
    fn classify(&self, i: &Input<'_>) -> Result<Probs, ClassifyError> {
        let k = key(i.user_text, i.elapsed_s, i.remaining_s);
        let intent = self.0.get(&k).ok_or_else(|| ClassifyError::Failed { name: "oracle".into(), reason: k })?;
        Ok(Probs::certain(*intent))
    }
}

#[test]
fn detection_rule_edge_cases() {
    let cases = data("rules_edge_cases.jsonl");
    assert!(cases.len() >= 20);
    let oracle = Oracle(
        cases.iter().map(|c| (key(&c.user_text, c.elapsed_s, c.remaining_s.unwrap()), c.label.unwrap())).collect(),
    );
    let d = Decider::new(Box::new(oracle));
    for c in &cases {
        let want = c.extra["expect_strategy"].as_str().unwrap();
        let got = d.decide(&Query::from_case(c)).unwrap().strategy;
        assert_eq!(got.as_str(), want, "{}: {}", c.id, c.extra["note"]);
    }
}
