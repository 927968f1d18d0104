//! Does the motion follow the speech? Speech activity from the audio, the hands' speed
//! relative to the hips, and what they make together: hand speed while talking and in
//! silence, how far the hands settle in a pause, and onset alignment against its chance level.
//!
//! These are the measures of a model that must follow any voice: a network that gestures as
//! much in silence as in speech scores a talking / silence ratio near 1 whatever its FGD.

use crate::metrics::beat_align;
use crate::rotation::Vec3;

/// Settings of [`speech_activity`].
#[derive(Debug, Clone, PartialEq)]
pub struct ActivityConfig {
    /// Analysis window in seconds (each frame's RMS is over this much audio around it).
    pub window_seconds: f64,
    /// Percentile of the frame levels (dB) taken as the recording's noise floor.
    pub floor_percentile: f64,
    /// Percentile taken as its speech level.
    pub peak_percentile: f64,
    /// A frame is speech when its level is above the floor by this share of the floor-to-speech
    /// range ...
    pub threshold: f64,
    /// ... and by at least this many dB (a recording that is all speech has a floor that is
    /// speech too: the margin keeps its quiet syllables speech).
    pub min_margin_db: f64,
    /// Gaps of silence shorter than this (seconds) are bridged: the pauses between words.
    pub bridge_seconds: f64,
    /// Bursts of speech shorter than this (seconds) are dropped: clicks and breaths.
    pub min_speech_seconds: f64,
}

impl Default for ActivityConfig {
    fn default() -> Self {
        Self {
            window_seconds: 0.05,
            floor_percentile: 0.1,
            peak_percentile: 0.95,
            threshold: 0.3,
            min_margin_db: 9.0,
            bridge_seconds: 0.35,
            min_speech_seconds: 0.12,
        }
    }
}

/// Which of `frames` frames at `fps` hold speech, from the audio's level against its own noise
/// floor (so it reads a quiet or noisy recording as well as a clean one). Digital silence counts
/// as the floor. Empty audio gives all `false`.
pub fn speech_activity(
    samples: &[f32],
    sample_rate: u32,
    fps: f64,
    frames: usize,
    config: &ActivityConfig,
) -> Vec<bool> {
    let sr = f64::from(sample_rate.max(1));
    let half = ((config.window_seconds * sr / 2.0).round() as usize).max(1);
    let level: Vec<f64> = (0..frames)
        .map(|f| {
            let c = ((f as f64 + 0.5) / fps * sr) as usize;
            let (lo, hi) = (c.saturating_sub(half).min(samples.len()), (c + half).min(samples.len()));
            let n = (hi - lo).max(1) as f64;
            let ms = samples[lo..hi].iter().map(|&s| f64::from(s).powi(2)).sum::<f64>() / n;
            10.0 * ms.max(1e-12).log10()
        })
        .collect();
    if level.is_empty() {
        return Vec::new();
    }
    let floor = percentile(&level, config.floor_percentile);
    let peak = percentile(&level, config.peak_percentile);
    let cut = floor + (config.threshold * (peak - floor)).max(config.min_margin_db);
    let mut speech: Vec<bool> = level.iter().map(|&l| l > cut).collect();
    close_runs(
        &mut speech,
        (config.bridge_seconds * fps).round() as usize,
        (config.min_speech_seconds * fps).round() as usize,
    );
    speech
}

/// Bridges the gaps of silence shorter than `bridge` frames between speech, then drops the
/// bursts of speech shorter than `burst` frames (what [`speech_activity`] does to its raw
/// decisions, for other detectors).
pub fn close_runs(speech: &mut [bool], bridge: usize, burst: usize) {
    fill_runs(speech, false, bridge);
    fill_runs(speech, true, burst);
}

/// Flips every run of `value` shorter than `len` frames that has the other value on both sides
/// (for `false` runs) or anywhere (for `true` runs: a lone burst at an edge is still a burst).
fn fill_runs(x: &mut [bool], value: bool, len: usize) {
    let mut i = 0;
    while i < x.len() {
        if x[i] != value {
            i += 1;
            continue;
        }
        let start = i;
        while i < x.len() && x[i] == value {
            i += 1;
        }
        let inner = start > 0 && i < x.len();
        if i - start < len && (value || inner) {
            x[start..i].iter_mut().for_each(|v| *v = !value);
        }
    }
}

