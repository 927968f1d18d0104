//! The sampler's v-prediction path (distilled students): an exact v-oracle lands on its x₀ in
//! any number of DDIM steps from t = N − 1, where the ε form cannot in f32.

use std::ops::ControlFlow;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::Result;
use persona_gestor_model::net::PersonaGestorConfig;
use persona_gestor_model::noise::FrameNoise;
use persona_gestor_model::sampler::{Denoiser, Prediction, SamplerKind, Staircase, StartNoise, WholeSequence};
use persona_gestor_model::schedule::{BetaSchedule, NoiseSchedule, TimestepGrid};

const SHAPE: [usize; 3] = [1, 12, 5];

/// Knows the clean sample and returns the exact v (or ε) of any x_t on the path to it.
struct Oracle {
    x0: Tensor<3>,
    schedule: NoiseSchedule,
    prediction: Prediction,
}

impl Denoiser for Oracle {
    fn predict(&self, x: Tensor<3>, t: usize) -> Result<Tensor<3>> {
        let (sa, sb) = self.schedule.q_sample_coefs(t);
        Ok(match self.prediction {
            // v = (√ᾱ·x − x₀)/√(1−ᾱ), and ε = (x − √ᾱ·x₀)/√(1−ᾱ).
            Prediction::V => (x * (sa as f32) - self.x0.clone()) * ((1.0 / sb) as f32),
            Prediction::Eps => (x - self.x0.clone() * (sa as f32)) * ((1.0 / sb) as f32),
        })
    }
}

fn ramp(scale: f32, offset: f32) -> Vec<f32> {
    (0..SHAPE.iter().product::<usize>()).map(|i| ((i as f32 * 0.37 + offset).sin()) * scale).collect()
}

/// Runs DDIM-`steps` (trailing grid, η = 0) from x_T = `z` and returns the sample.
fn run(prediction: Prediction, steps: usize, clip: Option<f64>, x0: &[f32], z: &[f32]) -> Vec<f32> {
    let device = Device::flex();
    let schedule = NoiseSchedule::new(BetaSchedule::LDM, 1000);
    let x0 = Tensor::<3>::from_data(TensorData::new(x0.to_vec(), SHAPE), &device);
    let z = Tensor::<3>::from_data(TensorData::new(z.to_vec(), SHAPE), &device);
    let oracle = Oracle { x0, schedule: schedule.clone(), prediction };
    let kind = SamplerKind::Ddim { steps, eta: 0.0, grid: TimestepGrid::Trailing };
    let whole = WholeSequence::new(&oracle, SHAPE[1]);
    let mut stairs = Staircase::new(
        whole,
        &schedule,
        kind,
        SHAPE,
        StartNoise::Tensor(z),
        FrameNoise::new(&[0], &[SHAPE[1]]),
        clip,
        device,
    )
    .expect("sampler")
    .predicting(prediction);
    let mut seen = 0;
    let out = stairs.advance(SHAPE[1], &mut |_| {
        seen += 1;
        ControlFlow::Continue(())
    });
    assert_eq!(seen, steps, "one update per step");
    out.expect("sample").into_data().try_into_vec::<f32>().expect("f32")
}

/// Max |a − b|, NaN when either holds a NaN (so no tolerance passes it).
fn max_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, |m, d| if m.is_nan() || d.is_nan() { f32::NAN } else { m.max(d) })
}

#[test]
fn an_exact_v_network_lands_on_its_sample_in_one_to_twenty_steps() {
    let (x0, z) = (ramp(1.5, 0.0), ramp(1.0, 2.0));
    for steps in [1, 2, 4, 20] {
        let got = run(Prediction::V, steps, None, &x0, &z);
        let err = max_err(&got, &x0);
        assert!(err < 1e-4, "DDIM-{steps}: max error {err}");
    }
}

#[test]
fn the_clamp_bounds_a_v_networks_estimate() {
    let (x0, z) = (ramp(3.0, 0.5), ramp(1.0, 1.0));
    // A clamp above every value changes nothing; one below caps the one-step sample.
    let loose = run(Prediction::V, 1, Some(6.0), &x0, &z);
    assert!(max_err(&loose, &x0) < 1e-4);
    let tight = run(Prediction::V, 1, Some(1.0), &x0, &z);
    let want: Vec<f32> = x0.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
    assert!(max_err(&tight, &want) < 1e-4, "{}", max_err(&tight, &want));
}

#[test]
fn an_exact_eps_network_cannot_take_one_step_from_the_noisiest_step_in_f32() {
    // ᾱ₉₉₉ ≈ 4.9e-13: x̂₀ = (x − √(1−ᾱ)·ε̂)/√ᾱ magnifies ε̂'s f32 rounding about 1.4e6 times.
    let (x0, z) = (ramp(1.5, 0.0), ramp(1.0, 2.0));
    let got = run(Prediction::Eps, 1, None, &x0, &z);
    assert!(max_err(&got, &x0) > 1e-2, "{}", max_err(&got, &x0));
}

#[test]
fn configs_without_the_field_predict_eps() {
    // The demo config (a v-network's) without its `prediction`, as configs were written
    // before the field existed.
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/demo/persona_gestor_demo.json"))
        .expect("demo config");
    let mut json: serde_json::Value = serde_json::from_str(&text).expect("json");
    assert_eq!(json["prediction"], serde_json::json!("v"), "the demo network predicts v");
    json.as_object_mut().expect("object").remove("prediction");
    let cfg: PersonaGestorConfig = serde_json::from_value(json).expect("parses");
    assert_eq!(cfg.prediction, Prediction::Eps);
    let student = PersonaGestorConfig { prediction: Prediction::V, ..cfg };
    let back: PersonaGestorConfig =
        serde_json::from_str(&serde_json::to_string(&student).expect("json")).expect("parses");
    assert_eq!(back.prediction, Prediction::V);
}
