"""The one place that imports OpenCV and checks it is the contrib build."""

from __future__ import annotations

import cv2

from dqi.errors import DQIError

_FIX = ("pip uninstall -y opencv-python opencv-python-headless opencv-contrib-python "
        "opencv-contrib-python-headless && pip install opencv-contrib-python-headless")


def require_contrib(module: str = "saliency"):
    """Return `cv2.<module>` from opencv-contrib, or raise naming the fix.

    Another OpenCV wheel installed after opencv-contrib-python-headless (ultralytics pulls one in)
    silently replaces the contrib modules.
    """
    found = getattr(cv2, module, None)
    if found is None:
        raise DQIError(f"OpenCV {cv2.__version__} has no cv2.{module}: another OpenCV wheel replaced "
                       f"opencv-contrib-python-headless. Fix: {_FIX}")
    return found
