//! Global style extractor: a depthwise-separable conv over the audio tokens, pooled to one
//! style token z_s that is broadcast-added to every token (paper §3, "GE").

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, PaddingConfig1d};
use burn::tensor::activation::{glu, silu};
use burn::tensor::{Device, Tensor};

/// LN → pointwise D'→2D' → GLU → depthwise k → SiLU → pointwise D'→D' → mean over time.
#[derive(Module, Debug)]
pub struct GlobalStyleExtractor {
    norm: LayerNorm,
    expand: Conv1d,
    depthwise: Conv1d,
    project: Conv1d,
}

impl GlobalStyleExtractor {
    /// Width `dim`, depthwise kernel `kernel` (odd, "same" padding).
    pub fn new(dim: usize, kernel: usize, device: &Device) -> Self {
        Self {
            norm: LayerNormConfig::new(dim).init(device),
            expand: Conv1dConfig::new(dim, 2 * dim, 1).init(device),
            depthwise: Conv1dConfig::new(dim, dim, kernel)
                .with_groups(dim)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init(device),
            project: Conv1dConfig::new(dim, dim, 1).init(device),
        }
    }

    /// `tokens`: [B, T', D'] → z_s: [B, 1, D'].
    pub fn forward(&self, tokens: Tensor<3>) -> Tensor<3> {
        let x = self.norm.forward(tokens).swap_dims(1, 2);
        let x = glu(self.expand.forward(x), 1);
        let x = self.project.forward(silu(self.depthwise.forward(x)));
        x.mean_dim(2).swap_dims(1, 2)
    }
}
