//! Objective metrics of spec/evaluation.md: Fréchet distance (FGD in raw or feature space),
//! BeatAlign, jerk and acceleration, L1 diversity. Skating lives in [`crate::contact`].

use nalgebra::{DMatrix, DVector, SymmetricEigen};

use crate::error::MotionError;
use crate::rotation::{Vec3, norm, sub};

/// Windows of `n` frames with stride `stride` of a [frames, dim] row-major clip, each
/// flattened (the raw-space FGD samples).
pub fn windows(data: &[f64], dim: usize, n: usize, stride: usize) -> Vec<Vec<f64>> {
    if dim == 0 || n == 0 || stride == 0 {
        return Vec::new();
    }
    let frames = data.len() / dim;
    (0..).map(|k| k * stride).take_while(|&s| s + n <= frames).map(|s| data[s * dim..(s + n) * dim].to_vec()).collect()
}

fn mean_cov(x: &[Vec<f64>]) -> Result<(DVector<f64>, DMatrix<f64>), MotionError> {
    let (mean, c) = centred(x)?;
    Ok((mean, c.transpose() * c))
}

fn sqrt_psd(m: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new(m.clone());
    let vals = eig.eigenvalues.map(|v| v.max(0.0).sqrt());
    &eig.eigenvectors * DMatrix::from_diagonal(&vals) * eig.eigenvectors.transpose()
}

/// Centred samples as a matrix [n, d] scaled by 1/√(n − 1), so that Σ = XᵀX.
fn centred(x: &[Vec<f64>]) -> Result<(DVector<f64>, DMatrix<f64>), MotionError> {
    let n = x.len();
    let d = x.first().map_or(0, Vec::len);
    if n < 2 || d == 0 || x.iter().any(|r| r.len() != d) {
        return Err(MotionError::Shape(format!("need ≥ 2 samples of one dimension, got {n}")));
    }
    let m = DMatrix::from_fn(n, d, |i, j| x[i][j]);
    let mean = m.row_mean().transpose();
    let s = 1.0 / (n as f64 - 1.0).sqrt();
    Ok((mean.clone(), DMatrix::from_fn(n, d, |i, j| (m[(i, j)] - mean[j]) * s)))
}

/// Fréchet distance between two sample sets (rows of equal length), f64:
/// ‖μ_a − μ_b‖² + Tr(Σ_a + Σ_b − 2 (Σ_a^{½} Σ_b Σ_a^{½})^{½}), covariances with n − 1.
///
/// When there are fewer samples than dimensions (raw-space FGD on long windows) the trace
/// term is taken in sample space: with Σ_a = AᵀA and Σ_b = BᵀB, the non-zero eigenvalues of
/// Σ_a Σ_b are those of the small symmetric (A Bᵀ)(A Bᵀ)ᵀ, so no d × d matrix is formed.
pub fn frechet_distance(a: &[Vec<f64>], b: &[Vec<f64>]) -> Result<f64, MotionError> {
    let d = a.first().map_or(0, Vec::len);
    if b.first().map_or(0, Vec::len) != d {
        return Err(MotionError::Shape(format!("dimensions {} and {}", d, b.first().map_or(0, Vec::len))));
    }
    if a.len().min(b.len()) < d {
        let (ma, xa) = centred(a)?;
        let (mb, xb) = centred(b)?;
        let abt = &xa * xb.transpose();
        let gram = &abt * abt.transpose();
        let gram = (&gram + gram.transpose()) * 0.5;
        let tr_sqrt: f64 = SymmetricEigen::new(gram).eigenvalues.iter().map(|v| v.max(0.0).sqrt()).sum();
        let diff = &ma - &mb;
        let tr = xa.norm_squared() + xb.norm_squared();
        return Ok((diff.dot(&diff) + tr - 2.0 * tr_sqrt).max(0.0));
    }
    let (ma, ca) = mean_cov(a)?;
    let (mb, cb) = mean_cov(b)?;
    let s = sqrt_psd(&ca);
    let inner = &s * &cb * &s;
    let inner = (&inner + inner.transpose()) * 0.5;
    let tr_sqrt: f64 = SymmetricEigen::new(inner).eigenvalues.iter().map(|v| v.max(0.0).sqrt()).sum();
    let diff = &ma - &mb;
    Ok((diff.dot(&diff) + ca.trace() + cb.trace() - 2.0 * tr_sqrt).max(0.0))
}

