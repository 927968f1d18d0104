#!/usr/bin/env python3
"""Export the Persona-Gestor authors' released files for persona-gestor (Rust).

Run it once, with PyTorch and the authors' repository at hand, on the files their README has
you download for one dataset (Trinity, ZEGGS or BEAT):

    python tools/export_released.py \
        --ckpt       BEAT/model.ckpt \
        --pipeline   BEAT/data_pipe_20fps.sav \
        --out-scaler BEAT/output_scaler.sav \
        --in-scaler  BEAT/input_scaler.sav \
        --pymo       /path/to/Persona_Gestor/src \
        --out        exported/beat.safetensors

It writes, beside `--out`:

    beat.safetensors                  the checkpoint's state dict (float32, authors' key names,
                                      the frozen WavLM included) plus torch's own step-table
                                      frequencies under `model.diffusion_embedding.freqs`
    beat.pipeline.json                the PyMO pipeline and the motion scaler in the form
                                      `MotionPipeline::load` reads (PymoExport)
    beat.input_scaler.safetensors     the per-position audio scaler (`mean`, `scale`, 320 000 each)
    beat.hparams.json                 the checkpoint's hyper-parameters, for reference

Then: `persona-gestor generate line.wav --checkpoint exported/beat.safetensors --out line.bvh`.

The `.ckpt` itself also loads directly (`--checkpoint BEAT/model.ckpt`, read without PyTorch);
the export adds what a state dict lacks: the frequencies (a non-persistent buffer; torch's f32
`pow` is not correctly rounded and at H = 1280 one ulp moves the phase by up to a radian) and
the pipeline and scalers, which are pickles of PyMO and scikit-learn objects.

Needs: torch, numpy, scikit-learn (to unpickle the scalers), joblib (optional) and the
authors' `pymo` package importable (`--pymo` adds its parent folder to sys.path).
"""

import argparse
import json
import pickle
import struct
import sys
from pathlib import Path

import numpy as np

WINDOW_SAMPLES = 320_000


def load_pickle(path):
    try:
        import joblib

        return joblib.load(path)
    except Exception:  # plain pickle files, or no joblib
        with open(path, "rb") as f:
            return pickle.load(f)


