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
    for f in ["config.json", "tokenizer.json", "model.safetensors"] {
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
