//! Case files (DESIGN §3): one interruption per JSON line. Readers reject a malformed line with
//! the file, the line number, the field and the reason, and never skip one silently; writers are
//! atomic (a temporary file renamed into place).

use crate::classify::{Intent, Role, Turn};
use crate::features::text::robot_words;
use crate::features::timing::{SpeechClock, DEFAULT_WORDS_PER_S};
use serde_json::{Map, Value};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Longest line a case file may have (bytes): 16 MiB.
pub const MAX_LINE_BYTES: usize = 16 << 20;

/// A case file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {reason}")]
    Line { path: PathBuf, line: usize, reason: String },
    #[error("{path}:{line}: field `{field}`: {reason}")]
    Field { path: PathBuf, line: usize, field: String, reason: String },
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
}

/// One interruption.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub id: String,
    pub context: String,
    pub history: Vec<Turn>,
    pub robot_text: String,
    pub elapsed_s: f64,
    pub said_words: Option<usize>,
    pub remaining_s: Option<f64>,
    pub user_text: String,
    /// Path of a WAV with the user's overlapping speech, relative to the case file.
    pub audio: Option<String>,
    pub label: Option<Intent>,
    /// Teacher vote distribution, in `Intent::ALL` order.
    pub soft_label: Option<[f32; 4]>,
    /// Every other field, kept as it was.
    pub extra: Map<String, Value>,
}

impl Case {
    /// A case with the required fields and nothing else.
    pub fn new(
        id: impl Into<String>,
        robot_text: impl Into<String>,
        elapsed_s: f64,
        user_text: impl Into<String>,
    ) -> Case {
        Case {
            id: id.into(),
            context: String::new(),
            history: Vec::new(),
            robot_text: robot_text.into(),
            elapsed_s,
            said_words: None,
            remaining_s: None,
            user_text: user_text.into(),
            audio: None,
            label: None,
            soft_label: None,
            extra: Map::new(),
        }
    }

    /// Words of `robot_text` already spoken: `said_words`, else estimated at `words_per_s`.
    pub fn said_words_at(&self, words_per_s: f64) -> usize {
        let total = robot_words(&self.robot_text).len();
        match self.said_words {
            Some(n) => n.min(total),
            None => SpeechClock::Rate(words_per_s).said_words(self.elapsed_s, total),
        }
    }

    /// Planned speech left: `remaining_s`, else estimated at `words_per_s`.
    pub fn remaining_s_at(&self, words_per_s: f64) -> f64 {
        let total = robot_words(&self.robot_text).len();
        match self.remaining_s {
            Some(r) => r,
            None => SpeechClock::Rate(words_per_s).remaining_s(self.elapsed_s, self.said_words_at(words_per_s), total),
        }
    }

    /// `said_words` with the default speaking rate (3 words/s).
    pub fn said(&self) -> usize {
        self.said_words_at(DEFAULT_WORDS_PER_S)
    }

    /// `remaining_s` with the default speaking rate (3 words/s).
    pub fn remaining(&self) -> f64 {
        self.remaining_s_at(DEFAULT_WORDS_PER_S)
    }

    /// The case as one JSON object, the known fields first.
    pub fn to_json(&self) -> Value {
        let mut m = Map::new();
        m.insert("id".into(), Value::from(self.id.clone()));
        if !self.context.is_empty() {
            m.insert("context".into(), Value::from(self.context.clone()));
        }
        if !self.history.is_empty() {
            m.insert("history".into(), serde_json::to_value(&self.history).expect("turns serialise"));
        }
        m.insert("robot_text".into(), Value::from(self.robot_text.clone()));
        m.insert("elapsed_s".into(), Value::from(self.elapsed_s));
        if let Some(n) = self.said_words {
            m.insert("said_words".into(), Value::from(n));
        }
        if let Some(r) = self.remaining_s {
            m.insert("remaining_s".into(), Value::from(r));
        }
        m.insert("user_text".into(), Value::from(self.user_text.clone()));
        if let Some(a) = &self.audio {
            m.insert("audio".into(), Value::from(a.clone()));
        }
        if let Some(l) = self.label {
            m.insert("label".into(), Value::from(l.as_str()));
        }
        if let Some(s) = self.soft_label {
            let sl: Map<String, Value> =
                Intent::ALL.iter().zip(s).map(|(i, p)| (i.as_str().to_string(), Value::from(p as f64))).collect();
            m.insert("soft_label".into(), Value::Object(sl));
        }
        for (k, v) in &self.extra {
            m.insert(k.clone(), v.clone());
        }
        Value::Object(m)
    }
}

