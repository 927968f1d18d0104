//! The feature space of FGD: a small convolutional autoencoder over motion windows (after
//! Yoon et al. 2020's `EmbeddingNet`), trained on our own data and saved with its
//! normalisation. Only the 32-d latent of the encoder is used by the metric.

use std::path::Path;

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::activation::leaky_relu;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::noise::Xoshiro;

/// Shape of the evaluator and its training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FgdConfig {
    /// Frames per window.
    pub window: usize,
    /// Channels per frame.
    pub dim: usize,
    /// Latent width (32 in the reference).
    pub latent: usize,
    /// Training epochs.
    pub epochs: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Mini-batch size.
    pub batch: usize,
    /// Shuffling seed.
    pub seed: u64,
}

impl FgdConfig {
    /// The reference recipe (10 epochs, Adam 5e-4, batch 64) for windows of `window`×`dim`.
    pub fn new(window: usize, dim: usize) -> Self {
        Self { window, dim, latent: 32, epochs: 10, lr: 5e-4, batch: 64, seed: 0 }
    }
}

/// Conv encoder D→32→64→64(stride 2)→32, then Linear → 128 → latent; an MLP decoder.
#[derive(Module, Debug)]
pub struct MotionAutoencoder {
    c1: Conv1d,
    c2: Conv1d,
    c3: Conv1d,
    c4: Conv1d,
    fc1: Linear,
    fc2: Linear,
    d1: Linear,
    d2: Linear,
    window: usize,
    dim: usize,
}

fn conv_len(len: usize) -> usize {
    // k3, k3, k4 s2, k3, all unpadded.
    let l = len.saturating_sub(2).saturating_sub(2);
    (l.saturating_sub(4) / 2 + 1).saturating_sub(2)
}

impl MotionAutoencoder {
    /// Randomly initialised.
    pub fn new(cfg: &FgdConfig, device: &Device) -> Result<Self> {
        let flat = 32 * conv_len(cfg.window);
        if cfg.window < 12 || cfg.dim == 0 || flat == 0 {
            return Err(ModelError::InvalidConfig(format!("FGD windows need ≥ 12 frames, got {}", cfg.window)));
        }
        Ok(Self {
            c1: Conv1dConfig::new(cfg.dim, 32, 3).init(device),
            c2: Conv1dConfig::new(32, 64, 3).init(device),
            c3: Conv1dConfig::new(64, 64, 4).with_stride(2).init(device),
            c4: Conv1dConfig::new(64, 32, 3).init(device),
            fc1: LinearConfig::new(flat, 128).init(device),
            fc2: LinearConfig::new(128, cfg.latent).init(device),
            d1: LinearConfig::new(cfg.latent, 256).init(device),
            d2: LinearConfig::new(256, cfg.window * cfg.dim).init(device),
            window: cfg.window,
            dim: cfg.dim,
        })
    }

    /// `x`: [B, window, dim] (normalised) → latent [B, latent].
    pub fn encode(&self, x: Tensor<3>) -> Tensor<2> {
        let a = |t: Tensor<3>| leaky_relu(t, 0.2);
        let h = a(self.c1.forward(x.swap_dims(1, 2)));
        let h = a(self.c2.forward(h));
        let h = a(self.c3.forward(h));
        let h = a(self.c4.forward(h));
        let [b, c, l] = h.dims();
        let h = leaky_relu(self.fc1.forward(h.reshape([b, c * l])), 0.2);
        self.fc2.forward(h)
    }

    /// Latent → reconstruction [B, window, dim].
    pub fn decode(&self, z: Tensor<2>) -> Tensor<3> {
        let b = z.dims()[0];
        self.d2.forward(leaky_relu(self.d1.forward(z), 0.2)).reshape([b, self.window, self.dim])
    }
}

/// A trained evaluator: the autoencoder plus the per-channel normalisation of its data.
#[derive(Debug)]
pub struct FgdEvaluator {
    /// Its configuration.
    pub config: FgdConfig,
    /// Per-channel mean of the training windows.
    pub mean: Vec<f32>,
    /// Per-channel standard deviation (floored at 1e-6).
    pub std: Vec<f32>,
    net: MotionAutoencoder,
    device: Device,
}

#[derive(Serialize, Deserialize)]
struct FgdMeta {
    config: FgdConfig,
    mean: Vec<f32>,
    std: Vec<f32>,
}

