#!/usr/bin/env python3
"""Train the contour detector and export it to ONNX for tract.

Recipe (models/README.md has the figures of the committed model):

    cargo run --release -- sim contours --count 800 --seed 100 --out data/contours-train
    cargo run --release -- sim contours --count 150 --seed 200 --out data/contours-val
    python3 models/train_contour.py --train data/contours-train --val data/contours-val \
        --epochs 16 --out models/contour.onnx

The network is a small encoder-decoder with skip connections, made of operators tract runs
(Conv, including depthwise, BatchNormalization, Relu, ConvTranspose, Add, Concat, Sigmoid;
no MaxUnpool). Input:
`image`, float32 [1, 3, 320, 320], RGB scaled to [0, 1] then normalised with MEAN and STD
below; output: `contour`, float32 [1, 1, 320, 320], the probability that a pixel is on an
object's outline. Loss: class-balanced sigmoid cross-entropy (HED), since outline pixels are
about 2% of an image.
"""
import argparse
import glob
import json
import os
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image

MEAN = [0.5, 0.5, 0.5]
STD = [0.25, 0.25, 0.25]


def block(cin, cout, stride=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def separable(ch, dilation=1):
    """Depthwise 3x3 then pointwise 1x1: a 3x3 receptive field at a ninth of the cost."""
    return nn.Sequential(
        nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation, groups=ch, bias=False),
        nn.BatchNorm2d(ch),
        nn.ReLU(inplace=True),
        nn.Conv2d(ch, ch, 1, bias=False),
        nn.BatchNorm2d(ch),
        nn.ReLU(inplace=True),
    )


def up(cin, cout):
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 2, stride=2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ContourNet(nn.Module):
    """320 -> 160 -> 80 -> 40 (dilated context) -> 80 -> 160 -> 320, skips added at 160 and
    80, separable convolutions past the encoder to stay near 150 M multiply-adds."""

    def __init__(self):
        super().__init__()
        self.enc1 = block(3, 16, stride=2)  # 160
        self.enc2 = block(16, 32, stride=2)  # 80
        self.enc3 = block(32, 64, stride=2)  # 40
        self.mid = nn.Sequential(separable(64, 2), separable(64, 4), separable(64, 2))
        self.up3 = up(64, 32)  # 80
        self.fuse3 = separable(32)
        self.up2 = up(32, 16)  # 160
        self.fuse2 = separable(16)
        self.up1 = up(16, 8)  # 320
        self.head = nn.Conv2d(8 + 3, 1, 3, padding=1)

    def forward(self, x):
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.mid(self.enc3(e2))
        d3 = self.fuse3(self.up3(e3) + e2)
        d2 = self.fuse2(self.up2(d3) + e1)
        d1 = self.up1(d2)
        return self.head(torch.cat([d1, x], 1))  # logits


class Exported(nn.Module):
    """What the ONNX file holds: calibrated probabilities, not logits.

    The class-balanced loss inflates the outline probabilities (an outline pixel weighs about
    200 times a background one), which ranks pixels well but scores badly on the paper's MSE.
    A monotone recalibration sigmoid(a * logit + b), fitted on the training set with the
    unweighted cross-entropy (Platt scaling), fixes the probabilities without changing their
    order, so the boundary benchmark sees the same ranking at other thresholds."""

    def __init__(self, net, a=1.0, b=0.0):
        super().__init__()
        self.net = net
        self.register_buffer("a", torch.tensor(float(a)))
        self.register_buffer("b", torch.tensor(float(b)))

    def forward(self, image):
        return torch.sigmoid(self.a * self.net(image) + self.b)


def platt(net, xs, ys, batch=16):
    """Fits a, b of sigmoid(a * logit + b) by unweighted cross-entropy on (a sample of) xs."""
    logits, targets = [], []
    with torch.no_grad():
        for i in range(0, len(xs), batch):
            logits.append(net(to_tensor(xs[i : i + batch])).flatten())
            targets.append(torch.from_numpy(ys[i : i + batch]).float().flatten())
    z, t = torch.cat(logits), torch.cat(targets)
    a = torch.tensor(1.0, requires_grad=True)
    b = torch.tensor(0.0, requires_grad=True)
    opt = torch.optim.LBFGS([a, b], lr=0.5, max_iter=100)

    def closure():
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(a * z + b, t)
        loss.backward()
        return loss

    opt.step(closure)
    return a.item(), b.item()


def load(dirname):
    names = sorted(glob.glob(os.path.join(dirname, "images", "*.png")))
    if not names:
        raise SystemExit(f"{dirname}: no images/*.png (render with `lidarcam sim contours`)")
    xs, ys = [], []
    for n in names:
        img = np.asarray(Image.open(n).convert("RGB"), dtype=np.uint8)
        lab = np.asarray(Image.open(n.replace("/images/", "/labels/")).convert("L"), dtype=np.uint8)
        xs.append(img)
        ys.append(lab > 127)
    return np.stack(xs), np.stack(ys)


