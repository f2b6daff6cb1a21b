"""Every bad input named in issue 12: exit 2 and one line on stderr naming the file or flag and what
is wrong (no traceback, no silent fallback)."""

from __future__ import annotations

import pytest

from gleam_host.cli import main as host_main
from gleam_node.cli import main as node_main
from gleam_node.outputs.files import OutputError, check_output_dir

EXAMPLES = __import__("pathlib").Path(__file__).resolve().parents[2] / "gleam_node" / "examples"


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err and len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("cut", [250, 300, 400])
def test_a_truncated_intrinsics_file_is_named_not_a_cv2_traceback(tmp_path, capsys, cut):
    bad = tmp_path / "intr.yaml"
    bad.write_bytes((EXAMPLES / "intrinsics-webcam-640x480.yaml").read_bytes()[:cut])
    assert node_main(["run", "--camera", "synthetic", "--intrinsics", str(bad), "--once"]) == 2
    err = _one_line(capsys)
    assert str(bad) in err and ("truncated or malformed" in err or "missing field" in err or "not an OpenCV" in err)


def test_a_typo_in_a_required_target_key_names_the_typo(tmp_path, capsys):
    bad = tmp_path / "target.toml"
    bad.write_text((EXAMPLES / "target-chrome-ball.toml").read_text().replace("radius_m", "radus_m"))
    assert node_main(["run", "--camera", "synthetic", "--target", str(bad), "--once"]) == 2
    err = _one_line(capsys)
    assert str(bad) in err and "object.radius_m: missing (is object.radus_m a typo of it?)" in err


def test_an_unknown_optional_target_key_suggests_the_closest_valid_one(tmp_path, capsys):
    bad = tmp_path / "target.toml"
    bad.write_text(
        (EXAMPLES / "target-chrome-ball.toml")
        .read_text()
        .replace('type = "sphere"', 'type = "sphere"\ncentre_mm = [0, 0, 0]')
    )
    assert node_main(["run", "--camera", "synthetic", "--target", str(bad), "--once"]) == 2
    assert "object.centre_mm: unknown field (did you mean object.centre_m?)" in _one_line(capsys)


@pytest.mark.parametrize("kind", ["file", "under_a_file"])
def test_an_unusable_out_is_refused_at_start_up(tmp_path, capsys, kind):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    out = a_file if kind == "file" else a_file / "sub"
    assert node_main(["run", "--camera", "synthetic", "--out", str(out), "--seconds", "30"]) == 2
    err = _one_line(capsys)
    assert f"--out {out}:" in err and ("is a file" in err or "cannot create" in err)


def test_check_output_dir_creates_and_writes(tmp_path):
    out = check_output_dir(tmp_path / "new" / "deeper")
    assert out.is_dir() and list(out.iterdir()) == []  # the write probe is gone again
    with pytest.raises(OutputError, match="--out"):
        check_output_dir(__file__)  # a file, not a folder


@pytest.mark.parametrize("flag", ["--host", "--bind"])
@pytest.mark.parametrize("endpoint", ["tcp://127.0.0.1:99999", "tcp://127.0.0.1:0"])
def test_a_port_out_of_range_is_an_error_not_another_port(capsys, flag, endpoint):
    if flag == "--host":
        code = node_main(["run", "--camera", "synthetic", "--host", endpoint, "--once"])
    else:
        code = host_main(["--bind", endpoint])
    assert code == 2
    err = _one_line(capsys)
    assert flag in err and "not 1-65535" in err


def test_a_host_secret_key_without_a_curve_dir_is_refused_not_run_unencrypted(tmp_path, capsys):
    assert host_main(["keygen", str(tmp_path), "--name", "host"]) == 0
    capsys.readouterr()
    assert host_main(["--curve-secret-key", str(tmp_path / "host.key_secret")]) == 2
    err = _one_line(capsys)
    assert "--curve-secret-key needs --curve-dir" in err


# Issue 26: messages that misled.


