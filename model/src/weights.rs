//! Reading named f32 tensors from safetensors files into burn modules, with every missing,
//! unexpected or mis-shaped tensor collected into one [`ModelError::WeightMismatch`].

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use burn::module::Param;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::tensor::{Device, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};

use crate::error::{ModelError, Result};

/// One named tensor held on the CPU.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// A safetensors file's tensors by name and its header's metadata.
pub type SafetensorsContents = (BTreeMap<String, HostTensor>, BTreeMap<String, String>);

/// Reads every tensor of a safetensors file as f32 (F16, BF16 and F64 are converted).
pub fn read_safetensors(path: &Path) -> Result<SafetensorsContents> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
    parse_safetensors(&bytes).map_err(|reason| ModelError::BadFile { path: path.to_owned(), reason })
}

/// Parses safetensors bytes into tensors and the header's metadata.
pub fn parse_safetensors(bytes: &[u8]) -> Result<SafetensorsContents, String> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            Dtype::F32 => raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
            Dtype::F64 => {
                raw.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32).collect()
            }
            Dtype::F16 => raw.chunks_exact(2).map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]]))).collect(),
            Dtype::BF16 => {
                raw.chunks_exact(2).map(|b| f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16)).collect()
            }
            Dtype::I64 => {
                raw.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32).collect()
            }
            other => return Err(format!("tensor {name} has unsupported dtype {other:?}")),
        };
        out.insert(name, HostTensor { shape: view.shape().to_vec(), data });
    }
    Ok((out, metadata))
}

/// The safetensors `bytes` with every f16, bf16 and f64 tensor as f32 (the same bytes when
/// there is none): burn's store keeps a tensor's own dtype and the networks compute in f32, so
/// a checkpoint saved in half precision (half the bytes to ship) is widened before it is
/// loaded. f16 and bf16 widen exactly.
pub fn widen_to_f32(bytes: Vec<u8>) -> Result<Vec<u8>, String> {
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| e.to_string())?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| e.to_string())?;
    let narrow = |d: Dtype| matches!(d, Dtype::F16 | Dtype::BF16 | Dtype::F64);
    if !st.tensors().iter().any(|(_, v)| narrow(v.dtype())) {
        return Ok(bytes);
    }
    let (widened, _) = parse_safetensors(&bytes)?;
    let mut views = Vec::new();
    for (name, view) in st.tensors() {
        let data: std::borrow::Cow<'_, [u8]> = match widened.get(&name) {
            Some(t) if narrow(view.dtype()) => t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            _ => view.data().into(),
        };
        let dtype = if narrow(view.dtype()) { Dtype::F32 } else { view.dtype() };
        views.push((name, dtype, view.shape().to_vec(), data));
    }
    let tensors = views
        .iter()
        .map(|(name, dtype, shape, data)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), data).map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    safetensors::serialize(tensors, meta.metadata().clone()).map_err(|e| e.to_string())
}

/// How many bytes of f32 tensor data a torch file may declare per byte of file.
///
/// `torch.save` stores storages uncompressed, so a real checkpoint declares about its own size
/// (twice it for f16 / bf16 weights, read as f32). Only a deflated archive can declare more, and
/// trained weights do not deflate to a quarter: beyond that the file is a decompression bomb,
/// or views overlapping one storage many times over.
pub const TORCH_DECLARED_PER_FILE_BYTE: u64 = 4;

/// Allowance on top of [`TORCH_DECLARED_PER_FILE_BYTE`] for small files (1 MiB).
pub const TORCH_DECLARED_SLACK: u64 = 1 << 20;

