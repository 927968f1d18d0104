//! Audio front end: WAV of any rate, depth and channel count → mono f32 at 16 kHz.

use std::io::{Read, Seek};
use std::path::Path;

use rubato::audioadapter_buffers::direct::SequentialSliceOfVecs;
use rubato::{Fft, FixedSync, Resampler};

use crate::error::{ModelError, Result};

/// Sample rate every extractor works at.
pub const MODEL_SAMPLE_RATE: u32 = 16_000;

/// What audio input is accepted: checked on every decode before (or while) samples are read,
/// so a hostile header cannot make a reader allocate or run for long.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AudioLimits {
    /// Longest accepted audio, seconds (default 10 min).
    pub max_seconds: f64,
    /// Lowest accepted sample rate, Hz (default 4 kHz).
    pub min_rate: u32,
    /// Highest accepted sample rate, Hz (default 384 kHz).
    pub max_rate: u32,
    /// Most accepted channels (default 32).
    pub max_channels: usize,
}

impl Default for AudioLimits {
    fn default() -> Self {
        Self { max_seconds: 600.0, min_rate: 4_000, max_rate: 384_000, max_channels: 32 }
    }
}

impl AudioLimits {
    /// Errors unless `channels` and `sample_rate` are in range.
    pub fn check_format(&self, channels: usize, sample_rate: u32) -> Result<()> {
        if channels == 0 || channels > self.max_channels {
            return Err(ModelError::ChannelCount { channels, max: self.max_channels });
        }
        if !(self.min_rate..=self.max_rate).contains(&sample_rate) {
            return Err(ModelError::SampleRateOutOfRange { rate: sample_rate, min: self.min_rate, max: self.max_rate });
        }
        Ok(())
    }

    /// Errors if `frames` at `sample_rate` last longer than the cap.
    pub fn check_length(&self, frames: usize, sample_rate: u32) -> Result<()> {
        let seconds = frames as f64 / f64::from(sample_rate.max(1));
        if seconds > self.max_seconds {
            return Err(ModelError::AudioTooLong { got_seconds: seconds, max_seconds: self.max_seconds });
        }
        Ok(())
    }
}

/// Mono speech at [`MODEL_SAMPLE_RATE`], checked finite.
#[derive(Debug, Clone, PartialEq)]
pub struct Waveform {
    samples: Vec<f32>,
}

impl Waveform {
    /// Wraps 16 kHz mono samples after checking that each is finite and that there is any.
    pub fn from_samples_16k(samples: Vec<f32>) -> Result<Self> {
        check_samples(&samples)?;
        Ok(Self { samples })
    }

    /// Downmixes and resamples interleaved samples of any rate (within
    /// [`AudioLimits::default`]'s range) and channel count. The length is the caller's to cap
    /// ([`AudioLimits::check_length`]): decoding caps it, raw samples come from the game.
    pub fn from_interleaved(interleaved: &[f32], channels: usize, sample_rate: u32) -> Result<Self> {
        AudioLimits { max_channels: usize::MAX, ..AudioLimits::default() }.check_format(channels, sample_rate)?;
        let mono = downmix(interleaved, channels);
        check_samples(&mono)?;
        let samples = resample(&mono, sample_rate, MODEL_SAMPLE_RATE)?;
        Ok(Self { samples })
    }

    /// The samples, 16 kHz mono.
    pub fn samples(&self) -> &[f32] {
        &self.samples
    }

    /// Takes the samples out.
    pub fn into_samples(self) -> Vec<f32> {
        self.samples
    }

    /// Duration in seconds.
    pub fn seconds(&self) -> f64 {
        self.samples.len() as f64 / f64::from(MODEL_SAMPLE_RATE)
    }

    /// Errors unless the clip lasts at least `min_seconds`.
    pub fn require_at_least(&self, min_seconds: f64) -> Result<()> {
        if self.seconds() + 1e-9 < min_seconds {
            return Err(ModelError::AudioTooShort { got_seconds: self.seconds(), min_seconds });
        }
        Ok(())
    }
}

/// Reads a WAV file (integer PCM of 8–32 bits or IEEE float) into a 16 kHz mono waveform.
pub fn load_wav(path: impl AsRef<Path>) -> Result<Waveform> {
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
    decode_wav(std::io::BufReader::new(file))
}

/// Decodes WAV bytes from any reader; see [`load_wav`].
pub fn decode_wav<R: Read + Seek>(reader: R) -> Result<Waveform> {
    let pcm = decode_wav_pcm(reader)?;
    Waveform::from_interleaved(&pcm.interleaved, pcm.channels, pcm.sample_rate)
}

