"""The authors' released ε-network in PyTorch, timed on the shapes of `cargo bench -p
persona_gestor_model --bench released` (not run by CI: it needs torch, timm and the authors'
repository).

Their source is imported as it is in their repository (zf223669/Persona_Gestor): the script
extracts `src/` from a clone or a bare mirror into a temporary folder and imports
`TrinityEpsilonTheta` (WavLM-Large variant) with their `PoseEncoderConv` / `PoseDecoderConv`,
configured as `Trinity_WavLM_large_generate.yaml` (conformer attention, causal mask, k = 3 conv,
single-conv encoder, 75 channels). Two things differ: `src.utils` is replaced by a logger (the real one
imports their training stack, Hydra, Lightning and rich, which a forward pass does not use), and
their causal mask's `device='cuda'` is made `'cpu'` in the extracted copy.

A step is what their sampler runs after the first: `forward(x, None, t, 'test', last_time_stamp)`
with the audio condition already held in `wav_encode` (their cache), in eval mode, under
`torch.inference_mode()`, on one 20 s window (400 frames). Weights are torch's random init.

    python3 -m venv /tmp/torchenv && /tmp/torchenv/bin/pip install torch numpy timm
    OMP_NUM_THREADS=2 /tmp/torchenv/bin/python benches/peer/released_torch.py \
        --repo /path/to/Persona_Gestor --threads 2 --preset mid
"""

import argparse
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
import types

PRESETS = {
    # name: (hidden, heads, blocks), as in model/benches/released.rs
    "mid": (512, 8, 6),
    "full": (1280, 16, 12),
}


def import_theirs(repo: str, into: str):
    """Extracts their `src/` (a work tree or a bare git directory) and imports the modules."""
    if os.path.isdir(os.path.join(repo, "src")):
        subprocess.run(["cp", "-r", os.path.join(repo, "src"), into], check=True)
    else:
        archive = subprocess.run(["git", "-C", repo, "archive", "HEAD", "src"], check=True, capture_output=True)
        subprocess.run(["tar", "-x", "-C", into], input=archive.stdout, check=True)
    # Their causal mask is built on `device='cuda'`: the one change to their code, so that it
    # runs on the CPU.
    mask = os.path.join(into, "src/diffmotion/components/mask/mask.py")
    with open(mask) as f:
        text = f.read()
    with open(mask, "w") as f:
        f.write(text.replace("device='cuda'", "device='cpu'"))
    sys.path.insert(0, into)
    utils = types.ModuleType("src.utils")
    utils.get_pylogger = logging.getLogger
    sys.modules["src.utils"] = utils
    import src  # noqa: F401  (their package, so that `from src import utils` finds the stub)

    src.utils = utils
    from src.diffmotion.diffmotion_epsilon_net.diffmotion_epsilon_theta_large import TrinityEpsilonTheta
    from src.diffmotion.components.motion_ae import PoseDecoderConv, PoseEncoderConv

    return TrinityEpsilonTheta, PoseEncoderConv, PoseDecoderConv


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", required=True, help="their repository: a clone or a bare mirror")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", choices=sorted(PRESETS), action="append")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        theta, encoder, decoder = import_theirs(args.repo, tmp)
        print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, median of {args.reps}\n")
        print("| network | ms per step |")
        print("| --- | ---: |")
        for name in args.preset or sorted(PRESETS, key=lambda n: PRESETS[n][0]):
            hidden, heads, blocks = PRESETS[name]
            d = 75
            net = theta(
                encoder_dim=hidden,
                target_dim=d,
                time_emb_dim=hidden,
                atten_sel="conformer",
                mask_sel="causalMask",
                dman_max_len=400,
                block_depth=blocks,
                num_att_heads=heads,
                conv_kernel_size=3,
                motion_encoder=encoder(d, hidden, encoder_kernel_size=3, encoder_type="single_conv"),
                motion_decoder=decoder(d, hidden, decoder_type="single_conv"),
                wavLMEncoder=None,
                cond_dropout_rate=0.1,
                conv_depthwise=False,
            ).eval()
            x = torch.randn(1, 400, d)
            net.wav_encode = torch.randn(1, 400, hidden)
            t = torch.tensor([500])
            with torch.inference_mode():
                net(x, None, t, processing_state="test", last_time_stamp=-1)
                times = []
                for _ in range(args.reps):
                    start = time.perf_counter()
                    net(x, None, t, processing_state="test", last_time_stamp=-1)
                    times.append((time.perf_counter() - start) * 1e3)
            print(f"| {name} {hidden}x{blocks} | {statistics.median(times):.0f} |")
            del net


if __name__ == "__main__":
    main()