def write_safetensors(path, tensors):
    """Minimal safetensors writer (float32 only), so the export needs no extra package."""
    header, chunks, offset = {}, [], 0
    for name, array in tensors.items():
        data = np.ascontiguousarray(array, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(array.shape), "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * ((8 - len(blob) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for c in chunks:
            f.write(c)


def export_checkpoint(ckpt_path, out):
    import torch

    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    state = ckpt.get("state_dict", ckpt)
    tensors = {k: v.detach().to(torch.float32).numpy() for k, v in state.items() if torch.is_tensor(v)}
    h = tensors["model.diffusion_embedding.projection2.weight"].shape[0]
    # Exactly the authors' _build_embedding: exponent in f32, torch's own pow.
    steps = torch.arange(h, dtype=torch.float32)
    tensors["model.diffusion_embedding.freqs"] = (10.0 ** (steps * 4.0 / h)).numpy()
    write_safetensors(out, tensors)
    hparams = ckpt.get("hyper_parameters", {})
    out.with_suffix(".hparams.json").write_text(json.dumps(hparams, indent=2, default=str))
    print(f"{out}: {len(tensors)} tensors, H = {h}")


def find_step(pipeline, class_name):
    for _, step in getattr(pipeline, "steps", []):
        if type(step).__name__ == class_name:
            return step
    return None


def attr(obj, *names):
    for n in names:
        if hasattr(obj, n):
            return getattr(obj, n)
    raise SystemExit(f"{type(obj).__name__} has none of {names}; it has {sorted(vars(obj))}")


def hierarchy_bvh(skeleton, root, fill, fps):
    """BVH text of a PyMO skeleton dict with one frame: the fill values (0 where absent)."""
    lines, values = ["HIERARCHY"], []

    def joint(name, depth):
        j = skeleton[name]
        pad = "\t" * depth
        channels = j.get("channels", [])
        if not channels and name.endswith("_Nub"):
            lines.append(f"{pad}End Site")
            lines.append(pad + "{")
            lines.append(pad + "\tOFFSET " + " ".join(f"{v:.6f}" for v in j["offsets"]))
            lines.append(pad + "}")
            return
        lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(pad + "\tOFFSET " + " ".join(f"{v:.6f}" for v in j["offsets"]))
        lines.append(pad + f"\tCHANNELS {len(channels)} " + " ".join(channels))
        values.extend(float(fill.get(f"{name}_{c}", 0.0)) for c in channels)
        for child in j.get("children", []):
            joint(child, depth + 1)
        lines.append(pad + "}")

    joint(root, 0)
    lines += ["MOTION", "Frames: 1", f"Frame Time: {1.0 / fps:.7f}", " ".join(f"{v:.6f}" for v in values)]
    return "\n".join(lines) + "\n"


def export_pipeline(pipe_path, scaler_path, out, fps):
    pipeline = load_pickle(pipe_path)
    scaler = load_pickle(scaler_path)
    selector = find_step(pipeline, "JointSelector")
    constants = find_step(pipeline, "ConstantsRemover")
    numpyfier = find_step(pipeline, "Numpyfier")
    mirror = find_step(pipeline, "Mirror") is not None
    if numpyfier is None:
        raise SystemExit("no Numpyfier step in the pipeline")
    template = attr(numpyfier, "org_mocap_")
    columns = [str(c) for c in template.values.columns]
    skeleton = getattr(selector, "orig_skeleton", None) if selector is not None else None
    skeleton = skeleton or template.skeleton
    root = getattr(template, "root_name", None) or next(n for n, j in skeleton.items() if j.get("parent") is None)
    fill = dict(getattr(selector, "not_selected_values", {}) or {}) if selector is not None else {}
    const = {}
    if constants is not None:
        values = attr(constants, "const_values_")
        const = {str(k): float(values[k]) for k in attr(constants, "const_dims_")}
    mean, scale = np.asarray(scaler.mean_, dtype=float), np.asarray(scaler.scale_, dtype=float)
    if len(mean) != len(columns):
        raise SystemExit(f"the scaler has {len(mean)} features, the pipeline {len(columns)} columns")
    export = {
        "fps": fps,
        "mirror": mirror,
        "hierarchy": hierarchy_bvh(skeleton, root, fill, fps),
        "feature_columns": columns,
        "constants": sorted(const.items()),
        "scaler_mean": mean.tolist(),
        "scaler_scale": scale.tolist(),
    }
    path = out.with_suffix(".pipeline.json")
    path.write_text(json.dumps(export))
    print(f"{path}: {len(columns)} feature columns, {len(const)} constants, mirror {mirror}")


def export_input_scaler(path, out):
    scaler = load_pickle(path)
    mean = np.asarray(scaler.mean_, dtype=np.float32)
    scale = np.asarray(scaler.scale_, dtype=np.float32)
    if mean.shape != (WINDOW_SAMPLES,) or scale.shape != (WINDOW_SAMPLES,):
        raise SystemExit(f"input scaler has {mean.shape} / {scale.shape}, expected ({WINDOW_SAMPLES},)")
    dest = out.with_suffix(".input_scaler.safetensors")
    write_safetensors(dest, {"mean": mean, "scale": scale})
    print(f"{dest}: per-position audio scaler")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", type=Path, help="the authors' Lightning checkpoint (.ckpt)")
    ap.add_argument("--pipeline", type=Path, help="data_pipe_20fps.sav")
    ap.add_argument("--out-scaler", type=Path, help="output_scaler.sav")
    ap.add_argument("--in-scaler", type=Path, help="input_scaler.sav")
    ap.add_argument("--pymo", type=Path, help="folder holding the authors' `pymo` package")
    ap.add_argument("--fps", type=float, default=20.0)
    ap.add_argument("--out", type=Path, required=True, help="<name>.safetensors; the rest goes beside it")
    args = ap.parse_args()
    if args.pymo:
        sys.path.insert(0, str(args.pymo))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.ckpt:
        export_checkpoint(args.ckpt, args.out)
    if args.pipeline or args.out_scaler:
        if not (args.pipeline and args.out_scaler):
            raise SystemExit("--pipeline and --out-scaler go together")
        export_pipeline(args.pipeline, args.out_scaler, args.out, args.fps)
    if args.in_scaler:
        export_input_scaler(args.in_scaler, args.out)


if __name__ == "__main__":
    main()
