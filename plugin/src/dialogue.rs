//! Dialogue audio as a Bevy asset: a WAV loads (through the `AssetServer`, on its task pool)
//! into a [`DialogueClip`] that holds the original samples for playback and the 16 kHz mono
//! model input, decoded and resampled once per asset.

use std::sync::{Arc, OnceLock};

use bevy::asset::io::AssetReaderError;
use bevy::asset::io::Reader;
use bevy::asset::{AssetLoader, LoadContext, ReadAssetBytesError};
use bevy::prelude::*;
use kira::Frame;
use persona_gestor_model::audio::{AudioLimits, Pcm, Waveform, decode_wav_pcm_limited};
use persona_gestor_motion::cue::{Cue, LineScript};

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
    /// Its script (cues, word timings) from the `.cues.json` beside the WAV; empty if none.
    pub script: Arc<LineScript>,
}

impl DialogueClip {
    /// A clip from interleaved samples (a procedural or synthesised voice). Decoding-free, but
    /// the resampling to 16 kHz runs here: call it off the frame for long audio (or send
    /// [`DialogueLine::samples`], which converts inside the generation task).
    /// Audio over the default cap ([`AudioLimits`]: 10 min) is refused.
    pub fn from_pcm(pcm: Pcm) -> Result<Self, GestureError> {
        Self::from_pcm_limited(pcm, &AudioLimits::default())
    }

    /// [`from_pcm`](Self::from_pcm) within `limits`.
    pub fn from_pcm_limited(pcm: Pcm, limits: &AudioLimits) -> Result<Self, GestureError> {
        limits.check_format(pcm.channels, pcm.sample_rate)?;
        limits.check_length(pcm.interleaved.len() / pcm.channels.max(1), pcm.sample_rate)?;
        let model_input = pcm.to_waveform()?;
        Ok(Self {
            pcm: Arc::new(pcm),
            model_input: Arc::new(model_input),
            playable: Arc::default(),
            script: Arc::default(),
        })
    }

    /// Decodes WAV bytes (any rate, channel count and format hound reads).
    pub fn from_wav_bytes(bytes: &[u8]) -> Result<Self, GestureError> {
        Self::from_wav_bytes_limited(bytes, &AudioLimits::default())
    }

    /// [`from_wav_bytes`](Self::from_wav_bytes) within `limits`.
    pub fn from_wav_bytes_limited(bytes: &[u8], limits: &AudioLimits) -> Result<Self, GestureError> {
        Self::from_pcm_limited(decode_wav_pcm_limited(std::io::Cursor::new(bytes), limits)?, limits)
    }

    /// The same clip with `script`'s cues and word timings.
    pub fn with_script(mut self, script: LineScript) -> Self {
        self.script = Arc::new(script);
        self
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
        load_context: &mut LoadContext<'_>,
    ) -> Result<DialogueClip, GestureError> {
        let mut bytes = Vec::new();
        reader.read_to_end(&mut bytes).await.map_err(|e| GestureError::Audio(e.to_string()))?;
        let clip = DialogueClip::from_wav_bytes_limited(
            &bytes,
            &AudioLimits { max_seconds: settings.max_seconds, ..AudioLimits::default() },
        )?;
        // The script beside the WAV, if there is one: a missing file is no script, a bad one
        // fails the clip (its cues would be lost in silence otherwise).
        let sidecar = load_context.path().path().with_extension("cues.json");
        match load_context.read_asset_bytes(sidecar.clone()).await {
            Ok(text) => {
                let text = String::from_utf8(text)
                    .map_err(|_| GestureError::Cue(format!("{}: not UTF-8", sidecar.display())))?;
                let script = LineScript::from_json(&text).map_err(|e| match e {
                    persona_gestor_motion::MotionError::Cue(m) => {
                        GestureError::Cue(format!("{}: {m}", sidecar.display()))
                    }
                    other => GestureError::Cue(format!("{}: {other}", sidecar.display())),
                })?;
                Ok(clip.with_script(script))
            }
            Err(ReadAssetBytesError::AssetReaderError(AssetReaderError::NotFound(_))) => Ok(clip),
            Err(e) => Err(GestureError::Cue(format!("{}: {e}", sidecar.display()))),
        }
    }