/// Kinetic velocity per frame: mean over joints of ‖p_{t+1} − p_t‖ (T − 1 values).
pub fn kinetic_velocity(pos: &[Vec<Vec3>]) -> Vec<f64> {
    pos.windows(2)
        .map(|w| w[0].iter().zip(&w[1]).map(|(a, b)| norm(sub(*b, *a))).sum::<f64>() / w[0].len().max(1) as f64)
        .collect()
}

/// Gaussian smoothing with σ in samples (reflect at the edges, truncated at 4σ).
pub fn gaussian_smooth(x: &[f64], sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 || x.is_empty() {
        return x.to_vec();
    }
    let r = (4.0 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let ks: f64 = k.iter().sum();
    let n = x.len() as i64;
    let at = |i: i64| -> f64 {
        // scipy's default 'reflect' mode.
        let mut j = i;
        while j < 0 || j >= n {
            j = if j < 0 { -j - 1 } else { 2 * n - j - 1 };
        }
        x[j as usize]
    };
    (0..n).map(|t| (-r..=r).zip(&k).map(|(o, w)| w * at(t + o)).sum::<f64>() / ks).collect()
}

/// Smoothing of the kinetic velocity before its minima are taken, in seconds: the reference
/// `gaussian_filter(v, 5)` ran on AIST++'s 60 fps, i.e. σ = 5/60 s. Keeping it in seconds makes
/// the beats independent of the clip's frame rate (σ = 5 frames at 20 fps would blur 0.25 s).
pub const MOTION_BEAT_SIGMA_SECONDS: f64 = 5.0 / 60.0;

/// Motion beats in seconds: local minima of the Gaussian-smoothed kinetic velocity.
pub fn motion_beats(pos: &[Vec<Vec3>], fps: f64) -> Vec<f64> {
    let v = gaussian_smooth(&kinetic_velocity(pos), MOTION_BEAT_SIGMA_SECONDS * fps);
    (1..v.len().saturating_sub(1)).filter(|&t| v[t] < v[t - 1] && v[t] < v[t + 1]).map(|t| t as f64 / fps).collect()
}

/// BeatAlign: mean over **audio** beats b of exp(−min_m (m − b)² / (2σ²)), beats in seconds.
/// The average runs over audio beats, as in the Bailando/DSG code most papers report with;
/// σ = 3 frames at 20 fps is 0.15 s. Returns 0 when either list is empty.
pub fn beat_align(audio_beats: &[f64], motion_beats: &[f64], sigma_seconds: f64) -> f64 {
    if audio_beats.is_empty() || motion_beats.is_empty() {
        return 0.0;
    }
    let s2 = 2.0 * sigma_seconds * sigma_seconds;
    audio_beats
        .iter()
        .map(|b| {
            let d = motion_beats.iter().map(|m| (m - b).abs()).fold(f64::MAX, f64::min);
            (-(d * d) / s2).exp()
        })
        .sum::<f64>()
        / audio_beats.len() as f64
}

/// Mean over frames and joints of ‖Δᵏp‖·fpsᵏ: k = 3 is the average jerk, k = 2 the average
/// acceleration (GENEA), in position units per sᵏ.
pub fn mean_derivative_norm(pos: &[Vec<Vec3>], fps: f64, order: u32) -> f64 {
    let mut cur: Vec<Vec<Vec3>> = pos.to_vec();
    for _ in 0..order {
        cur = cur.windows(2).map(|w| w[0].iter().zip(&w[1]).map(|(a, b)| sub(*b, *a)).collect()).collect();
    }
    let count: usize = cur.iter().map(Vec::len).sum();
    if count == 0 {
        return 0.0;
    }
    cur.iter().flatten().map(|d| norm(*d)).sum::<f64>() / count as f64 * fps.powi(order as i32)
}

/// Average jerk.
pub fn average_jerk(pos: &[Vec<Vec3>], fps: f64) -> f64 {
    mean_derivative_norm(pos, fps, 3)
}

/// Average acceleration.
pub fn average_acceleration(pos: &[Vec<Vec3>], fps: f64) -> f64 {
    mean_derivative_norm(pos, fps, 2)
}

/// L1 diversity: Σ_clips Σ_t Σ_d |x_{t,d} − x̄_d| / total frames, each clip against its own
/// mean pose (EMAGE's `L1div`).
pub fn l1_diversity(clips: &[Vec<Vec<f64>>]) -> f64 {
    let mut total = 0.0;
    let mut frames = 0usize;
    for clip in clips {
        let Some(d) = clip.first().map(Vec::len) else { continue };
        let mean: Vec<f64> = (0..d).map(|k| clip.iter().map(|r| r[k]).sum::<f64>() / clip.len() as f64).collect();
        total += clip.iter().map(|r| r.iter().zip(&mean).map(|(a, m)| (a - m).abs()).sum::<f64>()).sum::<f64>();
        frames += clip.len();
    }
    if frames == 0 { 0.0 } else { total / frames as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(n: usize, d: usize, shift: f64, seed: u64) -> Vec<Vec<f64>> {
        let mut s = seed;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                (0..d)
                    .map(|k| {
                        let (u, v) = (next().max(1e-300), next());
                        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
                            + if k == 0 { shift } else { 0.0 }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn frechet_known_answers() {
        let a = gaussian(4000, 5, 0.0, 1);
        assert!(frechet_distance(&a, &a).expect("fd") < 1e-9);
        // Same distribution, mean shifted by d along one axis: FD ≈ d².
        let b: Vec<Vec<f64>> = a
            .iter()
            .map(|r| {
                let mut r = r.clone();
                r[0] += 2.0;
                r
            })
            .collect();
        assert!((frechet_distance(&a, &b).expect("fd") - 4.0).abs() < 1e-9);
        let c = gaussian(4000, 5, 3.0, 2);
        let fd = frechet_distance(&a, &c).expect("fd");
        assert!((fd - 9.0).abs() < 0.3, "{fd}");
    }

    #[test]
    fn few_samples_in_many_dimensions_agree_with_the_full_formula() {
        // 40 samples in 60 dimensions: the sample-space route must give the d × d answer.
        let a = gaussian(40, 60, 0.0, 3);
        let b = gaussian(45, 60, 0.7, 4);
        let (ma, ca) = mean_cov(&a).expect("cov");
        let (mb, cb) = mean_cov(&b).expect("cov");
        let s = sqrt_psd(&ca);
        let inner = &s * &cb * &s;
        let inner = (&inner + inner.transpose()) * 0.5;
        let tr: f64 = SymmetricEigen::new(inner).eigenvalues.iter().map(|v| v.max(0.0).sqrt()).sum();
        let diff = &ma - &mb;
        let full = diff.dot(&diff) + ca.trace() + cb.trace() - 2.0 * tr;
        let fast = frechet_distance(&a, &b).expect("fd");
        assert!((fast - full).abs() < 1e-6 * full.abs().max(1.0), "{fast} vs {full}");
        assert!(frechet_distance(&a, &a).expect("fd") < 1e-6);
    }

    #[test]
    fn beat_align_known_answers() {
        let beats = [0.5, 1.0, 1.7];
        assert!((beat_align(&beats, &beats, 0.15) - 1.0).abs() < 1e-12);
        let off = [0.65, 1.15, 1.85];
        assert!((beat_align(&beats, &off, 0.15) - (-0.5f64).exp()).abs() < 1e-12);
        assert_eq!(beat_align(&[], &beats, 0.15), 0.0);
    }

    #[test]
    fn jerk_of_a_cubic_is_its_third_derivative() {
        let fps = 20.0;
        let pos: Vec<Vec<Vec3>> = (0..40)
            .map(|t| {
                let s = t as f64 / fps;
                vec![[s * s * s, 0.0, 0.0]]
            })
            .collect();
        assert!((average_jerk(&pos, fps) - 6.0).abs() < 1e-6);
        let acc = average_acceleration(&pos, fps);
        assert!(acc > 0.0);
    }

    #[test]
    fn windows_and_diversity() {
        let data: Vec<f64> = (0..20).map(f64::from).collect();
        assert_eq!(windows(&data, 2, 3, 2).len(), 4);
        let still = vec![vec![vec![1.0, 2.0]; 10]];
        assert_eq!(l1_diversity(&still), 0.0);
        let moving = vec![vec![vec![0.0], vec![2.0]]];
        assert_eq!(l1_diversity(&moving), 1.0);
    }
}
