"""Batched evaluation over sequences (``torchtrack experiment``): discovery, runs, resume, table."""
import json

import pytest

from torchtrack import kernels
from torchtrack.checks import InputError
from torchtrack.commands import experiments
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.synth.synthesize import synthesize


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    synthesize(root / "a", frames=3, views=["vr03", "vr13"], noise=0.0, seed=2)
    synthesize(root / "b", frames=3, views=["vr03", "vr13"], noise=0.0, seed=3, layout="mobo")
    return root


def test_find_sequences_native_and_mobo(data_root):
    found = experiments.find_sequences(data_root)
    assert [p.relative_to(data_root).as_posix() for p in found] == ["a", "b/moboBgSub/synth01/slowWalk"]


def test_find_sequences_follows_links_once(data_root, tmp_path):
    """A data root of symbolic links to recordings elsewhere finds them; a link back up the
    tree neither loops nor finds a sequence twice."""
    (tmp_path / "subject1").symlink_to(data_root / "a", target_is_directory=True)
    (tmp_path / "up").symlink_to(tmp_path, target_is_directory=True)
    found = experiments.find_sequences(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in found] == ["subject1"]


def test_experiment_runs_every_sequence_resumes_and_tables(data_root, tmp_path, monkeypatch):
    tiny = lambda: [experiments.Run("v2", ("vr03", "vr13"), TrackerConfig(iterations=1)),
                    experiments.Run("v2-noamb", ("vr03", "vr13"), TrackerConfig(iterations=1, ambiguity=False))]
    monkeypatch.setitem(experiments.EXPERIMENTS, "tiny", tiny)
    text = experiments.run_experiment("tiny", data_root, tmp_path)
    rows = [line for line in text.splitlines() if line.startswith("| v2")]
    assert len(rows) == 2 and all(line.rstrip().endswith("| 2 |") for line in rows)   # two sequences each
    metrics = sorted(tmp_path.glob("runs/*/*/metrics.json"))
    assert len(metrics) == 4
    # a finished run is not redone: a marker in its metrics survives a second call
    first = metrics[0]
    data = json.loads(first.read_text())
    data["table_ankle_px_mean"] = 123.0
    first.write_text(json.dumps(data))
    text2 = experiments.run_experiment("tiny", data_root, tmp_path)
    assert text2 != text and (tmp_path / "tiny.md").read_text() == text2


def test_table_ankles_are_measured_in_the_papers_four_views_whatever_the_views_tracked(tmp_path):
    """A track of two views is measured in vr03, vr05, vr07 and vr13 (the paper's Table 1 averages
    over its four views for every row): the error of legs moved sideways, which the side view
    vr03 hardly sees and the frontal vr07 sees fully, is the mean over those four."""
    import torch

    from torchtrack.io.sequence import Sequence
    from torchtrack.metrics import ankle_errors
    seq = Sequence.open(synthesize(tmp_path / "s", frames=2, views=["vr03", "vr05", "vr07", "vr13", "vr16"],
                                   noise=0.0, seed=4))
    joints = seq.groundtruth.clone()
    joints[..., 1] += 0.05                                              # 5 cm to the walker's left
    got = experiments.measured_ankles(seq, joints, 0)
    assert got["table_ankle_views"] == ["vr03", "vr13", "vr05", "vr07"]
    per_view = ankle_errors(seq.cameras.to(dtype=torch.float64), joints.double(), seq.groundtruth.double())
    per_view = dict(zip(seq.views, per_view.mean((0, 2)).tolist()))
    assert got["table_ankle_px_mean"] == pytest.approx(sum(per_view[v] for v in experiments.MEASURED) / 4, abs=1e-3)
    assert per_view["vr07"] > 3 * per_view["vr03"]                       # the frontal view sees what the side hides


def test_unknown_experiment_and_missing_data_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="unknown experiment"):
        experiments.run_experiment("nope", tmp_path, tmp_path)
    with pytest.raises(InputError, match="no sequences"):
        experiments.run_experiment("table1", tmp_path, tmp_path / "o")


@pytest.fixture(scope="module")
def rig_root(tmp_path_factory):
    """Three sequences of one rig and one body (seed 0): different gaits and noise, one shorter."""
    root = tmp_path_factory.mktemp("rig")
    synthesize(root / "fast", frames=4, views=["vr03", "vr13"], noise=1.0, gait="fast")
    synthesize(root / "slow", frames=4, views=["vr03", "vr13"], noise=0.0)
    synthesize(root / "short", frames=3, views=["vr03", "vr13"], noise=0.5, gait="normal")
    return root


def _rows(out):
    import csv
    with open(out / "summary.csv") as f:
        return {r["sequence"]: r for r in csv.DictReader(f)}


