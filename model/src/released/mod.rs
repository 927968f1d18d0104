//! The released variant: the ε-network exactly as the authors' code computes it (spec §f,
//! §c.3–c.10), so that their Trinity / ZEGGS / BEAT checkpoints load and reproduce.
//!
//! It differs from the paper variant in every place the spec lists: a dense style conv
//! (k = 500, dilation 2) + LayerNorm; a down-sampler Conv1d(k = 201, stride 2, no padding) +
//! LayerNorm + LeakyReLU(0.2); the DiffWave step table built from torch's own f32 frequency
//! vector; blocks whose adaLN MLP has a LayerNorm, whose attention branch is Conformer
//! relative-position attention (u/v biases, relative shift, √H divisor, strict causal mask with
//! masked logits set to −1e9) followed by the Conformer convolution module, with the gate over
//! the whole branch; and fixed 20 s windows (999 tokens → 400 frames).

mod cpu;
mod load;
mod model;
mod random;

use std::collections::BTreeMap;
use std::sync::Arc;

use burn::module::Module;
use burn::nn::conv::Conv1d;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, PaddingConfig1d};
use burn::tensor::activation::{gelu_approximate, glu, leaky_relu, sigmoid, silu, softmax};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::error::{ModelError, Result};
use crate::gemm::WeightPrecision;
use crate::schedule::NoiseSchedule;

pub use load::{FREQS_KEY, ReleasedCheckpoint, WAVLM_PREFIX, is_released};
pub use model::{AudioScaler, ReleasedModel, WAVLM_LAYER};
pub use random::random_state_dict;

/// Samples of one released window (20 s at 16 kHz).
pub const WINDOW_SAMPLES: usize = 320_000;
/// WavLM tokens of one window.
pub const WINDOW_TOKENS: usize = 999;
/// Gesture frames of one window.
pub const WINDOW_FRAMES: usize = 400;

/// ε of the LayerNorms with an affine (adaLN, attention, convolution module, style, down-sampler).
const NORM_EPS: f64 = 1e-5;
/// ε of the blocks' and final layer's LayerNorm without an affine.
const PLAIN_EPS: f64 = 1e-6;

/// Sizes read off a checkpoint's tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReleasedDims {
    /// WavLM width D′.
    pub audio: usize,
    /// Model width H.
    pub hidden: usize,
    /// Gesture channels D.
    pub motion: usize,
    /// Heads.
    pub heads: usize,
    /// Blocks.
    pub blocks: usize,
}

/// Conformer relative multi-head self-attention (the MHSA module, with its own LayerNorm).
#[derive(Module, Debug)]
pub struct RelativeAttention {
    norm: LayerNorm,
    query: Linear,
    key: Linear,
    value: Linear,
    out: Linear,
    pos: Linear,
    /// u, [h, d_h].
    u_bias: Tensor<2>,
    /// v, [h, d_h].
    v_bias: Tensor<2>,
    /// The stored sinusoid table, [400, H].
    pe: Tensor<2>,
    heads: usize,
}

/// The Conformer convolution module: LN → pw conv → GLU → depthwise k3 (replicate) → BN →
/// Swish → pw conv.
#[derive(Module, Debug)]
pub struct ConvModule {
    norm: LayerNorm,
    pw1: Conv1d,
    dw: Conv1d,
    /// BatchNorm folded to a per-channel scale and shift (running statistics).
    bn_scale: Tensor<1>,
    bn_shift: Tensor<1>,
    pw2: Conv1d,
}

/// One released block.
#[derive(Module, Debug)]
pub struct ReleasedBlock {
    ada_norm: LayerNorm,
    ada_linear: Linear,
    norm0: LayerNorm,
    attention: RelativeAttention,
    conv: ConvModule,
    fc1: Linear,
    fc2: Linear,
}

