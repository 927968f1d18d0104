//! Training-time degradation of the corpus's audio (`train --augment P`): a random room,
//! band limit, noise and level for a share of the windows, so that a network trained on clean
//! synthetic speech meets, during training, what recordings do to speech. The motion target is
//! the teacher's for the clean take: the degradation changes what the network hears, not what
//! happened.
//!
//! This code is ours and is used only for training; the real-voice evaluation degrades its
//! recordings with sox (`persona-gestor voices build`), so a network is never scored on the
//! exact processing it was trained on.

use persona_gestor_model::noise::Xoshiro;
use realfft::RealFftPlanner;

/// Sample rate of the model input.
const SR: f64 = 16_000.0;

/// A second-order section (RBJ's audio-EQ cookbook forms), direct form I.
#[derive(Debug, Clone, Copy)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
}

impl Biquad {
    /// Butterworth-Q low-pass (`high == false`) or high-pass at `hz`.
    fn new(hz: f64, high: bool) -> Self {
        let w = std::f64::consts::TAU * (hz / SR).clamp(1e-4, 0.49);
        let (sin, cos) = w.sin_cos();
        let alpha = sin / (2.0 * std::f64::consts::FRAC_1_SQRT_2);
        let a0 = 1.0 + alpha;
        let b = if high {
            [(1.0 + cos) / 2.0, -(1.0 + cos), (1.0 + cos) / 2.0]
        } else {
            [(1.0 - cos) / 2.0, 1.0 - cos, (1.0 - cos) / 2.0]
        };
        Self { b: b.map(|v| v / a0), a: [-2.0 * cos / a0, (1.0 - alpha) / a0] }
    }

    fn run(&self, x: &mut [f32]) {
        let (mut x1, mut x2, mut y1, mut y2) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for v in x.iter_mut() {
            let x0 = f64::from(*v);
            let y0 = self.b[0] * x0 + self.b[1] * x1 + self.b[2] * x2 - self.a[0] * y1 - self.a[1] * y2;
            (x2, x1, y2, y1) = (x1, x0, y1, y0);
            *v = y0 as f32;
        }
    }
}

/// Fourth-order low- or high-pass (two sections).
fn filter(x: &mut [f32], hz: f64, high: bool) {
    let q = Biquad::new(hz, high);
    q.run(x);
    q.run(x);
}

/// Root mean square of the speech in `x`: over the 20 ms frames within 30 dB of the loudest
/// (so a take's silences do not dilute it); 0 for silence.
pub fn active_rms(x: &[f32]) -> f64 {
    let frames: Vec<f64> =
        x.chunks(320).map(|c| c.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / c.len() as f64).collect();
    let top = frames.iter().copied().fold(0.0, f64::max);
    let loud: Vec<f64> = frames.into_iter().filter(|&p| p > top * 1e-3).collect();
    if loud.is_empty() { 0.0 } else { (loud.iter().sum::<f64>() / loud.len() as f64).sqrt() }
}

/// White, pink (−3 dB/octave) or brown (−6 dB/octave) noise of unit RMS.
fn coloured_noise(n: usize, colour: usize, rng: &mut Xoshiro) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    // Pink: three leaky integrators of the white noise at spread poles, summed with it
    // (Kellett's published "economy" coefficients, a close fit of a 1/f spectrum).
    let (mut p0, mut p1, mut p2, mut brown) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for _ in 0..n {
        let w = rng.normal();
        let v = match colour {
            0 => w,
            1 => {
                p0 = 0.99765 * p0 + w * 0.0990460;
                p1 = 0.96300 * p1 + w * 0.2965164;
                p2 = 0.57000 * p2 + w * 1.0526913;
                p0 + p1 + p2 + w * 0.1848
            }
            _ => {
                brown = 0.995 * brown + 0.1 * w;
                brown
            }
        };
        out.push(v as f32);
    }
    let rms = (out.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt().max(1e-12);
    out.iter_mut().for_each(|v| *v = (f64::from(*v) / rms) as f32);
    out
}