/// Reads every tensor of a PyTorch file (`torch.save` zip, legacy or TAR; a Lightning `.ckpt`
/// is one) as f32, without PyTorch. A Lightning checkpoint's weights sit under `state_dict`;
/// a plain state dict is read as it is.
pub fn read_torch(path: &Path) -> Result<BTreeMap<String, HostTensor>> {
    let bad = |reason: String| ModelError::BadFile { path: path.to_owned(), reason };
    let reader = match pytorch_reader::PytorchReader::with_top_level_key(path, "state_dict") {
        Ok(r) => r,
        Err(_) => pytorch_reader::PytorchReader::new(path).map_err(|e| bad(e.to_string()))?,
    };
    // Every shape is known before any storage is read: refuse a file that declares more
    // than it can hold before allocating for it (see [`TORCH_DECLARED_PER_FILE_BYTE`]).
    let file_len = std::fs::metadata(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?.len();
    let tensors = reader.into_tensors();
    let declared =
        tensors.values().fold(0u128, |sum, t| sum + t.shape().iter().fold(4u128, |n, &d| n.saturating_mul(d as u128)));
    let limit = u128::from(file_len) * u128::from(TORCH_DECLARED_PER_FILE_BYTE) + u128::from(TORCH_DECLARED_SLACK);
    if declared > limit {
        let clamp = |v: u128| u64::try_from(v).unwrap_or(u64::MAX);
        return Err(ModelError::WeightsTooLarge {
            path: path.to_owned(),
            declared: clamp(declared),
            limit: clamp(limit),
        });
    }
    let mut out = BTreeMap::new();
    for (name, tensor) in tensors {
        use pytorch_reader::DType as T;
        let raw = tensor.read().map_err(|e| bad(format!("{name}: {e}")))?;
        // `read` gives native-endian bytes.
        let data: Vec<f32> = match tensor.dtype() {
            T::F32 => raw.chunks_exact(4).map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]])).collect(),
            T::F64 => raw.chunks_exact(8).map(|b| f64::from_ne_bytes(b.try_into().unwrap_or([0; 8])) as f32).collect(),
            T::F16 => raw.chunks_exact(2).map(|b| f16_to_f32(u16::from_ne_bytes([b[0], b[1]]))).collect(),
            T::BF16 => {
                raw.chunks_exact(2).map(|b| f32::from_bits(u32::from(u16::from_ne_bytes([b[0], b[1]])) << 16)).collect()
            }
            T::I64 => raw.chunks_exact(8).map(|b| i64::from_ne_bytes(b.try_into().unwrap_or([0; 8])) as f32).collect(),
            T::I32 => raw.chunks_exact(4).map(|b| i32::from_ne_bytes([b[0], b[1], b[2], b[3]]) as f32).collect(),
            other => return Err(bad(format!("tensor {name} has unsupported dtype {other:?}"))),
        };
        out.insert(name, HostTensor { shape: tensor.shape().to_vec(), data });
    }
    Ok(out)
}

/// The JSON header of a safetensors file, `None` when the file is not one (it opens with a
/// little-endian u64 header length and the header's `{`). Reads only the header.
pub fn safetensors_header(path: &Path) -> Option<String> {
    use std::io::Read;
    let mut file = std::fs::File::open(path).ok()?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).ok()?;
    let n = u64::from_le_bytes(len);
    if n >= 100_000_000 {
        return None;
    }
    let mut header = Vec::new();
    file.take(n).read_to_end(&mut header).ok()?;
    (header.first() == Some(&b'{')).then(|| String::from_utf8_lossy(&header).into_owned())
}

