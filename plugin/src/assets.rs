//! The plugin's assets: dialogue WAVs ([`DialogueClip`]), checkpoints of ours
//! ([`GestureCheckpoint`]) and bakes ([`GestureLibrary`]), and the bakes to load at start-up.

use bevy::prelude::*;

use crate::checkpoint::{GestureCheckpoint, GestureCheckpointLoader};
use crate::dialogue::{DialogueClip, DialogueClipLoader};
use crate::library::{GestureLibraries, GestureLibrary, GestureLibraryLoader};

/// Registers the asset types and loaders of dialogue WAVs ([`DialogueClip`], `.wav`),
/// checkpoints ([`GestureCheckpoint`], `.safetensors`) and bake manifests ([`GestureLibrary`]:
/// loaded by type from any path, and untyped as `.gestures.json`, so a game's own `.json` loader
/// keeps its files), and loads the bake manifests listed in [`libraries`](Self::libraries) into the
/// [`GestureLibraries`] resource at `Startup`. Needs `AssetPlugin` (in `DefaultPlugins`),
/// added before it; without one it registers nothing.
///
/// Disabled (or without `AssetPlugin`), lines come as `DialogueLine::ready` or `samples`
/// only, `EngineSource::Asset` fails to load, and no library is loaded, so every line is
/// generated; a game that registers its own loaders for these types can disable it.
#[derive(Debug, Clone, Default)]
pub struct GestureAssetsPlugin {
    /// Bake manifests (asset paths) whose clips play instead of generating their lines.
    pub libraries: Vec<String>,
}

impl Plugin for GestureAssetsPlugin {
    fn build(&self, app: &mut App) {
        app.init_resource::<GestureLibraries>();
        // Without AssetPlugin (tests, servers) lines come as DialogueLine::ready or samples.
        if app.world().contains_resource::<AssetServer>() {
            app.init_asset::<DialogueClip>()
                .register_asset_loader(DialogueClipLoader)
                .init_asset::<GestureCheckpoint>()
                .register_asset_loader(GestureCheckpointLoader)
                .init_asset::<GestureLibrary>()
                .register_asset_loader(GestureLibraryLoader)
                .insert_resource(LibraryPaths(self.libraries.clone()))
                .add_systems(Startup, load_libraries);
        }
    }

    fn finish(&self, app: &mut App) {
        if !app.is_plugin_added::<AssetPlugin>() {
            log::info!(
                "GestureAssetsPlugin: no AssetPlugin, so dialogue clips and glTF characters cannot load; send DialogueLine::ready or samples"
            );
        }
    }
}

/// Paths of libraries to load at start-up (from the plugin's options).
#[derive(Resource, Debug, Clone, Default)]
struct LibraryPaths(pub Vec<String>);

/// Starts loading the libraries named in the plugin's options.
fn load_libraries(
    paths: Option<Res<LibraryPaths>>,
    server: Option<Res<AssetServer>>,
    mut libraries: ResMut<GestureLibraries>,
) {
    let (Some(paths), Some(server)) = (paths, server) else { return };
    libraries.0.extend(paths.0.iter().map(|p| server.load::<GestureLibrary>(p.clone())));
}
