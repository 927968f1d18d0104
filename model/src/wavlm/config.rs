//! The subset of a HuggingFace `WavLMConfig` that inference needs.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// How the conv feature extractor normalises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatExtractNorm {
    /// Base/Base+: GroupNorm (one group per channel, over time) after conv 0 only.
    Group,
    /// Large: LayerNorm over channels after every conv.
    Layer,
}

/// WavLM hyper-parameters, read from HF `config.json` (unknown fields are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WavLmConfig {
    /// Model width D'.
    pub hidden_size: usize,
    /// Number of transformer layers.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// FFN width.
    pub intermediate_size: usize,
    /// Output channels of each conv layer.
    pub conv_dim: Vec<usize>,
    /// Kernel of each conv layer.
    pub conv_kernel: Vec<usize>,
    /// Stride of each conv layer.
    pub conv_stride: Vec<usize>,
    /// Whether the conv layers have biases.
    #[serde(default)]
    pub conv_bias: bool,
    /// `"group"` (Base) or `"layer"` (Large).
    pub feat_extract_norm: FeatExtractNorm,
    /// Pre-LN (Large, true) or post-LN (Base, false) transformer.
    pub do_stable_layer_norm: bool,
    /// Positional conv kernel.
    pub num_conv_pos_embeddings: usize,
    /// Positional conv groups.
    pub num_conv_pos_embedding_groups: usize,
    /// Relative-position buckets.
    pub num_buckets: usize,
    /// Largest distinguished relative distance.
    pub max_bucket_distance: usize,
    /// LayerNorm epsilon.
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
}

fn default_eps() -> f64 {
    1e-5
}

impl WavLmConfig {
    /// Reads and checks an HF `config.json`.
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
        let cfg: Self = serde_json::from_str(&text)
            .map_err(|e| ModelError::BadFile { path: path.to_owned(), reason: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Official WavLM-Large geometry.
    pub fn large() -> Self {
        Self {
            hidden_size: 1024,
            num_hidden_layers: 24,
            num_attention_heads: 16,
            intermediate_size: 4096,
            feat_extract_norm: FeatExtractNorm::Layer,
            do_stable_layer_norm: true,
            ..Self::base()
        }
    }

    /// Official WavLM-Base / Base+ geometry.
    pub fn base() -> Self {
        Self {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            intermediate_size: 3072,
            conv_dim: vec![512; 7],
            conv_kernel: vec![10, 3, 3, 3, 3, 2, 2],
            conv_stride: vec![5, 2, 2, 2, 2, 2, 2],
            conv_bias: false,
            feat_extract_norm: FeatExtractNorm::Group,
            do_stable_layer_norm: false,
            num_conv_pos_embeddings: 128,
            num_conv_pos_embedding_groups: 16,
            num_buckets: 320,
            max_bucket_distance: 800,
            layer_norm_eps: 1e-5,
        }
    }

    /// Checks the consistency that the forward pass relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::InvalidConfig(m));
        if self.conv_dim.is_empty()
            || self.conv_dim.len() != self.conv_kernel.len()
            || self.conv_dim.len() != self.conv_stride.len()
        {
            return bad("conv_dim, conv_kernel and conv_stride must be non-empty and of equal length".into());
        }
        if self.num_attention_heads == 0 || !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return bad(format!(
                "hidden_size {} is not divisible by {} heads",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.num_conv_pos_embedding_groups == 0
            || !self.hidden_size.is_multiple_of(self.num_conv_pos_embedding_groups)
        {
            return bad("hidden_size must be divisible by num_conv_pos_embedding_groups".into());
        }
        if self.num_buckets < 4 || self.num_hidden_layers == 0 {
            return bad("need at least one layer and four buckets".into());
        }
        Ok(())
    }

    /// Receptive field and hop of the conv stack, in samples.
    pub fn receptive_field_and_hop(&self) -> (usize, usize) {
        let (mut rf, mut hop) = (1, 1);
        for (&k, &s) in self.conv_kernel.iter().zip(&self.conv_stride) {
            rf += (k - 1) * hop;
            hop *= s;
        }
        (rf, hop)
    }

    /// Tokens produced for `samples` input samples (0 if too short).
    pub fn num_tokens(&self, samples: usize) -> usize {
        let mut t = samples;
        for (&k, &s) in self.conv_kernel.iter().zip(&self.conv_stride) {
            if t < k {
                return 0;
            }
            t = (t - k) / s + 1;
        }
        t
    }
}

/// HF `_relative_positions_bucket` for rel = key − query.
pub fn relative_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let nb = (num_buckets / 2) as i64;
    let mut bucket = if rel > 0 { nb } else { 0 };
    let m = rel.abs();
    let max_exact = nb / 2;
    if m < max_exact {
        bucket += m;
    } else {
        // HF evaluates the log in f32 and truncates toward zero.
        let ratio = ((m as f32 / max_exact as f32).ln() / (max_distance as f32 / max_exact as f32).ln())
            * (nb - max_exact) as f32;
        let large = max_exact + ratio as i64;
        bucket += large.min(nb - 1);
    }
    bucket as usize
}
