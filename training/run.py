"""``vtwin train detector``: render the data, train, export ONNX, score on held-out renders,
write the model card. Needs the ``train`` extra (torch CPU, onnx)."""

from __future__ import annotations

import argparse
import platform
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from vtwin.common.jsonio import dumps
from vtwin.training.dataset import HELD_OUT, TRAINING, build_dataset
from vtwin.twin.suite import image_size

__all__ = ["add_parser", "input_size", "run", "train_detector"]


STEPS = 3500  # of 16 images each
WORKERS = 2  # render processes


def train_detector(
    out: Path,
    steps: int = STEPS,
    seed: int = 0,
    cache: Path | None = None,
    workers: int = WORKERS,
    progress: bool = True,
    lite: bool = False,
    input_hw: tuple[int, int] = TRAINING.input_hw,
) -> dict[str, Any]:
    """Reproduce the committed model at ``out`` (``.onnx``) with its card (``.md``, ``.json``).
    ``input_hw``: the model's input (height, width), the training renders letterboxed to it;
    the held-out set stays the cards' (each model letterboxes it to its own input)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise RuntimeError(
            "training needs torch: pip install -e '.[train]' (the pinned CPU build)"
        ) from None
    from vtwin.training.detector import LITE, TrainConfig, count_parameters, export_onnx, train
    from vtwin.training.heldout import score_detector

    cache = cache or Path.home() / ".cache" / "vtwin" / "detector"
    t0 = time.perf_counter()
    spec = replace(TRAINING, input_hw=input_hw)
    data = build_dataset(spec, cache, workers, progress)
    t_data = time.perf_counter() - t0
    config = TrainConfig(steps=steps, seed=seed, **(LITE if lite else {}))
    log: list[dict[str, float]] = []
    t1 = time.perf_counter()
    model = train(data, config, progress, log)
    t_train = time.perf_counter() - t1
    h, w = data.images.shape[1:3]
    export_onnx(
        model,
        out,
        h,
        w,
        metadata={"train_steps": steps, "seed": seed, "data": spec.key()},
    )
    held = build_dataset(HELD_OUT, cache, workers, progress)
    scores = score_detector(out, held)
    card = {
        "model": out.name,
        "input_hw": [h, w],
        "classes": ["car", "van", "bus"],
        "parameters": count_parameters(model),
        "size_bytes": out.stat().st_size,
        "train": {
            **asdict(config),
            "images": len(data.images),
            "boxes": len(data.boxes),
            "spec": {**asdict(spec), "key": spec.key()},
            "render_s": round(t_data, 1),
            "train_s": round(t_train, 1),
            "final_loss": round(log[-1]["loss"], 4) if log else None,
            "machine": f"{platform.machine()}, torch {torch_version()}",
        },
        "held_out": {**scores, "spec": {**asdict(HELD_OUT), "key": HELD_OUT.key()}},
    }
    out.with_suffix(".json").write_text(dumps(card, indent=2) + "\n")
    out.with_suffix(".md").write_text(model_card(card))
    return card


def torch_version() -> str:
    import torch

    return str(torch.__version__)


def model_card(card: dict[str, Any]) -> str:
    """The markdown model card of a trained detector."""
    tr, ho = card["train"], card["held_out"]
    sites = ", ".join(f"{k} (seed {s})" for k, s in tr["spec"]["sites"])
    held_sites = ", ".join(f"{k} (seed {s})" for k, s in ho["spec"]["sites"])
    neck, lateral = tr.get("neck", 64), tr.get("lateral_k", 3)
    lite = (neck, lateral) != (64, 3)
    what = "vtwin's lite vehicle detector" if lite else "vtwin's vehicle detector"
    command = "vtwin train detector" + (" --lite" if lite else "")
    if tuple(card["input_hw"]) != TRAINING.input_hw:
        command += f" --input {card['input_hw'][1]}x{card['input_hw'][0]}"
    return f"""# {card["model"]}: {what}

A small anchor-free single-stage detector (`training/detector.py`) trained from scratch on
renders of the vtwin digital twin. Output layout as an Ultralytics YOLO11 detect export:
`[1, 4 + nc, N]`, `cx, cy, w, h` in input pixels, then one sigmoid score per class.

| | |
|---|---|
| input | {card["input_hw"][0]} x {card["input_hw"][1]} (H x W), letterboxed, RGB in [0, 1] |
| network | plain conv backbone (strides 2-32), {neck}-channel pyramid with {lateral}x{lateral} \
laterals, heads at strides 8, 16, 32 |
| classes | {", ".join(card["classes"])} |
| parameters | {card["parameters"]:,} |
| file size | {card["size_bytes"] / 1e6:.2f} MB |
| training | {tr["steps"]} steps of {tr["batch"]} images, AdamW lr {tr["lr"]}, seed {tr["seed"]}, \
{tr["train_s"] / 60:.1f} min on {tr["threads"]} CPU threads ({tr["machine"]}) |
| final training loss | {tr["final_loss"]} |

