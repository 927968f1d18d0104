//! What a bake reads (a folder of WAVs, or a CSV / JSON list of lines) and what it writes (one
//! `manifest.json` for the whole bake, or one per shard).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use persona_gestor_motion::cue::Cue;

use super::BakeError;

pub use persona_gestor_motion::bake::{BakeInfo, BakeManifest, BakedLine, LineFiles, SCHEMA_VERSION};

/// One line to bake, as the input names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineSpec {
    /// The WAV file, relative to the input folder or the manifest's folder (or absolute).
    pub path: PathBuf,
    /// Who says it (free text, kept in the manifest).
    #[serde(default)]
    pub speaker: Option<String>,
    /// Noise seed (default: derived from the line's id).
    #[serde(default)]
    pub seed: Option<u64>,
    /// DDIM steps (default: the bake's).
    #[serde(default)]
    pub steps: Option<usize>,
    /// Persona label (free text, kept in the manifest).
    #[serde(default)]
    pub persona: Option<String>,
    /// Script cues, after those of the `LINE.cues.json` beside the WAV (in a CSV: a `cues`
    /// column of the command line's forms separated by `;`, e.g. `point@1.2:right;nod@w3`,
    /// quoted when a target holds commas).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cues: Vec<Cue>,
}

/// The lines of a folder (every `.wav` below it, sorted) or of a manifest (`.csv` with a header
/// naming `path` and any of `speaker`, `seed`, `steps`, `persona`; or `.json`: an array of
/// objects with those fields). Paths come back absolute-or-relative to `base`, with `base`.
pub fn read_input(input: &Path) -> Result<(PathBuf, Vec<LineSpec>), BakeError> {
    let io = |e: std::io::Error| BakeError::Input(format!("{}: {e}", input.display()));
    if input.is_dir() {
        let mut found = Vec::new();
        let mut stack = vec![input.to_path_buf()];
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).map_err(io)? {
                let p = entry.map_err(io)?.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("wav")) {
                    found.push(p.strip_prefix(input).unwrap_or(&p).to_path_buf());
                }
            }
        }
        found.sort();
        return Ok((
            input.to_path_buf(),
            found
                .into_iter()
                .map(|path| LineSpec { path, speaker: None, seed: None, steps: None, persona: None, cues: Vec::new() })
                .collect(),
        ));
    }
    let base = input.parent().map_or_else(PathBuf::new, Path::to_path_buf);
    let text = std::fs::read_to_string(input).map_err(io)?;
    let lines = match input.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("json") => serde_json::from_str::<Vec<LineSpec>>(&text)
            .map_err(|e| BakeError::Input(format!("{}: {e}", input.display())))?,
        Some("csv") => parse_csv(&text).map_err(|e| BakeError::Input(format!("{}: {e}", input.display())))?,
        _ => {
            return Err(BakeError::Input(format!(
                "{}: not a folder, a .csv or a .json list of lines",
                input.display()
            )));
        }
    };
    if lines.is_empty() {
        return Err(BakeError::Input(format!("{}: no lines", input.display())));
    }
    Ok((base, lines))
}

/// A header row, then one line per row; fields split on commas (no quoting needed for paths
/// without commas; a field in double quotes may hold them).
fn parse_csv(text: &str) -> Result<Vec<LineSpec>, String> {
    let mut rows = text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#'));
    let header: Vec<String> =
        split_csv(rows.next().ok_or("empty file")?).into_iter().map(|h| h.to_ascii_lowercase()).collect();
    let col = |name: &str| header.iter().position(|h| h == name);
    let path = col("path").ok_or("the header has no `path` column")?;
    let (speaker, seed, steps, persona, cues) =
        (col("speaker"), col("seed"), col("steps"), col("persona"), col("cues"));
    rows.enumerate()
        .map(|(i, row)| {
            let f = split_csv(row);
            let get =
                |c: Option<usize>| c.and_then(|c| f.get(c)).map(|s| s.trim().to_owned()).filter(|s| !s.is_empty());
            let num = |c: Option<usize>, what: &str| {
                get(c).map(|v| v.parse::<u64>().map_err(|e| format!("row {}: {what} `{v}`: {e}", i + 2))).transpose()
            };
            Ok(LineSpec {
                path: get(Some(path)).ok_or_else(|| format!("row {}: empty path", i + 2))?.into(),
                speaker: get(speaker),
                seed: num(seed, "seed")?,
                steps: num(steps, "steps")?.map(|s| s as usize),
                persona: get(persona),
                cues: get(cues)
                    .map(|c| {
                        c.split(';')
                            .map(str::trim)
                            .filter(|s| !s.is_empty())
                            .map(|s| Cue::parse(s).map_err(|e| format!("row {}: {e}", i + 2)))
                            .collect::<Result<Vec<_>, _>>()
                    })
                    .transpose()?
                    .unwrap_or_default(),
            })
        })
        .collect()
}

fn split_csv(row: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    for ch in row.chars() {
        match ch {
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            c => cur.push(c),
        }
    }
    out.push(cur);
    out
}

/// Reads and checks a manifest file.
pub fn load(path: &Path) -> Result<BakeManifest, BakeError> {
    let text = std::fs::read_to_string(path).map_err(|e| BakeError::Input(format!("{}: {e}", path.display())))?;
    BakeManifest::from_json(&text).map_err(|e| BakeError::Input(format!("{}: {e}", path.display())))
}

/// Writes a manifest file.
pub fn save(m: &BakeManifest, path: &Path) -> Result<(), BakeError> {
    std::fs::write(path, m.to_json()).map_err(|e| BakeError::Output(format!("{}: {e}", path.display())))
}
