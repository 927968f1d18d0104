//! One-step denoising of held-out motion by noise level (`persona-gestor denoise`): noise each
//! line's teacher motion to step t, ask the network for x̂₀ once, and compare it with the
//! truth. Seconds per checkpoint, where sampling and scoring a report takes minutes, and it
//! says at which noise levels a network loses the motion (on the demo's schedule x̂₀ stops
//! following x_t between t ≈ 300 and 600). It scores the network on noised data, not on its
//! own trajectory, so it complements a sampled report rather than replacing it: a v-network
//! that probed as well as an ε-network still sampled far smaller motion.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::ModelError;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::PersonaGestorNet;
use persona_gestor_model::noise::Xoshiro;
use persona_gestor_model::sampler::DEFAULT_CLIP;
use persona_gestor_motion::MotionPipeline;

use crate::eval::load_lines;

/// How x̂₀ compares with x₀ at one noise level, each the mean over lines. All three look at
/// deviations from each channel's clip mean, the motion a player sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelRow {
    /// The step.
    pub t: usize,
    /// ᾱ_t.
    pub alpha_bar: f64,
    /// ‖x̂₀ − x₀‖² / ‖x₀ − mean‖²: 0 is perfect, 1 is as far as the clip mean is.
    pub error: f64,
    /// Least-squares slope of x̂₀'s deviations on x₀'s: 1 follows the motion fully, 0 not at all.
    pub slope: f64,
    /// RMS deviation of x̂₀ over that of x₀: below 1 the estimate moves less than the truth.
    pub spread: f64,
}

/// [`LevelRow`]'s error, slope and spread of `estimate` against `truth`, both [frames, dim]
/// row-major. A truth that does not move (every channel constant) gives NaN.
pub fn compare(truth: &[f32], estimate: &[f32], dim: usize) -> (f64, f64, f64) {
    let frames = truth.len() / dim.max(1);
    let (mut cross, mut var_t, mut var_e, mut err) = (0.0, 0.0, 0.0, 0.0);
    for c in 0..dim {
        let mean = |v: &[f32]| (0..frames).map(|f| f64::from(v[f * dim + c])).sum::<f64>() / frames.max(1) as f64;
        let (mt, me) = (mean(truth), mean(estimate));
        for f in 0..frames {
            let (x, y) = (f64::from(truth[f * dim + c]), f64::from(estimate[f * dim + c]));
            cross += (x - mt) * (y - me);
            var_t += (x - mt).powi(2);
            var_e += (y - me).powi(2);
            err += (y - x).powi(2);
        }
    }
    if var_t == 0.0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    (err / var_t, cross / var_t, (var_e / var_t).sqrt())
}

/// Probes `checkpoint` (one of our networks, ε or v) on the lines of `heldout` (a folder with
/// `metadata.csv` and each line's teacher BVH beside its WAV) at `levels`. The noise of each
/// (line, level) comes from `seed`; x̂₀ is clamped to ±[`DEFAULT_CLIP`] as the sampler does.
pub fn denoise_levels(
    checkpoint: &Path,
    heldout: &Path,
    levels: &[usize],
    seed: u64,
    device: &Device,
) -> Result<Vec<LevelRow>, ModelError> {
    let net = PersonaGestorNet::load(checkpoint, device)?;
    let n = net.config().diffusion_steps;
    if levels.is_empty() {
        return Err(ModelError::InvalidInput("no noise level to probe".into()));
    }
    if let Some(&bad) = levels.iter().find(|&&t| t >= n) {
        return Err(ModelError::InvalidInput(format!("noise level {bad} is not a step of the {n}-step schedule")));
    }
    let extractor = LocalExtractor::from_config(&net.config().local, None, device)?;
    let pipe = MotionPipeline::load(&checkpoint.with_extension("pipeline.json"))
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let d = net.config().motion_channels;
    if pipe.dim() != d {
        return Err(ModelError::InvalidInput(format!(
            "{} has {} channels, its pipeline {}",
            checkpoint.display(),
            d,
            pipe.dim()
        )));
    }
    let schedule = net.schedule();
    let lines = load_lines(heldout, &pipe)?;
    let clip = DEFAULT_CLIP as f32;
    let mut sums = vec![(0.0, 0.0, 0.0, 0usize); levels.len()];
    for (li, line) in lines.iter().enumerate() {
        let frames = net.config().frames_for_seconds(line.audio.seconds()).min(line.teacher.len() / d);
        if frames == 0 {
            continue;
        }
        let truth = &line.teacher[..frames * d];
        let cond = net.condition(vec![(extractor.tokens(&line.audio, device)?, frames)])?;
        let x0 = Tensor::<3>::from_data(TensorData::new(truth.to_vec(), [1, frames, d]), device);
        for (k, &t) in levels.iter().enumerate() {
            let mut rng = Xoshiro::new(seed ^ ((li as u64) << 20) ^ t as u64);
            let z: Vec<f32> = (0..frames * d).map(|_| rng.normal() as f32).collect();
            let (a, b) = schedule.q_sample_coefs(t);
            let x_t = x0.clone() * (a as f32)
                + Tensor::<3>::from_data(TensorData::new(z, [1, frames, d]), device) * (b as f32);
            let estimate: Vec<f32> = net
                .predict_x0(x_t, &cond, &[t])?
                .clamp(-clip, clip)
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .map_err(|e| ModelError::InvalidInput(format!("{e:?}")))?;
            let (e, s, r) = compare(truth, &estimate, d);
            if e.is_finite() {
                let row = &mut sums[k];
                *row = (row.0 + e, row.1 + s, row.2 + r, row.3 + 1);
            }
        }
    }
    Ok(levels
        .iter()
        .zip(sums)
        .map(|(&t, (e, s, r, count))| {
            // No line with motion: nothing to say.
            let mean = |v: f64| if count == 0 { f64::NAN } else { v / count as f64 };
            LevelRow {
                t,
                alpha_bar: schedule.q_sample_coefs(t).0.powi(2),
                error: mean(e),
                slope: mean(s),
                spread: mean(r),
            }
        })
        .collect())
}

