//! Loading a tokenizer by hub id from a cache laid out as hf-hub lays it out, offline.
//! (One test in this file: it sets process environment variables.)

use bargein::features::lexical::{load_tokenizer, resolve_file};
use std::path::PathBuf;

#[test]
fn hub_id_resolves_from_the_cache_offline() {
    let home = std::env::temp_dir().join(format!("bargein-hf-{}", std::process::id()));
    let repo = home.join("hub").join("models--bargein--tiny");
    let commit = "0123456789abcdef0123456789abcdef01234567";
    let snap = repo.join("snapshots").join(commit);
    std::fs::create_dir_all(&snap).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs").join("main"), commit).unwrap();
    std::fs::write(repo.join("refs").join("v1"), commit).unwrap();
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/minilm-l6-tokenizer/tokenizer.json");
    std::fs::copy(&src, snap.join("tokenizer.json")).unwrap();
    std::env::set_var("HF_HOME", &home);
    std::env::set_var("HF_HUB_OFFLINE", "1");

    let tok = load_tokenizer("bargein/tiny").unwrap();
    assert_eq!(tok.token_to_id("[CLS]"), Some(101));
    assert_eq!(resolve_file("bargein/tiny@v1", "tokenizer.json").unwrap(), snap.join("tokenizer.json"));
    let err = resolve_file("bargein/tiny", "config.json").unwrap_err().to_string();
    assert!(err.contains("bargein/tiny") && err.contains("config.json") && err.contains("HF_HUB_OFFLINE"), "{err}");
    let err = resolve_file("bargein/absent", "tokenizer.json").unwrap_err().to_string();
    assert!(err.contains("bargein/absent"), "{err}");
    std::fs::remove_dir_all(&home).unwrap();
}
