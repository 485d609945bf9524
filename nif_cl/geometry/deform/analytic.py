"""The analytic deformation families: :class:`Identity`, :class:`Twist`, :class:`Bend`,
:class:`Taper`, :class:`Stretch`, :class:`SineWave` (closed-form maps of the rest cube, each
with its formula, axes, centre and parameter box in its docstring)."""
from __future__ import annotations

import math

import numpy as np

from .base import (_AXIS_NAMES, _CENTER, Deformation, Parameter, _axis_index, _col, _cos_m1,
                   _one_minus_cos_over_t, _positive, _register, _sinc_m1, _vec3)

__all__ = ["Identity", "Twist", "Bend", "Taper", "Stretch", "SineWave"]


@_register
class Identity(Deformation):
    """``y = x`` (``P = 0``; ``theta`` is an empty array, e.g. ``np.zeros(0)``)."""

    name = "identity"

    def __init__(self):
        self._parameters = ()

    def identity_theta(self):
        return np.zeros(0)

    def _forward(self, x, th):
        return np.array(x, dtype=np.float64)

    def _jacobian(self, x, th):
        return np.array(np.broadcast_to(np.eye(3), x.shape[:-1] + (3, 3)))

    def _inverse(self, y, th, tol, max_iter):
        return np.array(y, dtype=np.float64)


class _AxisFamily(Deformation):
    """Shared constructor bits: a main axis ``a`` and the other two ``(p, q)`` in cyclic
    order, so ``(e_p, e_q, e_a)`` is right-handed."""

    def _set_axis(self, axis, center):
        self.axis = _axis_index(axis)
        self.p = (self.axis + 1) % 3
        self.q = (self.axis + 2) % 3
        self.center = _vec3(center, "center")


@_register
class Twist(_AxisFamily):
    """Twist about the line through ``center`` parallel to ``axis``.

    ``y = c + R_axis(φ)(x − c)`` with ``φ(x) = θ·(x_a − c_a)``: the parameter
    ``angle`` = θ is the twist rate in radians per unit length, i.e. the total twist across
    the unit cube (the two faces ``x_a = c_a ± ½`` turn by ``±θ/2``).  The rotation is
    right-handed about ``+axis``.  Box: ``θ ∈ [−2·max_angle, 2·max_angle]``, so
    ``max_angle`` (default π) is the largest rotation any point of the cube undergoes and
    the default box reaches ±360° total across the object.  ``det J = 1`` everywhere; the
    inverse is closed form (rotate by ``−φ(y)``, since ``y_a = x_a``).  Identity: θ = 0.
    """

    name = "twist"

    def __init__(self, axis="z", center=_CENTER, max_angle=math.pi):
        self._set_axis(axis, center)
        self.max_angle = _positive(max_angle, "max_angle")
        self._parameters = (Parameter("angle", -2 * self.max_angle, 2 * self.max_angle, 0.0),)

    def identity_theta(self):
        return np.zeros(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "center": self.center.tolist(),
                "max_angle": self.max_angle}

    def _parts(self, x, th):
        a, p, q, c = self.axis, self.p, self.q, self.center
        ang = _col(th, 0)
        phi = ang * (x[..., a] - c[a])
        return ang, phi, x[..., p] - c[p], x[..., q] - c[q]

    def _forward(self, x, th):
        _, phi, u, v = self._parts(x, th)
        s, cm1 = np.sin(phi), _cos_m1(phi)
        y = np.array(x, dtype=np.float64)
        y[..., self.p] = x[..., self.p] + cm1 * u - s * v
        y[..., self.q] = x[..., self.q] + s * u + cm1 * v
        return y

    def _jacobian(self, x, th):
        ang, phi, u, v = self._parts(x, th)
        s, c = np.sin(phi), np.cos(phi)
        a, p, q = self.axis, self.p, self.q
        J = np.zeros(phi.shape + (3, 3))
        J[..., p, p] = c
        J[..., p, q] = -s
        J[..., q, p] = s
        J[..., q, q] = c
        J[..., a, a] = 1.0
        J[..., p, a] = -ang * (s * u + c * v)
        J[..., q, a] = ang * (c * u - s * v)
        return J

    def _inverse(self, y, th, tol, max_iter):
        _, phi, u, v = self._parts(y, th)  # y_a = x_a, so φ(y) = φ(x)
        s, cm1 = np.sin(phi), _cos_m1(phi)
        x = np.array(y, dtype=np.float64)
        x[..., self.p] = y[..., self.p] + cm1 * u + s * v
        x[..., self.q] = y[..., self.q] - s * u + cm1 * v
        return x


