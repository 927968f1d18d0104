//! Voices beyond the six personas' own: a pool of speech synthesisers (espeak-ng voices and
//! variants in many languages, festival, flite, pico), each assigned to the persona whose
//! gestures it is animated with, so that a network learns gesture timing from speech it did not
//! hear in one voice only.
//!
//! A pool is a CSV file (`name,engine,persona`, `#` starts a comment), one voice a row. The
//! engine column says how to make speech:
//!
//! | engine | speaks with |
//! | --- | --- |
//! | `espeak:VOICE[:PITCH[:RATE]]` | `espeak-ng -v VOICE -p PITCH -s RATE` (pitch 0–99, words a minute) |
//! | `festival:VOICE` | `text2wave -eval '(VOICE)'` (e.g. `voice_kal_diphone`) |
//! | `flite:VOICE` | `flite -voice VOICE` (`kal16`, `rms`, …) |
//! | `pico:LANG` | `pico2wave -l LANG` (`en-GB`, `de-DE`, …) |
//!
//! Split voices by speaker between training and evaluation: `assets/train/voices.csv` holds
//! none of the speakers of the real-voice evaluation (`assets/eval/voices.csv`).

use std::path::Path;
use std::process::{Command, Stdio};

use persona_gestor_model::ModelError;

use super::personas::PERSONAS;

/// How a voice makes speech.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Engine {
    /// espeak-ng: a voice (`en-us+f3`), pitch 0–99 and words per minute.
    Espeak {
        /// `-v`.
        voice: String,
        /// `-p`.
        pitch: u32,
        /// `-s`.
        rate: u32,
    },
    /// festival's `text2wave` with a voice function, e.g. `voice_kal_diphone`.
    Festival(String),
    /// flite with a built-in voice, e.g. `rms`.
    Flite(String),
    /// SVOX pico (`pico2wave`) in a language, e.g. `en-GB`.
    Pico(String),
}

/// One voice of a pool.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Voice {
    /// Its name (in file names and logs).
    pub name: String,
    /// How it speaks.
    pub engine: Engine,
    /// Index into [`PERSONAS`] of the persona it is animated as.
    pub persona: usize,
}

fn bad(msg: String) -> ModelError {
    ModelError::InvalidInput(msg)
}

impl Engine {
    /// Parses an engine column (see the module docs).
    pub fn parse(spec: &str) -> Result<Self, ModelError> {
        let (kind, rest) =
            spec.split_once(':').ok_or_else(|| bad(format!("voice engine `{spec}` is not KIND:VOICE")))?;
        let rest = rest.trim();
        if rest.is_empty() || rest.contains(['\'', '"', '(', ')']) {
            return Err(bad(format!("voice engine `{spec}` names no usable voice")));
        }
        Ok(match kind.trim() {
            "espeak" => {
                let mut parts = rest.split(':');
                let voice = parts.next().unwrap_or_default().to_owned();
                let num =
                    |p: Option<&str>, default: u32, max: u32| -> Result<u32, ModelError> {
                        match p {
                            None => Ok(default),
                            Some(v) => v.parse::<u32>().ok().filter(|&n| n <= max).ok_or_else(|| {
                                bad(format!("voice engine `{spec}`: `{v}` is not a number up to {max}"))
                            }),
                        }
                    };
                let pitch = num(parts.next(), 50, 99)?;
                let rate = num(parts.next(), 160, 450)?;
                if parts.next().is_some() {
                    return Err(bad(format!("voice engine `{spec}` has more than VOICE:PITCH:RATE")));
                }
                Self::Espeak { voice, pitch, rate }
            }
            "festival" => Self::Festival(rest.to_owned()),
            "flite" => Self::Flite(rest.to_owned()),
            "pico" => Self::Pico(rest.to_owned()),
            other => return Err(bad(format!("unknown voice engine `{other}` (espeak, festival, flite, pico)"))),
        })
    }

