#!/usr/bin/env python3
"""PyTorch reference of one rayemb training step, written to match ours layer for layer.

The encoder is rayemb's default (`rayemb_embed::EncoderConfig::default()`): a 3x3 stem (1 -> 16),
four 2x2 stride-2 patchify stages 16-32-64-128-128, each with GroupNorm(4) + ReLU and a residual
block (two 3x3 convolutions, GroupNorm(4), ReLU after the sum); convolutions before a norm have no
bias. 1x1 laterals (with bias) to 64 channels at strides 4, 8 and 16, summed top-down with nearest
upsampling; a 3x3 + GroupNorm + ReLU head; a 1x1 to D = 32. 852,560 parameters, as ours.

The step is `Trainer`'s: 6 query images and 4 template images (128 x 128) through the encoder in
one batch; per query, 40 points, each read bilinearly in the 4 templates' cells (border-clamped,
pixel centres at +0.5), orthonormalised by the same damped Gram-Schmidt; the query's cells
bilinearly upsampled to all 128 x 128 pixels; sim = |U^T e| / |e| for every pixel; InfoNCE
(cross-entropy over all pixels) at temperature 1e-4, averaged over points and queries; backward;
gradient-norm clipping at 10; Adam at 1e-4. The data are random (the cost does not depend on
them).

Prints one JSON line with the median step time and its parts. Not part of CI: it needs torch
(`python3 -m venv .venv-torch && .venv-torch/bin/pip install torch==2.5.1`).
Usage: torch_step_ref.py [--threads 2] [--repeats 20] [--channels-last]
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

p = argparse.ArgumentParser()
p.add_argument("--threads", type=int, default=2)
p.add_argument("--repeats", type=int, default=20)
p.add_argument("--channels-last", action="store_true", help="NHWC memory format (often faster on CPU)")
args = p.parse_args()
torch.set_num_threads(args.threads)
torch.manual_seed(0)

G = 4


class ConvBlock(nn.Module):
    def __init__(self, i, o, relu=True):
        super().__init__()
        self.conv = nn.Conv2d(i, o, 3, padding=1, bias=False)
        self.norm = nn.GroupNorm(G, o)
        self.relu = relu

    def forward(self, x):
        y = self.norm(self.conv(x))
        return F.relu(y) if self.relu else y


class Residual(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.a = ConvBlock(c, c)
        self.b = ConvBlock(c, c, relu=False)

    def forward(self, x):
        return F.relu(x + self.b(self.a(x)))


class Encoder(nn.Module):
    def __init__(self, w=(16, 32, 64, 128), f=64, d=32):
        super().__init__()
        self.stem = ConvBlock(1, w[0])
        ins, outs = [w[0], w[1], w[2], w[3]], [w[1], w[2], w[3], w[3]]
        self.down = nn.ModuleList(nn.Conv2d(i, o, 2, stride=2, bias=False) for i, o in zip(ins, outs))
        self.down_norm = nn.ModuleList(nn.GroupNorm(G, o) for o in outs)
        self.blocks = nn.ModuleList(Residual(o) for o in outs)
        self.l4, self.l8, self.l16 = nn.Conv2d(w[2], f, 1), nn.Conv2d(w[3], f, 1), nn.Conv2d(w[3], f, 1)
        self.head = ConvBlock(f, f)
        self.out = nn.Conv2d(f, d, 1)

    def forward(self, x):
        x = self.stem(x)
        levels = []
        for dn, nm, blk in zip(self.down, self.down_norm, self.blocks):
            x = blk(F.relu(nm(dn(x))))
            levels.append(x)
        p16 = self.l16(levels[3])
        p8 = self.l8(levels[2]) + F.interpolate(p16, scale_factor=2, mode="nearest")
        p4 = self.l4(levels[1]) + F.interpolate(p8, scale_factor=2, mode="nearest")
        return self.out(self.head(p4))


def gram_schmidt(f):
    """f: P x T x D -> orthonormal rows, with rayemb's relative damping."""
    basis = []
    for k in range(f.shape[1]):
        fk = f[:, k]
        v = fk
        for u in basis:
            v = v - u * (u * v).sum(1, keepdim=True)
        denom = (v.pow(2).sum(1, keepdim=True) + 1e-6 * fk.pow(2).sum(1, keepdim=True) + 1e-12).sqrt()
        basis.append(v / denom)
    return torch.stack(basis, 1)


Q, T, P, D, S, TAU = 6, 4, 40, 32, 128, 1e-4
enc = Encoder()
fmt = torch.channels_last if args.channels_last else torch.contiguous_format
enc = enc.to(memory_format=fmt)
params = sum(x.numel() for x in enc.parameters())
opt = torch.optim.Adam(enc.parameters(), lr=1e-4)


def step():
    imgs = torch.rand(Q + T, 1, S, S).contiguous(memory_format=fmt)
    grids = torch.rand(Q, T, P, 1, 2) * 2 - 1  # template projections, normalised (align_corners=False)
    targets = torch.randint(0, S * S, (Q, P))
    t0 = time.perf_counter()
    e = enc(imgs)  # (Q + T) x D x 32 x 32
    q, t = e[:Q], e[Q:]
    pixels = F.interpolate(q, size=(S, S), mode="bilinear", align_corners=False)  # Q x D x S x S
    loss = 0.0
    for i in range(Q):
        f = F.grid_sample(t, grids[i], mode="bilinear", padding_mode="border", align_corners=False)[..., 0]
        u = gram_schmidt(f.permute(2, 0, 1))  # P x T x D
        ei = pixels[i].reshape(D, S * S)
        g = (u.reshape(P * T, D) @ ei).pow(2).reshape(P, T, S * S).sum(1)
        sim = (g + 1e-12).sqrt() / (ei.pow(2).sum(0, keepdim=True) + 1e-12).sqrt()
        loss = loss + F.cross_entropy(sim / TAU, targets[i])
    loss = loss / Q
    t1 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    t2 = time.perf_counter()
    torch.nn.utils.clip_grad_norm_(enc.parameters(), 10.0)
    opt.step()
    t3 = time.perf_counter()
    return [(t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3]


for _ in range(3):
    step()
times = [step() for _ in range(args.repeats)]


def median(v):
    v = sorted(v)
    return v[len(v) // 2]


total = [sum(x) for x in times]
print(json.dumps({
    "implementation": f"pytorch {torch.__version__}" + (" channels_last" if args.channels_last else ""),
    "threads": torch.get_num_threads(),
    "parameters": params,
    "repeats": args.repeats,
    "step_ms_median": median(total),
    "step_ms_min": min(total),
    "forward_ms_median": median([x[0] for x in times]),
    "backward_ms_median": median([x[1] for x in times]),
    "optimizer_ms_median": median([x[2] for x in times]),
}))