const KNOWN: &[&str] = &[
    "id",
    "context",
    "history",
    "robot_text",
    "elapsed_s",
    "said_words",
    "remaining_s",
    "user_text",
    "audio",
    "label",
    "soft_label",
];

/// Parses one line of a case file. `path` and `line` only name the place in errors.
pub fn parse_case(text: &str, path: &Path, line: usize) -> Result<Case, DataError> {
    let field_err = |field: &str, reason: String| DataError::Field {
        path: path.to_path_buf(),
        line,
        field: field.to_string(),
        reason,
    };
    let value: Value = serde_json::from_str(text).map_err(|e| DataError::Line {
        path: path.to_path_buf(),
        line,
        reason: format!("not valid JSON: {e}"),
    })?;
    let Value::Object(mut obj) = value else {
        return Err(DataError::Line { path: path.to_path_buf(), line, reason: "expected a JSON object".into() });
    };
    let take_string =
        |obj: &mut Map<String, Value>, field: &str, required: bool| -> Result<Option<String>, DataError> {
            match obj.remove(field) {
                None | Some(Value::Null) if required => Err(field_err(field, "missing (required)".into())),
                None | Some(Value::Null) => Ok(None),
                Some(Value::String(s)) => Ok(Some(s)),
                Some(other) => Err(field_err(field, format!("expected a string, got {}", kind(&other)))),
            }
        };
    let id = take_string(&mut obj, "id", true)?.unwrap_or_default();
    if id.trim().is_empty() {
        return Err(field_err("id", "must not be empty".into()));
    }
    let robot_text = take_string(&mut obj, "robot_text", true)?.unwrap_or_default();
    if robot_words(&robot_text).is_empty() {
        return Err(field_err("robot_text", "has no words".into()));
    }
    let user_text = take_string(&mut obj, "user_text", true)?.unwrap_or_default();
    let context = take_string(&mut obj, "context", false)?.unwrap_or_default();
    let audio = take_string(&mut obj, "audio", false)?;
    let label = take_string(&mut obj, "label", false)?
        .map(|l| l.parse::<Intent>().map_err(|e| field_err("label", e.to_string())))
        .transpose()?;

    let number = |v: Option<Value>, field: &str, required: bool| -> Result<Option<f64>, DataError> {
        match v {
            None | Some(Value::Null) if required => Err(field_err(field, "missing (required)".into())),
            None | Some(Value::Null) => Ok(None),
            Some(Value::Number(n)) => {
                let x = n.as_f64().ok_or_else(|| field_err(field, "not a finite number".into()))?;
                if !x.is_finite() || x < 0.0 {
                    return Err(field_err(field, format!("must be a finite number >= 0, got {x}")));
                }
                Ok(Some(x))
            }
            Some(other) => Err(field_err(field, format!("expected a number, got {}", kind(&other)))),
        }
    };
    let elapsed_s = number(obj.remove("elapsed_s"), "elapsed_s", true)?.unwrap_or_default();
    let remaining_s = number(obj.remove("remaining_s"), "remaining_s", false)?;
    let said_words = match obj.remove("said_words") {
        None | Some(Value::Null) => None,
        Some(Value::Number(n)) => {
            let w = n
                .as_u64()
                .ok_or_else(|| field_err("said_words", format!("expected a non-negative integer, got {n}")))?;
            let total = robot_words(&robot_text).len() as u64;
            if w > total {
                return Err(field_err("said_words", format!("{w} is more than the {total} words of robot_text")));
            }
            Some(w as usize)
        }
        Some(other) => return Err(field_err("said_words", format!("expected an integer, got {}", kind(&other)))),
    };
    let history = match obj.remove("history") {
        None | Some(Value::Null) => Vec::new(),
        Some(Value::Array(turns)) => {
            let mut out = Vec::with_capacity(turns.len());
            for (i, t) in turns.into_iter().enumerate() {
                let role = t.get("role").and_then(Value::as_str);
                let text = t.get("text").and_then(Value::as_str);
                let role = match role {
                    Some("robot") => Role::Robot,
                    Some("user") => Role::User,
                    _ => return Err(field_err("history", format!("turn {i}: `role` must be \"robot\" or \"user\""))),
                };
                let Some(text) = text else {
                    return Err(field_err("history", format!("turn {i}: `text` must be a string")));
                };
                out.push(Turn { role, text: text.to_string() });
            }
            out
        }
        Some(other) => return Err(field_err("history", format!("expected a list of turns, got {}", kind(&other)))),
    };
    let soft_label = match obj.remove("soft_label") {
        None | Some(Value::Null) => None,
        Some(Value::Object(m)) => {
            let mut p = [0.0f32; 4];
            for (k, v) in m {
                let intent: Intent =
                    k.parse().map_err(|e: crate::classify::UnknownIntent| field_err("soft_label", e.to_string()))?;
                let x = v
                    .as_f64()
                    .filter(|x| x.is_finite() && (0.0..=1.0).contains(x))
                    .ok_or_else(|| field_err("soft_label", format!("probability of {k} must be a number in [0, 1]")))?;
                p[intent.index()] = x as f32;
            }
            let sum: f32 = p.iter().sum();
            if (sum - 1.0).abs() > 1e-3 {
                return Err(field_err("soft_label", format!("probabilities sum to {sum}, not 1")));
            }
            Some(p)
        }
        Some(other) => {
            return Err(field_err(
                "soft_label",
                format!("expected an object label -> probability, got {}", kind(&other)),
            ))
        }
    };
    debug_assert!(KNOWN.iter().all(|k| !obj.contains_key(*k)));
    Ok(Case {
        id,
        context,
        history,
        robot_text,
        elapsed_s,
        said_words,
        remaining_s,
        user_text,
        audio,
        label,
        soft_label,
        extra: obj,
    })
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// Parses a whole case file from its bytes. Blank lines are allowed; ids must be unique.
pub fn parse_cases(bytes: &[u8], path: &Path) -> Result<Vec<Case>, DataError> {
    let mut cases = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (i, raw) in bytes.split(|b| *b == b'\n').enumerate() {
        let line = i + 1;
        if raw.len() > MAX_LINE_BYTES {
            return Err(DataError::Line {
                path: path.to_path_buf(),
                line,
                reason: format!("line longer than {MAX_LINE_BYTES} bytes"),
            });
        }
        let text = std::str::from_utf8(raw).map_err(|e| DataError::Line {
            path: path.to_path_buf(),
            line,
            reason: format!("not valid UTF-8 (byte {})", e.valid_up_to()),
        })?;
        if text.trim().is_empty() {
            continue;
        }
        let case = parse_case(text, path, line)?;
        if !seen.insert(case.id.clone()) {
            return Err(DataError::Field {
                path: path.to_path_buf(),
                line,
                field: "id".into(),
                reason: format!("duplicate id {:?}", case.id),
            });
        }
        cases.push(case);
    }
    Ok(cases)
}

/// Reads a case file.
pub fn read_cases(path: impl AsRef<Path>) -> Result<Vec<Case>, DataError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| DataError::Io { path: path.to_path_buf(), source })?;
    parse_cases(&bytes, path)
}

