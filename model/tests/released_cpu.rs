//! The released ε-network's step on the CPU kernels against burn's path (the one the authors'
//! fixtures check in `released_parity.rs`), on random released-format weights with the
//! full-size head width (d_h = 80) and several windows of different steps.

mod common;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::gemm::WeightPrecision;
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::released::{
    ReleasedCheckpoint, ReleasedDims, ReleasedNet, WINDOW_FRAMES, WINDOW_TOKENS, random_state_dict,
};

/// Mid-sized: two heads of the full size's width, three blocks.
const DIMS: ReleasedDims = ReleasedDims { audio: 32, hidden: 160, motion: 15, heads: 2, blocks: 3 };

fn net(seed: u64) -> ReleasedNet {
    ReleasedCheckpoint::from_tensors("random".into(), random_state_dict(DIMS, seed), None, &common::device())
        .expect("a random state dict loads with nothing missing")
        .net
}

fn normal(seed: u64, shape: [usize; 3]) -> Tensor<3> {
    let mut rng = Xoshiro::new(seed);
    let data: Vec<f32> = (0..shape.iter().product()).map(|_| rng.normal() as f32).collect();
    Tensor::from_data(TensorData::new(data, shape), &common::device())
}

fn rel(got: &[f32], want: &[f32]) -> f32 {
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-30);
    common::max_abs_diff(got, want) / scale
}

