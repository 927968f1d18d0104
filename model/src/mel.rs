//! Light log-mel local extractor for small models trained from scratch.
//!
//! Frames use WavLM's geometry (400-sample window, 320-sample hop, no centre padding) so that
//! token k covers samples [320k, 320k + 400) with either extractor and the downsampler sees
//! the same token grid.

use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex};
use serde::{Deserialize, Serialize};

/// Log-mel settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogMelConfig {
    /// Number of mel bands (the token width).
    pub n_mels: usize,
    /// FFT size (≥ window).
    #[serde(default = "default_fft")]
    pub n_fft: usize,
    /// Lowest band edge in Hz.
    #[serde(default)]
    pub f_min: f64,
    /// Highest band edge in Hz.
    #[serde(default = "default_fmax")]
    pub f_max: f64,
    /// How band powers become token values.
    #[serde(default, skip_serializing_if = "MelScaling::is_absolute")]
    pub scaling: MelScaling,
    /// Append the [`PROSODY_CHANNELS`](crate::prosody::PROSODY_CHANNELS) voice-independent
    /// prosody channels ([`crate::prosody`]) after the bands.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub prosody: bool,
}

/// The log10 band power [`MelScaling::LineRelative`] puts every line's peak at.
pub const LINE_RELATIVE_PEAK: f32 = 1.25;

/// How [`LogMel`] scales band powers into tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MelScaling {
    /// log10 power floored 8 decades below the line's peak, then (x + 4)/4 (configs without
    /// the field). The tokens move with the recording's level, and a recording's noise floor
    /// reads as sound where synthetic speech has digital silence.
    #[default]
    Absolute,
    /// Relative to the line: each band floored 1 decade above its quietest tenth of the line
    /// (its noise floor; never lower than 8 decades under the peak), then placed so the line's
    /// peak lands where [`Absolute`](Self::Absolute) puts a peak of 10^1.25, the synthetic
    /// corpus's typical one ((x − peak + 1.25 + 4)/4): a network trained on absolute tokens
    /// reads the corpus's lines much as before, and neither the level nor a stationary noise
    /// floor changes what silence looks like.
    LineRelative,
}

impl MelScaling {
    fn is_absolute(&self) -> bool {
        *self == Self::Absolute
    }
}

fn default_fft() -> usize {
    512
}
fn default_fmax() -> f64 {
    8000.0
}

pub use crate::tokens::{HOP, WINDOW};

impl LogMelConfig {
    /// `n_mels` bands over 0–8 kHz with a 512-point FFT, absolute scaling, no prosody.
    pub fn new(n_mels: usize) -> Self {
        Self {
            n_mels,
            n_fft: default_fft(),
            f_min: 0.0,
            f_max: default_fmax(),
            scaling: MelScaling::Absolute,
            prosody: false,
        }
    }

    /// The voice-robust front end: `n_mels` bands scaled relative to the line, then prosody.
    pub fn voice_robust(n_mels: usize) -> Self {
        Self { scaling: MelScaling::LineRelative, prosody: true, ..Self::new(n_mels) }
    }

    /// Width of one token: the bands, and the prosody channels when on.
    pub fn token_dim(&self) -> usize {
        self.n_mels + if self.prosody { crate::prosody::PROSODY_CHANNELS } else { 0 }
    }
}

/// A planned log-mel transform.
#[derive(Clone)]
pub struct LogMel {
    config: LogMelConfig,
    fft: Arc<dyn RealToComplex<f32>>,
    window: Vec<f32>,
    /// Triangular filters as (first bin, weights over their non-zero bins): each covers a few
    /// bins of the n_fft/2 + 1, so a frame costs a few hundred products, not 80 × 257.
    filters: Vec<(usize, Vec<f32>)>,
    /// The prosody analysis, when the config asks for it.
    prosody: Option<crate::prosody::Prosody>,
}

impl std::fmt::Debug for LogMel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogMel").field("config", &self.config).finish_non_exhaustive()
    }
}

fn hz_to_mel(hz: f64) -> f64 {
    2595.0 * (1.0 + hz / 700.0).log10()
}
fn mel_to_hz(mel: f64) -> f64 {
    700.0 * (10f64.powf(mel / 2595.0) - 1.0)
}

