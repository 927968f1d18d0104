#!/usr/bin/env bash
# Builds the NPC scene as a web page into web/dist/: index.html, the model's worker script, the wasm and its JS glue
# (wasm-bindgen), and the scene's assets. Serve it with any static server, e.g.
#   bash web/build.sh && python3 -m http.server -d web/dist 8080   # then open http://localhost:8080
# Needs the wasm32 target and the wasm-bindgen CLI of the version in Cargo.lock; both are
# installed here when missing (rustup, cargo install). No wasm-opt pass: Debian 12's binaryen
# (108) cannot read the SIMD encoding rustc emits.
set -euo pipefail
cd "$(dirname "$0")/.."
out=web/dist
target=wasm32-unknown-unknown
# The graphics API: webgl2 (the default), or webgpu (`bash web/build.sh webgpu`: Bevy's WebGPU
# renderer instead; untested beyond start-up, see docs/web.md).
gl=${1:-webgl2}
case "$gl" in webgl2 | webgpu) ;; *) echo "usage: web/build.sh [webgl2|webgpu]" >&2; exit 2 ;; esac

rustup target list --installed | grep -qx "$target" || rustup target add "$target"
want=$(awk '/^name = "wasm-bindgen"$/ { getline; gsub(/version = |"/, ""); print; exit }' Cargo.lock)
have=$(wasm-bindgen --version 2>/dev/null | awk '{ print $2 }' || true)
if [ "$have" != "$want" ]; then
  # Its own lock file names a webpki-roots that the registry no longer serves: resolved afresh.
  cargo install wasm-bindgen-cli --version "$want"
fi

rm -rf "$out"
mkdir -p "$out/assets/characters" "$out/assets/lines"
# simd128: the kernels' loops vectorise for wasm's 128-bit SIMD (every current browser has it).
RUSTFLAGS="${RUSTFLAGS:-} -C target-feature=+simd128 --cfg getrandom_backend=\"wasm_js\"" \
  cargo build --locked --profile web -p persona_gestor_web --target "$target" --features "$gl"
wasm-bindgen --target web --no-typescript --remove-name-section --remove-producers-section --out-dir "$out" --out-name persona_gestor_web \
  "${CARGO_TARGET_DIR:-target}/$target/web/persona-gestor-web.wasm"
cp web/index.html web/worker.js "$out/"
cp assets/characters/mannequin.glb "$out/assets/characters/"
cp assets/lines/*.wav assets/lines/*.cues.json "$out/assets/lines/"

# What a visitor downloads, raw and as a server would send it compressed.
total=0
gz=0
for f in $(find "$out" -type f | sort); do
  total=$((total + $(stat -c %s "$f")))
  gz=$((gz + $(gzip -9 -c "$f" | wc -c)))
done
wasm=$(stat -c %s "$out/persona_gestor_web_bg.wasm")
wasm_gz=$(gzip -9 -c "$out/persona_gestor_web_bg.wasm" | wc -c)
mb() { awk -v b="$1" 'BEGIN { printf "%.1f MB", b / 1e6 }'; }
echo "web/dist ($gl): wasm $(mb "$wasm") ($(mb "$wasm_gz") gzip -9), everything $(mb "$total") ($(mb "$gz") gzip -9)"
