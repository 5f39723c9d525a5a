//! `bargein serve`: a [`Session`] behind a line protocol, so that a host in any language can
//! drive it. JSON Lines in both directions (UTF-8, one object per line, `\n`-terminated), one
//! session per stream (stdin/stdout, or each TCP / Unix-socket connection).
//!
//! Every reply carries `"v": 1` (the protocol version) and `"line"` (the 1-based number of the
//! input line it answers); every input line gets exactly one reply, in input order.
//!
//! Requests (`"v"` optional, must be 1 when given; `"id"` optional, any JSON, echoed back):
//! - an event: `{"v":1,"event":"asr_final","t":4.4,"text":"wait"}`, with the fields of
//!   [`crate::session::Event`] (`robot_turn_started` `t` `text` [`word_times`] [`end_s`],
//!   `tts_progress` `t` `word`, `user_speech_started` `t`, `user_speech_ended` `t`,
//!   `asr_partial` `t` `text`, `asr_final` `t` `text`, `robot_turn_finished` `t`, `tick` `t`,
//!   `audio` `t` `rate` `samples` — microphone chunks, the session's own VAD then finds speech)
//!   -> `{"v":1,"line":N,"type":"steps","steps":[...]}`, the session's steps (detections,
//!   decisions, actions; see [`crate::session::Step`]), possibly none.
//! - `{"v":1,"op":"configure","config":{...}}`: a fresh session with these settings
//!   ([`SessionConfig`], fields optional) -> `{"v":1,"line":N,"type":"configured"}`.
//! - `{"v":1,"op":"reset"}`: a fresh session with the current settings -> `"type":"reset"`.
//! - `{"v":1,"op":"poll","t":T}`: the steps of an LLM answer that has arrived (or whose
//!   deadline passed) by host time `T`, possibly none -> `"type":"steps"`. While the session
//!   waits for the LLM (a step `{"detected":"asked-llm"}`, or a clarification / wrap-up / new
//!   response being written), send `tick` events or polls every few tens of milliseconds: the
//!   decision comes in the reply to the first one after the answer arrives.
//!
//! Anything else gets `{"v":1,"line":N,"type":"error","code":C,"message":M}` and the stream goes
//! on; codes: `too_long` (over the line limit, default 1 MiB; the line is skipped unread),
//! `not_utf8`, `bad_json`, `not_an_object`, `bad_version`, `unknown_event`, `unknown_op`,
//! `bad_event` (missing or mistyped fields), `bad_config`, `session` (the session refused the
//! event, e.g. time going back; its state is unchanged).
//!
//! At the start of each stream the server sends `{"v":1,"type":"ready","line":0,...}`.
//!
//! One session, line by line:
//!
//! ```
//! use bargein::classify::RulesClassifier;
//! use bargein::serve::{Connection, SharedClassifier};
//! use std::sync::Arc;
//!
//! let mut c = Connection::new(SharedClassifier(Arc::new(RulesClassifier)), Default::default());
//! let text = "Next, I suggest the parachute. It can be a shelter and a signal.";
//! let start = format!(r#"{{"v":1,"event":"robot_turn_started","t":0,"text":"{text}"}}"#);
//! assert_eq!(c.handle_line(&start), r#"{"v":1,"line":1,"type":"steps","steps":[]}"#);
//! c.handle_line(r#"{"v":1,"event":"user_speech_started","t":1.5}"#);
//! let reply: serde_json::Value = serde_json::from_str(&c.handle_line(r#"{"v":1,"event":"asr_partial","t":1.7,"text":"luna stop"}"#)).unwrap();
//! let actions: Vec<&str> = reply["steps"].as_array().unwrap().iter().filter_map(|s| s["action"].as_str()).collect();
//! assert_eq!(actions, ["pause_speech", "yield"]);
//! let bad: serde_json::Value = serde_json::from_str(&c.handle_line("{oops")).unwrap();
//! assert_eq!((bad["line"].as_u64(), bad["code"].as_str()), (Some(4), Some("bad_json")));
//! ```

