"""The command line: track / evaluate outputs (track.json, metrics.json), errors (exit 2, one
line), Ctrl-C keeping what was tracked, and the metrics (``torchtrack.metrics``)."""
import json
import logging

import numpy as np
import pytest
import torch

from torchtrack.body.model import DOF_INDEX, GIRDLE_DOFS, LUMBAR_DOFS, NUM_DOFS
from torchtrack.commands.cli import main
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.metrics import ankle_errors, leg_swaps
from torchtrack.synth.synthesize import synthesize

TRACK_KEYS = {"format", "sequence", "views", "fps", "joint_names", "joints3d", "dof_names", "poses", "body", "es",
              "seconds_per_frame", "config"}


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("seq"), frames=6, views=["vr03", "vr05", "vr13"], noise=0.5, seed=1)


@pytest.fixture(scope="module")
def tracked(seq_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("track")
    rc = main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--frames", "1:5", "--quiet"])
    assert rc == 0
    return out


@pytest.mark.parametrize("body_model", ["bending", "articulated"])
def test_track_model_bending_frees_the_lumbar_angles(seq_dir, tracked, tmp_path, body_model):
    """--model bending: the whole-body fit moves the lumbar angles, --model articulated the
    clavicles' too (the default, the paper's body, keeps them 0), and the track says which body
    it is."""
    lumbar = [DOF_INDEX[n] for n in LUMBAR_DOFS]
    girdle = [DOF_INDEX[n] for n in GIRDLE_DOFS]
    paper = read_track(tracked)
    assert paper.config["body_model"] == "paper" and bool((paper.poses[:, lumbar + girdle] == 0).all())
    assert main(["track", str(seq_dir), "--out", str(tmp_path), "--init", "groundtruth", "--frames", "1:5",
                 "--model", body_model, "--quiet"]) == 0
    bent = read_track(tmp_path)
    assert bent.config["body_model"] == body_model and float(bent.poses[:, lumbar].abs().max()) > 1e-4
    assert (float(bent.poses[:, girdle].abs().max()) > 1e-4) == (body_model == "articulated")


def test_track_writes_spec_outputs(tracked):
    data = json.loads((tracked / "track.json").read_text())
    assert TRACK_KEYS <= set(data)
    assert data["format"] == "torchtrack-track/1"
    assert data["views"] == ["vr03", "vr05", "vr13"]                  # all views: the default four are absent
    assert len(data["joints3d"]) == 4 and len(data["joints3d"][0]) == 17
    assert len(data["es"]) == 4 and len(data["es"][0]) == 3
    assert data["first_frame"] == 1 and data["seconds_per_frame"] > 0
    assert (tracked / "track.bvh").read_text().startswith("HIERARCHY")
    track = read_track(tracked)
    assert track.poses.shape == (4, NUM_DOFS)


def test_evaluate_prints_and_writes_metrics(seq_dir, tracked, capsys):
    assert main(["evaluate", str(seq_dir), str(tracked), "--quiet"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((tracked / "metrics.json").read_text())
    assert printed == saved
    assert set(saved["es_percent_per_view"]) == {"vr03", "vr05", "vr13"}
    for key in ("ankle_px_mean", "ankle_px_rms", "mpjpe_mm", "leg_swaps", "failures"):
        assert key in saved
    assert saved["ankle_px_mean"] < 6 and saved["leg_swaps"] == 0 and saved["failures"] == 0
    assert saved["ankle_px_rms"] >= saved["ankle_px_mean"]


@pytest.mark.parametrize("argv, needle", [
    (["track", "{missing}", "--out", "{out}"], "sequence folder not found"),
    (["track", "{seq}", "--out", "{out}", "--views", "vr03,vr99"], "vr99"),
    (["track", "{seq}", "--out", "{out}", "--frames", "9:20"], "--frames"),
    (["track", "{seq}", "--out", "{out}", "--frames", "a:b"], "--frames"),
    (["track", "{seq}", "--out", "{out}", "--iterations", "0"], "--iterations"),
    (["evaluate", "{seq}", "{out}"], "track.json"),
    (["track", "{seq}", "--out", "{out}", "--finest", "0.75"], "--finest"),
    (["track", "{seq}", "--out", "{out}", "--device", "cuda:abc"], "--device"),
    (["track", "{seq}", "--out", "{out}", "--device", "tpu"], "--device"),
    (["synth", "--out", "{out}", "--start", "-3"], "--start"),
    (["track", "{seq}", "--out", "{out}", "--frames", "::2"], "step"),
    (["track", "{seq}", "--out", "{out}", "--frames", "1:2:3:4"], "--frames"),
    (["track", "{seq}", "--out", "{out}", "--threads", "0"], "--threads"),
    (["track", "{seq}", "--out", "{out}", "--end-spacing", "0"], "--end-spacing"),
    (["track", "{seq}", "--out", "{out}", "--end-spacing", "nan"], "--end-spacing"),
    (["track", "{seq}", "--out", "{out}", "--scales", "12"], "at most --scales 5"),     # issue 26 cause #13
    (["track", "{seq}", "--out", "{out}", "--views", "vr03,vr03,vr05"], "named more than once"),   # cause #9
    (["experiment", "track", "--data", "{seq}", "--out", "{out}", "--workers", "0"], "--workers"),
    (["experiment", "track", "--data", "{seq}", "--out", "{out}", "--workers", "two"], "--workers"),
])
def test_bad_input_is_one_line_and_exit_2(seq_dir, tmp_path, capsys, argv, needle):
    fill = {"missing": str(tmp_path / "nope"), "out": str(tmp_path / "o"), "seq": str(seq_dir)}
    assert main([a.format(**fill) for a in argv] + ["--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()                               # no empty output folder left behind


def test_frames_take_negative_starts_without_equals_sign(seq_dir, tmp_path):
    out = tmp_path / "t"
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--frames", "-2:", "--quiet"]) == 0
    track = read_track(out)
    assert track.first_frame == 4 and track.num_frames == 2             # the last two of 6


def test_evaluate_refuses_a_track_of_another_sequence(tracked, tmp_path, capsys):
    other = synthesize(tmp_path / "other", frames=6, views=["vr03", "vr05", "vr13"], noise=0.5, seed=2)
    metrics = tracked / "metrics.json"
    before = metrics.read_bytes() if metrics.exists() else None
    assert main(["evaluate", str(other), str(tracked), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not of" in err and str(other) in err
    assert (metrics.read_bytes() if metrics.exists() else None) == before


@pytest.mark.parametrize("gait, condition", [("slow", "slowWalk"), ("fast", "fastWalk")])
def test_synth_mobo_names_the_condition_from_the_gait(tmp_path, capsys, gait, condition):
    assert main(["synth", "--out", str(tmp_path), "--layout", "mobo", "--gait", gait, "--frames", "2",
                 "--views", "vr03", "--quiet"]) == 0
    assert capsys.readouterr().out.strip().endswith(condition)


def test_main_leaves_global_state_as_it_found_it(seq_dir, tracked, tmp_path):
    import signal
    def handler(signum, frame):
        pass
    previous = signal.signal(signal.SIGTERM, handler)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        for argv in (["evaluate", str(seq_dir), str(tracked), "--threads", "1"],           # success
                     ["track", str(seq_dir), "--out", str(tmp_path / "o"), "--frames", "a"],  # bad input
                     ["track", str(seq_dir), "--out", str(tmp_path / "o"), "--threads", "0"]):
            main(argv + ["--quiet"])
            assert torch.get_num_threads() == 2, argv
            assert signal.getsignal(signal.SIGTERM) is handler, argv
        import logging
        assert logging.getLogger("torchtrack").level == logging.NOTSET
    finally:
        signal.signal(signal.SIGTERM, previous)
        torch.set_num_threads(threads)


def test_every_positional_argument_and_hypotheses_have_help():
    import argparse

    from torchtrack.commands.cli import build_parser
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if not action.option_strings:
                assert action.help, f"{name} {action.dest}: no help"
    hyp = next(a for a in sub.choices["track"]._actions if "--hypotheses" in a.option_strings)
    assert "2" in hyp.help and "swap" in hyp.help


def test_groundtruth_init_without_groundtruth_is_bad_input(seq_dir, tmp_path, capsys):
    import shutil
    copy = tmp_path / "nogt"
    shutil.copytree(seq_dir, copy)
    (copy / "groundtruth.json").unlink()
    assert main(["track", str(copy), "--out", str(tmp_path / "o"), "--init", "groundtruth", "--quiet"]) == 2
    assert "groundtruth.json" in capsys.readouterr().err


def _interrupt_at(monkeypatch, call: int) -> None:
    """Ctrl-C in the ``call``-th call of ``pipeline.track_frame``."""
    from torchtrack import pipeline
    calls = {"n": 0}
    real_frame = pipeline.track_frame

    def track_frame(*args):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return real_frame(*args)

    monkeypatch.setattr(pipeline, "track_frame", track_frame)


def test_ctrl_c_keeps_the_frames_tracked(seq_dir, tmp_path, monkeypatch):
    _interrupt_at(monkeypatch, 4)
    out = tmp_path / "t"
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 130
    assert read_track(out).num_frames == 3
    assert (out / "track.bvh").is_file()
    assert not list(out.glob("*.tmp"))


def test_metrics_detect_swaps_and_zero_error_for_the_truth(seq_dir):
    seq = Sequence.open(seq_dir)
    gt = seq.groundtruth.double()
    assert float(ankle_errors(seq.cameras.to(dtype=torch.float64), gt, gt).abs().max()) < 1e-6
    swapped = gt.clone()
    for a, b in ((1, 2), (3, 4), (5, 6), (7, 8)):
        swapped[:, [a, b]] = gt[:, [b, a]]
    assert not leg_swaps(gt, gt).any()
    assert leg_swaps(swapped, gt).all()


@pytest.mark.parametrize("extra", [["--dof", "full", "--keep-soles"], ["--dof", "walk", "--no-ambiguity"],
                                   ["--residual", "point"], ["--scales", "1", "--iterations", "2", "--finest", "0.5"]])
def test_track_options(seq_dir, tmp_path, extra):
    out = tmp_path / "t"
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--frames", ":2", "--quiet",
                 *extra]) == 0
    track = read_track(out)
    assert track.num_frames == 2 and torch.isfinite(track.poses).all()
    for flag, key in (("--dof", "dof"), ("--residual", "residual")):
        if flag in extra:
            assert track.config[key] == extra[extra.index(flag) + 1]
    assert track.config["ambiguity"] == ("--no-ambiguity" not in extra)
    assert track.config["shadows"] == ("--keep-soles" not in extra)


def test_finest_auto_tracks_a_large_person_at_a_lower_resolution(seq_dir, tmp_path, monkeypatch, caplog):
    """``--finest auto`` (the default) keeps full size for a person under twice ``PERSON_PX``, and
    halves the finest level while the person stays that tall: here, with the size asked for
    lowered to just under half the person's height, 1/2; the track records it."""
    from torchtrack.commands import cli
    seq = Sequence.open(seq_dir)
    rows = [np.flatnonzero(seq.mask(f, v).any(1)) for f in range(2) for v in seq.views]
    fewest = min(int(r[-1] - r[0] + 1) for r in rows)
    assert fewest < 2 * cli.PERSON_PX                                   # full size by default
    out = tmp_path / "t"
    argv = ["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--frames", ":2", "--quiet"]
    assert main(argv) == 0 and read_track(out).config["finest"] == 1.0
    monkeypatch.setattr(cli, "PERSON_PX", fewest // 2 - 1)
    with caplog.at_level(logging.INFO, logger="torchtrack.commands.cli"):
        assert main(argv[:-1]) == 0
    assert read_track(out).config["finest"] == 0.5
    assert any("finest level 1/2" in r.getMessage() for r in caplog.records)


def test_a_track_interrupted_before_its_first_frame_reads_back(seq_dir, tmp_path, monkeypatch):
    from torchtrack.fit import tracker
    monkeypatch.setattr(tracker.Tracker, "fit", lambda self, *a: (_ for _ in ()).throw(KeyboardInterrupt))
    out = tmp_path / "t"
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 130
    assert read_track(out).num_frames == 0


@pytest.mark.parametrize("text, needle", [("[]", "not a torchtrack-track/1"), ("{", "not a readable"),
                                          ('{"format": "torchtrack-track/1", "dof_names": [], "body": {}}', "lacks")])
def test_broken_track_files_are_input_errors(tmp_path, text, needle):
    from torchtrack.checks import InputError
    (tmp_path / "track.json").write_text(text)
    with pytest.raises(InputError, match=needle):
        read_track(tmp_path)


def test_broken_groundtruth_is_an_input_error(seq_dir, tmp_path):
    import shutil

    from torchtrack.checks import InputError
    copy = tmp_path / "s"
    shutil.copytree(seq_dir, copy)
    gt = json.loads((copy / "groundtruth.json").read_text())
    gt["joints3d"][0][0] = [1.0, 2.0]                                    # two coordinates
    (copy / "groundtruth.json").write_text(json.dumps(gt))
    with pytest.raises(InputError, match="groundtruth.json"):
        Sequence.open(copy)


def test_workers_auto_is_one_per_usable_cpu(monkeypatch):
    """``--workers auto`` (the default): the CPUs this process may run on, as many as the
    available memory holds; with --ray, 1."""
    from torchtrack.commands import cli, experiments
    monkeypatch.setattr(experiments.os, "sched_getaffinity", lambda pid: {0, 3, 5}, raising=False)
    monkeypatch.setattr(experiments, "available_memory", lambda: 100 * experiments.WORKER_BYTES)
    assert cli.parse_workers("auto", None) == 3 and cli.parse_workers("auto", "local") == 1
    assert cli.parse_workers("4", None) == 4
    monkeypatch.setattr(experiments, "available_memory", lambda: 2.5 * experiments.WORKER_BYTES)   # memory for two
    assert cli.parse_workers("auto", None) == 2 and isinstance(cli.parse_workers("auto", None), int)
    monkeypatch.setattr(experiments, "available_memory", lambda: 0)                        # still one
    assert cli.parse_workers("auto", None) == 1
    monkeypatch.setattr(experiments, "available_memory", lambda: None)                     # unknown: the CPUs
    assert cli.parse_workers("auto", None) == 3


def test_sigterm_during_initialization_says_nothing_was_written(seq_dir, tmp_path, monkeypatch, caplog):
    """issue 26 cause #11: SIGTERM while the start is searched printed "the frames tracked so far
    are in OUT/track.json", and no such file existed. Now the message says what was written."""
    import os
    import signal

    from torchtrack import pipeline
    real_initialize = pipeline.initialize

    def killed(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)            # the handler main installs raises KeyboardInterrupt
        return real_initialize(*args, **kwargs)

    monkeypatch.setattr(pipeline, "initialize", killed)
    out = tmp_path / "t"
    caplog.set_level("WARNING", logger="torchtrack")
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 130
    assert "interrupted: nothing was written" in caplog.text and "earlier run" not in caplog.text
    assert not (out / "track.json").exists() and not list(out.iterdir())        # the lock's file gone too
    caplog.clear()
    (out / "track.json").write_text("{}")                                      # an earlier run's
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 130
    assert "nothing was written" in caplog.text and f"{out / 'track.json'} is from an earlier run" in caplog.text
    assert (out / "track.json").read_text() == "{}"


def test_an_interrupted_track_says_how_many_frames_it_wrote_where(seq_dir, tmp_path, monkeypatch, caplog):
    _interrupt_at(monkeypatch, 3)
    out = tmp_path / "t"
    caplog.set_level("WARNING", logger="torchtrack")
    assert main(["track", str(seq_dir), "--out", str(out), "--init", "groundtruth", "--quiet"]) == 130
    assert (f"interrupted: the 2 frames tracked so far are in {out / 'track.json'} and {out / 'track.bvh'}"
            in caplog.text)
    assert read_track(out).num_frames == 2


def test_hypotheses_are_bounded_by_the_memory_available(seq_dir, tmp_path, monkeypatch, capsys):
    """issue 26 cause #13: --hypotheses 100000 took 12 GB unasked. The bound is the memory the
    batch's tensors would take (views x pyramid pixels per hypothesis) against what is available,
    and the message gives the largest value that fits."""
    import re

    from torchtrack.commands import cli, experiments
    monkeypatch.setattr(experiments, "available_memory", lambda: 2 ** 30)         # 1 GB
    argv = ["track", str(seq_dir), "--out", str(tmp_path / "o"), "--init", "groundtruth", "--frames", "0:1",
            "--quiet", "--hypotheses"]
    assert main(argv + ["100000"]) == 2
    err = capsys.readouterr().err
    most = int(re.search(r"at most --hypotheses (\d+)", err).group(1))
    per_hypothesis = cli.BYTES_PER_PYRAMID_PIXEL * 3 * 486 * 640 * (1 + 1 / 4)    # 3 views, levels 1 and 1/2
    assert most == int(cli.MEMORY_SHARE * 2 ** 30 // per_hypothesis) and "1.0 GB are available" in err
    assert main(argv + [str(most + 1)]) == 2 and f"at most --hypotheses {most}" in capsys.readouterr().err
    assert main(argv + ["4"]) == 0                                                  # within: tracked
    assert not (tmp_path / "o" / ".torchtrack.lock").exists()


def test_calib_check_reports_progress_per_frame(seq_dir, capsys):
    """issue 26 cause #14: calib check --frames N ran every frame without a word; --frames beyond
    the sequence is one line (tests/commands/test_fuzz.py), and each frame carved is reported."""
    from torchtrack.geometry.hull import check_calibration
    calls = []
    check_calibration(Sequence.open(seq_dir), frames=3, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert main(["calib", "check", str(seq_dir), "--frames", "7", "--quiet"]) == 2
    assert "has 6 frames; give 1 to 6" in capsys.readouterr().err


def test_masks_coarse_option_reaches_the_extractor(tmp_path, monkeypatch, capsys):
    from torchtrack.silhouettes import extract
    seen = {}

    def write_sequence(src, out, options, *args):
        seen["coarse"] = options.check().coarse
        return out
    monkeypatch.setattr(extract, "write_sequence", write_sequence)
    assert main(["masks", str(tmp_path), "--out", str(tmp_path / "seq"), "--coarse", "1", "--no-align", "--quiet"]) == 0
    assert seen["coarse"] == 1
    assert main(["masks", str(tmp_path), "--out", str(tmp_path / "seq2"), "--coarse", "3", "--quiet"]) == 2
    assert "--coarse 3" in capsys.readouterr().err and not (tmp_path / "seq2").exists()
