//! WavLM speech encoder with HuggingFace `WavLMModel` semantics (inference, eval mode).
//!
//! Base/Base+ (group-norm conv stack, post-LN encoder) and Large (layer-norm conv stack,
//! stable pre-LN encoder) share one module; the config picks the path.

mod config;
mod cpu;
mod load;
mod unilm;

pub use config::{FeatExtractNorm, WavLmConfig, relative_bucket};
pub use unilm::{config_from_unilm, hf_name};

use std::sync::Arc;

use burn::module::{Module, Param};
use burn::nn::conv::Conv1d;
use burn::nn::{GroupNorm, LayerNorm, Linear};
use burn::tensor::activation::{gelu, sigmoid, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::{ModelError, Result};
use crate::gemm::host_values;

/// One encoder layer with gated relative position bias.
#[derive(Module, Debug)]
pub struct WavLmLayer {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    gru_rel_pos_linear: Linear,
    /// `gru_rel_pos_const`, one per head.
    gru_rel_pos_const: Param<Tensor<1>>,
    layer_norm: LayerNorm,
    ffn_in: Linear,
    ffn_out: Linear,
    final_layer_norm: LayerNorm,
    heads: usize,
    stable: bool,
}

/// The WavLM encoder.
#[derive(Module, Debug)]
pub struct WavLm {
    conv_layers: Vec<Conv1d>,
    /// Base: GroupNorm after conv 0 only.
    conv_group_norm: Option<GroupNorm>,
    /// Large: LayerNorm after every conv.
    conv_layer_norms: Vec<LayerNorm>,
    feature_layer_norm: LayerNorm,
    feature_projection: Linear,
    pos_conv: Conv1d,
    encoder_layer_norm: LayerNorm,
    /// `rel_attn_embed` of layer 0: [num_buckets, heads].
    rel_attn_embed: Param<Tensor<2>>,
    layers: Vec<WavLmLayer>,
    #[module(skip)]
    config: WavLmConfig,
    /// The pass packed for the CPU kernels (built at load on the CPU device, not under
    /// autodiff): [`forward`](WavLm::forward) and [`hidden_state`](WavLm::hidden_state) take it
    /// for waveforms on that device.
    #[module(skip)]
    cpu: Option<Arc<cpu::CpuWavLm>>,
}

/// Every intermediate of one forward pass (what the parity fixtures hold).
#[derive(Debug, Clone)]
pub struct WavLmOutput {
    /// Conv stack output, [B, T', C].
    pub conv_features: Tensor<3>,
    /// After the projection LayerNorm, [B, T', C].
    pub extract_features: Tensor<3>,
    /// Encoder input, [B, T', D'].
    pub projected_features: Tensor<3>,
    /// Positional conv embedding, [B, T', D'].
    pub pos_conv_embedding: Tensor<3>,
    /// HF `hidden_states[0..=n]` for the layers run.
    pub hidden_states: Vec<Tensor<3>>,
    /// HF `last_hidden_state` (only when every layer ran).
    pub last_hidden_state: Option<Tensor<3>>,
    /// Layer 0's ungated position bias, [heads, T', T'].
    pub position_bias: Tensor<3>,
}

impl WavLm {
    /// The configuration this model was built with.
    pub fn config(&self) -> &WavLmConfig {
        &self.config
    }

    /// Feature width D'.
    pub fn hidden_size(&self) -> usize {
        self.config.hidden_size
    }

    /// Runs the conv stack: `wave` [B, L] → [B, T', C].
    pub fn conv_features(&self, wave: Tensor<2>) -> Tensor<3> {
        let mut x = wave.unsqueeze_dim::<3>(1);
        for (i, conv) in self.conv_layers.iter().enumerate() {
            x = conv.forward(x);
            if i == 0
                && let Some(gn) = &self.conv_group_norm
            {
                x = gn.forward(x);
            }
            if let Some(ln) = self.conv_layer_norms.get(i) {
                x = ln.forward(x.swap_dims(1, 2)).swap_dims(1, 2);
            }
            x = gelu(x);
        }
        x.swap_dims(1, 2)
    }

    /// Full forward pass up to and including layer `max_layer` (1-based; 0 runs no layer).
    ///
    /// `wave`: [B, L] at 16 kHz, L ≥ the conv stack's receptive field (400 samples). On the
    /// CPU device (not under autodiff) this runs on the CPU kernels, else on burn's operations
    /// ([`forward_backend`](Self::forward_backend)); they differ by rounding.
    pub fn forward(&self, wave: Tensor<2>, max_layer: usize) -> Result<WavLmOutput> {
        let [b, len] = wave.dims();
        let tokens = self.tokens(len)?;
        let max_layer = max_layer.min(self.layers.len());
        if let Some(pass) = self.cpu_pass(&wave, max_layer, true) {
            let device = wave.device();
            let (c, d) = (self.config.conv_dim.last().copied().unwrap_or(0), self.config.hidden_size);
            let tensor = |v: Vec<f32>, w: usize| Tensor::<3>::from_data(TensorData::new(v, [b, tokens, w]), &device);
            return Ok(WavLmOutput {
                conv_features: tensor(pass.conv_features, c),
                extract_features: tensor(pass.extract_features, c),
                projected_features: tensor(pass.projected_features, d),
                pos_conv_embedding: tensor(pass.pos_conv_embedding, d),
                hidden_states: pass.hidden_states.into_iter().map(|h| tensor(h, d)).collect(),
                last_hidden_state: pass.last_hidden_state.map(|h| tensor(h, d)),
                position_bias: self.position_bias(tokens),
            });
        }
        self.forward_backend(wave, max_layer)
    }

    /// [`forward`](Self::forward) on burn's operations (any device, autodiff included).
    pub fn forward_backend(&self, wave: Tensor<2>, max_layer: usize) -> Result<WavLmOutput> {
        let [_, len] = wave.dims();
        let tokens = self.tokens(len)?;
        let max_layer = max_layer.min(self.layers.len());
        let conv_features = self.conv_features(wave);
        let extract_features = self.feature_layer_norm.forward(conv_features.clone());
        let projected_features = self.feature_projection.forward(extract_features.clone());
        let pos_conv_embedding = self.pos_conv_embedding(projected_features.clone());
        let mut x = projected_features.clone() + pos_conv_embedding.clone();
        if !self.config.do_stable_layer_norm {
            x = self.encoder_layer_norm.forward(x);
        }
        let position_bias = self.position_bias(tokens);
        let mut hidden_states = vec![x.clone()];
        for layer in &self.layers[..max_layer] {
            x = layer.forward(x, position_bias.clone());
            hidden_states.push(x.clone());
        }
        let last_hidden_state = (max_layer == self.layers.len())
            .then(|| if self.config.do_stable_layer_norm { self.encoder_layer_norm.forward(x.clone()) } else { x });
        Ok(WavLmOutput {
            conv_features,
            extract_features,
            projected_features,
            pos_conv_embedding,
            hidden_states,
            last_hidden_state,
            position_bias,
        })
    }

    /// HF `hidden_states[index]`: [B, T', D'] (index 0 is the encoder input, k the output of
    /// layer k; no final LayerNorm on any index).
    pub fn hidden_state(&self, wave: Tensor<2>, index: usize) -> Result<Tensor<3>> {
        if index > self.layers.len() {
            return Err(ModelError::InvalidInput(format!(
                "hidden state {index} requested of a {}-layer WavLM",
                self.layers.len()
            )));
        }
        let [b, len] = wave.dims();
        let tokens = self.tokens(len)?;
        if let Some(mut pass) = self.cpu_pass(&wave, index, false) {
            let data = TensorData::new(pass.hidden_states.swap_remove(0), [b, tokens, self.config.hidden_size]);
            return Ok(Tensor::from_data(data, &wave.device()));
        }
        let mut out = self.forward_backend(wave, index)?;
        out.hidden_states.pop().ok_or_else(|| ModelError::InvalidInput("no hidden state".into()))
    }

    /// Whether this model holds its CPU-kernel packing (on the CPU device, not under autodiff,
    /// unless set off).
    pub fn has_cpu_kernels(&self) -> bool {
        self.cpu.is_some()
    }

    /// Turns the CPU kernels on or off (burn's operations everywhere, for comparison; what
    /// `ModelOptions::cpu_kernels`, `PERSONA_GESTOR_CPU_KERNELS=off`, sets in the CLI and the
    /// plugin). On packs the weights again from the module, where the device allows: the
    /// packing is of the weights at load, so call it after changing them (`load_record`,
    /// `map`). The encoder layers are packed on their first use.
    pub fn set_cpu_kernels(&mut self, on: bool) {
        self.cpu = None;
        if on {
            let device = self.rel_attn_embed.device();
            self.cpu = (!device.is_autodiff() && device == Device::flex())
                .then(|| cpu::CpuWavLm::new(self).map(Arc::new))
                .flatten();
        }
    }

    /// Tokens for `len` samples, refusing a waveform shorter than the receptive field.
    fn tokens(&self, len: usize) -> Result<usize> {
        match self.config.num_tokens(len) {
            0 => Err(ModelError::InvalidInput(format!("{len} samples are fewer than WavLM's receptive field"))),
            t => Ok(t),
        }
    }

    /// The CPU kernels' pass over `wave`, where it is on their device and they are on.
    fn cpu_pass(&self, wave: &Tensor<2>, max_layer: usize, keep: bool) -> Option<cpu::CpuPass> {
        let cpu = self.cpu.as_ref()?;
        let device = wave.device();
        if device.is_autodiff() || device != Device::flex() {
            return None;
        }
        let [b, _] = wave.dims();
        cpu.run(self, &host_values(wave.clone())?, b, max_layer, keep)
    }

    fn pos_conv_embedding(&self, x: Tensor<3>) -> Tensor<3> {
        let [_, t, _] = x.dims();
        let y = self.pos_conv.forward(x.swap_dims(1, 2));
        // The even kernel with padding k/2 yields one frame too many; HF drops the last.
        let y = y.narrow(2, 0, t);
        gelu(y).swap_dims(1, 2)
    }

    /// Layer 0's relative position bias `rel_attn_embed[bucket(j − i)]`, [heads, T, T].
    fn position_bias(&self, t: usize) -> Tensor<3> {
        let (nb, md) = (self.config.num_buckets, self.config.max_bucket_distance);
        let idx: Vec<i64> =
            (0..t).flat_map(|i| (0..t).map(move |j| relative_bucket(j as i64 - i as i64, nb, md) as i64)).collect();
        let device = self.rel_attn_embed.device();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [t * t]), &device);
        let heads = self.config.num_attention_heads;
        self.rel_attn_embed.val().select(0, idx).reshape([t, t, heads]).permute([2, 0, 1])
    }
}

