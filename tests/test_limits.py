"""The limits on untrusted input: defaults, overrides from the environment and --limit, one-line errors."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from graspaudit.cli import build_app
from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.limits import (LIMITS_ENV, LimitExceeded, Limits, check_limit, current_limits, limits_overridden,
                               set_limits)


@pytest.fixture(autouse=True)
def fresh_limits(monkeypatch):
    monkeypatch.delenv(LIMITS_ENV, raising=False)
    set_limits(None)
    yield
    set_limits(None)


def test_overrides_take_units_and_leave_the_rest_alone():
    limits = Limits().with_overrides("image_pixels=2k, zip-entry-bytes=3M,pickle_memo=1.5G")
    assert limits.image_pixels == 2048
    assert limits.zip_entry_bytes == 3 << 20
    assert limits.pickle_memo == int(1.5 * (1 << 30))
    assert limits.pickle_opcodes == Limits().pickle_opcodes


@pytest.mark.parametrize("text, says", [
    ("nosuch=3", "known limits"), ("image_pixels", "NAME=VALUE"), ("image_pixels=-1", "positive"),
    ("image_pixels=0", "positive"), ("image_pixels=lots", "not a number"), ("image_pixels=inf", "not a number"),
])
def test_bad_overrides_are_refused_with_one_line(text, says):
    with pytest.raises(BadInputError) as err:
        Limits().with_overrides(text)
    assert says in err.value.one_line() and "\n" not in err.value.one_line()


def test_the_environment_sets_the_limits_in_force(monkeypatch):
    monkeypatch.setenv(LIMITS_ENV, "image_pixels=100")
    set_limits(None)
    assert current_limits().image_pixels == 100
    check_limit(100, "image_pixels", "an image")
    with pytest.raises(LimitExceeded) as err:
        check_limit(101, "image_pixels", "an image of 101 pixels")
    line = err.value.one_line()
    assert err.value.exit_code == ExitCode.BAD_INPUT and err.value.limit == "image_pixels"
    assert "an image of 101 pixels exceeds the limit image_pixels (101 > 100)" in line
    assert "graspaudit --limit image_pixels=VALUE" in line


@pytest.mark.parametrize("amount", [float("inf"), float("nan")])
def test_an_infinite_or_nan_amount_is_over_every_limit(amount):
    with pytest.raises(LimitExceeded) as err:
        check_limit(amount, "tensor_elements", "a tensor")
    assert "exceeds the limit tensor_elements" in err.value.one_line()


def test_overridden_limits_are_restored_after_the_block():
    before = current_limits().pickle_nesting
    with limits_overridden(pickle_nesting=3) as limits:
        assert limits.pickle_nesting == 3 == current_limits().pickle_nesting
        with pytest.raises(LimitExceeded):
            check_limit(4, "pickle_nesting", "nesting")
    assert current_limits().pickle_nesting == before


def test_the_root_limit_flag_applies_to_the_command_and_refuses_nonsense(tmp_path):
    runner = CliRunner()
    app = build_app()
    bad = runner.invoke(app, ["--limit", "nosuch=1", "models"])
    assert bad.exit_code == ExitCode.BAD_INPUT
    assert bad.stderr.strip().count("\n") == 0 and "known limits" in bad.stderr
    png = tmp_path / "big.png"
    import cv2
    import numpy as np

    cv2.imwrite(str(png), np.zeros((64, 64, 3), np.uint8))
    depth = tmp_path / "d.npy"
    np.save(depth, np.full((64, 64), 0.5, np.float32))
    small = runner.invoke(app, ["--limit", "image_pixels=1000", "predict", "--rgb", str(png), "--depth", str(depth)])
    assert small.exit_code == ExitCode.BAD_INPUT, small.output
    assert "image_pixels" in small.stderr and small.stderr.strip().count("\n") == 0
    ok = runner.invoke(app, ["predict", "--rgb", str(png), "--depth", str(depth)])
    assert ok.exit_code == ExitCode.OK, ok.output
