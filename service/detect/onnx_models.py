"""ONNX detectors through onnxruntime, with one small adapter per model family.

Families (detected from the model's input/output signature, or named with ``family=``):

* ``yolox``: Megvii YOLOX exports.  One input [1, 3, H, W]; one output [1, N, 5 + classes] of raw grid
  terms (N = sum over strides 8, 16, 32 of (H/s)(W/s)).  Pre-processing: BGR, no normalisation, letterbox to
  the top-left corner padded with 114.  Decoding: cx = (x + gx) s, cy = (y + gy) s, w = exp(w) s,
  h = exp(h) s; score = objectness x class score (both already sigmoided).
* ``yolov8``: Ultralytics YOLOv8 / YOLO11 detect exports.  One input [1, 3, H, W]; one output
  [1, 4 + classes, N], boxes already decoded (cx, cy, w, h in input pixels), class scores sigmoided, no
  objectness.  Pre-processing: RGB / 255, letterbox centred, padded with 114.
* ``yolov8-seg``: the same plus mask coefficients ([1, 4 + classes + M, N]) and a prototype output
  [1, M, mh, mw]; mask = coefficients . prototypes, cut to the box, thresholded at logit 0, and its
  outline (largest external contour) becomes the detection's contour.
* ``maskrcnn``: Mask R-CNN R-50-FPN of the ONNX model zoo (maskrcnn-benchmark export).  One input
  [3, H, W] (BGR minus the Caffe means, shorter side scaled to 800, padded to a multiple of 32); outputs
  boxes [N, 4], labels [N] (COCO ids with background 0: car 3, motorcycle 4, bus 6, truck 8), scores [N]
  and masks [N, 1, 28, 28] (probabilities over the box, pasted with one pixel of padding).  The same
  layout without masks (Faster R-CNN of the zoo) is accepted; its contours are the box corners.

Detect-only models give the four box corners as contour.  NMS is class-wise, followed by a cross-class
pass at a higher IoU so one vehicle reported as both car and truck becomes one detection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.detect.base import DetectorError, box_contour, check_frame
from service.types import VEHICLE_CLASSES, Detection

FAMILIES = ("yolox", "yolov8", "yolov8-seg", "maskrcnn")
COCO80_VEHICLES: dict[int, str] = {2: "car", 3: "motorcycle", 5: "bus", 7: "truck"}  # 0-based COCO-80
COCO_BG_VEHICLES: dict[int, str] = {3: "car", 4: "motorcycle", 6: "bus", 8: "truck"}  # 1-based, 0 = background
YOLO_STRIDES = (8, 16, 32)

EXPECTED = (
    "yolox: one input [1,3,H,W] and one output [1,N,5+classes] with N = sum over strides 8/16/32 of (H/s)*(W/s); "
    "yolov8: one input [1,3,H,W] and one output [1,4+classes,N]; "
    "yolov8-seg: one input [1,3,H,W] and outputs [1,4+classes+M,N] and [1,M,mh,mw]; "
    "maskrcnn: one input [3,H,W] and outputs boxes [N,4], labels [N] (int64), scores [N] "
    "and optionally masks [N,1,28,28]"
)


class OnnxModelError(DetectorError):
    """The model file is missing, unreadable, or its inputs/outputs fit no supported family."""


# -- small pure helpers ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Letterbox:
    """How a frame was placed in the network input: input = frame * scale + (pad_x, pad_y)."""

    scale: float
    pad_x: float
    pad_y: float
    input_w: int
    input_h: int

    def to_frame(self, boxes: np.ndarray) -> np.ndarray:
        """(N, 4) input-pixel boxes back to frame pixels."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        off = np.array([self.pad_x, self.pad_y, self.pad_x, self.pad_y])
        return (b - off) / self.scale