/// A WAV file's samples as they are: interleaved f32 in [−1, 1] at the file's own rate.
#[derive(Debug, Clone, PartialEq)]
pub struct Pcm {
    /// Samples, frame after frame, `channels` per frame.
    pub interleaved: Vec<f32>,
    /// Channels per frame.
    pub channels: usize,
    /// Frames per second.
    pub sample_rate: u32,
}

impl Pcm {
    /// Duration in seconds.
    pub fn seconds(&self) -> f64 {
        (self.interleaved.len() / self.channels.max(1)) as f64 / f64::from(self.sample_rate.max(1))
    }

    /// The model's input: downmixed and resampled to 16 kHz mono.
    pub fn to_waveform(&self) -> Result<Waveform> {
        Waveform::from_interleaved(&self.interleaved, self.channels, self.sample_rate)
    }
}

/// Decodes WAV bytes without downmixing or resampling (what a player plays), within
/// [`AudioLimits::default`].
pub fn decode_wav_pcm<R: Read + Seek>(reader: R) -> Result<Pcm> {
    decode_wav_pcm_limited(reader, &AudioLimits::default())
}

/// Data-chunk lengths at or above this are a streaming writer's placeholder (it could not seek
/// back to write the real one): the samples run to the end of the file.
const STREAMING_DATA_LEN: u64 = 0xFFFF_0000;

/// [`decode_wav_pcm`] within `limits`. The format is checked from the header before any
/// sample is read and the length while they are read, so neither a huge declared length nor a
/// huge file allocates past the cap. A streaming header's placeholder length is read to the
/// end of the file; any other shortfall is a truncated file.
pub fn decode_wav_pcm_limited<R: Read + Seek>(reader: R, limits: &AudioLimits) -> Result<Pcm> {
    let mut wav = hound::WavReader::new(reader).map_err(map_hound)?;
    let spec = wav.spec();
    let channels = usize::from(spec.channels);
    limits.check_format(channels, spec.sample_rate)?;
    let streaming = u64::from(wav.len()) * u64::from(spec.bits_per_sample.div_ceil(8)) >= STREAMING_DATA_LEN;
    let cap = (limits.max_seconds * f64::from(spec.sample_rate)).ceil() as usize * channels;
    let mut interleaved: Vec<f32> = Vec::with_capacity((wav.len() as usize).min(cap).min(1 << 24));
    let mut push = |v: std::result::Result<f32, hound::Error>| -> Result<bool> {
        match v {
            Ok(v) => {
                if interleaved.len() >= cap {
                    return Err(ModelError::AudioTooLong {
                        got_seconds: (interleaved.len() / channels) as f64 / f64::from(spec.sample_rate),
                        max_seconds: limits.max_seconds,
                    });
                }
                interleaved.push(v);
                Ok(true)
            }
            // The placeholder length overstates the data: the file's end is the data's end.
            Err(_) if streaming => Ok(false),
            Err(e) => Err(map_hound(e)),
        }
    };
    match (spec.sample_format, spec.bits_per_sample) {
        (hound::SampleFormat::Float, 32) => {
            for v in wav.samples::<f32>() {
                if !push(v)? {
                    break;
                }
            }
        }
        (hound::SampleFormat::Int, bits @ 1..=32) => {
            let scale = 1.0 / (1u64 << (bits - 1)) as f32;
            for v in wav.samples::<i32>() {
                if !push(v.map(|v| v as f32 * scale))? {
                    break;
                }
            }
        }
        (format, bits) => {
            return Err(ModelError::UnsupportedAudio(format!("{format:?} samples of {bits} bits")));
        }
    }
    interleaved.truncate(interleaved.len() / channels * channels);
    if interleaved.is_empty() {
        return Err(ModelError::EmptyAudio);
    }
    Ok(Pcm { interleaved, channels, sample_rate: spec.sample_rate })
}

fn map_hound(e: hound::Error) -> ModelError {
    match e {
        hound::Error::Unsupported => ModelError::UnsupportedAudio("WAV variant".into()),
        hound::Error::IoError(io) => ModelError::CorruptAudio(io.to_string()),
        other => ModelError::CorruptAudio(other.to_string()),
    }
}

fn downmix(interleaved: &[f32], channels: usize) -> Vec<f32> {
    if channels == 1 {
        return interleaved.to_vec();
    }
    let inv = 1.0 / channels as f32;
    interleaved.chunks_exact(channels).map(|frame| frame.iter().sum::<f32>() * inv).collect()
}

fn check_samples(samples: &[f32]) -> Result<()> {
    if samples.is_empty() {
        return Err(ModelError::EmptyAudio);
    }
    if let Some((index, &value)) = samples.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ModelError::NonFiniteSample { index, value });
    }
    Ok(())
}

