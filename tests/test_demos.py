"""Every demo script runs end to end (small sizes) in a subprocess."""

import pathlib
import subprocess
import sys

import cv2
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_body_tour_demo(tmp_path):
    out = tmp_path / "tour"
    proc = subprocess.run([sys.executable, str(ROOT / "demos" / "body_tour.py"), "--out", str(out),
                           "--arch", "cpu", "--size", "96x144"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "31 joints" in proc.stdout
    if "no offline rendering" in proc.stdout:
        return  # no Vulkan on this machine: the text part ran
    img = cv2.imread(str(out / "builtin_body.png"))
    assert img is not None and img.shape == (144, 96 * 8, 3)
    body = (img < 250).any(axis=2)
    # every panel shows a body: a few percent of its pixels, not blank and not full
    for i in range(8):
        frac = body[:, 96 * i: 96 * (i + 1)].mean()
        assert 0.03 < frac < 0.6, (i, frac)
    # +2 sd of the first (height) component is taller than -2 sd
    rows = [np.flatnonzero(body[:, 96 * i: 96 * (i + 1)].any(axis=1)) for i in (2, 3)]
    assert (rows[1][-1] - rows[1][0]) > (rows[0][-1] - rows[0][0])
