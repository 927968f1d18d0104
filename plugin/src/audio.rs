//! Dialogue audio behind a resource. kira plays each line's original samples (its own rate and
//! channels) at the speaker's position, heard from a [`DialogueListener`] (usually on the
//! camera). Tests and headless runs use kira's mock backend, driven from the frame clock, which
//! also records what was played so tests can check it.

use std::sync::{Arc, Mutex};

use bevy::prelude::*;
use kira::backend::Backend;
use kira::backend::mock::{MockBackend, MockBackendSettings};
use kira::listener::ListenerHandle;
use kira::sound::PlaybackState;
use kira::sound::static_sound::{StaticSoundData, StaticSoundHandle, StaticSoundSettings};
use kira::track::{SpatialTrackBuilder, SpatialTrackHandle};
use kira::{AudioManager, AudioManagerSettings, Decibels, Tween};

use crate::dialogue::DialogueClip;
use crate::sets::PlaybackSteps;

/// Plays each line's audio through kira, at the speaker's position, heard from the
/// [`DialogueListener`]: inserts the [`DialogueAudio`] resource for [`backend`](Self::backend)
/// (the sound card, falling back to kira's silent mock backend) and, first in
/// [`GestureSystems::Playback`](crate::GestureSystems::Playback), renders the mock backend and moves the listener. While a line's
/// audio plays, its clock follows the audio, so lips and hands stay in sync.
///
/// Disabled, it is as [`AudioBackendChoice::None`]: no `DialogueAudio`, lines are silent and
/// their motion runs on the frame clock. A game with its own audio can disable it and play
/// the line's `DialogueClip` itself when [`GestureReady`](crate::GestureReady) arrives.
#[derive(Debug, Clone, Copy, Default)]
pub struct GestureAudioPlugin {
    /// Audio output.
    pub backend: AudioBackendChoice,
}

impl Plugin for GestureAudioPlugin {
    fn build(&self, app: &mut App) {
        if let Some(audio) = make_audio(self.backend) {
            app.insert_resource(audio);
        }
        app.add_systems(PostUpdate, advance_audio.in_set(PlaybackSteps::Audio));
    }
}

/// Identifies a playing line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SoundId(pub u64);

/// Something the audio output did (the mock backend records these for tests).
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum AudioEvent {
    /// A line started: its id, sample rate, channels and frames.
    Played {
        /// The sound.
        id: SoundId,
        /// Its sample rate.
        sample_rate: u32,
        /// Its channels.
        channels: usize,
        /// Its frames.
        frames: usize,
        /// Whether it plays at an emitter position.
        spatial: bool,
    },
    /// Paused (a late chunk).
    Paused(SoundId),
    /// Resumed.
    Resumed(SoundId),
    /// Stopped.
    Stopped(SoundId),
}

/// An audio output that plays dialogue clips and reports their position.
pub trait AudioOut: Send + 'static {
    /// Starts playing a clip at `emitter` (world position; `None` or no listener: not spatial)
    /// with an amplitude `volume`.
    fn play(&mut self, clip: &DialogueClip, emitter: Option<Vec3>, volume: f32) -> Result<SoundId, String>;
    /// Playback position in seconds, `None` once stopped or finished.
    fn position(&self, id: SoundId) -> Option<f64>;
    /// Pauses a sound (it resumes where it was).
    fn pause(&mut self, id: SoundId);
    /// Resumes a paused sound.
    fn resume(&mut self, id: SoundId);
    /// Stops a sound, fading over `fade` seconds.
    fn stop(&mut self, id: SoundId, fade: f32);
    /// Moves a sound's emitter.
    fn set_emitter(&mut self, id: SoundId, position: Vec3);
    /// Moves the listener.
    fn set_listener(&mut self, position: Vec3, rotation: Quat);
    /// Sounds still held (playing, paused or fading out).
    fn active(&self) -> usize;
    /// Called once per frame with the frame time (the mock backend renders here).
    fn advance(&mut self, _dt: f64) {}
}

fn mint3(v: Vec3) -> mint::Vector3<f32> {
    mint::Vector3 { x: v.x, y: v.y, z: v.z }
}

fn mint_quat(q: Quat) -> mint::Quaternion<f32> {
    mint::Quaternion { v: mint::Vector3 { x: q.x, y: q.y, z: q.z }, s: q.w }
}

