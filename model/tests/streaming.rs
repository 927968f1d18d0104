//! Streaming is exact: a line generated in chunks equals the line generated whole, for any
//! chunking, step count, η and length, and a frame beyond the look-ahead changes nothing
//! before it.

mod common;

use std::ops::ControlFlow;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::GestureModel;
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::generator::GestureGenerator;
use persona_gestor_model::net::{KvCache, LocalExtractorConfig, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::{FrameNoise, NoiseSource, Xoshiro};
use persona_gestor_model::sampler::{ChunkDenoiser, SamplerKind, SamplerOptions, Staircase, StartNoise};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::stream::{ChunkPlan, SmoothedStream};

const D: usize = 6;

/// The tiny network, untrained but with every path active, and a short attention context so
/// that lines longer than it exercise the sliding window and the cache trimming.
fn config(context: usize) -> PersonaGestorConfig {
    PersonaGestorConfig { zero_init: false, context_frames: context, ..PersonaGestorConfig::tiny(D) }
}

fn model(config: PersonaGestorConfig) -> GestureModel {
    let device = common::device();
    let LocalExtractorConfig::LogMel(mel) = config.local.clone() else { panic!("tiny uses log-mel") };
    let net = PersonaGestorNet::new_seeded(config, &device, 1).expect("net");
    GestureModel::new(net, LocalExtractor::log_mel(mel), device)
}

fn speech_like(seconds: f64, pitch: f32, seed: u64) -> Waveform {
    let n = (seconds * 16_000.0).round() as usize;
    let mut rng = Xoshiro::new(seed);
    let samples = (0..n)
        .map(|i| {
            let t = i as f32 / 16_000.0;
            let env = 0.5 + 0.5 * (2.0 * std::f32::consts::PI * 2.5 * t).sin();
            let tone: f32 = (1..5).map(|h| (2.0 * std::f32::consts::PI * pitch * h as f32 * t).sin() / h as f32).sum();
            0.2 * env * tone + 0.02 * rng.normal() as f32
        })
        .collect();
    Waveform::from_samples_16k(samples).expect("finite")
}

fn go(_: &persona_gestor_model::sampler::StepEvent<'_>) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// The line in chunks of the given sizes (the last one repeated until the line is done).
fn chunked(
    m: &GestureModel,
    wave: &Waveform,
    options: SamplerOptions,
    seed: u64,
    sizes: &[usize],
) -> (Vec<f32>, Vec<usize>) {
    let mut stream = m.stream(wave, options, seed).expect("stream");
    let (mut data, mut got) = (Vec::new(), Vec::new());
    let mut i = 0;
    while !stream.is_done() {
        let size = sizes[i.min(sizes.len() - 1)];
        let chunk = stream.next_chunk(size, &mut go).expect("chunk");
        got.push(chunk.frames);
        data.extend(chunk.data);
        i += 1;
    }
    (data, got)
}

#[test]
fn chunked_generation_equals_offline() {
    // (context, seconds, steps, η, chunkings). 1.3 s = 26 frames; 7.2 s = 144 frames, longer
    // than an attention tile (128) and many times the context.
    type Case = (usize, f64, usize, f64, &'static [&'static [usize]]);
    let cases: &[Case] = &[
        (400, 1.3, 4, 0.0, &[&[1], &[10, 15, 1], &[3, 7], &[25, 1]]),
        (400, 1.3, 20, 0.7, &[&[10, 20], &[2, 5, 11]]),
        (12, 1.3, 6, 1.0, &[&[4], &[13, 13]]),
        (16, 7.2, 5, 0.3, &[&[10, 20, 40, 80], &[7, 100, 36, 1], &[143, 1]]),
        (400, 0.5, 1, 0.0, &[&[1], &[9, 1]]),
    ];
    for &(context, seconds, steps, eta, chunkings) in cases {
        let m = model(config(context));
        let wave = speech_like(seconds, 150.0, steps as u64);
        let options = SamplerOptions::new(SamplerKind::Ddim { steps, eta, grid: TimestepGrid::Trailing });
        for seed in [3u64, 11] {
            let whole = m.generate_with(&wave, options, seed, &mut go).expect("offline");
            assert!(whole.data.iter().all(|v| v.is_finite()));
            for sizes in chunkings {
                let (data, got) = chunked(&m, &wave, options, seed, sizes);
                assert_eq!(got.iter().sum::<usize>(), whole.frames, "{sizes:?}: frames {got:?}");
                let diff = common::max_abs_diff(&data, &whole.data);
                assert!(
                    diff <= 1e-5,
                    "context {context}, {seconds} s, S={steps}, η={eta}, seed {seed}, chunks {sizes:?} ({got:?}): max |Δ| = {diff}"
                );
            }
        }
    }
}

#[test]
fn ddpm_streams_exactly_too() {
    let m = model(config(10));
    let wave = speech_like(0.8, 200.0, 5);
    let options = SamplerOptions::new(SamplerKind::Ddpm);
    let whole = m.generate_with(&wave, options, 1, &mut go).expect("offline");
    let (data, _) = chunked(&m, &wave, options, 1, &[5, 3]);
    assert!(common::max_abs_diff(&data, &whole.data) <= 1e-5);
}

#[test]
fn batched_streams_equal_solo_offline_runs() {
    let m = model(config(400));
    let (w1, w2) = (speech_like(1.3, 120.0, 1), speech_like(0.6, 220.0, 2));
    let options = SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.5, grid: TimestepGrid::Trailing });
    let mut stream = m.stream_batch(&[(&w1, 3), (&w2, 4)], options).expect("stream");
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for size in [5, 5, 30] {
        let out = stream.next_chunk(size, &mut go).expect("chunk");
        a.extend(&out[0].data);
        b.extend(&out[1].data);
    }
    for (got, wave, seed) in [(&a, &w1, 3), (&b, &w2, 4)] {
        let want = m.generate_with(wave, options, seed, &mut go).expect("solo");
        assert!(common::max_abs_diff(got, &want.data) <= 1e-5);
    }
}