impl WavLmLayer {
    fn forward(&self, x: Tensor<3>, position_bias: Tensor<3>) -> Tensor<3> {
        if self.stable {
            let h = self.layer_norm.forward(x.clone());
            let x = x + self.attention(h, position_bias);
            let f = self.final_layer_norm.forward(x.clone());
            x.clone() + self.ffn(f)
        } else {
            let x = self.layer_norm.forward(x.clone() + self.attention(x, position_bias));
            self.final_layer_norm.forward(x.clone() + self.ffn(x))
        }
    }

    fn ffn(&self, x: Tensor<3>) -> Tensor<3> {
        self.ffn_out.forward(gelu(self.ffn_in.forward(x)))
    }

    /// Multi-head attention with the gated relative bias; `x`: [B, T, D'].
    fn attention(&self, x: Tensor<3>, position_bias: Tensor<3>) -> Tensor<3> {
        let [b, t, d] = x.dims();
        let h = self.heads;
        let dh = d / h;
        let split = |y: Tensor<3>| y.reshape([b, t, h, dh]).swap_dims(1, 2);
        let q = split(self.q_proj.forward(x.clone())) * (1.0 / (dh as f64).sqrt());
        let k = split(self.k_proj.forward(x.clone()));
        let v = split(self.v_proj.forward(x.clone()));
        // Gate from this layer's attention input, per head and query.
        let g = self.gru_rel_pos_linear.forward(split(x)); // [B, h, T, 8]
        let g = sigmoid(g.reshape([b, h, t, 2, 4]).sum_dim(4).reshape([b, h, t, 2]));
        let gate_a = g.clone().narrow(3, 0, 1);
        let gate_b = g.narrow(3, 1, 1);
        let c = self.gru_rel_pos_const.val().reshape([1, h, 1, 1]);
        let gate = gate_a * (gate_b * c - 1.0) + 2.0; // [B, h, T, 1]
        let logits = q.matmul(k.swap_dims(2, 3)) + gate * position_bias.unsqueeze_dim::<4>(0);
        let attn = softmax(logits, 3).matmul(v); // [B, h, T, dh]
        self.out_proj.forward(attn.swap_dims(1, 2).reshape([b, t, d]))
    }
}
