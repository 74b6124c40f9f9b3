#!/usr/bin/env python3
"""Independent reference outputs for the candle feature extractors (tests/features.rs).

No PyTorch (5.6 GB here): EfficientNet-Lite0 and the MAE ViT encoder are written in plain numpy
(float64, BatchNorm *not* folded, padding done with np.pad: a different formulation from the Rust
one), VGG16 runs as an onnxruntime graph built with onnx.helper (see onnx_models.py).

Each subcommand writes `<out>/<model>.safetensors` with the input batch and the expected outputs,
plus, for the random-weight models, the weight files in the checkpoint key layouts to load.

  reference.py lite0 --weights models/efficientnet-lite0.safetensors --out DIR
  reference.py vgg16 --out DIR        (random weights: torchvision .safetensors + zip .pth, timm .safetensors)
  reference.py mae --out DIR          (random weights, small ViT: depth 2, hidden 64, 224 px, HF keys)
  reference.py photos --out DIR       (real photos shipped by scikit-image: chelsea.png, coffee.png)
"""
import argparse
import math
import os
import sys

import numpy as np
from safetensors.numpy import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def c(a):
    return np.ascontiguousarray(a, dtype=np.float32)


# ---------------------------------------------------------------- EfficientNet-Lite0 (numpy)

LITE0_STAGES = [  # repeats, kernel, stride, expand, in, out (efficientnet_lite_builder.py)
    (1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40), (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192), (1, 3, 1, 6, 192, 320),
]


def same_pad(x, k, s):
    """TF SAME: output ceil(n/s); the odd pixel of padding goes after."""
    h, w = x.shape[2:]
    ph = max((math.ceil(h / s) - 1) * s + k - h, 0)
    pw = max((math.ceil(w / s) - 1) * s + k - w, 0)
    return np.pad(x, ((0, 0), (0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2)))


def bn(x, t, p, eps=1e-3):
    g, b, m, v = (t[f"{p}.{n}"].astype(np.float64) for n in ("weight", "bias", "running_mean", "running_var"))
    sh = (1, -1, 1, 1)
    return (x - m.reshape(sh)) / np.sqrt(v.reshape(sh) + eps) * g.reshape(sh) + b.reshape(sh)


def relu6(x):
    return np.clip(x, 0.0, 6.0)


def conv_full(x, w, s):
    """Dense conv, already padded input, by summing kernel taps (no im2col)."""
    n, cin, h, wd = x.shape
    cout, _, k, _ = w.shape
    oh, ow = (h - k) // s + 1, (wd - k) // s + 1
    out = np.zeros((n, cout, oh, ow))
    for ky in range(k):
        for kx in range(k):
            patch = x[:, :, ky:ky + s * (oh - 1) + 1:s, kx:kx + s * (ow - 1) + 1:s]
            out += np.einsum("nchw,oc->nohw", patch, w[:, :, ky, kx])
    return out


def conv_dw(x, w, s):
    n, ch, h, wd = x.shape
    k = w.shape[2]
    oh, ow = (h - k) // s + 1, (wd - k) // s + 1
    out = np.zeros((n, ch, oh, ow))
    for ky in range(k):
        for kx in range(k):
            out += x[:, :, ky:ky + s * (oh - 1) + 1:s, kx:kx + s * (ow - 1) + 1:s] * w[:, 0, ky, kx].reshape(1, -1, 1, 1)
    return out


def conv_1x1(x, w):
    return np.einsum("nchw,oc->nohw", x, w[:, :, 0, 0])


def lite0_forward(t, x):
    t = {k: v.astype(np.float64) for k, v in t.items()}
    h = relu6(bn(conv_full(same_pad(x, 3, 2), t["_conv_stem.weight"], 2), t, "_bn0"))
    i = 0
    for reps, k, s, e, cin, cout in LITE0_STAGES:
        for r in range(reps):
            bi, bs = (cin, s) if r == 0 else (cout, 1)
            p = f"_blocks.{i}"
            y = h
            if e != 1:
                y = relu6(bn(conv_1x1(y, t[f"{p}._expand_conv.weight"]), t, f"{p}._bn0"))
            y = relu6(bn(conv_dw(same_pad(y, k, bs), t[f"{p}._depthwise_conv.weight"], bs), t, f"{p}._bn1"))
            y = bn(conv_1x1(y, t[f"{p}._project_conv.weight"]), t, f"{p}._bn2")
            if bs == 1 and bi == cout:
                y = y + h
            h = y
            i += 1
    h = relu6(bn(conv_1x1(h, t["_conv_head.weight"]), t, "_bn1"))
    pooled = h.mean(axis=(2, 3))
    logits = pooled @ t["_fc.weight"].T + t["_fc.bias"]
    return pooled, logits