@_register
class Bend(_AxisFamily):
    """Barr bend of the bar along ``axis`` (a) into a circular arc curving toward
    ``+direction`` (b); the third axis is unchanged.

    With curvature ``κ = θ/length`` (``angle`` = θ: the angle the bar turns through
    across ``length`` units along the axis; default ``length = 1``, the cube), offsets
    ``s = x_a − c_a`` along the bar and ``d = x_b − c_b`` toward the bend, and ``t = κ s``::

        y_a = c_a + sin(t)/κ − d·sin t        y_b = c_b + (1 − cos t)/κ + d·cos t

    i.e. the centre line ``d = 0`` becomes the arc of radius ``1/κ`` about the centre of
    curvature ``c + e_b/κ`` with arc length preserved, and the faces ``x_a = c_a ± length/2``
    turn by ``±θ/2``.  Written with ``sin(t)/t`` and ``(1 − cos t)/t`` (series for
    ``|t| < 0.01``), so θ = 0 is exactly the identity and small angles never divide by zero.
    The bend is not clamped: the whole line is bent, so the map is smooth everywhere.
    ``det J = 1 − κ d``: points farther than the radius ``1/κ`` on the inner side fold; the
    unit cube (``|d| ≤ ½``) stays fold-free for θ < 2 rad ≈ 115°, and a 180° bend folds the
    inner ``(½ − 1/π)`` of the cube (thin objects fare better; the deformed grid reports
    inverted voxels).  Box: ``θ ∈ [0, max_angle]`` (default π = 180°); negative angles bend
    toward ``−b`` (allowed unless ``strict``).  Inverse: closed form
    (``t = atan2(κ Y_a, 1 − κ Y_b)``, ``s = t/κ``, ``d = Y_b cos t − Y_a sin t + s (1 −
    cos t)/t`` with ``Y = y − c``) giving the preimage on the unfolded branch, verified by
    a forward evaluation.  Identity: θ = 0.
    """

    name = "bend"

    def __init__(self, axis="z", direction="x", center=_CENTER, max_angle=math.pi, length=1.0):
        self._set_axis(axis, center)
        self.direction = _axis_index(direction, "direction")
        if self.direction == self.axis:
            raise ValueError("Bend: direction must differ from axis")
        self.max_angle = _positive(max_angle, "max_angle")
        self.length = _positive(length, "length")
        self._parameters = (Parameter("angle", 0.0, self.max_angle, 0.0),)

    def identity_theta(self):
        return np.zeros(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "direction": _AXIS_NAMES[self.direction],
                "center": self.center.tolist(), "max_angle": self.max_angle,
                "length": self.length}

    def _forward(self, x, th):
        a, b, c = self.axis, self.direction, self.center
        k = _col(th, 0) / self.length
        s = x[..., a] - c[a]
        d = x[..., b] - c[b]
        t = k * s
        y = np.array(x, dtype=np.float64)
        y[..., a] = x[..., a] + s * _sinc_m1(t) - d * np.sin(t)
        y[..., b] = x[..., b] + s * _one_minus_cos_over_t(t) + d * _cos_m1(t)
        return y

    def _jacobian(self, x, th):
        a, b, c = self.axis, self.direction, self.center
        k = _col(th, 0) / self.length
        s = x[..., a] - c[a]
        d = x[..., b] - c[b]
        t = k * s
        st, ct = np.sin(t), np.cos(t)
        g = 1.0 - k * d
        w = 3 - a - b
        J = np.zeros(t.shape + (3, 3))
        J[..., a, a] = g * ct
        J[..., a, b] = -st
        J[..., b, a] = g * st
        J[..., b, b] = ct
        J[..., w, w] = 1.0
        return J

    def _inverse(self, y, th, tol, max_iter):
        a, b, c = self.axis, self.direction, self.center
        k = np.broadcast_to(_col(th, 0) / self.length, y.shape[:-1])
        Ya = y[..., a] - c[a]
        Yb = y[..., b] - c[b]
        flat = np.abs(k) < 1e-200
        ks = np.where(flat, 1.0, k)
        t = np.where(flat, 0.0, np.arctan2(k * Ya, 1.0 - k * Yb))
        s = np.where(flat, Ya, t / ks)
        d = Yb * np.cos(t) - Ya * np.sin(t) + s * _one_minus_cos_over_t(t)
        x = np.array(y, dtype=np.float64)
        x[..., a] = c[a] + s
        x[..., b] = c[b] + d
        return self._verify(x, y, th, tol)


