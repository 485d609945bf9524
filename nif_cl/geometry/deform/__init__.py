"""Parameterized deformations of the rest cube ``[0,1]^3`` into deformed (world) space.

Host-side, float64 NumPy, vectorized over points *and* over a batch of poses.  Every family
implements the :class:`Deformation` protocol (see ``CONVENTIONS.md``):

* ``theta`` is a 1-D array of the family's ``P`` parameters, or a ``(B, P)`` batch of poses;
* ``forward(x, theta)``: with a 1-D ``theta``, ``x`` is ``(..., 3)`` and so is the result;
  with a batch ``(B, P)``, ``x`` is ``(N, 3)`` (the same points for every pose) or
  ``(B, N, 3)`` (one set per pose) and the result is ``(B, N, 3)``;
* ``jacobian(x, theta)`` → ``(..., 3, 3)`` with ``J[..., i, j] = ∂y_i/∂x_j``;
* ``inverse(y, theta)`` → rest points: closed form where one exists, else damped Newton
  on the Jacobian; a failed inverse raises :class:`DeformationInverseError` (it names how
  many points failed and the worst residual) instead of returning garbage.

Choices made where the paper and docs/design.md are silent (each family's docstring gives its
formula, axes, centre and parameter box):

* Every family's parameter defaults are its identity pose, so ``default_theta()`` equals
  ``identity_theta()`` for all built-ins.
* Maps are written as ``y = x + displacement`` so that the identity pose reproduces ``x``
  bit for bit (no ``c + (x - c)`` round-off) and small angles never divide by zero.
* A ``theta`` outside the parameter box is allowed by default (the stability sweeps drive
  poses past the box on purpose); ``strict=True`` raises :class:`ValueError` naming the
  parameter.  Wrong length and NaN/inf are always errors.
* Newton convergence test: ``‖f(x) − y‖∞ ≤ tol·(1 + ‖y‖∞)`` per point (absolute in cube
  units near the cube, relative far away).  Steps are capped at length 1 (a cube) and
  halved (backtracking, Armijo on ``‖f(x) − y‖²``) up to 40 times; a singular Jacobian falls
  back to a Cauchy (steepest descent) step.  Closed-form inverses ignore ``max_iter``.
* :class:`DeformationInverseError` is a :class:`ValueError` (a pose/point with no
  computable inverse is bad input for the caller).
"""
from .base import FAMILIES, Deformation, DeformationInverseError, Parameter, deformation_from_json
from .analytic import Bend, Identity, SineWave, Stretch, Taper, Twist
from .skinning import LinearBlendSkinning
from .compose import Compose

__all__ = [
    "Parameter",
    "DeformationInverseError",
    "Deformation",
    "Identity",
    "Twist",
    "Bend",
    "Taper",
    "Stretch",
    "SineWave",
    "LinearBlendSkinning",
    "Compose",
    "deformation_from_json",
    "FAMILIES",
]
