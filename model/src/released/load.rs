//! Loading the released network from the authors' state-dict names (`model.` prefix,
//! spec Appendix A), with every missing, unexpected or mis-shaped tensor named.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::Param;
use burn::nn::conv::Conv1dConfig;
use burn::nn::{LayerNorm, PaddingConfig1d};
use burn::tensor::{Device, Tensor, TensorData};

use super::{ConvModule, RelativeAttention, ReleasedBlock, ReleasedDims, ReleasedNet, ln, schedule_from_betas};
use crate::error::{ModelError, Result};
use crate::schedule::NoiseSchedule;
use crate::wavlm::WavLm;
use crate::weights::{HostTensor, WeightLoader, read_safetensors, read_weights, safetensors_header};

/// Key under which an exported checkpoint stores torch's step-table frequencies.
pub const FREQS_KEY: &str = "model.diffusion_embedding.freqs";

/// Where the authors' Lightning module keeps the frozen WavLM (unilm names follow).
pub const WAVLM_PREFIX: &str = "model.wavLMEncoder.model.";

/// A key only the released ε-network has (Conformer attention's u bias).
const MARKER_KEY: &str = "model.blocks.0.attn.0.module.attention.u_bias";

/// A loaded released checkpoint: the ε-network, the schedule stored with it and, when the
/// checkpoint carries it, the frozen WavLM.
#[derive(Debug)]
pub struct ReleasedCheckpoint {
    /// The network.
    pub net: ReleasedNet,
    /// β and ᾱ from the checkpoint's own buffers.
    pub schedule: NoiseSchedule,
    /// The WavLM saved inside the checkpoint (`model.wavLMEncoder.model.*`), if any.
    pub wavlm: Option<WavLm>,
}

/// Whether a weight file holds the authors' released network (rather than one of ours). Reads
/// only what it must: a torch file (by its bytes) is always the authors'; a safetensors file is
/// if it has their attention keys.
pub fn is_released(path: &Path) -> bool {
    match safetensors_header(path) {
        Some(header) => header.contains(&format!("\"{MARKER_KEY}\"")),
        None => {
            pytorch_reader::PytorchReader::with_top_level_key(path, "state_dict").is_ok()
                || pytorch_reader::PytorchReader::new(path).is_ok()
        }
    }
}

fn shape_of(t: &BTreeMap<String, HostTensor>, key: &str) -> Result<Vec<usize>> {
    t.get(key).map(|h| h.shape.clone()).ok_or_else(|| ModelError::WeightMismatch {
        source_name: "checkpoint".into(),
        problems: vec![format!("missing tensor `{key}`")],
    })
}

/// Reads the sizes off the tensors.
pub fn infer_dims(t: &BTreeMap<String, HostTensor>) -> Result<ReleasedDims> {
    let style = shape_of(t, "model.style_encoder.1.weight")?;
    let down = shape_of(t, "model.down_sampler.1.weight")?;
    let dec = shape_of(t, "model.motion_decoder.net.1.weight")?;
    let u = shape_of(t, "model.blocks.0.attn.0.module.attention.u_bias")?;
    let blocks = (0..).take_while(|i| t.contains_key(&format!("model.blocks.{i}.mlp.fc1.weight"))).count();
    match (style.as_slice(), down.as_slice(), dec.as_slice(), u.as_slice()) {
        ([a, _, 500], [h, a2, 201], [d, h2, 1], [heads, dh]) if a == a2 && h == h2 && heads * dh == *h => {
            Ok(ReleasedDims { audio: *a, hidden: *h, motion: *d, heads: *heads, blocks })
        }
        _ => Err(ModelError::WeightMismatch {
            source_name: "checkpoint".into(),
            problems: vec![format!(
                "inconsistent released shapes: style {style:?}, down-sampler {down:?}, decoder {dec:?}, u_bias {u:?}"
            )],
        }),
    }
}

fn norm(w: &mut WeightLoader, prefix: &str, dim: usize, eps: f64) -> LayerNorm {
    w.layer_norm(prefix, dim, eps)
}

impl ReleasedCheckpoint {
    /// Loads an exported safetensors state dict (see docs/released-checkpoints.md for the export script).
    /// `freqs` overrides the step-table frequencies when the file lacks [`FREQS_KEY`].
    pub fn from_safetensors(path: &Path, freqs: Option<Vec<f32>>, device: &Device) -> Result<Self> {
        let (tensors, _) = read_safetensors(path)?;
        Self::from_tensors(path.display().to_string(), tensors, freqs, device)
    }