/// Band-limited FFT resampling (rubato), with the resampler's delay trimmed so that sample 0
/// stays at time 0 and the output holds `ceil(len · out/in)` samples.
pub fn resample(mono: &[f32], from_hz: u32, to_hz: u32) -> Result<Vec<f32>> {
    if from_hz == to_hz {
        return Ok(mono.to_vec());
    }
    let mut resampler = Fft::<f32>::new(from_hz as usize, to_hz as usize, 1024, 1, FixedSync::Input)
        .map_err(|e| ModelError::Resample(e.to_string()))?;
    let input = [mono.to_vec()];
    let adapter = SequentialSliceOfVecs::new(&input, 1, mono.len()).map_err(|e| ModelError::Resample(e.to_string()))?;
    let out = resampler.process_all(&adapter, mono.len(), None).map_err(|e| ModelError::Resample(e.to_string()))?;
    Ok(out.take_data())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wav_bytes(
        spec: hound::WavSpec,
        write: impl FnOnce(&mut hound::WavWriter<&mut std::io::Cursor<Vec<u8>>>),
    ) -> Vec<u8> {
        let mut cur = std::io::Cursor::new(Vec::new());
        {
            let mut w = hound::WavWriter::new(&mut cur, spec).unwrap();
            write(&mut w);
            w.finalize().unwrap();
        }
        cur.into_inner()
    }

    #[test]
    fn stereo_int16_44k_becomes_16k_mono_sine() {
        let spec = hound::WavSpec {
            channels: 2,
            sample_rate: 44_100,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let n = 44_100;
        let bytes = wav_bytes(spec, |w| {
            for i in 0..n {
                let v = (0.5 * (2.0 * std::f64::consts::PI * 440.0 * i as f64 / 44_100.0).sin() * 32767.0) as i16;
                w.write_sample(v).unwrap();
                w.write_sample(v).unwrap();
            }
        });
        let wave = decode_wav(std::io::Cursor::new(bytes)).unwrap();
        assert_eq!(wave.samples().len(), 16_000);
        // Away from the edges the resampled signal is the same sine at 16 kHz, up to a delay
        // well under a sample (rubato trims its integer delay only).
        let err_at = |shift: f32| {
            (1000..15_000)
                .map(|i| {
                    (wave.samples()[i]
                        - 0.5 * (2.0 * std::f32::consts::PI * 440.0 * (i as f32 + shift) / 16_000.0).sin())
                    .abs()
                })
                .fold(0.0f32, f32::max)
        };
        let (best_shift, best_err) = (-100..=100)
            .map(|k| (k as f32 / 100.0, err_at(k as f32 / 100.0)))
            .fold((0.0, f32::MAX), |a, b| if b.1 < a.1 { b } else { a });
        assert!(best_shift.abs() < 0.3, "delay of {best_shift} samples");
        assert!(best_err < 1e-3, "max error {best_err} after aligning by {best_shift} samples");
    }

    #[test]
    fn float_and_24_bit_decode() {
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 16_000,
            bits_per_sample: 32,
            sample_format: hound::SampleFormat::Float,
        };
        let bytes = wav_bytes(spec, |w| (0..800).for_each(|i| w.write_sample(i as f32 / 1000.0).unwrap()));
        let wave = decode_wav(std::io::Cursor::new(bytes)).unwrap();
        assert_eq!(wave.samples()[799], 0.799);
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 16_000,
            bits_per_sample: 24,
            sample_format: hound::SampleFormat::Int,
        };
        let bytes = wav_bytes(spec, |w| (0..800).for_each(|_| w.write_sample(-(1i32 << 22)).unwrap()));
        let wave = decode_wav(std::io::Cursor::new(bytes)).unwrap();
        assert_eq!(wave.samples()[0], -0.5);
    }

    #[test]
    fn bad_audio_gives_typed_errors() {
        let spec = hound::WavSpec {
            channels: 1,
            sample_rate: 16_000,
            bits_per_sample: 32,
            sample_format: hound::SampleFormat::Float,
        };
        let empty = wav_bytes(spec, |_| {});
        assert!(matches!(decode_wav(std::io::Cursor::new(empty)), Err(ModelError::EmptyAudio)));
        let nan = wav_bytes(spec, |w| {
            w.write_sample(0.0f32).unwrap();
            w.write_sample(f32::NAN).unwrap();
        });
        assert!(matches!(decode_wav(std::io::Cursor::new(nan)), Err(ModelError::NonFiniteSample { index: 1, .. })));
        let garbage = b"RIFF\x10\x00\x00\x00WAVEjunkjunkjunk".to_vec();
        assert!(matches!(decode_wav(std::io::Cursor::new(garbage)), Err(ModelError::CorruptAudio(_))));
        let mut truncated = wav_bytes(spec, |w| (0..100).for_each(|_| w.write_sample(0.1f32).unwrap()));
        truncated.truncate(30);
        assert!(decode_wav(std::io::Cursor::new(truncated)).is_err());
        let short = Waveform::from_samples_16k(vec![0.0; 800]).unwrap();
        assert!(matches!(short.require_at_least(0.1), Err(ModelError::AudioTooShort { .. })));
        // Silence is valid input.
        assert!(Waveform::from_samples_16k(vec![0.0; 16_000]).unwrap().require_at_least(0.1).is_ok());
    }

    /// Offset of the data chunk's length field in a hound-written WAV.
    fn data_len_at(bytes: &[u8]) -> usize {
        bytes.windows(4).position(|w| w == b"data").expect("data chunk") + 4
    }

    #[test]
    fn limits_name_the_cap_and_the_value() {
        let spec = |rate| hound::WavSpec {
            channels: 1,
            sample_rate: rate,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        // 16 samples declared at 1 Hz are not 16 s of speech.
        let one_hz = wav_bytes(spec(1), |w| (0..16).for_each(|_| w.write_sample(100i16).unwrap()));
        assert!(matches!(
            decode_wav(std::io::Cursor::new(one_hz)),
            Err(ModelError::SampleRateOutOfRange { rate: 1, min: 4_000, max: 384_000 })
        ));
        let fast = wav_bytes(spec(768_000), |w| (0..16).for_each(|_| w.write_sample(100i16).unwrap()));
        assert!(matches!(
            decode_wav(std::io::Cursor::new(fast)),
            Err(ModelError::SampleRateOutOfRange { rate: 768_000, .. })
        ));
        let second = wav_bytes(spec(16_000), |w| (0..16_000).for_each(|_| w.write_sample(100i16).unwrap()));
        let tight = AudioLimits { max_seconds: 0.5, ..AudioLimits::default() };
        match decode_wav_pcm_limited(std::io::Cursor::new(second.clone()), &tight) {
            Err(ModelError::AudioTooLong { got_seconds, max_seconds }) => {
                assert!((got_seconds - 0.5).abs() < 1e-3 && max_seconds == 0.5, "{got_seconds} {max_seconds}")
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            decode_wav_pcm(std::io::Cursor::new(second)).expect("within the default cap").interleaved.len(),
            16_000
        );
        let stereo = hound::WavSpec { channels: 2, ..spec(16_000) };
        let two = wav_bytes(stereo, |w| (0..20).for_each(|_| w.write_sample(1i16).unwrap()));
        assert!(matches!(
            decode_wav_pcm_limited(
                std::io::Cursor::new(two),
                &AudioLimits { max_channels: 1, ..AudioLimits::default() }
            ),
            Err(ModelError::ChannelCount { channels: 2, max: 1 })
        ));
        assert!(matches!(
            Waveform::from_interleaved(&[0.0; 4], 0, 16_000),
            Err(ModelError::ChannelCount { channels: 0, .. })
        ));
    }

    #[test]
    fn a_streaming_header_is_read_to_the_end_and_a_short_file_is_truncated() {
        let spec = hound::WavSpec {
            channels: 2,
            sample_rate: 22_050,
            bits_per_sample: 16,
            sample_format: hound::SampleFormat::Int,
        };
        let good = wav_bytes(spec, |w| (0..2 * 300).for_each(|i| w.write_sample((i * 7) as i16).unwrap()));
        let expected = decode_wav_pcm(std::io::Cursor::new(good.clone())).expect("good");
        // A writer that could not seek back leaves placeholder lengths in the RIFF and data headers.
        let mut streamed = good.clone();
        streamed[4..8].copy_from_slice(&0xFFFF_FFFFu32.to_le_bytes());
        let at = data_len_at(&streamed);
        streamed[at..at + 4].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
        assert_eq!(decode_wav_pcm(std::io::Cursor::new(streamed.clone())).expect("streaming header"), expected);
        // ... also when the stream stopped mid-frame: the whole frames are kept.
        streamed.truncate(streamed.len() - 3);
        assert_eq!(decode_wav_pcm(std::io::Cursor::new(streamed)).expect("cut stream").interleaved.len(), 2 * 299);
        // A real length that the data falls short of is a truncated file.
        let mut cut = good;
        cut.truncate(cut.len() - 100);
        assert!(matches!(decode_wav_pcm(std::io::Cursor::new(cut)), Err(ModelError::CorruptAudio(_))));
    }
}
