#!/usr/bin/env python3
"""The three extractors as ONNX graphs built with onnx.helper, run by onnxruntime: the reference
framework of the agreement checks (VGG16) and of the speed benchmark (all three).

  onnx_models.py bench --model vgg16|efficientnet-lite0|mae-vit-b16 --batch 1,8 [--weights F] [--iters N]
prints one JSON line per batch size: {"model", "batch", "ms_per_image", "images_per_s", "threads"}.
  onnx_models.py serve --model M [--weights F]
keeps one session and answers `BATCH ITERS` lines on stdin with {"batch", "times"} (what
`vloc bench features` alternates its own passes with).
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

VGG16_LAYERS = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
OPSET = 17


class G:
    """A tiny graph builder: initialisers + nodes with generated names."""

    def __init__(self):
        self.nodes, self.inits, self.n = [], [], 0

    def init(self, arr, name=None):
        self.n += 1
        name = name or f"w{self.n}"
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(arr, dtype=np.float32), name))
        return name

    def const_i64(self, vals):
        self.n += 1
        name = f"c{self.n}"
        self.inits.append(numpy_helper.from_array(np.array(vals, dtype=np.int64), name))
        return name

    def op(self, kind, inputs, **attrs):
        self.n += 1
        out = f"t{self.n}"
        self.nodes.append(helper.make_node(kind, inputs, [out], **attrs))
        return out

    def model(self, inputs, outputs):
        g = helper.make_graph(self.nodes, "g", inputs, outputs, self.inits)
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
        m.ir_version = 8
        return m


def session(model, threads=None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def inp(name, c, s):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["n", c, s, s])


def out_info(name):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, None)


# ---------------------------------------------------------------- VGG16


def vgg16_graph(t):
    g = G()
    x, idx, cin = "x", 0, 3
    for l in VGG16_LAYERS:
        if l == "M":
            x = g.op("MaxPool", [x], kernel_shape=[2, 2], strides=[2, 2])
            idx += 1
            continue
        w, b = g.init(t[f"features.{idx}.weight"]), g.init(t[f"features.{idx}.bias"])
        x = g.op("Relu", [g.op("Conv", [x, w, b], kernel_shape=[3, 3], pads=[1, 1, 1, 1])])
        idx, cin = idx + 2, l
    pool5 = g.op("Identity", [x])
    f = g.op("Flatten", [x], axis=1)
    f = g.op("Relu", [g.op("Gemm", [f, g.init(t["classifier.0.weight"]), g.init(t["classifier.0.bias"])], transB=1)])
    fc7 = g.op("Relu", [g.op("Gemm", [f, g.init(t["classifier.3.weight"]), g.init(t["classifier.3.bias"])], transB=1)])
    return g.model([inp("x", 3, 224)], [out_info(fc7), out_info(pool5)])


def run_vgg16(t, x):
    s = session(vgg16_graph(t))
    fc7, pool5 = s.run(None, {"x": x})
    return fc7, pool5


# ---------------------------------------------------------------- EfficientNet-Lite0

LITE0_STAGES = [
    (1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40), (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192), (1, 3, 1, 6, 192, 320),
]


def same_pads(n, k, s):
    tot = max((math.ceil(n / s) - 1) * s + k - n, 0)
    return tot // 2, tot - tot // 2


def lite0_graph(t, size=224):
    g = G()
    lo, hi = g.init(np.array(0.0)), g.init(np.array(6.0))

    def conv_bn(x, wname, bnp, n, k, s, groups=1, act=True):
        a, b = same_pads(n, k, s)
        y = g.op("Conv", [x, g.init(t[wname])], kernel_shape=[k, k], strides=[s, s], pads=[a, a, b, b], group=groups)
        y = g.op("BatchNormalization", [y] + [g.init(t[f"{bnp}.{p}"]) for p in ("weight", "bias", "running_mean", "running_var")], epsilon=1e-3)
        return g.op("Clip", [y, lo, hi]) if act else y

    x = conv_bn("x", "_conv_stem.weight", "_bn0", size, 3, 2)
    n, i = math.ceil(size / 2), 0
    for reps, k, s, e, cin, cout in LITE0_STAGES:
        for r in range(reps):
            bi, bs = (cin, s) if r == 0 else (cout, 1)
            p = f"_blocks.{i}"
            y = x
            if e != 1:
                y = conv_bn(y, f"{p}._expand_conv.weight", f"{p}._bn0", n, 1, 1)
            y = conv_bn(y, f"{p}._depthwise_conv.weight", f"{p}._bn1", n, k, bs, groups=bi * e)
            n = math.ceil(n / bs)
            y = conv_bn(y, f"{p}._project_conv.weight", f"{p}._bn2", n, 1, 1, act=False)
            x = g.op("Add", [y, x]) if (bs == 1 and bi == cout) else y
            i += 1
    x = conv_bn(x, "_conv_head.weight", "_bn1", n, 1, 1)
    pooled = g.op("Flatten", [g.op("GlobalAveragePool", [x])], axis=1)
    logits = g.op("Gemm", [pooled, g.init(t["_fc.weight"]), g.init(t["_fc.bias"])], transB=1)
    return g.model([inp("x", 3, size)], [out_info(pooled), out_info(logits)])


# ---------------------------------------------------------------- MAE ViT encoder


def mae_graph(t, cfg, prefix="vit."):
    g = G()
    d, p, heads, layers = cfg["hidden"], cfg["patch"], cfg["heads"], cfg["layers"]
    hd = d // heads
    T = lambda k: t[prefix + k]
    x = g.op("Conv", ["x", g.init(T("embeddings.patch_embeddings.projection.weight")), g.init(T("embeddings.patch_embeddings.projection.bias"))], kernel_shape=[p, p], strides=[p, p])
    x = g.op("Transpose", [g.op("Flatten", [g.op("Transpose", [x], perm=[0, 2, 3, 1])], axis=1)], perm=[0, 1])  # (n, gh*gw*d)
    x = g.op("Reshape", [x, g.const_i64([0, -1, d])])
    pos = T("embeddings.position_embeddings")
    x = g.op("Add", [x, g.init(pos[:, 1:])])
    cls = g.init(T("embeddings.cls_token") + pos[:, :1])
    # Broadcast CLS to the batch: Expand to (n, 1, d) using the input's batch dim.
    shape = g.op("Shape", [x])
    n = g.op("Slice", [shape, g.const_i64([0]), g.const_i64([1])])
    cls_shape = g.op("Concat", [n, g.const_i64([1, d])], axis=0)
    h = g.op("Concat", [g.op("Expand", [cls, cls_shape]), x], axis=1)

    def ln(z, name):
        return g.op("LayerNormalization", [z, g.init(T(name + ".weight")), g.init(T(name + ".bias"))], axis=-1, epsilon=1e-12)

    def lin(z, name):
        return g.op("Add", [g.op("MatMul", [z, g.init(T(name + ".weight").T)]), g.init(T(name + ".bias"))])

    for i in range(layers):
        q = f"encoder.layer.{i}."
        y = ln(h, q + "layernorm_before")
        split = lambda z: g.op("Transpose", [g.op("Reshape", [z, g.const_i64([0, -1, heads, hd])])], perm=[0, 2, 1, 3])
        qs, ks, vs = (split(lin(y, q + f"attention.attention.{s}")) for s in ("query", "key", "value"))
        sc = g.op("Mul", [g.op("MatMul", [qs, g.op("Transpose", [ks], perm=[0, 1, 3, 2])]), g.init(np.array(1.0 / math.sqrt(hd)))])
        pr = g.op("Softmax", [sc], axis=-1)
        ctx = g.op("Reshape", [g.op("Transpose", [g.op("MatMul", [pr, vs])], perm=[0, 2, 1, 3]), g.const_i64([0, -1, d])])
        h = g.op("Add", [h, lin(ctx, q + "attention.output.dense")])
        y = lin(ln(h, q + "layernorm_after"), q + "intermediate.dense")
        y = g.op("Mul", [y, g.op("Mul", [g.init(np.array(0.5)), g.op("Add", [g.init(np.array(1.0)), g.op("Erf", [g.op("Div", [y, g.init(np.array(math.sqrt(2.0)))])])])])])
        h = g.op("Add", [h, lin(y, q + "output.dense")])
    h = ln(h, "layernorm")
    cls_out = g.op("Squeeze", [g.op("Slice", [h, g.const_i64([0]), g.const_i64([1]), g.const_i64([1])]), g.const_i64([1])])
    return g.model([inp("x", 3, cfg["image"])], [out_info(cls_out)])


MAE_BASE = dict(hidden=768, layers=12, heads=12, mlp=3072, patch=16, image=224)


# ---------------------------------------------------------------- benchmark


def bench_session(args):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import reference

    rng = np.random.default_rng(0)
    if args.model == "vgg16":
        model = vgg16_graph(reference.vgg_random(rng, 4096))
    elif args.model == "efficientnet-lite0":
        from safetensors.numpy import load_file

        model = lite0_graph(load_file(args.weights))
    elif args.model == "mae-vit-b16":
        model = mae_graph(reference.mae_random(rng, MAE_BASE), MAE_BASE)
    else:
        raise SystemExit(f"unknown model {args.model}")
    return session(model, args.threads), rng


def timed(s, x, iters):
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        s.run(None, {"x": x})
        times.append(time.perf_counter() - t0)
    return times


def bench(args):
    s, rng = bench_session(args)
    for b in [int(v) for v in args.batch.split(",")]:
        x = rng.normal(0, 1, (b, 3, 224, 224)).astype(np.float32)
        s.run(None, {"x": x})  # warm-up
        best = float(np.median(timed(s, x, args.iters)))
        print(json.dumps({"model": args.model, "batch": b, "ms_per_image": 1e3 * best / b, "images_per_s": b / best, "threads": args.threads}), flush=True)


def serve(args):
    """One session kept for the whole benchmark, so that its passes can alternate with vloc's in
    blocks a second or two apart: reads `BATCH ITERS` lines, answers each with
    {"batch", "times"} (seconds per pass; the first request of a batch size warms up first)."""
    s, rng = bench_session(args)
    inputs = {}
    print(json.dumps({"ready": args.model, "threads": args.threads}), flush=True)
    for line in sys.stdin:
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 2 or not all(p.isdigit() for p in parts) or int(parts[0]) == 0:
            print(json.dumps({"error": f"expected 'BATCH ITERS' (two positive integers), got {line.strip()!r}"}), flush=True)
            continue
        b, n = int(parts[0]), int(parts[1])
        if b not in inputs:
            inputs[b] = rng.normal(0, 1, (b, 3, 224, 224)).astype(np.float32)
            s.run(None, {"x": inputs[b]})  # warm-up
        print(json.dumps({"batch": b, "times": timed(s, inputs[b], n)}), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("bench")
    b.add_argument("--model", required=True)
    b.add_argument("--batch", default="1,8")
    b.add_argument("--weights")
    b.add_argument("--iters", type=int, default=3)
    b.add_argument("--threads", type=int, default=int(os.environ.get("RAYON_NUM_THREADS", "0")) or os.cpu_count())
    v = sub.add_parser("serve")
    v.add_argument("--model", required=True)
    v.add_argument("--weights")
    v.add_argument("--threads", type=int, default=int(os.environ.get("RAYON_NUM_THREADS", "0")) or os.cpu_count())
    args = ap.parse_args()
    serve(args) if args.cmd == "serve" else bench(args)


if __name__ == "__main__":
    main()
