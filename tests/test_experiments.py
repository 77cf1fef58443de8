"""Batched evaluation over sequences (SPEC §4 `experiment`): discovery, runs, resume, table."""
import json

import pytest

from torchtrack import experiments
from torchtrack.checks import InputError
from torchtrack.data.synth import synthesize
from torchtrack.tracker import TrackerConfig


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    synthesize(root / "a", frames=3, views=["vr03", "vr13"], noise=0.0, seed=2)
    synthesize(root / "b", frames=3, views=["vr03", "vr13"], noise=0.0, seed=3, layout="mobo")
    return root


def test_find_sequences_native_and_mobo(data_root):
    found = experiments.find_sequences(data_root)
    assert [p.relative_to(data_root).as_posix() for p in found] == ["a", "b/moboBgSub/synth01/slowWalk"]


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
    data["ankle_px_mean"] = 123.0
    first.write_text(json.dumps(data))
    text2 = experiments.run_experiment("tiny", data_root, tmp_path)
    assert text2 != text and (tmp_path / "tiny.md").read_text() == text2


def test_unknown_experiment_and_missing_data_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="unknown experiment"):
        experiments.run_experiment("nope", tmp_path, tmp_path)
    with pytest.raises(InputError, match="no sequences"):
        experiments.run_experiment("table1", tmp_path, tmp_path / "o")
