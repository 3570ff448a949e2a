"""Shared fixtures: mocks started as subprocesses, companion configuration files."""

from __future__ import annotations

from pathlib import Path

import pytest
from mavlink_helpers import start_mock

from sitl_mock.runs.fly_mock import companion_config
from tools import px4_sitl

REPO = Path(__file__).resolve().parent.parent


def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup`` (``make test``) the tests spread over the workers one by one, except those
    that share a module-scoped fixture (a flight, a PX4, a fresh venv), which stay on one worker so that
    the fixture is set up once, and the real-PX4 modules, each on one worker as a whole. The real-PX4 tests
    are marked ``px4``: ``make test`` runs them in a session of their own, so that PX4's real-time flights
    never share the cores with the lockstep workers; how many PX4 fly at once is the machine-wide budget of
    ``tools.px4_sitl.LoadSlots``."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        shared = info is not None and any(d.scope == "module" for defs in info.name2fixturedefs.values() for d in defs)
        real_px4 = item.module.__name__.startswith("test_px4_")
        group = item.module.__name__
        if real_px4:
            item.add_marker(pytest.mark.px4)
            build = getattr(item, "callspec", None) and item.callspec.params.get("px4_build")
            if build:                                  # a module's flights on one build share one fixture
                group += f"-{build}"
        if shared or real_px4:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="module", params=px4_sitl.BUILDS)
def px4_build(request) -> str:
    """The PX4 build of a real-PX4 module's flights (``px4-sitl -b``): every module runs on each; a build whose
    archive is not beside the px4-sitl script skips with one line."""
    missing = px4_sitl.build_missing(request.param)
    if missing is not None:
        pytest.skip(missing)
    return request.param


@pytest.fixture
def mock_factory():
    """``mock_factory(*cli_args, instance=N) -> MockHandle``; every mock is stopped after the test."""
    handles = []

    def factory(*args: str, instance: int = 0):
        handle = start_mock(*args, instance=instance)
        handles.append(handle)
        return handle

    yield factory
    for h in handles:
        h.stop()
        h.log_path.unlink(missing_ok=True)


@pytest.fixture
def companion_toml(tmp_path):
    """``companion_toml(msmc="", replace=((old, new), ...), append="", flight_gains=False) -> Path``:
    config/companion.toml with text replacements (each must match), extra text and [msmc] keys, as a
    new file. By default the MSMC flies the paper's gains (config/controller.toml): the mock tests
    reproduce the paper over MAVLink; ``flight_gains=True`` keeps the companion's gains for PX4."""
    count = 0

    def make(msmc: str = "", replace=(), append: str = "", flight_gains: bool = False) -> Path:
        nonlocal count
        count += 1
        path = companion_config(tmp_path / f"companion_{count}.toml", msmc, flight_gains=flight_gains)
        text = path.read_text()
        for old, new in replace:
            assert old in text, old
            text = text.replace(old, new, 1)
        path.write_text(text + append)
        return path

    return make
