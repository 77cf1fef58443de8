"""torchtrack bench: rows against the per-hypothesis loop, poses checked equal."""
import pytest

from torchtrack.checks import InputError
from torchtrack.commands.bench import Bench, format_tables, frame_rows
from torchtrack.io.sequence import Sequence
from torchtrack.synth.synthesize import synthesize


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    path = synthesize(tmp_path_factory.mktemp("b") / "walk", frames=3, views=["vr03", "vr05", "vr07", "vr13"])
    return Bench(Sequence.open(path), frames=3)


def test_batched_fit_equals_the_loop(bench):
    row = bench.fit_row(2, 2, 8)
    assert row["equal"] and row["max_pose_diff"] <= 1e-4 and row["hypotheses"] == 8
    assert row["ms_per_frame"] > 0 and row["loop_ms_per_hypothesis"] > 0
    # the speed-up is the loop's time for all K hypotheses over the batched fit's, as the table says
    loop_ms = row["loop_ms_per_hypothesis"] * row["hypotheses"]
    assert row["ratio"] == pytest.approx(loop_ms / row["ms_per_frame"], rel=0.02, abs=0.02)
    assert row["hypotheses_per_s"] == pytest.approx(1000 * row["hypotheses"] / row["ms_per_frame"], rel=0.02)


def test_lockstep_sequences_and_init_rows(bench):
    seq = bench.sequences_row(3)
    assert seq["equal"] and seq["sequences"] == 3
    init = bench.init_row(16)
    assert init["equal"] and init["max_es_diff"] == 0.0
    sel = bench.select_row(16)
    assert sel["es_gap_percent"] <= 0.5                                  # the coarse ranking's choice is as good
    text = format_tables(dict(torch="x", threads=1, machine="m", device="cpu", frames=3, sequence="walk",
                              fit=[bench.fit_row(4, 2, 1)], sequences=[seq], init=[init], select=[sel]))
    assert "| 4 | 2 | 1 |" in text and "| 3 |" in text


def test_frame_row_times_the_tracking_default(bench, monkeypatch):
    import torchtrack.pipeline as pipeline
    calls = []
    real = pipeline.track_frame
    monkeypatch.setattr(pipeline, "track_frame", lambda tr, *a: calls.append(tr.dofset.name) or real(tr, *a))
    row = bench.frame_row("auto")
    assert calls == ["body"] * 3                                         # every frame, the 4-view default set
    assert row["dof"] == "body" and row["end_hypotheses"] == pipeline.PipelineConfig().end_hypotheses
    assert row["frames"] == 2 and row["ms_per_frame"] > 0
    row["x_gait"], row["x_gait_range"] = 1.5, (1.4, 1.6)
    assert "| body | " in format_tables(dict(torch="x", threads=1, machine="m", device="cpu", frames=3, sequence="w",
                                             fit=[], sequences=[], init=[], select=[], frame=[row]))


def test_frame_row_tracks_the_articulated_body(bench):
    """The articulated body's row runs its own DOFs (the clavicles among them) through the frame."""
    row = bench.frame_row("auto", "articulated")
    assert row["model"] == "articulated" and row["dof"] == "body" and row["ms_per_frame"] > 0


def test_frame_rows_alternate_and_take_medians(bench, monkeypatch):
    """Rounds alternate gait, the default set and the default set of the bending and the
    articulated body; ms are medians over rounds, ratios are taken within a round and their
    median reported with their range."""
    times = iter([4.0, 6.0, 7.0, 8.0, 5.0, 8.0, 9.0, 5.0, 6.0, 7.0, 8.0, 9.0])   # gait, body, bending, articulated, ...
    calls = []
    monkeypatch.setattr(bench, "frame_row", lambda dof, model: calls.append((dof, model)) or dict(
        dof=dof, model=model, end_hypotheses=1, ms_per_frame=next(times)))
    gait, body, bending, articulated = frame_rows(bench, rounds=3)
    assert calls == [("gait", "paper"), ("auto", "paper"), ("auto", "bending"), ("auto", "articulated")] * 3
    assert gait["ms_per_frame"] == 5.0 and body["ms_per_frame"] == 7.0 and gait["x_gait"] == 1.0
    assert body["x_gait"] == 1.5 and body["x_gait_range"] == (1.17, 1.6)     # 6/4, 8/5, 7/6
    assert bending["ms_per_frame"] == 8.0 and bending["x_gait_range"] == (1.33, 1.8)   # 8/6, 9/5, 7/4
    assert articulated["ms_per_frame"] == 8.0 and articulated["x_gait_range"] == (1.0, 2.0)   # 8/4, 5/5, 9/6


def test_bench_needs_ground_truth_and_the_four_views(tmp_path):
    path = synthesize(tmp_path / "two", frames=2, views=["vr03", "vr13"])
    with pytest.raises(InputError, match="needs views"):
        Bench(Sequence.open(path), frames=2)
