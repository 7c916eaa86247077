"""symnet.config: every enumerated option is validated in one place when a config is built
(file, overrides, checkpoint dict); an unknown value is a ValueError naming the key, the value
and the allowed values; nothing falls back silently."""

from __future__ import annotations

import re
import typing

import pytest

from symnet import config as C


def _allowed_examples(key: str) -> list[str]:
    return [("cuda:1" if v == "cuda:N" else v) for v in C.CHOICES[key]]


# values valid only with other options (validate_config's cross-checks)
_COMPANIONS = {("loss.code_loss", "ce"): ["model.code_cells=true", "model.bits=4"]}


def _field_hints() -> dict[str, object]:
    return {f"{sec}.{name}": hint for sec, cls in typing.get_type_hints(C.Config).items()
            for name, hint in typing.get_type_hints(cls).items()}


def test_every_str_field_is_enumerated_or_declared_free_form():
    """A new str field must be a Literal (and so validated) or declared free-form before this passes."""
    hints = _field_hints()
    str_fields = {k for k, h in hints.items() if h in (str, str | None)}
    assert str_fields == set(C.FREE_FORM_FIELDS)
    assert not set(C.CHOICES) & set(C.FREE_FORM_FIELDS)


def test_choices_are_the_literal_annotations():
    """One home for the allowed values: CHOICES is read off the Literal annotations."""
    literal = {k: typing.get_args(h) for k, h in _field_hints().items() if typing.get_origin(h) is typing.Literal}
    assert C.CHOICES == literal and len(literal) == 17  # 12 before train.schedule_span, 13 before model.norm, 14 before loss.mask_loss, 15 before loss.depth_loss, 16 before loss.cpr_gt_maps_region
    assert literal["train.schedule_span"] == ("steps", "minutes")
    assert literal["loss.mask_loss"] == ("l1", "bce")


@pytest.mark.parametrize("key", sorted(C.CHOICES))
def test_a_section_built_in_python_is_checked_too(key):
    sec, name = key.split(".")
    cls = type(getattr(C.Config(), sec))
    allowed = re.escape(", ".join(C.CHOICES[key]))
    with pytest.raises(ValueError, match=rf"{cls.__name__}: {re.escape(key)}='bogus'.*allowed: {allowed}$"):
        cls(**{name: "bogus"})
    assert getattr(cls(**{name: _allowed_examples(key)[-1]}), name) == _allowed_examples(key)[-1]


def test_values_are_coerced_from_the_annotations():
    cfg = C.load_config(None, ["model.bits=12", "model.dilated=yes", "data.obj_ids=1,2", "data.dzi_scale=1",
                               "train.max_minutes=null", "data.code_dir=7", "train.precision=bf16"])
    assert cfg.model.bits == 12 and cfg.model.dilated is True and cfg.data.obj_ids == [1, 2]
    assert cfg.data.dzi_scale == 1.0 and isinstance(cfg.data.dzi_scale, float)
    assert cfg.train.max_minutes is None and cfg.data.code_dir == "7" and cfg.train.precision == "bf16"
    for bad, msg in (("model.bits=8.0", "model.bits: expected an integer, got 8.0"),
                     ("model.bits=true", "model.bits: expected an integer"),
                     ("model.dilated=maybe", "model.dilated: expected true/false"),
                     ("data.obj_ids=[a]", "data.obj_ids: expected a list of integers"),
                     ("data.dzi_scale=abc", "data.dzi_scale: expected a number"),
                     ("optim.lr=true", "optim.lr: expected a number, got True"),  # was lr 1.0
                     ("data.obj_ids=[1.5]", "data.obj_ids: expected a list of integers"),  # was [1]
                     ("data.obj_ids=[true]", "data.obj_ids: expected a list of integers"),  # was [1]
                     ("model.bits=", r"model.bits: null is not allowed \(expected int\)"),
                     ("train.precision=", r"train.precision: null is not allowed \(expected one of fp32, bf16, fp16\)")):
        with pytest.raises(ValueError, match=msg):
            C.load_config(None, [bad])


def test_modules_trust_the_config_and_take_every_allowed_value():
    """train's optimiser and schedule accept exactly the Literal values (no case folding, no
    fallback); lr_lambda_factory, which takes a plain str, raises with config's message."""
    import torch

    from symnet.train import _optimizer, lr_lambda_factory

    params = [torch.nn.Parameter(torch.zeros(1))]
    kinds = {v: type(_optimizer(C.replace(C.Config(), optim={"optimizer": v}), params)).__name__
             for v in C.CHOICES["optim.optimizer"]}
    assert kinds == {"adamw": "AdamW", "adam": "Adam", "sgd": "SGD"}
    assert lr_lambda_factory(0, 10, "constant")(5) == 1.0 and lr_lambda_factory(0, 10, "cosine")(10) == 0.0
    with pytest.raises(ValueError, match="optim.schedule='linear'.*allowed: cosine, constant"):
        lr_lambda_factory(0, 10, "linear")


