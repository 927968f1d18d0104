//! The bake manifest: what `persona-gestor bake` writes and the plugin's gesture library
//! reads (one `manifest.json` per bake, or one per shard).

use serde::{Deserialize, Serialize};

/// Version of the manifest layout; a reader refuses other versions.
pub const SCHEMA_VERSION: u32 = 1;

/// Shard `index` of `count` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// Which one.
    pub index: usize,
    /// How many.
    pub count: usize,
}

impl Shard {
    /// The whole bake as one shard.
    pub const WHOLE: Self = Self { index: 0, count: 1 };

    /// `INDEX/COUNT`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let bad = || format!("shard `{text}`: expected INDEX/COUNT with INDEX < COUNT, e.g. 0/4");
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        Self::new(index, count).ok_or_else(bad)
    }

    fn new(index: usize, count: usize) -> Option<Self> {
        (count > 0 && index < count).then_some(Self { index, count })
    }

    /// From the environment of a cluster job, if the process runs in one.
    pub fn from_env(var: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, String> {
        let num = |name: &str| -> Result<Option<usize>, String> {
            var(name)
                .map(|v| v.trim().parse::<usize>().map_err(|_| format!("{name}=`{v}` is not a number")))
                .transpose()
        };
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num("PERSONA_GESTOR_SHARDS")?.ok_or_else(|| {
                "JOB_COMPLETION_INDEX is set: set PERSONA_GESTOR_SHARDS to the Job's completions".to_owned()
            })?;
            return Self::new(index, count).map(Some).ok_or_else(|| format!("Indexed Job shard {index} of {count}"));
        }
        if let (Some(id), Some(count)) = (num("SLURM_ARRAY_TASK_ID")?, num("SLURM_ARRAY_TASK_COUNT")?) {
            // A stepped array (`--array=0-6:2`) numbers its tasks min, min + step, …: the shard is
            // the task's place in that sequence, not its distance from min. A list of ids
            // (`--array=1,4,5`: Slurm gives step 1 and max 5) forms no such sequence; every task
            // refuses it (its max is off the grid), so no shard is baked twice or lost silently.
            const FIX: &str = "give the array as a range (e.g. --array=0-7 or 0-14:2), or pass --shard INDEX/COUNT";
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let step = num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1).max(1);
            if let Some(max) = num("SLURM_ARRAY_TASK_MAX")? {
                let last = count.checked_sub(1).and_then(|n| n.checked_mul(step)).and_then(|n| n.checked_add(min));
                if last != Some(max) {
                    return Err(format!(
                        "Slurm array of {count} tasks from {min} to {max} is not a range of step {step}: {FIX}"
                    ));
                }
            }
            let offset =
                id.checked_sub(min).ok_or_else(|| format!("Slurm task {id} below its array's minimum {min}"))?;
            if offset % step != 0 {
                return Err(format!("Slurm task {id} is not on its array's grid (min {min}, step {step}): {FIX}"));
            }
            let index = offset / step;
            return Self::new(index, count).map(Some).ok_or_else(|| {
                format!("Slurm task {id} would be shard {index} of {count} (min {min}, step {step}): {FIX}")
            });
        }
        Ok(None)
    }

    /// The manifest file of this shard, in the bake's output folder.
    pub fn manifest_name(&self) -> String {
        format!("manifest.shard-{}-of-{}.json", self.index, self.count)
    }
}

/// The files of one baked line, relative to the bake's output folder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LineFiles {
    /// Skeleton + one animation.
    pub glb: String,
    /// The same motion as BVH.
    pub bvh: String,
    /// The normalised features, one frame per row (with `--csv`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub csv: Option<String>,
}

/// One baked line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BakedLine {
    /// Stable id: the source path without its extension.
    pub id: String,
    /// The WAV, relative to the bake's asset root (what a game loads it as).
    pub source: String,
    /// Speaker, as the input named it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speaker: Option<String>,
    /// Persona, as the input named it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub persona: Option<String>,
    /// Noise seed used.
    pub seed: u64,
    /// DDIM steps used.
    pub steps: usize,
    /// Frames and their rate.
    pub frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// Seconds of motion.
    pub duration: f64,
    /// Hash of everything that decides the clip.
    pub key: String,
    /// The files written.
    pub files: LineFiles,
}

/// The model and settings a bake used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BakeInfo {
    /// The checkpoint, as named on the command line.
    pub checkpoint: String,
    /// BLAKE3 of its weights.
    pub checkpoint_hash: String,
    /// BLAKE3 of its motion pipeline file.
    pub pipeline_hash: String,
    /// DDIM η.
    pub eta: f64,
    /// Savitzky–Golay post-filter (window, order), if any.
    pub smoothing: Option<(usize, usize)>,
}

/// A bake's manifest (`manifest.json`, or one shard's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BakeManifest {
    /// [`SCHEMA_VERSION`].
    pub schema: u32,
    /// Model and settings.
    pub bake: BakeInfo,
    /// Which shard wrote it (`None`: a whole bake or a merge).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    /// The id of every line of the bake, sorted (so that a merge can tell what is missing).
    pub expected: Vec<String>,
    /// The lines this manifest holds, by id.
    pub lines: Vec<BakedLine>,
}