/// Writes cases as JSON Lines, atomically.
pub fn write_cases(path: impl AsRef<Path>, cases: &[Case]) -> Result<(), DataError> {
    let mut out = Vec::new();
    for c in cases {
        serde_json::to_writer(&mut out, &c.to_json()).expect("JSON values serialise");
        out.push(b'\n');
    }
    atomic_write(path, &out)
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so that a
/// reader never sees half a file and a crash never leaves one.
pub fn atomic_write(path: impl AsRef<Path>, bytes: &[u8]) -> Result<(), DataError> {
    let path = path.as_ref();
    let io = |source| DataError::Io { path: path.to_path_buf(), source };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| DataError::File { path: path.to_path_buf(), reason: "not a file path".into() })?;
    let tmp = dir.join(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Vec<Case>, DataError> {
        parse_cases(s.as_bytes(), Path::new("cases.jsonl"))
    }

    #[test]
    fn reads_minimal_case_and_estimates_timing() {
        let cases = parse(r#"{"id":"a","robot_text":"one two three four five six seven eight nine ten","elapsed_s":1.0,"user_text":"yeah"}"#).unwrap();
        assert_eq!(cases[0].said(), 3);
        assert!((cases[0].remaining() - 7.0 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn keeps_extra_fields_and_round_trips() {
        let line = r#"{"id":"a","context":"desert","history":[{"role":"user","text":"hi"}],"robot_text":"Hello there friend.","elapsed_s":0.5,"said_words":1,"remaining_s":0.7,"user_text":"hi","label":"disruptive","soft_label":{"disruptive":0.75,"cooperative-agreement":0.25},"source":"me","teacher":["a","b"]}"#;
        let c = &parse(line).unwrap()[0];
        assert_eq!(c.extra["source"], "me");
        assert_eq!(c.soft_label.unwrap()[3], 0.75);
        let again = parse(&c.to_json().to_string()).unwrap();
        assert_eq!(&again[0], c);
    }

    #[test]
    fn errors_name_line_and_field() {
        let ok = r#"{"id":"a","robot_text":"x y","elapsed_s":1,"user_text":"u"}"#;
        let cases = [
            (format!("{ok}\n{{\"id\":\"b\""), "cases.jsonl:2: not valid JSON"),
            (r#"{"id":"a","elapsed_s":1,"user_text":"u"}"#.to_string(), "cases.jsonl:1: field `robot_text`: missing"),
            (
                r#"{"id":"a","robot_text":"x","elapsed_s":-1,"user_text":"u"}"#.to_string(),
                "field `elapsed_s`: must be a finite number >= 0",
            ),
            (
                r#"{"id":"a","robot_text":"x","elapsed_s":"1","user_text":"u"}"#.to_string(),
                "field `elapsed_s`: expected a number",
            ),
            (
                r#"{"id":"a","robot_text":"x","elapsed_s":1,"user_text":"u","label":"agree"}"#.to_string(),
                "field `label`: unknown intent",
            ),
            (
                r#"{"id":"a","robot_text":"x","elapsed_s":1,"user_text":"u","said_words":5}"#.to_string(),
                "field `said_words`: 5 is more than",
            ),
            (
                r#"{"id":"a","robot_text":"x","elapsed_s":1,"user_text":"u","soft_label":{"disruptive":0.5}}"#
                    .to_string(),
                "field `soft_label`: probabilities sum",
            ),
            (format!("{ok}\n{ok}"), "cases.jsonl:2: field `id`: duplicate"),
            ("[1,2]".to_string(), "cases.jsonl:1: expected a JSON object"),
        ];
        for (input, want) in cases {
            let err = parse(&input).unwrap_err().to_string();
            assert!(err.contains(want), "{err:?} should contain {want:?}");
        }
        // NaN is not JSON; 1e999 overflows to an error too
        assert!(parse(r#"{"id":"a","robot_text":"x","elapsed_s":NaN,"user_text":"u"}"#).is_err());
    }

    #[test]
    fn non_utf8_is_an_error_with_line() {
        let mut bytes = br#"{"id":"a","robot_text":"x y","elapsed_s":1,"user_text":"u"}"#.to_vec();
        bytes.extend_from_slice(b"\n{\"id\":\"\xff\"}");
        let err = parse_cases(&bytes, Path::new("f.jsonl")).unwrap_err().to_string();
        assert!(err.starts_with("f.jsonl:2: not valid UTF-8"), "{err}");
    }

    #[test]
    fn atomic_write_replaces_whole_file() {
        let dir = std::env::temp_dir().join(format!("bargein-data-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("out.jsonl");
        let c = Case::new("x", "hello world", 0.2, "hm");
        write_cases(&p, std::slice::from_ref(&c)).unwrap();
        write_cases(&p, &[c.clone(), Case { id: "y".into(), ..c }]).unwrap();
        assert_eq!(read_cases(&p).unwrap().len(), 2);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "no temporary file left");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
