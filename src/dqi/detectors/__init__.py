"""Detector backends behind one interface: `create_detector(spec) -> Detector`, `Detector.detect(images)`.

Specs:
    default | default:<checkpoint.pt>         the project's detector trained on `dqi synth` scenes (torch)
    default-fast | default:<export.onnx>     the same network exported to ONNX, run by onnxruntime (no torch);
                                             default-fast: the committed int8 export of `default`'s weights
    torchvision:<arch>[:<weights.pt>]        Faster R-CNN, RetinaNet, FCOS, SSD, SSDlite (COCO classes)
    ultralytics:<weights.pt|model.yaml>      YOLOv5u/8/11, RT-DETR (optional extra `dqi[yolo]`)
    onnx:<model.onnx>                        YOLO-format ONNX exports through onnxruntime
    darknet:<model.cfg>@<model.weights>      Darknet YOLOv3/v4 (and -tiny) in PyTorch
    yolov4-tiny                              COCO YOLOv4-tiny (files of the extra `dqi[yolov4]`)
    file:<detections>                        precomputed results (needs `dataset=`)

Example:
    >>> from dqi.detectors import create_detector
    >>> detector = create_detector("default", preset="yolov4")
    >>> boxes = detector.detect([bgr_image])[0]  # Boxes: xyxy, scores, labels (vocabulary names)
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, replace

from dqi.detectors.base import Detector
from dqi.detectors.presets import PRESETS, get_preset, resolve_thresholds
from dqi.errors import ConfigError

BACKENDS = ("default", "torchvision", "ultralytics", "onnx", "darknet", "file")
# detector specs that name a ready model rather than a backend
NAMED = ("default", "default-fast", "yolov4-tiny")

__all__ = ["BACKENDS", "PRESETS", "Detector", "DetectorRecipe", "create_detector", "for_workers", "get_preset",
           "detector_device", "runs_on_onnxruntime"]


def create_detector(spec: str, *, device: str = "cpu", preset: str | None = None,
                    score_threshold: float | None = None, nms_iou: float | None = None, dataset=None,
                    input_size: str | tuple[int, int] | None = None, names: str | None = None) -> Detector:
    """Build the detector a spec string names.

    Args:
        spec: see the module docstring.
        device: "cpu" or a torch device string ("cuda", "cuda:1").
        preset: "yolov4" or "dino" (the paper's thresholds); explicit thresholds override it.
        score_threshold, nms_iou: override the backend's defaults.
        dataset: the `dqi.datasets.Dataset` a `file:` spec's frame ids refer to.
        input_size: darknet and yolov4-tiny only: network input "WxH" (multiples of 32; default the cfg's).
        names: darknet only: a `.names` file of the classes (default COCO's 80).
    Raises:
        ConfigError: unknown backend, architecture or preset. DataError: missing or mismatched weights.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"detector spec must be a non-empty string, got {spec!r}")
    backend, _, rest = spec.strip().partition(":")
    score_threshold, nms_iou = resolve_thresholds(preset, score_threshold, nms_iou)
    thresholds = {"score_threshold": score_threshold, "nms_iou": nms_iou}
    darknet = backend == "darknet" or spec.strip() == "yolov4-tiny"
    if not darknet and (input_size is not None or names is not None):
        raise ConfigError(f"--input-size and --names apply to darknet: and yolov4-tiny detectors, not {spec!r}")
    if spec.strip() == "yolov4-tiny":
        from dqi.detectors.darknet import DarknetDetector, yolov4_tiny_files

        cfg, weights, coco_names = yolov4_tiny_files()
        return DarknetDetector(cfg, weights, names=names or coco_names, input_size=input_size, device=device,
                               spec="yolov4-tiny", **thresholds)
    if spec.strip() == "default-fast" or (backend == "default" and rest.lower().endswith(".onnx")):
        from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector

        fast = spec.strip() == "default-fast"
        return DefaultOnnxDetector(DEFAULT_ONNX if fast else rest, device=device, spec="default-fast" if fast else None,
                                   **thresholds)
    if backend == "default":
        from dqi.detectors.torchvision_backend import DefaultDetector

        return DefaultDetector(rest or None, device=device, **thresholds)
    if backend not in BACKENDS:
        close = difflib.get_close_matches(backend, (*BACKENDS, *NAMED), n=3, cutoff=0.5)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown detector backend {backend!r} in {spec!r}{hint}; "
                          f"specs: default, default-fast, yolov4-tiny, torchvision:<arch>[:<weights.pt>], "
                          f"ultralytics:<weights.pt|model.yaml>, onnx:<model.onnx>, darknet:<cfg>@<weights>, "
                          f"file:<detections>")
    if not rest:
        raise ConfigError(f"detector spec {spec!r} names no model: write {backend}:<...>")
    if backend == "torchvision":
        from dqi.detectors.torchvision_backend import TorchvisionDetector

        arch, _, weights = rest.partition(":")
        return TorchvisionDetector(arch, weights or None, device=device, **thresholds)
    if backend == "ultralytics":
        from dqi.detectors.ultralytics_backend import UltralyticsDetector

        return UltralyticsDetector(rest, device=device, **thresholds)
    if backend == "onnx":
        from dqi.detectors.onnx_backend import OnnxYoloDetector

        return OnnxYoloDetector(rest, device=device, **thresholds)
    if backend == "darknet":
        from dqi.detectors.darknet import DarknetDetector, parse_spec

        cfg, weights = parse_spec(rest)
        return DarknetDetector(cfg, weights, names=names, input_size=input_size, device=device, spec=spec.strip(),
                               **thresholds)
    from dqi.detectors.file_backend import FileDetector

    return FileDetector(rest, dataset, **thresholds)


def runs_on_onnxruntime(spec: str) -> bool:
    """Whether the detector `spec` names runs on onnxruntime, not torch: `onnx:`, `default-fast`, `default:<x.onnx>`."""
    backend, _, rest = str(spec).strip().partition(":")
    return backend in ("onnx", "default-fast") or (backend == "default" and rest.lower().endswith(".onnx"))


def detector_device(spec: str, device: str) -> str:
    """The device a command's `--device` names for the detector `spec`: "auto" is "cuda" when the
    detector's runtime (onnxruntime for `onnx:` and the default detector's ONNX, torch otherwise) sees a
    GPU, else "cpu"; others as given."""
    if device != "auto":
        return device
    backend = str(spec).strip().partition(":")[0]
    if backend == "file":
        return "cpu"
    if runs_on_onnxruntime(spec):
        import onnxruntime

        return "cuda" if "CUDAExecutionProvider" in onnxruntime.get_available_providers() else "cpu"
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


@dataclass(frozen=True)
class DetectorRecipe:
    """The arguments of `create_detector`, hashable and cheap to ship to a worker process or Ray task.

    Calling it builds the detector; `dqi._util.parallel.per_process(recipe)` builds it once per worker. A
    `file:` spec needs its dataset: `dataset` is then the dataset's spec string, opened in the worker.
    """

    spec: str
    device: str = "cpu"
    preset: str | None = None
    score_threshold: float | None = None
    nms_iou: float | None = None
    dataset: str | None = None
    input_size: str | None = None
    names: str | None = None

    def __call__(self) -> Detector:
        dataset = None
        if self.dataset is not None and self.spec.strip().startswith("file:"):
            from dqi.datasets import open_dataset

            dataset = open_dataset(self.dataset)
        return create_detector(self.spec, device=self.device, preset=self.preset,
                               score_threshold=self.score_threshold, nms_iou=self.nms_iou, dataset=dataset,
                               input_size=self.input_size, names=self.names)


def for_workers(recipe: DetectorRecipe, backend: str, workers: int | None) -> tuple[Detector, DetectorRecipe, dict]:
    """(the detector built here, the recipe the workers build, Ray task options) of a command's backend.

    The detector is built here too, to fail early on a wrong spec or missing weights and to name the
    settings; when the work runs elsewhere it loads on the CPU (Ray's workers may have GPUs this machine
    lacks). With Ray, a CUDA detector's tasks ask for one GPU each and use the one Ray gives them.
    """
    from dqi._util.parallel import per_process, ray_device_options, runs_elsewhere

    here = per_process(replace(recipe, device="cpu") if runs_elsewhere(backend, workers) else recipe)
    if backend != "ray":
        return here, recipe, {}
    device, options = ray_device_options(recipe.device)
    return here, replace(recipe, device=device), options