use crate::classify::{Classifier, ClassifyError, Input, Probs};
use crate::session::{Event, Session, SessionConfig, Step};
use serde::Serialize;
use serde_json::{json, Map, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::sync::Arc;

/// The protocol version.
pub const PROTOCOL_VERSION: u64 = 1;
/// Default longest accepted input line, bytes (without the newline).
pub const DEFAULT_MAX_LINE: usize = 1 << 20;

/// The event names the protocol knows.
pub const EVENTS: [&str; 9] = [
    "robot_turn_started",
    "tts_progress",
    "user_speech_started",
    "user_speech_ended",
    "asr_partial",
    "asr_final",
    "robot_turn_finished",
    "tick",
    "audio",
];

/// A transport failure (the stream itself broke; bad lines are answered, not errors).
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
}

/// One classifier shared by the sessions of several connections.
#[derive(Clone)]
pub struct SharedClassifier(pub Arc<dyn Classifier>);

impl Classifier for SharedClassifier {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        self.0.classify(input)
    }
    fn classify_staged(&self, input: &Input<'_>) -> Result<crate::classify::Staged, ClassifyError> {
        self.0.classify_staged(input)
    }
}

/// Settings of a server.
#[derive(Clone)]
pub struct ServeConfig {
    pub session: SessionConfig,
    pub max_line: usize,
    /// Shown in the `ready` line (e.g. the model directory).
    pub model: String,
    /// An LLM for the sessions' clarification, wrap-up and new-response texts.
    pub llm: Option<Arc<crate::llm::LlmClient>>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig { session: SessionConfig::default(), max_line: DEFAULT_MAX_LINE, model: String::new(), llm: None }
    }
}

/// One input line as read: its bytes, or its length when over the limit.
enum Line {
    Text(Vec<u8>),
    TooLong(usize),
}

/// Reads the next line (without its `\n`, and a `\r` before it), keeping at most `max` bytes.
fn read_line(r: &mut impl BufRead, max: usize, buf: &mut Vec<u8>) -> std::io::Result<Option<Line>> {
    buf.clear();
    let mut len = 0usize;
    let mut any = false;
    loop {
        let chunk = r.fill_buf()?;
        if chunk.is_empty() {
            break;
        }
        any = true;
        let (part, done) = match chunk.iter().position(|&b| b == b'\n') {
            Some(i) => (&chunk[..i], Some(i + 1)),
            None => (chunk, None),
        };
        len += part.len();
        if len <= max {
            buf.extend_from_slice(part);
        }
        let used = done.unwrap_or(chunk.len());
        r.consume(used);
        if done.is_some() {
            break;
        }
    }
    if !any {
        return Ok(None);
    }
    if len > max {
        return Ok(Some(Line::TooLong(len)));
    }
    if buf.last() == Some(&b'\r') {
        buf.pop();
    }
    Ok(Some(Line::Text(std::mem::take(buf))))
}

/// One reply: a JSON object, or the steps of an event (serialised straight from the
/// [`Step`]s, so that numbers keep their shortest form, e.g. f32 confidences).
enum Reply {
    Plain(Value),
    Steps { line: u64, id: Option<Value>, steps: Vec<Step> },
}

impl From<Value> for Reply {
    fn from(v: Value) -> Reply {
        Reply::Plain(v)
    }
}

#[derive(Serialize)]
struct StepsOut<'a> {
    v: u64,
    line: u64,
    #[serde(rename = "type")]
    kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<&'a Value>,
    steps: &'a [Step],
}

impl Reply {
    fn to_line(&self) -> String {
        match self {
            Reply::Plain(v) => v.to_string(),
            Reply::Steps { line, id, steps } => serde_json::to_string(&StepsOut {
                v: PROTOCOL_VERSION,
                line: *line,
                kind: "steps",
                id: id.as_ref(),
                steps,
            })
            .expect("steps serialise"),
        }
    }
}

/// The protocol state of one stream.
pub struct Connection {
    classifier: SharedClassifier,
    config: SessionConfig,
    session: Session,
    line: u64,
    llm: Option<Arc<crate::llm::LlmClient>>,
}

