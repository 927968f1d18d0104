//! The down-sampler (kernel-201 conv → LayerNorm → LeakyReLU) for inference on the CPU, on
//! plain buffers: the resampled token grid read in windows straight into one packed product.
//!
//! The audio condition of a 10 s demo line is a [200, 12864] × [12864, 160] product, 0.82
//! GFLOP, as much arithmetic as a whole denoising step; through the backend it ran on burn's
//! matmul (AVX2 kernels here) after a gathered copy of every window, in 16-frame pieces.
//!
//! Rounding: a frame's value depends on the tokens its window reads only, never on which other
//! frames are computed with it ([`PackedLinear`]'s rule), so z_l streams bit for bit. It
//! differs from [`Downsampler::forward_unfolded`] by summation order only (test).

use std::ops::Range;

use super::downsample::{Downsampler, NORM_EPS, TOKEN_CENTRE_OFFSET, TOKEN_HOP};
use crate::gemm::{PackedLinear, host_values as values};

/// LeakyReLU's slope below 0 (the paper's 0.2).
pub(crate) const LEAKY_SLOPE: f32 = 0.2;

/// A [`Downsampler`] packed for the CPU path.
pub(crate) struct CpuDownsampler {
    /// The conv's weight unfolded, [k·C, H], with its bias.
    conv: PackedLinear,
    kernel: usize,
    channels: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl CpuDownsampler {
    /// `None` for a conv this path does not cover (stride other than 2, dilation or groups
    /// other than 1) or a weight that cannot be read back.
    pub(crate) fn new(ds: &Downsampler) -> Option<Self> {
        let conv = &ds.conv;
        if conv.stride != 2 || conv.dilation != 1 || conv.groups != 1 {
            return None;
        }
        let [hidden, channels, kernel] = conv.weight.dims();
        let bias = match &conv.bias {
            Some(b) => Some(values(b.val())?),
            None => None,
        };
        let gamma = values(ds.norm.gamma.val())?;
        let beta = match &ds.norm.beta {
            Some(b) => values(b.val())?,
            None => vec![0.0; hidden],
        };
        Some(Self {
            conv: PackedLinear::new(&values(ds.unfolded_weight())?, kernel * channels, hidden, bias.as_deref())?,
            kernel,
            channels,
            gamma,
            beta,
        })
    }

    /// Output width H.
    pub(crate) fn hidden(&self) -> usize {
        self.conv.n()
    }

    /// Appends z_l frames `range` of a line of `frames` frames at `fps` to `out` ([n][H]),
    /// from its fused tokens `tokens` ([T'][C], 50 Hz). `None` when the shapes do not fit.
    pub(crate) fn frames(
        &self,
        tokens: &[f32],
        frames: usize,
        fps: f64,
        range: Range<usize>,
        out: &mut Vec<f32>,
    ) -> Option<()> {
        let (c, k, hidden) = (self.channels, self.kernel, self.hidden());
        let t_in = tokens.len() / c;
        if t_in == 0 || tokens.len() != t_in * c || range.end > frames || range.is_empty() {
            return (range.is_empty() && tokens.len() == t_in * c).then_some(());
        }
        let n = range.len();
        // Frame t reads grid positions 2t − k/2 .. 2t + k/2; zero outside [0, 2·frames).
        let positions = 2 * frames as i64;
        let first = 2 * range.start as i64 - (k / 2) as i64;
        let last = 2 * (range.end as i64 - 1) - (k / 2) as i64 + k as i64;
        let (g0, g1) = (first.clamp(0, positions), last.clamp(0, positions));
        let grid = resample_grid(tokens, c, g0 as usize..g1.max(g0) as usize, 2.0 * fps);
        let mut windows = vec![0.0f32; n * k * c];
        for (t, w) in windows.chunks_exact_mut(k * c).enumerate() {
            let p = first + 2 * t as i64;
            let (lo, hi) = (p.clamp(g0, g1), (p + k as i64).clamp(g0, g1));
            if hi > lo {
                let dst = ((lo - p) as usize) * c;
                w[dst..dst + (hi - lo) as usize * c]
                    .copy_from_slice(&grid[(lo - g0) as usize * c..(hi - g0) as usize * c]);
            }
        }
        let at = out.len();
        out.resize(at + n * hidden, 0.0);
        let y = &mut out[at..];
        self.conv.forward(&windows, y);
        for row in y.chunks_exact_mut(hidden) {
            let mean = row.iter().sum::<f32>() / hidden as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / hidden as f32;
            let inv = 1.0 / (var + NORM_EPS as f32).sqrt();
            for ((v, &g), &b) in row.iter_mut().zip(&self.gamma).zip(&self.beta) {
                let x = (*v - mean) * inv * g + b;
                *v = if x >= 0.0 { x } else { x * LEAKY_SLOPE };
            }
        }
        Some(())
    }

    /// The frames of a line of `frames` frames whose window lies wholly inside the line: they
    /// read no padding.
    fn interior(&self, frames: usize) -> Range<usize> {
        // Frame t reads positions 2t − k/2 .. 2t − k/2 + k of the 2·frames there are.
        let (half, k) = (self.kernel / 2, self.kernel);
        let start = half.div_ceil(2);
        let end = (2 * frames + half + 2).saturating_sub(k) / 2;
        start..end.max(start)
    }

    /// [`frames`](Self::frames) for a line whose tokens are all one vector (the style token
    /// alone, guidance's condition without the audio): a frame that reads no padding reads
    /// the same window as every other such frame, so it gets the row `interior` holds (made
    /// on first use), bit for bit what `frames` computes; only the ~k/4 frames at each end
    /// are computed. `tokens` must be constant (the caller checks, [`is_constant`]).
    pub(crate) fn constant_frames(
        &self,
        tokens: &[f32],
        frames: usize,
        fps: f64,
        range: Range<usize>,
        out: &mut Vec<f32>,
        interior: &mut Vec<f32>,
    ) -> Option<()> {
        let inside = self.interior(frames);
        let (lo, hi) = (range.start.max(inside.start).min(range.end), range.end.min(inside.end).max(range.start));
        if lo >= hi {
            return self.frames(tokens, frames, fps, range, out);
        }
        self.frames(tokens, frames, fps, range.start..lo, out)?;
        if interior.is_empty() {
            self.frames(tokens, frames, fps, inside.start..inside.start + 1, interior)?;
        }
        for _ in lo..hi {
            out.extend_from_slice(interior);
        }
        self.frames(tokens, frames, fps, hi..range.end, out)
    }
}

/// Whether every row of `tokens` ([T'][C]) equals the first.
pub(crate) fn is_constant(tokens: &[f32], c: usize) -> bool {
    c > 0 && tokens.len().is_multiple_of(c) && tokens.chunks_exact(c).all(|row| row == &tokens[..c])
}

/// [`super::downsample::resample_tokens_at`] on values: `tokens` [T'][C] linearly interpolated
/// at positions m / rate s for m in `range` → [range.len()][C].
fn resample_grid(tokens: &[f32], c: usize, range: Range<usize>, rate: f64) -> Vec<f32> {
    let t_in = tokens.len() / c;
    let last = t_in.saturating_sub(1) as f64;
    let mut grid = Vec::with_capacity(range.len() * c);
    for m in range {
        let u = ((m as f64 / rate - TOKEN_CENTRE_OFFSET) / TOKEN_HOP).clamp(0.0, last);
        let lo = u.floor();
        let (i0, i1) = (lo as usize, (lo as usize + 1).min(t_in - 1));
        let w = (u - lo) as f32;
        let (a, b) = (&tokens[i0 * c..(i0 + 1) * c], &tokens[i1 * c..(i1 + 1) * c]);
        grid.extend(a.iter().zip(b).map(|(&a, &b)| a + (b - a) * w));
    }
    grid
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Tensor, TensorData};

