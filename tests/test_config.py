"""Typed configs: JSON round trip, strict loading, dotted overrides, validation errors."""

from __future__ import annotations

import dataclasses

import pytest

from cortex_sdk.config import Config, require
from cortex_sdk.contract import Thresholds
from cortex_sdk.errors import ConfigError


@dataclasses.dataclass
class Optim(Config):
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.95)

    def __post_init__(self) -> None:
        require(self.lr > 0, f"optim.lr = {self.lr} must be > 0")


@dataclasses.dataclass
class Run(Config):
    name: str = "run"
    steps: int = 10
    device: str | None = None
    mode: str = "rgb"
    optim: Optim = dataclasses.field(default_factory=Optim)
    tags: list[str] = dataclasses.field(default_factory=list)


def test_json_round_trip(tmp_path):
    cfg = Run(name="x", steps=3, device="cpu", optim=Optim(lr=0.5), tags=["a", "b"])
    path = tmp_path / "run.json"
    cfg.to_json(path)
    back = Run.from_json(path)
    assert back == cfg
    assert isinstance(back.optim, Optim) and back.optim.betas == (0.9, 0.95)


def test_dotted_overrides_parse_by_type():
    cfg = Run().override(["steps=25", "optim.lr=0.01", "device=cuda", "tags=[\"x\"]", "name=123"])
    assert cfg.steps == 25 and cfg.optim.lr == 0.01 and cfg.device == "cuda"
    assert cfg.tags == ["x"] and cfg.name == "123"


def test_unknown_field_lists_valid_ones():
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['stepz'\].*steps"):
        Run.from_dict({"stepz": 3})
    with pytest.raises(ConfigError, match="has no field 'lrr'"):
        Run().override(["optim.lrr=1"])


def test_type_and_range_errors_name_the_field():
    with pytest.raises(ConfigError, match="Run.steps: expected an integer"):
        Run().override(["steps=many"])
    with pytest.raises(ConfigError, match="optim.lr = -1.0 must be > 0"):
        Run().override(["optim.lr=-1"])
    with pytest.raises(ConfigError, match="must look like field=value"):
        Run().override(["steps"])


def test_bad_json_file_is_a_config_error(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        Run.from_json(path)
    with pytest.raises(ConfigError, match="does not exist"):
        Run.from_json(tmp_path / "missing.json")


def test_thresholds_validate_ranges():
    with pytest.raises(ConfigError, match="risk_weight"):
        Thresholds(eps={"a": 0.1}, risk_weight=-1)
    with pytest.raises(ConfigError, match=r"eps\['a'\]"):
        Thresholds(eps={"a": float("nan")})
    t = Thresholds(eps={"a": 0.1}).override(["k=8", "eps={\"a\": 0.2}"])
    assert t.k == 8 and t.eps == {"a": 0.2}
