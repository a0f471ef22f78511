"""pipkit.validation: each check accepts what it should, and its refusal names the option and the value."""

from __future__ import annotations

import math

import pytest

from pipkit.errors import ConfigError
from pipkit.validation import (
    check_bool,
    check_choice,
    check_finite,
    check_nonnegative_int,
    check_positive,
    check_positive_int,
    check_range,
)


def test_choice_returns_the_value_and_names_option_choices_and_value_when_refused() -> None:
    assert check_choice("model.map_source", "gt", ("pred", "gt", "none")) == "gt"
    with pytest.raises(ValueError, match=r"^model.map_source must be one of pred, gt, none, got 'hd'$"):
        check_choice("model.map_source", "hd", ("pred", "gt", "none"))


def test_choice_raises_the_error_type_it_is_given() -> None:
    with pytest.raises(ConfigError, match="loss.layer_reduction"):
        check_choice("loss.layer_reduction", "max", ("mean", "sum"), error=ConfigError)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_finite_refuses_nan_and_inf(value: float) -> None:
    with pytest.raises(ValueError, match="x must be a finite number"):
        check_finite("x", value)


@pytest.mark.parametrize("value", ["1.0", None, True], ids=["string", "none", "bool"])
def test_finite_refuses_what_is_not_a_number(value: object) -> None:
    with pytest.raises(ValueError, match="x must be a number"):
        check_finite("x", value)


@pytest.mark.parametrize(
    ("value", "low_open", "high_open", "ok"),
    [(0.0, False, False, True), (0.0, True, False, False), (1.0, False, False, True),
     (1.0, False, True, False), (0.5, True, True, True), (-0.1, False, False, False), (1.1, False, False, False)],
    ids=["low-closed-edge", "low-open-edge", "high-closed-edge", "high-open-edge", "inside", "below", "above"],
)
def test_range_edges(value: float, low_open: bool, high_open: bool, ok: bool) -> None:
    if ok:
        assert check_range("p", value, 0.0, 1.0, low_open=low_open, high_open=high_open) == value
    else:
        with pytest.raises(ValueError, match=r"^p must be in [\[(]0, 1[\])], got "):
            check_range("p", value, 0.0, 1.0, low_open=low_open, high_open=high_open)


def test_range_with_one_side_unbounded_says_inf() -> None:
    with pytest.raises(ValueError, match=r"^optim.lr must be in \(0, inf\), got -1.0$"):
        check_positive("optim.lr", -1.0)
    assert check_range("t", -5.0, None, 0.0) == -5.0


@pytest.mark.parametrize("value", [0, -3, 2.5, True, "4"], ids=["zero", "negative", "fraction", "bool", "string"])
def test_positive_int_refuses(value: object) -> None:
    with pytest.raises(ValueError, match="n must be a positive integer"):
        check_positive_int("n", value)


def test_positive_int_accepts_an_integral_float() -> None:
    assert check_positive_int("n", 4.0) == 4


@pytest.mark.parametrize("value", [1, "true", None], ids=["int", "string", "none"])
def test_bool_refuses_what_is_not_a_bool(value: object) -> None:
    with pytest.raises(ValueError, match=r"^data.lidar_depth must be true or false, got "):
        check_bool("data.lidar_depth", value)


def test_bool_returns_the_bool() -> None:
    assert check_bool("x", False) is False


@pytest.mark.parametrize("value", [-1, 1.5, True, "0"], ids=["negative", "fraction", "bool", "string"])
def test_nonnegative_int_refuses(value: object) -> None:
    with pytest.raises(ValueError, match="n must be an integer >= 0"):
        check_nonnegative_int("n", value)


def test_nonnegative_int_accepts_zero() -> None:
    assert check_nonnegative_int("n", 0) == 0
