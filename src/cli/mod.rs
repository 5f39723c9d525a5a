//! Command-line front end: argument parsing (clap), output formatting and exit codes
//! (0 success, 2 bad input or usage, 1 internal failure). The library never sees clap.

mod commands;
mod extra;

use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "bargein",
    version,
    about = "Interruption handling for conversational robots: detect, classify, decide."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq, Eq)]
pub enum ClassifierKind {
    /// The transparent rule-based classifier.
    Rules,
    /// The distilled student transformer (--model: a directory, default models/default, or a
    /// hub id org/name[@revision]).
    Student,
    /// The LLM alone (BARGEIN_LLM_URL, BARGEIN_LLM_MODEL, BARGEIN_LLM_API_KEY / OPENAI_API_KEY).
    Llm,
    /// The student, and the LLM when the student's confidence is below --fallback-below (the
    /// model's own threshold by default); without an LLM configured, the student alone.
    Cascade,
}

#[derive(clap::Args, Debug, Clone)]
pub struct LlmArgs {
    /// Cascade: ask the LLM when the student's calibrated confidence is below this (0-1;
    /// 1.0 = always). Default: `fallback_below` of the model's config.json.
    #[arg(long)]
    pub fallback_below: Option<f64>,
    /// Deadline of one LLM classification, milliseconds (retries included); past it the
    /// student's answer stands.
    #[arg(long, default_value_t = 800)]
    pub llm_deadline_ms: u64,
}

