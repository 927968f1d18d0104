//! Local extractors: waveform → audio tokens at 50 Hz (WavLM hidden state or log-mel).

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};

use crate::audio::Waveform;
use crate::error::{ModelError, Result};
use crate::mel::{LogMel, LogMelConfig};
use crate::net::LocalExtractorConfig;
use crate::wavlm::WavLm;

/// A ready local extractor.
#[derive(Debug)]
pub enum LocalExtractor {
    /// Frozen WavLM, hidden state `layer`.
    Wavlm {
        /// The encoder.
        model: Box<WavLm>,
        /// HF `hidden_states` index.
        layer: usize,
        /// Whole-clip normalisation of the waveform first.
        normalize_waveform: bool,
    },
    /// Log-mel bands.
    LogMel(LogMel),
}

impl LocalExtractor {
    /// Turns WavLM's CPU kernels on or off (`ModelOptions::cpu_kernels`); log-mel has none.
    pub fn set_cpu_kernels(&mut self, on: bool) {
        if let Self::Wavlm { model, .. } = self {
            model.set_cpu_kernels(on);
        }
    }

    /// Builds the extractor a config names; WavLM weights come from the HF folder `wavlm_dir`.
    pub fn from_config(config: &LocalExtractorConfig, wavlm_dir: Option<&Path>, device: &Device) -> Result<Self> {
        match config {
            LocalExtractorConfig::LogMel(m) => Ok(Self::LogMel(LogMel::new(m.clone()))),
            LocalExtractorConfig::Wavlm { wavlm, layer, normalize_waveform } => {
                let dir = wavlm_dir.ok_or_else(|| {
                    ModelError::InvalidConfig(
                        "this model uses WavLM: pass the folder holding its config.json and model.safetensors".into(),
                    )
                })?;
                let model = WavLm::from_hf_dir(dir, device)?;
                if model.config().hidden_size != wavlm.hidden_size || model.config().num_hidden_layers < *layer {
                    return Err(ModelError::InvalidConfig(format!(
                        "WavLM in {} has width {} and {} layers; the model needs width {} and layer {layer}",
                        dir.display(),
                        model.config().hidden_size,
                        model.config().num_hidden_layers,
                        wavlm.hidden_size
                    )));
                }
                Ok(Self::Wavlm { model: Box::new(model), layer: *layer, normalize_waveform: *normalize_waveform })
            }
        }
    }

    /// A log-mel extractor.
    pub fn log_mel(config: LogMelConfig) -> Self {
        Self::LogMel(LogMel::new(config))
    }

    /// Tokens of one clip: [1, T', D_tok], T' = ⌊(L − 400)/320⌋ + 1.
    pub fn tokens(&self, wave: &Waveform, device: &Device) -> Result<Tensor<3>> {
        let samples = wave.samples();
        let t = LogMel::num_tokens(samples.len());
        if t == 0 {
            return Err(ModelError::AudioTooShort { got_seconds: wave.seconds(), min_seconds: 0.025 });
        }
        match self {
            Self::LogMel(mel) => {
                let n = mel.config().token_dim();
                Ok(Tensor::from_data(TensorData::new(mel.compute(samples), [1, t, n]), device))
            }
            Self::Wavlm { model, layer, normalize_waveform } => {
                let mut data = samples.to_vec();
                if *normalize_waveform {
                    normalize(&mut data);
                }
                let len = data.len();
                let wave = Tensor::<2>::from_data(TensorData::new(data, [1, len]), device);
                model.hidden_state(wave, *layer)
            }
        }
    }
}

/// Zero mean, unit variance over the clip (eps 1e-5), as WavLM-Large's `normalize = True`.
fn normalize(x: &mut [f32]) {
    let n = x.len().max(1) as f64;
    let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = x.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n;
    let inv = 1.0 / (var + 1e-5).sqrt();
    x.iter_mut().for_each(|v| *v = ((f64::from(*v) - mean) * inv) as f32);
}