/// Reads the tensors of a weight file of either kind: safetensors, or anything
/// [`read_torch`] reads (`.ckpt`, `.pt`, `.pth`, `.bin`). The kind is told from the bytes.
pub fn read_weights(path: &Path) -> Result<BTreeMap<String, HostTensor>> {
    if !path.exists() {
        return Err(ModelError::Io {
            path: path.to_owned(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
    }
    if safetensors_header(path).is_some() { read_safetensors(path).map(|(t, _)| t) } else { read_torch(path) }
}

/// Reads one tensor of a safetensors file as f64 (for double-precision fixtures).
pub fn read_f64(bytes: &[u8], name: &str) -> Result<(Vec<usize>, Vec<f64>), String> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let view = st.tensor(name).map_err(|e| format!("{name}: {e}"))?;
    let raw = view.data();
    let data = match view.dtype() {
        Dtype::F64 => raw.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))).collect(),
        Dtype::F32 => raw.chunks_exact(4).map(|b| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))).collect(),
        Dtype::I64 => raw.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f64).collect(),
        other => return Err(format!("{name}: unsupported dtype {other:?}")),
    };
    Ok((view.shape().to_vec(), data))
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = (h >> 10) & 0x1f;
    let frac = u32::from(h & 0x3ff);
    let bits = match exp {
        0 if frac == 0 => sign,
        0 => {
            // Subnormal: normalise the fraction.
            let mut e = 127 - 15 + 1;
            let mut f = frac;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            sign | ((e as u32) << 23) | ((f & 0x3ff) << 13)
        }
        0x1f => sign | 0x7f80_0000 | (frac << 13),
        _ => sign | ((u32::from(exp) + 127 - 15) << 23) | (frac << 13),
    };
    f32::from_bits(bits)
}

/// Hands out tensors by name and remembers what went wrong, so one load reports every problem.
#[derive(Debug)]
pub struct WeightLoader {
    source: String,
    tensors: BTreeMap<String, HostTensor>,
    used: BTreeSet<String>,
    ignored: Vec<String>,
    problems: Vec<String>,
    device: Device,
}

impl WeightLoader {
    /// Loader over an in-memory tensor map.
    pub fn new(source: impl Into<String>, tensors: BTreeMap<String, HostTensor>, device: &Device) -> Self {
        Self {
            source: source.into(),
            tensors,
            used: BTreeSet::new(),
            ignored: Vec::new(),
            problems: Vec::new(),
            device: device.clone(),
        }
    }

    /// Loader over a safetensors file.
    pub fn open(path: &Path, device: &Device) -> Result<Self> {
        let (tensors, _) = read_safetensors(path)?;
        Ok(Self::new(path.display().to_string(), tensors, device))
    }

    /// The device tensors are created on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Strips `prefix` from every key that has it (e.g. `wavlm.` from a task-head checkpoint).
    pub fn strip_prefix(&mut self, prefix: &str) {
        let tensors = std::mem::take(&mut self.tensors);
        self.tensors =
            tensors.into_iter().map(|(k, v)| (k.strip_prefix(prefix).map(str::to_owned).unwrap_or(k), v)).collect();
    }

    /// Keys that may be present but are not used (e.g. training-only tensors).
    pub fn ignore(&mut self, name_suffix: &str) {
        self.ignored.push(name_suffix.to_owned());
    }

