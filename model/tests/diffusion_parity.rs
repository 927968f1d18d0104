//! Parity of schedules, DDIM and DDPM with the float64 fixtures (f32 states within 2e-5 of
//! each state's max |x|; timesteps exact).

mod common;

use std::ops::ControlFlow;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::Result;
use persona_gestor_model::noise::ReplayNoise;
use persona_gestor_model::sampler::{Denoiser, SamplerKind, sample};
use persona_gestor_model::schedule::{BetaSchedule, NoiseSchedule, TimestepGrid};
use persona_gestor_model::weights::read_f64;

const STATE_TOL: f64 = 2e-5;

/// The fixtures' fake model: ε(x, t) = tanh(x/2)·(t+1)/1000.
struct FakeEps;

impl Denoiser for FakeEps {
    fn predict(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>> {
        Ok((x * 0.5).tanh() * ((t as f64 + 1.0) / 1000.0))
    }
}

fn schedule_named(name: &str) -> NoiseSchedule {
    match name {
        "ldm_linear" => NoiseSchedule::new(BetaSchedule::LDM, 1000),
        "linear" => NoiseSchedule::new(BetaSchedule::DDPM_LINEAR, 1000),
        other => panic!("unknown schedule {other}"),
    }
}

/// Max |got − want| over max |want|; NaN when either holds a NaN (a NaN must fail, and
/// `f64::max` would drop it).
fn rel_err(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    let nan_max = |m: f64, v: f64| if m.is_nan() || v.is_nan() { f64::NAN } else { m.max(v) };
    let scale = want.iter().map(|v| v.abs()).fold(0.0, nan_max).max(f64::MIN_POSITIVE);
    got.iter().zip(want).map(|(g, w)| (f64::from(*g) - w).abs()).fold(0.0, nan_max) / scale
}

#[test]
fn the_comparators_fail_on_nan() {
    assert_eq!(rel_err(&[1.0, 2.0], &[1.0, 2.5]), 0.2);
    assert!(rel_err(&[1.0, f32::NAN], &[1.0, 2.0]).is_nan());
    assert!(rel_err(&[1.0, 2.0], &[f64::NAN, 2.0]).is_nan());
    assert_eq!(common::max_abs_diff(&[1.0, 2.0], &[1.5, 2.0]), 0.5);
    for (a, b) in [([f32::NAN, 0.0], [0.0, 0.0]), ([0.0, 0.0], [0.0, f32::NAN])] {
        let d = common::max_abs_diff(&a, &b);
        assert!(!(d <= 1e-3) && !(d > 1e-3), "a NaN passes neither comparison: {d}");
    }
    assert!(common::worst([0.1, f32::NAN, 0.2]).is_nan());
    assert_eq!(common::worst([0.1, 0.3, 0.2]), 0.3);
}

fn chunks(data: &[f64], n: usize) -> Vec<Vec<f64>> {
    data.chunks(data.len() / n).map(<[f64]>::to_vec).collect()
}

#[test]
fn schedules_match() {
    let bytes = std::fs::read(
        common::fixture_dir("PERSONA_GESTOR_DIFFUSION_FIXTURES", "diffusion").join("schedules.safetensors"),
    )
    .expect("schedules fixture");
    for name in ["ldm_linear", "linear"] {
        let s = schedule_named(name);
        let (_, betas) = read_f64(&bytes, &format!("{name}.betas")).expect("betas");
        let (_, abar) = read_f64(&bytes, &format!("{name}.alphas_cumprod")).expect("abar");
        let (_, post) = read_f64(&bytes, &format!("{name}.posterior_variance")).expect("posterior");
        for t in 0..1000 {
            assert!((s.betas[t] - betas[t]).abs() <= 1e-11 * betas[t], "{name} beta {t}");
            assert!((s.alphas_cumprod[t] - abar[t]).abs() <= 1e-11 * abar[t], "{name} abar {t}");
            assert!((s.posterior_variance(t) - post[t]).abs() <= 1e-11 * post[t].max(1e-300), "{name} posterior {t}");
        }
    }
}

#[test]
fn every_sampler_trace_matches() {
    let dir = common::fixture_dir("PERSONA_GESTOR_DIFFUSION_FIXTURES", "diffusion");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            (n.starts_with("ddim_") || n.starts_with("ddpm_")) && n.ends_with(".safetensors")
        })
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no ddim_*/ddpm_* fixture in {}", dir.display());
    for file in &files {
        check_trace(&std::fs::read(file).expect("read"), &file.display().to_string());
    }
}

