//! Dialogue audio behind a resource. kira plays it; tests and headless runs use kira's mock
//! backend, driven from the frame clock, so no sound card is needed.

use std::sync::{Arc, Mutex};

use bevy::prelude::*;
use kira::backend::Backend;
use kira::backend::mock::{MockBackend, MockBackendSettings};
use kira::sound::PlaybackState;
use kira::sound::static_sound::{StaticSoundData, StaticSoundHandle, StaticSoundSettings};
use kira::{AudioManager, AudioManagerSettings, Frame, Tween};

/// Identifies a playing line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SoundId(pub u64);

/// Something that can play mono samples and report their position.
pub trait AudioOut: Send + 'static {
    /// Starts playing; returns an id or why it could not.
    fn play(&mut self, samples: Arc<[f32]>, sample_rate: u32) -> Result<SoundId, String>;
    /// Playback position in seconds, `None` once stopped or finished.
    fn position(&self, id: SoundId) -> Option<f64>;
    /// Stops a sound.
    fn stop(&mut self, id: SoundId);
    /// Called once per frame with the frame time (the mock backend renders here).
    fn advance(&mut self, _dt: f64) {}
}

struct KiraOut<B: Backend> {
    manager: AudioManager<B>,
    sounds: Vec<(SoundId, StaticSoundHandle)>,
    next: u64,
}

impl<B: Backend> KiraOut<B> {
    fn play_impl(&mut self, samples: &[f32], sample_rate: u32) -> Result<SoundId, String> {
        let frames: Arc<[Frame]> = samples.iter().map(|&s| Frame::from_mono(s)).collect();
        let data = StaticSoundData { sample_rate, frames, settings: StaticSoundSettings::default(), slice: None };
        let handle = self.manager.play(data).map_err(|e| format!("{e:?}"))?;
        self.next += 1;
        let id = SoundId(self.next);
        self.sounds.push((id, handle));
        Ok(id)
    }

    fn position_impl(&self, id: SoundId) -> Option<f64> {
        let (_, h) = self.sounds.iter().find(|(s, _)| *s == id)?;
        match h.state() {
            PlaybackState::Stopped => None,
            _ => Some(h.position()),
        }
    }

    fn stop_impl(&mut self, id: SoundId) {
        if let Some(i) = self.sounds.iter().position(|(s, _)| *s == id) {
            let (_, mut h) = self.sounds.swap_remove(i);
            h.stop(Tween::default());
        }
    }

    fn prune(&mut self) {
        self.sounds.retain(|(_, h)| h.state() != PlaybackState::Stopped);
    }
}

/// kira on the mock backend, rendered in blocks to follow the frame clock.
struct MockOut {
    inner: KiraOut<MockBackend>,
    rendered: f64,
    clock: f64,
    block: f64,
}

impl AudioOut for MockOut {
    fn play(&mut self, samples: Arc<[f32]>, sample_rate: u32) -> Result<SoundId, String> {
        self.inner.play_impl(&samples, sample_rate)
    }
    fn position(&self, id: SoundId) -> Option<f64> {
        self.inner.position_impl(id)
    }
    fn stop(&mut self, id: SoundId) {
        self.inner.stop_impl(id);
    }
    fn advance(&mut self, dt: f64) {
        self.clock += dt.max(0.0);
        // Bounded so a huge frame time cannot spin for long.
        let mut budget = 10_000;
        while self.rendered + self.block <= self.clock && budget > 0 {
            let backend = self.inner.manager.backend_mut();
            backend.on_start_processing();
            backend.process();
            self.rendered += self.block;
            budget -= 1;
        }
        self.inner.prune();
    }
}

#[cfg(feature = "audio-device")]
struct DeviceOut(KiraOut<kira::backend::cpal::CpalBackend>);

#[cfg(feature = "audio-device")]
impl AudioOut for DeviceOut {
    fn play(&mut self, samples: Arc<[f32]>, sample_rate: u32) -> Result<SoundId, String> {
        self.0.play_impl(&samples, sample_rate)
    }
    fn position(&self, id: SoundId) -> Option<f64> {
        self.0.position_impl(id)
    }
    fn stop(&mut self, id: SoundId) {
        self.0.stop_impl(id);
    }
    fn advance(&mut self, _dt: f64) {
        self.0.prune();
    }
}

/// The audio output in use.
#[derive(Resource, Clone)]
pub struct DialogueAudio(pub Arc<Mutex<dyn AudioOut>>);

impl std::fmt::Debug for DialogueAudio {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DialogueAudio")
    }
}

/// Sample rate of the mock backend.
const MOCK_RATE: u32 = 48_000;
/// kira's default internal buffer, frames per process call.
const MOCK_BLOCK: usize = 128;

impl DialogueAudio {
    /// kira with the mock backend (no device; rendered from the frame clock).
    pub fn mock() -> Result<Self, String> {
        let settings = AudioManagerSettings { backend_settings: MockBackendSettings { sample_rate: MOCK_RATE }, internal_buffer_size: MOCK_BLOCK, ..Default::default() };
        let manager = AudioManager::<MockBackend>::new(settings).map_err(|e| format!("{e:?}"))?;
        let out = MockOut { inner: KiraOut { manager, sounds: Vec::new(), next: 0 }, rendered: 0.0, clock: 0.0, block: MOCK_BLOCK as f64 / f64::from(MOCK_RATE) };
        Ok(Self(Arc::new(Mutex::new(out))))
    }

    /// kira on the default output device.
    #[cfg(feature = "audio-device")]
    pub fn device() -> Result<Self, String> {
        let manager = AudioManager::<kira::backend::cpal::CpalBackend>::new(AudioManagerSettings::default()).map_err(|e| format!("{e:?}"))?;
        Ok(Self(Arc::new(Mutex::new(DeviceOut(KiraOut { manager, sounds: Vec::new(), next: 0 })))))
    }

    /// Runs `f` on the output (a poisoned lock yields `None`: audio is never worth a panic).
    pub fn with<R>(&self, f: impl FnOnce(&mut dyn AudioOut) -> R) -> Option<R> {
        self.0.lock().ok().map(|mut g| f(&mut *g))
    }
}

/// Which audio output the plugin sets up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AudioBackendChoice {
    /// The sound card when the `audio-device` feature is on and a device opens; else mock.
    #[default]
    Auto,
    /// Always the mock backend (tests, servers, benchmarks).
    Mock,
    /// No audio at all; motion runs on the frame clock.
    None,
}

pub(crate) fn make_audio(choice: AudioBackendChoice) -> Option<DialogueAudio> {
    match choice {
        AudioBackendChoice::None => None,
        AudioBackendChoice::Mock => DialogueAudio::mock().map_err(|e| log::warn!("mock audio unavailable: {e}")).ok(),
        AudioBackendChoice::Auto => {
            #[cfg(feature = "audio-device")]
            match DialogueAudio::device() {
                Ok(a) => return Some(a),
                Err(e) => log::warn!("no audio device ({e}); dialogue plays silently on the mock backend"),
            }
            DialogueAudio::mock().map_err(|e| log::warn!("mock audio unavailable: {e}")).ok()
        }
    }
}

pub(crate) fn advance_audio(time: Res<Time>, audio: Option<Res<DialogueAudio>>) {
    if let Some(a) = audio {
        a.with(|out| out.advance(time.delta_secs_f64()));
    }
}
