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
        for (r, row) in ata.iter_mut().enumerate() {
            for (c, a) in row.iter_mut().enumerate() {
                *a += x.powi((r + c) as i32);
            }
        }
    }
    // Solve ata · y = e₀ (Gauss–Jordan); then weight_i = Σ_k y_k x_iᵏ.
    let mut aug: Vec<Vec<f64>> = ata
        .iter()
        .enumerate()
        .map(|(r, row)| {
            let mut v = row.clone();
            v.push(if r == 0 { 1.0 } else { 0.0 });
            v
        })
        .collect();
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
                // Row r is updated from row col of the same matrix: indices read clearest.
                #[allow(clippy::needless_range_loop)]
                for c in 0..=m {
                    aug[r][c] -= f * aug[col][c];
                }
            }
        }
    }
    let y: Vec<f64> = aug.iter().map(|row| row[m]).collect();
    xs.iter().map(|&x| y.iter().enumerate().map(|(k, yk)| yk * x.powi(k as i32)).sum()).collect()
}

/// Widest window a configured post-filter may name (20 s at 20 fps).
pub const MAX_SAVGOL_WINDOW: usize = 401;

/// Why (window, order) is not a post-filter to configure, if it is not: the window must be odd,
/// at most [`MAX_SAVGOL_WINDOW`], and above the order.
pub fn savgol_problem(window: usize, order: usize) -> Option<String> {
    (window.is_multiple_of(2) || window > MAX_SAVGOL_WINDOW || order >= window)
        .then(|| format!("a Savitzky–Golay post-filter needs an odd window of at most {MAX_SAVGOL_WINDOW} frames, above the order: got ({window}, {order})"))
}

/// Smooths every channel of row-major `[frames, dim]` data in place; edges repeat the end
/// frames. Windows longer than the clip shrink to fit; `window` < 3 or `order` ≥ `window` leave
/// the data as it is.
pub fn savgol_smooth(data: &mut [f32], dim: usize, window: usize, order: usize) {
    if dim == 0 {
        return;
    }
    let mut stream = SavgolStream::new(dim, data.len() / dim, window, order);
    let out = stream.push(data);
    data[..out.len()].copy_from_slice(&out);
}

/// [`savgol_smooth`] over a clip that arrives in pieces: rows go in as they are generated and
/// smoothed rows come out `window / 2` rows later (the rest once the last row is in), each
/// exactly what smoothing the whole clip of `frames` rows gives.
#[derive(Debug, Clone)]
pub struct SavgolStream {
    dim: usize,
    frames: usize,
    weights: Vec<f64>,
    half: usize,
    /// Rows [start, received) still needed.
    buffer: Vec<f32>,
    start: usize,
    received: usize,
    emitted: usize,
}

impl SavgolStream {
    /// A filter for a clip of `frames` rows of `dim` channels.
    pub fn new(dim: usize, frames: usize, window: usize, order: usize) -> Self {
        let window = window.min(if frames.is_multiple_of(2) { frames.saturating_sub(1) } else { frames });
        let weights =
            if window < 3 || order >= window || window % 2 == 0 { Vec::new() } else { savgol_weights(window, order) };
        let half = weights.len() / 2;
        Self { dim, frames, weights, half, buffer: Vec::new(), start: 0, received: 0, emitted: 0 }
    }

    /// Rows a smoothed row waits for after it arrives.
    pub fn delay(&self) -> usize {
        self.half
    }

    /// Rows received so far.
    pub fn received(&self) -> usize {
        self.received
    }

    /// Takes the next rows ([n, dim], beyond the clip's length ignored) and returns the
    /// smoothed rows now final, in order.
    pub fn push(&mut self, rows: &[f32]) -> Vec<f32> {
        let dim = self.dim.max(1);
        let take = (rows.len() / dim).min(self.frames - self.received.min(self.frames));
        self.buffer.extend_from_slice(&rows[..take * dim]);
        self.received += take;
        let ready = if self.received >= self.frames { self.frames } else { self.received.saturating_sub(self.half) };
        let mut out = Vec::with_capacity(ready.saturating_sub(self.emitted) * dim);
        let last = self.frames as i64 - 1;
        for t in self.emitted..ready {
            let t = t as i64;
            if self.weights.is_empty() {
                let s = (t as usize - self.start) * dim;
                out.extend_from_slice(&self.buffer[s..s + dim]);
                continue;
            }
            for k in 0..dim {
                let v: f64 = self
                    .weights
                    .iter()
                    .enumerate()
                    .map(|(i, wi)| {
                        let s = (t + i as i64 - self.half as i64).clamp(0, last) as usize - self.start;
                        wi * f64::from(self.buffer[s * dim + k])
                    })
                    .sum();
                out.push(v as f32);
            }
        }
        self.emitted = self.emitted.max(ready);
        // Later rows read back to emitted − half.
        let keep_from = self.emitted.saturating_sub(self.half).max(self.start);
        self.buffer.drain(..(keep_from - self.start) * dim);
        self.start = keep_from;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn post_filter_shapes_are_checked() {
        for ok in [(1, 0), (13, 4), (21, 4), (401, 10)] {
            assert_eq!(savgol_problem(ok.0, ok.1), None, "{ok:?}");
        }
        for bad in [(0, 0), (10, 4), (5, 5), (5, 7), (403, 4)] {
            assert!(savgol_problem(bad.0, bad.1).is_some_and(|m| m.contains("odd window")), "{bad:?}");
        }
    }

    #[test]
    fn weights_match_scipy_and_keep_polynomials() {
        // scipy.signal.savgol_coeffs(5, 2) = [-3, 12, 17, 12, -3] / 35.
        let w = savgol_weights(5, 2);
        let want = [-3.0, 12.0, 17.0, 12.0, -3.0].map(|v| v / 35.0);
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-12);
        }
        // A cubic passes through an order-4 window-21 filter untouched (away from the edges).
        let mut x: Vec<f32> = (0..60)
            .map(|t| {
                let t = t as f32 / 10.0;
                t * t * t - 2.0 * t
            })
            .collect();
        let orig = x.clone();
        savgol_smooth(&mut x, 1, 21, 4);
        for t in 10..50 {
            assert!((x[t] - orig[t]).abs() < 1e-3, "{t}");
        }
        // Streamed in pieces it is the same, row for row.
        let mut whole: Vec<f32> = (0..90).map(|t| ((t * 7919) % 13) as f32 - 6.0).collect();
        let raw = whole.clone();
        savgol_smooth(&mut whole, 3, 21, 4);
        let mut stream = SavgolStream::new(3, 30, 21, 4);
        let mut pieces = Vec::new();
        for piece in [&raw[..3], &raw[3..33], &raw[33..36], &raw[36..]] {
            pieces.extend(stream.push(piece));
        }
        assert_eq!(pieces, whole);
        // Alternating noise is strongly damped.
        let mut n: Vec<f32> = (0..60).map(|t| if t % 2 == 0 { 1.0 } else { -1.0 }).collect();
        savgol_smooth(&mut n, 1, 21, 4);
        assert!(n[20..40].iter().all(|v| v.abs() < 0.2));
    }
}