/// The released ε-network.
#[derive(Module, Debug)]
pub struct ReleasedNet {
    style_conv: Conv1d,
    style_norm: LayerNorm,
    down_conv: Conv1d,
    down_norm: LayerNorm,
    /// torch's f32 `10 ** (arange(H) * 4 / H)`, [H] on the host.
    step_freqs: Vec<f32>,
    step1: Linear,
    step2: Linear,
    encoder: Conv1d,
    blocks: Vec<ReleasedBlock>,
    final_norm: LayerNorm,
    final_linear: Linear,
    decoder: Conv1d,
    #[module(skip)]
    dims: ReleasedDims,
    /// The step packed for the CPU kernels (built at load on the CPU device, not under
    /// autodiff): [`predict_eps`](ReleasedNet::predict_eps) takes it for inputs on that device.
    #[module(skip)]
    cpu: Option<Arc<cpu::CpuReleasedNet>>,
}

/// A valid (unpadded), ungrouped Conv1d as one product: `x` [B, T, C] → [B, T_out, O]. The
/// input is unfolded on the host into rows [C][k] (channel-major, as the weight [O][C][k] is
/// laid out, so the weight is only reshaped to [O, C·k], not copied) and multiplied by burn's
/// matmul. For the released condition's style conv (k = 500, dilation 2, one output frame) and
/// down-sampler (k = 201, stride 2): as burn's convs they took seconds a window in direct loops
/// (`conv3d_f32`, profiled on a full-size line). `None` for a conv this does not cover or an
/// input it cannot read back.
fn unfolded_conv(conv: &Conv1d, x: Tensor<3>) -> Option<Tensor<3>> {
    let [o, c, k] = conv.weight.dims();
    let valid = matches!(conv.padding, PaddingConfig1d::Valid | PaddingConfig1d::Explicit(0, 0));
    let device = x.device();
    if conv.groups != 1 || !valid || device.is_autodiff() || device != Device::flex() {
        return None;
    }
    let (s, d) = (conv.stride.max(1), conv.dilation.max(1));
    let [b, t, cx] = x.dims();
    let span = d * k.checked_sub(1)? + 1;
    if cx != c || t < span {
        return None;
    }
    let t_out = (t - span) / s + 1;
    let host = crate::gemm::host_values(x)?;
    let mut a = vec![0.0f32; b * t_out * c * k];
    let mut xt = vec![0.0f32; c * t];
    for (item, xi) in host.chunks_exact(t * c).enumerate() {
        // [T][C] → [C][T], so that a channel's taps are one run (every d-th value).
        for (f, row) in xi.chunks_exact(c).enumerate() {
            for (ch, &v) in row.iter().enumerate() {
                xt[ch * t + f] = v;
            }
        }
        for u in 0..t_out {
            let row = &mut a[(item * t_out + u) * c * k..(item * t_out + u + 1) * c * k];
            for (ch, taps) in row.chunks_exact_mut(k).enumerate() {
                let src = &xt[ch * t + u * s..];
                if d == 1 {
                    taps.copy_from_slice(&src[..k]);
                } else {
                    taps.iter_mut().enumerate().for_each(|(j, v)| *v = src[j * d]);
                }
            }
        }
    }
    let a = Tensor::<2>::from_data(TensorData::new(a, [b * t_out, c * k]), &device);
    let mut y = a.matmul(conv.weight.val().reshape([o, c * k]).transpose());
    if let Some(bias) = &conv.bias {
        y = y + bias.val().unsqueeze_dim::<2>(0);
    }
    Some(y.reshape([b, t_out, o]))
}

/// The audio condition of a batch of windows (computed once per window), with the attention
/// index tables that depend only on the window length, so that the 12 blocks × 1000 DDPM steps
/// do not rebuild them.
#[derive(Debug, Clone)]
pub struct ReleasedCondition {
    /// z_l, [B, 400, H].
    z_l: Tensor<3>,
    /// Relative-shift gather index, [T, T].
    shift_index: Tensor<2, Int>,
    /// Strict causal mask (true = masked, the diagonal included), [T, T].
    causal_mask: Tensor<2, Bool>,
    /// z_l on the host, [B·T·H], for the CPU path (read back once per condition, not per step).
    host: Option<Arc<Vec<f32>>>,
}

impl ReleasedCondition {
    /// z_l, [B, 400, H] (read-only: the CPU path holds a host copy of it).
    pub fn z_l(&self) -> &Tensor<3> {
        &self.z_l
    }

