"""Files written whole or not at all (`companion.files`), and the writers that use it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.files import copy_atomically, replacing, write_text_atomically


def test_a_write_that_fails_leaves_the_file_as_it_was(tmp_path: Path) -> None:
    path = tmp_path / "card.json"
    path.write_text("the old card\n")
    os.chmod(path, 0o600)
    with pytest.raises(RuntimeError, match="midway"), replacing(path) as tmp:
        tmp.write_text("half of the new")
        raise RuntimeError("midway")
    assert path.read_text() == "the old card\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card.json"]  # no temporary left
    write_text_atomically(path, "the new card\n")
    assert path.read_text() == "the new card\n"
    assert path.stat().st_mode & 0o777 == 0o600  # its permissions kept
    copy_atomically(path, tmp_path / "copy.json")
    assert (tmp_path / "copy.json").read_text() == "the new card\n"


# A full disk, as the kernel says it to a process over its file size limit (EFBIG); the
# calibration file written through the package's own code in a child process with the limit.
_CHILD = """
import resource, signal, sys
import numpy as np
from companion.estimation.ahrs import CalibrationFileError, ImuCalibration, save_calibration
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (200, 200))
cal = ImuCalibration(
    gyro_bias_board_rad_s=np.full(3, 0.001), accel_offset_board_m_s2=np.full(3, 0.1),
    accel_scale_board=np.ones(3), mag_hard_iron_board_ut=np.full(3, 5.0),
    mag_soft_iron_board=np.eye(3),
)
try:
    save_calibration(cal, sys.argv[1])
except CalibrationFileError as exc:
    print(exc)
    sys.exit(3)
"""


@pytest.mark.skipif(sys.platform != "linux", reason="file size limits as Linux sets them")
def test_a_calibration_that_cannot_be_written_keeps_the_one_before(tmp_path: Path) -> None:
    path = tmp_path / "imu-calibration.json"
    path.write_text('{"the": "calibration before"}\n')
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 3, done.stderr
    assert "cannot write" in done.stdout
    # it was overwritten in place, and 200 bytes of invalid JSON were left
    assert path.read_text() == '{"the": "calibration before"}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imu-calibration.json"]


def test_a_run_summary_that_cannot_be_read_is_said_not_silently_left(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from companion.vision.training.card import write_card

    (tmp_path / "summary.json").write_text("{ cut short")
    with caplog.at_level("WARNING"):
        write_card({"operating_threshold": 0.5}, tmp_path / "model.json")
    assert "summary.json: not updated to match" in caplog.text and "cannot be read" in caplog.text
    assert (tmp_path / "summary.json").read_text() == "{ cut short"  # left as it was


def test_a_link_is_written_through_and_new_files_get_the_umasks_permissions(
    tmp_path: Path,
) -> None:
    # os.replace over a link swapped the link for a file, and the link's target kept the old
    real = tmp_path / "real.json"
    real.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_text_atomically(link, "new\n")
    assert link.is_symlink() and real.read_text() == "new\n"
    fresh = tmp_path / "fresh.json"
    write_text_atomically(fresh, "x\n")
    mask = os.umask(0o022)
    os.umask(mask)
    assert fresh.stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600


def test_writers_in_threads_do_not_share_a_temporary(tmp_path: Path) -> None:
    # the temporary was named by the process id alone: threads writing one file collided
    import threading

    path = tmp_path / "card.json"
    errors: list[BaseException] = []

    def writer(k: int) -> None:
        try:
            for i in range(50):
                write_text_atomically(path, f"{k} {i}\n")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert path.read_text().endswith(" 49\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card.json"]
