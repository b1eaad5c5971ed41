"""HEATVIZ_REQUIRE_DATA: the usual spellings of yes make missing real data fail the test, those
of no skip it, and anything else is an error rather than a silent skip."""

import pytest

from tests.real_data import real_data

FAILED, SKIPPED = pytest.fail.Exception, pytest.skip.Exception


@pytest.fixture()
def require(tmp_path, monkeypatch):
    """Sets HEATVIZ_REQUIRE_DATA (None: unset) over an empty shared-data folder."""
    monkeypatch.setenv("HEATVIZ_SHARED_DATA", str(tmp_path))

    def set_to(value):
        if value is None:
            monkeypatch.delenv("HEATVIZ_REQUIRE_DATA", raising=False)
        else:
            monkeypatch.setenv("HEATVIZ_REQUIRE_DATA", value)

    return set_to


def outcome(relative: str) -> tuple[type | None, str]:
    """How real_data(relative) ends: the test outcome it raises (caught here, so that a skip
    cannot pass for a pass) and its message."""
    try:
        real_data(relative)
    except (FAILED, SKIPPED) as exc:
        return type(exc), str(exc)
    return None, ""


@pytest.mark.parametrize("value", ["1", "true", "True", "YES", "on", " on "])
def test_a_yes_fails_on_missing_data(require, value):
    require(value)
    kind, message = outcome("lyft/none.zarr")
    assert kind is FAILED and "lyft/none.zarr not found" in message


@pytest.mark.parametrize("value", [None, "", "0", "false", "No", "OFF"])
def test_a_no_skips_on_missing_data(require, value):
    require(value)
    kind, message = outcome("lyft/none.zarr")
    assert kind is SKIPPED and "lyft/none.zarr not found" in message


@pytest.mark.parametrize("value", ["2", "y", "required"])
def test_any_other_value_is_an_error_even_where_the_data_is(require, tmp_path, value):
    (tmp_path / "lyft").mkdir()
    require(value)
    assert outcome("lyft") == (FAILED, f"HEATVIZ_REQUIRE_DATA='{value}' is neither yes (1, true, yes, on) nor no "
                                       "(0, false, no, off or empty)")
    require("1")
    assert outcome("lyft") == (None, "")  # the data is there
