//! Where a line's speech pauses, for pause settling: speech activity from the line's own
//! audio, band by band. A frame is speech when its mel bands stand, on average, far enough
//! above each band's own noise floor (its quietest tenth of the line). Broadband level against
//! a broadband floor ([`persona_gestor_motion::activity::speech_activity`], what the evaluation
//! measures with on clean audio) loses a soft speaker under stationary noise: on the real-voice
//! set's noisy copy of a spontaneous speaker (pink noise 10 dB under the speech) it found speech
//! in 3.6 % of the frames, where the clean copy has 59 %; this detector finds 44 %. Per band, the
//! noise is taken out where it is and the speech's formants stand out where they are.

use crate::mel::{HOP, LogMel, LogMelConfig, WINDOW};

/// Settings of [`speech_frames`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandActivity {
    /// Mel bands analysed (0–8 kHz).
    pub bands: usize,
    /// A token is speech when its mean band excess over the floors, in dB, is above this share
    /// of the line's loud tokens' (its 95th percentile) ...
    pub share: f32,
    /// ... and above this many dB.
    pub min_db: f32,
    /// Gaps shorter than this (seconds) are bridged: the pauses between words.
    pub bridge_seconds: f64,
    /// Bursts shorter than this (seconds) are dropped: clicks and breaths.
    pub min_speech_seconds: f64,
}

impl Default for BandActivity {
    fn default() -> Self {
        Self { bands: 40, share: 0.3, min_db: 4.0, bridge_seconds: 0.35, min_speech_seconds: 0.12 }
    }
}

/// Which of `frames` frames at `fps` of `samples` (16 kHz mono) hold speech.
pub fn speech_frames(samples: &[f32], fps: f64, frames: usize, config: &BandActivity) -> Vec<bool> {
    let mel = LogMel::new(LogMelConfig::new(config.bands.max(1)));
    let n = config.bands.max(1);
    let raw = mel.log_bands(samples);
    let t = raw.len() / n;
    if t == 0 {
        return vec![false; frames];
    }
    // A band of noise in one 25 ms window is a power of few degrees of freedom (its log
    // scatters by several dB around its mean): averaged over 100 ms it no longer reads as
    // standing above its own floor.
    let half = 2usize;
    let bands: Vec<f32> = (0..t)
        .flat_map(|k| {
            let (lo, hi) = (k.saturating_sub(half), (k + half + 1).min(t));
            let raw = &raw;
            (0..n).map(move |b| {
                let p: f32 = (lo..hi).map(|j| 10f32.powf(raw[j * n + b])).sum::<f32>() / (hi - lo) as f32;
                p.max(1e-10).log10()
            })
        })
        .collect();
    let floors: Vec<f32> =
        (0..n).map(|b| crate::prosody::quantile(&(0..t).map(|k| bands[k * n + b]).collect::<Vec<_>>(), 0.1)).collect();
    // Excess over the floors, in dB (log10 power × 10), of the quarter of the bands that stand
    // highest: the formants of a soft voice under noise are a few bands, and the mean of all
    // forty drowns them in the noise's.
    let top = (n / 4).max(1);
    let excess: Vec<f32> = (0..t)
        .map(|k| {
            let mut e: Vec<f32> = (0..n).map(|b| 10.0 * (bands[k * n + b] - floors[b]).max(0.0)).collect();
            e.sort_by(|a, b| b.total_cmp(a));
            e[..top].iter().sum::<f32>() / top as f32
        })
        .collect();
    let loud = crate::prosody::quantile(&excess, 0.95);
    let cut = (config.share * loud).max(config.min_db);
    // A frame reads the tokens whose window centres fall in it.
    let sr = f64::from(crate::audio::MODEL_SAMPLE_RATE);
    let centre = |k: usize| (k * HOP + WINDOW / 2) as f64 / sr;
    let mut speech = vec![false; frames];
    for (k, &e) in excess.iter().enumerate() {
        let f = (centre(k) * fps) as usize;
        if f < frames && e > cut {
            speech[f] = true;
        }
    }
    persona_gestor_motion::activity::close_runs(
        &mut speech,
        (config.bridge_seconds * fps).round() as usize,
        (config.min_speech_seconds * fps).round() as usize,
    );
    speech
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1 s burst of a vowel-like tone stack at `level`, then 2 s of pink-ish noise at
    /// `noise`, then the burst again, all at 16 kHz.
    fn burst_noise_burst(level: f32, noise: f32) -> Vec<f32> {
        let mut rng = crate::noise::Xoshiro::new(5);
        let (mut b0, mut b1) = (0.0f32, 0.0f32);
        (0..48_000)
            .map(|i| {
                let t = i as f32 / 16_000.0;
                let w = rng.uniform() as f32 * 2.0 - 1.0;
                // A crude pink: two leaky integrators of white noise.
                b0 = 0.99 * b0 + 0.1 * w;
                b1 = 0.6 * b1 + 0.4 * w;
                let hum = noise * (b0 + b1);
                let voiced = !(16_000..32_000).contains(&i);
                let vowel: f32 =
                    [220.0f32, 700.0, 1200.0, 2500.0].iter().map(|f| (std::f32::consts::TAU * f * t).sin()).sum();
                hum + if voiced { level * 0.25 * vowel * (1.0 + (std::f32::consts::TAU * 4.0 * t).sin()) } else { 0.0 }
            })
            .collect()
    }

    #[test]
    fn speech_stands_out_of_noise_band_by_band() {
        let fps = 20.0;
        for (level, noise) in [(0.3, 0.0), (0.3, 0.05), (0.05, 0.02)] {
            let x = burst_noise_burst(level, noise);
            let s = speech_frames(&x, fps, 60, &BandActivity::default());
            let speech = |r: std::ops::Range<usize>| r.clone().filter(|&f| s[f]).count() as f64 / r.len() as f64;
            assert!(speech(2..18) > 0.9, "level {level}, noise {noise}: the first burst {s:?}");
            assert!(speech(24..36) == 0.0, "level {level}, noise {noise}: the noise alone {s:?}");
            assert!(speech(42..58) > 0.9, "level {level}, noise {noise}: the second burst {s:?}");
        }
        assert_eq!(speech_frames(&[0.0; 100], fps, 3, &BandActivity::default()), [false; 3], "shorter than a window");
    }
}
