"""Running a trained predictor without torch: preprocessing, superpixels, the ONNX runtime, `dqi predict`.

`Predictor` (`dqi.inference.runtime.Predictor`) scores BGR frames from an exported `.onnx` file.
"""

from __future__ import annotations

__all__ = ["Predictor", "PredictorRecipe"]


def __getattr__(name: str):
    # Lazy: `import dqi.inference` must not import onnxruntime.
    if name in __all__:
        from dqi.inference import runtime

        return getattr(runtime, name)
    raise AttributeError(f"module 'dqi.inference' has no attribute {name!r}")