    use super::*;

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        values(t).expect("f32")
    }

    #[test]
    fn the_cpu_down_sampler_is_the_modules_and_streams_exactly() {
        let device = Device::flex();
        let (c, hidden, frames) = (6, 40, 61);
        let ds = Downsampler::new(c, hidden, 201, 0.0, &device);
        let cpu = CpuDownsampler::new(&ds).expect("packed");
        let mut r = crate::noise::Xoshiro::new(9);
        let t_in = 150;
        let tokens: Vec<f32> = (0..t_in * c).map(|_| r.normal() as f32).collect();
        let tensor = Tensor::<3>::from_data(TensorData::new(tokens.clone(), [1, t_in, c]), &device);
        let want = host(ds.forward(tensor, frames, 20.0));
        let mut whole = Vec::new();
        cpu.frames(&tokens, frames, 20.0, 0..frames, &mut whole).expect("frames");
        assert_eq!(whole.len(), frames * hidden);
        let worst = crate::testing::max_abs_diff(&want, &whole);
        assert!(worst < 1e-4, "the CPU down-sampler differs from the module's by {worst}");
        // Any cut into pieces gives the same bits, padding frames at both ends included.
        for cuts in [vec![0, 7, 61], vec![0, 1, 2, 33, 60, 61], vec![0, 16, 32, 48, 61]] {
            let mut pieces = Vec::new();
            for w in cuts.windows(2) {
                cpu.frames(&tokens, frames, 20.0, w[0]..w[1], &mut pieces).expect("piece");
            }
            assert_eq!(pieces, whole, "cuts {cuts:?}");
        }
        // Shapes that do not fit are refused; an empty range appends nothing.
        let mut out = Vec::new();
        assert!(cpu.frames(&tokens, frames, 20.0, 60..62, &mut out).is_none());
        assert!(cpu.frames(&tokens[..5], frames, 20.0, 0..3, &mut out).is_none());
        assert!(cpu.frames(&[], frames, 20.0, 0..3, &mut out).is_none());
        assert!(cpu.frames(&tokens, frames, 20.0, 3..3, &mut out).is_some());
        assert!(out.is_empty());
    }

    #[test]
    fn a_constant_line_reuses_its_interior_row_bit_for_bit() {
        let device = Device::flex();
        let (c, hidden) = (6, 40);
        let ds = Downsampler::new(c, hidden, 201, 0.0, &device);
        let cpu = CpuDownsampler::new(&ds).expect("packed");
        let mut r = crate::noise::Xoshiro::new(4);
        let token: Vec<f32> = (0..c).map(|_| r.normal() as f32).collect();
        // Lines with no interior frame (≤ 100), one (101) and many, in every cut.
        for frames in [30, 100, 101, 102, 161] {
            let tokens: Vec<f32> = (0..frames * 5 / 2).flat_map(|_| token.iter().copied()).collect();
            assert!(is_constant(&tokens, c));
            let mut whole = Vec::new();
            cpu.frames(&tokens, frames, 20.0, 0..frames, &mut whole).expect("frames");
            let inside = cpu.interior(frames);
            for t in 0..frames {
                // The interior is exactly the frames that read no padding: 2t − 100 ≥ 0 and
                // 2t + 101 ≤ 2·frames.
                assert_eq!(inside.contains(&t), 2 * t >= 100 && 2 * t + 101 <= 2 * frames, "frame {t} of {frames}");
            }
            for cuts in [
                vec![0, frames],
                vec![0, 16.min(frames), 49.min(frames), 51.min(frames), frames],
                vec![0, 1, frames / 2, frames - 1, frames],
            ] {
                let (mut pieces, mut row) = (Vec::new(), Vec::new());
                for w in cuts.windows(2) {
                    cpu.constant_frames(&tokens, frames, 20.0, w[0]..w[1], &mut pieces, &mut row).expect("piece");
                }
                assert!(pieces == whole, "{frames} frames, cuts {cuts:?}");
                assert_eq!(row.is_empty(), inside.is_empty());
            }
        }
        // A line of many tokens is not constant.
        let mixed: Vec<f32> = (0..10 * c).map(|i| (i / c) as f32).collect();
        assert!(!is_constant(&mixed, c) && !is_constant(&mixed, 0) && is_constant(&mixed[..c], c));
    }
}