fn error(line: u64, id: Option<&Value>, code: &str, message: impl Into<String>) -> Value {
    let mut v = json!({"v": PROTOCOL_VERSION, "line": line, "type": "error", "code": code, "message": message.into()});
    if let Some(id) = id {
        v["id"] = id.clone();
    }
    v
}

impl Connection {
    pub fn new(classifier: SharedClassifier, config: SessionConfig) -> Connection {
        let session = Session::new(config.clone(), Box::new(classifier.clone()));
        Connection { classifier, config, session, line: 0, llm: None }
    }

    /// Lets an LLM write the sessions' clarification, wrap-up and new-response texts.
    pub fn with_llm(mut self, llm: Option<Arc<crate::llm::LlmClient>>) -> Connection {
        self.llm = llm;
        self.session.set_llm(self.llm.clone());
        self
    }

    fn fresh_session(&self) -> Session {
        let mut s = Session::new(self.config.clone(), Box::new(self.classifier.clone()));
        s.set_llm(self.llm.clone());
        s
    }

    /// The reply line (JSON, without the newline) to one input line (given as text).
    pub fn handle_line(&mut self, text: &str) -> String {
        self.line += 1;
        self.reply(text).to_line()
    }

    fn too_long(&mut self, len: usize, max: usize) -> Value {
        self.line += 1;
        error(self.line, None, "too_long", format!("line of {len} bytes is over the limit of {max} bytes; skipped"))
    }

    fn not_utf8(&mut self) -> Value {
        self.line += 1;
        error(self.line, None, "not_utf8", "line is not valid UTF-8")
    }

    fn reply(&mut self, text: &str) -> Reply {
        let line = self.line;
        let value: Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => return error(line, None, "bad_json", format!("not JSON: {e}")).into(),
        };
        let Value::Object(mut obj) = value else {
            return error(line, None, "not_an_object", "a request is one JSON object").into();
        };
        let id = obj.remove("id");
        let id = id.as_ref();
        match obj.remove("v") {
            None => {}
            Some(Value::Number(n)) if n.as_u64() == Some(PROTOCOL_VERSION) => {}
            Some(other) => {
                return error(
                    line,
                    id,
                    "bad_version",
                    format!("field `v`: this server speaks protocol version {PROTOCOL_VERSION}, got {other}"),
                )
                .into()
            }
        }
        let ok = |kind: &str| {
            let mut v = json!({"v": PROTOCOL_VERSION, "line": line, "type": kind});
            if let Some(id) = id {
                v["id"] = id.clone();
            }
            v
        };
        if let Some(op) = obj.remove("op") {
            return Reply::Plain(match op.as_str() {
                Some("reset") => {
                    self.session = self.fresh_session();
                    ok("reset")
                }
                Some("poll") => {
                    let t = obj.get("t").and_then(Value::as_f64);
                    let Some(t) = t else {
                        return error(line, id, "bad_event", "op poll: missing or non-numeric field `t`").into();
                    };
                    return match self.session.poll(t) {
                        Ok(steps) => Reply::Steps { line, id: id.cloned(), steps },
                        Err(e) => error(line, id, "session", e.to_string()).into(),
                    };
                }
                Some("configure") => {
                    let cfg = obj.remove("config").unwrap_or(Value::Object(Map::new()));
                    match serde_json::from_value::<SessionConfig>(cfg) {
                        Ok(c) => {
                            self.config = c;
                            self.session = self.fresh_session();
                            ok("configured")
                        }
                        Err(e) => error(line, id, "bad_config", format!("field `config`: {e}")),
                    }
                }
                _ => error(
                    line,
                    id,
                    "unknown_op",
                    format!("field `op`: unknown operation {op} (configure, reset, poll)"),
                ),
            });
        }
        match obj.get("event") {
            None => return error(line, id, "bad_event", "missing field `event` (or `op`)").into(),
            Some(Value::String(name)) if EVENTS.contains(&name.as_str()) => {}
            Some(other) => {
                return error(
                    line,
                    id,
                    "unknown_event",
                    format!("field `event`: unknown event {other} (one of {})", EVENTS.join(", ")),
                )
                .into()
            }
        }
        let event: Event = match serde_json::from_value(Value::Object(obj)) {
            Ok(e) => e,
            Err(e) => return error(line, id, "bad_event", e.to_string()).into(),
        };
        match self.session.handle(event) {
            Ok(steps) => Reply::Steps { line, id: id.cloned(), steps },
            Err(e) => error(line, id, "session", e.to_string()).into(),
        }
    }
}

