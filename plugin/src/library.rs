//! Baked gestures: a [`GestureLibrary`] asset loads a bake's `manifest.json` (written by
//! `persona-gestor bake`) and every clip it lists. A request whose line has a baked clip plays
//! it as soon as its audio is loaded, with no generation, through the same playback path as a
//! generated line; lines without one are generated live.

use std::collections::HashMap;
use std::sync::Arc;

use bevy::asset::io::Reader;
use bevy::asset::{AssetLoader, LoadContext};
use bevy::prelude::*;
use persona_gestor_motion::bake::BakeManifest;
use persona_gestor_motion::{Bvh, MotionClip};

use crate::error::GestureError;

/// The clips of a bake, by the asset path of each line's audio.
#[derive(Asset, TypePath, Debug, Clone, Default)]
pub struct GestureLibrary {
    clips: HashMap<String, Arc<MotionClip>>,
}

impl GestureLibrary {
    /// A library made in code: each clip under the asset path its line's audio is loaded from
    /// (`"lines/greeting.wav"`), as a bake's manifest lists them. Add it to
    /// `Assets<GestureLibrary>` and its handle to [`GestureLibraries`].
    pub fn from_clips(clips: impl IntoIterator<Item = (String, MotionClip)>) -> Self {
        Self { clips: clips.into_iter().map(|(source, clip)| (source, Arc::new(clip))).collect() }
    }

    /// The baked clip of a line, by the asset path its audio is loaded from.
    pub fn get(&self, source: &str) -> Option<&Arc<MotionClip>> {
        self.clips.get(source)
    }

    /// Lines in the library.
    pub fn len(&self) -> usize {
        self.clips.len()
    }

    /// Whether it holds no line.
    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }
}

/// Loads a bake manifest as a [`GestureLibrary`], reading each line's BVH beside it.
///
/// Any path loaded as a `GestureLibrary` (`server.load::<GestureLibrary>("bake/manifest.json")`,
/// what [`with_library`](crate::PersonaGestorPlugins::with_library) does) comes here: Bevy picks
/// the loader by the asset type. Its extension is the specific `gestures.json`, not `json`, so
/// an untyped load of a game's own `.json` files never reaches it.
#[derive(Debug, Default, TypePath)]
pub struct GestureLibraryLoader;

impl AssetLoader for GestureLibraryLoader {
    type Asset = GestureLibrary;
    type Settings = ();
    type Error = GestureError;

    async fn load(
        &self,
        reader: &mut dyn Reader,
        _settings: &(),
        load_context: &mut LoadContext<'_>,
    ) -> Result<GestureLibrary, GestureError> {
        let bad = |what: String| GestureError::AssetFailed(what);
        let mut bytes = Vec::new();
        reader.read_to_end(&mut bytes).await.map_err(|e| bad(e.to_string()))?;
        let text = String::from_utf8(bytes).map_err(|e| bad(e.to_string()))?;
        let manifest = BakeManifest::from_json(&text).map_err(|e| bad(format!("bake manifest: {e}")))?;
        let dir = load_context.path().parent().map(|p| p.path().to_path_buf()).unwrap_or_default();
        let mut clips = HashMap::new();
        for line in &manifest.lines {
            let path = dir.join(&line.files.bvh);
            let bytes = load_context
                .read_asset_bytes(path.clone())
                .await
                .map_err(|e| bad(format!("{}: {e}", path.display())))?;
            let text = String::from_utf8(bytes).map_err(|e| bad(format!("{}: {e}", path.display())))?;
            let bvh = Bvh::parse(&text).map_err(|e| bad(format!("{}: {e}", path.display())))?;
            let poses = bvh.poses();
            let clip = MotionClip::from_poses(bvh.skeleton.clone(), &poses, bvh.fps());
            clips.insert(line.source.clone(), Arc::new(clip));
        }
        Ok(GestureLibrary { clips })
    }

    fn extensions(&self) -> &[&str] {
        &["gestures.json"]
    }
}

/// The libraries requests look in (the plugin loads those named in its options; add your own
/// handles at any time).
#[derive(Resource, Debug, Clone, Default)]
pub struct GestureLibraries(pub Vec<Handle<GestureLibrary>>);

impl GestureLibraries {
    /// The baked clip for audio at `source`, if a loaded library has one.
    pub fn find(&self, libraries: &Assets<GestureLibrary>, source: &str) -> Option<Arc<MotionClip>> {
        self.0.iter().filter_map(|h| libraries.get(h)).find_map(|l| l.get(source).cloned())
    }
}
