//! Readers for paired speech + motion datasets laid out as Trinity, ZEGGS and BEAT ship them
//! (one WAV and one BVH per take). Users bring the data; this only finds and labels takes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::MotionError;

/// How a dataset folder is organised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetLayout {
    /// `Audio/Recording_001.wav` beside `Motion/Recording_001.bvh` (Trinity, GENEA 2020).
    Trinity,
    /// `001_Neutral_0_x_1_0.{wav,bvh}` side by side; the style is the second field (ZEGGS).
    Zeggs,
    /// `<speaker>/<id>_<name>_<set>_<a>_<b>.{wav,bvh}` side by side (BEAT).
    Beat,
    /// Same-stem pairs with no recognised naming.
    Generic,
}

/// One take: its audio, its motion and what the layout says about who speaks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TakePair {
    /// File stem shared by both files.
    pub id: String,
    /// The speech.
    pub wav: PathBuf,
    /// The motion.
    pub bvh: PathBuf,
    /// Speaker (BEAT name, Trinity's single speaker, the parent folder otherwise).
    pub speaker: Option<String>,
    /// Style label (ZEGGS).
    pub style: Option<String>,
}

/// Everything found under a dataset root.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Dataset {
    /// Detected layout.
    pub layout: DatasetLayout,
    /// Paired takes, sorted by id.
    pub takes: Vec<TakePair>,
    /// WAV or BVH files without a partner.
    pub unpaired: Vec<PathBuf>,
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), MotionError> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| MotionError::Io { path: dir.display().to_string(), reason: e.to_string() })?;
    for entry in rd.flatten() {
        let p = entry.path();
        if p.is_dir() {
            walk(&p, out)?;
        } else if ext_is(&p, "wav") || ext_is(&p, "bvh") {
            out.push(p);
        }
    }
    Ok(())
}

fn ext_is(p: &Path, e: &str) -> bool {
    p.extension().and_then(|x| x.to_str()).is_some_and(|x| x.eq_ignore_ascii_case(e))
}

fn stem(p: &Path) -> String {
    p.file_stem().and_then(|s| s.to_str()).unwrap_or("").to_owned()
}

fn is_beat_stem(s: &str) -> bool {
    let f: Vec<&str> = s.split('_').collect();
    f.len() == 5
        && f[0].chars().all(|c| c.is_ascii_digit())
        && f[1].chars().all(char::is_alphabetic)
        && f[2..].iter().all(|x| x.chars().all(|c| c.is_ascii_digit()))
}

fn is_zeggs_stem(s: &str) -> bool {
    let f: Vec<&str> = s.split('_').collect();
    f.len() >= 3 && f[0].len() == 3 && f[0].chars().all(|c| c.is_ascii_digit()) && f[1].chars().all(char::is_alphabetic)
}

/// Finds every WAV/BVH pair under `root` and labels it.
pub fn scan_dataset(root: &Path) -> Result<Dataset, MotionError> {
    let mut files = Vec::new();
    walk(root, &mut files)?;
    if files.is_empty() {
        return Err(MotionError::Empty(format!("no WAV or BVH file under {}", root.display())));
    }
    // Key: (folder, stem); Trinity's Audio/ and Motion/ folders share the key of their parent.
    let key = |p: &Path| -> (PathBuf, String) {
        let dir = p.parent().unwrap_or(Path::new("")).to_path_buf();
        let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("").to_ascii_lowercase();
        let dir = if ["audio", "motion", "wav", "bvh"].contains(&name.as_str()) {
            dir.parent().unwrap_or(Path::new("")).to_path_buf()
        } else {
            dir
        };
        (dir, stem(p))
    };
    let mut map: BTreeMap<(PathBuf, String), (Option<PathBuf>, Option<PathBuf>)> = BTreeMap::new();
    for f in files {
        let slot = map.entry(key(&f)).or_default();
        if ext_is(&f, "wav") { slot.0 = Some(f) } else { slot.1 = Some(f) }
    }
    let mut takes = Vec::new();
    let mut unpaired = Vec::new();
    for ((_, id), (wav, bvh)) in map {
        match (wav, bvh) {
            (Some(wav), Some(bvh)) => takes.push(TakePair { id, wav, bvh, speaker: None, style: None }),
            (Some(p), None) | (None, Some(p)) => unpaired.push(p),
            (None, None) => {}
        }
    }
    if takes.is_empty() {
        return Err(MotionError::Empty(format!("no WAV file under {} has a BVH of the same name", root.display())));
    }
    let split_dirs = takes.iter().all(|t| t.wav.parent() != t.bvh.parent());
    let layout = if split_dirs {
        DatasetLayout::Trinity
    } else if takes.iter().all(|t| is_beat_stem(&t.id)) {
        DatasetLayout::Beat
    } else if takes.iter().all(|t| is_zeggs_stem(&t.id)) {
        DatasetLayout::Zeggs
    } else {
        DatasetLayout::Generic
    };
    for t in &mut takes {
        let fields: Vec<&str> = t.id.split('_').collect();
        let folder = t.wav.parent().and_then(|p| p.file_name()).and_then(|n| n.to_str()).map(str::to_owned);
        match layout {
            DatasetLayout::Beat => t.speaker = fields.get(1).map(|s| (*s).to_owned()),
            DatasetLayout::Zeggs => t.style = fields.get(1).map(|s| (*s).to_owned()),
            DatasetLayout::Trinity => t.speaker = Some("trinity".into()),
            DatasetLayout::Generic => t.speaker = folder,
        }
    }
    takes.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(Dataset { layout, takes, unpaired })
}
