"""ONNX detector adapters on tiny graphs built here with known outputs, and the real YOLOX-Nano model."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from service.detect import DetectorError, make_detector
from service.detect.onnx_models import (
    OnnxDetector,
    OnnxModelError,
    YoloxAdapter,
    letterbox,
    nms,
    read_signature,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
YOLOX_NANO = DATA / "models" / "yolox_nano.onnx"


def constant_model(
    path: Path, input_shape: list, outputs: dict[str, np.ndarray], out_shapes: dict | None = None
) -> Path:
    """A graph with one float input whose outputs are the given constants (the input is consumed, times 0).

    `out_shapes` may declare symbolic dimensions (strings) to mimic dynamic exports.
    """
    nodes = [
        helper.make_node("ReduceMean", ["input"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
    ]
    inits = [numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero")]
    outs = []
    for name, value in outputs.items():
        inits.append(numpy_helper.from_array(value, f"{name}_value"))
        if value.dtype == np.int64:
            nodes.append(helper.make_node("Cast", ["nothing"], [f"{name}_zero"], to=TensorProto.INT64))
            nodes.append(helper.make_node("Add", [f"{name}_value", f"{name}_zero"], [name]))
            elem = TensorProto.INT64
        else:
            nodes.append(helper.make_node("Add", [f"{name}_value", "nothing"], [name]))
            elem = TensorProto.FLOAT
        shape = (out_shapes or {}).get(name, list(value.shape))
        outs.append(helper.make_tensor_value_info(name, elem, shape))
    graph = helper.make_graph(
        nodes, "const", [helper.make_tensor_value_info("input", TensorProto.FLOAT, input_shape)], outs, inits
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


# input 96 x 64 (w x h): anchors 12*8 + 6*4 + 3*2 = 126
IN_W, IN_H = 96, 64
N_ANCHORS = 126
FRAME = np.full((64, 192, 3), (10, 20, 30), dtype=np.uint8)  # 192 x 64 BGR: scale 0.5, height 32 in the input


# -- pre-processing ----------------------------------------------------------------------------------------


def test_letterbox_top_left_and_centred() -> None:
    img, lb = letterbox(FRAME, (IN_W, IN_H), centre=False)
    assert (lb.scale, lb.pad_x, lb.pad_y) == (0.5, 0.0, 0.0)
    assert (img[:32] == (10, 20, 30)).all() and (img[32:] == 114).all()
    img, lb = letterbox(FRAME, (IN_W, IN_H), centre=True)
    assert (lb.scale, lb.pad_x, lb.pad_y) == (0.5, 0.0, 16.0)
    assert (img[:16] == 114).all() and (img[16:48] == (10, 20, 30)).all() and (img[48:] == 114).all()
    # boxes go back exactly: input (30, 25, 50, 35) -> frame ((30-0)/0.5, (25-16)/0.5, ...)
    assert np.allclose(lb.to_frame(np.array([[30, 25, 50, 35]])), [[60, 18, 100, 38]])


def test_yolox_input_is_raw_bgr_top_left(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "x.onnx", [1, 3, IN_H, IN_W], {"output": np.zeros((1, N_ANCHORS, 85), np.float32)})
    det = OnnxDetector(path)
    assert det.family == "yolox"
    feeds, _ = det.adapter.preprocess(FRAME)
    x = feeds["input"]
    assert x.shape == (1, 3, IN_H, IN_W) and x.dtype == np.float32
    assert np.all(x[0, 0, :32] == 10) and np.all(x[0, 2, :32] == 30)  # channel 0 is blue, no scaling
    assert np.all(x[0, :, 32:] == 114)


def test_yolov8_input_is_rgb_unit_centred(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "v8.onnx", [1, 3, IN_H, IN_W], {"out": np.zeros((1, 84, N_ANCHORS), np.float32)})
    det = OnnxDetector(path)
    assert det.family == "yolov8"
    x = det.adapter.preprocess(FRAME)[0]["input"]
    assert np.allclose(x[0, 0, 16:48], 30 / 255) and np.allclose(x[0, 2, 16:48], 10 / 255)  # channel 0 is red
    assert np.allclose(x[0, :, :16], 114 / 255) and np.allclose(x[0, :, 48:], 114 / 255)


# -- YOLOX decoding -----------------------------------------------------------------------------------------


def yolox_output() -> np.ndarray:
    out = np.zeros((1, N_ANCHORS, 85), np.float32)

    def put(k: int, x: float, y: float, w: float, h: float, obj: float, cls: int, score: float) -> None:
        out[0, k, :5] = (x, y, math.log(w), math.log(h), obj)
        out[0, k, 5 + cls] = score

    # stride 8, grid (gx 5, gy 3): centre ((5 + .25) * 8, (3 + .5) * 8) = (42, 28), size 3*8 x 2*8
    put(3 * 12 + 5, 0.25, 0.5, 3, 2, 0.9, 2, 0.8)  # car, 0.72 -> input box (30, 20, 54, 36)
    put(3 * 12 + 6, -0.75, 0.5, 3, 2, 0.9, 2, 0.5)  # same car one cell right, lower score: suppressed by NMS
    # stride 16, grid (gx 2, gy 1): centre (40, 24), size 2*16 x 1*16, truck 0.6
    put(96 + 1 * 6 + 2, 0.5, 0.5, 2, 1, 1.0, 7, 0.6)  # input box (24, 16, 56, 32): overlaps the car, other class
    put(96 + 2 * 6 + 5, 0.5, 0.5, 1, 1, 1.0, 0, 0.95)  # a person: not a vehicle
    put(120 + 0 * 3 + 1, 0.5, 0.5, 1, 1, 0.5, 2, 0.4)  # stride 32: car 0.2, under the threshold
    put(120 + 1 * 3 + 2, 0.5, 0.5, 0.5, 0.5, 1.0, 3, 0.7)  # stride 32 motorcycle at (80, 48), 16 x 16
    return out


def test_yolox_decoding_boxes_scores_classes(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "x.onnx", [1, 3, IN_H, IN_W], {"output": yolox_output()})
    frame = np.zeros((128, 192, 3), np.uint8)  # scale 0.5, the whole input used: nothing clipped
    dets = OnnxDetector(path, score_threshold=0.3, cross_class_iou=None).detect(frame, 0.0)
    got = sorted(((d.cls, round(d.score, 5), tuple(np.round(d.box, 4).tolist())) for d in dets), key=lambda g: -g[1])
    # un-letterboxed: divide by the scale 0.5 (top-left, no padding offset)
    assert got == [("car", 0.72, (60.0, 40.0, 108.0, 72.0)), ("truck", 0.6, (48.0, 32.0, 112.0, 64.0))]
    for d in dets:  # detect-only: the contour is the box
        x1, y1, x2, y2 = d.box
        assert np.allclose(d.contour, [[x1, y1], [x2, y1], [x2, y2], [x1, y2]])


def test_yolox_motorcycle_optional_and_cross_class_suppression(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "x.onnx", [1, 3, IN_H, IN_W], {"output": yolox_output()})
    frame = np.zeros((128, 192, 3), np.uint8)
    dets = OnnxDetector(path, classes=("car", "motorcycle"), cross_class_iou=None).detect(frame, 0.0)
    got = {d.cls: tuple(np.round(d.box, 4).tolist()) for d in dets}
    assert got == {"car": (60.0, 40.0, 108.0, 72.0), "motorcycle": (144.0, 80.0, 176.0, 112.0)}
    # car vs truck: IoU 1152 / 2432 = 0.474 -> one detection (the car) at 0.45, both at 0.7
    assert [d.cls for d in OnnxDetector(path, cross_class_iou=0.45).detect(frame, 0.0)] == ["car"]
    assert sorted(d.cls for d in OnnxDetector(path, cross_class_iou=0.7).detect(frame, 0.0)) == ["car", "truck"]


def test_yolox_boxes_clipped_to_the_frame(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "x.onnx", [1, 3, IN_H, IN_W], {"output": yolox_output()})
    dets = OnnxDetector(path, cross_class_iou=None).detect(FRAME, 0.0)  # 192 x 64: the car's bottom (72) is cut
    assert {d.cls: tuple(np.round(d.box, 4).tolist()) for d in dets} == {
        "car": (60.0, 40.0, 108.0, 64.0),
        "truck": (48.0, 32.0, 112.0, 64.0),
    }


# -- YOLOv8 detect and seg -----------------------------------------------------------------------------------


def test_yolov8_decoding(tmp_path: Path) -> None:
    out = np.zeros((1, 84, N_ANCHORS), np.float32)
    out[0, :4, 10] = (40, 30, 20, 10)  # input box (30, 25, 50, 35)
    out[0, 4 + 2, 10] = 0.9  # car
    out[0, :4, 11] = (41, 30, 20, 10)  # near-duplicate car, lower: suppressed
    out[0, 4 + 2, 11] = 0.6
    out[0, :4, 50] = (70, 40, 10, 16)  # bus: input box (65, 32, 75, 48)
    out[0, 4 + 5, 50] = 0.5
    out[0, :4, 60] = (20, 30, 10, 10)  # low-score truck
    out[0, 4 + 7, 60] = 0.1
    path = constant_model(tmp_path / "v8.onnx", [1, 3, IN_H, IN_W], {"out": out})
    dets = OnnxDetector(path, score_threshold=0.25).detect(FRAME, 0.0)
    got = sorted(((d.cls, round(d.score, 5), tuple(np.round(d.box, 4).tolist())) for d in dets), key=lambda g: -g[1])
    # centred letterbox: pad_y = 16, scale 0.5 -> frame = ((x - 0) / 0.5, (y - 16) / 0.5)
    assert got == [("car", 0.9, (60.0, 18.0, 100.0, 38.0)), ("bus", 0.5, (130.0, 32.0, 150.0, 64.0))]


def yolov8_seg_model(tmp_path: Path, box: tuple[float, float, float, float]) -> Path:
    nm, mh, mw = 4, IN_H // 4, IN_W // 4
    det = np.zeros((1, 4 + 80 + nm, N_ANCHORS), np.float32)
    cx, cy, w, h = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, box[2] - box[0], box[3] - box[1]
    det[0, :4, 7] = (cx, cy, w, h)
    det[0, 4 + 2, 7] = 0.8  # a car
    det[0, 84:, 7] = (1.0, 0.0, 0.0, 0.0)  # its mask is prototype 0
    proto = np.full((1, nm, mh, mw), -10.0, np.float32)
    proto[0, 0, 5:10, 3:9] = 10.0  # proto rows 5..9, cols 3..8 -> input x 12..36, y 20..40
    proto[0, 1] = 10.0  # a prototype this car does not use
    return constant_model(tmp_path / "seg.onnx", [1, 3, IN_H, IN_W], {"det": det, "proto": proto})


def test_yolov8_seg_mask_contour(tmp_path: Path) -> None:
    path = yolov8_seg_model(tmp_path, (8, 16, 48, 48))  # the box holds the whole mask
    detector = OnnxDetector(path)
    assert detector.family == "yolov8-seg"
    (d,) = detector.detect(FRAME, 0.0)
    assert d.cls == "car" and np.allclose(d.box, [16, 0, 96, 64])
    # mask edges at input x 12 and 36, y 20 and 40 -> frame x 24..72, y (20-16)*2 = 8 .. (40-16)*2 = 48;
    # contour points are the boundary pixels: x 24..71, y 8..47, a rectangle
    c = d.contour
    assert (c[:, 0].min(), c[:, 0].max(), c[:, 1].min(), c[:, 1].max()) == (24, 71, 8, 47)
    # a rectangle up to its corners, which bilinear upsampling of the logits rounds off by a pixel or so
    assert 0.98 * 47 * 39 <= cv2.contourArea(c.astype(np.float32)) <= 47 * 39


def test_yolov8_seg_mask_is_cut_to_the_box(tmp_path: Path) -> None:
    path = yolov8_seg_model(tmp_path, (8, 16, 24, 48))  # box right edge at input x 24 (frame 48) cuts the mask
    (d,) = OnnxDetector(path).detect(FRAME, 0.0)
    c = d.contour
    assert (c[:, 0].min(), c[:, 0].max(), c[:, 1].min(), c[:, 1].max()) == (24, 47, 8, 47)


# -- Mask R-CNN (ONNX model zoo layout) --------------------------------------------------------------------------


def maskrcnn_model(tmp_path: Path, with_masks: bool = True) -> Path:
    boxes = np.array([[40, 20, 120, 100], [200, 40, 300, 120], [10, 10, 30, 30], [0, 0, 50, 50]], np.float32)
    labels = np.array([3, 8, 1, 6], np.int64)  # car, truck, person, bus (background-first COCO ids)
    scores = np.array([0.9, 0.7, 0.99, 0.2], np.float32)
    masks = np.zeros((4, 1, 28, 28), np.float32)
    masks[0, 0, :, :14] = 1.0  # the car's left half
    masks[1, 0] = 1.0
    outs = {"6568": boxes, "6570": labels, "6572": scores}
    shapes = {"6568": ["N", 4], "6570": ["N"], "6572": ["N"]}
    if with_masks:
        outs["6887"] = masks
        shapes["6887"] = ["N", 1, 28, 28]
    return constant_model(tmp_path / "mrcnn.onnx", [3, "H", "W"], outs, shapes)


def test_maskrcnn_decoding_and_mask_paste(tmp_path: Path) -> None:
    frame = np.full((100, 200, 3), 128, np.uint8)
    det = OnnxDetector(maskrcnn_model(tmp_path), maskrcnn_min_size=200)  # shorter side 100 -> 200: scale 2
    assert det.family == "maskrcnn"
    x = det.adapter.preprocess(frame)[0]["input"]
    assert x.shape == (3, 224, 416)  # 200 x 400 padded to multiples of 32
    assert np.allclose(x[:, 0, 0], 128 - np.array([102.9801, 115.9465, 122.7717]), atol=1e-4) and np.all(
        x[:, 200:] == 0
    )
    dets = sorted(det.detect(frame, 0.0), key=lambda d: -d.score)
    assert [(d.cls, round(d.score, 5)) for d in dets] == [("car", 0.9), ("truck", 0.7)]
    assert np.allclose(dets[0].box, [20, 10, 60, 50]) and np.allclose(dets[1].box, [100, 20, 150, 60])
    c = dets[0].contour  # the left half of the car's box: x 20..39 (pixels), y 10..49
    assert (c[:, 0].min(), c[:, 0].max(), c[:, 1].min(), c[:, 1].max()) == (20, 39, 10, 49)
    c = dets[1].contour
    assert (c[:, 0].min(), c[:, 0].max(), c[:, 1].min(), c[:, 1].max()) == (100, 149, 20, 59)


def test_faster_rcnn_layout_without_masks(tmp_path: Path) -> None:
    frame = np.full((100, 200, 3), 128, np.uint8)
    dets = OnnxDetector(maskrcnn_model(tmp_path, with_masks=False), maskrcnn_min_size=200).detect(frame, 0.0)
    car = next(d for d in dets if d.cls == "car")
    assert np.allclose(car.contour, [[20, 10], [60, 10], [60, 50], [20, 50]])


# -- rejected models and bad options -----------------------------------------------------------------------------


def test_classifier_is_rejected_with_what_was_expected(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "cls.onnx", [1, 3, 224, 224], {"logits": np.zeros((1, 1000), np.float32)})
    with pytest.raises(
        OnnxModelError, match=r"fits no supported family.*logits \[1, 1000\].*yolox: one input \[1,3,H,W\]"
    ):
        OnnxDetector(path)


def test_wrong_anchor_count_rejected(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "bad.onnx", [1, 3, IN_H, IN_W], {"output": np.zeros((1, 100, 85), np.float32)})
    with pytest.raises(OnnxModelError, match="fits no supported family"):
        OnnxDetector(path)
    with pytest.raises(OnnxModelError, match=r"expected N = 126 anchors for a 96x64 input"):
        OnnxDetector(path, family="yolox")


def test_explicit_family_must_fit(tmp_path: Path) -> None:
    path = constant_model(tmp_path / "v8.onnx", [1, 3, IN_H, IN_W], {"out": np.zeros((1, 84, N_ANCHORS), np.float32)})
    with pytest.raises(OnnxModelError, match="does not fit family 'yolox'.*yolov8 layout"):
        OnnxDetector(path, family="yolox")
    with pytest.raises(OnnxModelError, match="does not fit family 'maskrcnn'"):
        OnnxDetector(path, family="maskrcnn")
    with pytest.raises(OnnxModelError, match="unknown model family 'ssd'"):
        OnnxDetector(path, family="ssd")


def test_dynamic_input_needs_a_size(tmp_path: Path) -> None:
    out = np.zeros((1, 84, N_ANCHORS), np.float32)
    path = constant_model(tmp_path / "dyn.onnx", [1, 3, "h", "w"], {"out": out}, {"out": [1, 84, "n"]})
    with pytest.raises(OnnxModelError, match="dynamic size.*input_size"):
        OnnxDetector(path)
    assert OnnxDetector(path, input_size=(IN_W, IN_H)).adapter.size == (IN_W, IN_H)


def test_missing_file_and_bad_options(tmp_path: Path) -> None:
    with pytest.raises(OnnxModelError, match="model file not found"):
        OnnxDetector(tmp_path / "nope.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(OnnxModelError, match="cannot load"):
        OnnxDetector(tmp_path / "junk.onnx")
    with pytest.raises(DetectorError, match="needs a model file"):
        make_detector("onnx")
    path = constant_model(tmp_path / "x.onnx", [1, 3, IN_H, IN_W], {"output": np.zeros((1, N_ANCHORS, 85), np.float32)})
    with pytest.raises(OnnxModelError, match="unknown classes"):
        OnnxDetector(path, classes=("car", "tram"))
    with pytest.raises(DetectorError, match="unknown onnx detector option.*accepted options: model, family"):
        make_detector("onnx", model=str(path), scor_threshold=0.2)
    d = make_detector("onnx", model=str(path), score_threshold=0.2)
    assert isinstance(d, OnnxDetector) and d.score_threshold == 0.2
    with pytest.raises(DetectorError, match=r"\(H, W, 3\) BGR uint8"):
        d.detect(np.zeros((64, 64), np.uint8), 0.0)


def test_nms_classwise() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 10], [50, 50, 60, 60]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    assert nms(boxes, scores, 0.5).tolist() == [0, 3]
    assert nms(boxes, scores, 0.5, classes=np.array([0, 0, 1, 0])).tolist() == [0, 2, 3]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


# -- the real YOLOX-Nano -----------------------------------------------------------------------------------------


REAL_VIDEOS = sorted((DATA / "videos").glob("*")) if (DATA / "videos").is_dir() else []


@pytest.mark.skipif(not YOLOX_NANO.exists(), reason=f"no real model at {YOLOX_NANO}")
@pytest.mark.skipif(not REAL_VIDEOS, reason=f"no real videos in {DATA / 'videos'}")
@pytest.mark.parametrize("video", REAL_VIDEOS, ids=lambda p: p.name)
def test_real_yolox_nano_finds_vehicles(video: Path) -> None:
    """Every real clip in ../shared/data/videos (six cameras, 320x240 to 1280x720): SOURCES.md counts 3.6-7.7
    vehicles a frame with YOLOX-Nano and at least one in 98-100 % of the frames it sampled."""
    det = OnnxDetector(YOLOX_NANO, threads=1)
    assert det.family == "yolox" and isinstance(det.adapter, YoloxAdapter) and det.adapter.size == (416, 416)
    sig = read_signature(det.session)
    assert sig.outputs[0].shape == (1, 3549, 85)
    cap = cv2.VideoCapture(str(video))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    counts = []
    for i in range(200):
        ok, frame = cap.read()
        if not ok:
            break
        if i % 20:
            continue
        dets = det.detect(frame, i / fps)
        counts.append(len(dets))
        fh, fw = frame.shape[:2]
        for d in dets:
            w, h = d.box[2] - d.box[0], d.box[3] - d.box[1]
            assert 0 <= d.box[0] < d.box[2] <= fw and 0 <= d.box[1] < d.box[3] <= fh
            # vehicle-shaped (a long lorry side-on is about 3.5 times as wide as tall), not the whole frame
            assert 6 <= w <= 2 * fw / 3 and 6 <= h <= 2 * fh / 3 and 0.25 <= w / h <= 4.0, (video.name, d.box)
            assert d.cls in ("car", "bus", "truck") and 0.3 <= d.score <= 1.0
    cap.release()
    assert len(counts) >= 8, f"{video.name}: only {len(counts)} frames sampled"
    c = np.array(counts)
    assert (c >= 1).mean() >= 0.8 and 1 <= c.mean() <= 20, (video.name, counts)