/// The `q` quantile (0–1) of `v` by linear interpolation; NaNs sort last.
fn percentile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    s[i] + (s[(i + 1).min(s.len() - 1)] - s[i]) * frac
}

/// The spans of silence, `(first, end)` frame ranges, that last at least `min_frames` (the
/// stretches before the first word and after the last count too).
pub fn pauses(activity: &[bool], min_frames: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < activity.len() {
        if activity[i] {
            i += 1;
            continue;
        }
        let start = i;
        while i < activity.len() && !activity[i] {
            i += 1;
        }
        if i - start >= min_frames {
            out.push((start, i));
        }
    }
    out
}

/// Per frame, the mean speed (m/s) of the `hands` relative to the `hips` (so walking and
/// weight shifts of the whole body do not count), by central differences; as many values as
/// frames (0 for a clip of one frame).
pub fn relative_hand_speeds(positions: &[Vec<Vec3>], hands: &[usize], hips: usize, fps: f64) -> Vec<f64> {
    let n = positions.len();
    let rel = |f: usize, h: usize| -> Vec3 {
        let (p, r) = (positions[f][h], positions[f][hips]);
        [p[0] - r[0], p[1] - r[1], p[2] - r[2]]
    };
    (0..n)
        .map(|f| {
            if n < 2 || hands.is_empty() {
                return 0.0;
            }
            let (a, b) = (f.saturating_sub(1), (f + 1).min(n - 1));
            let dt = (b - a) as f64 / fps;
            hands
                .iter()
                .map(|&h| {
                    let (pa, pb) = (rel(a, h), rel(b, h));
                    ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2) + (pb[2] - pa[2]).powi(2)).sqrt() / dt
                })
                .sum::<f64>()
                / hands.len() as f64
        })
        .collect()
}

/// How one clip's hands follow its speech.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Responsiveness {
    /// Mean hand speed while talking (m/s): every frame outside the long pauses, the pauses
    /// between words and phrases included, which a gesture spans; NaN when the clip is all
    /// pause.
    pub talking: f64,
    /// Mean hand speed in the settled part of the long pauses (m/s): from
    /// [`SETTLE_AFTER_SECONDS`] after the speech stops to [`PREPARE_SECONDS`] before it starts
    /// again (to the end of the clip after the last word). A gesture's retraction after the
    /// speech and its preparation before the next word are neither talking nor silence. NaN
    /// without such frames.
    pub silence: f64,
    /// Frames behind `talking`.
    pub talking_frames: usize,
    /// Frames behind `silence`.
    pub silent_frames: usize,
}

impl Responsiveness {
    /// `talking / silence`: above 1 when the hands move more in speech (NaN when either is).
    pub fn ratio(&self) -> f64 {
        self.talking / self.silence
    }
}

/// A pause counts as long from this many seconds of silence on.
pub const LONG_PAUSE_SECONDS: f64 = 1.0;
/// A long pause's hands are judged from this many seconds after the speech stops ...
pub const SETTLE_AFTER_SECONDS: f64 = 1.0;
/// ... to this many before it starts again (a stroke is prepared ahead of its word).
pub const PREPARE_SECONDS: f64 = 0.6;