    /// Whether a tensor of that name exists.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Takes the raw values of `name`, checking its shape. Records a problem and returns zeros
    /// if it is missing or mis-shaped.
    pub fn take_raw(&mut self, name: &str, shape: &[usize]) -> Vec<f32> {
        let n = shape.iter().product();
        match self.tensors.get(name) {
            None => {
                self.problems.push(format!("missing tensor `{name}` (expected shape {shape:?})"));
                vec![0.0; n]
            }
            Some(t) if t.shape != shape => {
                self.problems.push(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape));
                self.used.insert(name.to_owned());
                vec![0.0; n]
            }
            Some(t) => {
                self.used.insert(name.to_owned());
                // NaN or inf in a weight poisons every frame the network makes.
                if let Some((i, v)) = t.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                    self.problems.push(format!("tensor `{name}` holds a non-finite value ({v} at flat index {i})"));
                }
                t.data.clone()
            }
        }
    }

    /// Takes `name` as a tensor of the given shape.
    pub fn tensor<const D: usize>(&mut self, name: &str, shape: [usize; D]) -> Tensor<D> {
        let data = self.take_raw(name, &shape);
        Tensor::from_data(TensorData::new(data, shape), &self.device)
    }

    /// A PyTorch `nn.Linear` (`weight` [out, in], optional `bias`).
    pub fn linear(&mut self, prefix: &str, d_in: usize, d_out: usize, bias: bool) -> Linear {
        let mut layer = LinearConfig::new(d_in, d_out).with_bias(bias).init(&self.device);
        let w = self.tensor(&format!("{prefix}.weight"), [d_out, d_in]);
        layer.weight = Param::from_tensor(w.transpose());
        if bias {
            layer.bias = Some(Param::from_tensor(self.tensor(&format!("{prefix}.bias"), [d_out])));
        }
        layer
    }

    /// A PyTorch `nn.LayerNorm` (`weight`, `bias`).
    pub fn layer_norm(&mut self, prefix: &str, dim: usize, eps: f64) -> LayerNorm {
        let mut ln = LayerNormConfig::new(dim).with_epsilon(eps).init(&self.device);
        ln.gamma = Param::from_tensor(self.tensor(&format!("{prefix}.weight"), [dim]));
        ln.beta = Some(Param::from_tensor(self.tensor(&format!("{prefix}.bias"), [dim])));
        ln
    }

    /// A PyTorch `nn.Conv1d` with weight [out, in/groups, k].
    #[allow(clippy::too_many_arguments)]
    pub fn conv1d(
        &mut self,
        prefix: &str,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        groups: usize,
        padding: usize,
        bias: bool,
    ) -> Conv1d {
        let mut conv = Conv1dConfig::new(c_in, c_out, kernel)
            .with_stride(stride)
            .with_groups(groups)
            .with_bias(bias)
            .with_padding(PaddingConfig1d::Explicit(padding, padding))
            .init(&self.device);
        conv.weight = Param::from_tensor(self.tensor(&format!("{prefix}.weight"), [c_out, c_in / groups, kernel]));
        if bias {
            conv.bias = Some(Param::from_tensor(self.tensor(&format!("{prefix}.bias"), [c_out])));
        }
        conv
    }

    /// Records a problem found by the caller (e.g. two spellings both absent).
    pub fn problem(&mut self, msg: String) {
        self.problems.push(msg);
    }

    /// Ends the load: errors with every missing, mis-shaped and unexpected tensor.
    pub fn finish(mut self) -> Result<()> {
        for name in self.tensors.keys() {
            if !self.used.contains(name) && !self.ignored.iter().any(|s| name.ends_with(s.as_str())) {
                self.problems.push(format!("unexpected tensor `{name}` {:?}", self.tensors[name].shape));
            }
        }
        if self.problems.is_empty() {
            Ok(())
        } else {
            Err(ModelError::WeightMismatch { source_name: self.source, problems: self.problems })
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn f16_decodes() {
        assert_eq!(super::f16_to_f32(0x3c00), 1.0);
        assert_eq!(super::f16_to_f32(0xc000), -2.0);
        assert_eq!(super::f16_to_f32(0x0001), 2f32.powi(-24));
    }

    #[test]
    fn a_non_finite_weight_is_named_when_the_load_ends() {
        use super::{HostTensor, WeightLoader};
        let tensors = [
            ("a".to_owned(), HostTensor { shape: vec![3], data: vec![1.0, f32::NAN, 2.0] }),
            ("b".to_owned(), HostTensor { shape: vec![1], data: vec![f32::INFINITY] }),
        ]
        .into_iter()
        .collect();
        let mut w = WeightLoader::new("test", tensors, &burn::tensor::Device::flex());
        let _ = w.take_raw("a", &[3]);
        let _ = w.take_raw("b", &[1]);
        match w.finish() {
            Err(crate::ModelError::WeightMismatch { problems, .. }) => {
                assert_eq!(
                    problems,
                    [
                        "tensor `a` holds a non-finite value (NaN at flat index 1)",
                        "tensor `b` holds a non-finite value (inf at flat index 0)"
                    ]
                );
            }
            other => panic!("{other:?}"),
        }
    }
}
