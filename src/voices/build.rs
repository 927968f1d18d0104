//! Building a real-voice set from its sources: each recording padded with its own room tone
//! (so there is silence to settle in), the repository's espeak-ng lines padded with digital
//! silence, and for the sources marked `degrade` their quiet, noisy, reverberant,
//! telephone-band, 8 kHz, 48 kHz stereo, long-pause and two-speaker versions, made with sox.

use std::path::{Path, PathBuf};
use std::process::Command;

use persona_gestor_model::ModelError;
use persona_gestor_model::audio::{MODEL_SAMPLE_RATE, load_wav};

use super::{SEEN_GROUP, SetClip, bad, split_csv, write_set};
use crate::augment::active_rms;
use crate::wav::write_wav;

/// One source recording (a row of `assets/eval/voices.csv`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Source {
    /// The file, relative to the fetch folder.
    pub file: PathBuf,
    /// Who speaks.
    pub speaker: String,
    /// `real`, `conversation`, `other-language` or `synthetic`.
    pub group: String,
    /// Language code.
    pub language: String,
    /// Its licence.
    pub licence: String,
    /// Where it comes from (package and path).
    pub origin: String,
    /// Whether the set gets its degraded versions.
    pub degrade: bool,
}

/// The groups a source can be in.
pub const SOURCE_GROUPS: [&str; 4] = ["real", "conversation", "other-language", "synthetic"];

/// Reads a sources list: `file,speaker,group,language,licence,origin,degrade` (`#` comments;
/// quote fields holding commas).
pub fn read_sources(path: &Path) -> Result<Vec<Source>, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
    let mut out = Vec::new();
    let mut header = true;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if std::mem::take(&mut header) && line.starts_with("file,") {
            continue;
        }
        let cols = split_csv(line);
        let [file, speaker, group, language, licence, origin, degrade] = &cols[..] else {
            return Err(bad(format!(
                "{} line {}: not file,speaker,group,language,licence,origin,degrade",
                path.display(),
                n + 1
            )));
        };
        if !SOURCE_GROUPS.contains(&group.as_str()) {
            return Err(bad(format!(
                "{} line {}: group `{group}` is not one of {SOURCE_GROUPS:?}",
                path.display(),
                n + 1
            )));
        }
        if speaker.is_empty() || speaker.contains([',', '/', ' ']) {
            return Err(bad(format!(
                "{} line {}: speaker `{speaker}` is empty or has , / or a space",
                path.display(),
                n + 1
            )));
        }
        out.push(Source {
            file: file.into(),
            speaker: speaker.clone(),
            group: group.clone(),
            language: language.clone(),
            licence: licence.clone(),
            origin: origin.clone(),
            degrade: degrade == "yes",
        });
    }
    if out.is_empty() {
        return Err(bad(format!("{} lists no source", path.display())));
    }
    Ok(out)
}

const SR: usize = MODEL_SAMPLE_RATE as usize;

/// The recording's own room tone, `len` samples of it, for its pauses: its quietest tenth of
/// 20 ms pieces (at least 20 of them), in their order, joined with 5 ms cross-fades and
/// repeated. Pieces rather than one stretch, because a gated or edited recording may have no
/// quiet stretch longer than a breath. Zeros when `x` is shorter than a second.
pub fn room_tone(x: &[f32], len: usize) -> Vec<f32> {
    let (piece, fade) = (SR / 50, SR / 200);
    if x.len() < SR || len == 0 {
        return vec![0.0; len];
    }
    let energy: Vec<f32> = x.chunks_exact(piece).map(|c| c.iter().map(|v| v * v).sum()).collect();
    let mut order: Vec<usize> = (0..energy.len()).collect();
    order.sort_by(|&a, &b| energy[a].total_cmp(&energy[b]));
    let mut quiet: Vec<usize> = order[..(energy.len() / 10).max(20).min(energy.len())].to_vec();
    quiet.sort_unstable();
    let mut out = vec![0.0f32; len];
    let mut at = 0usize;
    'fill: loop {
        for &k in &quiet {
            for (i, &v) in x[k * piece..(k + 1) * piece].iter().enumerate() {
                let j = at + i;
                if j >= len {
                    break 'fill;
                }
                let g = (i.min(piece - 1 - i) as f32 / fade as f32).min(1.0);
                out[j] += g * v;
            }
            at += piece - fade;
        }
    }
    out
}

/// `x` with `before` and `after` seconds of its room tone.
fn pad(x: &[f32], before: f64, after: f64, digital: bool) -> Vec<f32> {
    let (a, b) = ((before * SR as f64) as usize, (after * SR as f64) as usize);
    let tone = if digital { vec![0.0; a.max(b)] } else { room_tone(x, a.max(b)) };
    tone[..a].iter().chain(x).chain(&tone[..b]).copied().collect()
}