impl BakeManifest {
    /// Parses and checks a manifest.
    pub fn from_json(text: &str) -> Result<Self, String> {
        crate::error::check_json_size("bake manifest", text).map_err(|e| e.to_string())?;
        let m: Self = serde_json::from_str(text).map_err(|e| e.to_string())?;
        if m.schema != SCHEMA_VERSION {
            return Err(format!("schema {} (this build reads {SCHEMA_VERSION})", m.schema));
        }
        Ok(m)
    }

    /// Pretty JSON, deterministic: no timestamps, lines sorted by id.
    pub fn to_json(&self) -> String {
        let mut m = self.clone();
        m.lines.sort_by(|a, b| a.id.cmp(&b.id));
        serde_json::to_string_pretty(&m).unwrap_or_default() + "\n"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_come_from_cluster_environments() {
        assert_eq!(Shard::parse("2/5").expect("ok"), Shard { index: 2, count: 5 });
        assert!(Shard::parse("5/5").is_err() && Shard::parse("x").is_err() && Shard::parse("1/0").is_err());
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| (*v).to_owned())
        };
        assert_eq!(
            Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "3"), ("PERSONA_GESTOR_SHARDS", "4")])).expect("k8s"),
            Some(Shard { index: 3, count: 4 })
        );
        assert!(Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "3")])).is_err(), "the count is needed");
        assert_eq!(
            Shard::from_env(env(&[
                ("SLURM_ARRAY_TASK_ID", "11"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
                ("SLURM_ARRAY_TASK_MIN", "10")
            ]))
            .expect("slurm"),
            Some(Shard { index: 1, count: 4 })
        );
        assert_eq!(Shard::from_env(env(&[])).expect("none"), None);
    }

    /// What each task of an array gets, from the variables Slurm sets (its max: the last id).
    fn slurm_shards(ids: &[usize], min: usize, step: Option<usize>) -> Vec<Result<Option<Shard>, String>> {
        let count = ids.len().to_string();
        let max = ids.iter().max().map(|m| m.to_string());
        ids.iter()
            .map(|id| {
                let id = id.to_string();
                let (min, step) = (min.to_string(), step.map(|s| s.to_string()));
                Shard::from_env(|k: &str| match k {
                    "SLURM_ARRAY_TASK_ID" => Some(id.clone()),
                    "SLURM_ARRAY_TASK_COUNT" => Some(count.clone()),
                    "SLURM_ARRAY_TASK_MIN" => Some(min.clone()),
                    "SLURM_ARRAY_TASK_MAX" => max.clone(),
                    "SLURM_ARRAY_TASK_STEP" => step.clone(),
                    _ => None,
                })
            })
            .collect()
    }

    #[test]
    fn a_stepped_slurm_array_covers_every_shard_once() {
        // --array=0-2:2 (tasks 0 and 2), 0-6:2, 3-15:4, and a plain 0-1.
        for (ids, min, step) in [
            (vec![0, 2], 0, Some(2)),
            (vec![0, 2, 4, 6], 0, Some(2)),
            (vec![3, 7, 11, 15], 3, Some(4)),
            (vec![0, 1], 0, Some(1)),
            (vec![5, 6, 7], 5, None),
        ] {
            let shards: Vec<Shard> =
                slurm_shards(&ids, min, step).into_iter().map(|s| s.expect("valid").expect("in an array")).collect();
            let indices: Vec<usize> = shards.iter().map(|s| s.index).collect();
            assert_eq!(indices, (0..ids.len()).collect::<Vec<_>>(), "{ids:?} min {min} step {step:?}");
            assert!(shards.iter().all(|s| s.count == ids.len()));
        }
    }

    #[test]
    fn an_irregular_slurm_array_is_refused_by_every_task() {
        // What Slurm 22.05 sets for --array=1,4,5 and 1,3,5 (min 1, step 1, max 5, count 3) and
        // for 0-4:2,7 (step 2, count 4, max 7): no task bakes, so nothing is half done.
        for (ids, min, step) in
            [(vec![1, 4, 5], 1, Some(1)), (vec![1, 3, 5], 1, Some(1)), (vec![0, 2, 4, 7], 0, Some(2))]
        {
            for out in slurm_shards(&ids, min, step) {
                let err = out.expect_err("refused");
                assert!(err.contains("--shard") && !err.contains("  "), "{err}");
            }
        }
        // Without a max (older Slurm), ids past the count or off the grid are still refused.
        let no_max = |id: &str, step: &str| {
            Shard::from_env(|k: &str| match k {
                "SLURM_ARRAY_TASK_ID" => Some(id.to_owned()),
                "SLURM_ARRAY_TASK_COUNT" => Some("3".to_owned()),
                "SLURM_ARRAY_TASK_MIN" => Some("0".to_owned()),
                "SLURM_ARRAY_TASK_STEP" => Some(step.to_owned()),
                _ => None,
            })
        };
        assert_eq!(no_max("4", "2"), Ok(Some(Shard { index: 2, count: 3 })));
        assert!(no_max("9", "1").is_err() && no_max("3", "2").is_err());
    }
}