    /// Opens the authors' checkpoint as they publish it (a Lightning `.ckpt`, read without
    /// PyTorch) or as the export script writes it (safetensors). Torch's step-table
    /// frequencies are taken from the file when present.
    pub fn open(path: &Path, device: &Device) -> Result<Self> {
        let tensors = read_weights(path)?;
        Self::from_tensors(path.display().to_string(), tensors, None, device)
    }

    /// Builds from named tensors (authors' names). Tensors under [`WAVLM_PREFIX`] become the
    /// WavLM; every other missing, unexpected or mis-shaped tensor is named in the error.
    pub fn from_tensors(
        source: String,
        tensors: BTreeMap<String, HostTensor>,
        freqs: Option<Vec<f32>>,
        device: &Device,
    ) -> Result<Self> {
        let (wavlm_tensors, mut tensors): (BTreeMap<_, _>, BTreeMap<_, _>) =
            tensors.into_iter().partition(|(k, _)| k.starts_with(WAVLM_PREFIX));
        let wavlm = if wavlm_tensors.is_empty() {
            None
        } else {
            let unilm = wavlm_tensors.into_iter().map(|(k, v)| (k[WAVLM_PREFIX.len()..].to_owned(), v)).collect();
            Some(WavLm::from_unilm(&format!("{source} ({WAVLM_PREFIX}*)"), unilm, device)?)
        };
        let dims = infer_dims(&tensors)?;
        let (h, d) = (dims.hidden, dims.motion);
        let step_freqs = match (tensors.remove(FREQS_KEY), freqs) {
            (Some(t), _) if t.data.len() == h => t.data,
            (_, Some(f)) if f.len() == h => f,
            _ => {
                log::warn!(
                    "{source}: no torch step-table frequencies; using powf, which differs from torch by an ulp in a few of {h} entries"
                );
                (0..h).map(|i| 10f32.powf(i as f32 * 4.0 / h as f32)).collect()
            }
        };
        let betas = tensors.get("betas").map(|t| t.data.clone());
        let mut w = WeightLoader::new(source, tensors, device);
        // Buffers we do not need: the other schedule arrays, the shared decoder copy, BN's
        // counter.
        for k in [
            "alphas_cumprod",
            "alphas_cumprod_prev",
            "sqrt_alphas_cumprod",
            "sqrt_one_minus_alphas_cumprod",
            "log_one_minus_alphas_cumprod",
            "sqrt_recip_alphas_cumprod",
            "sqrt_recipm1_alphas_cumprod",
            "posterior_variance",
            "posterior_log_variance_clipped",
            "posterior_mean_coef1",
            "posterior_mean_coef2",
            "num_batches_tracked",
        ] {
            w.ignore(k);
        }
        let betas = match betas {
            Some(b) if b.len() >= 2 => {
                let _ = w.take_raw("betas", &[b.len()]);
                b
            }
            _ => {
                w.problem("missing tensor `betas` (the schedule)".into());
                vec![0.0; 2]
            }
        };
        let net = ReleasedNet::load(dims, step_freqs, &mut w, device);
        // The decoder appears twice; the copy must agree (it is one module in the code).
        if w.contains("model.final_layer.output.net.1.weight") {
            let _ = w.take_raw("model.final_layer.output.net.1.weight", &[d, h, 1]);
            let _ = w.take_raw("model.final_layer.output.net.1.bias", &[d]);
        }
        w.finish()?;
        // Packed only once every weight is known to be there.
        Ok(Self { net: net.with_cpu_kernels(), schedule: schedule_from_betas(&betas), wavlm })
    }
}