/// Serves one stream: reads request lines from `input` until it ends, writes one reply line per
/// request to `output` (after a `ready` line). Replies are flushed whenever no more input is
/// already buffered, so a burst is answered in large writes and a single request at once.
pub fn serve_stream<R: Read>(
    classifier: SharedClassifier,
    config: &ServeConfig,
    input: &mut BufReader<R>,
    output: impl Write,
) -> Result<u64, ServeError> {
    let io = |what: &str| {
        let what = what.to_string();
        move |source| ServeError::Io { what: what.clone(), source }
    };
    let mut out = std::io::BufWriter::with_capacity(1 << 16, output);
    let mut conn = Connection::new(classifier.clone(), config.session.clone()).with_llm(config.llm.clone());
    let ready = json!({
        "v": PROTOCOL_VERSION, "line": 0, "type": "ready",
        "classifier": classifier.name(), "model": config.model, "max_line": config.max_line,
    });
    writeln!(out, "{ready}").map_err(io("output"))?;
    out.flush().map_err(io("output"))?;
    let mut buf = Vec::new();
    loop {
        let reply = match read_line(input, config.max_line, &mut buf).map_err(io("input"))? {
            None => break,
            Some(Line::TooLong(n)) => conn.too_long(n, config.max_line).to_string(),
            Some(Line::Text(bytes)) => match String::from_utf8(bytes) {
                Ok(s) if s.trim().is_empty() => {
                    conn.line += 1;
                    error(conn.line, None, "bad_json", "empty line").to_string()
                }
                Ok(s) => conn.handle_line(&s),
                Err(_) => conn.not_utf8().to_string(),
            },
        };
        out.write_all(reply.as_bytes()).map_err(io("output"))?;
        out.write_all(b"\n").map_err(io("output"))?;
        // flush when the next read may block
        if input.buffer().is_empty() {
            out.flush().map_err(io("output"))?;
        }
    }
    out.flush().map_err(io("output"))?;
    Ok(conn.line)
}

fn serve_connection<S: Read + Write>(classifier: SharedClassifier, config: &ServeConfig, reader: S, writer: S) {
    let mut input = BufReader::with_capacity(1 << 16, reader);
    // a broken connection ends only that connection
    let _ = serve_stream(classifier, config, &mut input, writer);
}

/// Serves every connection of a TCP listener, each on its own thread with its own session.
/// Runs until accepting fails.
pub fn serve_tcp(
    listener: std::net::TcpListener,
    classifier: SharedClassifier,
    config: ServeConfig,
) -> Result<(), ServeError> {
    loop {
        let (stream, _) = listener.accept().map_err(|source| ServeError::Io { what: "accept".into(), source })?;
        let _ = stream.set_nodelay(true);
        let reader = stream.try_clone().map_err(|source| ServeError::Io { what: "connection".into(), source })?;
        let (c, cfg) = (classifier.clone(), config.clone());
        std::thread::spawn(move || serve_connection(c, &cfg, reader, stream));
    }
}