/// [`Responsiveness`] of per-frame hand `speeds` under `activity` (one flag per frame; the
/// shorter of the two sets the length). A pause that opens the clip is judged from its first
/// frame plus the settling time too: the character starts from wherever the line before left
/// it.
pub fn responsiveness(speeds: &[f64], activity: &[bool], fps: f64) -> Responsiveness {
    let n = speeds.len().min(activity.len());
    let mean = |frames: &mut dyn Iterator<Item = usize>| {
        let (mut s, mut c) = (0.0, 0usize);
        for f in frames {
            s += speeds[f];
            c += 1;
        }
        (if c == 0 { f64::NAN } else { s / c as f64 }, c)
    };
    let settle = (SETTLE_AFTER_SECONDS * fps).round() as usize;
    let prepare = (PREPARE_SECONDS * fps).round() as usize;
    let long = (LONG_PAUSE_SECONDS * fps).round() as usize;
    let spans = pauses(&activity[..n], long.max(1) + 1);
    let mut in_pause = vec![false; n];
    spans.iter().for_each(|&(a, b)| in_pause[a..b].iter_mut().for_each(|s| *s = true));
    let (talking, talking_frames) = mean(&mut (0..n).filter(|&f| !in_pause[f]));
    let settled = |&(a, b): &(usize, usize)| a + settle..if b < n { b.saturating_sub(prepare) } else { b };
    let (silence, silent_frames) = mean(&mut spans.iter().flat_map(settled));
    Responsiveness { talking, silence, talking_frames, silent_frames }
}

