use persona_gestor_model::schedule::{BetaSchedule, NoiseSchedule, TimestepGrid};

use persona_gestor_model::sampler::Prediction;

use burn::tensor::{Tensor, TensorData};

use super::progressive::{
    halves, jump_chances, jump_weight, jumps, landing_loss, landing_loss_scale, landing_weight, pick, stage_fits,
};
use super::windows::{MIN_DRAW_FRAMES, Windows};

#[test]
fn batches_take_lines_shorter_than_a_window() {
    use crate::train::Take;
    use persona_gestor_model::extractor::LocalExtractor;
    use persona_gestor_model::net::PersonaGestorConfig;
    use persona_gestor_model::noise::Xoshiro;
    // Feature channels: the take's tag and the frame's index, so a window shows where it came from.
    let (spf, d) = (800, 2);
    let take = |frames: usize, tag: f32| Take {
        features: (0..frames).flat_map(|f| [tag, f as f32]).collect(),
        frames,
        audio: vec![0.01; frames * spf],
    };
    let w = Windows::new(vec![take(30, 0.0), take(50, 1.0), take(70, 2.0), take(200, 3.0)], 120, spf).expect("windows");
    assert_eq!(
        (w.long.clone(), w.drawable.clone()),
        (vec![3], vec![1, 2, 3]),
        "the 30-frame take is under {MIN_DRAW_FRAMES}"
    );
    let device = burn::tensor::Device::default();
    let extractor = LocalExtractor::from_config(&PersonaGestorConfig::demo(d).local, None, &device).expect("log-mel");
    let mut rng = Xoshiro::new(3);
    let mut lengths = std::collections::BTreeSet::new();
    for _ in 0..40 {
        let drawn = w.draw(&mut rng, 3, d, &extractor, &device, &device).expect("a batch");
        let f = drawn.frames;
        lengths.insert(f);
        assert_eq!((drawn.x0.len(), drawn.items.len()), (3 * f * d, 3));
        assert!(drawn.items.iter().all(|(_, n)| *n == f) && drawn.titems.len() == 3, "every window {f} frames");
        for window in drawn.x0.chunks(f * d) {
            let (tag, first) = (window[0], window[1] as usize);
            let len = [0, 50, 70, 200][tag as usize];
            assert!(tag >= 1.0 && first + f <= len, "inside a drawable take");
            assert!(window.chunks(d).enumerate().all(|(k, v)| v[0] == tag && v[1] as usize == first + k), "contiguous");
        }
    }
    assert_eq!(lengths, [50, 70, 120].into(), "each batch as long as its first take allows, up to the window");
    assert!(Windows::new(vec![take(30, 0.0)], 120, spf).is_err(), "nothing to draw");
}

#[test]
fn landing_errors_are_weighed_as_errors_of_the_students_output() {
    let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
    for (t, to) in [(999, Some(916)), (583, Some(500)), (250, Some(166)), (83, Some(0)), (0, None), (333, None)] {
        let ((a, b), (a2, b2)) = (s.q_sample_coefs(t), to.map_or((1.0, 0.0), |u| s.q_sample_coefs(u)));
        // The landing point x' = α'·x̂₀ + σ'·ε̂ moved by an output error δ, by hand.
        let x = 0.7;
        let land_v = |v: f64| a2 * (a * x - b * v) + b2 * (b * x + a * v);
        let land_eps = |e: f64| a2 * (x - b * e) / a + b2 * e;
        let (v, e, delta) = (0.3, -0.4, 1e-3);
        let dv = land_v(v + delta) - land_v(v);
        let de = land_eps(e + delta) - land_eps(e);
        // ε: the landing point's relative error; v: truncated SNR, max(α², σ²), by hand.
        let want_e = landing_weight(&s, t, to) * delta * delta;
        let want_v = (a * a).max(b * b) * delta * delta;
        assert!((jump_weight(Prediction::V, &s, t, to) * delta * delta - want_v).abs() <= 1e-12 * want_v);
        let got_v = landing_loss_scale(Prediction::V, &s, t, to) * dv * dv;
        let got_e = landing_loss_scale(Prediction::Eps, &s, t, to) * de * de;
        assert!((got_v - want_v).abs() <= 1e-6 * want_v, "v at {t} → {to:?}: {got_v} vs {want_v}");
        assert!((got_e - want_e).abs() <= 1e-6 * want_e.max(1e-30), "ε at {t} → {to:?}: {got_e} vs {want_e}");
    }
    // A v-student's jumps weigh within a factor of 2 of each other, from pure noise to the
    // sample; an ε-student's first jump of the 4-step grid under 1 % of its last (1.5e-3
    // against 0.28 on the demo's schedule).
    let g = jumps(TimestepGrid::Truncated, 1000, 4);
    let wv: Vec<f64> = g.iter().map(|&(t, to)| jump_weight(Prediction::V, &s, t, to)).collect();
    assert!(wv.iter().all(|&w| (0.5..=1.0).contains(&w)), "{wv:?}");
    let we: Vec<f64> = g.iter().map(|&(t, to)| jump_weight(Prediction::Eps, &s, t, to)).collect();
    assert!(we[0] < 1e-2 * we[3], "{we:?}");
    // An ε-student's raw landing error near pure noise is its output error ×1/α: weighed
    // raw, 999 → 916 would count ~10¹² times its v-weight.
    let (a, _) = s.q_sample_coefs(999);
    assert!(
        landing_loss_scale(Prediction::Eps, &s, 999, Some(916))
            < 1e-9 * landing_loss_scale(Prediction::V, &s, 999, Some(916))
    );
    assert!(a < 1e-6);
}

