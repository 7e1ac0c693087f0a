"""Torch-free DQI prediction from an exported ONNX model (onnxruntime + numpy + fast-slic/OpenCV).

    predictor = Predictor("model.onnx")
    dqi_values = predictor.predict([cv2.imread("frame.png")])          # (B,) float32
    dqi_values, seconds = predictor.predict_timed(frames)              # per-stage latency

The ONNX file's metadata (written by `dqi export`) gives the preprocessing settings, so images are
prepared exactly as in training. A run directory or .pt checkpoint is accepted too; then (and only
then) torch is imported: its network runs in `dqi.models.checkpoint.CheckpointNetwork`, found by name through
`dqi.registry.checkpoint_runner`, for this package runs exported files and never imports `dqi.models`.

Closed-form models (`dqi.inference.linear`: `saliency`, `online-dqi`, `confidence`,
`detection-summary`) name the online features they are a function of (metadata `dqi.features`, or
`linear.json` in their run folder); the predictor computes those itself (`dqi.inference.features`), from
the frames and, where a feature needs it, the detector's boxes: `predictor.predict(frames, detections=[boxes, ...])`.

The hybrid (`dqi.models.hybrid`) is a network beside the exact saliency term S: its export's metadata
name the head features its graph takes as "features" (`dqi.head_features`, e.g. the detection summary)
and, in the "residual" way, the line of S the runtime adds to the graph's output (`dqi.saliency_line`).
`predict_timed` computes S in a thread beside the preprocessing and the network (its time is the
"saliency" stage), so the frame costs about the longer of the two, not their sum.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqi._util.images import check_image
from dqi.errors import DataError
from dqi.inference.preprocess import PreprocessConfig, preprocess, stack
from dqi.version import DQI_DEFINITION_VERSION

__all__ = ["Predictor", "PredictorRecipe", "STAGES"]

# Keys of `predict_timed`'s seconds: preprocessing stages (see dqi.inference.preprocess) and the network;
# a hybrid adds "saliency", the exact saliency term computed beside them.
STAGES = ("resize", "superpixels", "features", "network")

_REQUIRED = ("dqi.preprocess", "dqi.model_name", "dqi.definition_version", "dqi.inputs")
_REQUIRED_LINEAR = ("dqi.features", "dqi.model_name", "dqi.definition_version")


@dataclass(frozen=True)
class PredictorRecipe:
    """How to open a `Predictor`, hashable and cheap to ship: `dqi._util.parallel.per_process(recipe)` opens
    the model once per worker process instead of shipping it with every block."""

    path: str
    threads: int | None = None

    def __call__(self) -> Predictor:
        return Predictor(self.path, threads=self.threads)


IMAGE_FEATURES = frozenset({"saliency_term", "object_term_all"})  # of `dqi.inference.features`: need the pixels


class Predictor:
    """Predicts the target (DQI by default) of BGR frames with an exported ONNX model (or, via torch, a checkpoint).

    Args:
        path: a .onnx file from `dqi export`, or a run directory / .pt checkpoint (needs torch).
        threads: onnxruntime intra-op threads (None: onnxruntime's default, all cores).

    Attributes:
        preprocess_config: PreprocessConfig read from the file.
        model_name, preset: as exported ("" preset for baselines).
        metadata: all metadata strings of the ONNX file (empty for checkpoints).
        target: the label column the model learned ("dqi", "f1", ...; metadata `dqi.target`, linear.json's
            or the checkpoint's train config): `dqi.registry.score_label(target)` names its scores.

    Raises:
        DataError naming the file: missing, not ONNX, dqi metadata missing or not matching the
        graph's inputs, or labels of another DQI definition version.
    """

    def __init__(self, path: str | Path, *, threads: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DataError("model file not found", self.path)
        self._network = None  # a run folder's torch network (`dqi.models.checkpoint.CheckpointNetwork`)
        self._session = None
        self._linear = None
        self.metadata: dict[str, str] = {}
        self.features: tuple[str, ...] | None = None  # closed-form models: the online features they need
        self.head_features: tuple[str, ...] = ()  # a hybrid's: the graph's "features" input
        # a "residual" hybrid's line of S (and O_all, ...): a `dqi.inference.linear.LinearPredictor`
        self.saliency_line = None
        self._output = "dqi"
        self._pool: ThreadPoolExecutor | None = None
        self.target = "dqi"
        self._threads = threads
        from dqi.inference.linear import LINEAR_FILE

        if self.path.is_dir() and (self.path / LINEAR_FILE).is_file() or self.path.name == LINEAR_FILE:
            self._open_linear()
        elif self.path.is_dir() or self.path.suffix in (".pt", ".pth"):
            self._open_checkpoint()
        else:
            self._open_onnx(threads)

    @property
    def needs_detections(self) -> bool:
        """Whether `predict` needs the detector's boxes of each frame."""
        from dqi.inference.features import needs_detections

        names = (*(self.features or ()), *self.head_features)
        return bool(names) and needs_detections(names)

    @property
    def computes_saliency(self) -> bool:
        """Whether the runtime computes the exact saliency term beside a network (a hybrid)."""
        return self.saliency_line is not None or bool(set(self.head_features) & IMAGE_FEATURES)

    def _open_linear(self) -> None:
        from dqi.inference.linear import load_linear

        self._linear = load_linear(self.path)
        self.features, self.target = self._linear.features, self._linear.target
        self.model_name, self.preset, self.preprocess_config = self._linear.name, "", None

    def _open_onnx(self, threads: int | None) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = int(threads)
        try:
            self._session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types for bad files
            raise DataError(f"not a readable ONNX model: {error}", self.path) from error
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        if "dqi.features" in meta and "dqi.preprocess" not in meta:
            return self._open_linear_onnx(meta)
        missing = [key for key in _REQUIRED if key not in meta]
        if missing:
            raise DataError(f"ONNX model lacks dqi metadata {', '.join(missing)}: export it with `dqi export`",
                            self.path)
        self._check_version(meta)
        try:
            self.preprocess_config = PreprocessConfig.from_dict(json.loads(meta["dqi.preprocess"]))
            names = json.loads(meta["dqi.inputs"])
            self._open_hybrid_metadata(meta)
        except (ValueError, TypeError, KeyError) as error:  # JSONDecodeError and ConfigError are ValueErrors
            raise DataError(f"bad dqi metadata: {error}", self.path) from error
        self.metadata = meta
        self.model_name = meta["dqi.model_name"]
        self.preset = meta.get("dqi.preset", "")
        self.target = meta.get("dqi.target", "dqi")
        self._names = names
        self._output = self._session.get_outputs()[0].name
        self._check_graph()

    def _open_hybrid_metadata(self, meta: dict[str, str]) -> None:
        from dqi.inference.features import check_names
        from dqi.inference.linear import LinearPredictor

        if "dqi.head_features" in meta:
            names = json.loads(meta["dqi.head_features"])
            self.head_features = check_names(names) if names else ()
        if "dqi.saliency_line" in meta:
            line = json.loads(meta["dqi.saliency_line"])
            self.saliency_line = LinearPredictor("hybrid line", tuple(map(str, line["features"])),
                                                 tuple(map(float, line["coef"])), float(line["intercept"]))

    def _check_version(self, meta: dict[str, str]) -> None:
        if meta["dqi.definition_version"] != DQI_DEFINITION_VERSION:
            raise DataError(f"model learned DQI definition version {meta['dqi.definition_version']}, this dqi "
                            f"computes version {DQI_DEFINITION_VERSION}: re-train or use a matching dqi",
                            self.path)

    def _open_linear_onnx(self, meta: dict[str, str]) -> None:
        from dqi.inference.features import check_names

        missing = [key for key in _REQUIRED_LINEAR if key not in meta]
        if missing:
            raise DataError(f"ONNX model lacks dqi metadata {', '.join(missing)}: export it with `dqi export`",
                            self.path)
        self._check_version(meta)
        try:
            self.features = check_names(json.loads(meta["dqi.features"]))
        except (ValueError, TypeError) as error:
            raise DataError(f"bad dqi metadata dqi.features: {error}", self.path) from error
        graph = {item.name: item.shape[1:] for item in self._session.get_inputs()}
        if set(graph) != {"features"} or graph["features"] != [len(self.features)]:
            raise DataError(f"ONNX inputs {graph} do not match its {len(self.features)} dqi.features", self.path)
        self.metadata = meta
        self.model_name, self.preset, self.preprocess_config = meta["dqi.model_name"], "", None
        self.target = meta.get("dqi.target", "dqi")
        self._names = ["features"]

    def _check_graph(self) -> None:
        """The graph's inputs must be what the metadata's preprocessing makes."""
        config = self.preprocess_config
        size, n = config.image_size, config.n_superpixels
        expected = {"pixels": [config.channels, size, size]}
        if n > 0:
            expected.update(sp_features=[n, 6], sp_size=[n], sp_pos=[n, 2], sp_mask=[n])
        if self.head_features:
            expected["features"] = [len(self.head_features)]
        graph = {item.name: item.shape[1:] for item in self._session.get_inputs()}
        # inputs the network ignores (positions without position encoding, the mask of `official`) are not in the graph
        if "pixels" not in graph or not set(graph) <= set(expected) or set(self._names) != set(graph):
            raise DataError(f"ONNX inputs {sorted(graph)} do not match its dqi metadata (expects "
                            f"{sorted(expected)})", self.path)
        for name, dims in ((name, expected[name]) for name in graph):
            if any(isinstance(d, int) and d != e for d, e in zip(graph[name], dims)) or len(graph[name]) != len(dims):
                raise DataError(f"ONNX input {name} has shape {graph[name]}, its dqi metadata makes {dims}",
                                self.path)

    def _open_checkpoint(self) -> None:
        from dqi.registry import checkpoint_runner

        # the torch network of a run folder, found by name: this layer runs exported files and imports no model
        self._network = checkpoint_runner()(self.path)
        config = self._network.config
        self.preprocess_config = config.preprocess
        self.model_name = config.name
        self.preset = config.preset or ""
        self.target = self._network.target
        if config.name == "hybrid":
            self.head_features = tuple(config.head_features)
            if config.saliency == "residual":
                from dqi.inference.linear import LinearPredictor

                self.saliency_line = LinearPredictor("hybrid line", tuple(config.line_features), tuple(config.coef),
                                                     float(config.intercept))

    def prepare(self, images_bgr: list[np.ndarray], timings: dict[str, float] | None = None,
                detections: list | None = None) -> dict[str, np.ndarray]:
        """The batched network inputs of BGR uint8 (H, W, 3) frames (see dqi.inference.preprocess).

        `detections`: one `Boxes` per frame, for closed-form models whose features need them.
        """
        if len(images_bgr) == 0:
            raise DataError("no images to predict")
        if self.features is not None:
            return self._prepare_features(images_bgr, timings, detections)
        self._check_detections(images_bgr, detections)
        values = self._image_features(images_bgr, detections)[0] if self.computes_saliency else None
        return self._prepare_network(images_bgr, timings, detections, values)[0]

    def _check_detections(self, images_bgr, detections) -> None:
        if self.needs_detections and (detections is None or len(detections) != len(images_bgr)):
            names = self.features or tuple(dict.fromkeys((*self.head_features, *self._line_names())))
            raise DataError(f"{self.model_name} needs the detector's boxes of every frame (features "
                            f"{', '.join(names)}): pass --detections FILE or --detector SPEC")

    def _line_names(self) -> tuple[str, ...]:
        return self.saliency_line.features if self.saliency_line is not None else ()

    def _image_names(self) -> tuple[str, ...]:
        """A hybrid's values computed from the pixels: S (and O_all, from the same saliency map)."""
        return tuple(name for name in dict.fromkeys((*self._line_names(), *self.head_features))
                     if name in IMAGE_FEATURES)

    def _prepare_network(self, images_bgr, timings, detections, values
                         ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The network's inputs, a hybrid's "features" and "line" from `values` (`_image_features`) and the boxes;
        and the values of the boxes (`_box_values`, computed once for both)."""
        samples = []
        for index, image in enumerate(images_bgr):
            samples.append(preprocess(check_image(image, what=f"image {index}"), self.preprocess_config, timings,
                                      bgr=True))
        batch = stack(samples)
        start = time.perf_counter()
        boxes = self._box_values(images_bgr, detections)
        if self.head_features:
            frame = {**boxes, **(values or {})}
            batch["features"] = np.stack([frame[name] for name in self.head_features], axis=1).astype(np.float32)
            if timings is not None:
                timings["features"] = timings.get("features", 0.0) + time.perf_counter() - start
        if self.saliency_line is not None and values is not None:
            batch["line"] = self._line_values(boxes, values)
        return batch, boxes

    def _line_values(self, boxes: dict[str, np.ndarray], values: dict[str, np.ndarray]) -> np.ndarray:
        """(B, L) float32 values of the line: S (and O_all) from `values`, the rest from `boxes` (`_box_values`)."""
        frame = {**boxes, **values}
        return np.stack([frame[name] for name in self.saliency_line.features], axis=1).astype(np.float32)

    def _box_values(self, images_bgr, detections) -> dict[str, np.ndarray]:
        """A hybrid's values of the boxes alone (the detection summary, the mean score): {name: (B,)}."""
        from dqi.inference.features import compute_features

        names = [name for name in dict.fromkeys((*self._line_names(), *self.head_features))
                 if name not in IMAGE_FEATURES]
        if not names:
            return {}
        rows = np.array([compute_features(names, None, detections[index], height=image.shape[0])
                         for index, image in enumerate(images_bgr)])
        return {name: rows[:, i] for i, name in enumerate(names)}

    def _image_features(self, images_bgr, detections) -> tuple[dict[str, np.ndarray], float]:
        """The exact S (and O_all) of every frame at native resolution, as `dqi label`: ({name: (B,)}, seconds)."""
        from dqi.inference.features import compute_features

        start = time.perf_counter()
        names = self._image_names()
        rows = np.array([compute_features(names, check_image(image, what=f"image {index}"),
                                          None if detections is None else detections[index], threads=self._threads)
                         for index, image in enumerate(images_bgr)]).reshape(len(images_bgr), len(names))
        return {name: rows[:, i] for i, name in enumerate(names)}, time.perf_counter() - start

    def _prepare_features(self, images_bgr, timings, detections) -> dict[str, np.ndarray]:
        from dqi.inference.features import compute_features

        if self.needs_detections and (detections is None or len(detections) != len(images_bgr)):
            raise DataError(f"{self.model_name} needs the detector's boxes of every frame (features "
                            f"{', '.join(self.features)}): pass --detections FILE or --detector SPEC")
        start = time.perf_counter()
        rows = [compute_features(self.features, image, None if detections is None else detections[index],
                                 threads=self._threads) for index, image in enumerate(images_bgr)]
        if timings is not None:
            timings["features"] = timings.get("features", 0.0) + time.perf_counter() - start
        return {"features": np.stack(rows).astype(np.float32)}

    def run_network(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """The network on prepared inputs: dict of (B, ...) arrays -> (B,) float32 (a hybrid's line added)."""
        if self._linear is not None:
            return self._linear.predict(batch["features"].astype(np.float64)).astype(np.float32)
        out = self._run_graph(batch)
        if self.saliency_line is not None:  # a hybrid: the network's residual plus the line of the exact S
            if "line" not in batch:
                raise DataError(f"{self.model_name} adds the line of the exact saliency term: prepare() computes it")
            out = self.saliency_line.predict(batch["line"]) + out
        return out.astype(np.float32)

    def _run_graph(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """The ONNX graph or torch network alone, (B,) float32: a "residual" hybrid's residual, else the prediction."""
        if self._session is not None:
            return self._session.run([self._output], {name: batch[name] for name in self._names})[0].astype(np.float32)
        return self._network(batch, residual=self.saliency_line is not None)

    def predict(self, images_bgr: list[np.ndarray], detections: list | None = None) -> np.ndarray:
        """Predicted target (DQI by default) of each BGR uint8 (H, W, 3) frame, (B,) float32."""
        return self.run_network(self.prepare(images_bgr, detections=detections))

    def predict_timed(self, images_bgr: list[np.ndarray], detections: list | None = None
                      ) -> tuple[np.ndarray, dict[str, float]]:
        """Like `predict`, plus the seconds spent in each of `STAGES` for the whole batch."""
        timings = dict.fromkeys(STAGES, 0.0)
        if self.features is None and self.computes_saliency:
            return self._predict_hybrid(images_bgr, timings, detections)
        batch = self.prepare(images_bgr, timings, detections)
        start = time.perf_counter()
        out = self.run_network(batch)
        timings["network"] = time.perf_counter() - start
        return out, timings

    def _predict_hybrid(self, images_bgr, timings, detections) -> tuple[np.ndarray, dict[str, float]]:
        """The exact S in a thread while the frames are prepared and (in the "residual" way) the network runs.

        The saliency map is numpy and OpenCV work, which releases the GIL, as onnxruntime does.
        """
        self._check_detections(images_bgr, detections)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dqi-saliency")
        pending = self._pool.submit(self._image_features, images_bgr, detections)
        values = None
        if set(self._image_names()) & set(self.head_features):  # the "input" way: S before the network
            values, timings["saliency"] = pending.result()
        batch, boxes = self._prepare_network(images_bgr, timings, detections, values)
        start = time.perf_counter()
        out = self._run_graph(batch)  # a "residual" hybrid's network alone; the line once S is there
        timings["network"] = time.perf_counter() - start
        if self.saliency_line is not None:
            values, timings["saliency"] = pending.result()
            out = (self.saliency_line.predict(self._line_values(boxes, values)) + out).astype(np.float32)
        return out, timings
