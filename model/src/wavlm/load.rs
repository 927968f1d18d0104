//! Loading HF `WavLMModel` safetensors (with or without the `wavlm.` prefix, either
//! weight-norm spelling of the positional conv).

use std::path::Path;

use burn::module::Param;
use burn::nn::conv::Conv1dConfig;
use burn::nn::{GroupNormConfig, PaddingConfig1d};
use burn::tensor::{Device, Tensor, TensorData};

use super::{FeatExtractNorm, WavLm, WavLmConfig, WavLmLayer};
use crate::error::Result;
use crate::weights::WeightLoader;

impl WavLm {
    /// Loads `config.json` and `model.safetensors` from an HF model folder.
    pub fn from_hf_dir(dir: &Path, device: &Device) -> Result<Self> {
        let config = WavLmConfig::from_json_file(&dir.join("config.json"))?;
        let mut loader = WeightLoader::open(&dir.join("model.safetensors"), device)?;
        if !loader.contains("feature_projection.projection.weight") {
            loader.strip_prefix("wavlm.");
        }
        Self::load(config, &mut loader).and_then(|m| loader.finish().map(|()| m))
    }

    /// A model of the given geometry with every weight zero: for benchmarks and shape checks,
    /// where only the cost of the forward pass matters.
    pub fn zeros(config: WavLmConfig, device: &Device) -> Result<Self> {
        let mut empty = WeightLoader::new("zeros", Default::default(), device);
        Self::load(config, &mut empty)
    }

    /// Builds the model from HF-named tensors; problems accumulate in `w` (call `finish`).
    pub fn load(config: WavLmConfig, w: &mut WeightLoader) -> Result<Self> {
        config.validate()?;
        w.ignore("masked_spec_embed");
        let device = w.device().clone();
        let eps = config.layer_norm_eps;
        let mut conv_layers = Vec::new();
        let mut conv_layer_norms = Vec::new();
        let mut conv_group_norm = None;
        let mut c_in = 1;
        for (i, ((&c, &k), &s)) in config.conv_dim.iter().zip(&config.conv_kernel).zip(&config.conv_stride).enumerate()
        {
            let p = format!("feature_extractor.conv_layers.{i}");
            conv_layers.push(w.conv1d(&format!("{p}.conv"), c_in, c, k, s, 1, 0, config.conv_bias));
            match config.feat_extract_norm {
                FeatExtractNorm::Layer => conv_layer_norms.push(w.layer_norm(&format!("{p}.layer_norm"), c, eps)),
                FeatExtractNorm::Group if i == 0 => {
                    let mut gn = GroupNormConfig::new(c, c).with_epsilon(eps).init(&device);
                    gn.gamma = Some(Param::from_tensor(w.tensor(&format!("{p}.layer_norm.weight"), [c])));
                    gn.beta = Some(Param::from_tensor(w.tensor(&format!("{p}.layer_norm.bias"), [c])));
                    conv_group_norm = Some(gn);
                }
                FeatExtractNorm::Group => {}
            }
            c_in = c;
        }
        let d = config.hidden_size;
        let feature_layer_norm = w.layer_norm("feature_projection.layer_norm", c_in, eps);
        let feature_projection = w.linear("feature_projection.projection", c_in, d, true);
        let pos_conv = load_pos_conv(&config, w, &device);
        let encoder_layer_norm = w.layer_norm("encoder.layer_norm", d, eps);
        let heads = config.num_attention_heads;
        let rel_attn_embed = Param::from_tensor(
            w.tensor("encoder.layers.0.attention.rel_attn_embed.weight", [config.num_buckets, heads]),
        );
        let dh = d / heads;
        let layers = (0..config.num_hidden_layers)
            .map(|l| {
                let p = format!("encoder.layers.{l}");
                WavLmLayer {
                    q_proj: w.linear(&format!("{p}.attention.q_proj"), d, d, true),
                    k_proj: w.linear(&format!("{p}.attention.k_proj"), d, d, true),
                    v_proj: w.linear(&format!("{p}.attention.v_proj"), d, d, true),
                    out_proj: w.linear(&format!("{p}.attention.out_proj"), d, d, true),
                    gru_rel_pos_linear: w.linear(&format!("{p}.attention.gru_rel_pos_linear"), dh, 8, true),
                    gru_rel_pos_const: Param::from_tensor(
                        w.tensor::<4>(&format!("{p}.attention.gru_rel_pos_const"), [1, heads, 1, 1]).reshape([heads]),
                    ),
                    layer_norm: w.layer_norm(&format!("{p}.layer_norm"), d, eps),
                    ffn_in: w.linear(
                        &format!("{p}.feed_forward.intermediate_dense"),
                        d,
                        config.intermediate_size,
                        true,
                    ),
                    ffn_out: w.linear(&format!("{p}.feed_forward.output_dense"), config.intermediate_size, d, true),
                    final_layer_norm: w.layer_norm(&format!("{p}.final_layer_norm"), d, eps),
                    heads,
                    stable: config.do_stable_layer_norm,
                }
            })
            .collect();
        let mut model = Self {
            conv_layers,
            conv_group_norm,
            conv_layer_norms,
            feature_layer_norm,
            feature_projection,
            pos_conv,
            encoder_layer_norm,
            rel_attn_embed,
            layers,
            config,
            cpu: None,
        };
        model.set_cpu_kernels(true);
        Ok(model)
    }
}

/// Folds the weight norm (`w = g · v / ‖v‖` per kernel tap, norm over output and input
/// channels) into a plain grouped conv kernel.
fn load_pos_conv(config: &WavLmConfig, w: &mut WeightLoader, device: &Device) -> burn::nn::conv::Conv1d {
    let d = config.hidden_size;
    let (k, groups) = (config.num_conv_pos_embeddings, config.num_conv_pos_embedding_groups);
    let p = "encoder.pos_conv_embed.conv";
    let (g_name, v_name) = if w.contains(&format!("{p}.weight_g")) {
        (format!("{p}.weight_g"), format!("{p}.weight_v"))
    } else {
        (format!("{p}.parametrizations.weight.original0"), format!("{p}.parametrizations.weight.original1"))
    };
    let g = w.take_raw(&g_name, &[1, 1, k]);
    let mut v = w.take_raw(&v_name, &[d, d / groups, k]);
    let rows = d * (d / groups);
    for tap in 0..k {
        let norm = (0..rows).map(|r| f64::from(v[r * k + tap]).powi(2)).sum::<f64>().sqrt();
        let scale = if norm > 0.0 { f64::from(g[tap]) / norm } else { 0.0 };
        for r in 0..rows {
            v[r * k + tap] = (f64::from(v[r * k + tap]) * scale) as f32;
        }
    }
    let mut conv = Conv1dConfig::new(d, d, k)
        .with_groups(groups)
        .with_padding(PaddingConfig1d::Explicit(k / 2, k / 2))
        .init(device);
    conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(v, [d, d / groups, k]), device));
    conv.bias = Some(Param::from_tensor(w.tensor(&format!("{p}.bias"), [d])));
    conv
}
