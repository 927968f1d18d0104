//! The synthetic corpus: deterministic, in the BEAT layout, with beats on the speech, planted
//! feet, and styles that tell the personas apart. Needs espeak-ng (installed by .ci/run).
// Tests print what they measured, for the log of a failing run.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use persona_gestor::corpus::{CorpusSpec, PERSONAS, write_corpus};
use persona_gestor::model::audio::load_wav;
use persona_gestor::motion::contact::{ContactConfig, find_legs, skate_report};
use persona_gestor::motion::dataset::{DatasetLayout, scan_dataset};
use persona_gestor::motion::metrics::{beat_align, motion_beats};
use persona_gestor::motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor::motion::{Bvh, MotionPipeline, PipelineConfig};

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("pg-corpus-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn spec(out: std::path::PathBuf) -> CorpusSpec {
    let sentences = [
        "Listen carefully, because I am only going to explain this once, and then never again.",
        "Take the left path at the old oak, then follow the river all the way downstream to the mill.",
    ];
    CorpusSpec::new(out, sentences.iter().map(|s| (*s).to_owned()).collect(), 7, 0)
}

#[test]
fn a_second_session_adds_its_takes_beside_the_first() {
    let dir = tmp("sessions");
    let first = write_corpus(&CorpusSpec { sentences: vec!["Well met, traveller.".into()], ..spec(dir.clone()) })
        .expect("session 0");
    let more = CorpusSpec { sentences: vec!["Mind the dog.".into()], seed: 8, session: 1, ..spec(dir.clone()) };
    let second = write_corpus(&more).expect("session 1");
    write_corpus(&more).expect("session 1 again");
    assert!(
        second.iter().all(|t| t.wav.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains("_1_1_1."))),
        "session 1 in the names"
    );
    let csv = std::fs::read_to_string(dir.join("metadata.csv")).expect("csv");
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), first.len() + second.len(), "both sessions, each take once: {csv}");
    assert!(rows[..first.len()].iter().all(|r| r.contains("_0_1_1.wav")), "the first session's rows first: {csv}");
    let ds = scan_dataset(&dir).expect("scan");
    assert_eq!(ds.takes.len(), first.len() + second.len());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corpus_is_deterministic_paired_and_readable() {
    let (a, b) = (tmp("a"), tmp("b"));
    let takes = write_corpus(&spec(a.clone())).expect("corpus");
    write_corpus(&spec(b.clone())).expect("corpus again");
    assert_eq!(takes.len(), PERSONAS.len() * 2);
    for t in &takes {
        let rel = t.bvh.strip_prefix(&a).expect("inside");
        assert_eq!(
            std::fs::read(&t.bvh).expect("bvh"),
            std::fs::read(b.join(rel)).expect("bvh"),
            "{} differs between runs",
            rel.display()
        );
    }
    let ds = scan_dataset(&a).expect("scan");
    assert_eq!(ds.layout, DatasetLayout::Beat);
    assert_eq!(ds.takes.len(), takes.len());
    assert!(ds.takes.iter().all(|t| PERSONAS.iter().any(|p| Some(p.name.to_owned()) == t.speaker)));
    assert!(std::fs::read_to_string(a.join("metadata.csv")).expect("csv").lines().count() == takes.len() + 1);

    let bvhs: Vec<Bvh> = takes.iter().map(|t| Bvh::load(&t.bvh).expect("parse")).collect();
    let refs: Vec<&Bvh> = bvhs.iter().collect();
    let pipe = MotionPipeline::fit(PipelineConfig::default(), &refs).expect("pipeline fits");
    assert!(pipe.dim() > 60, "{} feature channels", pipe.dim());

    let mut right_share = Vec::new();
    let mut beat_scores = Vec::new();
    for (t, bvh) in takes.iter().zip(&bvhs) {
        let poses = pipe.target_poses(bvh);
        let legs = find_legs(&bvh.skeleton).expect("legs");
        let skate = skate_report(&bvh.skeleton, &poses, &legs, 20.0, &ContactConfig::default());
        let pos: Vec<Vec<_>> = poses.iter().map(|p| bvh.skeleton.forward_kinematics(p).positions).collect();
        let wave = load_wav(&t.wav).expect("wav");
        let onsets = detect_onsets(wave.samples(), 16_000, &OnsetConfig::default());
        let mb = motion_beats(&pos, 20.0);
        let ba = beat_align(&onsets, &mb, 0.15);
        // The same motion beats against onsets moved by ±0.2 s and ±0.3 s: the alignment must
        // be specific to the speech, not just dense motion beats.
        let ba_off = [-0.3, -0.2, 0.2, 0.3]
            .iter()
            .map(|d| beat_align(&onsets.iter().map(|t| t + d).collect::<Vec<_>>(), &mb, 0.15))
            .sum::<f64>()
            / 4.0;
        let speed = |name: &str| {
            let j = bvh.skeleton.index(name).expect("hand");
            pos.windows(2)
                .map(|w| {
                    let d = [w[1][j][0] - w[0][j][0], w[1][j][1] - w[0][j][1], w[1][j][2] - w[0][j][2]];
                    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
                })
                .sum::<f64>()
        };
        let (l, r) = (speed("LeftHand"), speed("RightHand"));
        right_share.push((t.persona.clone(), r / (l + r)));
        println!(
            "{}: {} frames, skate ratio {:.3}, contact {:.2}, BeatAlign {ba:.2} (onsets shifted: {ba_off:.2}), right-hand share {:.2}",
            t.bvh.display(),
            poses.len(),
            skate.ratio,
            skate.contact.iter().filter(|c| c[0] && c[1]).count() as f64 / poses.len() as f64,
            r / (l + r)
        );
        assert!(skate.ratio < 0.05, "{}: feet skate ({})", t.bvh.display(), skate.ratio);
        beat_scores.push((ba, ba_off));
    }
    let (ba, off): (f64, f64) = beat_scores.iter().fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    assert!(ba > 1.1 * off, "beats follow the speech: BeatAlign {ba} against {off} when shifted");
    // Handedness is a persona trait: ines (right-handed) against tomas (left-handed).
    let share = |n: &str| right_share.iter().filter(|(p, _)| p == n).map(|(_, s)| s).sum::<f64>() / 2.0;
    assert!(share("ines") > 0.6 && share("tomas") < 0.4, "ines {} tomas {}", share("ines"), share("tomas"));
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}
