//! Savitzky–Golay smoothing along time (the authors' optional post-filter, spec §c.14:
//! window 21, polynomial order 4, edges as `mode='nearest'`).

/// Convolution weights of a Savitzky–Golay smoother: the value at the centre of a least-squares
/// polynomial fit of order `order` over `window` (odd) samples.
pub fn savgol_weights(window: usize, order: usize) -> Vec<f64> {
    let half = (window / 2) as i64;
    let m = order + 1;
    // Normal equations (AᵀA) c = Aᵀ e₀ with A[i][k] = x_iᵏ; the smoothed centre is c₀.
    let xs: Vec<f64> = (-half..=half).map(|x| x as f64).collect();
    let mut ata = vec![vec![0.0; m]; m];
    for &x in &xs {
        for r in 0..m {
            for c in 0..m {
                ata[r][c] += x.powi((r + c) as i32);
            }
        }
    }
    // Solve ata · y = e₀ (Gauss–Jordan); then weight_i = Σ_k y_k x_iᵏ.
    let mut aug: Vec<Vec<f64>> = ata.iter().enumerate().map(|(r, row)| { let mut v = row.clone(); v.push(if r == 0 { 1.0 } else { 0.0 }); v }).collect();
    for col in 0..m {
        let piv = (col..m).max_by(|&a, &b| aug[a][col].abs().total_cmp(&aug[b][col].abs())).unwrap_or(col);
        aug.swap(col, piv);
        let p = aug[col][col];
        if p.abs() < 1e-300 {
            continue;
        }
        for v in aug[col].iter_mut() {
            *v /= p;
        }
        for r in 0..m {
            if r != col {
                let f = aug[r][col];
                for c in 0..=m {
                    aug[r][c] -= f * aug[col][c];
                }
            }
        }
    }
    let y: Vec<f64> = aug.iter().map(|row| row[m]).collect();
    xs.iter().map(|&x| y.iter().enumerate().map(|(k, yk)| yk * x.powi(k as i32)).sum()).collect()
}

/// Smooths every channel of row-major `[frames, dim]` data in place; edges repeat the end
/// frames. Windows longer than the clip shrink to fit; `window` < 3 or `order` ≥ `window` leave
/// the data as it is.
pub fn savgol_smooth(data: &mut [f32], dim: usize, window: usize, order: usize) {
    if dim == 0 {
        return;
    }
    let frames = data.len() / dim;
    let window = window.min(if frames % 2 == 0 { frames.saturating_sub(1) } else { frames });
    if window < 3 || order >= window || window % 2 == 0 {
        return;
    }
    let w = savgol_weights(window, order);
    let half = (window / 2) as i64;
    let src = data.to_vec();
    for t in 0..frames as i64 {
        for k in 0..dim {
            let v: f64 = w
                .iter()
                .enumerate()
                .map(|(i, wi)| {
                    let s = (t + i as i64 - half).clamp(0, frames as i64 - 1) as usize;
                    wi * f64::from(src[s * dim + k])
                })
                .sum();
            data[t as usize * dim + k] = v as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_match_scipy_and_keep_polynomials() {
        // scipy.signal.savgol_coeffs(5, 2) = [-3, 12, 17, 12, -3] / 35.
        let w = savgol_weights(5, 2);
        let want = [-3.0, 12.0, 17.0, 12.0, -3.0].map(|v| v / 35.0);
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-12);
        }
        // A cubic passes through an order-4 window-21 filter untouched (away from the edges).
        let mut x: Vec<f32> = (0..60).map(|t| { let t = t as f32 / 10.0; t * t * t - 2.0 * t }).collect();
        let orig = x.clone();
        savgol_smooth(&mut x, 1, 21, 4);
        for t in 10..50 {
            assert!((x[t] - orig[t]).abs() < 1e-3, "{t}");
        }
        // Alternating noise is strongly damped.
        let mut n: Vec<f32> = (0..60).map(|t| if t % 2 == 0 { 1.0 } else { -1.0 }).collect();
        savgol_smooth(&mut n, 1, 21, 4);
        assert!(n[20..40].iter().all(|v| v.abs() < 0.2));
    }
}