#[test]
fn the_chunked_network_equals_the_whole_sequence_network() {
    let m = model(config(8));
    let device = m.device().clone();
    let wave = speech_like(2.0, 140.0, 4);
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let frames = 40;
    let whole_cond = m.net().condition(vec![(tokens.clone(), frames)]).expect("cond");
    let x: Vec<f32> = {
        let mut r = Xoshiro::new(2);
        (0..frames * D).map(|_| r.normal() as f32).collect()
    };
    let xt = Tensor::<3>::from_data(TensorData::new(x, [1, frames, D]), &device);
    let want = common::values(&m.net().predict(xt.clone(), &whole_cond, &[300]).expect("eps"));
    let mut stream = m.net().stream(vec![m.net().audio_condition(tokens, frames).expect("cond")]).expect("stream");
    let mut got = Vec::new();
    for (a, e) in [(0usize, 7usize), (7, 8), (8, 33), (33, 40)] {
        let window = a.saturating_sub(1)..(e + 1).min(frames);
        let xw = xt.clone().narrow(1, window.start, window.len());
        got.extend(common::values(&stream.eps_frames(0, 300, &xw, window, a..e).expect("range")));
    }
    assert!(common::max_abs_diff(&got, &want) <= 1e-5);
}

#[test]
fn a_frame_beyond_the_look_ahead_changes_nothing_before_it() {
    let m = model(config(400));
    let device = m.device().clone();
    let l = m.net().lookahead();
    assert_eq!(l, 1, "the k = 3 gesture encoder reads one frame ahead");
    let wave = speech_like(2.0, 160.0, 6);
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let frames = 40;
    let steps = 5;
    // Unclipped: a saturated x̂₀ clamp would cut the path from ε̂ to the state.
    let options = SamplerOptions {
        clip_denoised: None,
        ..SamplerOptions::new(SamplerKind::Ddim { steps, eta: 0.8, grid: TimestepGrid::Trailing })
    };
    let schedule = m.net().schedule();
    let run = |bump: Option<usize>, until: usize| {
        let mut x: Vec<f32> = {
            let mut r = Xoshiro::new(8);
            (0..frames * D).map(|_| r.normal() as f32).collect()
        };
        if let Some(f) = bump {
            x[f * D..(f + 1) * D].iter_mut().for_each(|v| *v += 2.0);
        }
        let x_t = Tensor::<3>::from_data(TensorData::new(x, [1, frames, D]), &device);
        let denoiser =
            m.net().stream(vec![m.net().audio_condition(tokens.clone(), frames).expect("cond")]).expect("stream");
        let mut stairs = Staircase::new(
            denoiser,
            &schedule,
            options.kind,
            [1, frames, D],
            StartNoise::Tensor(x_t),
            FrameNoise::new(&[1], &[frames]),
            options.clip_denoised,
            device.clone(),
        )
        .expect("sampler");
        common::values(&stairs.advance(until, &mut go).expect("advance"))
    };
    // The first C frames read x_T up to frame C − 1 + S·L: a change one frame further leaves
    // them as they are; a change at the edge reaches the last of them.
    let c = 10;
    let base = run(None, c);
    let beyond = run(Some(c + steps * l), c);
    assert_eq!(base, beyond, "x_T frame {} reached the first {c} frames", c + steps * l);
    let scale = base.iter().fold(0.0f32, |a, v| a.max(v.abs()));
    // Per step the look-ahead is exactly L: ε̂ at frame f − L moves with x at frame f, and
    // nothing before it does.
    let f = 20;
    let cond = m.net().condition(vec![(tokens.clone(), frames)]).expect("cond");
    let eps = |bump: bool| {
        let mut x: Vec<f32> = {
            let mut r = Xoshiro::new(8);
            (0..frames * D).map(|_| r.normal() as f32).collect()
        };
        if bump {
            x[f * D..(f + 1) * D].iter_mut().for_each(|v| *v += 2.0);
        }
        common::values(
            &m.net()
                .predict(Tensor::from_data(TensorData::new(x, [1, frames, D]), &device), &cond, &[700])
                .expect("eps"),
        )
    };
    let (a, b) = (eps(false), eps(true));
    assert_eq!(&a[..(f - l) * D], &b[..(f - l) * D]);
    assert!(
        common::max_abs_diff(&a[(f - l) * D..(f - l + 1) * D], &b[(f - l) * D..(f - l + 1) * D]) > 1e-4,
        "the look-ahead is smaller than the network's"
    );
    // The same holds for the whole line sampled in one go: the network itself reads no further.
    let whole = run(None, frames);
    let whole_beyond = run(Some(c + steps * l), frames);
    assert!(common::max_abs_diff(&whole[..c * D], &whole_beyond[..c * D]) <= 1e-6 * scale);
    assert!(common::max_abs_diff(&whole[c * D..], &whole_beyond[c * D..]) > 1e-6 * scale);
}