impl FgdEvaluator {
    /// Trains on windows (each `window × dim` values, row-major) with L1 reconstruction plus L1
    /// on frame differences. Returns the evaluator and the mean loss of each epoch.
    pub fn train(cfg: FgdConfig, windows: &[Vec<f32>], device: &Device) -> Result<(Self, Vec<f32>)> {
        let n = cfg.window * cfg.dim;
        if windows.len() < 2 || windows.iter().any(|w| w.len() != n) {
            return Err(ModelError::InvalidInput(format!("need ≥ 2 windows of {n} values")));
        }
        let (mean, std) = channel_stats(windows, cfg.dim);
        let train_device = device.clone().autodiff();
        // Seeded so that one config and data set always give the same evaluator.
        let mut net = crate::backend::seeded(&train_device, cfg.seed, || MotionAutoencoder::new(&cfg, &train_device))?;
        let mut optim = AdamConfig::new().with_beta_1(0.5).init();
        let mut order: Vec<usize> = (0..windows.len()).collect();
        let mut rng = Xoshiro::new(cfg.seed);
        let mut curve = Vec::with_capacity(cfg.epochs);
        for _ in 0..cfg.epochs {
            for i in (1..order.len()).rev() {
                order.swap(i, rng.below(i + 1));
            }
            let (mut total, mut batches) = (0.0f32, 0usize);
            for chunk in order.chunks(cfg.batch.max(1)) {
                let x = batch_tensor(windows, chunk, &cfg, &mean, &std, &train_device);
                let y = net.decode(net.encode(x.clone()));
                let w = cfg.window;
                let recon = (y.clone() - x.clone()).abs().mean();
                let dy = y.clone().narrow(1, 1, w - 1) - y.narrow(1, 0, w - 1);
                let dx = x.clone().narrow(1, 1, w - 1) - x.narrow(1, 0, w - 1);
                let loss = recon + (dy - dx).abs().mean();
                total += loss.clone().into_scalar::<f32>();
                batches += 1;
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(cfg.lr, net, grads);
            }
            curve.push(total / batches.max(1) as f32);
        }
        let net = net.valid().to_device(device);
        Ok((Self { config: cfg, mean, std, net, device: device.clone() }, curve))
    }

    /// Latent vectors of windows (f64 for the covariances).
    pub fn embed(&self, windows: &[Vec<f32>]) -> Result<Vec<Vec<f64>>> {
        let n = self.config.window * self.config.dim;
        if windows.iter().any(|w| w.len() != n) {
            return Err(ModelError::InvalidInput(format!("windows must hold {n} values")));
        }
        let idx: Vec<usize> = (0..windows.len()).collect();
        let mut out = Vec::with_capacity(windows.len());
        for chunk in idx.chunks(256) {
            let x = batch_tensor(windows, chunk, &self.config, &self.mean, &self.std, &self.device);
            let z = self.net.encode(x);
            let latent = self.config.latent;
            let v = z
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .map_err(|e| ModelError::InvalidInput(format!("{e:?}")))?;
            out.extend(v.chunks(latent).map(|c| c.iter().map(|&x| f64::from(x)).collect()));
        }
        Ok(out)
    }

    /// FGD in the feature space between two sets of windows.
    pub fn fgd(&self, real: &[Vec<f32>], generated: &[Vec<f32>]) -> Result<f64> {
        let (a, b) = (self.embed(real)?, self.embed(generated)?);
        persona_gestor_motion::metrics::frechet_distance(&a, &b).map_err(|e| ModelError::InvalidInput(e.to_string()))
    }

    /// Saves `<path>` (safetensors) and `<path>.json` beside it (config and normalisation).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut store = SafetensorsStore::from_file(path).overwrite(true);
        self.net
            .save_into(&mut store)
            .map_err(|e| ModelError::BadFile { path: path.to_owned(), reason: e.to_string() })?;
        let meta = FgdMeta { config: self.config.clone(), mean: self.mean.clone(), std: self.std.clone() };
        let json = serde_json::to_string(&meta).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let mp = path.with_extension("json");
        std::fs::write(&mp, json).map_err(|source| ModelError::Io { path: mp, source })
    }

    /// Loads what [`save`](Self::save) wrote.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let mp = path.with_extension("json");
        let text = std::fs::read_to_string(&mp).map_err(|source| ModelError::Io { path: mp.clone(), source })?;
        let meta: FgdMeta =
            serde_json::from_str(&text).map_err(|e| ModelError::BadFile { path: mp, reason: e.to_string() })?;
        let mut net = MotionAutoencoder::new(&meta.config, device)?;
        let res = net
            .load_from(&mut SafetensorsStore::from_file(path))
            .map_err(|e| ModelError::BadFile { path: path.to_owned(), reason: e.to_string() })?;
        if !res.missing.is_empty() || !res.errors.is_empty() {
            return Err(ModelError::WeightMismatch {
                source_name: path.display().to_string(),
                problems: res.missing.iter().map(|(p, _)| format!("missing tensor `{p}`")).collect(),
            });
        }
        Ok(Self { config: meta.config, mean: meta.mean, std: meta.std, net, device: device.clone() })
    }
}

fn channel_stats(windows: &[Vec<f32>], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0.0f64; dim];
    let mut sq = vec![0.0f64; dim];
    let mut count = 0usize;
    for w in windows {
        for frame in w.chunks(dim) {
            for (k, &v) in frame.iter().enumerate() {
                sum[k] += f64::from(v);
                sq[k] += f64::from(v) * f64::from(v);
            }
            count += 1;
        }
    }
    let c = count.max(1) as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / c) as f32).collect();
    let std = sq.iter().zip(&sum).map(|(q, s)| ((q / c - (s / c).powi(2)).max(0.0).sqrt().max(1e-6)) as f32).collect();
    (mean, std)
}

fn batch_tensor(
    windows: &[Vec<f32>],
    idx: &[usize],
    cfg: &FgdConfig,
    mean: &[f32],
    std: &[f32],
    device: &Device,
) -> Tensor<3> {
    let mut data = Vec::with_capacity(idx.len() * cfg.window * cfg.dim);
    for &i in idx {
        for frame in windows[i].chunks(cfg.dim) {
            data.extend(frame.iter().zip(mean).zip(std).map(|((v, m), s)| (v - m) / s));
        }
    }
    Tensor::from_data(TensorData::new(data, [idx.len(), cfg.window, cfg.dim]), device)
}