@_register
class Taper(_AxisFamily):
    """Linear taper of the cross-section along ``axis``.

    ``y_a = x_a``, ``y_⊥ = c_⊥ + σ(x_a)·(x_⊥ − c_⊥)`` for the two other axes, with scale
    ``σ(x_a) = 1 + k·(x_a − c_a)``: the parameter ``amount`` = k is the scale gradient per
    unit length, so the cube's faces ``x_a = c_a ± ½`` are scaled by ``1 ± k/2``.  Box:
    ``k ∈ [−max_amount, max_amount]``, default ``max_amount = 1.5`` (scales 0.25…1.75);
    ``max_amount < 2`` is required so the scale stays positive across the cube.
    ``det J = σ²``: driven past zero scale (``|k| > 2``, ``strict=False``) the cross-section
    collapses on the plane ``σ = 0`` (``det J = 0`` there, which ``is_inverted`` reports)
    and is turned by 180° beyond it, where det J is positive again: ``is_inverted`` flags
    only the plane itself, so do not rely on it to detect a taper through zero (use
    ``strict=True`` to keep poses in the box).
    Inverse: closed form ``x_⊥ = c_⊥ + (y_⊥ − c_⊥)/σ(y_a)``; ``σ(y_a) = 0`` raises
    :class:`DeformationInverseError`.  Identity: k = 0.
    """

    name = "taper"

    def __init__(self, axis="z", center=_CENTER, max_amount=1.5):
        self._set_axis(axis, center)
        self.max_amount = _positive(max_amount, "max_amount")
        if self.max_amount >= 2.0:
            raise ValueError(
                f"Taper: max_amount must be < 2 so the scale 1 ± k/2 stays positive across the "
                f"cube, got {max_amount!r}"
            )
        self._parameters = (Parameter("amount", -self.max_amount, self.max_amount, 0.0),)

    def identity_theta(self):
        return np.zeros(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "center": self.center.tolist(),
                "max_amount": self.max_amount}

    def _forward(self, x, th):
        a, c = self.axis, self.center
        km = _col(th, 0) * (x[..., a] - c[a])  # σ − 1
        y = np.array(x, dtype=np.float64)
        for j in (self.p, self.q):
            y[..., j] = x[..., j] + km * (x[..., j] - c[j])
        return y

    def _jacobian(self, x, th):
        a, c = self.axis, self.center
        k = _col(th, 0)
        sig = 1.0 + k * (x[..., a] - c[a])
        J = np.zeros(sig.shape + (3, 3))
        J[..., a, a] = 1.0
        for j in (self.p, self.q):
            J[..., j, j] = sig
            J[..., j, a] = k * (x[..., j] - c[j])
        return J

    def _inverse(self, y, th, tol, max_iter):
        a, c = self.axis, self.center
        sig = np.broadcast_to(1.0 + _col(th, 0) * (y[..., a] - c[a]), y.shape[:-1])
        zero = sig == 0.0
        if zero.any():
            self._raise_failed(zero, np.full(zero.shape, np.inf),
                               "the cross-section scale is zero there: no preimage")
        x = np.array(y, dtype=np.float64)
        for j in (self.p, self.q):
            x[..., j] = c[j] + (y[..., j] - c[j]) / sig
        return x


@_register
class Stretch(_AxisFamily):
    """Scale by ``scale`` = s along ``axis`` about ``center``.

    ``y_a = c_a + s·(x_a − c_a)``; with ``volume_preserving=True`` the two other axes are
    scaled by ``1/√s`` about the centre (squash and stretch, ``det J = 1``), otherwise they
    are unchanged (``det J = s``).  Box: ``s ∈ [min_scale, max_scale]``, default
    ``[0.5, 2]``.  Outside the box (``strict=False``) a negative s mirrors the axis
    (``det J < 0``: inverted); volume-preserving stretch needs ``s > 0`` (``ValueError``).
    Inverse: closed form; ``s = 0`` raises :class:`DeformationInverseError`.  Identity:
    s = 1.
    """

    name = "stretch"

    def __init__(self, axis="z", center=_CENTER, volume_preserving=False, min_scale=0.5,
                 max_scale=2.0):
        self._set_axis(axis, center)
        self.volume_preserving = bool(volume_preserving)
        self.min_scale = _positive(min_scale, "min_scale")
        self.max_scale = _positive(max_scale, "max_scale")
        if not self.min_scale <= 1.0 <= self.max_scale:
            raise ValueError(
                f"Stretch: need min_scale <= 1 <= max_scale (1 is the identity), got "
                f"[{min_scale}, {max_scale}]"
            )
        self._parameters = (Parameter("scale", self.min_scale, self.max_scale, 1.0),)

    def identity_theta(self):
        return np.ones(1)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "center": self.center.tolist(),
                "volume_preserving": self.volume_preserving, "min_scale": self.min_scale,
                "max_scale": self.max_scale}

    def _check_theta(self, th):
        if self.volume_preserving and np.any(th[:, 0] <= 0):
            b = int(np.argmax(th[:, 0] <= 0))
            raise ValueError(
                f"stretch: parameter 'scale' = {float(th[b, 0])!r} (pose {b}) must be > 0 for a "
                f"volume-preserving stretch (the cross-section scales by 1/sqrt(scale))"
            )

    def _factors(self, th):
        s = _col(th, 0)
        perp = 1.0 / np.sqrt(s) if self.volume_preserving else np.ones_like(s)
        return s, perp

    def _forward(self, x, th):
        s, perp = self._factors(th)
        c = self.center
        y = np.array(x, dtype=np.float64)
        y[..., self.axis] = x[..., self.axis] + (s - 1.0) * (x[..., self.axis] - c[self.axis])
        if self.volume_preserving:
            for j in (self.p, self.q):
                y[..., j] = x[..., j] + (perp - 1.0) * (x[..., j] - c[j])
        return y

    def _jacobian(self, x, th):
        s, perp = self._factors(th)
        shape = x.shape[:-1]
        J = np.zeros(shape + (3, 3))
        J[..., self.axis, self.axis] = np.broadcast_to(s, shape)
        for j in (self.p, self.q):
            J[..., j, j] = np.broadcast_to(perp, shape)
        return J

    def _inverse(self, y, th, tol, max_iter):
        s, perp = self._factors(th)
        if np.any(s == 0.0):
            zero = np.broadcast_to(s == 0.0, y.shape[:-1])
            self._raise_failed(zero, np.full(zero.shape, np.inf),
                               "scale is zero: the map is not invertible")
        c = self.center
        x = np.array(y, dtype=np.float64)
        a = self.axis
        x[..., a] = c[a] + (y[..., a] - c[a]) / s
        if self.volume_preserving:
            for j in (self.p, self.q):
                x[..., j] = c[j] + (y[..., j] - c[j]) / perp
        return x