@pytest.mark.parametrize("key", sorted(C.CHOICES))
def test_enumerated_option_accepts_its_values_and_rejects_others(key, tmp_path):
    sec, name = key.split(".")
    default = getattr(getattr(C.Config(), sec), name)
    assert default in C.CHOICES[key]
    for v in _allowed_examples(key):
        overrides = [f"{key}={v}", *_COMPANIONS.get((key, v), [])]
        assert getattr(getattr(C.load_config(None, overrides), sec), name) == v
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


def test_deep_supervision_needs_both_its_heads_and_its_weight():
    assert C.load_config(None, ["model.deep_heads=true", "loss.deep_weight=1"]).model.deep_heads is True
    with pytest.raises(ValueError, match=r"loss.deep_weight = 1.0 needs model.deep_heads=true"):
        C.load_config(None, ["loss.deep_weight=1"])
    with pytest.raises(ValueError, match=r"model.deep_heads=true needs loss.deep_weight > 0 \(got 0.0\)"):
        C.load_config(None, ["model.deep_heads=true"])


def test_cell_cross_entropy_needs_the_cell_head_and_no_bit_weighting():
    cfg = C.load_config(None, ["model.code_cells=true", "model.bits=4", "loss.code_loss=ce"])
    assert cfg.model.code_cells and cfg.loss.code_loss == "ce"
    with pytest.raises(ValueError, match=r"overrides: loss.code_loss = 'ce' needs model.code_cells=true"):
        C.load_config(None, ["loss.code_loss=ce"])
    with pytest.raises(ValueError, match=r"loss.bit_weighting weighs bits"):
        C.load_config(None, ["model.code_cells=true", "model.bits=4", "loss.code_loss=ce", "loss.bit_weighting=true"])
    with pytest.raises(ValueError, match=r"model.code_cells needs model.bits <= 8 .*got 16"):
        C.load_config(None, ["model.code_cells=true"])


def test_a_key_given_twice_in_a_config_file_is_an_error(tmp_path):
    """PyYAML keeps the last of two equal keys; a config file with one is refused, naming the
    file, the key and both lines (a section given twice too)."""
    path = tmp_path / "twice.yaml"
    path.write_text("model:\n  bits: 4\n  deep_heads: true\n  bits: 8\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}: not valid YAML.*'bits' given twice \(lines 2 and 4\)"):
        C.load_config(path)
    path.write_text("train:\n  seed: 1\ntrain:\n  seed: 2\n")
    with pytest.raises(ValueError, match="'train' given twice"):
        C.load_config(path)
    # the shipped configs have no repeated key
    for name in ("cpu_small", "tless_pbr"):
        assert C.load_config(name).model.bits > 0


@pytest.mark.parametrize("override, message", [
    ("train.batch_size=0", "train.batch_size must be a finite number > 0"),
    ("optim.lr=nan", "optim.lr must be a finite number > 0"),
    ("optim.lr=-1", "optim.lr must be a finite number > 0"),
    ("data.num_workers=-1", "data.num_workers must be a finite number >= 0"),
    ("train.max_minutes=-1", "train.max_minutes must be a finite number >= 0"),
    ("data.dzi_scale=-1", "data.dzi_scale must be a finite number >= 0"),
    ("loss.hidden_part_px=-2", "loss.hidden_part_px must be a finite number >= 0"),
    ("model.cpr_strides=0", r"model.cpr_strides must be 1, 2 or 3 .*got 0"),
    ("model.cpr_strides=4", r"model.cpr_strides must be 1, 2 or 3 .*got 4"),
    # each of these was accepted: a negative or NaN loss weight trained on, a probability of 5 acted as 1,
    # a visibility floor of 2 left no sample, a zero width built an empty layer
    ("loss.rot_weight=-1", "loss.rot_weight must be a finite number >= 0"),
    ("loss.mask_weight=nan", "loss.mask_weight must be a finite number >= 0"),
    ("loss.code_weight=inf", "loss.code_weight must be a finite number >= 0"),
    ("data.visib_fract_min=2", r"data.visib_fract_min must be a probability in \[0, 1\]"),
    ("data.aug_brightness_p=5", r"data.aug_brightness_p must be a probability in \[0, 1\]"),
    ("data.occlusion_aug=-0.1", r"data.occlusion_aug must be a probability in \[0, 1\]"),
    ("loss.sym_disc_step=0", "loss.sym_disc_step must be a finite number > 0"),
    ("model.decoder_channels=0", "model.decoder_channels must be a finite number > 0"),
    ("model.input_size=0", "model.input_size must be a finite number > 0"),
    ("train.val_crops=-5", "train.val_crops must be a finite number >= 0"),
    ("data.pre_render=-3", "data.pre_render must be a finite number >= 0"),
    ("data.aug_noise_std=-1", "data.aug_noise_std must be a finite number >= 0"),
    ("data.aug_blur_sigma_max=0.1", r"data.aug_blur_sigma_max must be >= data.aug_blur_sigma_min"),
    # was accepted, then failed inside numpy's SeedSequence without naming the key
    ("train.seed=-1", "train.seed must be a finite number >= 0"),
])
def test_numeric_options_out_of_range_are_refused_by_key(override, message):
    with pytest.raises(ValueError, match="overrides: " + message):
        C.load_config("cpu_small", [override])
