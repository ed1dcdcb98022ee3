"""Configuration: defaults documented, errors that name file, key and reason."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
from pydantic import BaseModel

from companion.config import (
    Config,
    ConfigError,
    config_as_dict,
    load_config,
    parse_override,
)
from companion.estimation.frames import CAM_DOWN_TO_BODY
from companion.vision.camera import CameraModel
from tests.conftest import REPO

CONFIG_DIR = REPO / "config"


def _problems(exc: pytest.ExceptionInfo[ConfigError]) -> list[tuple[str, str]]:
    return [(p.source, p.key) for p in exc.value.problems]


def test_default_toml_documents_exactly_the_built_in_defaults() -> None:
    from_file = load_config(CONFIG_DIR / "default.toml")
    assert from_file.model_dump() == Config().model_dump()
    # Every section of the model appears in the file.
    with (CONFIG_DIR / "default.toml").open("rb") as fh:
        raw = tomllib.load(fh)
    assert set(raw) == set(Config.model_fields)


def _setting_keys(model: type[BaseModel], prefix: str = "") -> set[str]:
    keys: set[str] = set()
    for name, field in model.model_fields.items():
        sections = [
            kind
            for kind in (get_args(field.annotation) or (field.annotation,))
            if isinstance(kind, type) and issubclass(kind, BaseModel)
        ]
        if sections:
            keys |= _setting_keys(sections[0], f"{prefix}{name}.")
        else:
            keys.add(prefix + name)
    return keys


def test_default_toml_names_every_setting() -> None:
    # The file is where a user finds the settings: each one is there, set to its default or,
    # where it has none, as a commented example; and it names no setting that does not exist.
    section, named = "", set()
    for line in (CONFIG_DIR / "default.toml").read_text().splitlines():
        table = re.match(r"#?\s*\[([\w.]+)\]\s*(#.*)?$", line.strip())
        key = re.match(r"#?\s*(\w+)\s*=", line.strip())
        if table:
            section = table.group(1)
        elif key:
            named.add(f"{section}.{key.group(1)}")
    assert named == _setting_keys(Config)


def test_every_shipped_profile_loads() -> None:
    for path in sorted(CONFIG_DIR.glob("*.toml")):
        load_config(path)


def test_paper_prototype_describes_the_papers_rig() -> None:
    cfg = load_config(CONFIG_DIR / "paper-prototype.toml")
    assert cfg.pad.diameter_m == 0.362
    assert cfg.pad.aruco is not None
    assert cfg.pad.aruco.side_m == 0.18
    assert cfg.pad.aruco.dictionary == "DICT_6X6_250"
    assert cfg.attitude.source == "mpu9250"
    # the authors' Rbc (body -> camera, -90 degrees about the vertical) is the reference
    # mounting (test_frames: test_the_papers_matrices_are_ours_inverted); it was read as
    # camera -> body, yaw -90, a quarter turn off
    assert cfg.camera.mounting.camera_mounting().cam_to_body.approx_equal(CAM_DOWN_TO_BODY)
    cam = cfg.camera.camera_model()
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (597.0, 596.6, 306.0, 222.0)


def test_paper_prototype_calibration_matches_the_authors_files(shared_data: Path) -> None:
    cam = load_config(CONFIG_DIR / "paper-prototype.toml").camera.camera_model()
    folder = shared_data / "helipad-yolo" / "camera"
    matrix = np.load(folder / "cam_mat.npy")
    dist = np.load(folder / "dist.npy").ravel()
    np.testing.assert_allclose(cam.matrix, matrix, atol=0.05)
    np.testing.assert_allclose(cam.dist, dist[:5], atol=5e-4)


def test_unknown_keys_name_the_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[pad]\ndiameter_m = 0.5\ncolour = 'red'\n[cammera]\nfx = 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert _problems(info) == [(str(path), "pad.colour"), (str(path), "cammera")]
    assert "unknown setting" in str(info.value)


def test_bad_values_give_the_reason(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        "[pad]\ndiameter_m = -1\n[localization]\nmethod = 'magic'\n[telemetry]\nport = 'x'\n"
    )
    with pytest.raises(ConfigError) as info:
        load_config(path)
    text = str(info.value)
    assert f"{path}: pad.diameter_m: Input should be greater than 0" in text
    assert "localization.method" in text and "'tangent'" in text
    assert "telemetry.port" in text


def test_toml_syntax_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("[pad\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.toml")


def test_a_file_that_is_not_utf8_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe[pad]\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(path)


@pytest.mark.parametrize(
    "text",
    [
        "camera.mounting.offset_m=[nan, 0, 0]",
        "camera.mounting.offset_m=[1e309, 0, 0]",
        "localization.max_range_m=inf",
        "pad.aruco.pad_offset_in_tag_m=[0, -nan, 0]",
    ],
)
def test_nan_and_infinity_are_no_setting(text: str) -> None:
    # NaN passes every range check (it compares false) and would come out as NaN metres
    with pytest.raises(ConfigError, match=text.split("=")[0].replace(".", r"\.")):
        load_config(None, [text])


def test_overrides_apply_and_are_blamed_on_set() -> None:
    cfg = load_config(
        None,
        ["pad.diameter_m=0.5", "localization.method=paper", "camera.mounting.offset_m=[0, 0, 0.1]"],
    )
    assert cfg.pad.diameter_m == 0.5
    assert cfg.localization.method == "paper"
    assert cfg.camera.mounting.offset_m == (0.0, 0.0, 0.1)
    with pytest.raises(ConfigError) as info:
        load_config(CONFIG_DIR / "default.toml", ["pad.diameter_m=0", "pad.size.x=1"])
    assert _problems(info) == [("--set", "pad.diameter_m"), ("--set", "pad.size")]


@pytest.mark.parametrize("text", ["pad.diameter_m", "=1", "pad..x=1"])
def test_malformed_overrides(text: str) -> None:
    with pytest.raises(ConfigError, match="--set"):
        parse_override(text)


def test_override_through_a_value_is_an_error() -> None:
    with pytest.raises(ConfigError, match="is a value, not a table"):
        load_config(CONFIG_DIR / "default.toml", ["pad.diameter_m.x=1"])
    # Without a file the key is simply not a number.
    with pytest.raises(ConfigError, match=r"--set: pad\.diameter_m"):
        load_config(None, ["pad.diameter_m.x=1"])


def test_calibration_file_relative_to_the_config(tmp_path: Path, paper_camera: CameraModel) -> None:
    (tmp_path / "cams").mkdir()
    other = CameraModel(fx=800, fy=800, cx=640, cy=360, width=1280, height=720)
    other.to_opencv_yaml(tmp_path / "cams" / "wide.yaml")
    path = tmp_path / "c.toml"
    path.write_text("[camera]\ncalibration_file = 'cams/wide.yaml'\n")
    assert load_config(path).camera.camera_model() == other
    path.write_text("[camera]\ncalibration_file = 'cams/none.yaml'\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert _problems(info) == [(str(path), "camera.calibration_file")]
    assert "none.yaml: no such calibration file" in str(info.value)
    (tmp_path / "cams" / "bad.yaml").write_text("%YAML:1.0\ngarbage: [\n")
    path.write_text("[camera]\ncalibration_file = 'cams/bad.yaml'\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert _problems(info) == [(str(path), "camera.calibration_file")]
    assert "not a readable OpenCV YAML/XML file" in str(info.value)


def test_a_calibration_file_is_the_effective_camera(tmp_path: Path) -> None:
    # `config check` prints the camera that runs: the file's intrinsics and image size, not
    # the defaults (or the fx, ... beside it) that it replaces.
    wide = CameraModel(
        fx=800, fy=801, cx=640, cy=360, width=1280, height=720, dist=(0.1, 0, 0, 0, 0)
    )
    wide.to_opencv_yaml(tmp_path / "wide.yaml")
    path = tmp_path / "c.toml"
    path.write_text("[camera]\nfx = 5.0\nwidth = 640\ncalibration_file = 'wide.yaml'\n")
    camera = load_config(path).camera
    assert camera.camera_model() == wide
    shown = config_as_dict(load_config(path))["camera"]
    assert (shown["width"], shown["height"]) == (1280, 720)
    assert (shown["fx"], shown["fy"], shown["cx"], shown["cy"]) == (800, 801, 640, 360)
    assert shown["dist"] == [0.1, 0, 0, 0, 0]
    # A folder of .npy files has no image size: the one set beside it stays.
    folder = tmp_path / "npy"
    folder.mkdir()
    np.save(folder / "cam_mat.npy", wide.matrix)
    np.save(folder / "dist.npy", wide.dist_coeffs)
    sized = [f"camera.calibration_file='{folder}'", "camera.width=1280", "camera.height=720"]
    camera = load_config(None, sized).camera
    assert (camera.width, camera.height, camera.fx, camera.dist) == (1280, 720, 800, wide.dist)
    # and one that cannot be its size is refused (its principal point far off the middle)
    with pytest.raises(ConfigError, match="another image size"):
        load_config(None, [f"camera.calibration_file='{folder}'", "camera.width=2560"])


@pytest.mark.parametrize(
    ("setting", "says"),
    [
        ("autopilot.target_system=3", "pymavlink backend only"),
        ("autopilot.signing_key_file='link.key'", "pymavlink backend only"),
        # MAVSDK notices link loss by its own timeout: 10 s was taken and never kept
        ("autopilot.heartbeat_timeout_s=10", "MAVSDK's own link timeout"),
    ],
)
def test_settings_the_mavsdk_backend_cannot_keep_are_bad_configuration(
    setting: str, says: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "link.key").write_text("a passphrase\n")
    with pytest.raises(ConfigError, match=says) as info:
        load_config(None, ["autopilot.backend=mavsdk", setting])
    assert _problems(info) == [("--set", setting.partition("=")[0])]
    load_config(None, [setting])  # the pymavlink backend keeps it
    # written out at MAVSDK's own value (as a copy of default.toml has it), it is kept
    load_config(None, ["autopilot.backend=mavsdk", "autopilot.heartbeat_timeout_s=3.0"])


def _rig_in_a_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: str) -> Path:
    """cfg/rig.toml holding `text`, with the working directory the folder above cfg/."""
    (tmp_path / "cfg").mkdir()
    rig = tmp_path / "cfg" / "rig.toml"
    rig.write_text(text)
    monkeypatch.chdir(tmp_path)
    return rig


def test_a_relative_path_given_with_set_is_read_from_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # What a shell user means: `--config cfg/rig.toml --set ...calibration_file=imu.json`
    # names ./imu.json, where `companion imu calibrate --out imu.json` wrote it.
    rig = _rig_in_a_folder(
        tmp_path, monkeypatch, "[attitude.mpu9250]\ncalibration_file = 'in-cfg.json'\n"
    )
    from_file = load_config(rig)
    assert from_file.attitude.mpu9250.calibration_file == tmp_path / "cfg" / "in-cfg.json"
    typed = load_config(rig, ['attitude.mpu9250.calibration_file="imu.json"'])
    assert typed.attitude.mpu9250.calibration_file == tmp_path / "imu.json"
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "link.key").write_bytes(bytes(range(32)))
    key = load_config(None, ["autopilot.signing_key_file=keys/link.key"])
    assert key.autopilot.signing_key_file == tmp_path / "keys" / "link.key"


def test_config_check_finds_a_signing_key_that_cannot_be_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # passed `config check`, then failed as "cannot open" the link; a command that never
    # reads it (replay, demo) still runs without it
    from companion.cli import main

    (tmp_path / "empty.key").write_bytes(b"")
    (tmp_path / "typo.key").write_text("ab" * 31 + "a\n")  # a hex key a digit short
    for name, says in (
        ("nokey", "no such file"),
        (".", "not a file"),
        ("empty.key", "an empty file, not a signing key"),
        ("typo.key", "looks like a hex key but is not one (63 characters"),
    ):
        setting = f"autopilot.signing_key_file='{tmp_path / name}'"
        assert main(["config", "check", "--set", setting]) == 2
        err = capsys.readouterr().err
        assert f"autopilot.signing_key_file: {(tmp_path / name)}" in err and says in err
        assert load_config(None, [setting]).autopilot.signing_key_file is not None
    (tmp_path / "link.key").write_text("a passphrase\n")
    assert (
        main(["config", "check", "--set", f"autopilot.signing_key_file='{tmp_path / 'link.key'}'"])
        == 0
    )
    # the IMU's calibration file, which `imu calibrate` writes: a note, not a fault
    imu = f"attitude.mpu9250.calibration_file='{tmp_path / 'imu.json'}'"
    assert main(["config", "check", "--set", imu]) == 0
    assert "does not exist yet (`companion imu calibrate` writes it" in capsys.readouterr().err


def test_default_mounting_is_the_reference() -> None:
    mounting = Config().camera.mounting.camera_mounting()
    assert mounting.cam_to_body.approx_equal(CAM_DOWN_TO_BODY)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("pad.diameter_m=true", "pad.diameter_m"),  # pydantic's lax mode: a 1 m pad
        ("camera.width=true", "camera.width"),  # a 1 px wide image
        ("telemetry.qos=true", "telemetry.qos"),  # Literal[0, 1, 2]: true == 1
        ("camera.mounting.offset_m=[true, 0, 0]", "camera.mounting.offset_m"),
        ("localization.paper_corner_distance_m=false", "localization.paper_corner_distance_m"),
    ],
)
def test_true_or_false_is_no_number(text: str, key: str) -> None:
    with pytest.raises(ConfigError, match="not true/false") as info:
        load_config(None, [text])
    assert _problems(info) == [("--set", key)]


def test_true_or_false_is_still_a_switch(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[detector]\nrefine_boxes = false\n[telemetry]\nenabled = false\n")
    cfg = load_config(path)
    assert cfg.detector.refine_boxes is False and cfg.telemetry.enabled is False


@pytest.mark.parametrize(
    "key",
    [
        "detector.model_path",
        "attitude.mpu9250.calibration_file",
        "autopilot.signing_key_file",
        "camera.calibration_file",
    ],
)
def test_an_empty_path_is_no_file(tmp_path: Path, key: str) -> None:
    # "" would be the path ".": the configuration's folder, found wrong only when opened
    section, _, name = key.rpartition(".")
    path = tmp_path / "c.toml"
    path.write_text(f'[{section}]\n{name} = ""\n')
    with pytest.raises(ConfigError, match="not empty") as info:
        load_config(path)
    assert _problems(info) == [(str(path), key)]
    with pytest.raises(ConfigError, match="not empty"):
        load_config(None, [f'{key}=""'])


def test_a_byte_order_mark_is_read_past(tmp_path: Path) -> None:
    # Windows Notepad's: "not valid TOML: Invalid statement (at line 1, column 1)"
    path = tmp_path / "c.toml"
    path.write_bytes(b"\xef\xbb\xbf[pad]\ndiameter_m = 0.5\n")
    assert load_config(path).pad.diameter_m == 0.5


def test_a_principal_point_outside_the_image_is_bad_configuration() -> None:
    # cx = 10000 was taken; localize then failed as "the pad would be 207 m away"
    with pytest.raises(ConfigError, match=r"principal point \(10000, -5000\) lies outside"):
        load_config(None, ["camera.cx=10000", "camera.cy=-5000"])
    # the image spans -0.5 to width - 0.5: 640 was taken, -0.3 refused
    for inside in ("camera.cx=-0.3", "camera.cx=639.5", "camera.cy=479.5"):
        load_config(None, [inside])
    for outside, key in (("camera.cx=640", "camera.cx"), ("camera.cy=-0.6", "camera.cy")):
        with pytest.raises(ConfigError, match="lies outside") as info:
            load_config(None, [outside])
        assert _problems(info) == [("--set", key)]
    # a calibration at a larger size, set by hand, keeps a principal point inside it
    assert load_config(None, ["camera.width=1280", "camera.height=960"]).camera.cx == 306


@pytest.mark.parametrize(
    ("dist", "taken"),
    [
        ("[0.1, 0.02, 0.001, 0.002]", (0.1, 0.02, 0.001, 0.002, 0.0)),  # k1, k2, p1, p2
        ("[0.1, 0.02, 0.001, 0.002, 0.3, 0, 0, 0]", (0.1, 0.02, 0.001, 0.002, 0.3)),
    ],
)
def test_four_distortion_coefficients_or_more_are_taken_as_a_files(
    dist: str, taken: tuple[float, ...]
) -> None:
    # four were "camera.dist.4: Field required", eight "at most 5 items"
    assert load_config(None, [f"camera.dist={dist}"]).camera.dist == taken


@pytest.mark.parametrize(
    ("dist", "says"),
    [
        ("[0.1]", "distortion is 4, 5, 8, 12 or 14 coefficients"),
        ("[0.1, 0, 0, 0, 0, 0]", "distortion is 4, 5, 8, 12 or 14 coefficients"),
        ("[0.1, 0, 0, 0, 0, nan, 0, 0]", "must be finite"),
        ("[0.1, 0, 0, 0, 0, 0.2, 0, 0]", "the rational/prism terms are not zero"),
    ],
)
def test_distortion_this_camera_cannot_hold_is_said_plainly(dist: str, says: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(says)) as info:
        load_config(None, [f"camera.dist={dist}"])
    assert _problems(info) == [("--set", "camera.dist")]


def test_an_aruco_dictionary_opencv_lacks_is_bad_configuration() -> None:
    with pytest.raises(ConfigError, match="'DICT_FOO' is not one of OpenCV's ArUco dict") as info:
        load_config(None, ["pad.aruco.dictionary='DICT_FOO'"])
    assert _problems(info) == [("--set", "pad.aruco.dictionary")]
    assert load_config(None, ["pad.aruco.dictionary='DICT_4X4_50'"]).pad.aruco is not None


def test_an_image_given_as_the_calibration_file_is_said_plainly(tmp_path: Path) -> None:
    import cv2

    image = tmp_path / "frame.jpg"
    cv2.imwrite(str(image), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ConfigError, match="not a readable OpenCV YAML/XML file") as info:
        load_config(None, [f"camera.calibration_file='{image}'"])
    assert "exception set" not in str(info.value)


def test_a_check_across_keys_blames_where_the_bad_value_came_from(tmp_path: Path) -> None:
    # the section's checks named the section, and any --set in it took the blame for the
    # file's value (or the file for an override's)
    file_cx = tmp_path / "cx.toml"
    file_cx.write_text("[camera]\ncx = 700.0\n")
    with pytest.raises(ConfigError, match="principal point") as info:
        load_config(file_cx, ["camera.mounting.yaw_deg=1"])
    assert _problems(info) == [(str(file_cx), "camera.cx")]
    # the file's principal point, fine at its width, outside the width an override gives
    wide = tmp_path / "wide.toml"
    wide.write_text("[camera]\nwidth = 1280\nheight = 960\ncx = 1000.0\n")
    load_config(wide)
    with pytest.raises(ConfigError, match="principal point") as info:
        load_config(wide, ["camera.width=640"])
    assert _problems(info) == [("--set", "camera.cx")]
    dlpf = tmp_path / "dlpf.toml"
    dlpf.write_text("[attitude.mpu9250]\ndlpf_bandwidth_hz = 184\n")
    with pytest.raises(ConfigError, match="below half of sample_rate_hz") as info:
        load_config(dlpf, ["attitude.mpu9250.bus=2"])
    assert _problems(info) == [(str(dlpf), "attitude.mpu9250.dlpf_bandwidth_hz")]
    # a focal length in millimetres is fx's fault, not the distortion's
    with pytest.raises(ConfigError, match="millimetres given") as info:
        load_config(None, ["camera.fx=3.04"])
    assert _problems(info) == [("--set", "camera.fx")]
    with pytest.raises(ConfigError, match="field of view") as info:
        load_config(None, ["camera.fy=100000"])
    assert _problems(info) == [("--set", "camera.fy")]


def test_a_data_timeout_under_two_sample_periods_is_bad_configuration() -> None:
    # 0.001 s was taken: 358 of 359 reads timed out, and the stream went on at exit status 0
    with pytest.raises(ConfigError, match="under 2 sample periods") as info:
        load_config(None, ["attitude.mpu9250.data_timeout_s=0.001"])
    assert _problems(info) == [("--set", "attitude.mpu9250.data_timeout_s")]
    with pytest.raises(ConfigError, match="under 2 sample periods"):
        load_config(None, ["attitude.mpu9250.data_timeout_s=0.019"])
    load_config(None, ["attitude.mpu9250.data_timeout_s=0.02"])
    fast = ["attitude.mpu9250.sample_rate_hz=1000", "attitude.mpu9250.dlpf_bandwidth_hz=184"]
    load_config(None, [*fast, "attitude.mpu9250.data_timeout_s=0.002"])


def test_an_attitude_gap_under_two_periods_of_its_source_is_bad_configuration(
    tmp_path: Path,
) -> None:
    # attitude_rate_hz = 10 with max_gap_s 0.1: samples 0.1 s apart, and one lost left every
    # frame in the 0.2 s gap without an attitude (at 5 Hz, every frame)
    slow = tmp_path / "slow.toml"
    slow.write_text("[autopilot]\nattitude_rate_hz = 10\n")
    with pytest.raises(ConfigError, match="under 2 sample periods at autopilot") as info:
        load_config(slow)
    assert _problems(info) == [(str(slow), "attitude.max_gap_s")]
    assert "(nor would any frame)" not in str(info.value)
    load_config(slow, ["attitude.max_gap_s=0.2"])
    with pytest.raises(ConfigError, match=r"nor would any frame") as info:
        load_config(None, ["autopilot.attitude_rate_hz=5", "attitude.max_gap_s=0.15"])
    assert _problems(info) == [("--set", "attitude.max_gap_s")]
    load_config(None, ["autopilot.attitude_rate_hz=20"])  # 2 periods: exactly 0.1 s
    # positions are interpolated across twice the gap: PX4's targets need them
    with pytest.raises(ConfigError, match="position_rate_hz 4 ") as info:
        load_config(None, ["autopilot.position_rate_hz=4"])
    assert _problems(info) == [("--set", "attitude.max_gap_s")]
    load_config(None, ["autopilot.position_rate_hz=10"])  # 2 periods: exactly 0.2 s
    load_config(None, ["autopilot.position_rate_hz=4", "autopilot.flavour=ardupilot"])
    # the local IMU's rate where it is the source (the autopilot's then does not count)
    imu = ["attitude.source=mpu9250", "autopilot.attitude_rate_hz=1"]
    load_config(None, imu)
    with pytest.raises(ConfigError, match=r"mpu9250\.sample_rate_hz 100"):
        load_config(None, [*imu, "attitude.max_gap_s=0.015"])


def test_a_serial_rate_given_twice_must_agree() -> None:
    # the url's ",57600" silently beat baud = 115200
    with pytest.raises(ConfigError, match="give the rate once") as info:
        load_config(None, ["autopilot.url='/dev/ttyAMA0,57600'", "autopilot.baud=115200"])
    assert _problems(info) == [("--set", "autopilot.baud")]
    assert load_config(None, ["autopilot.url='/dev/ttyAMA0,57600'"]).autopilot.baud == 921600
    load_config(None, ["autopilot.url='/dev/ttyAMA0,57600'", "autopilot.baud=57600"])


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ('pad.diameter_m="1"', "a number, not text"),  # read as 1.0
        ("pad.diameter_m=one", "a number, not text"),
        ('camera.mounting.offset_m=[0, "1", 0]', "a number, not text"),
        ('telemetry.qos="1"', "a number, not text"),
        ("telemetry.enabled=1", "true or false"),  # read as true
        ("telemetry.enabled=yes", "true or false"),
        ("detector.refine_boxes=0", "true or false"),
        ('telemetry.host=""', "at least 1 character"),
    ],
)
def test_a_value_of_another_type_is_not_read_as_one(text: str, says: str) -> None:
    with pytest.raises(ConfigError, match=says) as info:
        load_config(None, [text])
    assert _problems(info) == [("--set", text.partition("=")[0])]


def test_a_path_in_a_table_given_inline_is_read_from_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # it was read against the configuration file's folder, as only a whole key was seen
    rig = _rig_in_a_folder(tmp_path, monkeypatch, "[pad]\ndiameter_m = 0.5\n")
    typed = load_config(rig, ['attitude.mpu9250={calibration_file="imu.json"}'])
    assert typed.attitude.mpu9250.calibration_file == tmp_path / "imu.json"
    nested = load_config(rig, ['attitude={mpu9250={calibration_file="imu.json"}}'])
    assert nested.attitude.mpu9250.calibration_file == tmp_path / "imu.json"


def test_config_check_finds_a_model_or_imu_calibration_that_cannot_be_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # both passed `config check`; `detect` then said "ONNX model not found"
    from companion.cli import main
    from companion.vision.detector import shipped_model_path

    lone = tmp_path / "lone.onnx"
    lone.write_bytes(shipped_model_path().read_bytes())  # no card beside it
    for setting, says in (
        (f"detector.model_path='{tmp_path / 'none.onnx'}'", "no such file"),
        (f"detector.model_path='{lone}'", "model card not found"),
        (f"attitude.mpu9250.calibration_file='{tmp_path}'", "not a file"),
    ):
        assert main(["config", "check", "--set", setting]) == 2
        err = capsys.readouterr().err
        assert setting.partition("=")[0] in err and says in err, err
    shipped = f"detector.model_path='{shipped_model_path()}'"
    assert main(["config", "check", "--set", shipped]) == 0
