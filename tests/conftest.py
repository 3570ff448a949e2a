"""Shared fixtures: mocks started as subprocesses, companion configuration files."""

from __future__ import annotations

from pathlib import Path

import pytest

from mavlink_helpers import start_mock

REPO = Path(__file__).resolve().parent.parent
DEFAULT_COMPANION_TOML = REPO / "config" / "companion.toml"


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
    """``companion_toml(msmc="", replace=((old, new), ...), append="") -> Path``: config/companion.toml
    with text replacements (each must match), extra text and an [msmc] overlay, as a new file."""
    count = 0

    def make(msmc: str = "", replace=(), append: str = "") -> Path:
        nonlocal count
        text = DEFAULT_COMPANION_TOML.read_text()
        for old, new in replace:
            assert old in text, old
            text = text.replace(old, new, 1)
        text += append
        if msmc:
            text += "\n[msmc]\n" + msmc
        count += 1
        path = tmp_path / f"companion_{count}.toml"
        path.write_text(text)
        return path

    return make
