//! Voice-independent prosody channels beside the log-mel bands: what a gesture follows in
//! speech (when it is loud, where syllables start, whether it is voiced and how the pitch
//! moves) measured against the line itself, so that a voice, a level, a room or a stationary
//! noise floor the network never heard changes them little.
//!
//! Every channel is normalised over the whole line (its noise floor, its loudest frames, its
//! median pitch), which the condition has: it is computed once per line before the first
//! chunk. Token geometry is the log-mel's (token k reads the audio around samples
//! [320k, 320k + 400)).

use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex};

use crate::tokens::{HOP, WINDOW};

/// Channels per token: energy, level, onset strength, voicing, pitch.
pub const PROSODY_CHANNELS: usize = 5;

/// Samples of the pitch analysis window around a token (40 ms: two periods at 50 Hz).
const PITCH_WINDOW: usize = 640;
/// Autocorrelation FFT size (≥ window + longest lag, so no lag wraps).
const PITCH_FFT: usize = 1024;
/// Lags searched, in samples at 16 kHz: 400 Hz down to 62.5 Hz.
const MIN_LAG: usize = 40;
const MAX_LAG: usize = 256;
/// A frame is voiced above this normalised autocorrelation peak.
pub const VOICED: f32 = 0.45;

/// The quantile `q` (0–1) of `v`, nearest rank; 0 for an empty slice.
pub(crate) fn quantile(v: &[f32], q: f64) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f32::total_cmp);
    s[((q.clamp(0.0, 1.0) * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)]
}

/// A planned prosody analysis.
#[derive(Clone)]
pub struct Prosody {
    fft: Arc<dyn RealToComplex<f32>>,
    inverse: Arc<dyn realfft::ComplexToReal<f32>>,
    window: Vec<f32>,
    /// The window's own autocorrelation, to undo its taper at each lag.
    window_acf: Vec<f32>,
}

impl std::fmt::Debug for Prosody {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prosody").finish_non_exhaustive()
    }
}

impl Default for Prosody {
    fn default() -> Self {
        Self::new()
    }
}