/// A markdown table of the rows.
pub fn level_table(rows: &[LevelRow]) -> String {
    let mut s = String::from("| t | ᾱ | x̂₀ error | slope on x₀ | spread |\n| ---: | ---: | ---: | ---: | ---: |\n");
    for r in rows {
        s += &format!("| {} | {:.2e} | {:.3} | {:.3} | {:.3} |\n", r.t, r.alpha_bar, r.error, r.slope, r.spread);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::compare;

    #[test]
    fn compare_scores_hand_made_estimates() {
        // Two channels over 8 frames with different means.
        let dim = 2;
        let truth: Vec<f32> = (0..8).flat_map(|f| [(f as f32 * 0.7).sin(), 3.0 + (f as f32 * 0.3).cos()]).collect();
        let mean = |c: usize| (0..8).map(|f| truth[f * dim + c]).sum::<f32>() / 8.0;
        let (m0, m1) = (mean(0), mean(1));
        let close = |a: f64, b: f64| (a - b).abs() < 1e-5;
        // The truth itself.
        let (e, s, r) = compare(&truth, &truth, dim);
        assert!(close(e, 0.0) && close(s, 1.0) && close(r, 1.0), "{e} {s} {r}");
        // Each channel's mean: as far as the mean, not following, not moving.
        let flat: Vec<f32> = (0..8).flat_map(|_| [m0, m1]).collect();
        let (e, s, r) = compare(&truth, &flat, dim);
        assert!(close(e, 1.0) && close(s, 0.0) && close(r, 0.0), "{e} {s} {r}");
        // Half the motion about the mean: error (1/2)² = 0.25, slope 0.5, spread 0.5.
        let half: Vec<f32> = truth
            .iter()
            .enumerate()
            .map(|(i, &v)| if i % 2 == 0 { m0 + 0.5 * (v - m0) } else { m1 + 0.5 * (v - m1) })
            .collect();
        let (e, s, r) = compare(&truth, &half, dim);
        assert!(close(e, 0.25) && close(s, 0.5) && close(r, 0.5), "{e} {s} {r}");
        // Twice the motion, shifted by 1: the shift adds 1 per value to the error.
        let var: f64 =
            truth.iter().enumerate().map(|(i, &v)| f64::from(v - if i % 2 == 0 { m0 } else { m1 }).powi(2)).sum();
        let double: Vec<f32> = truth
            .iter()
            .enumerate()
            .map(|(i, &v)| 1.0 + if i % 2 == 0 { m0 + 2.0 * (v - m0) } else { m1 + 2.0 * (v - m1) })
            .collect();
        let (e, s, r) = compare(&truth, &double, dim);
        assert!(close(e, 1.0 + 16.0 / var) && close(s, 2.0) && close(r, 2.0), "{e} {s} {r}");
        // A still truth says nothing.
        assert!(compare(&[1.0; 8], &[0.5; 8], 2).0.is_nan());
    }
}