#[test]
fn the_velocity_term_adds_the_mean_square_of_frame_differences() {
    let device = burn::tensor::Device::flex();
    // Two channels over three frames: errors (1, 0), (3, 0), (2, 4).
    let error = || Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 0.0, 3.0, 0.0, 2.0, 4.0], [1, 3, 2]), &device);
    let plain = (1.0 + 9.0 + 4.0 + 16.0) / 6.0;
    // Differences (2, 0) and (−1, 4): mean square (4 + 0 + 1 + 16) / 4.
    let diffs = 21.0 / 4.0;
    let at = |w: f32| landing_loss(error(), w).into_scalar::<f32>();
    assert!((at(0.0) - plain).abs() < 1e-6, "{}", at(0.0));
    assert!((at(2.0) - (plain + 2.0 * diffs)).abs() < 1e-5, "{}", at(2.0));
    // One frame has no difference: the plain error alone.
    let one = Tensor::<3>::from_data(TensorData::new(vec![3.0f32], [1, 1, 1]), &device);
    assert!((landing_loss(one, 5.0).into_scalar::<f32>() - 9.0).abs() < 1e-6);
}

#[test]
fn student_grids_nest_in_their_teachers() {
    // Every student jump t → to spans exactly two teacher jumps: t and to are on the
    // teacher's grid with one teacher step between them, the last jump to the sample too;
    // on the truncated grid and on the strided one.
    for grid in [TimestepGrid::Truncated, TimestepGrid::Strided] {
        for (teacher, student) in [(16, 8), (8, 4), (4, 2), (2, 1), (10, 5)] {
            assert!(halves(grid, 1000, teacher, student), "{grid:?} {teacher} → {student}");
            let t = jumps(grid, 1000, teacher);
            for (from, to) in jumps(grid, 1000, student) {
                let k = t.iter().position(|&(a, _)| a == from).expect("on the teacher's grid");
                assert_eq!(t[k + 1].1, to, "{grid:?} {teacher} → {student}: {from} → {to:?}");
            }
        }
        for (teacher, student) in [(25, 13), (16, 4), (9, 4), (8, 8), (2, 0), (0, 0)] {
            assert!(!halves(grid, 1000, teacher, student), "{grid:?} {teacher} → {student} is no halving");
        }
        // A stage also runs at its teacher's count (one teacher step per jump), never at 0.
        assert!(stage_fits(grid, 1000, 16, 16) && stage_fits(grid, 1000, 16, 8) && stage_fits(grid, 1000, 1, 1));
        assert!(!stage_fits(grid, 1000, 16, 4) && !stage_fits(grid, 1000, 0, 0) && !stage_fits(grid, 1000, 8, 3));
    }
    // The strided grid's 4-step student starts at pure noise, the truncated one's below it.
    assert_eq!(jumps(TimestepGrid::Strided, 1000, 2), vec![(999, Some(499)), (499, None)]);
    assert_eq!(jumps(TimestepGrid::Truncated, 1000, 2), vec![(799, Some(399)), (399, None)]);
    // The trailing (linspace) grid does not halve: 8 steps end at t = 0, 4 do too but skip 571.
    assert!(!halves(TimestepGrid::Trailing, 1000, 8, 4));
}

