"""The built-in world: procedural driving scenes with KITTI ground truth.

`sample_scene(rng, size)` draws a frame's parameters, `render_scene(params)` draws the image and its
labels, `synthesize(index, seed, size)` does both for frame `index` of world `seed`, and
`generate(out, n, seed, size, workers)` writes a KITTI-layout dataset (`dqi synth`).
"""

from __future__ import annotations

from dqi.synth.render import ObjectLabel, render_scene
from dqi.synth.scene import CLASSES, Camera, SceneObject, SceneParams, sample_scene
from dqi.synth.writer import generate, is_generated, synthesize

__all__ = ["CLASSES", "Camera", "ObjectLabel", "SceneObject", "SceneParams", "generate", "is_generated",
           "render_scene", "sample_scene", "synthesize"]
