import json

import pytest
import torch

from apr_small import config
from apr_small.course import results


def test_budget_and_by_budget(monkeypatch):
    monkeypatch.setenv("APR_BUDGET", "smoke")
    assert config.by_budget(1, 2, 3) == 1
    monkeypatch.setenv("APR_BUDGET", "full")
    assert config.by_budget(1, 2, 3) == 3
    assert config.by_budget(1, 2) == 2
    monkeypatch.setenv("APR_BUDGET", "huge")
    with pytest.raises(ValueError, match="APR_BUDGET='huge'"):
        config.budget()


def test_results_round_trip(tmp_path, monkeypatch):
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path))
    path = results.save_result("posenet_office", {"median_t_m": torch.tensor(0.25)}, {"lr": 1e-3})
    assert json.loads(path.read_text())["metrics"]["median_t_m"] == pytest.approx(0.25)
    assert results.load_result("posenet_office")["config"] == {"lr": 1e-3}
    assert results.list_results("posenet") == ["posenet_office"]
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(FileNotFoundError, match="execute the chapter"):
        results.load_result("missing")
    with pytest.raises(ValueError, match="may only use"):
        results.save_result("a/b", {})


def test_seed_everything_repeats():
    a = torch.randn(3, generator=config.seed_everything(7))
    b = torch.randn(3, generator=config.seed_everything(7))
    assert torch.equal(a, b)