@_register
class SineWave(Deformation):
    """Sine-wave morph: ``y = x + A·sin(2π f x_d + φ)·e_b``.

    ``axis`` = b is the displacement direction, ``drive_axis`` = d the coordinate that
    drives it (absolute coordinate, not relative to a centre), ``frequency`` f in cycles per
    unit length (default 1).  Parameters: ``amplitude`` A ∈ [0, max_amplitude] (default
    0.1) and ``phase`` φ ∈ [−π, π] (a negative amplitude is the same as φ + π).
    ``J = I + A 2πf cos(·) e_b e_dᵀ``.  With ``drive_axis != axis`` (default: displacement
    along x driven by z) this is a shear: ``det J = 1``, and the inverse is closed form since
    the driving coordinate is unchanged (``x_b = y_b − A sin(2πf y_d + φ)``).  With
    ``drive_axis == axis`` (a compression wave) ``det J = 1 + A 2πf cos(·)``: it folds where
    ``A·2πf > 1`` (not in the default box: 0.1·2π ≈ 0.63), and the inverse is damped Newton
    from ``x0 = y``.  Identity: A = 0 (any phase; ``identity_theta`` uses φ = 0).
    """

    name = "sine_wave"

    def __init__(self, axis="x", drive_axis="z", frequency=1.0, max_amplitude=0.1):
        self.axis = _axis_index(axis)
        self.drive_axis = _axis_index(drive_axis, "drive_axis")
        self.frequency = _positive(frequency, "frequency")
        self.max_amplitude = _positive(max_amplitude, "max_amplitude")
        self._parameters = (
            Parameter("amplitude", 0.0, self.max_amplitude, 0.0),
            Parameter("phase", -math.pi, math.pi, 0.0),
        )

    def identity_theta(self):
        return np.zeros(2)

    def _args(self):
        return {"axis": _AXIS_NAMES[self.axis], "drive_axis": _AXIS_NAMES[self.drive_axis],
                "frequency": self.frequency, "max_amplitude": self.max_amplitude}

    def _arg(self, x, th):
        return 2.0 * math.pi * self.frequency * x[..., self.drive_axis] + _col(th, 1)

    def _forward(self, x, th):
        y = np.array(x, dtype=np.float64)
        y[..., self.axis] = x[..., self.axis] + _col(th, 0) * np.sin(self._arg(x, th))
        return y

    def _jacobian(self, x, th):
        arg = self._arg(x, th)
        J = np.array(np.broadcast_to(np.eye(3), arg.shape + (3, 3)))
        J[..., self.axis, self.drive_axis] += (
            _col(th, 0) * (2.0 * math.pi * self.frequency) * np.cos(arg)
        )
        return J

    def _inverse(self, y, th, tol, max_iter):
        if self.axis != self.drive_axis:
            x = np.array(y, dtype=np.float64)
            x[..., self.axis] = y[..., self.axis] - _col(th, 0) * np.sin(self._arg(y, th))
            return x
        return self._newton(y, th, y, tol, max_iter)


