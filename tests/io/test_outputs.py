"""The one way outputs are written (``torchtrack.io.outputs``): atomic replacement, refused
targets, file-system errors as one line saying what was kept, the output folder's lock."""
import errno
import os

import numpy as np
import pytest

from torchtrack.checks import InputError
from torchtrack.io.outputs import LOCK_NAME, claim_folder, file_storage, output_folder, write_bytes, write_image


def test_writes_replace_whole_files_and_make_their_folders(tmp_path):
    path = tmp_path / "a" / "b" / "f.txt"
    write_bytes(path, "one")
    write_bytes(path, b"two")
    assert path.read_text() == "two" and oct(path.stat().st_mode & 0o777) == "0o644"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.txt"]          # no temporary file left


@pytest.mark.parametrize("errno_, says", [(errno.ENOSPC, "No space left on device"),     # issue 26 cause #3
                                          (errno.EROFS, "Read-only file system"),
                                          (errno.EACCES, "Permission denied")])
def test_a_failed_write_says_what_was_kept(tmp_path, monkeypatch, errno_, says):
    kept, new = tmp_path / "kept.json", tmp_path / "new.json"
    kept.write_text("before")

    def replace(src, dst):
        raise OSError(errno_, os.strerror(errno_), str(dst))
    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(InputError, match=f"kept.json: cannot write it \\({says}\\); its previous version is kept"):
        write_bytes(kept, "after")
    with pytest.raises(InputError, match="new.json: .*nothing was written there"):
        write_bytes(new, "after")
    assert kept.read_text() == "before" and not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json"]


def test_targets_that_are_not_files_are_refused_and_left_alone(tmp_path):      # issue 26 causes #3, #10
    (tmp_path / "dir").mkdir()
    target = tmp_path / "target"
    target.write_text("keep")
    (tmp_path / "link").symlink_to(target)
    (tmp_path / "file").write_text("x")
    for path, says in ((tmp_path / "dir", "is a folder"), (tmp_path / "link", "symbolic link"),
                       ("/dev/null", "not a regular file"), (tmp_path / "file" / "below", "cannot create its folder"),
                       ("", "empty path")):
        with pytest.raises(InputError, match=says):
            write_bytes(path, "new")
    assert target.read_text() == "keep" and (tmp_path / "link").is_symlink()
    with pytest.raises(InputError, match="is a file"):
        output_folder(tmp_path / "file")
    with pytest.raises(InputError, match="--out ''"):
        output_folder("")


def test_opencv_writers_go_through_a_temporary_file(tmp_path, monkeypatch):
    """cv2.FileStorage chooses YAML or XML by the suffix: the temporary file keeps it; OpenCV's
    'Emitter is not available' (an unwritable path) is one InputError naming the file."""
    import cv2
    for name in ("c.yml", "c.xml"):
        with file_storage(tmp_path / name) as fs:
            fs.write("K", np.eye(3))
        text = (tmp_path / name).read_text()
        assert ("opencv_storage" in text) == name.endswith(".xml")
    write_image(tmp_path / "m.png", np.full((4, 5), 255, np.uint8))
    assert cv2.imread(str(tmp_path / "m.png"), 0).shape == (4, 5)

    def refuse(path, mode):
        raise cv2.error("OpenCV(5.1.0) persistence.cpp:2446: error: (-2:Unspecified error) Emitter is not available")
    monkeypatch.setattr(cv2, "FileStorage", refuse)
    with pytest.raises(InputError, match=r"d\.yml: OpenCV cannot write it \(.*Emitter is not available\)"):
        with file_storage(tmp_path / "d.yml"):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.xml", "c.yml", "m.png"]


def test_an_output_folder_is_held_by_one_run(tmp_path):                         # issue 26 cause #6
    with claim_folder(tmp_path / "out") as out:
        assert (out / LOCK_NAME).read_text().strip() == str(os.getpid())
        with pytest.raises(InputError, match=f"another torchtrack run \\(process {os.getpid()}\\)"):
            with claim_folder(tmp_path / "out"):
                pass
        with claim_folder(tmp_path / "other"):                                  # another folder is free
            pass
    assert not (out / LOCK_NAME).exists()                                       # released, its file removed
    with claim_folder(tmp_path / "out"):                                        # and free again
        pass
    with pytest.raises(RuntimeError):
        with claim_folder(tmp_path / "out"):
            raise RuntimeError("a crash")
    with claim_folder(tmp_path / "out"):                                        # released by the crash too
        pass


def test_a_second_process_is_refused_at_once(tmp_path):
    """The lock is the kernel's (flock): another process is refused while this one holds it."""
    import subprocess
    import sys
    code = ("import sys\nfrom torchtrack.commands.cli import main\n"
            f"sys.exit(main(['synth', '--out', {str(tmp_path / 'out')!r}, '--frames', '1', '--views', 'vr03']))")
    with claim_folder(tmp_path / "out"):
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                             env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert run.returncode == 2, run.stderr
    assert "another torchtrack run" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "intri.yml").exists()
