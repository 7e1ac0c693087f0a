"""Speed of `dqi.synth.artifacts` beside Automold's way of doing the same thing, side by side in one run.

Automold (the paper's artifact library) is not on PyPI; its schemes are written out plainly below
(whole-image blending per fog disc, 8-bit HLS round trip) so both run here on the same inputs.
Prints milliseconds per image and the ratio Automold-style / ours. Run: `python benchmarks/bench_artifacts.py`.
"""

from __future__ import annotations

import os
import platform
import time

import cv2
import numpy as np

from dqi.synth import artifacts


def automold_lightness(image: np.ndarray, factor: float) -> np.ndarray:
    hls = cv2.cvtColor(image, cv2.COLOR_RGB2HLS).astype(np.float64)
    hls[:, :, 1] = np.clip(hls[:, :, 1] * factor, 0, 255)
    return cv2.cvtColor(hls.astype(np.uint8), cv2.COLOR_HLS2RGB)


def automold_fog(image: np.ndarray, params: dict) -> np.ndarray:
    out = image.copy()
    for cx, cy in params["centres"]:  # Automold's add_blur: the whole image blended once per disc
        overlay = out.copy()
        cv2.circle(overlay, (cx, cy), params["radius"], (255, 255, 255), -1)
        out = cv2.addWeighted(overlay, params["alpha"], out, 1 - params["alpha"], 0)
    return cv2.blur(out, (params["blur"], params["blur"]))


def best_of(function, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def main() -> None:
    rng = np.random.default_rng(0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"OpenCV {cv2.__version__}, numpy {np.__version__} (best of 5)")
    print(f"{'artifact':<16}{'size':>10}{'ours ms':>10}{'automold ms':>13}{'ratio':>8}")
    for width, height in ((1242, 375), (621, 188)):
        image = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)
        for name, c in (("brighten", 0.5), ("darken", 0.5), ("fog", 0.5), ("fog", 1.0)):
            params = artifacts.sample_params(name, image.shape, c, np.random.default_rng(1))
            ours = best_of(lambda n=name, p=params, i=image: artifacts.apply(n, i, p))
            if name == "fog":
                theirs = best_of(lambda p=params, i=image: automold_fog(i, p))
            else:
                factor = params["factor"]
                theirs = best_of(lambda f=factor, i=image: automold_lightness(i, f))
            print(f"{name + f'({c})':<16}{f'{width}x{height}':>10}{ours:>10.2f}{theirs:>13.2f}{theirs / ours:>8.2f}")
        for name in ("speed", "noise", "jpeg", "rain", "low_light"):
            ours = best_of(lambda n=name, i=image: artifacts.ARTIFACTS[n](i, 0.5, seed=0))
            print(f"{name + '(0.5)':<16}{f'{width}x{height}':>10}{ours:>10.2f}{'-':>13}{'-':>8}")
    print("speed: the same passes as Automold's (bit-identical at 1242 px, see tests); Automold itself never "
          "ends below ~1100 px.")


if __name__ == "__main__":
    main()
