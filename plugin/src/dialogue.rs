//! Dialogue audio as a Bevy asset: a WAV loads (through the `AssetServer`, on its task pool)
//! into a [`DialogueClip`] that holds the original samples for playback and the 16 kHz mono
//! model input, decoded and resampled once per asset.

use std::sync::{Arc, OnceLock};

use bevy::asset::io::Reader;
use bevy::asset::{AssetLoader, LoadContext};
use bevy::prelude::*;
use kira::Frame;
use persona_gestor_model::audio::{AudioLimits, Pcm, Waveform, decode_wav_pcm_limited};

use crate::error::GestureError;

/// One line of dialogue audio: what the player hears and what the model hears.
#[derive(Asset, TypePath, Debug, Clone)]
pub struct DialogueClip {
    /// The samples as recorded, interleaved, at their own rate and channel count.
    pub pcm: Arc<Pcm>,
    /// The model's input: mono at 16 kHz.
    pub model_input: Arc<Waveform>,
    /// The samples as the audio engine's frames, made once (off the frame) and shared.
    playable: Arc<OnceLock<Arc<[kira::Frame]>>>,
}

impl DialogueClip {
    /// A clip from interleaved samples (a procedural or synthesised voice). Decoding-free, but
    /// the resampling to 16 kHz runs here: call it off the frame for long audio (or send
    /// [`DialogueLine::Samples`], which converts inside the generation task).
    /// Audio over the default cap ([`AudioLimits`]: 10 min) is refused.
    pub fn from_pcm(pcm: Pcm) -> Result<Self, GestureError> {
        Self::from_pcm_limited(pcm, &AudioLimits::default())
    }

    /// [`from_pcm`](Self::from_pcm) within `limits`.
    pub fn from_pcm_limited(pcm: Pcm, limits: &AudioLimits) -> Result<Self, GestureError> {
        limits.check_format(pcm.channels, pcm.sample_rate)?;
        limits.check_length(pcm.interleaved.len() / pcm.channels.max(1), pcm.sample_rate)?;
        let model_input = pcm.to_waveform()?;
        Ok(Self { pcm: Arc::new(pcm), model_input: Arc::new(model_input), playable: Arc::default() })
    }

    /// Decodes WAV bytes (any rate, channel count and format hound reads).
    pub fn from_wav_bytes(bytes: &[u8]) -> Result<Self, GestureError> {
        Self::from_wav_bytes_limited(bytes, &AudioLimits::default())
    }

    /// [`from_wav_bytes`](Self::from_wav_bytes) within `limits`.
    pub fn from_wav_bytes_limited(bytes: &[u8], limits: &AudioLimits) -> Result<Self, GestureError> {
        Self::from_pcm_limited(decode_wav_pcm_limited(std::io::Cursor::new(bytes), limits)?, limits)
    }

    /// Seconds of audio.
    pub fn seconds(&self) -> f64 {
        self.pcm.seconds()
    }

    /// The samples as kira frames (converted on first use; the workers do it before a line
    /// starts, so starting its sound on the frame costs nothing).
    pub fn playable(&self) -> Arc<[kira::Frame]> {
        self.playable.get_or_init(|| kira_frames(&self.pcm)).clone()
    }
}

/// kira frames from interleaved samples: mono as it is, stereo as it is, more channels mixed
/// down to stereo (even channels left, odd right).
pub(crate) fn kira_frames(pcm: &Pcm) -> Arc<[Frame]> {
    let c = pcm.channels.max(1);
    pcm.interleaved
        .chunks_exact(c)
        .map(|f| match c {
            1 => Frame::from_mono(f[0]),
            2 => Frame { left: f[0], right: f[1] },
            _ => {
                let (l, r) = f
                    .iter()
                    .enumerate()
                    .fold((0.0, 0.0), |(l, r), (i, &v)| if i % 2 == 0 { (l + v, r) } else { (l, r + v) });
                Frame { left: l / c.div_ceil(2) as f32, right: r / (c / 2) as f32 }
            }
        })
        .collect()
}

/// Per-asset settings of [`DialogueClipLoader`] (in a `.wav.meta` file, or
/// `AssetServer::load_builder().with_settings(..)`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DialogueClipSettings {
    /// Longest accepted line, seconds (default 600). Longer files fail to load with
    /// `GestureError::Audio` naming the cap; the file is not read past it.
    pub max_seconds: f64,
}

impl Default for DialogueClipSettings {
    fn default() -> Self {
        Self { max_seconds: AudioLimits::default().max_seconds }
    }
}

/// Loads `.wav` files as [`DialogueClip`]s.
#[derive(Debug, Default, TypePath)]
pub struct DialogueClipLoader;

impl AssetLoader for DialogueClipLoader {
    type Asset = DialogueClip;
    type Settings = DialogueClipSettings;
    type Error = GestureError;

    async fn load(
        &self,
        reader: &mut dyn Reader,
        settings: &DialogueClipSettings,
        _load_context: &mut LoadContext<'_>,
    ) -> Result<DialogueClip, GestureError> {
        let mut bytes = Vec::new();
        reader.read_to_end(&mut bytes).await.map_err(|e| GestureError::Audio(e.to_string()))?;
        DialogueClip::from_wav_bytes_limited(
            &bytes,
            &AudioLimits { max_seconds: settings.max_seconds, ..AudioLimits::default() },
        )
    }

    fn extensions(&self) -> &[&str] {
        &["wav"]
    }
}

/// The audio of a dialogue request.
#[derive(Debug, Clone)]
pub enum DialogueLine {
    /// A loaded (or loading) WAV asset: the request waits until it is ready.
    Clip(Handle<DialogueClip>),
    /// A clip already in memory.
    Ready(Arc<DialogueClip>),
    /// Raw interleaved samples (a procedural voice); converted inside the generation task.
    Samples {
        /// The samples.
        samples: Arc<[f32]>,
        /// Channels per frame.
        channels: usize,
        /// Frames per second.
        sample_rate: u32,
    },
}

impl DialogueLine {
    /// Mono samples at `sample_rate`.
    pub fn mono(samples: impl Into<Arc<[f32]>>, sample_rate: u32) -> Self {
        Self::Samples { samples: samples.into(), channels: 1, sample_rate }
    }
}

impl From<Handle<DialogueClip>> for DialogueLine {
    fn from(h: Handle<DialogueClip>) -> Self {
        Self::Clip(h)
    }
}
