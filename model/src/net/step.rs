//! Diffusion-step embedding n′: sinusoidal table → Linear → SiLU → Linear.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor, TensorData};

/// Maps integer steps to [B, H] vectors.
#[derive(Module, Debug)]
pub struct StepEmbedding {
    fc1: Linear,
    fc2: Linear,
    table_dim: usize,
}

impl StepEmbedding {
    /// Table width `table_dim` (even), output width `hidden`.
    pub fn new(table_dim: usize, hidden: usize, device: &Device) -> Self {
        Self {
            fc1: LinearConfig::new(table_dim, hidden).init(device),
            fc2: LinearConfig::new(hidden, hidden).init(device),
            table_dim,
        }
    }

    /// [cos(t·f_i), sin(t·f_i)] with f_i = 10000^(−i/half), computed in f64.
    pub fn table(&self, steps: &[usize], device: &Device) -> Tensor<2> {
        let half = self.table_dim / 2;
        let mut data = Vec::with_capacity(steps.len() * self.table_dim);
        for &t in steps {
            let freqs = (0..half).map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() * t as f64);
            let (cos, sin): (Vec<f32>, Vec<f32>) = freqs.map(|a| (a.cos() as f32, a.sin() as f32)).unzip();
            data.extend(cos);
            data.extend(sin);
        }
        Tensor::from_data(TensorData::new(data, [steps.len(), self.table_dim]), device)
    }

    /// n′ for each step: [B, H].
    pub fn forward(&self, steps: &[usize], device: &Device) -> Tensor<2> {
        self.fc2.forward(silu(self.fc1.forward(self.table(steps, device))))
    }
}