def test_a_target_typo_is_not_blamed_on_the_synthetic_camera(tmp_path, capsys):
    bad = tmp_path / "target.toml"
    bad.write_text((EXAMPLES / "target-chrome-ball.toml").read_text().replace("radius_m", "radius_mm"))
    assert node_main(["run", "--camera", "synthetic", "--target", str(bad), "--once"]) == 2
    assert (
        _one_line(capsys)
        == f"gleam-node run: error: {bad}: object.radius_m: missing (is object.radius_mm a typo of it?)"
    )


@pytest.mark.parametrize(
    ("suffix", "text"),
    [
        (".yaml", "%YAML:1.0\ncamera_matrix: [1, 2\n"),
        (".json", '{"camera_matrix": [1, 2,\n'),
        (".xml", '<?xml version="1.0"?>\n<opencv_storage><camera_matrix>1 2'),
    ],
)
def test_an_intrinsics_parse_error_says_the_line_not_opencvs_source_file(tmp_path, capsys, suffix, text):
    bad = tmp_path / f"cam{suffix}"
    bad.write_text(text)
    assert node_main(["run", "--camera", "synthetic", "--intrinsics", str(bad), "--once"]) == 2
    err = _one_line(capsys)
    assert err.startswith(f"gleam-node run: error: {bad}: not an OpenCV FileStorage file (line "), err
    assert ".cpp" not in err and "OpenCV(" not in err and "in function" not in err, err


def test_intrinsics_of_another_aspect_ratio_name_the_file(capsys):
    intr = EXAMPLES / "intrinsics-webcam-640x480.yaml"
    assert node_main(["run", "--camera", "synthetic:width=400,height=400", "--intrinsics", str(intr), "--once"]) == 2
    assert f"--intrinsics {intr}: intrinsics are for 640x480 but frames are 400x400" in _one_line(capsys)


@pytest.mark.parametrize(
    ("value", "fragment"),
    [
        ("64", "has no unit (units: B/s, kB/s"),
        ("-5kB/s", "is negative"),
        ("1e30kB/s", "above the protocol's largest rate"),
    ],
)
def test_a_bandwidth_the_run_cannot_use_is_refused_with_what_to_write(capsys, value, fragment):
    assert node_main(["run", "--camera", "synthetic", "--bandwidth", value, "--once"]) == 2
    err = _one_line(capsys)
    assert err.startswith(f"gleam-node run: error: --bandwidth: bandwidth rate '{value}'") and fragment in err, err
    with pytest.raises(SystemExit) as exited:  # argparse's own exit, as for every bad host flag
        host_main(["--node-bandwidth", value])
    assert exited.value.code == 2
    err = _one_line(capsys)
    assert err.startswith("gleam-host: error: argument --node-bandwidth:") and fragment in err, err


def test_a_bind_endpoint_in_use_is_exit_2_with_one_line(capsys):
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        endpoint = f"tcp://127.0.0.1:{held.getsockname()[1]}"
        assert host_main(["--bind", endpoint, "--log-level", "WARNING"]) == 2
    assert _one_line(capsys) == (
        f"gleam-host: --bind {endpoint}: cannot bind: Address already in use "
        "(another gleam-host? give another port, or * for any free one)"
    )


def test_a_bracket_longer_than_the_photos_is_refused_at_start_up(tmp_path, capsys):
    """Issue 26: 4 shots with --bracket 5 warned "dropping the partial bracket" and spun for ever."""
    import cv2
    import numpy as np

    for k in range(4):
        cv2.imwrite(str(tmp_path / f"shot-{k}.jpg"), np.full((48, 64, 3), 40 * k, np.uint8))
    shots = str(tmp_path / "shot-*.jpg")
    assert (
        node_main(["run", "--camera", shots, "--bracket", "5", "--ball", "auto", "--once", "--log-level", "ERROR"]) == 2
    )
    assert (
        _one_line(capsys) == f"gleam-node run: error: --bracket 5: camera {shots} has 4 images; each bracket merges 5"
    )
