#!/usr/bin/env python3
"""PyTorch side of the CPU-kernel peer comparison (not run by CI: it needs torch).

One denoiser step of the paper-variant epsilon-network (our `PersonaGestorNet`, written here
in PyTorch the way the authors' code is written: nn.Linear / nn.Conv1d / LayerNorm, attention
through F.scaled_dot_product_attention with the TISA scores and the causal context as an
additive mask), batch 1, random weights, on the same shapes as

    cargo bench -p persona_gestor_model --bench denoiser -- --only presets

(small 256 x 4, mid 512 x 6, paper 1280 x 12; 400 frames; 69 motion channels; the audio
condition z_l computed beforehand, the step embedding and every block's modulation inside the
step, as ours does). FLOPs use the same count as `PersonaGestorConfig::flops_per_step`.

    python3 -m venv /tmp/torchenv && /tmp/torchenv/bin/pip install torch numpy
    OMP_NUM_THREADS=2 /tmp/torchenv/bin/python benches/peer/paper_variant_torch.py --threads 2
"""
import argparse
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

CONFIGS = {
    # name: (hidden, blocks, heads)
    "small": (256, 4, 4),
    "mid": (512, 6, 8),
    "paper": (1280, 12, 16),
}


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


class Tisa(nn.Module):
    def __init__(self, kernels, heads):
        super().__init__()
        self.a = nn.Parameter(torch.randn(kernels, heads) * 0.1)
        self.b = nn.Parameter(torch.rand(kernels, heads) * 0.05)
        self.c = nn.Parameter(-6.0 * torch.arange(kernels).float()[:, None].repeat(1, heads))

    def bias(self, t, context):
        # f(j - i) on the causal band of `context` keys, -inf elsewhere: [h, t, t].
        i = torch.arange(t)[:, None]
        j = torch.arange(t)[None, :]
        d = (j - i).float()
        f = (self.a[:, :, None, None] * torch.exp(-self.b.abs()[:, :, None, None] * (d - self.c[:, :, None, None]) ** 2)).sum(0)
        seen = (i - j >= 0) & (i - j < context)
        return f.masked_fill(~seen, float("-inf"))


class Block(nn.Module):
    def __init__(self, h, heads, mlp_ratio=4.0, kernels=5):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Linear(h, 6 * h)
        self.qkv = nn.Linear(h, 3 * h)
        self.out = nn.Linear(h, h)
        self.tisa = Tisa(kernels, heads)
        m = int(round(h * mlp_ratio))
        self.fc1 = nn.Linear(h, m)
        self.fc2 = nn.Linear(m, h)

    def forward(self, x, c, bias):
        b, t, h = x.shape
        s1, sc1, g1, s2, sc2, g2 = self.modulation(F.silu(c)).chunk(6, dim=-1)
        y = modulate(self.norm(x), s1, sc1)
        q, k, v = self.qkv(y).view(b, t, 3, self.heads, h // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=bias[None])
        x = x + g1 * self.out(a.transpose(1, 2).reshape(b, t, h))
        y = modulate(self.norm(x), s2, sc2)
        return x + g2 * self.fc2(F.gelu(self.fc1(y), approximate="tanh"))


class Net(nn.Module):
    def __init__(self, h, blocks, heads, channels, step_dim=256, context=400):
        super().__init__()
        self.context = context
        self.step_dim = step_dim
        self.fc1 = nn.Linear(step_dim, h)
        self.fc2 = nn.Linear(h, h)
        self.encoder = nn.Conv1d(channels, h, 3, padding=1, padding_mode="replicate")
        self.blocks = nn.ModuleList(Block(h, heads) for _ in range(blocks))
        self.final_norm = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.final_mod = nn.Linear(h, 2 * h)
        self.decoder = nn.Linear(h, channels)

    def step_embedding(self, t):
        half = self.step_dim // 2
        f = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half) * t
        table = torch.cat([f.cos(), f.sin()]).float()[None]
        return self.fc2(F.silu(self.fc1(table)))

    def biases(self, frames):
        # The TISA scores do not depend on the step: made once per line, as ours are.
        return [blk.tisa.bias(frames, self.context) for blk in self.blocks]

    def forward(self, x, z_l, t, biases):
        c = z_l + self.step_embedding(t)[:, None, :]
        h = self.encoder(x.transpose(1, 2)).transpose(1, 2)
        for blk, bias in zip(self.blocks, biases):
            h = blk(h, c, bias)
        shift, scale = self.final_mod(F.silu(c)).chunk(2, dim=-1)
        return self.decoder(modulate(self.final_norm(h), shift, scale))


def flops_per_step(frames, h, blocks, channels, mlp_ratio=4.0, context=400, step_dim=256):
    t, d = float(frames), float(channels)
    mlp = round(h * mlp_ratio)
    encoder = 2 * t * 3 * d * h
    ctx = min(t, context)
    block = 2 * t * h * (6 * h + 3 * h + h + 2 * mlp) + 4 * t * ctx * h
    last = 2 * t * h * (2 * h + d)
    step = 2 * (step_dim * h + h * h)
    return encoder + blocks * block + last + step


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--channels", type=int, default=69)
    p.add_argument("--only", default="small,mid,paper")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.frames} frames, batch 1, f32")
    print("| config (H x blocks) | GFLOP per step | s per step | GFLOP/s |\n| --- | ---: | ---: | ---: |")
    for name in args.only.split(","):
        h, blocks, heads = CONFIGS[name]
        net = Net(h, blocks, heads, args.channels).eval()
        x = torch.randn(1, args.frames, args.channels)
        z_l = torch.randn(1, args.frames, h)
        reps = 1 if name == "paper" else 3
        with torch.inference_mode():
            biases = net.biases(args.frames)
            net(x, z_l, 500, biases)  # warm-up (allocator, oneDNN primitives)
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                net(x, z_l, 500, biases)
                times.append(time.perf_counter() - t0)
        secs = sorted(times)[len(times) // 2]
        gflop = flops_per_step(args.frames, h, blocks, args.channels) / 1e9
        print(f"| {name} ({h} x {blocks}) | {gflop:.1f} | {secs:.3f} | {gflop / secs:.1f} |")


if __name__ == "__main__":
    main()
