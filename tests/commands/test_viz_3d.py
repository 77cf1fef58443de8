"""A track in 3D (torchtrack.commands.viz_3d): the Rerun recording of ``torchtrack view --rerun``, read back
with Rerun's own reader; and ``view`` on views of different image sizes."""
from __future__ import annotations

import json
import shutil
import sys
from collections import defaultdict

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.model import PART_NAMES
from torchtrack.commands import viz, viz_3d
from torchtrack.commands.cli import main
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.pipeline import track_sequence
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr13"]
PAD = (2, 8)            # rows, columns added at the bottom and right of vr13: 640x486 -> 648x488


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """A 4-frame, 2-view synthetic sequence tracked from ground truth (track.json in ``out``), and a
    copy of the sequence (same name) whose vr13 images are 648x488 instead of 640x486: masks padded
    at the right and bottom, the calibration otherwise the same, so the track fits both."""
    root = tmp_path_factory.mktemp("viz3d")
    seq = Sequence.open(synthesize(root / "a" / "seq", frames=4, views=VIEWS))
    out = root / "out"
    out.mkdir()
    track_sequence(seq, VIEWS, TrackerConfig(), init="groundtruth", frames=range(4), out_dir=out)
    mixed = root / "b" / "seq"
    shutil.copytree(seq.path / "masks" / "vr03", mixed / "masks" / "vr03")
    (mixed / "masks" / "vr13").mkdir(parents=True)
    for f in seq.frames["vr13"]:
        mask = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(mixed / "masks" / "vr13" / f.name), np.pad(mask, ((0, PAD[0]), (0, PAD[1]))))
    cams = seq.cameras.to(dtype=torch.float64)
    cams.sizes[cams.names.index("vr13")] += torch.tensor(PAD)
    write_easymocap(cams, mixed / "intri.yml", mixed / "extri.yml")
    shutil.copy(seq.path / "groundtruth.json", mixed)
    return Sequence.open(mixed), out


def read_back(path) -> dict:
    """Every entity of the first recording in an .rrd file, with Rerun's reader:
    entity path -> column name -> values (static and per-frame rows kept apart: ``static`` or ``frame``)."""
    from rerun.chunk import RrdReader
    entities = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream():
        key = "static" if chunk.is_static else "frame"
        for name, values in chunk.to_record_batch().to_pydict().items():
            entities[chunk.entity_path][f"{key}/{name}"].extend(values)
    return entities


def test_recording_reads_back(tracked, tmp_path):
    pytest.importorskip("rerun")
    seq, out = tracked
    path = tmp_path / "track.rrd"
    assert main(["view", str(seq.path), str(out), "--no-video", "--rerun", str(path), "--quiet"]) == 0
    saved = json.loads((out / "track.json").read_text())
    track = read_track(out)
    rec = read_back(path)
    frames = sorted({f for e in rec.values() for f in e.get("frame/frame", [])})
    assert frames == list(range(track.first_frame, track.first_frame + track.num_frames))
    # one pinhole per view, each at its own image size (width, height)
    pinholes = {e.split("/")[-2]: c for e, c in rec.items() if "static/Pinhole:resolution" in c}
    assert sorted(pinholes) == sorted(VIEWS)
    for view in VIEWS:
        h, w = (int(s) for s in seq.cameras.sizes[seq.views.index(view)])
        assert np.allclose(pinholes[view]["static/Pinhole:resolution"], [[w, h]])
        assert (h, w) == ((486, 640) if view == "vr03" else (488, 648))
        assert len(rec[f"/world/cameras/{view}/image/silhouette"]["frame/EncodedImage:blob"]) == len(frames)
    # the body's parts: their shapes (the head an ellipsoid) and one pose per frame
    for name in PART_NAMES:
        part = rec[f"/world/body/{name}"]
        shape = "static/Ellipsoids3D:half_sizes" if name == "head" else "static/Mesh3D:vertex_positions"
        assert part[shape], name
        assert len(part["frame/Transform3D:translation"]) == len(frames)
    # the joints logged at a frame are track.json's
    body = rec["/world/body/joints"]
    for f, positions in zip(body["frame/frame"], body["frame/Points3D:positions"]):
        assert np.allclose(positions, saved["joints3d"][f - saved["first_frame"]], atol=1e-5)
    assert len(rec["/world/groundtruth/joints"]["frame/frame"]) == len(frames)
    # E_S per tracking view (%), the ankle error and the lost frames as series
    for v, view in enumerate(saved["views"]):
        es = rec[f"/plots/E_S/{view}"]
        assert np.allclose(np.concatenate(es["frame/Scalars:scalars"]), [row[v] for row in saved["es"]], atol=1e-3)
    assert len(rec["/plots/ankle_px"]["frame/frame"]) == len(frames)
    assert np.concatenate(rec["/plots/lost"]["frame/Scalars:scalars"]).tolist() == [0.0] * len(frames)