struct Playing {
    id: SoundId,
    sound: StaticSoundHandle,
    /// Owns the spatial track the sound plays on (dropping it removes the track).
    track: Option<SpatialTrackHandle>,
}

struct KiraOut<B: Backend> {
    manager: AudioManager<B>,
    listener: Option<ListenerHandle>,
    sounds: Vec<Playing>,
    next: u64,
    events: Option<Arc<Mutex<Vec<AudioEvent>>>>,
}

impl<B: Backend> KiraOut<B> {
    fn new(manager: AudioManager<B>, record: bool) -> Self {
        Self { manager, listener: None, sounds: Vec::new(), next: 0, events: record.then(Arc::default) }
    }

    fn record(&self, e: AudioEvent) {
        if let Some(log) = &self.events
            && let Ok(mut l) = log.lock()
        {
            l.push(e);
        }
    }

    fn find(&mut self, id: SoundId) -> Option<&mut Playing> {
        self.sounds.iter_mut().find(|p| p.id == id)
    }

    fn prune(&mut self) {
        self.sounds.retain(|p| p.sound.state() != PlaybackState::Stopped);
    }
}

impl<B: Backend + Send + 'static> AudioOut for KiraOut<B>
where
    B::Error: std::fmt::Debug,
{
    fn play(&mut self, clip: &DialogueClip, emitter: Option<Vec3>, volume: f32) -> Result<SoundId, String> {
        let pcm = &clip.pcm;
        let frames = clip.playable();
        let n = frames.len();
        let db = if volume > 0.0 { 20.0 * volume.log10() } else { Decibels::SILENCE.0 };
        let settings = StaticSoundSettings::default().volume(Decibels(db));
        let data = StaticSoundData { sample_rate: pcm.sample_rate, frames, settings, slice: None };
        let (sound, track) = match (emitter, self.listener.as_ref().map(ListenerHandle::id)) {
            (Some(at), Some(listener)) => {
                let mut track = self
                    .manager
                    .add_spatial_sub_track(listener, mint3(at), SpatialTrackBuilder::new())
                    .map_err(|e| format!("{e:?}"))?;
                (track.play(data).map_err(|e| format!("{e:?}"))?, Some(track))
            }
            _ => (self.manager.play(data).map_err(|e| format!("{e:?}"))?, None),
        };
        self.next += 1;
        let id = SoundId(self.next);
        self.record(AudioEvent::Played {
            id,
            sample_rate: pcm.sample_rate,
            channels: pcm.channels,
            frames: n,
            spatial: track.is_some(),
        });
        self.sounds.push(Playing { id, sound, track });
        Ok(id)
    }

    fn position(&self, id: SoundId) -> Option<f64> {
        let p = self.sounds.iter().find(|p| p.id == id)?;
        match p.sound.state() {
            PlaybackState::Stopped => None,
            _ => Some(p.sound.position()),
        }
    }

    fn pause(&mut self, id: SoundId) {
        if let Some(p) = self.find(id) {
            p.sound.pause(Tween::default());
            self.record(AudioEvent::Paused(id));
        }
    }

    fn resume(&mut self, id: SoundId) {
        if let Some(p) = self.find(id) {
            p.sound.resume(Tween::default());
            self.record(AudioEvent::Resumed(id));
        }
    }

    fn stop(&mut self, id: SoundId, fade: f32) {
        if let Some(p) = self.find(id) {
            let tween =
                Tween { duration: std::time::Duration::from_secs_f32(fade.clamp(0.0, 10.0)), ..Tween::default() };
            p.sound.stop(tween);
            self.record(AudioEvent::Stopped(id));
        }
    }

    fn set_emitter(&mut self, id: SoundId, position: Vec3) {
        if let Some(track) = self.find(id).and_then(|p| p.track.as_mut()) {
            track.set_position(mint3(position), Tween::default());
        }
    }

    fn set_listener(&mut self, position: Vec3, rotation: Quat) {
        match &mut self.listener {
            Some(l) => {
                l.set_position(mint3(position), Tween::default());
                l.set_orientation(mint_quat(rotation), Tween::default());
            }
            None => match self.manager.add_listener(mint3(position), mint_quat(rotation)) {
                Ok(l) => self.listener = Some(l),
                Err(e) => log::warn!("no audio listener ({e:?}): dialogue plays without position"),
            },
        }
    }

    fn active(&self) -> usize {
        self.sounds.len()
    }

    fn advance(&mut self, _dt: f64) {
        self.prune();
    }
}

