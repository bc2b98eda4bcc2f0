#!/usr/bin/env python3
"""Build tiny ONNX detector models with fixed weights, and the detections they must produce.

Usage: make_models.py OUT_DIR

Each model is  images[1,3,H,W] -> GlobalAveragePool -> Flatten -> Gemm(W, b) -> Reshape
(-> Transpose), i.e. a raw head output that is a fixed linear function of the per-channel means
of the model input. The score channels have zero weights (their values are planted in b: which
candidates pass the threshold and NMS does not depend on the image); the box channels have
non-zero weights, so the boxes move with the preprocessing (resize, padding, channel order,
normalisation, bit depth) and a wrong step shows up as wrong boxes.

For every test case (model + image + flags) this script computes the expected detections
independently of focusd, with numpy in float64, straight from the decoder formulas in
shared/data/README.md and the family conventions, and writes OUT_DIR/cases.json.
Needs the `onnx` and `numpy` Python packages.
"""
import json
import math
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

RNG = np.random.default_rng(20260613)


# ---------------------------------------------------------------------------- models

def linear_head(path, in_w, in_h, out_dims, weight, bias, perm=None, output_name="output"):
    """Write a model whose output = Reshape(mean_c(input) @ weight + bias) [Transpose perm]."""
    k = int(np.prod(out_dims))
    assert weight.shape == (3, k) and bias.shape == (k,)
    nodes = [
        helper.make_node("GlobalAveragePool", ["images"], ["gap"]),
        helper.make_node("Flatten", ["gap"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "W", "B"], ["lin"]),
    ]
    inits = [
        numpy_helper.from_array(weight.astype(np.float32), "W"),
        numpy_helper.from_array(bias.astype(np.float32), "B"),
        numpy_helper.from_array(np.array([1] + list(out_dims), dtype=np.int64), "shape"),
    ]
    final_shape = [1] + list(out_dims)
    if perm is None:
        nodes.append(helper.make_node("Reshape", ["lin", "shape"], [output_name]))
    else:
        nodes.append(helper.make_node("Reshape", ["lin", "shape"], ["reshaped"]))
        nodes.append(helper.make_node("Transpose", ["reshaped"], [output_name], perm=perm))
        final_shape = [final_shape[p] for p in perm]
    graph = helper.make_graph(
        nodes,
        "tiny_head",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, in_h, in_w])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, final_shape)],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return final_shape


def box_weights(k, box_mask, magnitude):
    """Random weights on the box entries only (fixed seed), zero on score entries."""
    w = RNG.uniform(-magnitude, magnitude, size=(3, k))
    w[:, ~box_mask] = 0.0
    return w


# ----------------------------------------------------------- preprocessing (reference)

def input_means(img, spec):
    """Per-model-channel mean of the preprocessed input for a uniform-colour image.

    A uniform image stays uniform under any resize, so the mean only depends on how much of the
    input is content and how much is padding.
    """
    w, h = img["width"], img["height"]
    iw, ih = spec["input"]
    if img["channels"] == 1:
        rgb = [img["value"]] * 3
    else:
        rgb = list(img["rgb"])
    scale255 = 255.0 / 65535.0 if img["bit_depth"] == 16 else 1.0
    rgb = [v * scale255 for v in rgb]
    if spec["resize"] == "stretch":
        nw, nh = iw, ih
        sx, sy, ox, oy = iw / w, ih / h, 0.0, 0.0
    else:
        r = min(iw / w, ih / h)
        nw = min(max(int(math.floor(w * r + 0.5)), 1), iw)
        nh = min(max(int(math.floor(h * r + 0.5)), 1), ih)
        if spec["anchor"] == "centre":
            ox, oy = (iw - nw) // 2, (ih - nh) // 2
        else:
            ox, oy = 0, 0
        sx, sy = nw / w, nh / h
    content = nw * nh / (iw * ih)
    order = [0, 1, 2] if spec["order"] == "rgb" else [2, 1, 0]
    means = []
    for c in range(3):
        v = rgb[order[c]]
        m = content * v + (1.0 - content) * spec["pad"]
        means.append((m * spec["scale"] - spec["mean"][c]) / spec["std"][c])
    return np.array(means, dtype=np.float64), (sx, sy, float(ox), float(oy))


# ------------------------------------------------------------------- decoders (reference)

def sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def ref_decode(family, raw, in_w, in_h, thr):
    """raw: float64 array with the model's output shape. Returns [(cls, score, [x0,y0,x1,y1])]."""
    out = []
    if family == "yolov8":
        _, ch, n = raw.shape
        for a in range(n):
            cls = raw[0, 4:, a]
            c = int(np.argmax(cls))
            s = float(cls[c])
            if s >= thr:
                cx, cy, w, h = raw[0, :4, a]
                out.append((c, s, [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]))
    elif family in ("yolov5", "yolox"):
        _, n, ch = raw.shape
        cells = []
        if family == "yolox":
            for s in (8, 16, 32):
                gw, gh = -(-in_w // s), -(-in_h // s)
                for gy in range(gh):
                    for gx in range(gw):
                        cells.append((gx, gy, s))
            assert len(cells) == n
        for a in range(n):
            row = raw[0, a]
            obj = row[4]
            c = int(np.argmax(row[5:]))
            s = float(obj * row[5 + c])
            if obj >= thr and s >= thr:
                if family == "yolox":
                    gx, gy, st = cells[a]
                    cx, cy = (row[0] + gx) * st, (row[1] + gy) * st
                    w, h = math.exp(row[2]) * st, math.exp(row[3]) * st
                else:
                    cx, cy, w, h = row[:4]
                out.append((c, s, [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]))
    elif family == "fastestdet":
        _, ch, gh, gw = raw.shape
        for r in range(gh):
            for col in range(gw):
                v = raw[0, :, r, col]
                c = int(np.argmax(v[5:]))
                s = float(v[0] ** 0.6 * v[5 + c] ** 0.4)
                if s >= thr:
                    cx = (col + math.tanh(v[1])) / gw * in_w
                    cy = (r + math.tanh(v[2])) / gh * in_h
                    w, h = sigmoid(v[3]) * in_w, sigmoid(v[4]) * in_h
                    out.append((c, s, [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]))
    return out


def iou(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    ua = max(0.0, a[2] - a[0]) * max(0.0, a[3] - a[1]) + max(0.0, b[2] - b[0]) * max(0.0, b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def expected(case, model):
    spec = model["spec"]
    iw, ih = spec["input"]
    means, (sx, sy, ox, oy) = input_means(case["image"], spec)
    raw = (means @ model["weight"] + model["bias"]).reshape([1] + list(model["dims"]))
    if model.get("perm") is not None:
        raw = np.transpose(raw, model["perm"])
    family = case.get("family", model["family"])
    dets = ref_decode(family, raw, iw, ih, case["threshold"])
    w, h = case["image"]["width"], case["image"]["height"]
    mapped = []
    for c, s, b in dets:
        bx = [
            min(max((b[0] - ox) / sx, 0.0), w),
            min(max((b[1] - oy) / sy, 0.0), h),
            min(max((b[2] - ox) / sx, 0.0), w),
            min(max((b[3] - oy) / sy, 0.0), h),
        ]
        if (bx[2] - bx[0]) > 0 and (bx[3] - bx[1]) > 0:
            mapped.append((c, s, bx))
    mapped.sort(key=lambda d: (-d[1], d[0]))
    kept = []
    for d in mapped:
        if all(not (k[0] == d[0] and iou(k[2], d[2]) > 0.45) for k in kept):
            kept.append(d)
    return [{"class_id": c, "score": s, "box": b} for c, s, b in kept]


# ------------------------------------------------------------------------------ main

def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    models = {}

    def names(name, count):
        p = os.path.join(out_dir, name + ".names")
        with open(p, "w") as f:
            f.write("\n".join(f"{name}_class{i}" for i in range(count)) + "\n")
        return p

    # --- YOLOX: 64x64, 3 classes, anchors 8x8 + 4x4 + 2x2 = 84, row = 8 values.
    c, n = 3, 84
    base = np.zeros((n, 5 + c))
    base[:, 4] = 0.05  # objectness: background
    base[:, 5:] = 0.1
    plant = {  # anchor: (tx, ty, tw, th, obj, classes)
        10: (0.3, 0.6, 0.2, 0.1, 0.95, (0.9, 0.05, 0.1)),    # s8 cell (2,1): class 0, 0.855
        11: (-0.2, 0.5, 0.25, 0.05, 0.9, (0.8, 0.1, 0.1)),   # s8 cell (3,1): class 0 dup -> NMS
        70: (0.5, 0.5, 0.1, -0.2, 0.8, (0.1, 0.1, 0.75)),    # s16 cell (2,1): class 2, 0.6
        81: (0.4, 0.3, -0.1, 0.4, 0.7, (0.1, 0.9, 0.1)),     # s32 cell (1,0): class 1, 0.63
        40: (0.5, 0.5, 0.0, 0.0, 0.5, (0.5, 0.2, 0.1)),      # 0.25 < threshold 0.3
    }
    for a, (tx, ty, tw, th, obj, cls) in plant.items():
        base[a, :4] = (tx, ty, tw, th)
        base[a, 4] = obj
        base[a, 5:] = cls
    mask = np.zeros((n, 5 + c), dtype=bool)
    mask[:, :2] = True
    mag = np.zeros((n, 5 + c))
    mag[:, :2] = 0.004   # tx, ty per unit of the 0..255 input mean
    mag[:, 2:4] = 0.0005  # tw, th
    w = RNG.uniform(-1.0, 1.0, size=(3, n * (5 + c))) * mag.reshape(-1)
    mean_ref = np.array([120.0, 110.0, 100.0])
    bias = base.reshape(-1) - mean_ref @ w
    spec = {"input": [64, 64], "resize": "letterbox", "anchor": "top-left", "pad": 114.0,
            "order": "bgr", "scale": 1.0, "mean": [0, 0, 0], "std": [1, 1, 1]}
    models["yolox"] = {"family": "yolox", "dims": [n, 5 + c], "weight": w, "bias": bias,
                       "spec": spec, "classes": names("yolox", c)}

    # --- YOLOv5: 64x64, 2 classes, 6 anchors, row = 7 values, boxes in pixels.
    c, n = 2, 6
    base = np.array([
        [20.0, 24.0, 16.0, 20.0, 0.9, 0.2, 0.95],   # class 1, 0.855
        [22.0, 25.0, 16.0, 18.0, 0.8, 0.1, 0.9],    # class 1 dup -> NMS
        [48.0, 10.0, 30.0, 12.0, 0.85, 0.8, 0.3],   # class 0, 0.68 (left/top clipped? no)
        [60.0, 60.0, 20.0, 20.0, 0.7, 0.9, 0.1],    # class 0, 0.63, runs off the corner
        [30.0, 30.0, 10.0, 10.0, 0.2, 0.9, 0.9],    # obj below threshold
        [10.0, 50.0, 8.0, 8.0, 0.5, 0.5, 0.3],      # 0.25 below threshold
    ])
    mask = np.zeros_like(base, dtype=bool)
    mask[:, :4] = True
    w = box_weights(base.size, mask.reshape(-1), 2.0)  # per unit of the /255 input mean
    bias = base.reshape(-1) - np.array([0.5, 0.4, 0.3]) @ w
    spec = {"input": [64, 64], "resize": "letterbox", "anchor": "centre", "pad": 114.0,
            "order": "rgb", "scale": 1.0 / 255.0, "mean": [0, 0, 0], "std": [1, 1, 1]}
    models["yolov5"] = {"family": "yolov5", "dims": [n, 5 + c], "weight": w, "bias": bias,
                        "spec": spec, "classes": names("yolov5", c)}

    # --- YOLOv8: 96x64 input (W x H), 4 classes, 5 anchors, output [1, 8, 5] via Transpose.
    c, n = 4, 5
    cols = np.array([  # per anchor: cx, cy, w, h, class scores
        [30.0, 20.0, 20.0, 16.0, 0.1, 0.2, 0.88, 0.1],
        [70.0, 40.0, 30.0, 30.0, 0.7, 0.1, 0.1, 0.1],
        [72.0, 42.0, 28.0, 30.0, 0.1, 0.1, 0.1, 0.65],  # other class: survives NMS
        [90.0, 5.0, 20.0, 20.0, 0.1, 0.5, 0.1, 0.1],    # off the top-right corner
        [50.0, 50.0, 10.0, 10.0, 0.2, 0.2, 0.2, 0.2],   # below threshold
    ])
    # The Gemm produces [N, 4+C] row-major; Transpose (0, 2, 1) gives [1, 4+C, N].
    mask = np.zeros_like(cols, dtype=bool)
    mask[:, :4] = True
    w = box_weights(cols.size, mask.reshape(-1), 2.0)
    bias = cols.reshape(-1) - np.array([0.3, 0.5, 0.7]) @ w
    spec = {"input": [96, 64], "resize": "letterbox", "anchor": "centre", "pad": 114.0,
            "order": "rgb", "scale": 1.0 / 255.0, "mean": [0, 0, 0], "std": [1, 1, 1]}
    models["yolov8"] = {"family": "yolov8", "dims": [n, 4 + c], "perm": [0, 2, 1], "weight": w,
                        "bias": bias, "spec": spec, "classes": names("yolov8", c)}

    # --- FastestDet: 64x64 input, 4x4 grid, 3 classes, output [1, 8, 4, 4].
    c, gh, gw = 3, 4, 4
    grid = np.zeros((5 + c, gh, gw))
    grid[0] = 0.02
    grid[5:] = 1.0 / 3.0
    for (r, col), (obj, tx, ty, tw, th, cls) in {
        (1, 1): (0.9, 0.2, -0.3, -0.5, 0.3, (0.1, 0.85, 0.05)),
        (1, 2): (0.8, -0.6, -0.2, -0.4, 0.2, (0.1, 0.8, 0.1)),   # same class, overlaps -> NMS
        (3, 0): (0.7, -0.4, 0.5, -1.0, -1.2, (0.6, 0.2, 0.2)),
        (0, 3): (0.3, 0.0, 0.0, 0.0, 0.0, (0.2, 0.2, 0.6)),     # 0.3^.6 * 0.6^.4 = 0.39 < 0.5
    }.items():
        grid[:, r, col] = (obj, tx, ty, tw, th) + cls
    mask = np.zeros_like(grid, dtype=bool)
    mask[1:5] = True
    w = box_weights(grid.size, mask.reshape(-1), 0.1)
    bias = grid.reshape(-1) - np.array([0.2, 0.5, 0.8]) @ w
    spec = {"input": [64, 64], "resize": "stretch", "anchor": "top-left", "pad": 0.0,
            "order": "bgr", "scale": 1.0 / 255.0, "mean": [0, 0, 0], "std": [1, 1, 1]}
    models["fastestdet"] = {"family": "fastestdet", "dims": [5 + c, gh, gw], "weight": w,
                            "bias": bias, "spec": spec, "classes": names("fastestdet", c)}

    for key, m in models.items():
        m["path"] = os.path.join(out_dir, f"tiny_{key}.onnx")
        m["shape"] = linear_head(m["path"], m["spec"]["input"][0], m["spec"]["input"][1],
                                 m["dims"], m["weight"], m["bias"], perm=m.get("perm"))

    # A model whose output fits no decoder ([1, 3, 4] for any family).
    bad_path = os.path.join(out_dir, "bad_shape.onnx")
    linear_head(bad_path, 64, 64, [3, 4], np.zeros((3, 12)), np.zeros(12))

    # A model taking uint8 input (focusd feeds float32 only).
    graph = helper.make_graph(
        [helper.make_node("Cast", ["images"], ["f"], to=TensorProto.FLOAT),
         helper.make_node("GlobalAveragePool", ["f"], ["output"])],
        "uint8_input",
        [helper.make_tensor_value_info("images", TensorProto.UINT8, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 3, 1, 1])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, os.path.join(out_dir, "uint8_input.onnx"))

    def rgb_image(wd, ht, rgb, bits=8):
        return {"width": wd, "height": ht, "channels": 3, "bit_depth": bits, "rgb": rgb}

    def grey_image(wd, ht, value, bits=8):
        return {"width": wd, "height": ht, "channels": 1, "bit_depth": bits, "value": value}

    cases = [
        ("yolox_same_size", "yolox", rgb_image(64, 64, [200, 100, 50]), 0.3, True),
        ("yolox_letterbox_wide", "yolox", rgb_image(128, 64, [30, 60, 90]), 0.3, True),
        # 16-bit grey: samples v·257 are exactly v on the 0..255 scale.
        ("yolox_grey16_tall", "yolox", grey_image(32, 64, 180 * 257, 16), 0.3, False),
        ("yolov5_letterbox", "yolov5", rgb_image(96, 64, [10, 140, 250]), 0.3, True),
        ("yolov8_same_size", "yolov8", rgb_image(96, 64, [90, 180, 30]), 0.3, True),
        ("yolov8_letterbox_square", "yolov8", rgb_image(64, 64, [250, 5, 128]), 0.3, True),
        ("fastestdet_stretch", "fastestdet", rgb_image(128, 96, [40, 160, 220]), 0.5, True),
        ("fastestdet_grey8", "fastestdet", grey_image(48, 80, 77), 0.5, True),
    ]
    out_cases = []
    for name, key, img, thr, with_classes in cases:
        m = models[key]
        case = {"name": name, "model": m["path"], "family": m["family"], "image": img,
                "threshold": thr, "input_size": m["spec"]["input"],
                "classes": m["classes"] if with_classes else None}
        case["expected"] = expected(case, m)
        assert case["expected"], name
        out_cases.append(case)
    # Same model and image, read as YOLOv5 instead of YOLOX: the same [1, 84, 8] output means
    # something else, so the family must come from the user.
    m = models["yolox"]
    case = {"name": "yolox_model_read_as_yolov5", "model": m["path"], "family": "yolov5",
            "image": rgb_image(64, 64, [200, 100, 50]), "threshold": 0.3,
            "input_size": m["spec"]["input"], "classes": m["classes"]}
    # YOLOv5 conventions differ (RGB, /255, centred letterbox): compute with those.
    v5 = dict(m)
    v5["spec"] = dict(models["yolov5"]["spec"], input=m["spec"]["input"])
    case["expected"] = expected(case, v5)
    out_cases.append(case)

    with open(os.path.join(out_dir, "cases.json"), "w") as f:
        json.dump({"cases": out_cases, "bad_shape_model": bad_path,
                   "shapes": {k: m["shape"] for k, m in models.items()}}, f, indent=1)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