    fn extensions(&self) -> &[&str] {
        &["wav"]
    }
}

/// Where a line's audio comes from.
#[derive(Debug, Clone)]
pub enum LineSource {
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

/// A line of dialogue: its audio and the script cues it asks for (gestures on a word,
/// blended into the generated motion; see [`Cue`]). A WAV asset's own cues come from the
/// `LINE.cues.json` beside it ([`LineScript`]); cues given here are added to them.
///
/// ```
/// use bevy_persona_gestor::prelude::*;
///
/// // Point at the player on "you" (1.2 s into the line), nod on the third word.
/// let line = DialogueLine::mono(vec![0.0; 32_000], 16_000)
///     .with_cue(Cue::new(CueKind::Point, 1.2).with_hand(Hand::Right).with_target([0.2, 0.0, 1.0]))
///     .with_word_times([0.1, 0.45, 0.8, 1.2])
///     .with_cue(Cue::parse("nod@w2").expect("a cue"));
/// assert_eq!(line.cues.len(), 2);
/// ```
#[derive(Debug, Clone)]
pub struct DialogueLine {
    /// The audio.
    pub source: LineSource,
    /// Cues asked for by the request (after the clip's own).
    pub cues: Vec<Cue>,
    /// Start times of the transcript's words (seconds), for cues on a word; `None`: the
    /// clip's own, if its sidecar has them.
    pub word_times: Option<Arc<[f64]>>,
}

impl DialogueLine {
    /// A line from `source`, without cues.
    pub fn new(source: LineSource) -> Self {
        Self { source, cues: Vec::new(), word_times: None }
    }

    /// A loaded (or loading) WAV asset.
    pub fn clip(handle: Handle<DialogueClip>) -> Self {
        Self::new(LineSource::Clip(handle))
    }

    /// A clip already in memory.
    pub fn ready(clip: impl Into<Arc<DialogueClip>>) -> Self {
        Self::new(LineSource::Ready(clip.into()))
    }

    /// Raw interleaved samples.
    pub fn samples(samples: impl Into<Arc<[f32]>>, channels: usize, sample_rate: u32) -> Self {
        Self::new(LineSource::Samples { samples: samples.into(), channels, sample_rate })
    }

    /// Mono samples at `sample_rate`.
    pub fn mono(samples: impl Into<Arc<[f32]>>, sample_rate: u32) -> Self {
        Self::samples(samples, 1, sample_rate)
    }

    /// The same line with one more cue.
    pub fn with_cue(mut self, cue: Cue) -> Self {
        self.cues.push(cue);
        self
    }

    /// The same line with more cues.
    pub fn with_cues(mut self, cues: impl IntoIterator<Item = Cue>) -> Self {
        self.cues.extend(cues);
        self
    }

    /// The same line with its transcript's word start times (seconds), for cues on a word.
    pub fn with_word_times(mut self, times: impl Into<Arc<[f64]>>) -> Self {
        self.word_times = Some(times.into());
        self
    }

    /// The clip's handle, if the line is a WAV asset.
    pub(crate) fn handle(&self) -> Option<&Handle<DialogueClip>> {
        match &self.source {
            LineSource::Clip(h) => Some(h),
            _ => None,
        }
    }
}

impl From<Handle<DialogueClip>> for DialogueLine {
    fn from(h: Handle<DialogueClip>) -> Self {
        Self::clip(h)
    }
}

impl From<Arc<DialogueClip>> for DialogueLine {
    fn from(c: Arc<DialogueClip>) -> Self {
        Self::ready(c)
    }
}

impl From<DialogueClip> for DialogueLine {
    fn from(c: DialogueClip) -> Self {
        Self::ready(c)
    }
}