def cmd_lite0(args):
    t = load_file(args.weights)
    rng = np.random.default_rng(args.seed)
    # Two 224x224 images in the model's input range ((x - 127) / 128 of 0..255 pixels).
    x = (rng.integers(0, 256, size=(2, 3, 224, 224)).astype(np.float64) - 127.0) / 128.0
    pooled, logits = lite0_forward(t, x)
    save_file({"input": c(x), "pooled": c(pooled), "logits": c(logits)}, os.path.join(args.out, "lite0.safetensors"))


# ---------------------------------------------------------------- VGG16 (onnxruntime, random weights)


def vgg_random(rng, fc):
    from onnx_models import VGG16_LAYERS

    t, cin, idx = {}, 3, 0
    for l in VGG16_LAYERS:
        if l == "M":
            idx += 1
            continue
        t[f"features.{idx}.weight"] = rng.normal(0, math.sqrt(2.0 / (cin * 9)), (l, cin, 3, 3))
        t[f"features.{idx}.bias"] = rng.normal(0, 0.01, l)
        cin, idx = l, idx + 2
    t["classifier.0.weight"] = rng.normal(0, math.sqrt(2.0 / (cin * 49)), (fc, cin * 49))
    t["classifier.0.bias"] = rng.normal(0, 0.01, fc)
    t["classifier.3.weight"] = rng.normal(0, math.sqrt(2.0 / fc), (fc, fc))
    t["classifier.3.bias"] = rng.normal(0, 0.01, fc)
    t["classifier.6.weight"] = rng.normal(0, math.sqrt(1.0 / fc), (10, fc))
    t["classifier.6.bias"] = np.zeros(10)
    return {k: c(v) for k, v in t.items()}


def to_timm(t):
    """timm vgg16.tv_in1k layout: classifier.0 -> pre_logits.fc1 as a 7x7 conv, classifier.3 ->
    pre_logits.fc2 as a 1x1 conv, classifier.6 -> head.fc."""
    out = {k: v for k, v in t.items() if k.startswith("features.")}
    fc = t["classifier.0.weight"].shape[0]
    out["pre_logits.fc1.weight"] = c(t["classifier.0.weight"].reshape(fc, -1, 7, 7))
    out["pre_logits.fc1.bias"] = t["classifier.0.bias"]
    out["pre_logits.fc2.weight"] = c(t["classifier.3.weight"].reshape(fc, fc, 1, 1))
    out["pre_logits.fc2.bias"] = t["classifier.3.bias"]
    out["head.fc.weight"] = t["classifier.6.weight"]
    out["head.fc.bias"] = t["classifier.6.bias"]
    return out


def save_torch_zip(tensors, path):
    """A PyTorch >= 1.6 zip checkpoint of a plain state dict, written without torch: data.pkl holds
    an OrderedDict of torch._utils._rebuild_tensor_v2(storage, 0, size, stride) calls with the
    storages as persistent ids, each storage's bytes in archive/data/<key>."""
    import collections
    import io
    import pickle
    import types
    import zipfile

    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    class FloatStorage:
        pass

    def _rebuild_tensor_v2(*a):
        raise RuntimeError("write-only stand-in")

    FloatStorage.__module__, FloatStorage.__qualname__ = "torch", "FloatStorage"
    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
    torch.FloatStorage, utils._rebuild_tensor_v2, torch._utils = FloatStorage, _rebuild_tensor_v2, utils
    saved = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules["torch"], sys.modules["torch._utils"] = torch, utils

    class StorageRef:
        def __init__(self, key, numel):
            self.key, self.numel = key, numel

    class TensorRef:
        def __init__(self, key, arr):
            self.storage = StorageRef(key, arr.size)
            self.shape = arr.shape
            self.stride = tuple(s // arr.itemsize for s in arr.strides)

        def __reduce__(self):
            return (_rebuild_tensor_v2, (self.storage, 0, self.shape, self.stride, False, collections.OrderedDict()))

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, StorageRef):
                return ("storage", FloatStorage, obj.key, "cpu", obj.numel)
            return None

    try:
        state = collections.OrderedDict((k, TensorRef(str(i), v)) for i, (k, v) in enumerate(tensors.items()))
        buf = io.BytesIO()
        Pickler(buf, protocol=2).dump(state)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/version", "3\n")
        for i, v in enumerate(tensors.values()):
            z.writestr(f"archive/data/{i}", c(v).tobytes())


