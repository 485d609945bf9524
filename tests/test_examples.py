"""Every script in ``examples/`` runs in its quick mode.

Protocol each example follows: it accepts ``--quick`` (small, seconds) and ``--out PATH``
(its main output file; parent directories are created).  The test runs it in a fresh
subprocess with the source tree first on ``PYTHONPATH``, under a timeout, and checks that
it exits 0 and wrote ``PATH`` (non-empty).
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
TIMEOUT_S = 300  # per script; quick modes take seconds on 2 cores


def test_examples_exist():
    assert EXAMPLES, f"no example scripts found in {ROOT / 'examples'}"


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs_quick(script, tmp_path):
    out = tmp_path / script.stem / f"{script.stem}.png"
    env = dict(os.environ)
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + rest)
    env["MPLBACKEND"] = "Agg"
    proc = subprocess.run([sys.executable, str(script), "--quick", "--out", str(out)],
                          cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, (f"{script.name} exited {proc.returncode}\n"
                                  f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
    assert out.is_file() and out.stat().st_size > 0, (
        f"{script.name} did not write {out}; stdout:\n{proc.stdout[-2000:]}")


def test_quickstart_preset_version_7(tmp_path):
    """The quickstart's quick run with ``--preset-version 7`` (the full run's default: the
    separate albedo field, float16 hash tables, the distance prior, the hit threshold 0.3)
    trains, renders, evaluates and saves a model whose file brings both fields back with
    half tables, the prior grid as it was built and the threshold."""
    out = tmp_path / "qs"
    env = dict(os.environ)
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + rest)
    env["MPLBACKEND"] = "Agg"
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"), "--quick",
                           "--preset-version", "7", "--out", str(out)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-2000:]}\nstderr:\n{proc.stderr[-3000:]}"
    from nif_cl.model.model import Model

    m = Model.load(out / "model.nif")
    assert m.albedo_field is not None and m.config.field.midpoints
    assert m.config.hit_threshold == 0.3
    assert m.field.table_dtype == "float16" and m.albedo_field.table_dtype == "float16"
    from nif_cl import data
    from nif_cl.geometry.distance_prior import prior_values

    R = m.resolution
    assert m.field_config.prior_resolution == R
    m.attach_mesh(data.load("default"))
    want = prior_values(m.mesh, R).transpose(2, 1, 0).ravel().astype(np.float32)
    assert np.array_equal(m.field.get_block("prior"), want)
    assert (out / "metrics.json").is_file()


def test_readme_api_tour_runs(tmp_path):
    """The README's API tour, as written (only the training shortened to 20 steps and the
    model file put in a temporary directory), runs without error and without importing an
    old module path (nif_cl._compat's DeprecationWarning, shown with -W always)."""
    text = (ROOT / "README.md").read_text()
    tour = text[text.index("## API tour"):]
    code = tour[tour.index("```python") + len("```python"):]
    code = code[:code.index("```")]
    assert "steps=2000" in code and '"bunny.nif"' in code
    code = code.replace("steps=2000", "steps=20").replace('"bunny.nif"',
                                                          repr(str(tmp_path / "bunny.nif")))
    env = dict(os.environ)
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + rest)
    proc = subprocess.run([sys.executable, "-W", "always::DeprecationWarning", "-c", code],
                          cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-2000:]}\nstderr:\n{proc.stderr[-3000:]}"
    assert "moved to nif_cl." not in proc.stderr, proc.stderr[-2000:]