#[derive(clap::Args, Debug, Clone)]
pub struct RuleArgs {
    /// The robot's name, a wakeword (repeat for several; default Luna).
    #[arg(long = "robot-name")]
    pub robot_names: Vec<String>,
    /// Less planned speech left than this (seconds) and the robot just finishes.
    #[arg(long, default_value_t = 2.0)]
    pub finish_up: f64,
    /// Ignore overlaps earlier than this in the robot's turn (seconds; 0 disables).
    #[arg(long, default_value_t = 1.0)]
    pub min_elapsed: f64,
    /// Speaking rate for estimating said words and remaining time (words per second).
    #[arg(long, default_value_t = 3.0)]
    pub words_per_s: f64,
    /// Further wakewords besides the robot's name and "stop" (repeat for several), such as
    /// common ASR spellings of the name.
    #[arg(long = "wakeword")]
    pub wakewords: Vec<String>,
    /// Agreement of at most this many words is a backchannel (continue).
    #[arg(long, default_value_t = 2)]
    pub backchannel_max_words: usize,
    /// Disruptive interruptions earlier than this (seconds) get ack-and-wrap-up.
    #[arg(long, default_value_t = 5.0)]
    pub wrap_up_before: f64,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Decide one interruption.
    Classify {
        /// The robot's full planned utterance.
        #[arg(long)]
        robot_text: String,
        /// Seconds into the robot's turn when the user started speaking.
        #[arg(long)]
        elapsed: f64,
        /// What the user said (ASR transcript).
        #[arg(long)]
        user_text: String,
        /// Words of the robot text already spoken (estimated from the rate when absent).
        #[arg(long)]
        said_words: Option<usize>,
        /// Planned robot speech left in seconds (estimated when absent).
        #[arg(long)]
        remaining: Option<f64>,
        /// Short description of the setting.
        #[arg(long, default_value = "")]
        context: String,
        /// WAV with the user's overlapping speech (any rate; the acoustic tokens of the student).
        #[arg(long)]
        audio: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = ClassifierKind::Student)]
        classifier: ClassifierKind,
        /// Student model directory.
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[command(flatten)]
        rules: RuleArgs,
        #[command(flatten)]
        llm: LlmArgs,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Score a classifier on a labelled case file.
    Eval {
        /// JSONL case file.
        #[arg(long)]
        data: PathBuf,
        /// Score under seeded synthetic ASR noise at this word error rate (0-1, e.g. 0.15).
        #[arg(long, default_value_t = 0.0)]
        noise: f64,
        #[arg(long, default_value_t = 1)]
        noise_seed: u64,
        /// Render manifest(s) (`rendered.jsonl` from `bargein render`): the classifier gets the
        /// acoustic summary of each case found there (text only without).
        #[arg(long)]
        audio: Vec<PathBuf>,
        #[arg(long, value_enum, default_value_t = ClassifierKind::Student)]
        classifier: ClassifierKind,
        /// Student model directory.
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[command(flatten)]
        rules: RuleArgs,
        #[command(flatten)]
        llm: LlmArgs,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Also write one JSON line per case (id, label, predicted, probs, strategy,
        /// classified_by) to this file, for error analysis.
        #[arg(long)]
        predictions: Option<PathBuf>,
    },
    /// Train the student model (config in training/NAME.toml).
    Train {
        #[arg(long, default_value = "training/default.toml")]
        config: PathBuf,
        #[arg(long, default_value = "models/default")]
        out: PathBuf,
        /// Do not train: redraw the plots of the trained model in --out (learning curves from its
        /// metrics.json, dev confusion from the saved model).
        #[arg(long)]
        plots_only: bool,
        /// Do not train the transformer: (re)train the linear companion of the student in --out
        /// (the config's training and dev cases), fit its weight and the temperature on dev, and
        /// rewrite the model card and metrics.json.
        #[arg(long, conflicts_with = "plots_only")]
        wide_only: bool,
    },
    /// Synthesise the user utterances of a case file as WAVs (espeak-ng), with robot crosstalk
    /// and noise, and record the true speech onsets.
    Render {
        /// JSONL case file.
        #[arg(long)]
        data: PathBuf,
        /// Output folder: WAVs, rendered.jsonl (cases with `audio` and `render`), negatives.jsonl.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Render only the first N cases.
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Also render N robot-only and N noise-only clips (for false-onset rates).
        #[arg(long, default_value_t = 0)]
        negatives: usize,
        /// Length of each negative clip, seconds.
        #[arg(long, default_value_t = 30.0)]
        negative_seconds: f64,
        /// SNR of the negative clips, dB.
        #[arg(long, default_value_t = 10.0)]
        negative_snr: f32,
    },
    /// Score the VAD's overlap onsets on rendered audio (see `render`).
    EvalVad {
        /// rendered.jsonl from `render`.
        #[arg(long)]
        data: PathBuf,
        /// negatives.jsonl from `render --negatives`.
        #[arg(long)]
        negatives: Option<PathBuf>,
        /// VAD settings as JSON, over the defaults (e.g. '{"margin_db": 7}').
        #[arg(long)]
        vad: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Latency of one decision with and without audio, per stage, and throughput (single thread).
    Bench {
        /// The audio clip of the audio decision (about 2 s).
        #[arg(long, default_value = "tests/fixtures/audio/fx-03.wav")]
        audio: PathBuf,
        /// Case file whose cases are the queries.
        #[arg(long, default_value = "tests/fixtures/cases.jsonl")]
        data: PathBuf,
        /// Tokenizer folder.
        #[arg(long, default_value = "models/minilm-l6-tokenizer")]
        tokenizer: String,
        #[arg(long, default_value_t = 300)]
        iterations: usize,
        #[arg(long, value_enum, default_value_t = ClassifierKind::Student)]
        classifier: ClassifierKind,
        /// Student model directory.
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        /// The MiniLM-L6 reference timed in the same run: a fine-tuned reference directory
        /// (`bargein train --config training/minilm-ref.toml`) or the pretrained all-MiniLM-L6-v2
        /// folder (training/fetch_minilm.sh; same timing); skipped, with a note, when absent.
        #[arg(long, default_value = "data/cache/all-minilm-l6-v2")]
        reference: PathBuf,
        /// Decisions timed for the reference.
        #[arg(long, default_value_t = 100)]
        reference_iterations: usize,
        #[arg(long)]
        json: bool,
    },
    /// Export a model directory for other runtimes (ONNX graph + feature recipe, or a clean
    /// safetensors copy).
    Export {
        /// Student model directory or hub id (org/name[@revision]).
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, value_parser = ["onnx", "safetensors"])]
        format: String,
        /// Output folder (created if needed).
        #[arg(long)]
        out: PathBuf,
    },
    /// Run a session behind a JSON Lines protocol (events in, actions out); see README.md.
    Serve {
        #[command(flatten)]
        listen: ServeArgs,
        #[arg(long, value_enum, default_value_t = ClassifierKind::Student)]
        classifier: ClassifierKind,
        /// Student model directory or hub id (org/name[@revision]).
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[command(flatten)]
        llm: LlmArgs,
    },
    /// Replay a scripted conversation and print the timeline.
    Simulate {
        /// Script file (JSON), e.g. data/sessions/desert-survival.json.
        file: PathBuf,
        /// One JSON object per line instead of the readable timeline.
        #[arg(long)]
        json: bool,
        /// Print the robot's and user's events too, not only detections, decisions and actions.
        #[arg(long)]
        events: bool,
        #[arg(long, value_enum, default_value_t = ClassifierKind::Student)]
        classifier: ClassifierKind,
        /// Student model directory.
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[command(flatten)]
        llm: LlmArgs,
    },
    /// Label a case file with the LLM teacher (prompts/classify.md; endpoint from
    /// BARGEIN_LLM_URL / BARGEIN_LLM_MODEL / BARGEIN_LLM_API_KEY). Resumable: finished labels
    /// are kept in OUT.cache.jsonl and never asked again.
    Label {
        /// JSONL case file to label.
        #[arg(long)]
        data: PathBuf,
        /// Labelled JSONL output (written atomically at the end).
        #[arg(long)]
        out: PathBuf,
        /// Requests in flight at once.
        #[arg(long, default_value_t = 4)]
        concurrency: usize,
        /// Deadline of each request, milliseconds (retries included).
        #[arg(long, default_value_t = 30000)]
        deadline_ms: u64,
        /// The append-only label cache (default OUT.cache.jsonl).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// Print the summary as one JSON object.
        #[arg(long)]
        json: bool,
    },
}

/// Where `serve` listens.
#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    /// Listen on this TCP address (e.g. 127.0.0.1:7878; port 0 picks one) instead of stdin/stdout.
    #[arg(long, conflicts_with = "unix")]
    pub tcp: Option<String>,
    /// Listen on this Unix socket path instead of stdin/stdout.
    #[arg(long)]
    pub unix: Option<PathBuf>,
    /// Session settings (JSON file, the `config` object of a session script).
    #[arg(long)]
    pub session_config: Option<PathBuf>,
    /// Longest accepted request line, bytes.
    #[arg(long, default_value_t = bargein::serve::DEFAULT_MAX_LINE)]
    pub max_line_bytes: usize,
}

/// An error with its exit code.
pub struct Failure {
    pub code: i32,
    pub error: anyhow::Error,
}

/// Bad input or usage: exit code 2.
pub fn bad(error: impl Into<anyhow::Error>) -> Failure {
    Failure { code: 2, error: error.into() }
}

/// Internal failure: exit code 1.
pub fn internal(error: impl Into<anyhow::Error>) -> Failure {
    Failure { code: 1, error: error.into() }
}

pub fn run() -> i32 {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return code;
        }
    };
    match commands::dispatch(cli.command) {
        Ok(()) => 0,
        Err(f) => {
            eprintln!("bargein: error: {:#}", f.error);
            f.code
        }
    }
}
