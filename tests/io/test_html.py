"""RUNDIR/report.html: one self-contained page, rendered by a real browser (headless Chromium)."""

import os
import shutil
import subprocess

import numpy as np
import pytest

from mrslam.io.html import report_html, write_report_html


def _run_dir(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (tmp_path / "plots").mkdir()
    fig, ax = plt.subplots()
    ax.plot(np.cos(np.linspace(0, 6, 50)), np.sin(np.linspace(0, 6, 50)), "r-", lw=4)
    fig.savefig(tmp_path / "plots" / "trajectories.png")
    plt.close(fig)
    rep = {"sequence": "00", "robots": 2, "scheme": "dii", "parts": [[0, 60], [3, 63]], "frames": 120,
           "keyframes": 40, "wall_s": 12.5, "relative_recall": 0.97, "relative_precision": 1.0,
           "reference_matches": 30, "schemes": {"dii": {"bytes_per_query": {"partial_query": 900.0,
                                                                          "full_query": 90000.0, "total": 90900.0},
                                                       "verified_matches": 31}},
           "closures": {"verifications": 20, "accepted": 17}, "vo": {"0": {"frames": 60, "fps": 9.5}},
           "faults": {"drop_rate": 0.0}, "warnings": ["robot 1: <tracking lost> once"]}
    rows = [{"query_robot": 1, "candidate_robot": 0, "status": "accepted"}] * 17
    return rep, rows


def test_report_page_is_self_contained_and_escaped(tmp_path):
    rep, rows = _run_dir(tmp_path)
    page = report_html(tmp_path, rep, rows)
    assert "data:image/png;base64," in page and "http" not in page.replace("http-equiv", "")  # nothing fetched
    assert "<script" not in page
    assert "&lt;tracking lost&gt;" in page  # text is escaped
    assert "0 - 1" in page and "90.900" in page  # closures by robot pair, kB per add-query


def test_chromium_renders_the_report(tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        if os.environ.get("CI"):
            pytest.fail("CI must install Debian's chromium (Makefile SYSTEM_PACKAGES)")
        pytest.skip("no chromium here (Debian: apt-get install chromium)")
    rep, rows = _run_dir(tmp_path)
    page = write_report_html(tmp_path, rep, rows)
    shot = tmp_path / "shot.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--screenshot={shot}", "--window-size=1200,1400", page.as_uri()],
                   capture_output=True, timeout=120, check=False)
    import matplotlib.image

    img = matplotlib.image.imread(shot)[..., :3]
    assert img.shape[0] >= 1000 and img.shape[1] >= 1000
    ink = (img.mean(axis=2) < 0.6).mean()  # text, table borders
    red = ((img[..., 0] > 0.8) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)).mean()  # the inline plot's line
    assert ink > 0.005 and red > 0.0005, (ink, red)