impl Prosody {
    /// Plans the FFTs of the pitch analysis.
    pub fn new() -> Self {
        let mut planner = RealFftPlanner::<f32>::new();
        let fft = planner.plan_fft_forward(PITCH_FFT);
        let inverse = planner.plan_fft_inverse(PITCH_FFT);
        let window: Vec<f32> = (0..PITCH_WINDOW)
            .map(|i| (0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / PITCH_WINDOW as f64).cos()) as f32)
            .collect();
        let window_acf = (0..=MAX_LAG)
            .map(|lag| {
                let s: f32 = (0..PITCH_WINDOW - lag).map(|i| window[i] * window[i + lag]).sum();
                s.max(1e-6)
            })
            .collect();
        Self { fft, inverse, window, window_acf }
    }

    /// Prosody of `tokens` tokens of `samples` (16 kHz), given the line's floored log-mel
    /// bands `mel` ([tokens, bands], log10 power, as [`crate::mel::LogMel`] floors them): row-major
    /// [tokens, [`PROSODY_CHANNELS`]], each channel roughly in [0, 1] (pitch in [−1, 1]).
    pub fn compute(&self, samples: &[f32], tokens: usize, mel: &[f32], bands: usize) -> Vec<f32> {
        let power: Vec<f32> = (0..tokens)
            .map(|k| {
                let frame = &samples[k * HOP..(k * HOP + WINDOW).min(samples.len())];
                frame.iter().map(|s| s * s).sum::<f32>() / WINDOW as f32
            })
            .collect();
        // Energy: RMS over the noise floor (power subtraction of twice the quietest decile's
        // power), relative to the line's loudest frames, as the corpus teacher reads loudness.
        let noise = quantile(&power, 0.1);
        let energy: Vec<f32> = power.iter().map(|&p| (p - 2.0 * noise).max(0.0).sqrt()).collect();
        let top = quantile(&energy, 0.99).max(1e-9);
        // Level in dB between the floor and the speech level, at least a 20 dB range.
        let db: Vec<f32> = power.iter().map(|&p| 10.0 * p.max(1e-12).log10()).collect();
        let (floor_db, peak_db) = (quantile(&db, 0.1) + 3.0, quantile(&db, 0.99));
        let range = (peak_db - floor_db).max(20.0);
        // Onset strength: rise of the floored bands from the token before, averaged over bands.
        let flux: Vec<f32> = (0..tokens)
            .map(|k| {
                if k == 0 {
                    return 0.0;
                }
                let (a, b) = (&mel[(k - 1) * bands..k * bands], &mel[k * bands..(k + 1) * bands]);
                a.iter().zip(b).map(|(p, q)| (q - p).max(0.0)).sum::<f32>() / bands as f32
            })
            .collect();
        let flux_scale = quantile(&flux, 0.95).max(1e-6);
        let (voicing, lag) = self.periodicity(samples, tokens);
        let voiced_f0: Vec<f32> =
            voicing.iter().zip(&lag).filter(|(v, _)| **v > VOICED).map(|(_, &l)| (16_000.0 / l).log2()).collect();
        let median = quantile(&voiced_f0, 0.5);
        let mut out = Vec::with_capacity(tokens * PROSODY_CHANNELS);
        for k in 0..tokens {
            let pitch = if voicing[k] > VOICED { ((16_000.0 / lag[k]).log2() - median).clamp(-1.0, 1.0) } else { 0.0 };
            out.extend_from_slice(&[
                (energy[k] / top).min(1.5),
                ((db[k] - floor_db) / range).clamp(0.0, 1.5),
                (flux[k] / flux_scale).min(3.0) / 3.0,
                voicing[k],
                pitch,
            ]);
        }
        out
    }

    /// Per token, the normalised autocorrelation peak over the pitch lags (0–1) and its lag in
    /// samples (refined by a parabola through the peak).
    fn periodicity(&self, samples: &[f32], tokens: usize) -> (Vec<f32>, Vec<f32>) {
        let mut input = self.fft.make_input_vec();
        let mut spectrum = self.fft.make_output_vec();
        let mut acf = self.inverse.make_output_vec();
        let (mut voicing, mut lags) = (Vec::with_capacity(tokens), Vec::with_capacity(tokens));
        for k in 0..tokens {
            // Centred on the token's window.
            let centre = k * HOP + WINDOW / 2;
            let start = centre as isize - (PITCH_WINDOW / 2) as isize;
            input.iter_mut().for_each(|v| *v = 0.0);
            let mut mean = 0.0f32;
            let mut n = 0usize;
            for i in 0..PITCH_WINDOW {
                if let Some(&s) = usize::try_from(start + i as isize).ok().and_then(|j| samples.get(j)) {
                    mean += s;
                    n += 1;
                }
            }
            mean /= n.max(1) as f32;
            for (i, dst) in input.iter_mut().take(PITCH_WINDOW).enumerate() {
                if let Some(&s) = usize::try_from(start + i as isize).ok().and_then(|j| samples.get(j)) {
                    *dst = (s - mean) * self.window[i];
                }
            }
            // Buffers come from the planners, so neither transform can fail.
            let _ = self.fft.process(&mut input, &mut spectrum);
            spectrum.iter_mut().for_each(|c| *c = realfft::num_complex::Complex::new(c.norm_sqr(), 0.0));
            let _ = self.inverse.process(&mut spectrum, &mut acf);
            let r0 = acf[0] / self.window_acf[0];
            if !(r0 > 1e-10) {
                voicing.push(0.0);
                lags.push(MIN_LAG as f32);
                continue;
            }
            let r = |lag: usize| acf[lag] / self.window_acf[lag] / r0;
            // The shortest lag whose peak comes within 10 % of the highest: a period's multiples
            // correlate as well as the period itself, and picking them halves the pitch.
            let highest = (MIN_LAG..=MAX_LAG).map(r).fold(f32::MIN, f32::max);
            let best = (MIN_LAG + 1..MAX_LAG)
                .find(|&l| r(l) >= 0.9 * highest && r(l) >= r(l - 1) && r(l) >= r(l + 1))
                .unwrap_or_else(|| (MIN_LAG..=MAX_LAG).fold(MIN_LAG, |a, l| if r(l) > r(a) { l } else { a }));
            let value = r(best);
            let refined = if best > MIN_LAG && best < MAX_LAG {
                let (a, b, c) = (r(best - 1), value, r(best + 1));
                let d = a - 2.0 * b + c;
                if d < 0.0 { best as f32 + 0.5 * (a - c) / d } else { best as f32 }
            } else {
                best as f32
            };
            voicing.push(value.clamp(0.0, 1.0));
            lags.push(refined.clamp(MIN_LAG as f32, MAX_LAG as f32));
        }
        (voicing, lags)
    }
}
