//! The NPC dialogue scene as a web page: the bundled model runs in the page itself, in a Web
//! Worker beside the game (`remote`, `host`: this wasm started a second time there), so no
//! frame waits on generation. Where the worker cannot start, it runs on the page's thread a
//! denoising update at a time between frames (`Generation::Sliced`, the plugin's default on
//! `wasm32`). Buttons make an NPC say one of its lines; a WAV file picked or dropped on the
//! page is spoken by the NPC chosen in the panel. `web/build.sh` builds it into `web/dist/`;
//! natively, `cargo run -p persona_gestor_web` opens the same app in a window (the model on
//! the plugin's worker threads).
//!
//! What the page reports to the console, for people and for the browser test: `engine ready
//! <N> ms` (from the page's start), `first motion <N> ms` (from a request to its first
//! chunk playing), `bones moved` (once a speaking NPC's bone has left its pose), and the
//! frame times while lines generate.

use std::sync::Arc;

use bevy::asset::AssetMetaCheck;
use bevy::core_pipeline::tonemapping::Tonemapping;
use bevy::prelude::*;
use bevy::render::renderer::RenderAdapterInfo;
use bevy::render::view::Msaa;
use bevy_egui::{EguiContexts, EguiPlugin, EguiPrimaryContextPass, egui};
use bevy_persona_gestor::prelude::*;

#[cfg(target_arch = "wasm32")]
mod host;
mod page;
#[cfg(target_arch = "wasm32")]
mod remote;
#[path = "../../examples/npc_dialogue/scene.rs"]
mod scene;
// Natively only its tests use it (the worker is the page's).
#[cfg_attr(not(target_arch = "wasm32"), allow(dead_code))]
mod wire;

use scene::{Npc, Player};

#[cfg(all(target_arch = "wasm32", not(any(feature = "webgl2", feature = "webgpu"))))]
compile_error!("build the page with `--features webgl2` or `--features webgpu` (web/build.sh)");
#[cfg(all(feature = "webgl2", feature = "webgpu"))]
compile_error!("the page is built for WebGL2 or for WebGPU, not both");

fn main() -> AppExit {
    // Started again in the model's worker, where only `host`'s functions are wanted.
    #[cfg(target_arch = "wasm32")]
    if web_sys::window().is_none() {
        return AppExit::Success;
    }
    let (engine, worker) = engine();
    let mut app = App::new();
    app.add_plugins(
        DefaultPlugins
            .set(WindowPlugin {
                primary_window: Some(Window {
                    title: "Persona-Gestor: NPC dialogue".into(),
                    // The page's canvas, sized by the page.
                    canvas: Some("#scene".into()),
                    fit_canvas_to_parent: true,
                    resolution: (1280, 720).into(),
                    ..default()
                }),
                ..default()
            })
            // The server has no `.meta` files: do not ask for one per asset.
            .set(AssetPlugin { meta_check: AssetMetaCheck::Never, file_path: asset_root(), ..default() }),
    )
    .add_plugins(EguiPlugin::default())
    .add_plugins(PersonaGestorPlugins::default().with_engine(engine))
    .add_plugins(scene::NpcScene::default())
    .insert_resource(Page { smoke: page::smoke(), ..default() })
    .insert_resource(worker)
    .add_systems(Startup, announce_build)
    .add_systems(PostStartup, tonemap_without_luts)
    .add_systems(Update, lighter_on_a_cpu_renderer)
    .add_systems(Update, (fall_back_to_page, report_engine, smoke_line).chain().before(GestureSystems::Jobs))
    .add_systems(Update, (spoken_files, report_first_motion, watch_bones, frame_times))
    .add_systems(Update, jobs_began.before(GestureSystems::Jobs))
    .add_systems(Update, jobs_ended.after(GestureSystems::Jobs))
    .add_systems(EguiPrimaryContextPass, lines_panel);
    app.run()
}

/// The page's cameras tonemap with a curve that needs no lookup table: Bevy's default one
/// (TonyMcMapface) needs its LUT, and the LUTs with their KTX2 and zstd decoders are a part of
/// the download the page does without (web/Cargo.toml).
fn tonemap_without_luts(mut commands: Commands, cameras: Query<Entity, With<Camera3d>>) {
    for camera in &cameras {
        commands.entity(camera).insert(Tonemapping::SomewhatBoringDisplayTransform);
    }
}

