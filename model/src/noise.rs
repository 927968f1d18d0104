//! Seeded Gaussian noise that is identical on every backend and independent of batching and
//! of how a line is cut into chunks.
//!
//! Noise is drawn on the CPU and uploaded, so a clip depends only on its own seed and length,
//! never on the backend's RNG, on which other utterances share its batch, or on the chunk
//! sizes of a streamed generation:
//! - the starting noise x_T comes from one xoshiro256++ stream per utterance, read frame after
//!   frame ([`SeededNoise`]);
//! - the per-step noise of DDPM and η > 0 DDIM is drawn per (step, frame) from a generator
//!   seeded by the utterance seed, the step and the frame ([`FrameNoise`]), so any frame range
//!   of any step can be drawn in any order.

use std::ops::Range;

use burn::tensor::{Device, Tensor, TensorData};

/// Source of the per-step noise z_k of a sampler.
pub trait NoiseSource {
    /// Standard normals for sampler step `step` (0-based, in execution order) at frames
    /// `frames` of every item of a batch of `batch` items with `channels` channels:
    /// [batch, frames.len(), channels].
    fn step_noise(
        &mut self,
        step: usize,
        frames: Range<usize>,
        batch: usize,
        channels: usize,
        device: &Device,
    ) -> Tensor<3>;
}

impl<T: NoiseSource + ?Sized> NoiseSource for &mut T {
    fn step_noise(
        &mut self,
        step: usize,
        frames: Range<usize>,
        batch: usize,
        channels: usize,
        device: &Device,
    ) -> Tensor<3> {
        (**self).step_noise(step, frames, batch, channels, device)
    }
}

/// A xoshiro256++ generator (public domain algorithm by Blackman and Vigna).
#[derive(Debug, Clone)]
pub struct Xoshiro {
    s: [u64; 4],
    spare: Option<f64>,
}

impl Xoshiro {
    /// Seeds the four state words from SplitMix64.
    pub fn new(seed: u64) -> Self {
        let mut z = seed;
        let mut next = || {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            x ^ (x >> 31)
        };
        Self { s: [next(), next(), next(), next()], spare: None }
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in (0, 1].
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Standard normal (Box–Muller, both values used).
    pub fn normal(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let r = (-2.0 * self.uniform().ln()).sqrt();
        let theta = 2.0 * std::f64::consts::PI * self.uniform();
        self.spare = Some(r * theta.sin());
        r * theta.cos()
    }
}

/// SplitMix64 finaliser: a well-mixed 64-bit hash of `x`.
pub fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// One sequential stream per utterance; item b fills only its first `lengths[b]` frames (the
/// rest of a padded batch is zero), so its draws do not depend on the batch it is in. Frames
/// are drawn in order, so reading a sequence in pieces gives what one read would.
#[derive(Debug, Clone)]
pub struct SeededNoise {
    streams: Vec<Xoshiro>,
    lengths: Vec<usize>,
    /// Frames drawn so far (the same for every item).
    drawn: usize,
}

impl SeededNoise {
    /// `seeds[b]` and `lengths[b]` (valid frames) per batch item.
    pub fn new(seeds: &[u64], lengths: &[usize]) -> Self {
        Self { streams: seeds.iter().map(|&s| Xoshiro::new(s)).collect(), lengths: lengths.to_vec(), drawn: 0 }
    }

    /// The next `frames` frames of every stream: [B, frames, channels].
    pub fn next_frames(&mut self, frames: usize, channels: usize, device: &Device) -> Tensor<3> {
        let b = self.streams.len();
        let mut data = vec![0.0f32; b * frames * channels];
        let start = self.drawn;
        for (i, item) in data.chunks_mut(frames * channels).enumerate() {
            let valid = self.lengths.get(i).copied().unwrap_or(usize::MAX).saturating_sub(start).min(frames);
            if let Some(rng) = self.streams.get_mut(i) {
                item[..valid * channels].iter_mut().for_each(|v| *v = rng.normal() as f32);
            }
        }
        self.drawn += frames;
        Tensor::from_data(TensorData::new(data, [b, frames, channels]), device)
    }