impl LogMel {
    /// Plans the FFT and builds the filterbank (HTK mel scale, area-normalised triangles).
    pub fn new(config: LogMelConfig) -> Self {
        let n_fft = config.n_fft.max(WINDOW);
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(n_fft);
        let window = (0..WINDOW)
            .map(|i| (0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / WINDOW as f64).cos()) as f32)
            .collect();
        let bins = n_fft / 2 + 1;
        let sr = f64::from(crate::audio::MODEL_SAMPLE_RATE);
        let (m0, m1) = (hz_to_mel(config.f_min), hz_to_mel(config.f_max.min(sr / 2.0)));
        let edges: Vec<f64> =
            (0..config.n_mels + 2).map(|i| mel_to_hz(m0 + (m1 - m0) * i as f64 / (config.n_mels + 1) as f64)).collect();
        let filters = (0..config.n_mels)
            .map(|m| {
                let (lo, c, hi) = (edges[m], edges[m + 1], edges[m + 2]);
                let norm = 2.0 / (hi - lo);
                let dense: Vec<f32> = (0..bins)
                    .map(|b| {
                        let f = b as f64 * sr / n_fft as f64;
                        let w = if f <= lo || f >= hi {
                            0.0
                        } else if f <= c {
                            (f - lo) / (c - lo)
                        } else {
                            (hi - f) / (hi - c)
                        };
                        (w * norm) as f32
                    })
                    .collect();
                let first = dense.iter().position(|&w| w != 0.0).unwrap_or(0);
                let last = dense.iter().rposition(|&w| w != 0.0).map_or(first, |l| l + 1);
                (first, dense[first..last].to_vec())
            })
            .collect();
        let prosody = config.prosody.then(crate::prosody::Prosody::new);
        Self { config: LogMelConfig { n_fft, ..config }, fft, window, filters, prosody }
    }

    /// The settings.
    pub fn config(&self) -> &LogMelConfig {
        &self.config
    }

    /// Tokens for `samples` samples: ⌊(L − 400)/320⌋ + 1, or 0 when shorter than a window.
    pub fn num_tokens(samples: usize) -> usize {
        if samples < WINDOW { 0 } else { (samples - WINDOW) / HOP + 1 }
    }

    /// Tokens, row-major [T', token_dim]: the bands scaled to roughly [−1, 1] as
    /// [`MelScaling`] says, then the prosody channels when the config has them.
    pub fn compute(&self, samples: &[f32]) -> Vec<f32> {
        let (t, n) = (Self::num_tokens(samples.len()), self.config.n_mels);
        let mut bands = self.log_bands(samples);
        let peak = bands.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for b in 0..n {
            let floor = match self.config.scaling {
                MelScaling::Absolute => peak - 8.0,
                MelScaling::LineRelative => {
                    let column: Vec<f32> = (0..t).map(|k| bands[k * n + b]).collect();
                    (crate::prosody::quantile(&column, 0.1) + 1.0).max(peak - 8.0)
                }
            };
            (0..t).for_each(|k| bands[k * n + b] = bands[k * n + b].max(floor));
        }
        // Onset strength reads the floored bands in decades, before they are scaled.
        let extra = self.prosody.as_ref().map(|p| p.compute(samples, t, &bands, n));
        match self.config.scaling {
            MelScaling::Absolute => bands.iter_mut().for_each(|v| *v = (*v + 4.0) / 4.0),
            MelScaling::LineRelative => {
                bands.iter_mut().for_each(|v| *v = (*v - peak + LINE_RELATIVE_PEAK + 4.0) / 4.0)
            }
        }
        let Some(extra) = extra else { return bands };
        let p = crate::prosody::PROSODY_CHANNELS;
        let mut out = Vec::with_capacity(t * (n + p));
        for k in 0..t {
            out.extend_from_slice(&bands[k * n..(k + 1) * n]);
            out.extend_from_slice(&extra[k * p..(k + 1) * p]);
        }
        out
    }

    /// log10 band powers, row-major [T', n_mels], floored at 1e-10.
    pub(crate) fn log_bands(&self, samples: &[f32]) -> Vec<f32> {
        let t = Self::num_tokens(samples.len());
        let n_fft = self.config.n_fft;
        let mut input = self.fft.make_input_vec();
        let mut spectrum = self.fft.make_output_vec();
        let mut scratch = self.fft.make_scratch_vec();
        let mut out = Vec::with_capacity(t * self.config.n_mels);
        let mut power = vec![0.0f32; n_fft / 2 + 1];
        for k in 0..t {
            let frame = &samples[k * HOP..k * HOP + WINDOW];
            input.iter_mut().for_each(|v| *v = 0.0);
            for ((dst, s), w) in input.iter_mut().zip(frame).zip(&self.window) {
                *dst = s * w;
            }
            // Buffers are sized by the planner itself, so this cannot fail.
            let _ = self.fft.process_with_scratch(&mut input, &mut spectrum, &mut scratch);
            for (p, c) in power.iter_mut().zip(&spectrum) {
                *p = c.norm_sqr();
            }
            for (first, filt) in &self.filters {
                let e: f32 = filt.iter().zip(&power[*first..]).map(|(a, b)| a * b).sum();
                out.push(e.max(1e-10).log10());
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_count_and_tone_band() {
        let mel = LogMel::new(LogMelConfig::new(40));
        let tone: Vec<f32> =
            (0..16_000).map(|i| (2.0 * std::f32::consts::PI * 1000.0 * i as f32 / 16_000.0).sin()).collect();
        let tokens = mel.compute(&tone);
        assert_eq!(LogMel::num_tokens(16_000), 49);
        assert_eq!(tokens.len(), 49 * 40);
        // The band holding 1 kHz is the loudest in every frame.
        let frame = &tokens[20 * 40..21 * 40];
        let argmax = frame.iter().enumerate().fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a }).0;
        let centre =
            |m: usize| mel_to_hz(hz_to_mel(0.0) + (hz_to_mel(8000.0) - hz_to_mel(0.0)) * (m + 1) as f64 / 41.0);
        assert!((centre(argmax) - 1000.0).abs() < 150.0, "band {argmax} at {} Hz", centre(argmax));
        assert!(mel.compute(&[0.0; 399]).is_empty());
    }
}