def load_all(dirnames):
    parts = [load(d) for d in dirnames]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def to_tensor(x_u8):
    x = torch.from_numpy(x_u8).float().permute(0, 3, 1, 2) / 255.0
    mean = torch.tensor(MEAN).view(1, 3, 1, 1)
    std = torch.tensor(STD).view(1, 3, 1, 1)
    return (x - mean) / std


def balanced_bce(logits, target):
    pos = target.sum()
    neg = target.numel() - pos
    beta = neg / (pos + neg)
    weight = torch.where(target > 0.5, beta, 1.0 - beta)
    return F.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="sum") / target.shape[0]


def count_macs(model):
    macs = 0

    def hook(m, inp, out):
        nonlocal macs
        if isinstance(m, nn.Conv2d):
            macs += out.numel() * m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
        elif isinstance(m, nn.ConvTranspose2d):
            macs += inp[0].numel() * m.out_channels * m.kernel_size[0] * m.kernel_size[1]

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    with torch.no_grad():
        model(torch.zeros(1, 3, 320, 320))
    for h in hs:
        h.remove()
    return macs


def main():
    ap = argparse.ArgumentParser()
    # Several directories are joined (views of both camera profiles).
    ap.add_argument("--train", required=True, nargs="+")
    ap.add_argument("--val", required=True, nargs="+")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="models/contour.onnx")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(args.threads)

    xtr, ytr = load_all(args.train)
    xva, yva = load_all(args.val)
    print(f"train {len(xtr)} images, val {len(xva)}; outline pixels {ytr.mean():.4f}")
    net = ContourNet()
    params = sum(p.numel() for p in net.parameters())
    net.eval()
    macs = count_macs(net)
    print(f"parameters {params}, MACs per 320x320 image {macs / 1e6:.1f} M")
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.epochs * ((len(xtr) + args.batch - 1) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps)
    history = []
    start = time.time()
    for epoch in range(args.epochs):
        net.train()
        order = np.random.permutation(len(xtr))
        total = 0.0
        for i in range(0, len(order), args.batch):
            idx = order[i : i + args.batch]
            x, y = xtr[idx], ytr[idx]
            if np.random.rand() < 0.5:  # mirror the batch
                x, y = x[:, :, ::-1], y[:, :, ::-1]
            xt = to_tensor(np.ascontiguousarray(x))
            yt = torch.from_numpy(np.ascontiguousarray(y)).float().unsqueeze(1)
            loss = balanced_bce(net(xt), yt)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        net.eval()
        with torch.no_grad():
            mse, vloss = 0.0, 0.0
            for i in range(0, len(xva), 16):
                xt = to_tensor(xva[i : i + 16])
                yt = torch.from_numpy(yva[i : i + 16]).float().unsqueeze(1)
                logits = net(xt)
                vloss += balanced_bce(logits, yt).item() * len(xt)
                mse += ((torch.sigmoid(logits) - yt) ** 2).mean().item() * len(xt)
        rec = {
            "epoch": epoch + 1,
            "train_loss": total / len(xtr),
            "val_loss": vloss / len(xva),
            "val_mse": mse / len(xva),
            "seconds": time.time() - start,
        }
        history.append(rec)
        print(json.dumps(rec), flush=True)

    net.eval()
    torch.save(net.state_dict(), os.path.splitext(args.out)[0] + ".pt")
    sample = np.random.permutation(len(xtr))[:200]
    a, b = platt(net, xtr[sample], ytr[sample])
    with torch.no_grad():
        mse = 0.0
        for i in range(0, len(xva), 16):
            p = torch.sigmoid(a * net(to_tensor(xva[i : i + 16])) + b)
            yt = torch.from_numpy(yva[i : i + 16]).float().unsqueeze(1)
            mse += ((p - yt) ** 2).mean().item() * len(p)
    print(f"calibration a={a:.4f} b={b:.4f}: val MSE {mse / len(xva):.5f}")
    exported = Exported(net, a, b).eval()
    dummy = torch.zeros(1, 3, 320, 320)
    torch.onnx.export(
        exported,
        dummy,
        args.out,
        input_names=["image"],
        output_names=["contour"],
        opset_version=17,
        dynamo=False,
    )
    summary = {
        "parameters": params,
        "macs": macs,
        "train_images": len(xtr),
        "val_images": len(xva),
        "epochs": args.epochs,
        "calibration": {"a": a, "b": b, "val_mse": mse / len(xva)},
        "seconds": time.time() - start,
        "history": history,
        "mean": MEAN,
        "std": STD,
    }
    with open(os.path.splitext(args.out)[0] + ".train.json", "w") as f:
        json.dump(summary, f, indent=1)
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes) in {summary['seconds']:.0f} s")


if __name__ == "__main__":
    main()
