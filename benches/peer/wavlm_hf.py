"""Hugging Face transformers' `WavLMModel`, timed on the shapes of `cargo bench -p
persona_gestor_model --bench wavlm` (not run by CI: it needs torch and transformers).

The model is `WavLMModel(WavLMConfig(...))` with the microsoft/wavlm-base and wavlm-large
geometries (Base: group-norm conv stack, post-LN, 12 × 768; Large: layer-norm conv stack,
pre-LN, 24 × 1024), torch's random init, eval mode, under `torch.inference_mode()`. A pass is
`model(wave, output_hidden_states=True)` on 10 s of 16 kHz noise, batch 1; the Rust bench
times the hidden state the released checkpoints read (Large: layer 12 of 24), so for Large
this runs the first 12 layers only (`config.num_hidden_layers = 12`; the Rust side stops at
that layer too), and Base its 12.

    python3 -m venv /tmp/torchenv && /tmp/torchenv/bin/pip install torch numpy transformers
    OMP_NUM_THREADS=2 /tmp/torchenv/bin/python benches/peer/wavlm_hf.py --threads 2
"""

import argparse
import statistics
import time

import torch
from transformers import WavLMConfig, WavLMModel


def config(name: str, layers: int) -> WavLMConfig:
    if name == "base":
        return WavLMConfig(num_hidden_layers=min(layers, 12))
    return WavLMConfig(
        hidden_size=1024,
        num_hidden_layers=min(layers, 24),
        num_attention_heads=16,
        intermediate_size=4096,
        feat_extract_norm="layer",
        do_stable_layer_norm=True,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--layer", type=int, default=12, help="the hidden state timed (layers run)")
    p.add_argument("--preset", choices=["base", "large"], default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    wave = 0.1 * torch.randn(1, int(args.seconds * 16000))
    print(f"HF WavLMModel, torch {torch.__version__}, {args.threads} threads, {args.seconds} s")
    print("| config | layer | ms | × real time |")
    print("| --- | ---: | ---: | ---: |")
    for name in ["base", "large"]:
        if args.preset and args.preset != name:
            continue
        model = WavLMModel(config(name, args.layer)).eval()
        with torch.inference_mode():
            model(wave, output_hidden_states=True)
            times = []
            for _ in range(args.reps):
                t = time.perf_counter()
                out = model(wave, output_hidden_states=True)
                _ = out.hidden_states[-1].sum().item()
                times.append((time.perf_counter() - t) * 1e3)
        ms = statistics.median(times)
        print(f"| {name} | {args.layer} | {ms:.0f} | {args.seconds * 1e3 / ms:.2f} |", flush=True)


if __name__ == "__main__":
    main()