def test_spawn_opens_the_viewer_on_the_file(tracked, tmp_path, monkeypatch):
    pytest.importorskip("rerun")
    seq, out = tracked
    started = []
    monkeypatch.setattr(viz_3d, "viewer_command", lambda: ["rerun"])
    monkeypatch.setattr(viz_3d.subprocess, "Popen", lambda cmd, **kw: started.append(cmd))
    path = tmp_path / "t.rrd"
    assert main(["view", str(seq.path), str(out), "--no-video", "--rerun", str(path), "--spawn", "--quiet"]) == 0
    assert started == [["rerun", str(path)]] and path.is_file()
    assert main(["view", str(seq.path), str(out), "--no-video", "--spawn", "--quiet"]) == 2


def test_without_rerun_one_line_says_what_to_install(tracked, tmp_path, monkeypatch, capsys):
    seq, out = tracked
    monkeypatch.setitem(sys.modules, "rerun", None)          # import rerun raises ImportError
    assert main(["view", str(seq.path), str(out), "--rerun", str(tmp_path / "t.rrd"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'torchtrack[rerun]'" in err[0]
    assert not (tmp_path / "t.rrd").exists()


def test_frustum_mesh_is_closed_and_faces_out():
    h, a, b, m = 0.4, 0.06, 0.05, 0.7
    verts, normals, tris = viz_3d.frustum_mesh(h, a, b, m, segments=12)
    assert verts.shape == (50, 3) and normals.shape == (50, 3) and tris.shape == (48, 3)
    assert np.allclose(np.linalg.norm(normals, axis=-1), 1)
    p = verts[tris]                                                       # (T, 3, 3)
    face = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    outward = p.mean(1) - np.stack([np.zeros(len(p)), np.zeros(len(p)), np.clip(p.mean(1)[:, 2], 1e-3, h - 1e-3)], -1)
    assert (np.einsum("ij,ij->i", face, outward) > 0).all()             # counter-clockwise seen from outside
    assert (np.einsum("ij,ikj->ik", face, normals[tris]) > 0).all()     # vertex normals agree with the faces
    assert np.allclose(verts[:, 2].min(), 0) and np.allclose(verts[:, 2].max(), h)
    ring1 = verts[12:24]
    assert np.allclose(np.abs(ring1[:, 0]).max(), m * a) and np.allclose(np.abs(ring1[:, 1]).max(), m * b, rtol=0.02)


def test_video_tiles_keep_each_views_size(tracked, tmp_path):
    """Views of different sizes are drawn at their own size (one scale for all) on black tiles of the
    largest, not stretched to it."""
    seq, out = tracked
    track = read_track(out)
    tc = viz.TrackContours.of(seq, track, VIEWS)
    row = viz._frame_images(seq, track, tc, [0], (0.5, 0.5))[0]
    assert [img.shape[:2] for img in row] == [(243, 320), (244, 324)]
    tile = viz._tile(row[0], 324, 244)
    assert tile.shape == (244, 324, 3) and (tile[243:] == 0).all() and (tile[:, 320:] == 0).all()
    assert (tile[:243, :320] == row[0]).all()
    path = viz.write_video(seq, track, tmp_path / "track.mp4")
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape[:2] == (482, 1280)          # 2 tiles of the largest view, scaled to 1280 wide


def test_lost_frames_and_masks_of_other_formats(tracked, tmp_path):
    """track.json's lost frames are 1 in plots/lost; masks that are not PNG or JPEG files (here .pbm)
    are logged as PNG of what ``Sequence.mask`` reads."""
    pytest.importorskip("rerun")
    seq, out = tracked
    pbm = tmp_path / "seq"
    for view in VIEWS:
        (pbm / "masks" / view).mkdir(parents=True)
        for f in seq.frames[view]:
            cv2.imwrite(str(pbm / "masks" / view / f"{f.stem}.pbm"), cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
    for name in ("intri.yml", "extri.yml"):
        shutil.copy(seq.path / name, pbm)
    pbm_seq = Sequence.open(pbm)
    track = read_track(out)
    track.lost = [track.first_frame + 1]
    rec = read_back(viz_3d.write_recording(pbm_seq, track, tmp_path / "t.rrd", threads=2))
    assert np.concatenate(rec["/plots/lost"]["frame/Scalars:scalars"]).tolist() == [0, 1, 0, 0]
    assert "/plots/ankle_px" not in rec                                   # no groundtruth.json
    images = rec["/world/cameras/vr13/image/silhouette"]
    assert images["frame/EncodedImage:media_type"] == [["image/png"]] * 4           # one image per frame
    decoded = cv2.imdecode(np.asarray(images["frame/EncodedImage:blob"][2][0], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (488, 648) and (decoded == pbm_seq.mask(2, "vr13") * 255).all()


def test_a_sequence_from_masks_shows_its_video_frames(tmp_path):
    """``torchtrack masks`` records its videos (recording.json): the recording logs each view's
    frames under its silhouette, one JPEG per tracked frame."""
    pytest.importorskip("rerun")
    from torchtrack.synth.recording import write_recording
    true_dir = synthesize(tmp_path / "true", frames=3, views=["vr03", "vr05", "vr13"], noise=0, seed=2)
    rec_dir = write_recording(true_dir, tmp_path / "rec", seed=2)
    assert main(["masks", str(rec_dir), "--out", str(tmp_path / "seq"), "--quiet"]) == 0
    shutil.copy(true_dir / "groundtruth.json", tmp_path / "seq")
    seq = Sequence.open(tmp_path / "seq")
    assert json.loads((seq.path / "recording.json").read_text())["videos"]["vr05"].endswith("vr05.avi")
    out = tmp_path / "out"
    out.mkdir()
    track_sequence(seq, seq.views, TrackerConfig(), init="groundtruth", frames=range(3), out_dir=out)
    path = tmp_path / "track.rrd"
    assert main(["view", str(seq.path), str(out), "--no-video", "--rerun", str(path), "--quiet"]) == 0
    rec = read_back(path)
    for view in seq.views:
        blobs = rec[f"/world/cameras/{view}/image/video"]["frame/EncodedImage:blob"]
        assert len(blobs) == 3
        first = cv2.imdecode(np.asarray(blobs[0], np.uint8).ravel(), cv2.IMREAD_COLOR)
        assert first.shape[:2] == tuple(int(s) for s in seq.cameras.sizes[seq.views.index(view)])


def test_a_reference_trc_is_shown_beside_the_track(tracked, tmp_path, capsys):
    """``--reference FILE.trc``: another tool's keypoints, read as ``evaluate`` reads them, logged
    per frame under world/reference (here the ground truth written as TRC: the same joints)."""
    pytest.importorskip("rerun")
    from torchtrack.body.model import JOINT_NAMES
    from torchtrack.io.trc import write_trc
    seq, out = tracked
    trc = write_trc(tmp_path / "ref.trc", seq.groundtruth, JOINT_NAMES, seq.fps)
    path = tmp_path / "track.rrd"
    assert main(["view", str(seq.path), str(out), "--no-video", "--rerun", str(path), "--reference", str(trc),
                 "--quiet"]) == 0
    logged = read_back(path)["/world/reference/joints"]["frame/Points3D:positions"]
    track = read_track(out)
    assert len(logged) == track.num_frames
    truth = seq.groundtruth[track.first_frame].double().numpy()
    assert np.allclose(np.asarray(logged[0], float), truth[np.isfinite(truth).all(-1)], atol=1e-5)
    assert main(["view", str(seq.path), str(out), "--reference", str(trc)]) == 2          # needs --rerun
    assert "--rerun" in capsys.readouterr().err
