"""Evaluation against the exact deformed mesh: held-out poses and rays (``evaluate``), the
metrics (``metrics``), the pinhole camera (``camera``), rendering (``render``) and image
files (``images``).

The functions named like their modules (``evaluate.evaluate``, ``render.render``) are not
re-exported here, so that ``nif_cl.evaluation.evaluate`` and ``nif_cl.evaluation.render``
stay the modules."""
from .camera import Camera
from .metrics import compare
from .render import Image, render_reference

__all__ = ["Camera", "compare", "Image", "render_reference"]