impl ReleasedNet {
    fn load(dims: ReleasedDims, step_freqs: Vec<f32>, w: &mut WeightLoader, device: &Device) -> Self {
        let ReleasedDims { audio: a, hidden: h, motion: d, heads, blocks } = dims;
        let dh = h / heads;
        let conv = |w: &mut WeightLoader,
                    p: &str,
                    cin: usize,
                    cout: usize,
                    k: usize,
                    stride: usize,
                    dil: usize,
                    groups: usize,
                    bias: bool| {
            let mut c = Conv1dConfig::new(cin, cout, k)
                .with_stride(stride)
                .with_dilation(dil)
                .with_groups(groups)
                .with_bias(bias)
                .with_padding(PaddingConfig1d::Valid)
                .init(device);
            c.weight = Param::from_tensor(w.tensor(&format!("{p}.weight"), [cout, cin / groups, k]));
            if bias {
                c.bias = Some(Param::from_tensor(w.tensor(&format!("{p}.bias"), [cout])));
            }
            c
        };
        let style_conv = conv(w, "model.style_encoder.1", a, a, 500, 1, 2, 1, true);
        let style_norm = norm(w, "model.style_encoder.3", a, super::NORM_EPS);
        let down_conv = conv(w, "model.down_sampler.1", a, h, 201, 2, 1, 1, true);
        let down_norm = norm(w, "model.down_sampler.3", h, super::NORM_EPS);
        let step1 = w.linear("model.diffusion_embedding.projection1", 2 * h, h, true);
        let step2 = w.linear("model.diffusion_embedding.projection2", h, h, true);
        let encoder = conv(w, "model.motion_encoder.net.0.sequential.1", d, h, 3, 1, 1, 1, true);
        let blocks = (0..blocks)
            .map(|i| {
                let p = format!("model.blocks.{i}");
                let m = format!("{p}.attn.0.module");
                let s = format!("{p}.attn.1.module.sequential");
                let pe = w
                    .tensor::<3>(&format!("{m}.positional_encoding.pe"), [1, super::WINDOW_FRAMES, h])
                    .reshape([super::WINDOW_FRAMES, h]);
                let attention = RelativeAttention {
                    norm: norm(w, &format!("{m}.layer_norm"), h, super::NORM_EPS),
                    query: w.linear(&format!("{m}.attention.query_proj.linear"), h, h, true),
                    key: w.linear(&format!("{m}.attention.key_proj.linear"), h, h, true),
                    value: w.linear(&format!("{m}.attention.value_proj.linear"), h, h, true),
                    out: w.linear(&format!("{m}.attention.out_proj.linear"), h, h, true),
                    pos: w.linear(&format!("{m}.attention.pos_proj.linear"), h, h, false),
                    u_bias: w.tensor(&format!("{m}.attention.u_bias"), [heads, dh]),
                    v_bias: w.tensor(&format!("{m}.attention.v_bias"), [heads, dh]),
                    pe,
                    heads,
                };
                let gamma = w.take_raw(&format!("{s}.5.weight"), &[h]);
                let beta = w.take_raw(&format!("{s}.5.bias"), &[h]);
                let mean = w.take_raw(&format!("{s}.5.running_mean"), &[h]);
                let var = w.take_raw(&format!("{s}.5.running_var"), &[h]);
                let scale: Vec<f32> = gamma.iter().zip(&var).map(|(g, v)| g / (v + 1e-5).sqrt()).collect();
                let shift: Vec<f32> = beta.iter().zip(&mean).zip(&scale).map(|((b, m), s)| b - m * s).collect();
                let vec1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [h]), device);
                let conv_module = ConvModule {
                    norm: norm(w, &format!("{s}.0"), h, super::NORM_EPS),
                    pw1: conv(w, &format!("{s}.2.conv"), h, 2 * h, 1, 1, 1, 1, true),
                    dw: conv(w, &format!("{s}.4.conv"), h, h, 3, 1, 1, h, false),
                    bn_scale: vec1(scale),
                    bn_shift: vec1(shift),
                    pw2: conv(w, &format!("{s}.7.conv"), h, h, 1, 1, 1, 1, true),
                };
                ReleasedBlock {
                    ada_norm: norm(w, &format!("{p}.adaLN_modulation.1"), h, super::NORM_EPS),
                    ada_linear: w.linear(&format!("{p}.adaLN_modulation.2"), h, 6 * h, true),
                    norm0: plain_norm(h, device),
                    attention,
                    conv: conv_module,
                    fc1: w.linear(&format!("{p}.mlp.fc1"), h, 4 * h, true),
                    fc2: w.linear(&format!("{p}.mlp.fc2"), 4 * h, h, true),
                }
            })
            .collect();
        let final_linear = w.linear("model.final_layer.adaLN_modulation.1", h, 2 * h, true);
        let decoder = conv(w, "model.motion_decoder.net.1", h, d, 1, 1, 1, 1, true);
        Self {
            style_conv,
            style_norm,
            down_conv,
            down_norm,
            step_freqs,
            step1,
            step2,
            encoder,
            blocks,
            final_norm: plain_norm(h, device),
            final_linear,
            decoder,
            dims,
            cpu: None,
        }
    }
}

/// LayerNorm (eps 1e-6) without affine: unit scale, no bias.
fn plain_norm(h: usize, device: &Device) -> LayerNorm {
    let mut n = ln(h, super::PLAIN_EPS, device);
    n.beta = None;
    n
}