#[test]
fn attention_sees_only_its_context() {
    // One step, two blocks, context 6: ε̂ at frame i reads x back to i − 2·(6 − 1) − 1.
    let context = 6;
    let m = model(config(context));
    let device = m.device().clone();
    let wave = speech_like(2.0, 130.0, 7);
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let frames = 40;
    let cond = m.net().condition(vec![(tokens, frames)]).expect("cond");
    let eps = |bump: bool| {
        let mut x: Vec<f32> = {
            let mut r = Xoshiro::new(3);
            (0..frames * D).map(|_| r.normal() as f32).collect()
        };
        if bump {
            x[5 * D..6 * D].iter_mut().for_each(|v| *v += 2.0);
        }
        common::values(
            &m.net()
                .predict(Tensor::from_data(TensorData::new(x, [1, frames, D]), &device), &cond, &[400])
                .expect("eps"),
        )
    };
    let (a, b) = (eps(false), eps(true));
    let reach = 5 + 1 + m.net().config().blocks * (context - 1);
    assert!(common::max_abs_diff(&a[(reach + 1) * D..], &b[(reach + 1) * D..]) == 0.0, "frames past {reach} moved");
    assert!(common::max_abs_diff(&a[..(reach + 1) * D], &b[..(reach + 1) * D]) > 1e-4);
}

#[test]
fn the_condition_built_in_pieces_is_the_whole_condition() {
    let m = model(config(400));
    let device = m.device().clone();
    let wave = speech_like(3.1, 150.0, 9);
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let frames = 62;
    let whole = common::values(&m.net().fuzzy_features(tokens.clone(), frames));
    let mut cond = m.net().audio_condition(tokens, frames).expect("cond");
    for until in [1, 2, 40, 41, 62] {
        m.net().extend_condition(&mut cond, until);
        assert!(cond.ready() >= until);
    }
    let mut stream = m.net().stream(vec![cond]).expect("stream");
    // One step over the whole line reads z_l from the pieces; compare through the network.
    let x = Tensor::<3>::zeros([1, frames, D], &device);
    let via_pieces = common::values(&stream.eps_frames(0, 10, &x, 0..frames, 0..frames).expect("eps"));
    let whole_cond = persona_gestor_model::net::Condition {
        features: Tensor::from_data(TensorData::new(whole, [1, frames, 32]), &device),
        lengths: vec![frames],
    };
    let via_whole = common::values(&m.net().predict(x, &whole_cond, &[10]).expect("eps"));
    assert!(common::max_abs_diff(&via_pieces, &via_whole) <= 1e-5);
}

