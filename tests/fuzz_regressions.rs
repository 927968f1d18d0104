//! Replays the fuzz targets' seeds and every input a fuzzing run found (`fuzz/regressions/
//! <target>/`) through the same checks on stable: none may panic. Fuzzing itself is a manual
//! run with nightly (`cargo +nightly fuzz run <target>`; see docs/testing.md).

#[path = "../fuzz/checks.rs"]
mod checks;

use std::path::Path;

/// Replays `fuzz/seeds/<inputs>/` and `fuzz/regressions/<inputs>/` through `check`.
fn replay(target: &str, inputs: &str, check: fn(&[u8])) -> usize {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut n = 0;
    let mut dirs = vec![
        fuzz.join("seeds").join(inputs),
        fuzz.join("regressions").join(inputs),
        fuzz.join("regressions").join(target),
    ];
    dirs.dedup();
    for dir in dirs {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        let mut files: Vec<_> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect();
        files.sort();
        for f in files {
            let bytes = std::fs::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            if let Err(p) = std::panic::catch_unwind(|| check(&bytes)) {
                let why = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                    .unwrap_or_default();
                panic!("{target}: {} panics: {why}", f.display());
            }
            n += 1;
        }
    }
    n
}

#[test]
fn fuzz_seeds_and_regressions_replay_without_panics() {
    let counts = [
        ("wav", replay("wav", "wav", checks::wav)),
        // The plugin's clip loader reads the same files as the wav target.
        ("dialogue_clip", replay("dialogue_clip", "wav", checks::dialogue_clip)),
        ("bvh", replay("bvh", "bvh", checks::bvh)),
        ("safetensors", replay("safetensors", "safetensors", checks::safetensors)),
        ("torch", replay("torch", "torch", checks::torch)),
        ("json", replay("json", "json", checks::json)),
    ];
    for (target, n) in counts {
        assert!(n > 0, "no input replayed for {target}");
    }
}
