"""The one configuration system: one vocabulary for every key, nested configs, errors that
name the key, forced settings, and plain data that reads back to equal configs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest

from kerb.errors import ConfigError, KerbError
from kerb.typed_config import build, parse_text, split_pairs, to_plain, validate


@dataclass(frozen=True)
class Inner:
    lr: float = 1e-3
    hidden: tuple[int, ...] = (64, 64)

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


@dataclass(frozen=True)
class Outer:
    seed: int = 0
    name: str = "x"
    label: str | None = "a"
    limit: int | None = 3
    keys: str | tuple[str, ...] = "default"
    weights: tuple[tuple[str, float], ...] = ()
    on: bool = False
    inner: Inner = Inner(hidden=(32,))
    mode: str = "zero"
    net: str = "mlp"

    @classmethod
    def implied(cls, values: dict[str, Any]) -> dict[str, tuple[Any, str]]:
        if values["net"] == "glimpse":
            return {"mode": ("stored", "net=glimpse trains on stored sequences")}
        return {}


def make(**texts: str) -> Outer:
    return build(Outer, texts, where="test")[0]


def test_one_vocabulary_for_none_booleans_lists_and_mappings() -> None:
    cfg = make(
        limit="~", label="null", keys="[angle, trackPos]", weights="{progress: 2}", on="yes",
        seed="1_000",
    )  # fmt: skip
    assert cfg.limit is None and cfg.label is None
    assert cfg.keys == ("angle", "trackPos")
    assert make(keys="angle,trackPos").keys == ("angle", "trackPos")
    assert make(keys="default").keys == "default"
    assert cfg.weights == (("progress", 2.0),)
    assert cfg.on is True and cfg.seed == 1000
    assert make(seed="1e3").seed == 1000
    assert make(on="off").on is False


def test_strings_are_taken_as_written_and_empty_is_not_none() -> None:
    assert make(name="001").name == "001"
    assert make(name="").name == ""
    assert make(label="").label == ""
    with pytest.raises(ConfigError, match=r"limit='': Input should be a valid integer"):
        make(limit="")


def test_lists_take_brackets_commas_or_one_value() -> None:
    for text in ("[8, 8]", "8,8"):
        assert make(**{"inner.hidden": text}).inner.hidden == (8, 8)
    assert make(**{"inner.hidden": "16"}).inner.hidden == (16,)


def test_nested_keys_keep_the_parent_default_of_the_other_fields() -> None:
    cfg = make(**{"inner.lr": "3e-4"})
    assert cfg.inner == Inner(lr=3e-4, hidden=(32,))


@pytest.mark.parametrize(
    ("texts", "message"),
    [
        ({"sed": "1"}, "unknown test option 'sed'; options: .*seed"),
        ({"inner.lrr": "1"}, r"unknown test option 'inner.lrr'; options: hidden, lr"),
        ({"seed": "2.5"}, "seed=2.5: Input should be a valid integer"),
        ({"on": "maybe"}, "on='maybe': Input should be a valid boolean"),
        ({"inner.lr": "-1"}, "lr must be > 0, got -1.0"),
        ({"keys": "[a, b"}, "cannot read '\\[a, b' as a list or mapping"),
    ],
)
def test_bad_keys_and_values_are_named(texts: dict[str, str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make(**texts)


def test_duplicated_and_malformed_pairs_are_errors() -> None:
    assert split_pairs(["a=1", "b=[1,2]"]) == {"a": "1", "b": "[1,2]"}
    with pytest.raises(ConfigError, match="'a' is given twice"):
        split_pairs(["a=1", "a=2"])
    with pytest.raises(ConfigError, match="not of the form key=value"):
        split_pairs(["a"])
    assert issubclass(ConfigError, KerbError) and issubclass(ConfigError, ValueError)


def test_a_forced_setting_is_applied_and_noted_and_a_contradiction_named() -> None:
    cfg, notes = build(Outer, {"net": "glimpse"}, where="test")
    assert cfg.mode == "stored"
    assert notes == ["mode='stored': net=glimpse trains on stored sequences"]
    assert build(Outer, {"net": "glimpse", "mode": "stored"}, where="test")[1] == []
    with pytest.raises(ConfigError, match="mode='zero' contradicts net=glimpse"):
        build(Outer, {"net": "glimpse", "mode": "zero"}, where="test")


def test_plain_data_reads_back_to_an_equal_config() -> None:
    cfg = make(limit="~", keys="a,b", weights="{p: 1.5}", **{"inner.hidden": "[4, 5]"})
    plain = to_plain(cfg)
    assert plain["inner"] == {"lr": 1e-3, "hidden": [4, 5]}
    assert validate(Outer, plain, "test") == cfg


def test_parse_text_without_a_type() -> None:
    assert parse_text("~") is None
    assert parse_text("3") == 3
    assert parse_text("[1, x]") == [1, "x"]
