"""``hil design``: outputs (text and --json) and one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hil.cli import main


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse usage errors
        code = int(stop.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def run_json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    code, out, err = run([*argv, "--json"], capsys)
    assert code == 0, err
    payload = json.loads(out)
    assert isinstance(payload, dict)
    return payload


def test_limiting_zeros_json_eq51(capsys: pytest.CaptureFixture[str]) -> None:
    data = run_json(["design", "limiting-zeros", "--relative-degree", "3", "--n", "3"], capsys)
    assert data["relative_degree"] == 3 and data["n"] == 3
    assert data["coefficients"] == [[19, 34, 1], [7, 40, 7], [1, 34, 19]]  # eq. (51)
    assert data["scale"] == pytest.approx(1 / 162, rel=1e-15)  # T^3/162
    zeros = data["zeros"]
    assert isinstance(zeros, list) and len(zeros) == 3
    # 19 z^2 + 34 z + 1 = 0
    np.testing.assert_allclose(
        sorted(z[0] for z in zeros[0]), sorted(np.roots([19, 34, 1]).real), rtol=1e-12
    )
    assert data["unstable"] == [True, True, True]


def test_limiting_zeros_text_dd_motor(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        ["design", "limiting-zeros", "-r", "2", "--n", "2", "--period", "0.002"], capsys
    )
    assert code == 0
    assert "[3 1]" in out and "[1 3]" in out and "T^2/8" in out
    assert "unstable channels: u_2" in out
    data = run_json(
        ["design", "limiting-zeros", "-r", "2", "--n", "2", "--period", "0.002"], capsys
    )
    assert data["scale"] == pytest.approx(0.002**2 / 8, rel=1e-15)
    assert data["unstable"] == [False, True]


def test_ndelay_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["design", "ndelay", "--num", "1 5", "--den", "1 10 35 50 24", "--period", "0.03"]
    data = run_json([*argv, "--n", "3"], capsys)
    for key in ("a", "b", "zeros", "b_n", "b_l", "residual"):
        assert key in data
    a, b = data["a"], data["b"]
    assert isinstance(a, list) and isinstance(b, list)
    assert a[0] == 1.0 and len(a) == 5 and len(b) == 3 and all(len(bj) == 4 for bj in b)
    b_l = data["b_l"]
    assert isinstance(b_l, list)
    np.testing.assert_allclose(b_l[1], np.array([7, 40, 7]) * 0.03**3 / 162, rtol=1e-14)
    residual = data["residual"]
    assert isinstance(residual, float) and 0 < residual < 0.05
    assert data["delay_periods"] == 1 and data["relative_degree"] == 3


def test_ndelay_dead_time_and_text(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["design", "ndelay", "--num", "1,5", "--den", "1,10,35,50,24", "--period", "0.03"]
    data = run_json([*argv, "--n", "2", "--dead-time", "0.07"], capsys)
    assert data["delay_periods"] == 3
    code, out, _ = run([*argv, "--n", "2"], capsys)
    assert code == 0 and "B_2(z^-1)" in out and "relative residual" in out


def test_relocation_filter_json_sogo(capsys: pytest.CaptureFixture[str]) -> None:
    data = run_json(
        ["design", "relocation-filter", "--num", "65.3", "--den", "0.123 1 0", "--period", "0.01"],
        capsys,
    )
    assert data["q"] == pytest.approx(-100.0)
    assert data["p"] == pytest.approx(-391.8699, abs=5e-5)  # eq. (23), unrounded
    unf, fil = data["unfiltered"], data["filtered"]
    assert isinstance(unf, dict) and isinstance(fil, dict)
    assert set(unf) == set(fil) == {"gain", "zeros", "poles"}
    assert round(unf["gain"], 4) == 0.0258  # eq. (2)
    assert round(fil["gain"], 6) == 0.013913  # eq. (24)
    assert [round(z[0], 4) for z in fil["zeros"]] == [-0.4505, 0.3681]
    assert [round(p[0], 5) for p in fil["poles"]] == [0.01987, 0.92192, 1.0]


@pytest.mark.parametrize(
    "argv",
    [
        ["design", "ndelay", "--num", "1 2 3", "--den", "1 2", "--period", "0.1", "--n", "2"],
        ["design", "ndelay", "--num", "1", "--den", "1 2", "--period", "0.1", "--n", "0"],
        ["design", "ndelay", "--num", "1", "--den", "1 2", "--period", "0", "--n", "2"],
        ["design", "ndelay", "--num", "1", "--den", "1 2", "--period", "-0.1", "--n", "2"],
        ["design", "ndelay", "--num", "1 x", "--den", "1 2", "--period", "0.1", "--n", "2"],
        ["design", "ndelay", "--num", "", "--den", "1 2", "--period", "0.1", "--n", "2"],
        ["design", "ndelay", "--num", "1", "--den", "0 0", "--period", "0.1", "--n", "2"],
        ["design", "ndelay", "--num", "1", "--den", "1 2", "--period", "inf", "--n", "2"],
        ["design", "ndelay", "--num", "1", "--den", "1 -5000", "--period", "1", "--n", "2"],
        [
            "design",
            "ndelay",
            "--num",
            "1",
            "--den",
            "1 2",
            "--period",
            "0.1",
            "--n",
            "2",
            "--dead-time",
            "-1",
        ],
        ["design", "limiting-zeros", "--relative-degree", "0", "--n", "2"],
        ["design", "limiting-zeros", "--relative-degree", "2", "--n", "0"],
        ["design", "limiting-zeros", "--relative-degree", "two", "--n", "2"],
        ["design", "limiting-zeros", "--relative-degree", "2", "--n", "2", "--period", "0"],
        ["design", "relocation-filter", "--num", "1 1", "--den", "1 2 3", "--period", "0.01"],
        ["design", "relocation-filter", "--num", "1", "--den", "1 2 3", "--period", "-1"],
        ["design", "relocation-filter", "--num", "1", "--den", "1", "--period", "0.01"],
        ["design"],
    ],
)
def test_bad_input_is_one_line_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(argv, capsys)
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and "error" in err
    assert "Traceback" not in err


def test_console_entry_point_never_prints_a_traceback() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil",
            "design",
            "ndelay",
            "--num",
            "1 0 0",
            "--den",
            "1 1",
            "--period",
            "0.1",
            "--n",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "hil design: error: plant is not strictly proper: deg num = 2 >= deg den = 1"
    )


def test_every_bad_argument_is_named_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["design", "ndelay", "--num", "1 5", "--den", "1 2 3 4", "--period", "0", "--n", "0",
            "--dead-time", "-1"]
    code, out, err = run(argv, capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1
    for name in ("--period: must be > 0", "--n: must be an integer in 1..", "--dead-time: must be"):
        assert name in err, err
    code, _, err = run(["design", "limiting-zeros", "-r", "two", "--n", "0", "--period", "x"],
                       capsys)
    assert code == 2
    assert "--relative-degree" in err and "--n" in err and "--period" in err


def test_a_huge_dead_time_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    """``--dead-time 1e9`` used to build a model of 1e10 periods (hang, then MemoryError)."""
    argv = ["design", "ndelay", "--num", "1", "--den", "1 2", "--period", "0.1", "--n", "2",
            "--dead-time", "1e9"]
    code, out, err = run(argv, capsys)
    assert code == 2 and out == ""
    assert "--dead-time: at most 50 periods of --period" in err