/// The prosody channels as the log-mel front end appends them (here, not in `prosody`, so
/// that module does not depend on this one).
#[cfg(test)]
mod prosody_tests {
    use super::*;
    use crate::prosody::{PROSODY_CHANNELS, VOICED};

    fn channels(samples: &[f32]) -> Vec<[f32; PROSODY_CHANNELS]> {
        let mel =
            LogMel::new(LogMelConfig { scaling: MelScaling::LineRelative, prosody: true, ..LogMelConfig::new(40) });
        mel.compute(samples).chunks(40 + PROSODY_CHANNELS).map(|t| std::array::from_fn(|i| t[40 + i])).collect()
    }

    /// A vowel-like buzz at `f0` Hz: harmonics, faded in and out over 20 ms (a hard cut is a
    /// click, an onset of its own).
    fn buzz(seconds: f64, f0: f64, amp: f64) -> Vec<f32> {
        let n = (seconds * 16_000.0) as usize;
        (0..n)
            .map(|i| {
                let t = i as f64 / 16_000.0;
                let fade = (i.min(n - 1 - i) as f64 / 320.0).min(1.0);
                let wave: f64 = (1..8).map(|h| (std::f64::consts::TAU * f0 * h as f64 * t).sin() / h as f64).sum();
                (amp * fade * wave) as f32
            })
            .collect()
    }

    fn noise(n: usize, amp: f32, seed: u64) -> Vec<f32> {
        let mut rng = crate::noise::Xoshiro::new(seed);
        (0..n).map(|_| amp * (rng.uniform() as f32 * 2.0 - 1.0)).collect()
    }

    #[test]
    fn pitch_voicing_and_energy_follow_the_signal() {
        // 0.5 s silence, 0.5 s at 120 Hz, 0.5 s silence, 0.5 s at 240 Hz.
        let mut x = vec![0.0f32; 8000];
        x.extend(buzz(0.5, 120.0, 0.2));
        x.extend(vec![0.0; 8000]);
        x.extend(buzz(0.5, 240.0, 0.2));
        let c = channels(&x);
        // Tokens 30..45 are in the first buzz, 80..95 in the second, 5..20 and 55..70 silent.
        for k in (30..45).chain(80..95) {
            assert!(c[k][3] > 0.8, "voicing of token {k}: {:?}", c[k]);
            assert!(c[k][0] > 0.5 && c[k][1] > 0.5, "energy and level of token {k}: {:?}", c[k]);
        }
        for k in (5..20).chain(55..70) {
            assert_eq!(c[k], [0.0; PROSODY_CHANNELS], "silent token {k}");
        }
        // One octave apart (the median is one of the two: as many frames of each).
        assert!((c[87][4] - c[37][4] - 1.0).abs() < 0.05, "{:?} {:?}", c[37], c[87]);
        assert!(c[37][4].abs() < 0.05 || c[87][4].abs() < 0.05, "{:?} {:?}", c[37], c[87]);
        // The onsets of the two buzzes are the strongest rises.
        let flux: Vec<f32> = c.iter().map(|t| t[2]).collect();
        let peak = |r: std::ops::Range<usize>| r.max_by(|&a, &b| flux[a].total_cmp(&flux[b])).unwrap_or(0);
        assert!(peak(20..50).abs_diff(24) <= 2 && peak(70..99).abs_diff(74) <= 2, "{flux:?}");
    }

    #[test]
    fn level_and_a_noise_floor_change_little() {
        let mut x = vec![0.0f32; 8000];
        x.extend(buzz(0.5, 150.0, 0.2));
        x.extend(vec![0.0; 8000]);
        let clean = channels(&x);
        // 30 dB quieter, with white noise 25 dB under the buzz.
        let hiss = noise(x.len(), 0.2 * 0.056 * 1.7, 3);
        let degraded: Vec<f32> = x.iter().zip(&hiss).map(|(s, n)| 0.0316 * (s + n)).collect();
        let noisy = channels(&degraded);
        for k in 30..45 {
            for ch in [0, 1, 3] {
                assert!(
                    (clean[k][ch] - noisy[k][ch]).abs() < 0.2,
                    "token {k} channel {ch}: {:?} {:?}",
                    clean[k],
                    noisy[k]
                );
            }
        }
        for k in (5..20).chain(60..70) {
            assert!(noisy[k][0] < 0.1 && noisy[k][1] < 0.25 && noisy[k][3] < VOICED, "token {k}: {:?}", noisy[k]);
        }
    }
}
