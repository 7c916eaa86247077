"""symnet.cli: option values the library would take unchecked are refused by argparse, naming the
option (exit status 2, the usage line), before any work starts."""

from __future__ import annotations

import pytest

from symnet.cli import parse_args


@pytest.mark.parametrize("argv, option, expected", [
    # a negative seed reached numpy's default_rng / SeedSequence ("expected non-negative integer")
    (["synth", "out", "--seed", "-1"], "--seed", "a seed (an integer >= 0)"),
    (["encode", "ds", "--seed", "-3"], "--seed", "a seed (an integer >= 0)"),
    (["train", "ds", "--out", "run", "--seed", "-1"], "--seed", "a seed (an integer >= 0)"),
    (["predict", "ckpt", "--dataset", "ds", "--gt-boxes", "--box-noise", "0.1", "--box-seed", "-2",
      "--out", "r.csv"], "--box-seed", "a seed (an integer >= 0)"),
    (["demo", "--seed", "-4"], "--seed", "a seed (an integer >= 0)"),
    # train's max_steps replaced the validated config's train.max_steps unchecked
    (["train", "ds", "--out", "run", "--max-steps", "0"], "--max-steps", "a number of steps (an integer >= 1)"),
    (["train", "ds", "--out", "run", "--max-steps", "-5"], "--max-steps", "a number of steps (an integer >= 1)"),
    (["train", "ds", "--out", "run", "--max-steps", "1.5"], "--max-steps", "a number of steps (an integer >= 1)"),
    # an empty id list selected no object: encode wrote an empty summary.json, viz no picture
    (["encode", "ds", "--objects", ""], "--objects", "comma-separated object ids (at least one)"),
    (["viz", "code", "ds", "--out", "v", "--objects", ","], "--objects", "comma-separated object ids (at least one)"),
])
def test_out_of_range_option_is_an_argparse_error_naming_it(argv, option, expected, capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"error: argument {option}: expected {expected}, got '{argv[argv.index(option) + 1]}'" in err


def test_in_range_seeds_and_steps_parse():
    a = parse_args(["train", "ds", "--out", "run", "--seed", "0", "--max-steps", "1"])
    assert (a.seed, a.max_steps) == (0, 1)
    assert parse_args(["synth", "out", "--seed", "7"]).seed == 7
    assert parse_args(["demo"]).seed == 0
