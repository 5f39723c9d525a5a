//! The `export` and `serve` subcommands.

use super::{bad, internal, Failure, ServeArgs};
use anyhow::anyhow;
use bargein::classify::Classifier;
use bargein::export::{export as run_export, ExportError, Format};
use bargein::serve::{serve_stream, ServeConfig, SharedClassifier};
use std::path::Path;
use std::sync::Arc;

pub fn export(model: &Path, format: &str, out: &Path) -> Result<(), Failure> {
    let format: Format = format.parse().map_err(|e: String| bad(anyhow!(e)))?;
    let dir = bargein::classify::student::hub::resolve_model_dir(&model.to_string_lossy()).map_err(bad)?;
    let done = run_export(&dir, format, out).map_err(|e| match e {
        ExportError::Model(_) => bad(e),
        other => internal(other),
    })?;
    for f in &done.files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

pub fn serve(args: &ServeArgs, classifier: Box<dyn Classifier>, model: &Path) -> Result<(), Failure> {
    let llm = bargein::llm::LlmClient::from_env().map_err(bad)?.map(Arc::new);
    let mut config =
        ServeConfig { max_line: args.max_line_bytes, model: model.display().to_string(), llm, ..Default::default() };
    if let Some(p) = &args.session_config {
        let text = std::fs::read_to_string(p).map_err(|e| bad(anyhow!("{}: {e}", p.display())))?;
        config.session =
            serde_json::from_str(&text).map_err(|e| bad(anyhow!("{}: not a session config: {e}", p.display())))?;
    }
    if args.max_line_bytes == 0 {
        return Err(bad(anyhow!("--max-line-bytes must be at least 1")));
    }
    let shared = SharedClassifier(Arc::from(classifier));
    if let Some(addr) = &args.tcp {
        let listener = std::net::TcpListener::bind(addr).map_err(|e| bad(anyhow!("--tcp {addr}: {e}")))?;
        let local = listener.local_addr().map_err(internal)?;
        println!(
            "{}",
            serde_json::json!({"v": bargein::serve::PROTOCOL_VERSION, "type": "listening", "tcp": local.to_string()})
        );
        return bargein::serve::serve_tcp(listener, shared, config).map_err(internal);
    }
    if let Some(path) = &args.unix {
        #[cfg(unix)]
        {
            let listener = std::os::unix::net::UnixListener::bind(path)
                .map_err(|e| bad(anyhow!("--unix {}: {e}", path.display())))?;
            println!(
                "{}",
                serde_json::json!({"v": bargein::serve::PROTOCOL_VERSION, "type": "listening", "unix": path.display().to_string()})
            );
            return bargein::serve::serve_unix(listener, shared, config).map_err(internal);
        }
        #[cfg(not(unix))]
        return Err(bad(anyhow!("--unix {}: Unix sockets are not available here", path.display())));
    }
    let stdin = std::io::stdin();
    let mut input = std::io::BufReader::with_capacity(1 << 16, stdin.lock());
    serve_stream(shared, &config, &mut input, std::io::stdout().lock()).map_err(internal)?;
    Ok(())
}