    fn new(z_l: Tensor<3>, on_host: bool) -> Self {
        let t = z_l.dims()[1];
        let host = on_host
            .then(|| z_l.clone().into_data().convert::<f32>().try_into_vec::<f32>().ok())
            .flatten()
            .map(Arc::new);
        let device = z_l.device();
        // Relative shift: S_ij = Q_{i, T−1−(i−j)} for j ≤ i (j > i is masked anyway).
        let idx: Vec<i64> =
            (0..t).flat_map(|i| (0..t).map(move |j| (t - 1 + j).saturating_sub(i).min(t - 1) as i64)).collect();
        let mask: Vec<bool> = (0..t).flat_map(|i| (0..t).map(move |j| j >= i)).collect();
        Self {
            z_l,
            shift_index: Tensor::from_data(TensorData::new(idx, [t, t]), &device),
            causal_mask: Tensor::from_data(TensorData::new(mask, [t, t]), &device),
            host,
        }
    }
}

impl ReleasedCondition {
    /// The conditions of several windows as one batch, in order: what a batch of windows
    /// made together holds, with each window's rows made alone (so a window's condition does
    /// not depend on the batch it is stepped in). `None` for no condition, or for conditions
    /// of different geometry or with and without a host copy.
    pub fn stack(conditions: &[ReleasedCondition]) -> Option<ReleasedCondition> {
        let first = conditions.first()?;
        let [_, t, h] = first.z_l.dims();
        if conditions.iter().any(|c| c.z_l.dims()[1..] != [t, h] || c.host.is_some() != first.host.is_some()) {
            return None;
        }
        if conditions.len() == 1 {
            return Some(first.clone());
        }
        let host = first
            .host
            .as_ref()
            .map(|_| Arc::new(conditions.iter().flat_map(|c| c.host.iter().flat_map(|v| v.iter().copied())).collect()));
        Some(Self {
            z_l: Tensor::cat(conditions.iter().map(|c| c.z_l.clone()).collect(), 0),
            shift_index: first.shift_index.clone(),
            causal_mask: first.causal_mask.clone(),
            host,
        })
    }
}

fn replicate_pad_time(x: Tensor<3>) -> Tensor<3> {
    // x: [B, C, T] → [B, C, T + 2] with the edge frames repeated.
    let t = x.dims()[2];
    let first = x.clone().narrow(2, 0, 1);
    let last = x.clone().narrow(2, t - 1, 1);
    Tensor::cat(vec![first, x, last], 2)
}

fn modulate(x: Tensor<3>, shift: Tensor<3>, scale: Tensor<3>) -> Tensor<3> {
    x.clone() * scale + x + shift
}

fn split_last<const N: usize>(x: &Tensor<3>) -> [Tensor<3>; N] {
    let w = x.dims()[2] / N;
    std::array::from_fn(|i| x.clone().narrow(2, i * w, w))
}

/// Records named intermediates when tracing.
type Trace<'a> = Option<&'a mut BTreeMap<String, Tensor<3>>>;

fn record(trace: &mut Trace<'_>, name: &str, t: &Tensor<3>) {
    if let Some(m) = trace.as_deref_mut() {
        m.insert(name.to_owned(), t.clone());
    }
}

impl RelativeAttention {
    /// y: [B, T, H] → out_proj(attention(LN(y))).
    fn forward(&self, y: Tensor<3>, cond: &ReleasedCondition) -> Tensor<3> {
        let [b, t, d] = y.dims();
        let h = self.heads;
        let dh = d / h;
        let x = self.norm.forward(y);
        let split = |z: Tensor<3>| z.reshape([b, t, h, dh]).swap_dims(1, 2); // [B, h, T, dh]
        let q = split(self.query.forward(x.clone()));
        let k = split(self.key.forward(x.clone()));
        let v = split(self.value.forward(x));
        let pos =
            self.pos.forward(self.pe.clone().narrow(0, 0, t)).reshape([t, h, dh]).swap_dims(0, 1).unsqueeze_dim::<4>(0); // [1, h, T, dh]
        let u = self.u_bias.clone().reshape([1, h, 1, dh]);
        let vb = self.v_bias.clone().reshape([1, h, 1, dh]);
        let content = (q.clone() + u).matmul(k.swap_dims(2, 3)); // [B, h, T, T]
        let position = (q + vb).matmul(pos.swap_dims(2, 3)); // [B, h, T, P]
        let idx = cond.shift_index.clone().unsqueeze_dims::<4>(&[0, 1]).expand([b, h, t, t]);
        let shifted = position.gather(3, idx);
        let logits = (content + shifted) * (1.0 / (d as f64).sqrt());
        // Masked logits are replaced by −1e9, so row 0 attends uniformly to every frame.
        let mask = cond.causal_mask.clone().unsqueeze_dims::<4>(&[0, 1]).expand([b, h, t, t]);
        let attn = softmax(logits.mask_fill(mask, -1e9), 3).matmul(v);
        self.out.forward(attn.swap_dims(1, 2).reshape([b, t, d]))
    }
}