#[test]
fn frame_noise_does_not_depend_on_how_it_is_drawn() {
    let device = common::device();
    let mut n = FrameNoise::new(&[5, 6], &[7, 4]);
    let whole = common::values(&n.step_noise(3, 0..7, 2, 3, &device));
    let a = common::values(&n.step_noise(3, 0..2, 2, 3, &device));
    let b = common::values(&n.step_noise(3, 2..7, 2, 3, &device));
    for item in 0..2 {
        let mut joined = a[item * 6..(item + 1) * 6].to_vec();
        joined.extend(&b[item * 15..(item + 1) * 15]);
        assert_eq!(joined, whole[item * 21..(item + 1) * 21]);
    }
    // Past an item's length the noise is zero; another step draws other noise.
    assert!(whole[21 + 12..42].iter().all(|&v| v == 0.0));
    assert_ne!(common::values(&n.step_noise(4, 0..7, 2, 3, &device)), whole);
}

#[test]
fn chunk_plans_start_short_and_grow() {
    let plan = ChunkPlan::default();
    let sizes: Vec<usize> = (0..6).map(|i| plan.chunk(i)).collect();
    assert_eq!(sizes, vec![10, 20, 40, 80, 80, 80]);
    assert_eq!(ChunkPlan { first: 0, max: 0 }.chunk(3), 1);
    assert_eq!(ChunkPlan::whole().chunk(0), usize::MAX);
}

#[test]
fn a_kv_cache_holds_at_most_the_context() {
    let m = model(config(5));
    let device = m.device().clone();
    let wave = speech_like(1.5, 150.0, 10);
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(&wave, &device)
        .expect("tokens");
    let frames = 30;
    let cond = m.net().condition(vec![(tokens, frames)]).expect("cond");
    let blk = &m.net().blocks()[0];
    let mut cache = KvCache::default();
    let h = Tensor::<3>::ones([1, 30, 32], &device);
    let _ = blk.forward(h, cond.features.clone(), 0..30, 5, &mut cache, &mut |nq, nk, off| {
        blk.tisa().band_bias(nq, nk, off, 5)
    });
    // The next range starts in the tile at 16, whose first query reads keys from 12 on.
    assert_eq!(persona_gestor_model::net::ATTENTION_TILE, 16);
    assert_eq!((cache.end(), cache.len()), (30, 18));
}

#[test]
fn the_post_filter_streams_with_its_delay_and_changes_nothing() {
    let m = model(config(400));
    let options = SamplerOptions::new(SamplerKind::Ddim { steps: 3, eta: 0.0, grid: TimestepGrid::Trailing });
    for seconds in [0.6, 2.3] {
        let wave = speech_like(seconds, 170.0, 12);
        let mut whole = m.generate_with(&wave, options, 2, &mut go).expect("offline");
        persona_gestor_motion::filter::savgol_smooth(&mut whole.data, D, 21, 4);
        let plan = ChunkPlan { first: 3, max: 8 };
        let mut stream = SmoothedStream::new(m.stream(&wave, options, 2).expect("stream"), D, Some((21, 4)), plan);
        let (mut data, mut sizes) = (Vec::new(), Vec::new());
        while let Some(chunk) = stream.next_chunk(&mut go).expect("chunk") {
            assert!(chunk.frames >= 1, "every chunk hands out a frame");
            sizes.push(chunk.frames);
            data.extend(chunk.data);
        }
        assert!(stream.is_done());
        assert_eq!(sizes.iter().sum::<usize>(), whole.frames);
        if whole.frames > 20 {
            assert_eq!(&sizes[..3], &[3, 6, 8], "the plan's sizes, generated 10 frames ahead");
        }
        assert!(common::max_abs_diff(&data, &whole.data) <= 1e-5, "{seconds} s");
    }
}

