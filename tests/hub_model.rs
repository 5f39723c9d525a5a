//! `--model org/name[@revision]`: a student model found in a hub cache laid out as hf-hub lays
//! it out (`models--org--name/snapshots/<commit>/...`, `refs/<name>`), through `HF_HUB_CACHE` or
//! `HF_HOME`, offline; a local directory of that name wins. Environment variables are set only
//! on child processes.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

const COMMIT: &str = "89abcdef0123456789abcdef0123456789abcdef";

/// A hub cache at `cache` holding models/default as `bargein/student` (refs main and v1).
fn lay_out_cache(cache: &Path) {
    let repo = cache.join("models--bargein--student");
    let snap = repo.join("snapshots").join(COMMIT);
    std::fs::create_dir_all(&snap).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), COMMIT).unwrap();
    std::fs::write(repo.join("refs/v1"), COMMIT).unwrap();
    // the linear companion's files too: the shipped default has one, so its config names them
    for f in ["config.json", "tokenizer.json", "model.safetensors", "wide.json", "wide.safetensors"] {
        std::fs::copy(root().join("models/default").join(f), snap.join(f)).unwrap();
    }
}

fn classify(model: &str, cwd: &Path, env: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_bargein"));
    c.args([
        "classify",
        "--robot-text",
        "Next, I suggest the parachute. It can serve as a shelter and a signal for rescuers.",
    ])
    .args(["--elapsed", "2.5", "--user-text", "what do you mean by signal", "--json", "--model", model])
    .current_dir(cwd)
    .env_remove("HF_HOME")
    .env_remove("HF_HUB_CACHE")
    .env("HF_HUB_OFFLINE", "1");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

fn probs(out: &Output) -> Value {
    assert!(out.status.success(), "classify failed: {}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["decided_by"], "student", "{v}");
    v["probs"].clone()
}

#[test]
fn hub_ids_load_from_the_cache_offline_and_local_dirs_win() {
    let tmp = std::env::temp_dir().join(format!("bargein-hubmodel-{}", std::process::id()));
    let cache = tmp.join("cache");
    lay_out_cache(&cache);
    let reference = probs(&classify(root().join("models/default").to_str().unwrap(), &root(), &[]));

    // HF_HUB_CACHE, by id and by id@revision
    for id in ["bargein/student", "bargein/student@v1", &format!("bargein/student@{COMMIT}")] {
        let out = classify(id, &tmp, &[("HF_HUB_CACHE", &cache)]);
        assert_eq!(probs(&out), reference, "{id}");
    }
    // HF_HOME (the cache is HF_HOME/hub)
    let home = tmp.join("home");
    lay_out_cache(&home.join("hub"));
    assert_eq!(probs(&classify("bargein/student", &tmp, &[("HF_HOME", &home)])), reference);

    // the library call, same resolution
    let dir = {
        let out = Command::new(env!("CARGO_BIN_EXE_bargein"))
            .args(["export", "--model", "bargein/student@v1", "--format", "safetensors", "--out"])
            .arg(tmp.join("exported"))
            .env("HF_HUB_CACHE", &cache)
            .env("HF_HUB_OFFLINE", "1")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        tmp.join("exported")
    };
    assert!(dir.join("model.safetensors").is_file());

    // offline and not cached: a clear error naming the model and the file, exit 2
    let out = classify("bargein/absent", &tmp, &[("HF_HUB_CACHE", &cache)]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bargein/absent") && err.contains("config.json") && err.contains("HF_HUB_OFFLINE"), "{err}");
    let out = classify("bargein/student@v9", &tmp, &[("HF_HUB_CACHE", &cache)]);
    assert_eq!(out.status.code(), Some(2), "an unknown revision is not in the cache");

    // a local directory named like the id wins over the cache: a broken local copy is an error
    // about the local file, not a silent fallback to the cache
    let local = tmp.join("bargein/student");
    std::fs::create_dir_all(&local).unwrap();
    std::fs::write(local.join("config.json"), "{broken").unwrap();
    let out = classify("bargein/student", &tmp, &[("HF_HUB_CACHE", &cache)]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bargein/student/config.json"), "{err}");
    std::fs::remove_dir_all(&tmp).unwrap();
}

/// A minimal hub over loopback HTTP: answers `GET /{repo}/resolve/{rev}/{file}` with the
/// headers hf-hub reads (`etag`, `x-repo-commit`, `Content-Range` for range requests) and the
/// bytes of `models/default/{file}`; counts the requests.
fn loopback_hub(commit: &'static str) -> (String, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use std::io::{BufRead, BufReader, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = format!("http://{}", listener.local_addr().unwrap());
    let count = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let seen = count.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let mut r = BufReader::new(stream.try_clone().unwrap());
            let mut request = String::new();
            r.read_line(&mut request).unwrap();
            let mut range = None;
            loop {
                let mut h = String::new();
                if r.read_line(&mut h).unwrap() == 0 || h.trim().is_empty() {
                    break;
                }
                if let Some(v) = h.to_ascii_lowercase().strip_prefix("range:") {
                    range = Some(v.trim().trim_start_matches("bytes=").to_string());
                }
            }
            let path = request.split_whitespace().nth(1).unwrap_or("").to_string();
            let file =
                path.strip_prefix("/bargein/served/resolve/main/").map(|f| root().join("models/default").join(f));
            let response = match file.filter(|f| f.is_file()) {
                None => b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n".to_vec(),
                Some(f) => {
                    let bytes = std::fs::read(&f).unwrap();
                    let (start, end) = match range.as_deref().and_then(|r| r.split_once('-')) {
                        Some((a, "")) => (a.parse().unwrap(), bytes.len() - 1),
                        Some((a, b)) => (a.parse().unwrap(), b.parse::<usize>().unwrap()),
                        None => (0, bytes.len() - 1),
                    };
                    let body = &bytes[start..=end];
                    let mut head = format!(
                        "HTTP/1.1 206 Partial Content\r\nContent-Length: {}\r\nContent-Range: bytes {start}-{end}/{}\r\n\
                         etag: \"etag-{}-{}\"\r\nx-repo-commit: {commit}\r\nConnection: close\r\n\r\n",
                        body.len(),
                        bytes.len(),
                        f.file_name().unwrap().to_string_lossy().replace('.', "-"),
                        bytes.len()
                    )
                    .into_bytes();
                    head.extend_from_slice(body);
                    head
                }
            };
            let _ = stream.write_all(&response);
        }
    });
    (addr, count)
}

#[test]
fn hub_ids_download_into_the_standard_cache_then_work_offline() {
    let tmp = std::env::temp_dir().join(format!("bargein-hubdl-{}", std::process::id()));
    let cache = tmp.join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    let (endpoint, requests) = loopback_hub(COMMIT);
    let reference = probs(&classify(root().join("models/default").to_str().unwrap(), &root(), &[]));
    let online = |model: &str| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_bargein"));
        c.args([
            "classify",
            "--robot-text",
            "Next, I suggest the parachute. It can serve as a shelter and a signal for rescuers.",
        ])
        .args(["--elapsed", "2.5", "--user-text", "what do you mean by signal", "--json", "--model", model])
        .current_dir(&tmp)
        .env_remove("HF_HOME")
        .env_remove("HF_HUB_OFFLINE")
        .env("HF_HUB_CACHE", &cache)
        .env("HF_ENDPOINT", &endpoint)
        .env("NO_PROXY", "127.0.0.1")
        .env("no_proxy", "127.0.0.1");
        for v in ["HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy"] {
            c.env_remove(v);
        }
        c.output().unwrap()
    };
    assert_eq!(probs(&online("bargein/served")), reference);
    let fetched = requests.load(std::sync::atomic::Ordering::SeqCst);
    assert!(
        fetched >= 10,
        "five files (the linear companion's two as well), each a metadata and a body request: {fetched}"
    );
    // laid out as hf-hub (and the Python huggingface_hub) lay it out
    let repo = cache.join("models--bargein--served");
    assert_eq!(std::fs::read_to_string(repo.join("refs/main")).unwrap().trim(), COMMIT);
    for f in ["config.json", "tokenizer.json", "model.safetensors", "wide.json", "wide.safetensors"] {
        let p = repo.join("snapshots").join(COMMIT).join(f);
        assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(root().join("models/default").join(f)).unwrap(), "{f}");
    }
    // a second load is served from the cache: no new requests
    assert_eq!(probs(&online("bargein/served")), reference);
    assert_eq!(requests.load(std::sync::atomic::Ordering::SeqCst), fetched);
    // and offline, by the commit too
    assert_eq!(probs(&classify(&format!("bargein/served@{COMMIT}"), &tmp, &[("HF_HUB_CACHE", &cache)])), reference);
    // a repo the hub does not have: a clear error naming it
    let out = online("bargein/missing");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bargein/missing") && err.contains("config.json"), "{err}");
    std::fs::remove_dir_all(&tmp).unwrap();
}