#[test]
fn the_cpu_step_matches_the_backend_step() {
    let net = net(7);
    assert!(net.has_cpu_kernels(), "a CPU-device checkpoint takes the CPU kernels");
    let b = 3;
    let cond = net.condition(normal(1, [b, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let x = normal(2, [b, WINDOW_FRAMES, DIMS.motion]);
    let steps = [0, 417, 999];
    let fast = common::values(&net.predict_eps(x.clone(), &cond, &steps).expect("cpu step"));
    let slow = common::values(&net.predict_eps_backend(x, &cond, &steps).expect("backend step"));
    let r = rel(&fast, &slow);
    assert!(r <= 1e-5, "CPU step off the backend's by {r:e} relative");
    // Row 0 of every block averages all frames (the authors' masked row): a wrong mask or
    // shift shows up there and on the frames right after it first.
    let per = WINDOW_FRAMES * DIMS.motion;
    for item in 0..b {
        let head = |v: &[f32]| v[item * per..item * per + 4 * DIMS.motion].to_vec();
        let r = rel(&head(&fast), &head(&slow));
        assert!(r <= 1e-5, "window {item}, frames 0-3: off by {r:e}");
    }
}

#[test]
fn a_window_gets_the_same_bits_alone_as_in_a_batch() {
    let net = net(8);
    let za = normal(3, [2, WINDOW_TOKENS, DIMS.audio]);
    let x = normal(4, [2, WINDOW_FRAMES, DIMS.motion]);
    let both = net.condition(za.clone()).expect("condition");
    let batch = common::values(&net.predict_eps(x.clone(), &both, &[12, 640]).expect("batch"));
    let one = net.condition(za.narrow(0, 1, 1)).expect("condition");
    let alone = common::values(&net.predict_eps(x.narrow(0, 1, 1), &one, &[640]).expect("alone"));
    let per = WINDOW_FRAMES * DIMS.motion;
    assert!(batch[per..].iter().zip(&alone).all(|(a, b)| a.to_bits() == b.to_bits()), "window 1 differs in the batch");
}

#[test]
fn bf16_weights_round_the_step_and_f32_comes_back_exactly() {
    let mut net = net(9);
    let cond = net.condition(normal(5, [1, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let x = normal(6, [1, WINDOW_FRAMES, DIMS.motion]);
    let step = |net: &ReleasedNet| common::values(&net.predict_eps(x.clone(), &cond, &[250]).expect("step"));
    let f32_eps = step(&net);
    net.set_precision(WeightPrecision::Bf16);
    assert_eq!(net.precision(), WeightPrecision::Bf16);
    let bf16_eps = step(&net);
    let r = rel(&bf16_eps, &f32_eps);
    // bf16 keeps 8 bits of mantissa: the step moves, by about what that rounding gives.
    assert!(r > 1e-5 && r < 5e-2, "bf16 step off by {r:e}");
    net.set_precision(WeightPrecision::F32);
    assert_eq!(net.precision(), WeightPrecision::F32);
    let back = step(&net);
    assert!(back.iter().zip(&f32_eps).all(|(a, b)| a.to_bits() == b.to_bits()), "f32 after bf16 is not the f32 step");
}

#[test]
fn a_step_that_does_not_fit_the_condition_is_refused() {
    let net = net(10);
    let cond = net.condition(normal(7, [2, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let x = normal(8, [2, WINDOW_FRAMES, DIMS.motion]);
    for (x, steps) in [
        (x.clone(), vec![1]),
        (x.clone().narrow(0, 0, 1), vec![1]),
        (x.clone().narrow(1, 0, 399), vec![1, 2]),
        (normal(9, [2, WINDOW_FRAMES, DIMS.motion + 1]), vec![1, 2]),
    ] {
        let err = net.predict_eps(x, &cond, &steps).expect_err("must be refused").to_string();
        assert!(err.contains("does not fit"), "{err}");
    }
    // A condition from a network of another width.
    let other = ReleasedCheckpoint::from_tensors(
        "wider".into(),
        random_state_dict(ReleasedDims { hidden: 192, ..DIMS }, 3),
        None,
        &common::device(),
    )
    .expect("loads")
    .net;
    let foreign = other.condition(normal(10, [2, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let err = net.predict_eps(x, &foreign, &[1, 2]).expect_err("must be refused").to_string();
    assert!(err.contains("does not fit"), "{err}");
}

#[test]
fn the_masked_first_row_lets_every_frame_see_the_whole_window() {
    // Row 0's logits are all masked, so it averages every frame's value; from the second block
    // on every frame attends to frame 0, so a change at the window's last frame reaches frames
    // far behind it (beyond the one frame per block the convolutions look ahead). This is why
    // a released window cannot be streamed exactly frame by frame.
    let net = net(11);
    let cond = net.condition(normal(12, [1, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let x = normal(13, [1, WINDOW_FRAMES, DIMS.motion]);
    let mut moved = common::values(&x);
    moved[(WINDOW_FRAMES - 1) * DIMS.motion..].iter_mut().for_each(|v| *v += 1.0);
    let moved = Tensor::<3>::from_data(TensorData::new(moved, [1, WINDOW_FRAMES, DIMS.motion]), &common::device());
    for backend in [false, true] {
        let step = |x: Tensor<3>| {
            let eps =
                if backend { net.predict_eps_backend(x, &cond, &[300]) } else { net.predict_eps(x, &cond, &[300]) };
            common::values(&eps.expect("step"))
        };
        let (a, b) = (step(x.clone()), step(moved.clone()));
        let frame = |v: &[f32], f: usize| v[f * DIMS.motion..(f + 1) * DIMS.motion].to_vec();
        // Measured: 8e-4, 8e-5 and 7e-6 at frames 0, 1 and 10 (the weight of frame 0 among a
        // frame's keys falls as 1/i), far above rounding (1e-6 relative is a few ulps).
        for f in [0, 1, 10] {
            let d = common::max_abs_diff(&frame(&a, f), &frame(&b, f));
            let scale = frame(&a, f).iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(d > 2e-6 * scale, "frame {f} did not see frame 399 (backend: {backend}): {d:e}");
        }
    }
}

#[test]
fn the_cpu_kernels_can_be_set_off_and_on() {
    let mut net = net(14);
    let cond = net.condition(normal(15, [1, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let x = normal(16, [1, WINDOW_FRAMES, DIMS.motion]);
    let step = |net: &ReleasedNet, cond| common::values(&net.predict_eps(x.clone(), cond, &[77]).expect("step"));
    let fast = step(&net, &cond);
    let slow = common::values(&net.predict_eps_backend(x.clone(), &cond, &[77]).expect("backend"));
    net.set_cpu_kernels(false);
    assert!(!net.has_cpu_kernels());
    let off = step(&net, &cond);
    assert!(off.iter().zip(&slow).all(|(a, b)| a.to_bits() == b.to_bits()), "off is not burn's path");
    // A condition made while the kernels were off (burn's convs, no host copy) runs on burn's
    // path, still right: within rounding of the one made with them on (the convs as products).
    let cond_off = net.condition(normal(15, [1, WINDOW_TOKENS, DIMS.audio])).expect("condition");
    let slow_off = common::values(&net.predict_eps_backend(x.clone(), &cond_off, &[77]).expect("backend"));
    net.set_cpu_kernels(true);
    assert!(net.has_cpu_kernels());
    assert!(step(&net, &cond).iter().zip(&fast).all(|(a, b)| a.to_bits() == b.to_bits()), "on again differs");
    assert!(step(&net, &cond_off).iter().zip(&slow_off).all(|(a, b)| a.to_bits() == b.to_bits()));
    assert!(rel(&slow_off, &slow) < 1e-5, "the condition's two paths differ by {:e}", rel(&slow_off, &slow));
    assert_ne!(slow_off, slow, "the condition's two paths round differently, so both ran");
}