/// A synthetic room: the direct sound, then exponentially decaying noise reaching −60 dB after
/// `rt60` seconds, `drr_db` below the direct sound in energy, convolved by FFT; the result has
/// the input's peak.
fn reverb(x: &[f32], rt60: f64, drr_db: f64, rng: &mut Xoshiro) -> Vec<f32> {
    let len = ((rt60.min(1.2)) * SR) as usize;
    let delay = (0.003 * SR) as usize;
    let mut h = vec![0.0f32; len.max(delay + 2)];
    h[0] = 1.0;
    let mut tail_energy = 0.0f64;
    for (n, v) in h.iter_mut().enumerate().skip(delay) {
        let g = rng.normal() * (-6.908 * n as f64 / (rt60 * SR)).exp();
        tail_energy += g * g;
        *v = g as f32;
    }
    let scale = (10f64.powf(-drr_db / 10.0) / tail_energy.max(1e-12)).sqrt() as f32;
    h.iter_mut().skip(delay).for_each(|v| *v *= scale);
    let n = (x.len() + h.len()).next_power_of_two();
    let mut planner = RealFftPlanner::<f32>::new();
    let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
    let mut a = fwd.make_input_vec();
    a[..x.len()].copy_from_slice(x);
    let mut b = fwd.make_input_vec();
    b[..h.len()].copy_from_slice(&h);
    let (mut fa, mut fb) = (fwd.make_output_vec(), fwd.make_output_vec());
    // Buffers come from the planners, so the transforms cannot fail.
    let _ = fwd.process(&mut a, &mut fa);
    let _ = fwd.process(&mut b, &mut fb);
    fa.iter_mut().zip(&fb).for_each(|(p, q)| *p *= q);
    let mut y = inv.make_output_vec();
    let _ = inv.process(&mut fa, &mut y);
    y.truncate(x.len());
    let peak_in = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let peak_out = y.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
    y.iter_mut().for_each(|v| *v *= peak_in / peak_out);
    y
}

/// What [`degrade`] did, for logs and tests.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Degradation {
    /// RT60 of the room, seconds.
    pub reverb: Option<f64>,
    /// Pass band, Hz (`None` at an open end).
    pub band: Option<(Option<f64>, Option<f64>)>,
    /// Noise colour (0 white, 1 pink, 2 brown, 3 babble) and SNR in dB against the speech.
    pub noise: Option<(usize, f64)>,
    /// A faint floor of pink noise, dB below full scale.
    pub floor: Option<f64>,
    /// Peak level after everything, dBFS (then rounded to 16 bits).
    pub peak_dbfs: f64,
}