#[test]
fn landing_weights_follow_the_signal_to_noise_ratio() {
    let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
    // Into the clean sample: c = −σ, max(α'², σ'²) = 1, so the weight is 1 − ᾱ.
    let (_, sb) = s.q_sample_coefs(250);
    assert!((landing_weight(&s, 250, None) - sb * sb).abs() < 1e-12);
    // By hand at 500 → 250: α, σ from ᾱ₅₀₀, α', σ' from ᾱ₂₅₀.
    let ((a, b), (a2, b2)) = (s.q_sample_coefs(500), s.q_sample_coefs(250));
    let c = b2 * a - a2 * b;
    assert!((landing_weight(&s, 500, Some(250)) - c * c / (a2 * a2).max(b2 * b2)).abs() < 1e-12);
    // Pure noise moves the landing point by ~α' only: nearly weightless.
    assert!(landing_weight(&s, 999, Some(916)) < 1e-8);
    assert!(landing_weight(&s, 500, Some(250)) > 1e-2);
}

#[test]
fn chances_are_proportional_with_a_floor_and_pick_inverts_them() {
    let c = jump_chances(&[0.0, 1.0, 3.0]);
    assert!((c.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert!((c[2] / c[1] - 3.0).abs() < 1e-12);
    assert!((c[0] / c[2] - 0.01).abs() < 1e-12, "the floor: 1 % of the largest");
    assert_eq!(pick(&c, 1e-9), 0);
    assert_eq!(pick(&c, c[0] + 0.5 * c[1]), 1);
    assert_eq!(pick(&c, 1.0), 2);
}

/// The teacher's guided jumps that distillation trains on, chained over the grid from
/// the sampler's own x_T, are the sampler's guided DDIM: a student that matched them
/// would sample what the teacher samples. (The bundled network guides keeping the style:
/// both unconditional passes must take the audio out the same way.)
#[test]
fn guided_teacher_jumps_chain_into_the_samplers_guided_ddim() {
    use super::progressive::{Guide, ddim_jump};
    use persona_gestor_model::audio::load_wav;
    use persona_gestor_model::extractor::LocalExtractor;
    use persona_gestor_model::noise::SeededNoise;
    use persona_gestor_model::sampler::SamplerKind;
    use persona_gestor_model::{CancelToken, GestureModel, SamplerOptions};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let device = burn::tensor::Device::flex();
    let model =
        GestureModel::load(&root.join("assets/demo/persona_gestor_demo.safetensors"), None, device.clone()).unwrap();
    let wave = load_wav(root.join("assets/lines/greeting.wav")).unwrap();
    let net = model.net();
    let cfg = net.config().clone();
    let guidance = cfg.guidance.unwrap();
    let grid = cfg.few_step_grid;
    let seed = 11;
    let clip = persona_gestor_model::sampler::DEFAULT_CLIP;
    let options = SamplerOptions {
        kind: SamplerKind::Ddim { steps: 4, eta: 0.0, grid },
        clip_denoised: Some(clip),
        guidance: None,
    };
    let sampled = model.generate(&wave, options, seed, &CancelToken::new()).unwrap();
    let frames = sampled.frames;
    let d = cfg.motion_channels;
    let extractor = LocalExtractor::from_config(&cfg.local, None, &device).unwrap();
    let tokens = extractor.tokens(&wave, &device).unwrap();
    let items = vec![(tokens, frames)];
    let cond = net.condition(items.clone()).unwrap();
    let guide = Guide::new(net, items, &cond, guidance).unwrap();
    let mut x = SeededNoise::new(&[seed], &[frames]).normal([1, frames, d], &device);
    for (t, to) in jumps(grid, cfg.diffusion_steps, 4) {
        x = ddim_jump(net, x, &cond, Some(&guide), t, to, clip as f32).unwrap();
    }
    let chained = x.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
    // NaN-aware: a NaN anywhere must fail the bound (f32::max would drop it).
    let nan_max = |m: f32, v: f32| if m.is_nan() || v.is_nan() { f32::NAN } else { m.max(v) };
    let worst = chained.iter().zip(&sampled.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, nan_max);
    let scale = sampled.data.iter().map(|v| v.abs()).fold(0.0f32, nan_max);
    assert!(worst < 1e-3 * scale.max(1.0), "chained jumps differ from the sampler by {worst} (values up to {scale})");
}