impl ConvModule {
    fn forward(&self, y: Tensor<3>) -> Tensor<3> {
        let x = self.norm.forward(y).swap_dims(1, 2); // [B, H, T]
        let x = glu(self.pw1.forward(x), 1);
        let x = self.dw.forward(replicate_pad_time(x));
        let c = x.dims()[1];
        let x = x * self.bn_scale.clone().reshape([1, c, 1]) + self.bn_shift.clone().reshape([1, c, 1]);
        let x = x.clone() * sigmoid(x);
        self.pw2.forward(x).swap_dims(1, 2)
    }
}

impl ReleasedBlock {
    fn forward(
        &self,
        x: Tensor<3>,
        c: Tensor<3>,
        cond: &ReleasedCondition,
        trace: &mut Trace<'_>,
        first: bool,
    ) -> Tensor<3> {
        let m = self.ada_linear.forward(self.ada_norm.forward(silu(c)));
        if first {
            record(trace, "block0_adaLN", &m);
        }
        let [shift1, scale1, gate1, shift2, scale2, gate2] = split_last::<6>(&m);
        let y = modulate(self.norm0.forward(x.clone()), shift1, scale1);
        let mhsa = self.attention.forward(y.clone(), cond);
        let y1 = y.clone() + mhsa.clone();
        let y2 = y1.clone() + self.conv.forward(y1);
        let x = x + gate1 * y2.clone();
        let mlp = self.fc2.forward(gelu_approximate(self.fc1.forward(modulate(
            self.norm0.forward(x.clone()),
            shift2,
            scale2,
        ))));
        if first {
            record(trace, "block0_y", &y);
            record(trace, "block0_mhsa_out", &mhsa);
            record(trace, "block0_y2", &y2);
            record(trace, "block0_mlp_out", &mlp);
        }
        x + gate2 * mlp
    }
}

impl ReleasedNet {
    /// Sizes.
    pub fn dims(&self) -> ReleasedDims {
        self.dims
    }

    /// Rows `E[n]` of the DiffWave step table, as torch builds them in f32: [B, 2H].
    pub fn step_table(&self, steps: &[usize], device: &Device) -> Tensor<2> {
        let data = step_rows(&self.step_freqs, steps);
        Tensor::from_data(TensorData::new(data, [steps.len(), 2 * self.step_freqs.len()]), device)
    }

    /// n′ = SiLU(W₂ SiLU(W₁ `E[n]` + b₁) + b₂): [B, 1, H].
    pub fn step_embedding(&self, steps: &[usize], device: &Device) -> Tensor<3> {
        silu(self.step2.forward(silu(self.step1.forward(self.step_table(steps, device))))).unsqueeze_dim::<3>(1)
    }

    /// The audio condition: WavLM layer-12 tokens `z_a` [B, 999, D′] → z_l [B, 400, H].
    pub fn condition(&self, z_a: Tensor<3>) -> Result<ReleasedCondition> {
        self.condition_traced(z_a, &mut None)
    }

