"""YOLOv5u/8/11 and RT-DETR through the ultralytics package (`ultralytics:<weights.pt|model.yaml>`).

ultralytics is AGPL-3.0: an optional extra (`pip install dqi[yolo]`), imported only here. It installs
opencv-python, which hides opencv-contrib's cv2.saliency: the install step reinstalls contrib after it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dqi.datasets.classmap import ClassMap
from dqi.detectors.base import DEFAULT_NMS_IOU, DEFAULT_SCORE_THRESHOLD, Detector, check_images, make_boxes
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, Frame

INSTALL_HINT = ("the ultralytics backend needs the optional extra: pip install 'dqi[yolo]' (AGPL-3.0), then "
                "reinstall OpenCV contrib: pip uninstall -y opencv-python opencv-python-headless && "
                "pip install --force-reinstall --no-deps opencv-contrib-python-headless==5.1.0.95")


def import_ultralytics():
    """Import ultralytics with every network attempt switched off; ImportError naming the extra when absent.

    - YOLO_OFFLINE=1: `ultralytics.utils.ONLINE` is computed at import by DNS lookups of one.one.one.one and
      dns.google unless this is set; with ONLINE False the telemetry events, Sentry, the pip update check and
      hub calls all stay off. So it must be set before the first import.
    - YOLO_AUTOINSTALL=0: `check_requirements` would otherwise `pip install` missing packages.
    - settings sync=False: the telemetry switch itself, in case ONLINE is ever forced on.
    - Global patches: see below.
    - Fonts: `check_font` downloads Arial.ttf when plotting (`requests.head` even offline), so this adapter
      never plots or saves annotated images (predict(save=False)).
    """
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "0")
    import PIL.Image
    import torch

    try:
        import ultralytics
        from ultralytics import RTDETR, YOLO  # noqa: F401  (imports the engine, which imports the patches)
        from ultralytics.utils import patches
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    # ultralytics monkey-patches PIL.Image.open (to pip-install pi-heif on an unidentified image, which
    # then raises ModuleNotFoundError for any corrupt file in the whole process) and torch.save when
    # `ultralytics.utils.patches` is first imported. Put back the originals it keeps, so that importing
    # it, here or anywhere else, changes nothing outside this adapter.
    if PIL.Image.open is getattr(patches, "image_open", None):
        PIL.Image.open = patches._image_open
    if torch.save is getattr(patches, "torch_save", None):
        torch.save = patches._torch_save
    from ultralytics.utils import SETTINGS

    if SETTINGS.get("sync", False):
        SETTINGS.update({"sync": False})
    return ultralytics


def _resolve(model: str) -> str:
    path = Path(model)
    if path.is_file():
        return str(path)
    if path.suffix in (".yaml", ".yml") and path.parent == Path("."):
        return model  # a model config shipped inside ultralytics (yolov8n.yaml, yolo11s.yaml, rtdetr-l.yaml)
    if path.suffix == ".pt":
        # ultralytics would download a missing official .pt from GitHub; this project never downloads.
        raise DataError("YOLO weights file not found (nothing is downloaded: put the file there)", path)
    raise ConfigError(f"ultralytics spec needs a .pt weights file or a .yaml model config, got {model!r}")


class UltralyticsDetector(Detector):
    """A model run through ultralytics' own predictor (letterbox, NMS and scaling are ultralytics')."""

    def __init__(self, model: str, *, device: str = "cpu", score_threshold: float | None = None,
                 nms_iou: float | None = None, class_map: ClassMap | None = None, max_det: int = 300) -> None:
        import_ultralytics()
        from ultralytics import RTDETR, YOLO

        source = _resolve(model)
        cls = RTDETR if "rtdetr" in Path(source).name.lower() else YOLO
        try:
            self.model = cls(source)
        except (FileNotFoundError, RuntimeError, KeyError, AttributeError) as error:
            raise DataError(f"ultralytics cannot load the model: {error}", source) from error
        class_map = class_map or ClassMap.default()
        self.labels = {int(i): class_map.map("coco", str(name)) for i, name in self.model.names.items()}
        self.score_threshold = DEFAULT_SCORE_THRESHOLD if score_threshold is None else float(score_threshold)
        self.nms_iou = DEFAULT_NMS_IOU if nms_iou is None else float(nms_iou)
        self.device = device
        self.max_det = max_det
        self.name = f"ultralytics:{Path(source).name}"
        self.spec = f"ultralytics:{model}"

    def detect(self, images: Sequence[np.ndarray], frames: Sequence[Frame] | None = None) -> list[Boxes]:
        images = check_images(images)
        if not images:
            return []
        results = self.model.predict(list(images), conf=self.score_threshold, iou=self.nms_iou, device=self.device,
                                     max_det=self.max_det, verbose=False, save=False)
        out = []
        for image, result in zip(images, results):
            boxes = result.boxes
            names = [self.labels.get(int(c)) for c in boxes.cls.cpu().numpy()]
            out.append(make_boxes(boxes.xyxy.cpu().numpy(), boxes.conf.cpu().numpy(), names,
                                  score_threshold=self.score_threshold, image_shape=image.shape))
        return out
