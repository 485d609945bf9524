"""Camera rays: unit directions, centre pixel looks at the target, orientation, errors."""
import numpy as np
import pytest

from nif_cl.evaluation.camera import Camera


def test_rays_unit_and_centre_on_target():
    cam = Camera(eye=(0.5, -2, 0.5), target=(0.5, 0.5, 0.5), up=(0, 0, 1), fov_deg=30, width=5, height=5)
    o, d = cam.rays()
    assert o.shape == d.shape == (25, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    # odd resolution: the centre pixel ray points exactly at the target (float64 rounding)
    np.testing.assert_allclose(d[12], [0, 1, 0], atol=1e-12)
    # row 0 is the top: its rays go up (+z); column 0 is the left (-x when looking along +y)
    assert d[0, 2] > 0 and d[0, 0] < 0 and d[24, 2] < 0 and d[24, 0] > 0


def test_fov_edges():
    cam = Camera(eye=(0, 0, 0), target=(0, 1, 0), up=(0, 0, 1), fov_deg=90, width=2, height=1000)
    _, d = cam.rays()
    top = d[0]  # angle from the axis approaches fov/2 = 45° at the top row's centre
    ang = np.degrees(np.arctan2(top[2], top[1]))
    assert 44.5 < ang < 45.0


def test_orbit_frames_the_box_and_json():
    cam = Camera.orbit((0, 0, 0), (1, 1, 1), width=8, height=6)
    np.testing.assert_allclose(cam.target, (0.5, 0.5, 0.5))
    assert Camera.from_json(cam.to_json()) == cam


@pytest.mark.parametrize("kw,msg", [
    (dict(width=0), "resolution"),
    (dict(fov_deg=180), "fov"),
    (dict(eye=(0.5, 0.5, 0.5)), "distinct"),
    (dict(up=(0.0, 1.0, 0.0), eye=(0.5, -1, 0.5)), "parallel"),
])
def test_bad_cameras(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Camera(**kw)