/// kira on the mock backend, rendered in blocks to follow the frame clock.
struct MockOut {
    inner: KiraOut<MockBackend>,
    rendered: f64,
    clock: f64,
    block: f64,
    /// Blocks rendered in all.
    blocks: u64,
}

/// Most mock blocks one frame renders (0.17 s of audio at 48 kHz, a fraction of a millisecond
/// of mixing): the mock mixes on the main thread, so after a hitch it catches up over a few
/// frames instead of stalling the next one.
const MOCK_BLOCKS_PER_FRAME: usize = 64;
/// The most audio the mock owes the clock: after a longer stall (a suspended window, a
/// debugger) the rest is dropped, and its sounds resume where they were.
const MOCK_MAX_DEBT: f64 = 1.0;

impl AudioOut for MockOut {
    fn play(&mut self, clip: &DialogueClip, emitter: Option<Vec3>, volume: f32) -> Result<SoundId, String> {
        self.inner.play(clip, emitter, volume)
    }
    fn position(&self, id: SoundId) -> Option<f64> {
        self.inner.position(id)
    }
    fn pause(&mut self, id: SoundId) {
        self.inner.pause(id);
    }
    fn resume(&mut self, id: SoundId) {
        self.inner.resume(id);
    }
    fn stop(&mut self, id: SoundId, fade: f32) {
        self.inner.stop(id, fade);
    }
    fn set_emitter(&mut self, id: SoundId, position: Vec3) {
        self.inner.set_emitter(id, position);
    }
    fn set_listener(&mut self, position: Vec3, rotation: Quat) {
        self.inner.set_listener(position, rotation);
    }
    fn active(&self) -> usize {
        self.inner.active()
    }
    fn advance(&mut self, dt: f64) {
        if dt.is_finite() {
            self.clock += dt.max(0.0);
        }
        if self.clock - self.rendered > MOCK_MAX_DEBT {
            log::debug!("mock audio {:.1} s behind the frame clock: dropped", self.clock - self.rendered);
            self.rendered = self.clock - MOCK_MAX_DEBT;
        }
        for _ in 0..MOCK_BLOCKS_PER_FRAME {
            if self.rendered + self.block > self.clock {
                break;
            }
            let backend = self.inner.manager.backend_mut();
            backend.on_start_processing();
            backend.process();
            self.rendered += self.block;
            self.blocks += 1;
        }
        self.inner.prune();
    }
}

/// The audio output in use.
#[derive(Resource, Clone)]
pub struct DialogueAudio {
    out: Arc<Mutex<dyn AudioOut>>,
    events: Option<Arc<Mutex<Vec<AudioEvent>>>>,
    /// Which backend it is.
    pub backend: AudioBackendKind,
}

impl std::fmt::Debug for DialogueAudio {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DialogueAudio").field("backend", &self.backend).finish_non_exhaustive()
    }
}

/// Which backend a [`DialogueAudio`] runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum AudioBackendKind {
    /// The sound card.
    Device,
    /// kira's mock backend (nothing is heard).
    Mock,
}

/// Sample rate of the mock backend.
const MOCK_RATE: u32 = 48_000;
/// kira's default internal buffer, frames per process call.
const MOCK_BLOCK: usize = 128;

impl DialogueAudio {
    /// kira with the mock backend (no device; rendered from the frame clock), recording what it
    /// plays ([`events`](Self::events)).
    pub fn mock() -> Result<Self, String> {
        let settings = AudioManagerSettings {
            backend_settings: MockBackendSettings { sample_rate: MOCK_RATE },
            internal_buffer_size: MOCK_BLOCK,
            ..Default::default()
        };
        let manager = AudioManager::<MockBackend>::new(settings).map_err(|e| format!("{e:?}"))?;
        let inner = KiraOut::new(manager, true);
        let events = inner.events.clone();
        let out =
            MockOut { inner, rendered: 0.0, clock: 0.0, block: MOCK_BLOCK as f64 / f64::from(MOCK_RATE), blocks: 0 };
        Ok(Self { out: Arc::new(Mutex::new(out)), events, backend: AudioBackendKind::Mock })
    }

    /// kira on the default output device.
    #[cfg(feature = "audio-device")]
    pub fn device() -> Result<Self, String> {
        let manager = AudioManager::<kira::backend::cpal::CpalBackend>::new(AudioManagerSettings::default())
            .map_err(|e| format!("{e:?}"))?;
        Ok(Self {
            out: Arc::new(Mutex::new(KiraOut::new(manager, false))),
            events: None,
            backend: AudioBackendKind::Device,
        })
    }