def letterbox(
    image: np.ndarray, size: tuple[int, int], centre: bool, pad_value: int = 114
) -> tuple[np.ndarray, Letterbox]:
    """Scale `image` to fit (width, height) keeping its aspect ratio and pad the rest with `pad_value`.

    ``centre=False`` pastes at the top-left corner (YOLOX); ``centre=True`` splits the padding evenly
    (Ultralytics: left/top get round(pad/2 - 0.1)).
    """
    in_w, in_h = size
    h, w = image.shape[:2]
    r = min(in_w / w, in_h / h)
    new_w, new_h = int(round(w * r)), int(round(h * r))
    if centre:
        left, top = int(round((in_w - new_w) / 2 - 0.1)), int(round((in_h - new_h) / 2 - 0.1))
    else:
        left = top = 0
    out = np.full((in_h, in_w, 3), pad_value, dtype=np.uint8)
    resized = image if (new_w, new_h) == (w, h) else cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    out[top : top + new_h, left : left + new_w] = resized
    # the scale actually applied per axis is new/old; they differ from r by < 1 px over the frame
    return out, Letterbox(r, float(left), float(top), in_w, in_h)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of (N, 4) and (M, 4) x1, y1, x2, y2 boxes (continuous coordinates)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, classes: np.ndarray | None = None) -> np.ndarray:
    """Greedy NMS; indices kept, best score first.  With `classes`, boxes of different classes never suppress
    each other (each class is shifted to its own region of the plane, one vectorised pass for all)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if len(b) == 0:
        return np.zeros(0, dtype=np.int64)
    if classes is not None:
        span = float(np.abs(b).max()) * 2 + 1
        b = b + (np.asarray(classes, dtype=np.float64) * span)[:, None]
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        if order.size == 1:
            break
        rest = order[1:]
        order = rest[box_iou(b[i : i + 1], b[rest])[0] <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def outline(mask: np.ndarray, offset: tuple[float, float]) -> np.ndarray | None:
    """Largest external contour of a uint8 mask as (K, 2) float, shifted by `offset`; None if empty."""
    cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return None
    c = max(cs, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    return c + np.asarray(offset, dtype=np.float64)


def paste_map(
    src: np.ndarray,
    box: np.ndarray,
    frame_size: tuple[int, int],
    src_x0: float,
    src_y0: float,
    src_per_px: tuple[float, float],
    thr: float,
) -> tuple[np.ndarray, tuple[int, int]] | None:
    """Resample a score map into the frame inside `box` and threshold it.

    `src` pixel (j, i) has its centre at frame coordinates ((j + 0.5) / kx + src_x0, ...) with
    src_per_px = (kx, ky) source pixels per frame pixel.  Returns the (h, w) uint8 mask over the integer
    box and its top-left corner, or None for a box outside the frame.
    """
    W, H = frame_size
    x0, y0 = max(int(math.floor(box[0])), 0), max(int(math.floor(box[1])), 0)
    x1, y1 = min(int(math.ceil(box[2])), W), min(int(math.ceil(box[3])), H)
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    kx, ky = src_per_px
    # frame pixel centre (x0 + dx + 0.5) -> source index ((x0 + dx + 0.5) - src_x0) * kx - 0.5
    M = np.array([[kx, 0.0, (x0 + 0.5 - src_x0) * kx - 0.5], [0.0, ky, (y0 + 0.5 - src_y0) * ky - 0.5]])
    warped = cv2.warpAffine(
        src.astype(np.float32),
        M,
        (x1 - x0, y1 - y0),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return (warped > thr).astype(np.uint8) * 255, (x0, y0)


# -- model signature and family ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int | None, ...]  # None for a dynamic dimension
    dtype: str  # onnxruntime's type string, e.g. "tensor(float)"


@dataclass(frozen=True)
class Signature:
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def describe(self) -> str:
        def fmt(ts: tuple[TensorSpec, ...]) -> str:
            return ", ".join(f"{t.name} {[d if d is not None else '?' for d in t.shape]} {t.dtype}" for t in ts)

        return f"inputs: {fmt(self.inputs)}; outputs: {fmt(self.outputs)}"


def _dims(shape: Any) -> tuple[int | None, ...]:
    return tuple(d if isinstance(d, int) and d > 0 else None for d in shape)


def read_signature(session: Any) -> Signature:
    ins = tuple(TensorSpec(i.name, _dims(i.shape), i.type) for i in session.get_inputs())
    outs = tuple(TensorSpec(o.name, _dims(o.shape), o.type) for o in session.get_outputs())
    return Signature(ins, outs)


def _anchor_count(h: int, w: int) -> int:
    return sum((h // s) * (w // s) for s in YOLO_STRIDES)


def _fits(sig: Signature, family: str) -> str | None:
    """None if `sig` fits `family`, else why not."""
    ins, outs = sig.inputs, sig.outputs
    if family == "maskrcnn":
        if len(ins) != 1 or len(ins[0].shape) != 3 or ins[0].shape[0] not in (3, None):
            return "expected one image input [3,H,W]"
        ranks = sorted(len(o.shape) for o in outs)
        if ranks not in ([1, 1, 2], [1, 1, 2, 4]):
            return "expected outputs boxes [N,4], labels [N], scores [N] and optionally masks [N,1,28,28]"
        if sum("int" in o.dtype for o in outs if len(o.shape) == 1) != 1:
            return "expected exactly one integer (labels) output of rank 1"
        boxes = next(o for o in outs if len(o.shape) == 2)
        if boxes.shape[1] not in (4, None):
            return f"expected boxes [N,4], got {list(boxes.shape)}"
        return None
    if len(ins) != 1 or len(ins[0].shape) != 4 or ins[0].shape[1] not in (3, None):
        return "expected one image input [1,3,H,W]"
    h, w = ins[0].shape[2], ins[0].shape[3]
    n_expected = _anchor_count(h, w) if h and w else None
    if family == "yolov8-seg":
        if len(outs) != 2 or sorted(len(o.shape) for o in outs) != [3, 4]:
            return "expected two outputs: detections [1,4+classes+M,N] and prototypes [1,M,mh,mw]"
        det = next(o for o in outs if len(o.shape) == 3)
        proto = next(o for o in outs if len(o.shape) == 4)
        c, n, m = det.shape[1], det.shape[2], proto.shape[1]
        if c is not None and m is not None and c < 4 + 1 + m:
            return f"detections have {c} rows, fewer than 4 + 1 class + {m} mask coefficients"
        if n is not None and n_expected is not None and n != n_expected:
            return f"expected N = {n_expected} anchors for a {w}x{h} input, got {n}"
        return None
    if len(outs) != 1 or len(outs[0].shape) != 3:
        return "expected one output of rank 3"
    a, b = outs[0].shape[1], outs[0].shape[2]
    if family == "yolox":
        if a is not None and b is not None and a < b:
            return f"output [1,{a},{b}] has fewer anchors than channels: that is the yolov8 layout [1,4+classes,N]"
        if b is not None and b < 6:
            return f"expected [1,N,5+classes], last dimension {b} is too small"
        if a is not None and n_expected is not None and a != n_expected:
            return f"expected N = {n_expected} anchors for a {w}x{h} input (strides 8/16/32), got {a}"
        return None
    if family == "yolov8":
        if a is not None and b is not None and a > b:
            return f"output [1,{a},{b}] has more rows than anchors: that is the yolox layout [1,N,5+classes]"
        if a is not None and a < 5:
            return f"expected [1,4+classes,N], second dimension {a} is too small"
        if b is not None and n_expected is not None and b != n_expected:
            return f"expected N = {n_expected} anchors for a {w}x{h} input, got {b}"
        return None
    raise OnnxModelError(f"unknown model family {family!r}; expected one of {', '.join(FAMILIES)} or 'auto'")


def detect_family(sig: Signature) -> str:
    """The one family whose layout `sig` fits, or an OnnxModelError saying what each family expects."""
    fitting = [f for f in FAMILIES if _fits(sig, f) is None]
    if len(fitting) == 1:
        return fitting[0]
    if not fitting:
        raise OnnxModelError(f"the model fits no supported family ({sig.describe()}). Expected one of: {EXPECTED}")
    raise OnnxModelError(
        f"the model's signature is ambiguous between {fitting} ({sig.describe()}); pass family= one of them explicitly"
    )


# -- adapters ----------------------------------------------------------------------------------------------


@dataclass
class Raw:
    """Decoded candidates in frame pixels, before class filtering and NMS."""

    boxes: np.ndarray  # (N, 4)
    scores: np.ndarray  # (N,)
    class_ids: np.ndarray  # (N,) model class ids
    extra: dict[str, Any] = field(default_factory=dict)  # per-family data the contour step needs


def _input_dtype(spec: TensorSpec) -> type:
    if spec.dtype == "tensor(float)":
        return np.float32
    if spec.dtype == "tensor(float16)":
        return np.float16
    raise OnnxModelError(f"input {spec.name!r} has type {spec.dtype}; expected tensor(float) or tensor(float16)")


class _YoloBase:
    centre = True
    rgb = True
    scale_01 = True

    def __init__(self, sig: Signature, input_size: tuple[int, int] | None) -> None:
        spec = sig.inputs[0]
        self.input_name = spec.name
        self.dtype = _input_dtype(spec)
        h, w = spec.shape[2], spec.shape[3]
        if h is None or w is None:
            if input_size is None:
                raise OnnxModelError(
                    f"input {spec.name!r} has a dynamic size {list(spec.shape)}; pass input_size=(width, height)"
                )
            w, h = input_size
        if w % 32 or h % 32:
            raise OnnxModelError(f"input size {w}x{h} must be a multiple of 32 (strides 8/16/32)")
        self.size = (int(w), int(h))

    def preprocess(self, frame: np.ndarray) -> tuple[dict[str, np.ndarray], Letterbox]:
        img, lb = letterbox(frame, self.size, centre=self.centre)
        if self.rgb:
            img = img[:, :, ::-1]
        x = img.transpose(2, 0, 1)[None].astype(np.float32)
        if self.scale_01:
            x *= 1.0 / 255.0
        return {self.input_name: np.ascontiguousarray(x, dtype=self.dtype)}, lb


class YoloxAdapter(_YoloBase):
    centre = False
    rgb = False
    scale_01 = False

    def __init__(self, sig: Signature, input_size: tuple[int, int] | None, decoded: bool = False) -> None:
        super().__init__(sig, input_size)
        w, h = self.size
        grids, strides = [], []
        for s in YOLO_STRIDES:
            gy, gx = np.mgrid[0 : h // s, 0 : w // s]  # row-major, x fastest: YOLOX's anchor order
            grids.append(np.stack([gx.ravel(), gy.ravel()], axis=1))
            strides.append(np.full(gx.size, s))
        self.grid = np.concatenate(grids).astype(np.float32)
        self.stride = np.concatenate(strides).astype(np.float32)[:, None]
        self.decoded = decoded

    def decode(self, outputs: list[np.ndarray], lb: Letterbox, score_threshold: float) -> Raw:
        p = np.asarray(outputs[0], dtype=np.float32)[0]
        if p.shape[0] != len(self.grid):
            raise OnnxModelError(
                f"yolox output has {p.shape[0]} anchors; expected {len(self.grid)} for input {self.size}"
            )
        cls = p[:, 5:]
        cid = np.argmax(cls, axis=1)
        score = p[:, 4] * cls[np.arange(len(p)), cid]
        keep = np.flatnonzero(score >= score_threshold)
        q = p[keep]
        if self.decoded:
            cxcy, wh = q[:, :2], q[:, 2:4]
        else:
            cxcy = (q[:, :2] + self.grid[keep]) * self.stride[keep]
            wh = np.exp(q[:, 2:4]) * self.stride[keep]
        boxes = np.concatenate([cxcy - wh / 2, cxcy + wh / 2], axis=1)
        return Raw(lb.to_frame(boxes), score[keep].astype(np.float64), cid[keep])


class YoloV8Adapter(_YoloBase):
    def __init__(self, sig: Signature, input_size: tuple[int, int] | None, seg: bool) -> None:
        super().__init__(sig, input_size)
        self.seg = seg
        if seg:
            self.det_idx = next(i for i, o in enumerate(sig.outputs) if len(o.shape) == 3)
            self.proto_idx = 1 - self.det_idx
            self.n_masks = sig.outputs[self.proto_idx].shape[1]

    def decode(self, outputs: list[np.ndarray], lb: Letterbox, score_threshold: float) -> Raw:
        p = np.asarray(outputs[self.det_idx if self.seg else 0], dtype=np.float32)[0]
        n_masks = 0
        if self.seg:
            proto = np.asarray(outputs[self.proto_idx], dtype=np.float32)[0]
            n_masks = proto.shape[0]
        nc = p.shape[0] - 4 - n_masks
        if nc < 1:
            raise OnnxModelError(
                f"yolov8 output has {p.shape[0]} rows; expected 4 + classes (+ {n_masks} mask coefficients)"
            )
        cls = p[4 : 4 + nc]
        cid = np.argmax(cls, axis=0)
        score = cls[cid, np.arange(p.shape[1])]
        keep = np.flatnonzero(score >= score_threshold)
        cxcy, wh = p[0:2, keep].T, p[2:4, keep].T
        boxes = np.concatenate([cxcy - wh / 2, cxcy + wh / 2], axis=1)
        extra: dict[str, Any] = {}
        if self.seg:
            extra = {"coeffs": p[4 + nc :, keep].T, "proto": proto}
        return Raw(lb.to_frame(boxes), score[keep].astype(np.float64), cid[keep], extra)

    def contours(
        self, raw: Raw, idx: np.ndarray, lb: Letterbox, frame_size: tuple[int, int]
    ) -> list[np.ndarray | None]:
        if not self.seg:
            return [None] * len(idx)
        proto = raw.extra["proto"]
        nm, mh, mw = proto.shape
        logits = (raw.extra["coeffs"][idx] @ proto.reshape(nm, -1)).reshape(-1, mh, mw)
        kx, ky = mw / lb.input_w * lb.scale, mh / lb.input_h * lb.scale  # proto pixels per frame pixel
        # proto pixel j centre at input x = (j + 0.5) * input_w / mw, i.e. frame x = ((j + 0.5) / kx) - pad / r
        out: list[np.ndarray | None] = []
        for k, i in enumerate(idx):
            pasted = paste_map(
                logits[k], raw.boxes[i], frame_size, -lb.pad_x / lb.scale, -lb.pad_y / lb.scale, (kx, ky), 0.0
            )
            out.append(None if pasted is None else outline(pasted[0], pasted[1]))
        return out


class MaskRcnnAdapter:
    MEANS = np.array([102.9801, 115.9465, 122.7717], dtype=np.float32)  # BGR Caffe means

    def __init__(self, sig: Signature, min_size: int = 800, max_size: int = 1333) -> None:
        spec = sig.inputs[0]
        self.input_name = spec.name
        self.dtype = _input_dtype(spec)
        self.fixed = spec.shape[1:] if None not in spec.shape[1:] else None
        self.min_size, self.max_size = min_size, max_size
        outs = sig.outputs
        self.boxes_idx = next(i for i, o in enumerate(outs) if len(o.shape) == 2)
        self.labels_idx = next(i for i, o in enumerate(outs) if len(o.shape) == 1 and "int" in o.dtype)
        self.scores_idx = next(i for i, o in enumerate(outs) if len(o.shape) == 1 and "int" not in o.dtype)
        self.masks_idx = next((i for i, o in enumerate(outs) if len(o.shape) == 4), None)

    def preprocess(self, frame: np.ndarray) -> tuple[dict[str, np.ndarray], Letterbox]:
        h, w = frame.shape[:2]
        r = self.min_size / min(h, w)
        if max(h, w) * r > self.max_size:
            r = self.max_size / max(h, w)
        new_w, new_h = int(round(w * r)), int(round(h * r))
        if self.fixed is not None:  # a fixed-size export: fit inside it, top-left
            fh, fw = self.fixed
            r = min(fw / w, fh / h)
            new_w, new_h = int(round(w * r)), int(round(h * r))
            ph, pw = fh, fw
        else:
            ph, pw = int(math.ceil(new_h / 32) * 32), int(math.ceil(new_w / 32) * 32)
        img = cv2.resize(frame, (new_w, new_h), interpolation=cv2.INTER_LINEAR).astype(np.float32) - self.MEANS
        x = np.zeros((3, ph, pw), dtype=np.float32)
        x[:, :new_h, :new_w] = img.transpose(2, 0, 1)
        return {self.input_name: x.astype(self.dtype)}, Letterbox(r, 0.0, 0.0, pw, ph)

    def decode(self, outputs: list[np.ndarray], lb: Letterbox, score_threshold: float) -> Raw:
        boxes = np.asarray(outputs[self.boxes_idx], dtype=np.float64).reshape(-1, 4)
        labels = np.asarray(outputs[self.labels_idx]).reshape(-1).astype(np.int64)
        scores = np.asarray(outputs[self.scores_idx], dtype=np.float64).reshape(-1)
        if not (len(boxes) == len(labels) == len(scores)):
            raise OnnxModelError(
                f"mask r-cnn outputs disagree: {len(boxes)} boxes, {len(labels)} labels, {len(scores)} scores"
            )
        keep = np.flatnonzero(scores >= score_threshold)
        extra: dict[str, Any] = {}
        if self.masks_idx is not None:
            masks = np.asarray(outputs[self.masks_idx], dtype=np.float32)
            if masks.ndim != 4 or masks.shape[0] != len(boxes):
                raise OnnxModelError(f"mask r-cnn masks have shape {masks.shape}; expected [{len(boxes)},1,28,28]")
            extra["masks"] = masks[keep, 0]
        return Raw(lb.to_frame(boxes[keep]), scores[keep], labels[keep], extra)

    def contours(
        self, raw: Raw, idx: np.ndarray, lb: Letterbox, frame_size: tuple[int, int]
    ) -> list[np.ndarray | None]:
        if "masks" not in raw.extra:
            return [None] * len(idx)
        out: list[np.ndarray | None] = []
        for i in idx:
            m = raw.extra["masks"][i]
            mh, mw = m.shape
            # maskrcnn-benchmark pastes the mask padded by one pixel onto the box grown by (M+2)/M
            padded = np.pad(m, 1)
            x1, y1, x2, y2 = raw.boxes[i]
            bw, bh = max(x2 - x1, 1e-6), max(y2 - y1, 1e-6)
            ex1, ey1 = x1 - bw / mw, y1 - bh / mh  # one mask pixel outside the box on each side
            kx, ky = mw / bw, mh / bh
            grown = np.array([ex1, ey1, x2 + bw / mw, y2 + bh / mh])
            pasted = paste_map(padded, grown, frame_size, ex1, ey1, (kx, ky), 0.5)
            out.append(None if pasted is None else outline(pasted[0], pasted[1]))
        return out


# -- the detector ----------------------------------------------------------------------------------------------


class OnnxDetector:
    """Any supported ONNX detection/segmentation model as a `Detector`.

    `classes` are the vehicle classes kept (car, bus, truck by default; add "motorcycle" for it);
    `class_map` maps model class ids to those names for models not trained on COCO (default: COCO ids).
    """

    def __init__(
        self,
        model: str | Path,
        family: str = "auto",
        score_threshold: float = 0.3,
        nms_iou: float = 0.45,
        cross_class_iou: float | None = 0.7,
        classes: tuple[str, ...] | list[str] = ("car", "bus", "truck"),
        class_map: dict[int, str] | None = None,
        input_size: tuple[int, int] | None = None,
        yolox_decoded: bool = False,
        maskrcnn_min_size: int = 800,
        providers: list[str] | None = None,
        threads: int | None = None,
    ) -> None:
        import onnxruntime as ort

        path = Path(model)
        if not path.is_file():
            raise OnnxModelError(f"model file not found: {path}")
        bad = [c for c in classes if c not in VEHICLE_CLASSES]
        if bad:
            raise OnnxModelError(f"unknown classes {bad}; expected a subset of {VEHICLE_CLASSES}")
        if not 0.0 <= score_threshold <= 1.0 or not 0.0 < nms_iou <= 1.0:
            raise OnnxModelError(
                f"score_threshold must be in [0, 1] and nms_iou in (0, 1], got {score_threshold}, {nms_iou}"
            )
        opts = ort.SessionOptions()
        if threads is not None:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=opts, providers=providers or ["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types for corrupt/unsupported files
            raise OnnxModelError(f"onnxruntime cannot load {path}: {exc}") from exc
        self.signature = read_signature(self.session)
        if family == "auto":
            family = detect_family(self.signature)
        elif family not in FAMILIES:
            raise OnnxModelError(f"unknown model family {family!r}; expected one of {', '.join(FAMILIES)} or 'auto'")
        else:
            why = _fits(self.signature, family)
            if why is not None:
                raise OnnxModelError(f"the model does not fit family {family!r}: {why} ({self.signature.describe()})")
        self.family = family
        self.adapter: Any
        if family == "yolox":
            self.adapter = YoloxAdapter(self.signature, input_size, decoded=yolox_decoded)
        elif family in ("yolov8", "yolov8-seg"):
            self.adapter = YoloV8Adapter(self.signature, input_size, seg=family == "yolov8-seg")
        else:
            self.adapter = MaskRcnnAdapter(self.signature, min_size=maskrcnn_min_size)
        default_map = COCO_BG_VEHICLES if family == "maskrcnn" else COCO80_VEHICLES
        cmap = dict(default_map if class_map is None else class_map)
        self.class_map = {int(k): v for k, v in cmap.items() if v in classes}
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.cross_class_iou = cross_class_iou
        self.output_names = [o.name for o in self.signature.outputs]

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        frame = check_frame(frame)
        H, W = frame.shape[:2]
        feeds, lb = self.adapter.preprocess(frame)
        outputs = self.session.run(self.output_names, feeds)
        raw = self.adapter.decode(outputs, lb, self.score_threshold)
        ids = np.array(sorted(self.class_map), dtype=np.int64)
        keep = np.flatnonzero(np.isin(raw.class_ids, ids))
        raw.boxes[:, [0, 2]] = np.clip(raw.boxes[:, [0, 2]], 0, W)
        raw.boxes[:, [1, 3]] = np.clip(raw.boxes[:, [1, 3]], 0, H)
        ok = (raw.boxes[keep, 2] > raw.boxes[keep, 0]) & (raw.boxes[keep, 3] > raw.boxes[keep, 1])
        keep = keep[ok]
        kept = keep[nms(raw.boxes[keep], raw.scores[keep], self.nms_iou, raw.class_ids[keep])]
        if self.cross_class_iou is not None and len(kept) > 1:
            kept = kept[nms(raw.boxes[kept], raw.scores[kept], self.cross_class_iou)]
        contours = (
            self.adapter.contours(raw, kept, lb, (W, H)) if hasattr(self.adapter, "contours") else [None] * len(kept)
        )
        out = []
        for i, c in zip(kept, contours, strict=True):
            box = raw.boxes[i].copy()
            out.append(
                Detection(
                    box=box,
                    score=float(raw.scores[i]),
                    cls=self.class_map[int(raw.class_ids[i])],
                    contour=box_contour(box) if c is None else c,
                )
            )
        return out
