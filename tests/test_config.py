"""symnet.config: every enumerated option is validated in one place when a config is built
(file, overrides, checkpoint dict); an unknown value is a ValueError naming the key, the value
and the allowed values; nothing falls back silently."""

from __future__ import annotations

import dataclasses
import re

import pytest

from symnet import config as C


def _allowed_examples(key: str) -> list[str]:
    return [("cuda:1" if v == "cuda:N" else v) for v in C.CHOICES[key]]


def test_every_str_field_is_enumerated_or_declared_free_form():
    """A new str field must be classified (and so validated) before this passes."""
    str_fields = {f"{sec.name}.{f.name}" for sec in dataclasses.fields(C.Config)
                  for f in dataclasses.fields(getattr(C.Config(), sec.name)) if str(f.type).startswith("str")}
    assert str_fields == set(C.CHOICES) | set(C.FREE_FORM_FIELDS)
    assert not set(C.CHOICES) & set(C.FREE_FORM_FIELDS)


@pytest.mark.parametrize("key", sorted(C.CHOICES))
def test_enumerated_option_accepts_its_values_and_rejects_others(key, tmp_path):
    sec, name = key.split(".")
    default = getattr(getattr(C.Config(), sec), name)
    assert default in C.CHOICES[key]
    for v in _allowed_examples(key):
        assert getattr(getattr(C.load_config(None, [f"{key}={v}"]), sec), name) == v
    allowed = re.escape(", ".join(C.CHOICES[key]))
    # from overrides
    with pytest.raises(ValueError, match=rf"overrides: {re.escape(key)}='bogus'.*allowed: {allowed}$"):
        C.load_config(None, [f"{key}=bogus"])
    # from a config file: the message names the file
    path = tmp_path / "c.yaml"
    path.write_text(f"{sec}:\n  {name}: Bogus2\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}: {re.escape(key)}='Bogus2'.*allowed: {allowed}"):
        C.load_config(path)
    # from a stored dict (a checkpoint's config) and through replace()
    with pytest.raises(ValueError, match=re.escape(key)):
        C.config_from_dict({sec: {name: "x"}}, source="ckpt")
    with pytest.raises(ValueError, match=re.escape(key)):
        C.replace(C.Config(), **{sec: {name: "x"}})


def test_the_issue_cases_no_longer_fall_back():
    """Formerly anything but `constant` meant cosine and anything but `tensorboard` meant csv."""
    with pytest.raises(ValueError, match="optim.schedule='linear'.*cosine, constant"):
        C.load_config(None, ["optim.schedule=linear"])
    with pytest.raises(ValueError, match="train.metrics='tb'.*csv, tensorboard"):
        C.load_config(None, ["train.metrics=tb"])
    with pytest.raises(ValueError, match="optim.optimizer='AdamW'"):  # values are exact (lower case)
        C.load_config(None, ["optim.optimizer=AdamW"])
    for bad in ("cuda:", "cuda:x", "mps", "gpu"):
        with pytest.raises(ValueError, match="train.device"):
            C.load_config(None, [f"train.device={bad}"])


def test_choices_agree_with_the_modules_that_use_them():
    from symnet import labels
    from symnet.cli import build_parser
    from symnet.encoding import SCHEMES

    assert C.CHOICES["data.label_mode"] == tuple(labels.LABEL_MODES)
    assert C.CHOICES["data.scheme"] == tuple(SCHEMES)
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    assert tuple(next(a for a in sub["labels"]._actions if a.dest == "label_mode").choices) == C.CHOICES["data.label_mode"]
    assert tuple(next(a for a in sub["encode"]._actions if a.dest == "scheme").choices) == C.CHOICES["data.scheme"]


@pytest.mark.parametrize("name", ["cpu_small", "tless_pbr"])
def test_shipped_configs_are_valid(name):
    cfg = C.load_config(name)
    C.validate_config(cfg)
    assert C.config_from_dict(cfg.to_dict()) == cfg