def cmd_vgg16(args):
    from onnx_models import run_vgg16

    rng = np.random.default_rng(args.seed)
    out = {}
    # Full size (fc 4096) torchvision layout as safetensors: the real-size check.
    full = vgg_random(rng, 4096)
    save_file(full, os.path.join(args.out, "vgg16_tv.safetensors"))
    x = c(rng.normal(0, 1, (2, 3, 224, 224)))
    fc7, pool5 = run_vgg16(full, x)
    out.update(input=x, fc7=fc7, pool5=pool5)
    # Narrow fc (512) weights for the layout checks: timm safetensors and torchvision zip .pth.
    small = vgg_random(rng, 512)
    save_file(to_timm(small), os.path.join(args.out, "vgg16_timm_small.safetensors"))
    save_torch_zip(small, os.path.join(args.out, "vgg16_tv_small.pth"))
    x1 = c(rng.normal(0, 1, (1, 3, 224, 224)))
    fc7s, _ = run_vgg16(small, x1)
    out.update(input_small=x1, fc7_small=fc7s)
    save_file(out, os.path.join(args.out, "vgg16.safetensors"))


# ---------------------------------------------------------------- MAE ViT encoder (numpy, random weights)


def sincos_2d(dim, grid, cls=True):
    """MAE's fixed 2-D sin-cos position embeddings (get_2d_sincos_pos_embed), CLS row zero."""
    # As MAE/HF write it: grid = meshgrid(grid_w, grid_h) ("xy": grid[0] varies along a row, i.e.
    # is the column index), emb = concat(1d(grid[0]), 1d(grid[1])).
    g0, g1 = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64))

    def one(d, pos):
        omega = 1.0 / 10000 ** (np.arange(d // 2, dtype=np.float64) / (d / 2.0))
        out = np.einsum("m,d->md", pos.reshape(-1), omega)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    emb = np.concatenate([one(dim // 2, g0), one(dim // 2, g1)], axis=1)
    if cls:
        emb = np.concatenate([np.zeros((1, dim)), emb], axis=0)
    return emb


MAE_SMALL = dict(hidden=64, layers=2, heads=4, mlp=128, patch=16, image=224)


def mae_random(rng, cfg, prefix="vit."):
    d, m, p = cfg["hidden"], cfg["mlp"], cfg["patch"]
    g = cfg["image"] // p
    t = {
        "embeddings.cls_token": rng.normal(0, 0.02, (1, 1, d)),
        "embeddings.position_embeddings": sincos_2d(d, g)[None],
        "embeddings.patch_embeddings.projection.weight": rng.normal(0, math.sqrt(1.0 / (3 * p * p)), (d, 3, p, p)),
        "embeddings.patch_embeddings.projection.bias": rng.normal(0, 0.02, d),
        "layernorm.weight": 1 + rng.normal(0, 0.1, d),
        "layernorm.bias": rng.normal(0, 0.1, d),
    }
    for i in range(cfg["layers"]):
        q = f"encoder.layer.{i}."
        for name, (o, n) in {
            "attention.attention.query": (d, d), "attention.attention.key": (d, d),
            "attention.attention.value": (d, d), "attention.output.dense": (d, d),
            "intermediate.dense": (m, d), "output.dense": (d, m),
        }.items():
            t[q + name + ".weight"] = rng.normal(0, math.sqrt(1.0 / n), (o, n))
            t[q + name + ".bias"] = rng.normal(0, 0.02, o)
        for ln in ("layernorm_before", "layernorm_after"):
            t[q + ln + ".weight"] = 1 + rng.normal(0, 0.1, d)
            t[q + ln + ".bias"] = rng.normal(0, 0.1, d)
    return {prefix + k: c(v) for k, v in t.items()}


def layernorm(x, w, b, eps=1e-12):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def gelu(x):
    from math import erf

    return 0.5 * x * (1.0 + np.vectorize(erf)(x / math.sqrt(2.0)))


def mae_forward(t, x, cfg, prefix="vit."):
    t = {k[len(prefix):]: v.astype(np.float64) for k, v in t.items()}
    d, p, heads = cfg["hidden"], cfg["patch"], cfg["heads"]
    n, _, hh, ww = x.shape
    gh, gw = hh // p, ww // p
    # Patchify as a reshape (not a conv): (n, 3, gh, p, gw, p) -> (n, gh*gw, 3*p*p).
    patches = x.reshape(n, 3, gh, p, gw, p).transpose(0, 2, 4, 1, 3, 5).reshape(n, gh * gw, 3 * p * p)
    w = t["embeddings.patch_embeddings.projection.weight"].reshape(d, -1)
    emb = patches @ w.T + t["embeddings.patch_embeddings.projection.bias"]
    pos = t["embeddings.position_embeddings"][0]
    emb = emb + pos[1:]
    cls = t["embeddings.cls_token"][0] + pos[:1]
    h = np.concatenate([np.broadcast_to(cls, (n, 1, d)), emb], axis=1)
    hd = d // heads
    for i in range(cfg["layers"]):
        q = f"encoder.layer.{i}."
        lin = lambda z, name: z @ t[q + name + ".weight"].T + t[q + name + ".bias"]
        y = layernorm(h, t[q + "layernorm_before.weight"], t[q + "layernorm_before.bias"])
        qs, ks, vs = (lin(y, f"attention.attention.{s}").reshape(n, -1, heads, hd).transpose(0, 2, 1, 3) for s in ("query", "key", "value"))
        sc = qs @ ks.transpose(0, 1, 3, 2) / math.sqrt(hd)
        sc = np.exp(sc - sc.max(-1, keepdims=True))
        sc = sc / sc.sum(-1, keepdims=True)
        ctx = (sc @ vs).transpose(0, 2, 1, 3).reshape(n, -1, d)
        h = h + lin(ctx, "attention.output.dense")
        y = layernorm(h, t[q + "layernorm_after.weight"], t[q + "layernorm_after.bias"])
        h = h + lin(gelu(lin(y, "intermediate.dense")), "output.dense")
    h = layernorm(h, t["layernorm.weight"], t["layernorm.bias"])
    return h[:, 0], h[:, 1:].mean(1)


def cmd_mae(args):
    rng = np.random.default_rng(args.seed)
    cfg = MAE_SMALL
    t = mae_random(rng, cfg)
    save_file(t, os.path.join(args.out, "mae_small.safetensors"))
    # Also the ViTMAEModel layout (no `vit.` prefix) for the key-layout check.
    save_file({k[4:]: v for k, v in t.items()}, os.path.join(args.out, "mae_small_noprefix.safetensors"))
    x = c(rng.normal(0, 1, (2, 3, cfg["image"], cfg["image"])))
    cls, mean = mae_forward(t, x, cfg)
    save_file({"input": x, "cls": c(cls), "mean": c(mean)}, os.path.join(args.out, "mae.safetensors"))


def cmd_photos(args):
    """Copy real photos shipped inside scikit-image (no download) for the ImageNet sanity check."""
    import shutil

    from skimage import data

    src = os.path.dirname(data.__file__)
    for name in ("chelsea.png", "coffee.png"):
        shutil.copy(os.path.join(src, name), os.path.join(args.out, name))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("lite0", "vgg16", "mae", "photos"):
        s = sub.add_parser(name)
        s.add_argument("--out", required=True)
        s.add_argument("--seed", type=int, default=7)
        if name == "lite0":
            s.add_argument("--weights", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    {"lite0": cmd_lite0, "vgg16": cmd_vgg16, "mae": cmd_mae, "photos": cmd_photos}[args.cmd](args)


if __name__ == "__main__":
    main()
