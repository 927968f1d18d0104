//! The plugin's model engine drives the authors' released network like the demo model: audio
//! in, a clip on the pipeline's skeleton out, with progress reported per denoising step. Uses
//! the released parity fixture (tiny width, 9 channels) with a zero-weight WavLM of its width.

use std::path::PathBuf;
use std::sync::atomic::Ordering;

use std::sync::Arc;

use bevy_persona_gestor::DialogueClip;
use bevy_persona_gestor::{EngineRequest, GestureEngine, JobProgress, LineChunk, ModelEngine};
use persona_gestor_model::ChunkPlan;
use persona_gestor_model::audio::Pcm;
use persona_gestor_model::released::{ReleasedCheckpoint, ReleasedModel};
use persona_gestor_model::wavlm::{WavLm, WavLmConfig};
use persona_gestor_motion::{Bvh, MotionPipeline, PymoExport, Skeleton};

fn released_dir() -> PathBuf {
    std::env::var_os("PERSONA_GESTOR_RELEASED_FIXTURES")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures/released"), PathBuf::from)
}

/// A 9-channel pipeline on the canonical skeleton: root height, velocity and yaw rate, the root
/// and Spine exp maps with Spine's gamma held constant, as the export script would describe it.
fn nine_channel_pipeline() -> MotionPipeline {
    let skeleton = Skeleton::canonical_humanoid(false);
    let hierarchy = Bvh::from_poses(skeleton.clone(), &[skeleton.rest_pose()], 0.05).to_text();
    let feature_columns: Vec<String> = [
        "Hips_Yposition",
        "Hips_dXposition",
        "Hips_dZposition",
        "Hips_dYrotation",
        "Hips_alpha",
        "Hips_beta",
        "Hips_gamma",
        "Spine_alpha",
        "Spine_beta",
    ]
    .map(String::from)
    .to_vec();
    let mut scaler_mean = vec![0.0; 9];
    scaler_mean[0] = skeleton.rest_pose().root_position()[1];
    let export = PymoExport {
        fps: 20.0,
        mirror: true,
        hierarchy,
        feature_columns,
        constants: vec![("Spine_gamma".into(), 0.0)],
        scaler_mean,
        scaler_scale: vec![0.02; 9],
    };
    MotionPipeline::from_pymo(&export).expect("pipeline")
}

/// The fixture network with a zero-weight WavLM of its width (24) and the 12 layers it reads.
fn released_model(device: &burn::tensor::Device) -> ReleasedModel {
    let ckpt = ReleasedCheckpoint::open(&released_dir().join("weights.safetensors"), device).expect("released fixture");
    let config = WavLmConfig {
        hidden_size: 24,
        num_hidden_layers: 12,
        num_attention_heads: 4,
        intermediate_size: 48,
        conv_dim: vec![8; 7],
        num_conv_pos_embedding_groups: 4,
        ..WavLmConfig::large()
    };
    ReleasedModel::new(ckpt, WavLm::zeros(config, device).expect("WavLM"), None, device.clone()).expect("model")
}

#[test]
fn model_engine_runs_a_released_checkpoint() {
    let device = burn::tensor::Device::flex();
    let model = released_model(&device);
    let engine = ModelEngine::new(model, nine_channel_pipeline()).expect("engine");
    let samples: Vec<f32> = (0..48_000).map(|i| (i as f32 * 0.02).sin() * 0.2).collect();
    let audio =
        Arc::new(DialogueClip::from_pcm(Pcm { interleaved: samples, channels: 1, sample_rate: 16_000 }).expect("clip"));
    let request = EngineRequest {
        audio,
        seed: 1,
        steps: 4,
        grid: Some(persona_gestor_model::schedule::TimestepGrid::Strided),
        eta: 0.0,
        foot_lock: false,
        chunks: ChunkPlan::default(),
        cues: std::sync::Arc::new([]),
        word_times: None,
        settle_pauses: true,
    };
    let progress = JobProgress::default();
    let mut chunks: Vec<LineChunk> = Vec::new();
    let mut line = engine.start(&request).expect("starts");
    while let Some(c) = line.next_chunk(&progress).expect("generates") {
        chunks.push(c);
    }
    // The released family samples its 20 s window whole, then hands it out in the plan's chunks.
    assert_eq!(chunks.iter().map(|c| c.frames.len()).sum::<usize>(), 60, "3 s at 20 fps");
    assert!(chunks.len() > 1 && chunks.iter().all(|c| c.total_frames == 60));
    assert_eq!(progress.steps_done.load(Ordering::Relaxed), 4);
    assert_eq!(engine.skeleton().len(), Skeleton::canonical_humanoid(false).len());
    // A pipeline of another width is refused up front.
    let model = released_model(&device);
    let mut wrong = nine_channel_pipeline();
    wrong.kept.pop();
    wrong.mean.pop();
    wrong.std.pop();
    assert!(ModelEngine::new(model, wrong).is_err());
}

#[test]
fn released_lines_that_arrive_together_run_as_one_batch_with_the_clips_they_get_alone() {
    let device = burn::tensor::Device::flex();
    let engine = ModelEngine::new(released_model(&device), nine_channel_pipeline()).expect("engine");
    let request = |seconds: usize, f: f32, seed: u64| {
        let samples: Vec<f32> = (0..seconds * 16_000).map(|i| (i as f32 * f).sin() * 0.2).collect();
        let audio = Arc::new(
            DialogueClip::from_pcm(Pcm { interleaved: samples, channels: 1, sample_rate: 16_000 }).expect("clip"),
        );
        EngineRequest {
            audio,
            seed,
            steps: 3,
            grid: Some(persona_gestor_model::schedule::TimestepGrid::Strided),
            eta: 0.3,
            foot_lock: false,
            chunks: ChunkPlan::default(),
            cues: std::sync::Arc::new([]),
            word_times: None,
            settle_pauses: true,
        }
    };
    // A line of two windows beside one of a single window.
    let requests = [request(23, 0.02, 1), request(3, 0.011, 2)];
    let alone: Vec<Vec<persona_gestor_motion::ClipFrame>> = requests
        .iter()
        .map(|r| {
            let progress = JobProgress::default();
            let mut line = engine.start(r).expect("starts");
            let mut frames = Vec::new();
            while let Some(c) = line.next_chunk(&progress).expect("generates") {
                frames.extend(c.frames);
            }
            frames
        })
        .collect();
    assert_eq!(alone.iter().map(Vec::len).collect::<Vec<_>>(), [460, 60]);
    let mut batch = engine.start_batch(&requests).expect("the released family batches").expect("starts");
    assert_eq!(batch.total_frames(), [460, 60]);
    let progress = [JobProgress::default(), JobProgress::default()];
    let refs: Vec<&JobProgress> = progress.iter().collect();
    let mut got = vec![Vec::new(); 2];
    while !batch.is_done() {
        for (g, c) in got.iter_mut().zip(batch.next_chunks(&refs).expect("generates")) {
            g.extend(c.into_iter().flat_map(|c| c.frames));
        }
    }
    assert_eq!(got, alone, "each line's clip is the one it gets alone");
    // Both lines saw the batch's steps: three for window 0, three more for window 1.
    assert_eq!(progress[0].steps_done.load(Ordering::Relaxed), 6);
}