/// BeatAlign of `motion` beats against `audio` onsets (seconds, σ as [`beat_align`]), and its
/// chance level: the mean BeatAlign of the same onsets shifted circularly by `shifts` offsets
/// spread evenly over the clip's `seconds` (none within 1 s of the true timing), which keeps
/// the onsets' and the beats' densities. Dense motion scores a high BeatAlign whatever the
/// audio; only the margin above chance says the motion follows it.
pub fn onset_alignment(audio: &[f64], motion: &[f64], seconds: f64, sigma: f64, shifts: usize) -> (f64, f64) {
    let real = beat_align(audio, motion, sigma);
    if seconds <= 2.0 || shifts == 0 {
        return (real, f64::NAN);
    }
    let span = seconds - 2.0;
    let chance = (0..shifts)
        .map(|k| {
            let offset = 1.0 + span * (k as f64 + 0.5) / shifts as f64;
            let moved: Vec<f64> = audio.iter().map(|&t| (t + offset).rem_euclid(seconds)).collect();
            beat_align(&moved, motion, sigma)
        })
        .sum::<f64>()
        / shifts as f64;
    (real, chance)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tone(seconds: f64, amp: f32) -> Vec<f32> {
        (0..(seconds * 16_000.0) as usize)
            .map(|i| amp * (i as f32 * 0.2).sin() * (1.0 + (i as f32 * 0.0011).sin()))
            .collect()
    }

    #[test]
    fn activity_finds_speech_in_silence_and_in_noise() {
        // 1 s silence, 2 s "speech", 2 s silence, 1 s speech.
        let mut x = vec![0.0f32; 16_000];
        x.extend(tone(2.0, 0.3));
        x.extend(vec![0.0; 32_000]);
        x.extend(tone(1.0, 0.3));
        let a = speech_activity(&x, 16_000, 20.0, 120, &ActivityConfig::default());
        let count = |r: std::ops::Range<usize>| r.filter(|&f| a[f]).count();
        assert_eq!(count(0..19), 0);
        assert_eq!(count(21..59), 38);
        assert_eq!(count(61..99), 0);
        assert_eq!(count(101..119), 18);
        // The same with a noise floor 20 dB under the speech, and 30 dB quieter overall.
        let mut rng = 1u64;
        let noisy: Vec<f32> = x
            .iter()
            .map(|&s| {
                rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let n = ((rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.06;
                0.03 * (s + n)
            })
            .collect();
        let b = speech_activity(&noisy, 16_000, 20.0, 120, &ActivityConfig::default());
        let agree = a.iter().zip(&b).filter(|(p, q)| p == q).count();
        assert!(agree >= 116, "{agree} of 120 frames agree");
        // Its long pauses are the leading second and the two seconds in the middle.
        let long = pauses(&b, 30);
        assert_eq!(long.len(), 1, "{long:?}");
        assert!(long[0].0.abs_diff(60) <= 2 && long[0].1.abs_diff(100) <= 2, "{long:?}");
        assert!(speech_activity(&[], 16_000, 20.0, 0, &ActivityConfig::default()).is_empty());
    }

    #[test]
    fn pauses_and_runs() {
        let a: Vec<bool> = "0011100000011011100".chars().map(|c| c == '1').collect();
        assert_eq!(pauses(&a, 2), vec![(0, 2), (5, 11), (17, 19)]);
        assert_eq!(pauses(&a, 3), vec![(5, 11)]);
        let mut b = a.clone();
        fill_runs(&mut b, false, 2);
        // The one-frame gap at 13 is bridged; edge runs are not bridged.
        assert_eq!(b.iter().map(|&v| if v { '1' } else { '0' }).collect::<String>(), "0011100000011111100");
        fill_runs(&mut b, true, 4);
        assert_eq!(b.iter().map(|&v| if v { '1' } else { '0' }).collect::<String>(), "0000000000011111100");
    }

    /// Two hands and hips; the hands move at `speed` m/s along x in the frames `moving` says.
    fn clip(moving: &[bool], speed: f64) -> Vec<Vec<Vec3>> {
        let mut x = 0.0;
        moving
            .iter()
            .map(|&m| {
                if m {
                    x += speed / 20.0;
                }
                vec![[5.0, 1.0, 0.0], [5.0 + x, 1.2, 0.3], [5.0 - x, 1.2, 0.3]]
            })
            .collect()
    }

    #[test]
    fn motion_only_in_silence_scores_a_ratio_below_one() {
        let speech: Vec<bool> = (0..200).map(|f| (40..120).contains(&f)).collect();
        let silent_mover: Vec<bool> = speech.iter().map(|s| !s).collect();
        let pos = clip(&silent_mover, 0.5);
        let v = relative_hand_speeds(&pos, &[1, 2], 0, 20.0);
        let r = responsiveness(&v, &speech, 20.0);
        assert!(r.ratio() < 1.0, "{r:?}");
        assert!((r.silence - 0.5).abs() < 0.02, "{r:?}");
        assert!(r.talking < 0.01, "{r:?}");
        // Both pauses are long; the one that opens the clip (40 frames) is judged from 20
        // frames in to 12 before the speech, the last (80 frames) from 20 in to the end.
        assert_eq!(r.silent_frames, 8 + 60, "{r:?}");
        assert_eq!(r.talking_frames, 80, "{r:?}");
        // A clip that moves in speech only: the opposite, and it settles.
        let pos = clip(&speech, 0.5);
        let r = responsiveness(&relative_hand_speeds(&pos, &[1, 2], 0, 20.0), &speech, 20.0);
        assert!(r.ratio() > 10.0, "{r:?}");
        assert!(r.silence < 1e-9, "{r:?}");
        // A short pause (0.4 s) inside the speech counts as talking: a gesture spans it.
        let mut speech_gap = speech.clone();
        speech_gap[70..78].iter_mut().for_each(|s| *s = false);
        let r = responsiveness(&relative_hand_speeds(&pos, &[1, 2], 0, 20.0), &speech_gap, 20.0);
        assert_eq!((r.talking_frames, r.silent_frames), (80, 68), "{r:?}");
        // Moving the hips with the hands is no hand motion.
        let body: Vec<Vec<Vec3>> =
            (0..50).map(|f| vec![[0.1 * f as f64, 1.0, 0.0], [0.1 * f as f64, 1.2, 0.3]]).collect();
        assert!(relative_hand_speeds(&body, &[1], 0, 20.0).iter().all(|&s| s < 1e-9));
    }

    #[test]
    fn alignment_beats_its_chance_only_when_it_follows() {
        let onsets: Vec<f64> = (0..20).map(|k| 0.7 + 1.37 * k as f64).collect();
        let seconds = 29.0;
        // Motion beats on the onsets (+30 ms): well above chance.
        let following: Vec<f64> = onsets.iter().map(|t| t + 0.03).collect();
        let (real, chance) = onset_alignment(&onsets, &following, seconds, 0.15, 16);
        assert!(real > 0.9 && chance < 0.5, "{real} {chance}");
        // Dense motion beats everywhere (every 0.2 s): high BeatAlign, at chance.
        let dense: Vec<f64> = (0..145).map(|k| 0.2 * k as f64).collect();
        let (real, chance) = onset_alignment(&onsets, &dense, seconds, 0.15, 16);
        assert!(real > 0.7 && (real - chance).abs() < 0.1, "{real} {chance}");
    }
}
