"""Person segmentation by an ONNX model: RGB-like image in, person probability out.

The pipeline feeds CLAHE-enhanced depth frames (as three equal channels) at
the camera's native resolution; squashing 320×240 into a square makes the
mask leak, so the model runs at the frame's own size, padded up to the
model's size multiple and cropped back. The default model is MediaPipe Selfie
Segmentation converted by ``rig models build``; any other ONNX person
segmenter can be used by describing its input and output in a
:class:`ModelSpec`.
"""

from __future__ import annotations

import argparse

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import onnxruntime as ort
from scipy.special import expit, softmax

from rig import strict_json
from rig.errors import RigError


@dataclass(frozen=True)
class ModelSpec:
    """How to talk to a particular ONNX segmentation model.

    The model receives ``rgb * scale + offset`` (``rgb`` in [0, 1]) in the
    declared layout; its first output is read in the declared layout too.
    """

    path: Path | None = None  # None: the cached default model from `rig models build`
    input_layout: Literal["NHWC", "NCHW"] = "NHWC"
    scale: float = 1.0
    offset: float = 0.0
    bgr: bool = False
    size_multiple: int = 16
    output_layout: Literal["NHWC", "NCHW"] = "NHWC"
    #: "probability": already in [0, 1]; "logits": sigmoid (1 channel) or softmax (several).
    output_kind: Literal["probability", "logits"] = "probability"
    person_channel: int = 0


@dataclass(frozen=True)
class RuntimeOptions:
    """onnxruntime settings; one thread by default since other pipeline stages run alongside."""

    intra_op_num_threads: int = 1
    graph_optimization: ort.GraphOptimizationLevel = field(default=ort.GraphOptimizationLevel.ORT_ENABLE_ALL)


class PersonSegmenter:
    """Runs an ONNX person-segmentation model on float RGB images of any size."""

    def __init__(self, model: Path | str | ModelSpec | None = None, runtime: RuntimeOptions | None = None) -> None:
        self.spec = model if isinstance(model, ModelSpec) else ModelSpec(path=Path(model) if model else None)
        self.path = self.spec.path or _default_model_path()
        self._session = _open_session(self.path, runtime or RuntimeOptions())
        self._input_name = self._session.get_inputs()[0].name
        self._output_name = self._session.get_outputs()[0].name

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """Person probability (float32 H×W) for one float32 H×W×3 RGB image in [0, 1]."""
        _check_image(rgb, expected_rank=3)
        return self.predict_batch(rgb[None])[0]

    def predict_batch(self, rgb: np.ndarray) -> np.ndarray:
        """Person probabilities (float32 N×H×W) for N same-sized RGB images (N×H×W×3)."""
        _check_image(rgb, expected_rank=4)
        height, width = rgb.shape[1:3]
        model_input = self._prepare(_pad_to_multiple(rgb, self.spec.size_multiple))
        output = self._session.run([self._output_name], {self._input_name: model_input})[0]
        return self._person_probability(output)[:, :height, :width]

    def _prepare(self, rgb: np.ndarray) -> np.ndarray:
        image = rgb[..., ::-1] if self.spec.bgr else rgb
        if self.spec.scale != 1.0 or self.spec.offset != 0.0:
            image = image * np.float32(self.spec.scale) + np.float32(self.spec.offset)
        if self.spec.input_layout == "NCHW":
            image = image.transpose(0, 3, 1, 2)
        return np.ascontiguousarray(image, dtype=np.float32)

    def _person_probability(self, output: np.ndarray) -> np.ndarray:
        if output.ndim == 3:  # N×H×W: single-channel model without a channel axis
            output = output[..., None] if self.spec.output_layout == "NHWC" else output[:, None]
        if output.ndim != 4:
            raise RigError(f"{self.path}: output '{self._output_name}' has rank {output.ndim}, expected 3 or 4")
        channels_last = output if self.spec.output_layout == "NHWC" else output.transpose(0, 2, 3, 1)
        if self.spec.output_kind == "logits":
            if channels_last.shape[-1] == 1:
                channels_last = expit(channels_last)
            else:
                channels_last = softmax(channels_last, axis=-1)
        if not 0 <= self.spec.person_channel < channels_last.shape[-1]:
            raise RigError(
                f"{self.path}: person_channel {self.spec.person_channel} out of range for "
                f"{channels_last.shape[-1]} output channels"
            )
        return np.ascontiguousarray(channels_last[..., self.spec.person_channel], dtype=np.float32)


def _default_model_path() -> Path:
    from pipeline.models.registry import default_model_path

    return default_model_path()


def _open_session(path: Path, runtime: RuntimeOptions) -> ort.InferenceSession:
    if not Path(path).is_file():
        raise RigError(f"{path}: segmentation model not found")
    options = ort.SessionOptions()
    options.intra_op_num_threads = runtime.intra_op_num_threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = runtime.graph_optimization
    options.log_severity_level = 3  # warnings about unused initializers are noise here
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RigError(f"{path}: cannot load ONNX model ({message})") from None


def _check_image(rgb: np.ndarray, expected_rank: int) -> None:
    shape_text = "H×W×3" if expected_rank == 3 else "N×H×W×3"
    if not isinstance(rgb, np.ndarray) or rgb.ndim != expected_rank or rgb.shape[-1] != 3:
        raise RigError(f"segmentation input must be a float32 {shape_text} array, got {getattr(rgb, 'shape', type(rgb))}")
    if rgb.dtype != np.float32:
        raise RigError(f"segmentation input must be float32 in [0, 1], got {rgb.dtype}")
    if min(rgb.shape[-3:-1]) == 0:
        raise RigError(f"segmentation input is empty: shape {rgb.shape}")


def _pad_to_multiple(rgb: np.ndarray, multiple: int) -> np.ndarray:
    """Pad bottom/right by edge replication (zeros would draw a false border) to a size multiple."""
    height, width = rgb.shape[1:3]
    pad_h, pad_w = -height % multiple, -width % multiple
    if pad_h == 0 and pad_w == 0:
        return rgb
    return np.pad(rgb, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")


# -------------------------------------------------------------- benchmark ---


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rig bench segmentation``."""
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: the cached one)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    parser.add_argument("--frames", type=int, default=50, help="timed frames per size (default 50)")


def bench_segmentation(args: argparse.Namespace) -> int:
    """Milliseconds per frame at the L515's 320×240 depth size and the model's native 256×256."""
    import time

    if args.frames < 1 or args.threads < 1:
        raise RigError("bench segmentation: --frames and --threads must be ≥ 1")
    segmenter = PersonSegmenter(args.model, RuntimeOptions(intra_op_num_threads=args.threads))
    rows = []
    for height, width in ((240, 320), (256, 256)):
        image = np.random.default_rng(0).random((height, width, 3), dtype=np.float32)
        for _ in range(3):  # warm-up: first runs allocate
            segmenter.predict(image)
        times = []
        for _ in range(args.frames):
            start = time.perf_counter()
            segmenter.predict(image)
            times.append((time.perf_counter() - start) * 1e3)
        rows.append({"size": f"{width}x{height}", "median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90))})
    result = {"model": str(segmenter.path), "threads": args.threads, "frames": args.frames, "results": rows}
    if args.json:
        strict_json.emit(result)
        return 0
    from rig import terminal
    from rich.table import Table

    table = Table(title=f"person segmentation, {args.threads} thread(s), {args.frames} frames")
    for column in ("size (W×H)", "median ms/frame", "p90 ms/frame"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(row["size"], f"{row['median_ms']:.2f}", f"{row['p90_ms']:.2f}")
    terminal.console().print(table)
    return 0