/// Serves every connection of a Unix-socket listener, as [`serve_tcp`].
#[cfg(unix)]
pub fn serve_unix(
    listener: std::os::unix::net::UnixListener,
    classifier: SharedClassifier,
    config: ServeConfig,
) -> Result<(), ServeError> {
    loop {
        let (stream, _) = listener.accept().map_err(|source| ServeError::Io { what: "accept".into(), source })?;
        let reader = stream.try_clone().map_err(|source| ServeError::Io { what: "connection".into(), source })?;
        let (c, cfg) = (classifier.clone(), config.clone());
        std::thread::spawn(move || serve_connection(c, &cfg, reader, stream));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::RulesClassifier;

    fn h(c: &mut Connection, line: &str) -> Value {
        serde_json::from_str(&c.handle_line(line)).unwrap()
    }

    fn conn() -> Connection {
        Connection::new(SharedClassifier(Arc::new(RulesClassifier)), SessionConfig::default())
    }

    #[test]
    fn events_in_steps_out_and_bad_lines_answered() {
        let mut c = conn();
        let text = "Great! The flashlight is on our list. Next, I suggest a parachute. It can be a shelter.";
        let r = h(&mut c, &json!({"v":1,"id":"a","event":"robot_turn_started","t":0.0,"text":text}).to_string());
        assert_eq!(r["type"], "steps", "{r}");
        assert_eq!(r["id"], "a");
        assert_eq!(r["line"], 1);
        assert_eq!(r["steps"].as_array().unwrap().len(), 0);
        let r = h(&mut c, r#"{"event":"user_speech_started","t":3.6}"#);
        assert_eq!(r["steps"][0]["type"], "detected", "{r}");
        assert_eq!(r["steps"][0]["detected"], "overlap");
        let r = h(&mut c, r#"{"event":"asr_partial","t":3.8,"text":"luna"}"#);
        let actions: Vec<&str> = r["steps"].as_array().unwrap().iter().filter_map(|s| s["action"].as_str()).collect();
        assert_eq!(actions, ["pause_speech", "yield"], "{r}");
        for (line, code) in [
            ("{not json", "bad_json"),
            ("[1,2]", "not_an_object"),
            (r#"{"v":2,"event":"tick","t":5}"#, "bad_version"),
            (r#"{"event":"dance","t":5}"#, "unknown_event"),
            (r#"{"event":"tick"}"#, "bad_event"),
            (r#"{"event":"tick","t":"soon"}"#, "bad_event"),
            (r#"{"event":"tick","t":1.0}"#, "session"),
            (r#"{"op":"jump"}"#, "unknown_op"),
            (r#"{"op":"configure","config":{"hold_s":"x"}}"#, "bad_config"),
        ] {
            let r = h(&mut c, line);
            assert_eq!(r["type"], "error", "{line} -> {r}");
            assert_eq!(r["code"], code, "{line} -> {r}");
            assert_eq!(r["v"], 1);
        }
        assert!(h(&mut c, r#"{"event":"tick"}"#)["message"].as_str().unwrap().contains("missing field `t`"));
        // the session is still there and still at t = 3.8
        let r = h(&mut c, r#"{"event":"tick","t":4.0}"#);
        assert_eq!(r["type"], "steps", "{r}");
        assert_eq!(r["line"], 14);
    }

    #[test]
    fn long_lines_are_skipped_and_the_stream_goes_on() {
        let cfg = ServeConfig { max_line: 100, ..ServeConfig::default() };
        let big = format!("{{\"event\":\"tick\",\"t\":1,\"pad\":\"{}\"}}", "x".repeat(5000));
        let mut input = format!("{big}\n");
        input.push_str("{\"event\":\"tick\",\"t\":2}\r\n");
        input.push('\n');
        input.push_str("{\"event\":\"tick\",\"t\":3}");
        let mut out = Vec::new();
        let mut r = BufReader::with_capacity(64, input.as_bytes());
        let n = serve_stream(SharedClassifier(Arc::new(RulesClassifier)), &cfg, &mut r, &mut out).unwrap();
        assert_eq!(n, 4);
        let lines: Vec<Value> =
            String::from_utf8(out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 5);
        assert_eq!(lines[0]["type"], "ready");
        assert_eq!(lines[1]["code"], "too_long", "{}", lines[1]);
        assert!(lines[1]["message"].as_str().unwrap().contains(&format!("{} bytes", big.len())), "{}", lines[1]);
        assert_eq!(lines[2]["type"], "steps");
        assert_eq!(lines[3]["code"], "bad_json");
        assert_eq!((lines[4]["type"].as_str(), lines[4]["line"].as_u64()), (Some("steps"), Some(4)));
    }
}