/// In a browser without a GPU (WebGL on SwiftShader) every pixel is the CPU's: the page draws
/// without MSAA and shadow maps there (a third of its frame here). Decided once, when the
/// renderer (which starts a few frames late on the web) and the camera are both there.
fn lighter_on_a_cpu_renderer(
    mut commands: Commands,
    adapter: Option<Res<RenderAdapterInfo>>,
    cameras: Query<Entity, With<Camera3d>>,
    mut lights: Query<&mut DirectionalLight>,
    mut decided: Local<bool>,
) {
    let Some(adapter) = adapter else { return };
    if *decided || cameras.is_empty() {
        return;
    }
    *decided = true;
    // wgpu's `DeviceType` itself is not re-exported by Bevy.
    if format!("{:?}", adapter.device_type) != "Cpu" {
        return;
    }
    info!("software renderer ({}): the page draws without MSAA and shadow maps", adapter.name);
    for camera in &cameras {
        commands.entity(camera).insert(Msaa::Off);
    }
    for mut light in &mut lights {
        light.shadow_maps_enabled = false;
    }
}

/// The model's worker, where there is one.
#[derive(Resource, Clone, Default)]
struct ModelWorker(#[cfg(target_arch = "wasm32")] Option<Arc<remote::RemoteEngine>>);

impl ModelWorker {
    /// Whether lines can be asked: the worker's model is loaded (or failed: its lines fail
    /// and say why), or the page generates itself once the plugin's engine is ready.
    fn status(&self, plugin: &EngineStatus) -> EngineStatus {
        #[cfg(target_arch = "wasm32")]
        if let Some(w) = &self.0 {
            return match w.state() {
                remote::WorkerState::Loading => EngineStatus::Loading,
                remote::WorkerState::Ready { .. } => EngineStatus::Ready,
                remote::WorkerState::Unavailable(e) => EngineStatus::Failed(e),
            };
        }
        plugin.clone()
    }

    /// What the engine is, for the console.
    fn describe(&self) -> String {
        #[cfg(target_arch = "wasm32")]
        if let Some(w) = &self.0 {
            return match w.state() {
                remote::WorkerState::Ready { load_ms } => format!("in a Web Worker, loaded in {load_ms:.0} ms"),
                _ => "in a Web Worker".into(),
            };
        }
        if cfg!(target_arch = "wasm32") { "on the page's thread" } else { "on the plugin's worker threads" }.into()
    }
}

/// Which renderer this build has (for people, and the browser test).
fn announce_build() {
    info!("page: the {} build", if cfg!(feature = "webgpu") { "WebGPU" } else { "WebGL2" });
}

/// The worker failed (its script did not load, the model did not load in it, or it stopped):
/// the bundled model takes over on the page's thread, generating in slices between frames.
/// Lines asked of the worker have failed; the next ones run here. Loading the model takes
/// one long frame, once.
fn fall_back_to_page(mut commands: Commands, mut worker: ResMut<ModelWorker>, mut tried: Local<bool>) {
    #[cfg(target_arch = "wasm32")]
    if !*tried
        && let Some(w) = &worker.0
        && let remote::WorkerState::Unavailable(e) = w.state()
    {
        *tried = true;
        let options = bevy_persona_gestor::ModelOptions::default();
        match bevy_persona_gestor::ModelEngine::bundled(ComputeDevice::Cpu.device(), &options) {
            Ok(engine) => {
                warn!("the model's worker failed ({e}): the model runs on the page's thread");
                commands.insert_resource(bevy_persona_gestor::EngineHandle { engine: Arc::new(engine), threads: None });
                worker.0 = None;
            }
            // The worker's failure stands: lines fail, saying why.
            Err(load) => error!("the model's worker failed ({e}), and the model does not load here either: {load}"),
        }
    }
    #[cfg(not(target_arch = "wasm32"))]
    let _ = (&mut commands, &mut worker, &mut tried);
}

/// The page's engine: the bundled model in a Web Worker, or on the page's own thread if the
/// worker cannot start; natively, the bundled model on the plugin's threads.
fn engine() -> (EngineSource, ModelWorker) {
    #[cfg(target_arch = "wasm32")]
    match remote::RemoteEngine::spawn("./worker.js") {
        Ok(w) => {
            let w = Arc::new(w);
            return (EngineSource::Custom(w.clone()), ModelWorker(Some(w)));
        }
        Err(e) => warn!("{e}: the model runs on the page's thread"),
    }
    (EngineSource::default(), ModelWorker::default())
}

/// Where the scene's assets are: beside the page on the web, the repository's natively.
fn asset_root() -> String {
    if cfg!(target_arch = "wasm32") {
        "assets".into()
    } else {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../assets").into()
    }
}

/// The page's own state.
#[derive(Resource, Debug, Default)]
struct Page {
    smoke: bool,
    smoke_sent: bool,
    smoke_wait: u32,
    engine_reported: bool,
    /// The NPC that speaks dropped files.
    chosen: Option<Entity>,
    /// The last thing that went wrong with a dropped file.
    error: Option<String>,
    /// Bone rotations of each speaking NPC when its line was asked, and whether one moved.
    watched: Vec<(Entity, Vec<(Entity, Quat)>)>,
    moved: bool,
    /// Frame times (ms) while a line generates, since the last report.
    busy_frames: Vec<f32>,
    /// Time (ms) the plugin's jobs systems took in those frames (the slices of generation).
    busy_jobs: Vec<f32>,
    /// Recent frame times (ms) with nothing generating, for comparison.
    idle_frames: std::collections::VecDeque<f32>,
    jobs_began: Option<bevy::platform::time::Instant>,
}

fn jobs_began(mut page: ResMut<Page>) {
    page.jobs_began = Some(bevy::platform::time::Instant::now());
}

fn jobs_ended(mut page: ResMut<Page>, jobs: Res<bevy_persona_gestor::GestureJobs>) {
    if let Some(t) = page.jobs_began.take()
        && jobs.running() > 0
    {
        page.busy_jobs.push(t.elapsed().as_secs_f32() * 1e3);
    }
}

/// Mean, p99 and largest of some milliseconds.
fn summary(mut ms: Vec<f32>) -> String {
    if ms.is_empty() {
        return "none".into();
    }
    ms.sort_by(f32::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    let mean = ms.iter().sum::<f32>() / ms.len() as f32;
    format!("{} frames, mean {mean:.1} ms, p99 {:.1} ms, max {:.1} ms", ms.len(), at(0.99), at(1.0))
}

fn report_engine(status: Res<EngineStatus>, worker: Res<ModelWorker>, mut page: ResMut<Page>) {
    if page.engine_reported {
        return;
    }
    let status = worker.status(&status);
    if matches!(status, EngineStatus::Ready | EngineStatus::Failed(_)) {
        page.engine_reported = true;
        match &status {
            EngineStatus::Failed(e) => error!("engine failed: {e}"),
            _ => info!("engine ready {:.0} ms ({})", page::now_ms(), worker.describe()),
        }
    }
}

/// Frames the smoke line waits once everything it needs is loaded.
const SMOKE_SETTLE_FRAMES: u32 = 8;

/// `?smoke=1`: Mira says her first line once the engine and her line are loaded and the
/// scene has run a few frames. Ordered before the plugin's jobs, so it starts this frame.
fn smoke_line(
    mut commands: Commands,
    mut page: ResMut<Page>,
    status: Res<EngineStatus>,
    worker: Res<ModelWorker>,
    clips: Res<Assets<DialogueClip>>,
    npcs: Query<(Entity, &Name, &Npc, &GlobalTransform), With<bevy_persona_gestor::RigBinding>>,
    player: Query<&Transform, With<Player>>,
) {
    if !page.smoke || page.smoke_sent || !page.engine_reported || !matches!(worker.status(&status), EngineStatus::Ready)
    {
        return;
    }
    let Ok(p) = player.single() else { return };
    // Asked once her rig is bound (her glTF scene has spawned), so that the first motion
    // measures generation, not loading.
    let Some((e, name, npc, at)) = npcs.iter().find(|(_, n, _, _)| n.as_str() == "mira") else { return };
    let Some(line) = npc.lines.first().filter(|l| clips.contains(*l)) else { return };
    // A few frames later, once the renderer's first pipelines have compiled (those frames
    // take seconds in software WebGL): a player asks a settled scene.
    page.smoke_wait += 1;
    if page.smoke_wait < SMOKE_SETTLE_FRAMES {
        return;
    }
    page.smoke_sent = true;
    info!("smoke: {name} speaks");
    commands.entity(e).say(scene::with_cues(name, line.clone(), at, p.translation));
}

/// Speaks the WAV files the page handed over, on the chosen NPC (Mira until one is chosen).
fn spoken_files(
    mut commands: Commands,
    mut page: ResMut<Page>,
    mut dropped: MessageReader<FileDragAndDrop>,
    npcs: Query<(Entity, &Name), With<Npc>>,
) {
    // Natively, files dropped on the window take the page's path.
    for d in dropped.read() {
        if let FileDragAndDrop::DroppedFile { path_buf, .. } = d {
            match std::fs::read(path_buf) {
                Ok(bytes) => page::speak_wav(path_buf.display().to_string(), bytes),
                Err(e) => page.error = Some(format!("{}: {e}", path_buf.display())),
            }
        }
    }
    for (name, bytes) in page::take_spoken() {
        let who = page.chosen.or_else(|| npcs.iter().find(|(_, n)| n.as_str() == "mira").map(|(e, _)| e));
        let Some(who) = who else { continue };
        match DialogueClip::from_wav_bytes(&bytes) {
            Ok(clip) => {
                info!("speaking {name} ({:.1} s)", clip.seconds());
                page.error = None;
                commands.entity(who).say(DialogueLine::ready(Arc::new(clip)));
            }
            Err(e) => {
                warn!("{name}: {e}");
                page.error = Some(format!("{name}: {e}"));
            }
        }
    }
}

fn report_first_motion(mut ready: MessageReader<GestureReady>) {
    for r in ready.read() {
        info!("first motion {:.0} ms", r.latency * 1e3);
    }
}

/// Logs `bones moved` the first time a speaking NPC's bone turns away from where it was when
/// the line was asked.
fn watch_bones(
    mut page: ResMut<Page>,
    mut started: MessageReader<GestureStarted>,
    children: Query<&Children>,
    bones: Query<&Transform, Without<Npc>>,
) {
    if page.moved {
        return;
    }
    for s in started.read() {
        page.watched.push((s.entity, Vec::new()));
    }
    // The pose is taken the first frame the speaker has bones (its scene may spawn later).
    for (speaker, pose) in &mut page.watched {
        if pose.is_empty() {
            let now = children.iter_descendants(*speaker).filter_map(|b| bones.get(b).ok().map(|t| (b, t.rotation)));
            *pose = now.collect();
        }
    }
    let moved = page
        .watched
        .iter()
        .any(|(_, pose)| pose.iter().any(|(b, q)| bones.get(*b).is_ok_and(|t| t.rotation.angle_between(*q) > 0.02)));
    if moved {
        page.moved = true;
        page.watched.clear();
        info!("bones moved");
    }
}

/// Frame times while any line is generating, reported when generation goes idle, beside the
/// time the plugin's jobs systems took in them and the frames before with nothing generating.
fn frame_times(time: Res<Time<Real>>, jobs: Res<bevy_persona_gestor::GestureJobs>, mut page: ResMut<Page>) {
    let ms = time.delta_secs() * 1e3;
    if jobs.running() > 0 {
        page.busy_frames.push(ms);
    } else if !page.busy_frames.is_empty() {
        let frames = summary(std::mem::take(&mut page.busy_frames));
        let slices = summary(std::mem::take(&mut page.busy_jobs));
        let idle = summary(page.idle_frames.iter().copied().collect());
        info!("frame time while generating: {frames}; generating in them: {slices}; idle before: {idle}");
    } else {
        if page.idle_frames.len() >= 120 {
            page.idle_frames.pop_front();
        }
        page.idle_frames.push_back(ms);
    }
}

/// Buttons to make an NPC say one of its lines, and the NPC that speaks dropped files.
fn lines_panel(
    mut contexts: EguiContexts,
    mut commands: Commands,
    mut page: ResMut<Page>,
    npcs: Query<(Entity, &Name, &Npc, &GlobalTransform, &SpeakerState)>,
    player: Query<&Transform, With<Player>>,
) -> Result {
    let ctx = contexts.ctx_mut()?;
    let player = player.single().map_or(Vec3::ZERO, |t| t.translation);
    egui::Window::new("Say a line").anchor(egui::Align2::RIGHT_TOP, [-8.0, 8.0]).resizable(false).show(ctx, |ui| {
        for (e, name, npc, at, state) in &npcs {
            ui.horizontal(|ui| {
                ui.radio_value(&mut page.chosen, Some(e), name.as_str());
                for (k, line) in npc.lines.iter().enumerate() {
                    if ui.add_enabled(!state.is_busy(), egui::Button::new(format!("line {}", k + 1))).clicked() {
                        commands.entity(e).say(scene::with_cues(name, line.clone(), at, player));
                    }
                }
            });
        }
        ui.label("Drop a WAV on the page (or pick one) to have the chosen NPC say it.");
        if let Some(e) = &page.error {
            ui.colored_label(egui::Color32::LIGHT_RED, e);
        }
    });
    Ok(())
}