    /// A whole [B, T, D] draw from the start of fresh streams (training noise).
    pub fn normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3> {
        let [_, t, d] = shape;
        self.next_frames(t, d, device)
    }
}

/// Per-(step, frame) noise: frame f of step k of item b comes from a generator seeded by
/// (seed_b, k, f). Frames past an item's length are zero.
#[derive(Debug, Clone)]
pub struct FrameNoise {
    seeds: Vec<u64>,
    lengths: Vec<usize>,
}

impl FrameNoise {
    /// `seeds[b]` and `lengths[b]` (valid frames) per batch item.
    pub fn new(seeds: &[u64], lengths: &[usize]) -> Self {
        Self { seeds: seeds.to_vec(), lengths: lengths.to_vec() }
    }

    /// The seed of one (item seed, step, frame) generator.
    pub fn frame_seed(seed: u64, step: usize, frame: usize) -> u64 {
        mix64(
            mix64(seed ^ 0x5DEE_CE66_D1CE_5EED).wrapping_add(step as u64)
                ^ (frame as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93),
        )
    }
}

impl NoiseSource for FrameNoise {
    fn step_noise(
        &mut self,
        step: usize,
        frames: Range<usize>,
        batch: usize,
        channels: usize,
        device: &Device,
    ) -> Tensor<3> {
        let n = frames.len();
        let mut data = vec![0.0f32; batch * n * channels];
        for (b, item) in data.chunks_mut(n * channels).enumerate() {
            let (Some(&seed), Some(&len)) = (self.seeds.get(b), self.lengths.get(b)) else { continue };
            for (row, f) in item.chunks_mut(channels).zip(frames.clone()) {
                if f < len {
                    let mut rng = Xoshiro::new(Self::frame_seed(seed, step, f));
                    row.iter_mut().for_each(|v| *v = rng.normal() as f32);
                }
            }
        }
        Tensor::from_data(TensorData::new(data, [batch, n, channels]), device)
    }
}

/// Replays recorded noise tensors, one whole [B, T, D] draw per sampler step (for fixture
/// parity and debugging); a frame range of a step is sliced from that step's draw.
#[derive(Debug, Clone)]
pub struct ReplayNoise {
    draws: Vec<Vec<f32>>,
    used: std::collections::BTreeSet<usize>,
    frames: Option<usize>,
}

impl ReplayNoise {
    /// Each entry is the draw of one step, flattened [B, T, D].
    pub fn new(draws: Vec<Vec<f32>>) -> Self {
        Self { draws, used: Default::default(), frames: None }
    }

    /// For draws of `frames` frames per item (needed only when steps are drawn in pieces of
    /// a longer sequence; otherwise the requested range is taken as the whole draw).
    pub fn with_frames(mut self, frames: usize) -> Self {
        self.frames = Some(frames);
        self
    }

    /// How many distinct steps drew noise.
    pub fn consumed(&self) -> usize {
        self.used.len()
    }
}

impl NoiseSource for ReplayNoise {
    fn step_noise(
        &mut self,
        step: usize,
        frames: Range<usize>,
        batch: usize,
        channels: usize,
        device: &Device,
    ) -> Tensor<3> {
        self.used.insert(step);
        let n = frames.len();
        let total = self.frames.unwrap_or(frames.end);
        let data = match self.draws.get(step) {
            Some(d) if d.len() == batch * total * channels => d
                .chunks(total * channels)
                .flat_map(|item| item[frames.start * channels..frames.end * channels].iter().copied())
                .collect(),
            // A replay that ran out or has the wrong size yields zeros; the caller's parity
            // check then fails loudly instead of this panicking.
            _ => vec![0.0; batch * n * channels],
        };
        Tensor::from_data(TensorData::new(data, [batch, n, channels]), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_moments() {
        let mut r = Xoshiro::new(7);
        let xs: Vec<f64> = (0..200_000).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.01, "{mean} {var}");
        assert_ne!(Xoshiro::new(1).next_u64(), Xoshiro::new(2).next_u64());
    }
}
