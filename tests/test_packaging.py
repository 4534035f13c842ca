"""The package's metadata as setuptools reads it: nothing it deprecates."""

from __future__ import annotations

import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def test_the_license_is_an_spdx_expression_and_setuptools_reads_one():
    # A TOML table ({ text = "MIT" }) makes every install print setuptools' deprecation, an error from 2027-02-18.
    data = tomllib.loads(PYPROJECT.read_text())
    assert data["project"]["license"] == "MIT"
    # setuptools reads `project.license` as SPDX from 77 on; an older one would refuse the string.
    assert "setuptools>=77" in data["build-system"]["requires"]
