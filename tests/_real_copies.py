"""Fixtures shared by the real-data tests: private copies of the real-format fixture datasets.

``master`` exports the two datasets once per module (tests/_fake_data.py); ``seven`` and
``cambridge`` give each test its own copy to edit, and a private ``APR_SMALL_HOME``. Import them
into a test module (``from _real_copies import cambridge, master, seven``).
"""

import shutil

import pytest

from _fake_data import export_real_copies


@pytest.fixture(scope="module")
def master(tmp_path_factory):
    return export_real_copies(tmp_path_factory.mktemp("real"))


@pytest.fixture
def seven(master, tmp_path, monkeypatch):
    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path / "home"))
    shutil.copytree(master[0], tmp_path / "seven")
    return tmp_path / "seven", tmp_path / "seven" / "office"


@pytest.fixture
def cambridge(master, tmp_path, monkeypatch):
    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path / "home"))
    shutil.copytree(master[1], tmp_path / "cambridge")
    return tmp_path / "cambridge", tmp_path / "cambridge" / "ShopFacade"
