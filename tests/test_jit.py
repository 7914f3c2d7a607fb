"""Without numba (as inside Blender) the filter and sensor kernels run as plain Python and give the same numbers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from orient2_core import jit

REPO = Path(__file__).resolve().parents[1]

# 200 samples of a turning, tilted device; the same script runs in this process (numba) and in one without it.
SCRIPT = """
import sys
import numpy as np
{block}
from orient2_core import jit
from orient2_core.device.filter import estimate_orientation
from orient2_core.device.sensors import SensorBoard
t = np.arange(200) / 256.0
gyr = np.stack([0.3 * np.sin(3 * t), 0.2 * np.cos(2 * t), 0.5 + 0 * t], -1)
acc = np.stack([0.5 + 0 * t, 0.2 * np.sin(t), -9.7 + 0 * t], -1)
mag = np.stack([18.0 + 0 * t, 1.0 + 0 * t, 45.0 + 0 * t], -1)
q = estimate_orientation(gyr, acc, mag, 256.0)
counts = np.concatenate(SensorBoard.create(seed=3).sample(gyr, acc / 9.81 * 9.80665, mag, 256.0), axis=1)
print(jit.COMPILED)
np.save(sys.argv[1], np.concatenate([q.ravel(), counts.ravel().astype(float)]))
"""


def _run(tmp_path: Path, *, without_numba: bool) -> tuple[bool, np.ndarray]:
    out = tmp_path / ("plain.npy" if without_numba else "compiled.npy")
    block = "sys.modules['numba'] = None  # import numba now fails, as in Blender's Python" if without_numba else ""
    res = subprocess.run([sys.executable, "-c", SCRIPT.format(block=block), str(out)], cwd=REPO, check=True,
                         capture_output=True, text=True, stdin=subprocess.DEVNULL)
    return res.stdout.strip() == "True", np.load(out)


def test_plain_python_fallback_matches_numba(tmp_path):
    assert jit.COMPILED, "the development environment has numba; the kernels must be compiled here"
    compiled, with_numba = _run(tmp_path, without_numba=False)
    plain, without = _run(tmp_path, without_numba=True)
    assert compiled and not plain
    np.testing.assert_allclose(without, with_numba, rtol=0, atol=1e-12)



def test_a_missing_numba_is_quiet_and_a_broken_one_is_reported(tmp_path):
    """Without numba (Blender) the fallback is silent; a numba that is installed but fails to import (here one that
    needs a module that is not there) still falls back, with a warning naming the cause, never silently 100x
    slower."""
    broken = tmp_path / "site" / "numba"
    broken.mkdir(parents=True)
    (broken / "__init__.py").write_text("import orient2_no_such_dependency\n")
    probe = "from orient2_core import jit; print(jit.COMPILED)"
    cases = {"missing": (["-c", "import sys; sys.modules['numba'] = None; " + probe], {}),
             "broken": (["-c", probe], {"PYTHONPATH": f"{tmp_path / 'site'}:{REPO}"})}
    out = {}
    for name, (args, env) in cases.items():
        res = subprocess.run([sys.executable, "-W", "always", *args], cwd=REPO, capture_output=True, text=True,
                             check=True, stdin=subprocess.DEVNULL, env={**os.environ, **env})
        out[name] = (res.stdout.strip(), res.stderr)
    assert out["missing"] == ("False", "")
    assert out["broken"][0] == "False"
    assert "numba is installed but cannot be imported" in out["broken"][1]
    assert "orient2_no_such_dependency" in out["broken"][1]