fn check_trace(bytes: &[u8], label: &str) {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).expect("header");
    let info: serde_json::Value =
        serde_json::from_str(&meta.metadata().as_ref().expect("metadata")["fixture_info"]).expect("json");
    let schedule = schedule_named(info["schedule"].as_str().expect("schedule"));
    let kind = match info["kind"].as_str() {
        Some("ddim") => SamplerKind::Ddim {
            steps: info["S"].as_u64().expect("S") as usize,
            eta: info["eta"].as_f64().expect("eta"),
            grid: TimestepGrid::Trailing,
        },
        Some("ddpm") => SamplerKind::Ddpm,
        other => panic!("{label}: unknown kind {other:?}"),
    };
    let (_, ts) = read_f64(bytes, "timesteps").expect("timesteps");
    let want_ts: Vec<usize> = ts.iter().map(|&t| t as usize).collect();
    assert_eq!(kind.timesteps(1000), want_ts, "{label}: timesteps");

    let (shape, x_t) = read_f64(bytes, "x_T").expect("x_T");
    let shape3 = [shape[0], shape[1], shape[2]];
    let device = common::device();
    let x = Tensor::<3>::from_data(TensorData::new(x_t.iter().map(|&v| v as f32).collect::<Vec<_>>(), shape3), &device);
    let draws = match read_f64(bytes, "z") {
        Ok((zs, z)) => chunks(&z, zs[0]).into_iter().map(|c| c.into_iter().map(|v| v as f32).collect()).collect(),
        Err(_) => Vec::new(),
    };
    let mut noise = ReplayNoise::new(draws);

    // Saved states: DDIM keeps every state, DDPM every 100 steps.
    let (saved_at, states) = match read_f64(bytes, "states") {
        Ok((s, data)) => ((0..s[0]).collect::<Vec<_>>(), chunks(&data, s[0])),
        Err(_) => {
            let (s, data) = read_f64(bytes, "states_saved").expect("states_saved");
            let (_, at) = read_f64(bytes, "saved_num_steps_done").expect("saved steps");
            (at.iter().map(|&v| v as usize).collect(), chunks(&data, s[0]))
        }
    };
    assert!(rel_err(&common::values(&x), &states[0]) <= STATE_TOL);
    let mut worst = 0.0f64;
    let mut compared = 0;
    let mut on_step = |e: &persona_gestor_model::sampler::StepEvent<'_>| {
        let done = e.index + 1;
        if let Some(pos) = saved_at.iter().position(|&s| s == done) {
            let err = rel_err(&common::values(e.state), &states[pos]);
            worst = worst.max(err);
            compared += 1;
            assert!(err <= STATE_TOL, "{label}: state after {done} steps off by {err:e} (relative)");
        }
        ControlFlow::Continue(())
    };
    sample(&FakeEps, &schedule, kind, x, &mut noise, &mut on_step).expect("sampling");
    assert_eq!(compared, saved_at.len() - 1, "{label}: every saved state compared");
}

#[test]
fn cancellation_stops_between_steps() {
    let device = common::device();
    let schedule = NoiseSchedule::new(BetaSchedule::LDM, 1000);
    let x = Tensor::<3>::zeros([1, 4, 3], &device);
    let mut seen = 0;
    let res = sample(&FakeEps, &schedule, SamplerKind::default(), x, &mut ReplayNoise::new(vec![]), &mut |_| {
        seen += 1;
        if seen == 3 { ControlFlow::Break(()) } else { ControlFlow::Continue(()) }
    });
    assert!(matches!(res, Err(persona_gestor_model::ModelError::Cancelled)));
    assert_eq!(seen, 3);
}

#[test]
fn clipping_bounds_the_denoised_estimate() {
    use persona_gestor_model::sampler::sample_clipped;
    // A poor denoiser (ε̂ = 0) on the LDM schedule: unclipped, two DDIM steps land near
    // x_T/√ᾱ₉₉₉ ≈ 1e6; clipped at ±6 the sample stays within ±6.
    struct Zero;
    impl Denoiser for Zero {
        fn predict(&self, x: Tensor<3>, _t: usize) -> Result<Tensor<3>> {
            Ok(x.zeros_like())
        }
    }
    let device = common::device();
    let schedule = NoiseSchedule::new(BetaSchedule::LDM, 1000);
    let x = Tensor::<3>::from_data(TensorData::new(vec![0.5f32; 12], [1, 4, 3]), &device);
    let kind = SamplerKind::Ddim { steps: 2, eta: 0.0, grid: TimestepGrid::Trailing };
    let raw =
        sample(&Zero, &schedule, kind, x.clone(), &mut ReplayNoise::new(vec![]), &mut |_| ControlFlow::Continue(()))
            .expect("raw");
    let clipped = sample_clipped(&Zero, &schedule, kind, x, &mut ReplayNoise::new(vec![]), Some(6.0), &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("clipped");
    let max = |t: &Tensor<3>| common::values(t).iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(max(&raw) > 1e5, "{}", max(&raw));
    assert!(max(&clipped) <= 6.0 + 1e-3, "{}", max(&clipped));
}
