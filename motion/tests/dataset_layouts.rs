//! The dataset reader on tiny folders laid out like Trinity, ZEGGS and BEAT.

use std::path::{Path, PathBuf};

use persona_gestor_motion::dataset::{DatasetLayout, scan_dataset};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pg-ds-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp");
    d
}

fn touch(root: &Path, rel: &str) {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().expect("parent")).expect("dirs");
    std::fs::write(p, b"x").expect("write");
}

#[test]
fn trinity_pairs_across_audio_and_motion_folders() {
    let d = tmp("trinity");
    for i in 1..=3 {
        touch(&d, &format!("Audio/Recording_00{i}.wav"));
        touch(&d, &format!("Motion/Recording_00{i}.bvh"));
    }
    touch(&d, "Audio/Recording_009.wav");
    let ds = scan_dataset(&d).expect("scan");
    assert_eq!(ds.layout, DatasetLayout::Trinity);
    assert_eq!(ds.takes.len(), 3);
    assert_eq!(ds.takes[0].id, "Recording_001");
    assert!(
        ds.takes[0].wav.ends_with("Audio/Recording_001.wav") && ds.takes[0].bvh.ends_with("Motion/Recording_001.bvh")
    );
    assert_eq!(ds.unpaired.len(), 1);
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn zeggs_styles_and_beat_speakers() {
    let d = tmp("zeggs");
    for s in ["001_Neutral_0_x_1_0", "012_Happy_1_x_1_0", "020_Sad_0_mirror_x_1_0"] {
        touch(&d, &format!("clean/{s}.wav"));
        touch(&d, &format!("clean/{s}.bvh"));
    }
    let ds = scan_dataset(&d).expect("scan");
    assert_eq!(ds.layout, DatasetLayout::Zeggs);
    let styles: Vec<_> = ds.takes.iter().map(|t| t.style.clone().unwrap_or_default()).collect();
    assert_eq!(styles, ["Neutral", "Happy", "Sad"]);
    std::fs::remove_dir_all(&d).ok();

    let d = tmp("beat");
    for s in ["1/1_wayne_0_1_1", "1/1_wayne_0_2_2", "2/2_scott_0_1_1"] {
        touch(&d, &format!("{s}.wav"));
        touch(&d, &format!("{s}.bvh"));
    }
    touch(&d, "2/2_scott_0_1_1.json");
    let ds = scan_dataset(&d).expect("scan");
    assert_eq!(ds.layout, DatasetLayout::Beat);
    let speakers: Vec<_> = ds.takes.iter().map(|t| t.speaker.clone().unwrap_or_default()).collect();
    assert_eq!(speakers, ["wayne", "wayne", "scott"]);
    assert!(ds.unpaired.is_empty());
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn empty_or_unpaired_folders_are_errors() {
    let d = tmp("empty");
    assert!(scan_dataset(&d).is_err());
    touch(&d, "a.wav");
    touch(&d, "b.bvh");
    assert!(scan_dataset(&d).is_err());
    assert!(scan_dataset(&d.join("missing")).is_err());
    std::fs::remove_dir_all(&d).ok();
}
