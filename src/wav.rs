//! Writing WAV files (16-bit PCM): the corpus's takes and the real-voice evaluation set.

use std::path::Path;

use persona_gestor_model::ModelError;

/// Writes `interleaved` samples (−1…1; clipped) of `channels` channels at `rate` Hz as 16-bit
/// PCM.
pub fn write_wav(path: &Path, interleaved: &[f32], rate: u32, channels: u16) -> Result<(), ModelError> {
    let io = |e: hound::Error| ModelError::InvalidInput(format!("{}: {e}", path.display()));
    let spec =
        hound::WavSpec { channels, sample_rate: rate, bits_per_sample: 16, sample_format: hound::SampleFormat::Int };
    let mut w = hound::WavWriter::create(path, spec).map_err(io)?;
    for &s in interleaved {
        let v = if s.is_finite() { (s.clamp(-1.0, 1.0) * 32767.0).round() as i16 } else { 0 };
        w.write_sample(v).map_err(io)?;
    }
    w.finalize().map_err(io)
}