def test_track_experiment_lockstep_equals_one_after_another(rig_root, tmp_path, caplog):
    import logging
    caplog.set_level(logging.INFO)
    experiments.run_experiment("track", rig_root, tmp_path / "lock")
    assert "tracking 3 sequence(s) in lockstep" in caplog.text          # one batch, not three
    experiments.run_experiment("track", rig_root, tmp_path / "alone", batch=1)
    lock, alone = _rows(tmp_path / "lock"), _rows(tmp_path / "alone")
    assert sorted(lock) == ["fast", "short", "slow"] and lock["short"]["frames"] == "3"
    # two views track the whole body with 6 hypotheses carried: a batched fit agrees with one alone to
    # float32 rounding (~3e-6 rad a fit), which the arms, weakly held by two views, grow within frames
    # (fused: MPJPE up to 1.0 mm apart on "slow"). The reference path's batched matmuls round by batch
    # size, and on "slow" a near-tie flips the left upper arm's rotation about its own axis (1.1 rad at
    # frame 2, which the silhouettes hardly see: MPJPE 7 mm apart, E_S 0.06 points, ankles 0.15 px), so
    # there MPJPE is not compared; a sequence mixed up with another is points and pixels off
    tolerances = [("es_percent", 0.1), ("ankle_px_mean", 0.25)]
    tolerances += [("mpjpe_mm", 1.5)] if kernels.backend() == "fused" else []
    for name in lock:
        for key, tol in tolerances:
            assert abs(float(lock[name][key]) - float(alone[name][key])) <= tol, (name, key, lock[name][key],
                                                                                   alone[name][key])
    assert lock["fast"]["es_percent"] != lock["slow"]["es_percent"]       # really different sequences
    assert (tmp_path / "lock" / "runs" / "short" / "track.bvh").is_file()
    # finished sequences are not redone: a marker in one's metrics survives a rerun
    done = tmp_path / "lock" / "runs" / "slow" / "metrics.json"
    data = json.loads(done.read_text())
    data["ankle_px_mean"] = 123.0
    done.write_text(json.dumps(data))
    experiments.run_experiment("track", rig_root, tmp_path / "lock")
    assert _rows(tmp_path / "lock")["slow"]["ankle_px_mean"] == "123.0"
    assert "| slow |" in (tmp_path / "lock" / "summary.md").read_text()


def test_track_experiment_tracks_the_body_asked_for_and_table1_the_papers(rig_root, tmp_path):
    experiments.run_experiment("track", rig_root, tmp_path / "bend", body_model="bending", batch=3)
    for name in ("fast", "short", "slow"):
        config = json.loads((tmp_path / "bend" / "runs" / name / "track.json").read_text())["config"]
        assert config["body_model"] == "bending"
    with pytest.raises(InputError, match="paper's experiment"):
        experiments.run_experiment("table1", rig_root, tmp_path / "t1", body_model="bending")


def test_track_experiment_on_ray_matches_processes(rig_root, tmp_path):
    ray = pytest.importorskip("ray")
    with pytest.raises(InputError, match="no Ray cluster"):                # nothing running yet
        experiments.run_experiment("track", rig_root, tmp_path / "auto", ray_address="auto")
    try:
        experiments.run_experiment("track", rig_root, tmp_path / "ray", ray_address="local", workers=2)
    finally:
        ray.shutdown()
    experiments.run_experiment("track", rig_root, tmp_path / "proc", workers=2)
    timeless = lambda rows: {k: {c: v for c, v in r.items() if c != "ms_per_frame"} for k, r in rows.items()}
    assert timeless(_rows(tmp_path / "ray")) == timeless(_rows(tmp_path / "proc"))


def test_lockstep_batches_give_every_worker_one():
    """Batches of at most ``batch`` per rig, nearly equal; split further until each worker has
    one, never below one sequence, never mixing rigs; every sequence exactly once, in order."""
    one_rig = [list(range(16))]
    assert [len(b) for b in experiments.lockstep_batches(one_rig, 16)] == [16]
    assert [len(b) for b in experiments.lockstep_batches(one_rig, 16, workers=2)] == [8, 8]
    assert [len(b) for b in experiments.lockstep_batches(one_rig, 16, workers=3)] == [6, 5, 5]
    assert [len(b) for b in experiments.lockstep_batches(one_rig, 6, workers=1)] == [6, 5, 5]
    two_rigs = [list("abcdefghij"), list("xy")]
    batches = experiments.lockstep_batches(two_rigs, 16, workers=4)
    assert [len(b) for b in batches] == [4, 3, 3, 2] and sum(batches, []) == two_rigs[0] + two_rigs[1]
    assert all(set(b) <= set(two_rigs[0]) or set(b) <= set(two_rigs[1]) for b in batches)
    assert [len(b) for b in experiments.lockstep_batches([list("ab")], 16, workers=8)] == [1, 1]