    fn condition_traced(&self, z_a: Tensor<3>, trace: &mut Trace<'_>) -> Result<ReleasedCondition> {
        let [_, t, d] = z_a.dims();
        if t != WINDOW_TOKENS || d != self.dims.audio {
            return Err(ModelError::InvalidInput(format!(
                "released windows are [B, {WINDOW_TOKENS}, {}] tokens, got {:?}",
                self.dims.audio,
                z_a.dims()
            )));
        }
        // With the CPU kernels on, the two long convs run as one product each (see
        // `unfolded_conv`); elsewhere, and where that does not apply, as burn's convs.
        let conv = |c: &Conv1d, x: Tensor<3>| {
            let product = if self.cpu.is_some() { unfolded_conv(c, x.clone()) } else { None };
            product.unwrap_or_else(|| c.forward(x.swap_dims(1, 2)).swap_dims(1, 2))
        };
        let z_s = self.style_norm.forward(conv(&self.style_conv, z_a.clone())); // [B, 1, D′]
        record(trace, "z_s", &z_s);
        let down = conv(&self.down_conv, z_a + z_s);
        let z_l = leaky_relu(self.down_norm.forward(down), 0.2);
        record(trace, "z_l", &z_l);
        Ok(ReleasedCondition::new(z_l, self.cpu.is_some()))
    }

    /// ε̂(x_t, z_l, n): `x` [B, 400, D], one step per item → [B, 400, D]. On the CPU device
    /// (not under autodiff) this runs on the CPU kernels; elsewhere on burn's operations
    /// ([`predict_eps_backend`](Self::predict_eps_backend)).
    pub fn predict_eps(&self, x: Tensor<3>, cond: &ReleasedCondition, steps: &[usize]) -> Result<Tensor<3>> {
        self.check_step(&x, cond, steps)?;
        let device = x.device();
        if let Some(cpu) = self.cpu.as_ref().filter(|_| !device.is_autodiff() && device == Device::flex()) {
            let shape = x.dims();
            // A condition made by a network without the CPU path (set off, or another device)
            // has no host copy: burn's path then.
            if cond.host.is_some() {
                let values = x.clone().into_data().convert::<f32>().try_into_vec::<f32>().ok();
                if let Some(eps) = values.and_then(|v| cpu.predict_eps(&v, cond, steps)) {
                    return Ok(Tensor::from_data(TensorData::new(eps, shape), &device));
                }
                log::warn!("the released CPU step could not run; burn's operations take this one");
            }
        }
        self.predict_eps_traced(x, cond, steps, &mut None)
    }

    /// ε̂ on burn's operations on any device: the path training and wgpu take, and the
    /// reference the CPU kernels are tested against.
    pub fn predict_eps_backend(&self, x: Tensor<3>, cond: &ReleasedCondition, steps: &[usize]) -> Result<Tensor<3>> {
        self.predict_eps_traced(x, cond, steps, &mut None)
    }

    /// Whether [`predict_eps`](Self::predict_eps) runs on the CPU kernels for inputs on the CPU device.
    pub fn has_cpu_kernels(&self) -> bool {
        self.cpu.is_some()
    }

    /// How the CPU step holds its weights (f32 without a CPU path).
    pub fn precision(&self) -> WeightPrecision {
        self.cpu.as_ref().map_or(WeightPrecision::F32, |c| c.precision())
    }

    /// Holds the CPU step's weights in `precision`, repacked from the module's f32 weights (so
    /// going back to f32 is exact). The backend path always computes in f32.
    pub fn set_precision(&mut self, precision: WeightPrecision) {
        if self.cpu.is_some() && self.precision() != precision {
            // The old packing goes first: two full-size packings at once are gigabytes.
            self.cpu = None;
            self.cpu = cpu::CpuReleasedNet::new(self).map(|c| Arc::new(c.with_precision(precision)));
        }
    }

    /// Turns the CPU step on (where the weights are on the CPU device, outside autodiff) or
    /// off (burn's operations everywhere; `ModelOptions::cpu_kernels`). Conditions made while
    /// it was off run on burn's path.
    pub fn set_cpu_kernels(&mut self, on: bool) {
        match (on, self.cpu.is_some()) {
            (false, true) => self.cpu = None,
            (true, false) => self.cpu = self.packed_cpu(),
            _ => {}
        }
    }

