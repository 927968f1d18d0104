//! Training end to end on a tiny corpus: the loss falls, checkpoints carry config, pipeline
//! and optimiser state, resume continues, and the result generates BVH. Needs espeak-ng.

use persona_gestor::corpus::{CorpusSpec, write_corpus};
use persona_gestor::train::{TrainOptions, train};
use persona_gestor::model::{CancelToken, GestureModel, SamplerOptions};
use persona_gestor::model::audio::load_wav;
use persona_gestor::motion::{Bvh, MotionClip, MotionPipeline};

#[test]
fn tiny_training_learns_resumes_and_generates() {
    let root = std::env::temp_dir().join(format!("pg-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = root.join("corpus");
    let takes = write_corpus(&CorpusSpec { out: data.clone(), sentences: vec!["I have been waiting all morning. What took you so long?".into()], seed: 1 }).expect("corpus");
    let out = root.join("ckpt/tiny.safetensors");
    let mut opts = TrainOptions {
        data,
        out: out.clone(),
        preset: "tiny".into(),
        wavlm: None,
        window: 3.0,
        batch: 4,
        lr: 2e-3,
        warmup: 5,
        clip: 0.5,
        steps: 60,
        minutes: None,
        save_every: 30,
        mirror: false,
        resume: false,
        final_lr: Some(5e-4),
        min_snr_gamma: Some(5.0),
        focus: 0.5,
        seed: 3,
    };
    let device = burn::tensor::Device::flex();
    let first = train(&opts, &device).expect("train");
    assert_eq!(first.step, 60);
    let (l0, l1) = (first.losses[0].1, first.losses.last().expect("losses").1);
    assert!(l1 < 0.9 * l0, "loss {l0} → {l1}");
    for ext in ["json", "pipeline.json", "optim", "state.json", "loss.svg"] {
        assert!(out.with_extension(ext).exists(), "{ext} written");
    }
    opts.resume = true;
    opts.steps = 80;
    let second = train(&opts, &device).expect("resume");
    assert_eq!(second.step, 80);
    assert_eq!(second.losses[..first.losses.len()], first.losses[..], "history kept");
    assert!(second.losses.last().expect("loss").1 < l0);

    let model = GestureModel::load(&out, None, device).expect("load checkpoint");
    let pipe = MotionPipeline::load(&out.with_extension("pipeline.json")).expect("pipeline");
    let wave = load_wav(&takes[0].wav).expect("wav");
    let clip = model.generate(&wave, SamplerOptions::default(), 0, &CancelToken::new()).expect("generate");
    let motion = MotionClip::from_features(&pipe, &clip.data).expect("decode");
    let bvh = pipe.to_bvh(&motion.to_poses(Default::default()));
    let back = Bvh::parse(&bvh.to_text()).expect("BVH");
    assert_eq!(back.frames.len(), clip.frames);
    std::fs::remove_dir_all(&root).ok();
}