    /// Speaks `text` into the WAV file `wav` (any rate the engine writes).
    pub fn speak(&self, text: &str, wav: &Path) -> Result<(), ModelError> {
        let (program, package) = match self {
            Self::Espeak { .. } => ("espeak-ng", "espeak-ng"),
            Self::Festival(_) => ("text2wave", "festival and the voice's festvox package"),
            Self::Flite(_) => ("flite", "flite"),
            Self::Pico(_) => ("pico2wave", "libttspico-utils"),
        };
        let mut cmd = Command::new(program);
        let mut stdin = None;
        match self {
            Self::Espeak { voice, pitch, rate } => {
                cmd.args(["-v", voice, "-p", &pitch.to_string(), "-s", &rate.to_string(), "-w"]).arg(wav).arg(text);
            }
            Self::Festival(voice) => {
                cmd.args(["-eval", &format!("({voice})"), "-o"]).arg(wav);
                stdin = Some(text);
            }
            Self::Flite(voice) => {
                cmd.args(["-voice", voice, "-t", text, "-o"]).arg(wav);
            }
            Self::Pico(lang) => {
                cmd.args(["-l", lang, "-w"]).arg(wav).arg(text);
            }
        }
        cmd.stdout(Stdio::null()).stderr(Stdio::piped()).stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        });
        let mut child =
            cmd.spawn().map_err(|e| bad(format!("{program} could not run ({e}); install {package} (apt-get)")))?;
        if let (Some(text), Some(mut pipe)) = (stdin, child.stdin.take()) {
            use std::io::Write;
            pipe.write_all(text.as_bytes()).map_err(|e| bad(format!("{program}: {e}")))?;
        }
        let out = child.wait_with_output().map_err(|e| bad(format!("{program}: {e}")))?;
        let written = std::fs::metadata(wav).map(|m| m.len() > 44).unwrap_or(false);
        if out.status.success() && written {
            Ok(())
        } else {
            let err = String::from_utf8_lossy(&out.stderr);
            Err(bad(format!("{program} ({self:?}) failed on {text:?}: {}", err.trim())))
        }
    }
}

/// Reads a pool file (see the module docs): every row's engine parsed and persona known.
pub fn read_pool(path: &Path) -> Result<Vec<Voice>, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
    parse_pool(&text).map_err(|e| bad(format!("{}: {e}", path.display())))
}

/// Parses the text of a pool file.
pub fn parse_pool(text: &str) -> Result<Vec<Voice>, String> {
    let mut voices = Vec::new();
    let mut header = true;
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or_default().trim();
        if line.is_empty() {
            continue;
        }
        if std::mem::take(&mut header) && line.starts_with("name,") {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let [name, engine, persona] = cols[..] else {
            return Err(format!("line {}: `{line}` is not name,engine,persona", n + 1));
        };
        let persona = PERSONAS
            .iter()
            .position(|p| p.name == persona)
            .ok_or_else(|| format!("line {}: no persona `{persona}`", n + 1))?;
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
            return Err(format!("line {}: a voice name is letters, digits and `-`, not `{name}`", n + 1));
        }
        if voices.iter().any(|v: &Voice| v.name == name) {
            return Err(format!("line {}: voice `{name}` is listed twice", n + 1));
        }
        let engine = Engine::parse(engine).map_err(|e| format!("line {}: {e}", n + 1))?;
        voices.push(Voice { name: name.to_owned(), engine, persona });
    }
    if voices.is_empty() {
        return Err("lists no voice".into());
    }
    Ok(voices)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pools_parse_and_refuse_what_they_cannot_speak() {
        let pool = parse_pool(
            "# a comment first\nname,engine,persona\n# a comment\nes-m3,espeak:es+m3:45:150,bram\nkal,festival:voice_kal_diphone,odo # inline\nrms,flite:rms,tomas\ngb,pico:en-GB,lena\nplain,espeak:en-us,mira\n",
        )
        .expect("pool");
        assert_eq!(pool.len(), 5);
        assert_eq!(pool[0].engine, Engine::Espeak { voice: "es+m3".into(), pitch: 45, rate: 150 });
        assert_eq!(pool[1].engine, Engine::Festival("voice_kal_diphone".into()));
        assert_eq!(pool[1].persona, 2);
        assert_eq!(pool[4].engine, Engine::Espeak { voice: "en-us".into(), pitch: 50, rate: 160 });
        for (text, why) in [
            ("a,espeak:en:100,mira", "not a number up to 99"),
            ("a,espeak,mira", "not KIND:VOICE"),
            ("a,say:hello,mira", "unknown voice engine"),
            ("a,festival:(voice_x),mira", "names no usable voice"),
            ("a,flite:rms,nobody", "no persona"),
            ("a b,flite:rms,mira", "letters, digits"),
            ("a,flite:rms,mira\na,flite:kal16,mira", "listed twice"),
            ("a,flite:rms", "not name,engine,persona"),
            ("# nothing\n", "lists no voice"),
        ] {
            let e = parse_pool(text).expect_err(text);
            assert!(e.contains(why), "{text}: {e}");
        }
    }
}
