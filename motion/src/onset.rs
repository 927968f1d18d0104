//! Speech onsets by spectral flux (for BeatAlign's audio beats), in seconds.

use realfft::RealFftPlanner;

/// Onset-detector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnsetConfig {
    /// FFT window in samples.
    pub window: usize,
    /// Hop in samples.
    pub hop: usize,
    /// Peaks must exceed the local mean of the flux by this many local standard deviations.
    pub threshold: f64,
    /// Minimum gap between onsets, seconds.
    pub min_gap: f64,
}

impl Default for OnsetConfig {
    fn default() -> Self {
        // 32 ms windows, 10 ms hop at 16 kHz.
        Self { window: 512, hop: 160, threshold: 1.0, min_gap: 0.1 }
    }
}

/// Half-wave-rectified log-magnitude spectral flux per hop.
pub fn spectral_flux(samples: &[f32], cfg: &OnsetConfig) -> Vec<f64> {
    if samples.len() < cfg.window || cfg.hop == 0 {
        return Vec::new();
    }
    let fft = RealFftPlanner::<f32>::new().plan_fft_forward(cfg.window);
    let window: Vec<f32> = (0..cfg.window)
        .map(|i| (0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / cfg.window as f64).cos()) as f32)
        .collect();
    let mut input = fft.make_input_vec();
    let mut spec = fft.make_output_vec();
    let mut prev: Option<Vec<f64>> = None;
    let frames = (samples.len() - cfg.window) / cfg.hop + 1;
    let mut flux = Vec::with_capacity(frames);
    for f in 0..frames {
        for (i, v) in input.iter_mut().enumerate() {
            *v = samples[f * cfg.hop + i] * window[i];
        }
        // The buffers come from the planner, so processing cannot fail.
        let _ = fft.process(&mut input, &mut spec);
        let mag: Vec<f64> = spec.iter().map(|c| (1.0 + 100.0 * f64::from(c.norm())).ln()).collect();
        flux.push(prev.as_ref().map_or(0.0, |p| mag.iter().zip(p).map(|(m, q)| (m - q).max(0.0)).sum()));
        prev = Some(mag);
    }
    flux
}

/// Onset times in seconds: local maxima of the flux above an adaptive threshold
/// (mean + `threshold`·std over ±0.25 s), at least `min_gap` apart.
pub fn detect_onsets(samples: &[f32], sample_rate: u32, cfg: &OnsetConfig) -> Vec<f64> {
    let flux = spectral_flux(samples, cfg);
    let hop_s = cfg.hop as f64 / f64::from(sample_rate);
    let half = ((0.25 / hop_s).round() as usize).max(1);
    let mut onsets: Vec<f64> = Vec::new();
    for t in 1..flux.len().saturating_sub(1) {
        if !(flux[t] > flux[t - 1] && flux[t] >= flux[t + 1]) {
            continue;
        }
        let (lo, hi) = (t.saturating_sub(half), (t + half + 1).min(flux.len()));
        let w = &flux[lo..hi];
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        let std = (w.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        if flux[t] <= mean + cfg.threshold * std || flux[t] <= 1e-9 {
            continue;
        }
        // Time of the frame centre.
        let time = (t * cfg.hop + cfg.window / 2) as f64 / f64::from(sample_rate);
        if onsets.last().is_none_or(|&last| time - last >= cfg.min_gap) {
            onsets.push(time);
        }
    }
    onsets
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clicks_are_found_at_their_times() {
        let sr = 16_000;
        let mut x = vec![0.0f32; sr as usize * 3];
        let times = [0.5, 1.2, 2.0, 2.6];
        for &t in &times {
            let s = (t * f64::from(sr)) as usize;
            // A short decaying noise burst.
            for i in 0..800 {
                x[s + i] = ((i * 7919 % 97) as f32 / 97.0 - 0.5) * (-(i as f32) / 200.0).exp();
            }
        }
        let on = detect_onsets(&x, sr, &OnsetConfig::default());
        assert_eq!(on.len(), times.len(), "{on:?}");
        for (a, b) in on.iter().zip(times) {
            assert!((a - b).abs() < 0.03, "{a} vs {b}");
        }
    }
}