#[test]
fn a_smoothed_batch_gives_every_line_what_it_gets_alone() {
    use persona_gestor_model::stream::SmoothedBatch;
    let m = model(config(16));
    let options = SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.6, grid: TimestepGrid::Trailing });
    let waves = [speech_like(2.1, 130.0, 1), speech_like(0.7, 210.0, 2), speech_like(3.3, 170.0, 3)];
    let seeds = [5u64, 6, 7];
    let plan = ChunkPlan { first: 4, max: 16 };
    let items: Vec<(&Waveform, u64)> = waves.iter().zip(seeds).collect();
    let mut batch = SmoothedBatch::new(
        GestureGenerator::stream_batch(&m, &items, options).expect("batchable").expect("batch"),
        D,
        Some((21, 4)),
        plan,
    );
    assert_eq!(batch.lengths(), &[42, 14, 66]);
    let mut got = vec![Vec::new(); 3];
    let mut chunks = 0;
    while !batch.is_done() {
        for (b, c) in batch.next_chunk(&mut go).expect("chunk").into_iter().enumerate() {
            got[b].extend(c.data);
        }
        chunks += 1;
    }
    assert!(chunks >= 4, "{chunks} chunks");
    for (b, (wave, seed)) in waves.iter().zip(seeds).enumerate() {
        let mut alone = m.generate_with(wave, options, seed, &mut go).expect("alone");
        persona_gestor_motion::filter::savgol_smooth(&mut alone.data, D, 21, 4);
        assert_eq!(got[b].len(), alone.data.len(), "line {b}");
        assert!(common::max_abs_diff(&got[b], &alone.data) <= 1e-5, "line {b}");
    }
}

/// ε̂ of one step over `ranges` of a line's frames (each with its encoder reach), on the CPU
/// path `cpu` or (`None`) the backend's.
fn eps_in_ranges(
    m: &GestureModel,
    wave: &Waveform,
    frames: usize,
    cpu: Option<std::sync::Arc<persona_gestor_model::net::CpuNet>>,
    ranges: &[(usize, usize)],
) -> Vec<f32> {
    let device = m.device().clone();
    let tokens = LocalExtractor::log_mel(persona_gestor_model::mel::LogMelConfig::new(16))
        .tokens(wave, &device)
        .expect("tokens");
    let x: Vec<f32> = {
        let mut r = Xoshiro::new(8);
        (0..frames * D).map(|_| r.normal() as f32).collect()
    };
    let xt = Tensor::<3>::from_data(TensorData::new(x, [1, frames, D]), &device);
    let net = m.net();
    let mut stream =
        net.stream(vec![net.audio_condition(tokens, frames).expect("cond")]).expect("stream").with_cpu(cpu);
    let mut got = Vec::new();
    for &(a, e) in ranges {
        let window = a.saturating_sub(1)..(e + 1).min(frames);
        let xw = xt.clone().narrow(1, window.start, window.len());
        got.extend(common::values(&stream.eps_frames(0, 420, &xw, window, a..e).expect("range")));
    }
    got
}

#[test]
fn the_cpu_path_computes_what_the_backend_computes() {
    let m = model(config(8));
    let cpu = m.cpu_net().cloned();
    assert!(cpu.is_some(), "a model on the CPU backend packs its blocks");
    let wave = speech_like(2.5, 130.0, 6);
    let frames = 50;
    let backend = eps_in_ranges(&m, &wave, frames, None, &[(0, frames)]);
    let whole = eps_in_ranges(&m, &wave, frames, cpu.clone(), &[(0, frames)]);
    let scale = backend.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    let diff = common::max_abs_diff(&whole, &backend);
    assert!(diff <= 1e-5 * scale.max(1.0), "CPU path off the backend by {diff} (scale {scale})");
    // In pieces (one frame, past the 8-frame context, a long one) the CPU path is bit-exact.
    assert_eq!(eps_in_ranges(&m, &wave, frames, cpu, &[(0, 1), (1, 2), (2, 13), (13, 14), (14, 41), (41, 50)]), whole);
}

#[test]
fn a_long_step_runs_on_several_threads_with_the_same_bits() {
    // 400 frames of a 96-wide network against a 64-frame context: one call is over the
    // threshold where attention heads go to rayon's threads; 10-frame pieces stay on one.
    let m = model(PersonaGestorConfig { hidden: 96, heads: 4, ..config(64) });
    let cpu = m.cpu_net().cloned();
    let wave = speech_like(20.0, 150.0, 3);
    let frames = 400;
    let whole = eps_in_ranges(&m, &wave, frames, cpu.clone(), &[(0, frames)]);
    let pieces: Vec<(usize, usize)> = (0..frames).step_by(10).map(|a| (a, a + 10)).collect();
    assert_eq!(eps_in_ranges(&m, &wave, frames, cpu, &pieces), whole);
    let backend = eps_in_ranges(&m, &wave, frames, None, &[(0, frames)]);
    let scale = backend.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    assert!(common::max_abs_diff(&whole, &backend) <= 1e-5 * scale.max(1.0));
}