    /// Packs the CPU step when the weights live on the CPU device outside autodiff.
    fn with_cpu_kernels(mut self) -> Self {
        self.cpu = self.packed_cpu();
        self
    }

    fn packed_cpu(&self) -> Option<Arc<cpu::CpuReleasedNet>> {
        let device = self.encoder.weight.val().device();
        (!device.is_autodiff() && device == Device::flex())
            .then(|| cpu::CpuReleasedNet::new(self).map(Arc::new))
            .flatten()
    }

    fn check_step(&self, x: &Tensor<3>, cond: &ReleasedCondition, steps: &[usize]) -> Result<()> {
        let [b, t, d] = x.dims();
        let [cb, ct, ch] = cond.z_l.dims();
        if b == 0 || d != self.dims.motion || t != ct || b != cb || ch != self.dims.hidden || steps.len() != b {
            return Err(ModelError::InvalidInput(format!(
                "x {:?} does not fit a condition {:?} and {} steps",
                x.dims(),
                cond.z_l.dims(),
                steps.len()
            )));
        }
        Ok(())
    }

    fn predict_eps_traced(
        &self,
        x: Tensor<3>,
        cond: &ReleasedCondition,
        steps: &[usize],
        trace: &mut Trace<'_>,
    ) -> Result<Tensor<3>> {
        self.check_step(&x, cond, steps)?;
        let device = x.device();
        let n_emb = self.step_embedding(steps, &device);
        record(trace, "n_emb", &n_emb);
        let c = cond.z_l.clone() + n_emb;
        record(trace, "c", &c);
        let mut h = self.encoder.forward(replicate_pad_time(x.swap_dims(1, 2))).swap_dims(1, 2);
        record(trace, "motion_encoder_out", &h);
        for (i, blk) in self.blocks.iter().enumerate() {
            h = blk.forward(h, c.clone(), cond, trace, i == 0);
            record(trace, &format!("block{i}_out"), &h);
        }
        let [shift, scale] = split_last::<2>(&self.final_linear.forward(silu(c)));
        record(trace, "final_adaLN", &Tensor::cat(vec![shift.clone(), scale.clone()], 2));
        let m = modulate(self.final_norm.forward(h), shift, scale);
        record(trace, "final_modulated", &m);
        Ok(self.decoder.forward(m.swap_dims(1, 2)).swap_dims(1, 2))
    }

    /// One forward with every intermediate the parity fixtures hold (full frames).
    pub fn forward_traced(
        &self,
        x: Tensor<3>,
        z_a: Tensor<3>,
        steps: &[usize],
    ) -> Result<(Tensor<3>, BTreeMap<String, Tensor<3>>)> {
        let mut map = BTreeMap::new();
        let mut trace: Trace<'_> = Some(&mut map);
        let cond = self.condition_traced(z_a, &mut trace)?;
        let eps = self.predict_eps_traced(x, &cond, steps, &mut trace)?;
        Ok((eps, map))
    }
}

/// The step table's rows on the host, [B · 2H]: sin then cos of n·f for each frequency f (the
/// backend and the CPU path read the same rows).
fn step_rows(freqs: &[f32], steps: &[usize]) -> Vec<f32> {
    let mut data = Vec::with_capacity(steps.len() * 2 * freqs.len());
    for &n in steps {
        let args: Vec<f32> = freqs.iter().map(|f| n as f32 * f).collect();
        data.extend(args.iter().map(|a| a.sin()));
        data.extend(args.iter().map(|a| a.cos()));
    }
    data
}

/// The schedule stored in a checkpoint, as an f64 schedule (from the f32 buffers).
pub fn schedule_from_betas(betas: &[f32]) -> NoiseSchedule {
    let betas: Vec<f64> = betas.iter().map(|&b| f64::from(b)).collect();
    let mut prod = 1.0;
    let alphas_cumprod = betas
        .iter()
        .map(|b| {
            prod *= 1.0 - b;
            prod
        })
        .collect();
    NoiseSchedule { betas, alphas_cumprod }
}

fn ln(dim: usize, eps: f64, device: &Device) -> LayerNorm {
    LayerNormConfig::new(dim).with_epsilon(eps).init(device)
}