    /// Runs `f` on the output (a poisoned lock yields `None`: audio is never worth a panic).
    pub fn with<R>(&self, f: impl FnOnce(&mut dyn AudioOut) -> R) -> Option<R> {
        self.out.lock().ok().map(|mut g| f(&mut *g))
    }

    /// What the mock backend played, paused, resumed and stopped so far (empty on a device).
    pub fn events(&self) -> Vec<AudioEvent> {
        self.events.as_ref().and_then(|e| e.lock().ok().map(|l| l.clone())).unwrap_or_default()
    }
}

/// Which audio output the plugin sets up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum AudioBackendChoice {
    /// The sound card (with the default `audio-device` feature); the mock backend only when no
    /// device opens, which is logged once.
    #[default]
    Auto,
    /// Always the mock backend (tests, servers, benchmarks).
    Mock,
    /// No audio at all; motion runs on the frame clock.
    None,
}

fn make_audio(choice: AudioBackendChoice) -> Option<DialogueAudio> {
    match choice {
        AudioBackendChoice::None => None,
        AudioBackendChoice::Mock => DialogueAudio::mock().map_err(|e| log::warn!("mock audio unavailable: {e}")).ok(),
        AudioBackendChoice::Auto => {
            #[cfg(feature = "audio-device")]
            match DialogueAudio::device() {
                Ok(a) => return Some(a),
                Err(e) => log::warn!("no audio device opened ({e}): dialogue is silent (mock backend)"),
            }
            #[cfg(not(feature = "audio-device"))]
            log::warn!("the `audio-device` feature is off: dialogue is silent (mock backend)");
            DialogueAudio::mock().map_err(|e| log::warn!("mock audio unavailable: {e}")).ok()
        }
    }
}

/// Marks the entity whose position and facing the dialogue is heard from (the camera, or the
/// player). Without one, lines play without position.
#[derive(Component, Debug, Clone, Copy, Default, Reflect)]
#[reflect(Component)]
pub struct DialogueListener;

/// Renders the mock backend and moves the listener (first in `PostUpdate`'s playback set).
fn advance_audio(
    time: Res<Time>,
    audio: Option<Res<DialogueAudio>>,
    listener: Query<&GlobalTransform, With<DialogueListener>>,
) {
    let Some(a) = audio else { return };
    let l = listener.iter().next().map(|g| g.compute_transform());
    a.with(|out| {
        if let Some(t) = l {
            out.set_listener(t.translation, t.rotation);
        }
        out.advance(time.delta_secs_f64());
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mock() -> MockOut {
        let settings = AudioManagerSettings {
            backend_settings: MockBackendSettings { sample_rate: MOCK_RATE },
            internal_buffer_size: MOCK_BLOCK,
            ..Default::default()
        };
        let manager = AudioManager::<MockBackend>::new(settings).expect("mock manager");
        MockOut { inner: KiraOut::new(manager, false), rendered: 0.0, clock: 0.0, block: 128.0 / 48_000.0, blocks: 0 }
    }

    #[test]
    fn the_mock_renders_a_bounded_number_of_blocks_after_a_hitch_and_catches_up() {
        let mut out = mock();
        // A 60 fps frame renders its 16.7 ms: 6 blocks of 2.67 ms.
        out.advance(1.0 / 60.0);
        assert_eq!(out.blocks, 6);
        // A 0.5 s hitch: one frame renders at most 64 blocks, the next frames the rest.
        out.advance(0.5);
        assert_eq!(out.blocks, 6 + MOCK_BLOCKS_PER_FRAME as u64);
        for _ in 0..4 {
            out.advance(1.0 / 60.0);
        }
        let owed = ((out.clock - out.rendered) / out.block).floor();
        assert!(owed < 1.0, "{owed} blocks still owed after the catch-up");
        // A 100 s stall (or an infinite dt) never costs a frame more than 64 blocks, and what
        // is owed past a second is dropped.
        let before = out.blocks;
        out.advance(100.0);
        out.advance(f64::INFINITY);
        assert_eq!(out.blocks - before, 2 * MOCK_BLOCKS_PER_FRAME as u64);
        assert!(out.clock - out.rendered <= MOCK_MAX_DEBT, "{} s owed", out.clock - out.rendered);
    }
}