#[test]
fn the_cpu_path_streams_bit_exactly_and_follows_the_backend_through_sampling() {
    let device = common::device();
    let cfg = config(12);
    let LocalExtractorConfig::LogMel(mel) = cfg.local.clone() else { panic!("tiny uses log-mel") };
    // The bound below is statistical (rounding that grows through the steps differently for
    // each network), so it is checked on fixed networks: seeds 0-5, the same on every run.
    for seed in 0..6 {
        let net = PersonaGestorNet::new_seeded(cfg.clone(), &device, seed).expect("net");
        let slow =
            GestureModel::new(net.clone(), LocalExtractor::log_mel(mel.clone()), device.clone()).without_cpu_kernels();
        let fast = GestureModel::new(net, LocalExtractor::log_mel(mel.clone()), device.clone());
        let wave = speech_like(3.0, 170.0, 9);
        let options = SamplerOptions::new(SamplerKind::Ddim { steps: 6, eta: 0.5, grid: TimestepGrid::Trailing });
        let whole = fast.generate_with(&wave, options, 5, &mut go).expect("whole");
        let (data, _) = chunked(&fast, &wave, options, 5, &[1, 7, 3, 30]);
        assert_eq!(data, whole.data, "seed {seed}: chunks give the whole line's bits");
        assert!(slow.cpu_net().is_none());
        let reference = slow.generate_with(&wave, options, 5, &mut go).expect("backend");
        // Rounding differences in ε̂ (≈ 1e-6, and z_l's 201-tap sums in another order) grow
        // through the steps by √(1 − ᾱ)/√ᾱ at the noisy end: up to 1.1e-4 of the clip's scale
        // over 22 random networks (0.2e-4 before z_l left the backend), so 1e-3; a wrong block
        // would be off by the scale itself.
        let scale = reference.data.iter().fold(0.0f32, |s, v| s.max(v.abs()));
        let diff = common::max_abs_diff(&whole.data, &reference.data);
        assert!(
            diff <= 1e-3 * scale,
            "seed {seed}: six DDIM steps on the CPU path end {diff} from the backend's (scale {scale})"
        );
    }
}

#[test]
fn bf16_weights_stream_bit_exactly_and_stay_near_the_f32_step() {
    let m = model(PersonaGestorConfig { hidden: 64, heads: 4, ..config(8) });
    let wave = speech_like(2.5, 140.0, 4);
    let frames = 50;
    let f32_step = eps_in_ranges(&m, &wave, frames, m.cpu_net().cloned(), &[(0, frames)]);
    let m = m.with_weights(persona_gestor_model::WeightPrecision::Bf16);
    let cpu = m.cpu_net().cloned();
    assert_eq!(cpu.as_ref().map(|c| c.precision()), Some(persona_gestor_model::WeightPrecision::Bf16));
    let whole = eps_in_ranges(&m, &wave, frames, cpu.clone(), &[(0, frames)]);
    // In pieces, bf16 weights give the whole step's bits as f32 ones do.
    assert_eq!(eps_in_ranges(&m, &wave, frames, cpu, &[(0, 1), (1, 9), (9, 33), (33, 50)]), whole);
    // Each weight moves by at most 2⁻⁹ of itself: ε̂ by well under 1 % of its scale, yet it
    // moves (a path that ignored the setting would give the f32 bits).
    let scale = f32_step.iter().fold(0.0f32, |s, v| s.max(v.abs()));
    let diff = common::max_abs_diff(&whole, &f32_step);
    assert!(diff > 0.0 && diff <= 1e-2 * scale, "bf16 step off the f32 one by {diff} (scale {scale})");
    let options = SamplerOptions::new(SamplerKind::Ddim { steps: 4, eta: 0.0, grid: TimestepGrid::Trailing });
    let want = m.generate_with(&wave, options, 2, &mut go).expect("bf16 line");
    // And back: f32 weights give the f32 bits again.
    let back = m.with_weights(persona_gestor_model::WeightPrecision::F32);
    assert_eq!(eps_in_ranges(&back, &wave, frames, back.cpu_net().cloned(), &[(0, frames)]), f32_step);
    // Through the generator trait (what the plugin's engine holds): the same bf16 line.
    let mut boxed: Box<dyn GestureGenerator> = Box::new(back);
    let f32_line = boxed.generate_with(&wave, options, 2, &mut go).expect("f32 line");
    boxed.set_weights(persona_gestor_model::WeightPrecision::Bf16);
    let got = boxed.generate_with(&wave, options, 2, &mut go).expect("bf16 line");
    assert_eq!(got.data, want.data);
    assert_ne!(got.data, f32_line.data);
}