fn sox(args: &[&std::ffi::OsStr]) -> Result<(), ModelError> {
    let out = Command::new("sox")
        .args(args)
        .output()
        .map_err(|e| bad(format!("sox could not run ({e}); install it with `apt-get install sox`")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(bad(format!("sox {args:?} failed: {}", String::from_utf8_lossy(&out.stderr).trim())))
    }
}

/// A file name from a speaker and a tag: letters, digits, `-` and `_` only.
fn stem(speaker: &str, tag: &str) -> String {
    format!("{speaker}.{tag}")
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' })
        .collect()
}

/// Builds the set into `out` (see the module docs) from `sources` under `root`, with the
/// espeak-ng lines of `seen` (a folder of WAVs, e.g. `assets/lines`) as the seen-voice group;
/// writes `set.csv` and returns its clips.
pub fn build(sources: &[Source], root: &Path, seen: Option<&Path>, out: &Path) -> Result<Vec<SetClip>, ModelError> {
    let io = |p: &Path| {
        let p = p.to_owned();
        move |source| ModelError::Io { path: p.clone(), source }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    let mut clips = Vec::new();
    let mut bases: Vec<(String, String, Vec<f32>, PathBuf)> = Vec::new();
    for (k, s) in sources.iter().enumerate() {
        let wave = load_wav(root.join(&s.file))?;
        let x = wave.samples();
        let name = stem(&s.speaker, &format!("{k}"));
        let file = PathBuf::from(format!("{name}.wav"));
        // Monologues get 3 s of their room tone either side, as a line between two others
        // would; conversations have their own pauses.
        let padded = if s.group == "conversation" { x.to_vec() } else { pad(x, 3.0, 3.0, false) };
        write_wav(&out.join(&file), &padded, MODEL_SAMPLE_RATE, 1)?;
        clips.push(SetClip {
            file: file.clone(),
            speaker: s.speaker.clone(),
            group: s.group.clone(),
            clean: None,
            language: s.language.clone(),
        });
        if s.degrade {
            bases.push((s.speaker.clone(), s.language.clone(), x.to_vec(), file));
        }
    }
    if let Some(dir) = seen {
        let mut wavs: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(io(dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "wav"))
            .collect();
        wavs.sort();
        for p in wavs {
            let name = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let speaker = name.split('_').next().unwrap_or(&name).to_owned();
            let file = PathBuf::from(format!("{}.wav", stem("espeak", &name)));
            write_wav(&out.join(&file), &pad(load_wav(&p)?.samples(), 5.0, 5.0, true), MODEL_SAMPLE_RATE, 1)?;
            clips.push(SetClip { file, speaker, group: SEEN_GROUP.into(), clean: None, language: "en".into() });
        }
    }
    for (i, (speaker, language, core, clean)) in bases.iter().enumerate() {
        let src = out.join(clean);
        let mut add = |group: &str, tag: &str| {
            let file = PathBuf::from(format!("{}.wav", stem(speaker, &format!("{i}.{tag}"))));
            let path = out.join(&file);
            clips.push(SetClip {
                file,
                speaker: speaker.clone(),
                group: group.into(),
                clean: Some(clean.clone()),
                language: language.clone(),
            });
            path
        };
        let os = |s: &str| std::ffi::OsString::from(s);
        let p = add("quiet", "quiet");
        sox(&[src.as_os_str(), p.as_os_str(), &os("gain"), &os("-n"), &os("-35")])?;
        let p = add("reverberant", "reverb");
        sox(&[src.as_os_str(), p.as_os_str(), &os("reverb"), &os("70"), &os("50"), &os("100"), &os("100"), &os("10")])?;
        let p = add("telephone", "phone");
        sox(&[src.as_os_str(), &os("-r"), &os("8000"), p.as_os_str(), &os("sinc"), &os("300-3400")])?;
        let p = add("8 kHz", "8k");
        sox(&[src.as_os_str(), &os("-r"), &os("8000"), p.as_os_str()])?;
        let p = add("48 kHz stereo", "48k");
        sox(&[src.as_os_str(), &os("-r"), &os("48000"), &os("-c"), &os("2"), p.as_os_str()])?;
        // Pink noise from sox, mixed 10 dB under the speech.
        let noise_path = out.join(format!(".noise-{i}.wav"));
        let padded = load_wav(&src)?.samples().to_vec();
        let seconds = format!("{:.4}", padded.len() as f64 / SR as f64);
        sox(&[
            &os("-n"),
            &os("-r"),
            &os("16000"),
            &os("-c"),
            &os("1"),
            &os("-b"),
            &os("16"),
            noise_path.as_os_str(),
            &os("synth"),
            &os(&seconds),
            &os("pinknoise"),
        ])?;
        let noise = load_wav(&noise_path)?.samples().to_vec();
        std::fs::remove_file(&noise_path).ok();
        let g = (active_rms(core) / active_rms(&noise).max(1e-12) * 10f64.powf(-10.0 / 20.0)) as f32;
        let noisy: Vec<f32> =
            padded.iter().zip(noise.iter().chain(std::iter::repeat(&0.0))).map(|(s, n)| s + g * n).collect();
        let peak = noisy.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-9);
        let scale = if peak > 0.99 { 0.99 / peak } else { 1.0 };
        let p = add("noisy", "noisy");
        write_wav(&p, &noisy.iter().map(|v| v * scale).collect::<Vec<_>>(), MODEL_SAMPLE_RATE, 1)?;
    }
    // The padded clip twice: 6 s of its room tone between two utterances (its own clean clip:
    // twice as long as the source).
    for (i, (speaker, language, _, clean)) in bases.iter().enumerate() {
        let padded = load_wav(out.join(clean))?.samples().to_vec();
        let twice: Vec<f32> = padded.iter().chain(&padded).copied().collect();
        let file = PathBuf::from(format!("{}.wav", stem(speaker, &format!("{i}.pauses"))));
        write_wav(&out.join(&file), &twice, MODEL_SAMPLE_RATE, 1)?;
        clips.push(SetClip {
            file,
            speaker: speaker.clone(),
            group: "long pauses".into(),
            clean: None,
            language: language.clone(),
        });
    }
    // Two speakers taking turns: each base with the next base of another speaker, a second
    // of room tone between turns.
    for (i, (speaker, language, core, _)) in bases.iter().enumerate() {
        let Some((other, _, reply, _)) = bases.iter().cycle().skip(i + 1).take(bases.len()).find(|b| b.0 != *speaker)
        else {
            continue;
        };
        let gap = room_tone(core, SR);
        let talk: Vec<f32> = core.iter().chain(&gap).chain(reply).chain(&gap).chain(core).copied().collect();
        let file = PathBuf::from(format!("{}.wav", stem(&format!("{speaker}-{other}"), "turns")));
        write_wav(&out.join(&file), &pad(&talk, 3.0, 3.0, false), MODEL_SAMPLE_RATE, 1)?;
        clips.push(SetClip {
            file,
            speaker: format!("{speaker}+{other}"),
            group: "turns".into(),
            clean: None,
            language: language.clone(),
        });
    }
    write_set(out, &clips)?;
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn room_tone_is_the_quietest_stretch_and_pads_keep_the_speech() {
        // Loud for 1 s, quiet hiss for 1 s.
        let mut x: Vec<f32> = (0..SR).map(|i| 0.5 * (i as f32 * 0.05).sin()).collect();
        x.extend((0..SR).map(|i| 0.001 * (i as f32 * 1.7).sin()));
        let tone = room_tone(&x, 3 * SR);
        assert_eq!(tone.len(), 3 * SR);
        assert!(tone.iter().all(|v| v.abs() <= 0.0021), "room tone is the hiss");
        // A gated recording whose silences are all shorter than a piece of speech: its
        // quiet pieces are the gate's zeros, not the speech around them.
        let gated: Vec<f32> =
            (0..2 * SR).map(|i| if (i / 1600) % 4 == 0 { 0.0 } else { 0.3 * (i as f32 * 0.05).sin() }).collect();
        assert!(room_tone(&gated, SR).iter().all(|&v| v == 0.0));
        assert!(tone[SR..2 * SR].iter().map(|v| v.abs()).sum::<f32>() > 0.0);
        let p = pad(&x, 1.0, 0.5, false);
        assert_eq!(p.len(), x.len() + SR + SR / 2);
        assert_eq!(&p[SR..SR + x.len()], &x[..]);
        assert!(pad(&x, 1.0, 1.0, true)[..SR].iter().all(|&v| v == 0.0));
        assert!(room_tone(&x[..100], 50).iter().all(|&v| v == 0.0));
    }

    #[test]
    fn sources_parse_and_refuse_bad_rows() {
        let dir = std::env::temp_dir().join(format!("pg-sources-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("voices.csv");
        std::fs::write(
            &path,
            "# comment\nfile,speaker,group,language,licence,origin,degrade\nreal/jfk.wav,jfk,real,en,public domain,\"pywhispercpp 1.5.1, samples/jfk.wav\",yes\n",
        )
        .unwrap();
        let s = read_sources(&path).unwrap();
        assert_eq!(s.len(), 1);
        assert!(s[0].degrade && s[0].origin.contains("samples/jfk.wav"));
        std::fs::write(&path, "a.wav,x,studio,en,pd,o,no\n").unwrap();
        assert!(read_sources(&path).unwrap_err().to_string().contains("group `studio`"));
        std::fs::write(&path, "a.wav,two words,real,en,pd,o,no\n").unwrap();
        assert!(read_sources(&path).unwrap_err().to_string().contains("speaker"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
