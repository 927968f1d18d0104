//! WavLM in microsoft/unilm naming (the `WavLM-Large.pt` layout, and the copy the authors save
//! inside their checkpoints under `model.wavLMEncoder.model.`), renamed to HF names
//! (spec Appendix B) so that one loader serves both.

use std::collections::BTreeMap;

use super::{FeatExtractNorm, WavLm, WavLmConfig};
use crate::error::{ModelError, Result};
use crate::weights::{HostTensor, WeightLoader};

/// The HF name of a unilm tensor name; `None` for names with no HF counterpart.
pub fn hf_name(unilm: &str) -> Option<String> {
    if let Some(rest) = unilm.strip_prefix("feature_extractor.conv_layers.") {
        let (i, tail) = rest.split_once('.')?;
        let tail = match tail {
            "0.weight" => "conv.weight",
            "0.bias" => "conv.bias",
            // Base: GroupNorm at index 2 of conv 0; Large: LayerNorm inside a Sequential at 2.1.
            "2.weight" | "2.1.weight" => "layer_norm.weight",
            "2.bias" | "2.1.bias" => "layer_norm.bias",
            _ => return None,
        };
        return Some(format!("feature_extractor.conv_layers.{i}.{tail}"));
    }
    if let Some(tail) = unilm.strip_prefix("layer_norm.") {
        return Some(format!("feature_projection.layer_norm.{tail}"));
    }
    if let Some(tail) = unilm.strip_prefix("post_extract_proj.") {
        return Some(format!("feature_projection.projection.{tail}"));
    }
    if let Some(tail) = unilm.strip_prefix("encoder.pos_conv.0.") {
        return Some(format!("encoder.pos_conv_embed.conv.{tail}"));
    }
    if unilm == "mask_emb" {
        return Some("masked_spec_embed".into());
    }
    if unilm.starts_with("encoder.layer_norm.") {
        return Some(unilm.to_owned());
    }
    let rest = unilm.strip_prefix("encoder.layers.")?;
    let (l, tail) = rest.split_once('.')?;
    let tail = if let Some(t) = tail.strip_prefix("self_attn.") {
        match t {
            "grep_a" => "attention.gru_rel_pos_const".to_owned(),
            _ if t.starts_with("grep_linear.") => {
                format!("attention.gru_rel_pos_linear.{}", &t["grep_linear.".len()..])
            }
            _ if t.starts_with("relative_attention_bias.") => {
                format!("attention.rel_attn_embed.{}", &t["relative_attention_bias.".len()..])
            }
            _ if ["q_proj.", "k_proj.", "v_proj.", "out_proj."].iter().any(|p| t.starts_with(p)) => {
                format!("attention.{t}")
            }
            _ => return None,
        }
    } else if let Some(t) = tail.strip_prefix("self_attn_layer_norm.") {
        format!("layer_norm.{t}")
    } else if let Some(t) = tail.strip_prefix("fc1.") {
        format!("feed_forward.intermediate_dense.{t}")
    } else if let Some(t) = tail.strip_prefix("fc2.") {
        format!("feed_forward.output_dense.{t}")
    } else if tail.starts_with("final_layer_norm.") {
        tail.to_owned()
    } else {
        return None;
    };
    Some(format!("encoder.layers.{l}.{tail}"))
}

/// The geometry of unilm-named weights, read off their shapes. unilm checkpoints carry their
/// config in a pickled `cfg` that a state dict lacks; every size that matters shows in a shape,
/// and the Large recipe (layer-norm conv stack) always comes with the pre-LN encoder.
pub fn config_from_unilm(tensors: &BTreeMap<String, HostTensor>) -> Result<WavLmConfig> {
    let shape = |k: &str| tensors.get(k).map(|t| t.shape.clone());
    let missing = |k: &str| ModelError::WeightMismatch {
        source_name: "WavLM (unilm names)".into(),
        problems: vec![format!("missing tensor `{k}`")],
    };
    let proj = shape("post_extract_proj.weight").ok_or_else(|| missing("post_extract_proj.weight"))?;
    let fc1 = shape("encoder.layers.0.fc1.weight").ok_or_else(|| missing("encoder.layers.0.fc1.weight"))?;
    let bias = shape("encoder.layers.0.self_attn.relative_attention_bias.weight")
        .ok_or_else(|| missing("encoder.layers.0.self_attn.relative_attention_bias.weight"))?;
    let pos = shape("encoder.pos_conv.0.weight_v").ok_or_else(|| missing("encoder.pos_conv.0.weight_v"))?;
    let convs: Vec<Vec<usize>> =
        (0..).map_while(|i| shape(&format!("feature_extractor.conv_layers.{i}.0.weight"))).collect();
    let (&[d, _], &[ffn, _], &[buckets, heads], &[_, per_group, kernel], false) =
        (proj.as_slice(), fc1.as_slice(), bias.as_slice(), pos.as_slice(), convs.is_empty())
    else {
        return Err(ModelError::WeightMismatch {
            source_name: "WavLM (unilm names)".into(),
            problems: vec![format!(
                "unexpected shapes: post_extract_proj {proj:?}, fc1 {fc1:?}, relative_attention_bias {bias:?}, pos_conv {pos:?}"
            )],
        });
    };
    let layer_norm = tensors.contains_key("feature_extractor.conv_layers.0.2.1.weight");
    let base = WavLmConfig::base();
    let config = WavLmConfig {
        hidden_size: d,
        num_hidden_layers: (0..)
            .take_while(|l| tensors.contains_key(&format!("encoder.layers.{l}.fc1.weight")))
            .count(),
        num_attention_heads: heads,
        intermediate_size: ffn,
        conv_dim: convs.iter().map(|s| s[0]).collect(),
        conv_kernel: convs.iter().map(|s| s.get(2).copied().unwrap_or(1)).collect(),
        // Strides are not in any shape; every released WavLM uses the standard stack.
        conv_stride: if convs.len() == base.conv_stride.len() {
            base.conv_stride.clone()
        } else {
            vec![2; convs.len()]
        },
        conv_bias: tensors.contains_key("feature_extractor.conv_layers.0.0.bias"),
        feat_extract_norm: if layer_norm { FeatExtractNorm::Layer } else { FeatExtractNorm::Group },
        do_stable_layer_norm: layer_norm,
        num_conv_pos_embeddings: kernel,
        num_conv_pos_embedding_groups: d / per_group.max(1),
        num_buckets: buckets,
        ..base
    };
    config.validate()?;
    Ok(config)
}

impl WavLm {
    /// Builds a WavLM from unilm-named tensors (geometry from [`config_from_unilm`]); every
    /// tensor without an HF counterpart is reported as unexpected.
    pub fn from_unilm(
        source: &str,
        tensors: BTreeMap<String, HostTensor>,
        device: &burn::tensor::Device,
    ) -> Result<Self> {
        let config = config_from_unilm(&tensors)?;
        let renamed = tensors
            .into_iter()
            .map(|(k, v)| (hf_name(&k).unwrap_or_else(|| format!("{k} (unilm name with no HF counterpart)")), v))
            .collect();
        let mut loader = WeightLoader::new(source, renamed, device);
        Self::load(config, &mut loader).and_then(|m| loader.finish().map(|()| m))
    }
}
