//! The same line, seed and settings give the same clip, byte for byte: whatever the number of
//! threads the maths runs on, streamed or not, and from `generate` or from `bake`.

use std::path::{Path, PathBuf};
use std::process::Command;

fn cli(args: &[&std::ffi::OsStr], threads: Option<usize>) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_persona-gestor"));
    cmd.args(args);
    if let Some(n) = threads {
        cmd.env("RAYON_NUM_THREADS", n.to_string());
    }
    let out = cmd.output().expect("run the CLI");
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_line_is_the_same_clip_across_threads_streaming_and_the_bake() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("pg-determinism-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    let wav = dir.join("lines/mira_2.wav");
    std::fs::copy(root.join("assets/lines/mira_2.wav"), &wav).expect("copy");
    let generate = |name: &str, threads: Option<usize>, extra: &[&str]| -> PathBuf {
        let out = dir.join(name);
        let mut args: Vec<&std::ffi::OsStr> = vec!["generate".as_ref(), wav.as_os_str(), "--steps".as_ref(), "6".as_ref(), "--eta".as_ref(), "0.5".as_ref(), "--seed".as_ref(), "11".as_ref(), "--out".as_ref(), out.as_os_str()];
        args.extend(extra.iter().map(|s| std::ffi::OsStr::new(s)));
        cli(&args, threads);
        out
    };
    let read = |p: &Path| std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let one = read(&generate("t1.bvh", Some(1), &[]));
    for n in [2, 4] {
        assert!(read(&generate(&format!("t{n}.bvh"), Some(n), &[])) == one, "{n} threads give another clip than 1");
    }
    assert!(read(&generate("streamed.bvh", Some(2), &["--stream"])) == one, "the streamed clip differs");

    // The bake of the same line with the same seed and settings writes the same BVH.
    let list = dir.join("lines.json");
    std::fs::write(&list, r#"[{"path": "lines/mira_2.wav", "seed": 11, "steps": 6}]"#).expect("list");
    let out = dir.join("bake");
    cli(&["bake".as_ref(), list.as_os_str(), "--eta".as_ref(), "0.5".as_ref(), "--out".as_ref(), out.as_os_str()], None);
    assert!(read(&out.join("lines/mira_2.bvh")) == one, "the bake's BVH differs from generate's");
    std::fs::remove_dir_all(&dir).ok();
}
