//! With the `bundled-bf16` feature, the bundled checkpoint is embedded rounded to bf16 (half
//! the bytes: what the web page ships): this writes that copy of
//! `assets/demo/persona_gestor_demo.safetensors` into `OUT_DIR`, each f32 rounded to the
//! nearest bf16 (ties to even). The model widens it back to f32 when it loads.

use std::path::Path;

const CHECKPOINT: &str = "../assets/demo/persona_gestor_demo.safetensors";

fn main() {
    println!("cargo::rerun-if-changed={CHECKPOINT}");
    println!("cargo::rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_BUNDLED_BF16").is_none() {
        return;
    }
    let bytes = std::fs::read(CHECKPOINT).unwrap_or_else(|e| panic!("{CHECKPOINT}: {e}"));
    let out = Path::new(&std::env::var("OUT_DIR").expect("OUT_DIR")).join("persona_gestor_demo.bf16.safetensors");
    std::fs::write(&out, to_bf16(&bytes).unwrap_or_else(|e| panic!("{CHECKPOINT}: {e}")))
        .unwrap_or_else(|e| panic!("{}: {e}", out.display()));
}

/// A safetensors file with its F32 tensors as BF16 (other dtypes as they are).
fn to_bf16(bytes: &[u8]) -> Result<Vec<u8>, String> {
    let head = bytes.get(..8).ok_or("shorter than its header length")?;
    let n = usize::try_from(u64::from_le_bytes(head.try_into().map_err(|_| "header length")?))
        .map_err(|e| e.to_string())?;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(bytes.get(8..8 + n).ok_or("header runs past the file")?).map_err(|e| e.to_string())?;
    let data = &bytes[8 + n..];
    // Tensors in the order of their data, laid out again from offset 0.
    let mut tensors: Vec<(&String, &serde_json::Value, usize, usize)> = Vec::new();
    for (name, info) in &header {
        if name == "__metadata__" {
            continue;
        }
        let offsets = info["data_offsets"].as_array().ok_or_else(|| format!("{name}: no data_offsets"))?;
        let at = |i: usize| offsets.get(i).and_then(serde_json::Value::as_u64).map(|v| v as usize);
        let (start, end) = at(0).zip(at(1)).ok_or_else(|| format!("{name}: bad data_offsets"))?;
        tensors.push((name, info, start, end));
    }
    tensors.sort_by_key(|t| t.2);
    let mut out_header = serde_json::Map::new();
    if let Some(meta) = header.get("__metadata__") {
        out_header.insert("__metadata__".into(), meta.clone());
    }
    let mut body = Vec::with_capacity(data.len() / 2);
    for (name, info, start, end) in tensors {
        let raw = data.get(start..end).ok_or_else(|| format!("{name}: data runs past the file"))?;
        let mut info = info.clone();
        let begin = body.len();
        if info["dtype"] == "F32" {
            for b in raw.chunks_exact(4) {
                let u = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                body.extend_from_slice(&(((u + 0x7fff + ((u >> 16) & 1)) >> 16) as u16).to_le_bytes());
            }
            info["dtype"] = "BF16".into();
        } else {
            body.extend_from_slice(raw);
        }
        info["data_offsets"] = serde_json::json!([begin, body.len()]);
        out_header.insert(name.clone(), info);
    }
    let mut text = serde_json::to_vec(&out_header).map_err(|e| e.to_string())?;
    // The data starts 8-aligned.
    text.resize(text.len().div_ceil(8) * 8, b' ');
    let mut out = Vec::with_capacity(8 + text.len() + body.len());
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&body);
    Ok(out)
}
