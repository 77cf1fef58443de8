"""``torchtrack demo`` end to end on a short sequence (a few seconds)."""
from __future__ import annotations

import importlib.util
import json
import re

import cv2
import pytest

from torchtrack.commands.demo import format_summary, run_demo


@pytest.mark.fused_only
def test_run_demo_writes_everything(tmp_path):
    out = tmp_path / "demo"
    s = run_demo(out, frames=8)
    assert s["frames"] == 8 and s["views"] == ["vr03", "vr05", "vr07", "vr13"]
    for name in ["track.json", "track.bvh", "metrics.json", "feet_x.png", "sequence/groundtruth.json"] + \
            [f"overlay_{v}.png" for v in s["views"]]:
        assert (out / name).is_file(), name
    for p in s["files"]["overlays"] + [s["files"]["plot"]]:
        assert cv2.imread(p) is not None
    cap = cv2.VideoCapture(s["files"]["video"])
    assert cap.read()[0]
    cap.release()
    if importlib.util.find_spec("rerun") is not None:      # the optional extra torchtrack[rerun]
        assert s["files"]["rerun"] == str(out / "track.rrd") and (out / "track.rrd").stat().st_size > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 8 and metrics["ankle_px_mean"] == s["ankle_px_mean"]
    # automatic initialization on the synthetic walk keeps the feet (loose bounds: a smoke test)
    assert s["ankle_px_mean"] < 20 and s["failures"] == 0 and 0 < s["es_percent"] < 60
    table = format_summary(s)
    assert "E_S" in table and "ms/frame" in table


@pytest.mark.fused_only
def test_demo_command_prints_the_table(tmp_path, capsys):
    from torchtrack.commands.cli import main
    assert main(["demo", "--out", str(tmp_path / "d"), "--frames", "4", "--views", "vr03,vr13", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "ankle error mean" in out and re.search(r"^views\s+vr03,vr13$", out, re.M)
    assert str(tmp_path / "d" / "track.json") in out
    assert main(["demo", "--out", str(tmp_path / "e"), "--frames", "1", "--quiet"]) == 2