## Data
Training: {tr["images"]} frames with {tr["boxes"]} boxes; networks: {sites};
{tr["spec"]["scenes_per_site"]} SUMO scenes per network, {tr["spec"]["cameras"]} cameras each,
one frame per camera every {tr["spec"]["frame_step_s"]} s, lighting drawn around day, dusk and
overcast (sun, ambient light and sensor noise jittered). Vehicles less than
{tr["spec"]["min_visible"]:.0%} visible are ignore regions, not positives. Augmentation: flips,
zoom 0.75-1.5 with shifts, colour gain, noise.

Held out (never trained or tuned on): {ho["images"]} frames of networks {held_sites}, other
scene seeds (spec seed {ho["spec"]["seed"]}), {ho["spec"]["cameras"]} cameras, the three named
lightings without jitter. The `rand` network kind is not used in training at all.

## Held-out results
Counted vehicles: at least half visible and at least 14 source pixels on the short side
({ho["truths"]} boxes); less visible or smaller ones are ignored (neither right nor wrong).

| metric | value |
|---|---|
| mAP@0.5 (vehicle, class-agnostic) | {ho["map50"]:.3f} |
| mAP@0.5:0.95 (vehicle) | {ho["map50_95"]:.3f} |
| recall@0.5 at score >= {ho["score_threshold"]} | {ho["recall"]:.3f} |
| mAP@0.5 mean over car/van/bus | {ho["class_map50"]:.3f} |
| mAP@0.5:0.95 mean over car/van/bus | {ho["class_map50_95"]:.3f} |
| median time per frame (1 thread, letterbox + inference + decode) | {ho["ms_per_image"]} ms |

Reproduce: `pip install -e '.[train,twin]' && {command} --out models/{card["model"]}`.
Limits: trained only on our renders (boxes-and-cabins vehicles, no pedestrians, no weather). It
is for the twin: on real footage it fires on facades, trees and road markings (42 boxes a frame
on a real junction video, mAP@0.5 0.00 on five labelled real street frames; `vtwin bench
real`). A user with real cameras runs a COCO model: their own Ultralytics YOLO export (`yolo
export format=onnx`, done once on any machine with network access, then copied in) or a model
in the same output layout such as NanoDet-m (mAP@0.5 0.59 on those frames) or a MobileNetV3
CenterNet (0.66), named per camera in the site file (`model:`) or with `--model`. Nothing is
downloaded at run time.
"""


def input_size(text: str) -> tuple[int, int]:
    """``--input WxH`` (width first, as every size of the command line), as the model's input
    ``(height, width)``: both positive multiples of 32 (the detector's coarsest stride)."""
    width, height = image_size(text)
    if height <= 0 or width <= 0 or height % 32 or width % 32:
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be multiples of 32")
    return height, width


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "detector",
        help="render twin data, train the vehicle detector, export ONNX and its model card",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="ONNX file to write (default: the committed one; with --lite, the lite one)",
    )
    p.add_argument("--steps", type=int, default=STEPS, help="training steps of 16 images")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--lite",
        action="store_true",
        help="the lite detector: a 48-channel pyramid with 1x1 laterals (a third fewer "
        "multiply-adds; models/vtwin-detector-lite.onnx)",
    )
    p.add_argument(
        "--input",
        type=input_size,
        default=TRAINING.input_hw,
        metavar="WxH",
        help="the model's input, width x height, each a multiple of 32 (default: "
        f"{TRAINING.input_hw[1]}x{TRAINING.input_hw[0]}); a smaller one costs less and finds "
        "fewer far vehicles (320x192 is measured in README, 'Headroom and scale')",
    )
    p.add_argument("--workers", type=int, default=WORKERS, help="render processes")
    p.add_argument(
        "--cache", type=Path, default=None, help="rendered data cache (~/.cache/vtwin/detector)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from vtwin.models import LITE, default_model

    out = args.out or (default_model().with_name(LITE) if args.lite else default_model())
    card = train_detector(
        out,
        steps=args.steps,
        seed=args.seed,
        cache=args.cache,
        workers=args.workers,
        lite=args.lite,
        input_hw=args.input,
    )
    print(f"wrote {out} and its model card {out.with_suffix('.md')}")
    print(dumps(card["held_out"] | {"spec": None}))
    return 0
