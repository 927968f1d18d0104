//! The FGD feature space: the autoencoder learns, and its FGD ranks motion sensibly.
// Tests print what they measured, for the log of a failing run.
#![allow(clippy::print_stdout, clippy::print_stderr)]

mod common;

use persona_gestor_model::fgd::{FgdConfig, FgdEvaluator};
use persona_gestor_model::noise::Xoshiro;

const W: usize = 24;
const D: usize = 6;

/// Windows of smooth gesture-like motion: per channel a sinusoid of 0.5–1.5 Hz at 20 fps, plus
/// optional jitter.
fn windows(n: usize, seed: u64, jitter: f64) -> Vec<Vec<f32>> {
    let mut r = Xoshiro::new(seed);
    (0..n)
        .map(|_| {
            let params: Vec<(f64, f64, f64)> =
                (0..D).map(|_| (0.5 + r.uniform(), r.uniform() * std::f64::consts::TAU, 0.5 + r.uniform())).collect();
            (0..W)
                .flat_map(|t| params.iter().map(move |&(f, ph, a)| (t, f, ph, a)).collect::<Vec<_>>())
                .map(|(t, f, ph, a)| (a * (2.0 * std::f64::consts::PI * f * t as f64 / 20.0 + ph).sin()) as f32)
                .map(|v| v + (jitter * r.normal()) as f32)
                .collect()
        })
        .collect()
}

#[test]
fn fgd_ranks_jitter_and_survives_save_load() {
    let device = common::device();
    let train = windows(512, 1, 0.0);
    let cfg = FgdConfig { epochs: 30, ..FgdConfig::new(W, D) };
    let (eval, curve) = FgdEvaluator::train(cfg, &train, &device).expect("train");
    assert!(curve.last().expect("epochs") < &(0.7 * curve[0]), "loss curve {curve:?}");
    let real = windows(1500, 2, 0.0);
    let same = windows(1500, 3, 0.0);
    let jittery = windows(1500, 4, 0.5);
    let identical = eval.fgd(&real, &real).expect("fgd");
    let close = eval.fgd(&real, &same).expect("fgd");
    let far = eval.fgd(&real, &jittery).expect("fgd");
    println!("FGD identical {identical:.4}, same distribution {close:.4}, jittered {far:.4}");
    assert!(identical < 1e-6);
    assert!(far > 3.0 * close, "jitter {far} vs same {close}");

    let path = std::env::temp_dir().join(format!("pg-fgd-{}.safetensors", std::process::id()));
    eval.save(&path).expect("save");
    let back = FgdEvaluator::load(&path, &device).expect("load");
    let (a, b) = (eval.embed(&real[..5]).expect("embed"), back.embed(&real[..5]).expect("embed"));
    assert_eq!(a, b);
    std::fs::remove_file(&path).ok();
    std::fs::remove_file(path.with_extension("json")).ok();
}
