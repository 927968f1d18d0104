//! Seeded Gaussian noise that is identical on every backend and independent of batching.
//!
//! Noise is drawn on the CPU from one xoshiro256++ stream per utterance (seeded through
//! SplitMix64) and uploaded, so a clip depends only on its own seed and length, never on the
//! backend's RNG or on which other utterances share its batch.

use burn::tensor::{Device, Tensor, TensorData};

/// Source of standard-normal tensors shaped [B, T, D].
pub trait NoiseSource {
    /// Draws one tensor of standard normals.
    fn normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3>;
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

/// One stream per utterance; item b fills only its first `lengths[b]` frames (the rest of a
/// padded batch is zero), so its draws do not depend on the batch it is in.
#[derive(Debug, Clone)]
pub struct SeededNoise {
    streams: Vec<Xoshiro>,
    lengths: Vec<usize>,
}

impl SeededNoise {
    /// `seeds[b]` and `lengths[b]` (valid frames) per batch item.
    pub fn new(seeds: &[u64], lengths: &[usize]) -> Self {
        Self { streams: seeds.iter().map(|&s| Xoshiro::new(s)).collect(), lengths: lengths.to_vec() }
    }
}

impl NoiseSource for SeededNoise {
    fn normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3> {
        let [b, t, d] = shape;
        let mut data = vec![0.0f32; b * t * d];
        for (i, item) in data.chunks_mut(t * d).enumerate() {
            let len = self.lengths.get(i).copied().unwrap_or(t).min(t);
            if let Some(rng) = self.streams.get_mut(i) {
                item[..len * d].iter_mut().for_each(|v| *v = rng.normal() as f32);
            }
        }
        Tensor::from_data(TensorData::new(data, [b, t, d]), device)
    }
}

/// Replays recorded noise tensors in order (for fixture parity and debugging).
#[derive(Debug, Clone)]
pub struct ReplayNoise {
    draws: Vec<Vec<f32>>,
    next: usize,
}

impl ReplayNoise {
    /// Each entry is one draw, flattened [B, T, D].
    pub fn new(draws: Vec<Vec<f32>>) -> Self {
        Self { draws, next: 0 }
    }

    /// How many draws were consumed.
    pub fn consumed(&self) -> usize {
        self.next
    }
}

impl NoiseSource for ReplayNoise {
    fn normal(&mut self, shape: [usize; 3], device: &Device) -> Tensor<3> {
        let n: usize = shape.iter().product();
        let data = match self.draws.get(self.next) {
            Some(d) if d.len() == n => d.clone(),
            // A replay that ran out or has the wrong size yields zeros; the caller's parity
            // check then fails loudly instead of this panicking.
            _ => vec![0.0; n],
        };
        self.next += 1;
        Tensor::from_data(TensorData::new(data, shape), device)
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
