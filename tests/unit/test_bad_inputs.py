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
    bad.write_text((EXAMPLES / "target-chrome-ball.toml").read_text().replace('type = "sphere"', 'type = "sphere"\ncentre_mm = [0, 0, 0]'))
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