/// Degrades `x` (16 kHz) as a recording might: a room (40 %), a band limit (50 %: telephone
/// half the time, else a low-pass or a high-pass), noise (50 %: white, pink, brown, or babble from `babble`, 0–30 dB
/// SNR), a faint noise floor (30 %), and always a peak level from −35 to 0 dBFS with 16-bit
/// rounding. Deterministic for a given `rng` state.
pub fn degrade(x: &[f32], babble: &[&[f32]], rng: &mut Xoshiro) -> (Vec<f32>, Degradation) {
    let mut d = Degradation::default();
    let mut y = x.to_vec();
    let speech = active_rms(x);
    if rng.uniform() < 0.4 {
        let rt60 = 0.15 + 0.85 * rng.uniform();
        y = reverb(&y, rt60, -3.0 + 13.0 * rng.uniform(), rng);
        d.reverb = Some(rt60);
    }
    if rng.uniform() < 0.5 {
        let r = rng.uniform();
        let (lo, hi) = if r < 0.5 {
            (Some(300.0), Some(3400.0))
        } else if r < 0.8 {
            (None, Some(2500.0 + 4500.0 * rng.uniform()))
        } else {
            (Some(80.0 + 320.0 * rng.uniform()), None)
        };
        if let Some(hz) = lo {
            filter(&mut y, hz, true);
        }
        if let Some(hz) = hi {
            filter(&mut y, hz, false);
        }
        d.band = Some((lo, hi));
    }
    if speech > 0.0 && rng.uniform() < 0.5 {
        let colour = rng.below(if babble.is_empty() { 3 } else { 4 });
        let snr = 30.0 * rng.uniform();
        let mut n = if colour < 3 {
            coloured_noise(y.len(), colour, rng)
        } else {
            let mut sum = vec![0.0f32; y.len()];
            for b in babble {
                if b.is_empty() {
                    continue;
                }
                let start = rng.below(b.len());
                sum.iter_mut().enumerate().for_each(|(i, v)| *v += b[(start + i) % b.len()]);
            }
            let rms = active_rms(&sum).max(1e-9) as f32;
            sum.iter_mut().for_each(|v| *v /= rms);
            sum
        };
        let gain = (speech * 10f64.powf(-snr / 20.0)) as f32;
        n.iter_mut().for_each(|v| *v *= gain);
        y.iter_mut().zip(&n).for_each(|(s, v)| *s += v);
        d.noise = Some((colour, snr));
    }
    let peak = y.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    if peak > 0.0 && rng.uniform() < 0.3 {
        let floor = -60.0 + 15.0 * rng.uniform();
        let n = coloured_noise(y.len(), 1, rng);
        let g = (f64::from(peak) * 10f64.powf(floor / 20.0)) as f32;
        y.iter_mut().zip(&n).for_each(|(s, v)| *s += g * v);
        d.floor = Some(floor);
    }
    let peak = y.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    d.peak_dbfs = -35.0 * rng.uniform();
    if peak > 0.0 {
        let g = (10f64.powf(d.peak_dbfs / 20.0) / f64::from(peak)) as f32;
        y.iter_mut().for_each(|v| *v = (*v * g * 32767.0).round() / 32767.0);
    }
    (y, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn speechlike(seconds: f64) -> Vec<f32> {
        (0..(seconds * SR) as usize)
            .map(|i| {
                let t = i as f64 / SR;
                let syllables = (std::f64::consts::TAU * 4.0 * t).sin().max(0.0);
                (0.3 * syllables * (std::f64::consts::TAU * 180.0 * t).sin()) as f32
            })
            .collect()
    }

    fn band_energy(x: &[f32], lo: f64, hi: f64) -> f64 {
        let n = x.len().next_power_of_two();
        let mut planner = RealFftPlanner::<f32>::new();
        let fft = planner.plan_fft_forward(n);
        let mut a = fft.make_input_vec();
        a[..x.len()].copy_from_slice(x);
        let mut f = fft.make_output_vec();
        let _ = fft.process(&mut a, &mut f);
        f.iter()
            .enumerate()
            .filter(|(k, _)| (lo..hi).contains(&(*k as f64 * SR / n as f64)))
            .map(|(_, c)| f64::from(c.norm_sqr()))
            .sum()
    }

    #[test]
    fn degradations_do_what_they_say() {
        let x = speechlike(2.0);
        // Filters: a 1 kHz low-pass takes the 4 kHz band down by more than 40 dB.
        let mut w = coloured_noise(32_000, 0, &mut Xoshiro::new(1));
        let before = band_energy(&w, 3500.0, 4500.0);
        filter(&mut w, 1000.0, false);
        assert!(band_energy(&w, 3500.0, 4500.0) < before * 1e-4);
        // Per octave band, white noise doubles its energy an octave up, pink keeps it, brown
        // halves it: three octaves apart, 1/8, 1 and 8.
        let octaves = |colour: usize| {
            let p = coloured_noise(1 << 16, colour, &mut Xoshiro::new(2));
            band_energy(&p, 250.0, 500.0) / band_energy(&p, 2000.0, 4000.0)
        };
        let (white, pink, brown) = (octaves(0), octaves(1), octaves(2));
        assert!(
            (0.08..0.2).contains(&white) && (0.6..1.6).contains(&pink) && (4.0..20.0).contains(&brown),
            "{white} {pink} {brown}"
        );
        // A room keeps the peak and spreads energy past the end of each syllable.
        let r = reverb(&x, 0.8, 0.0, &mut Xoshiro::new(3));
        assert_eq!(r.len(), x.len());
        let peak = |v: &[f32]| v.iter().fold(0.0f32, |m, s| m.max(s.abs()));
        assert!((peak(&r) - peak(&x)).abs() < 1e-4);
        // Between syllables (t = 0.14 s: sin(8πt) < 0) the dry signal is silent, the room is not.
        let gap = 2240..2400;
        assert!(x[gap.clone()].iter().all(|&v| v == 0.0));
        assert!(r[gap].iter().map(|v| v.abs()).sum::<f32>() > 1.0);
        // The whole chain: deterministic, finite, within its level, and varied.
        let mut kinds = std::collections::BTreeSet::new();
        for seed in 0..40 {
            let (a, da) = degrade(&x, &[&x], &mut Xoshiro::new(seed));
            let (b, db) = degrade(&x, &[&x], &mut Xoshiro::new(seed));
            assert_eq!((a.clone(), da.clone()), (b, db));
            assert!(a.iter().all(|v| v.is_finite()));
            assert!(peak(&a) <= 10f32.powf(da.peak_dbfs as f32 / 20.0) * 1.002, "{da:?}");
            kinds.insert((da.reverb.is_some(), da.band.is_some(), da.noise.map(|n| n.0)));
        }
        assert!(kinds.len() >= 8, "{kinds:?}");
        // Noise at a named SNR: 10 dB white noise on a tone.
        let tone: Vec<f32> = (0..32_000).map(|i| 0.5 * (i as f32 * 0.1).sin()).collect();
        let mut n = coloured_noise(tone.len(), 0, &mut Xoshiro::new(9));
        let g = (active_rms(&tone) * 10f64.powf(-0.5)) as f32;
        n.iter_mut().for_each(|v| *v *= g);
        let snr = 20.0 * (active_rms(&tone) / active_rms(&n)).log10();
        assert!((snr - 10.0).abs() < 0.2, "{snr}");
    }
}
