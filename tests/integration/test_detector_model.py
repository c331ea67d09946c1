"""The committed ONNX detector through onnxruntime on a committed render it never saw."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import vtwin
from vtwin.common.detection import Detector
from vtwin.common.evaluation import box_iou
from vtwin.models import INT8, LITE, LITE_INT8, int8_model, model_path, resolve_model
from vtwin.services.detector import default_model

pytestmark = pytest.mark.integration

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.mark.parametrize("name", ["vtwin", "vtwin-int8", "vtwin-lite", "vtwin-lite-int8"])
def test_the_committed_model_finds_every_vehicle_of_a_held_out_render(name: str) -> None:
    """The float model, its INT8 version and the lite detector, float and INT8 (chosen by name,
    as --model and a site take it)."""
    model = resolve_model(name)
    assert model is not None and model.is_file()
    det = Detector(model)
    assert (det.height, det.width, det.num_classes) == (256, 416, 3)
    assert det.class_names == ("car", "van", "bus")
    img = cv2.imread(str(DATA / "render_rand7.jpg"))
    truth = json.loads((DATA / "render_rand7.json").read_text())
    boxes = np.array(truth["boxes"])
    out = det(img)
    assert len(out) == len(boxes) == 8
    iou = box_iou(boxes, out.boxes)
    assert np.all(iou.max(axis=1) >= 0.7), iou.max(axis=1)
    # One detection per vehicle: the best match of each truth box is a different detection.
    assert len(set(iou.argmax(axis=1).tolist())) == len(boxes)
    # Its detections name the classes they have, as the detections message carries them.
    names = out.class_names()
    assert names is not None and set(names) == set(out.classes.tolist())
    assert all(det.class_names[k] == v for k, v in names.items())


def test_a_model_with_a_free_batch_axis_detects_several_frames_in_one_run_alike(
    tmp_path: Path,
) -> None:
    """detect_many: our float model re-declared with a named batch axis (as a YOLO export with
    dynamic=True has it) runs several frames together and finds what it finds one by one; the
    committed model (batch 1) runs them one by one."""
    import onnx

    m = onnx.load(str(default_model()))
    for value in (m.graph.input[0], m.graph.output[0]):
        value.type.tensor_type.shape.dim[0].dim_param = "batch"
    del m.graph.value_info[:]
    onnx.save(m, str(tmp_path / "batched.onnx"))
    batched, single = Detector(tmp_path / "batched.onnx"), Detector(default_model())
    assert batched.batches and not single.batches
    img = cv2.imread(str(DATA / "render_rand7.jpg"))
    frames = [img, cv2.flip(img, 1), np.zeros_like(img), cv2.resize(img, (640, 360))]
    one_by_one = [single(f) for f in frames]
    for got in (batched.detect_many(frames), single.detect_many(frames)):
        assert [len(d) for d in got] == [len(d) for d in one_by_one] and len(got[0]) == 8
        for d, ref in zip(got, one_by_one, strict=True):
            np.testing.assert_allclose(d.boxes, ref.boxes, atol=1e-3)
            np.testing.assert_allclose(d.scores, ref.scores, atol=1e-5)


def test_the_model_is_small_and_has_the_yolo_layout() -> None:
    model = default_model()
    assert model.stat().st_size <= 10 * 1024 * 1024
    det = Detector(model)
    raw, _ = det.raw(np.zeros((720, 1280, 3), np.uint8))
    assert raw.shape[:2] == (1, 4 + 3)
    assert np.all((raw[0, 4:] >= 0) & (raw[0, 4:] <= 1))  # sigmoid scores
    card = json.loads(model.with_suffix(".json").read_text())
    assert card["parameters"] <= 2_000_000
    assert card["held_out"]["map50"] >= 0.9


@pytest.mark.slow
def test_bench_detector_prints_the_documented_json() -> None:
    res = vtwin("bench", "detector", "--json", "--quick", timeout=600)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for key in ("fps_1thread", "yolo11n_fps_1thread", "input", "map50"):
        assert key in out
    assert out["fps_1thread"] > 0 and out["yolo11n_fps_1thread"] > 0
    assert out["input"] == [256, 416] and 0 <= out["map50"] <= 1
    # The INT8 model and the lite detector (float and INT8) beside it, in the same run.
    for key, name in (("int8", INT8), ("lite", LITE), ("lite_int8", LITE_INT8)):
        assert out[key]["model"] == name and out[key]["fps_1thread"] > 0
        assert out[key]["input"] == [256, 416]
        assert out[key]["map50_loss"] == round(out["map50"] - out[key]["map50"], 4)
        # The ratio of the unrounded rates, rounded to 0.01: from the printed rates (each
        # rounded to 0.1 fps) within that rounding, which at a slow hour's 10 fps is itself
        # about 0.01 of the ratio.
        fast, base = out[key]["fps_1thread"], out["fps_1thread"]
        speedup = fast / base
        slack = 0.005 + 1.1 * speedup * (0.05 / fast + 0.05 / base)
        assert abs(out[key]["speedup_vs_float"] - speedup) <= slack


def test_the_int8_model_card_holds_the_measured_figures() -> None:
    """What `vtwin train quantize` measured when it wrote the committed INT8 model: on the full
    held-out renders, mAP@0.5 within 0.01 of the float model, and faster on one thread."""
    card = json.loads(int8_model().with_suffix(".json").read_text())
    assert card["from"] == default_model().name and card["format"] in ("qdq", "qoperator")
    assert card["map50"]["float"] - card["map50"][card["format"]] <= 0.01
    assert card["speedup_vs_float"][card["format"]] > 1.0
    assert int8_model().stat().st_size < default_model().stat().st_size / 2
    meta = Detector(int8_model()).session.get_modelmeta().custom_metadata_map
    assert meta["quantization"].startswith("int8 static")


def test_the_lite_model_cards_hold_the_measured_figures() -> None:
    """The lite detector (`vtwin train detector --lite`): a quarter fewer parameters, its
    held-out mAP@0.5 within 0.01 of the full detector's, and its INT8 version (`vtwin train
    quantize --model vtwin-lite`) within 0.01 of it and faster than it on one thread."""
    lite, lite_int8 = resolve_model("vtwin-lite"), resolve_model("vtwin-lite-int8")
    assert lite is not None and lite_int8 is not None
    full = json.loads(default_model().with_suffix(".json").read_text())
    card = json.loads(lite.with_suffix(".json").read_text())
    assert (card["train"]["neck"], card["train"]["lateral_k"]) == (48, 1)
    assert card["parameters"] < 0.8 * full["parameters"]
    assert full["held_out"]["map50"] - card["held_out"]["map50"] <= 0.01
    q = json.loads(lite_int8.with_suffix(".json").read_text())
    assert q["from"] == lite.name and q["format"] in ("qdq", "qoperator")
    assert q["map50"]["float"] == card["held_out"]["map50"]
    assert q["map50"]["float"] - q["map50"][q["format"]] <= 0.01
    assert q["speedup_vs_float"][q["format"]] > 1.0
    assert "lite" in lite.with_suffix(".md").read_text().splitlines()[0]


def _int8_body(path: Path, tmp: Path) -> dict[str, int]:
    """Op counts of ``path`` as onnxruntime runs it (its graph optimised, QDQ pairs fused)."""
    import collections

    import onnx
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.optimized_model_filepath = str(tmp / f"{path.stem}-run.onnx")
    opts.log_severity_level = 3
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return dict(
        collections.Counter(n.op_type for n in onnx.load(opts.optimized_model_filepath).graph.node)
    )


def test_decode_tail_is_what_follows_the_heads() -> None:
    """The nodes `vtwin train quantize` keeps in float: everything after the heads' last
    convolutions, down to the output, and nothing of the body (its ReLUs, residual adds and
    the pyramid's concatenations)."""
    import onnx

    from vtwin.training.quantize import decode_tail

    for name in ("vtwin", "vtwin-lite"):
        path = resolve_model(name)
        assert path is not None
        model = onnx.load(str(path))
        graph, tail = model.graph, set(decode_tail(model))
        by_name = {n.name: n for n in graph.node}
        assert tail and not any(by_name[n].op_type == "Conv" for n in tail)
        assert any(graph.output[0].name in by_name[n].output for n in tail)
        body = [n for n in graph.node if n.op_type in ("Relu", "Add", "Concat", "Resize")]
        assert {n.name for n in body if n.name.startswith(("/s8", "/s16", "/s32", "/lat"))}
        for n in body:
            if n.name.startswith(("/stem", "/s8", "/s16", "/s32", "/lat", "/heads")):
                assert n.name not in tail, n.name
        assert sum(by_name[n].op_type == "Softplus" for n in tail) == 1


def test_the_int8_models_keep_the_body_in_int8(tmp_path: Path) -> None:
    """As onnxruntime runs them, the shipped INT8 models quantize the input once and
    dequantize once per head: no float ReLU, add or concatenation between the convolutions
    (each cost a dequantize-requantize pair: 8-16% of a frame)."""
    for name in ("vtwin-int8", "vtwin-lite-int8"):
        path = resolve_model(name)
        assert path is not None
        ops = _int8_body(path, tmp_path)
        assert ops["QLinearConv"] == 20 and ops.get("Conv", 0) == 0, ops
        assert ops["QuantizeLinear"] == 1 and ops["DequantizeLinear"] == 3, ops
        assert ops["QLinearAdd"] == 3 and ops["QLinearConcat"] == 2, ops
        assert "Relu" not in ops, ops


@pytest.mark.slow
def test_train_quantize_writes_an_int8_model_that_keeps_its_accuracy(tmp_path: Path) -> None:
    out = tmp_path / "int8.onnx"
    res = vtwin("train", "quantize", "--quick", "--out", str(out), "--images", "16", timeout=900)
    assert res.returncode == 0, res.stderr
    card = json.loads(res.stdout)
    assert out.is_file() and json.loads(out.with_suffix(".json").read_text()) == card
    assert set(card["ms_per_frame_1thread"]) == {"float", "qdq", "qoperator"}
    assert card["map50"]["float"] - card["map50"][card["format"]] <= 0.01
    det = Detector(out)
    assert det.class_names == ("car", "van", "bus")  # metadata kept
    ops = _int8_body(out, tmp_path)
    assert ops["QuantizeLinear"] == 1 and "Relu" not in ops, ops


def test_models_are_named_as_the_command_lines_take_them(tmp_path: Path) -> None:
    """A shipped model's name or a file, wherever a command takes --model; quantizing a model
    that is not shipped needs --out (nothing is written beside the user's file unasked)."""
    for name in ("vtwin", "vtwin-int8", "vtwin-lite", "vtwin-lite-int8"):
        assert model_path(name) == resolve_model(name)
    assert model_path(tmp_path / "mine.onnx") == tmp_path / "mine.onnx"
    mine = tmp_path / "mine.onnx"
    mine.write_bytes(default_model().read_bytes())
    res = vtwin("train", "quantize", "--model", str(mine), timeout=120)
    assert res.returncode != 0 and "give --out" in res.stderr, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.onnx"]
