"""The one range checker (config.Bound) behind TrainConfig, the generated train flags and checkpoint metadata."""

import re
from dataclasses import fields, replace

import pytest

from calm_viz.cli import build_parser
from calm_viz.config import BUDGETS, LAM, SEED, Bound, TrainConfig, check_type, digit_count, get_budget, plain


@pytest.mark.parametrize("bound, good, bad, message", [
    (Bound(int, 1, 10), [1, 10], [0, 11, 2.0, True, "3"], "x must be an integer in 1..10"),
    (Bound(int, 0), [0, 10 ** 9], [-1, None], "x must be an integer >= 0"),
    (Bound(float, 0.0, 1.0, lo_open=True), [1e-9, 1, 1.0], [0.0, 1.0001, float("nan")], "x must be a finite number in (0, 1]"),
    (Bound(float, 0.0, lo_open=True), [1e-12, 1e300], [0, -1.0, float("inf")], "x must be a finite number > 0"),
    (Bound(float, 0.0, 5.0), [0, 5], [-0.1, 5.1, float("-inf")], "x must be a finite number in 0..5"),
    (Bound(bool), [True, False], [0, 1, "true"], "x must be true or false"),
    (Bound(str, choices=("a", "b")), ["a", "b"], ["c", 1], "x must be one of a, b"),
])
def test_bound_accepts_its_range_and_names_field_and_range_otherwise(bound, good, bad, message):
    for v in good:
        assert bound.check("x", v) == v
    for v in bad:
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("..", r"\.\.")):
            bound.check("x", v)


def test_bound_parses_text_and_shows_huge_numbers_by_length():
    assert Bound(int, 1, 10).parse("--n", " 7 ") == 7
    assert Bound(float, 0.0).parse("--lr", "1e-3") == 1e-3
    assert Bound(bool).parse("--b", "Yes") is True and Bound(bool).parse("--b", "off") is False
    with pytest.raises(ValueError, match="--n must be an integer in 1..10, got '7.5'"):
        Bound(int, 1, 10).parse("--n", "7.5")
    with pytest.raises(ValueError, match="got a 400-digit number"):
        Bound(int, 1, 10).parse("--n", "9" * 400)
    with pytest.raises(ValueError, match="--b must be true or false"):
        Bound(bool).parse("--b", "maybe")


def test_every_field_is_checked_by_its_bound():
    """Each field rejects a value outside its bound, with the field's name: a field left out of the
    check (or a bound loosened to accept anything) fails here."""
    for f in fields(TrainConfig):
        bound = f.metadata["bound"]
        if bound.kind is str and not bound.choices:
            bad = 3
        elif bound.choices:
            bad = "not-a-choice"
        elif bound.kind is bool:
            bad = 1
        elif bound.lo is not None:
            bad = bound.lo - 1 if not bound.lo_open else bound.lo
        else:
            bad = float("nan")
        with pytest.raises(ValueError, match=f"TrainConfig.{f.name} must be"):
            replace(TrainConfig(), **{f.name: bad})


def test_cross_field_rules_and_unknown_fields():
    with pytest.raises(ValueError, match="TrainConfig.val_horizon must be >= 4 x horizon"):
        get_budget("fast", horizon=200)
    with pytest.raises(ValueError, match="TrainConfig.minibatches must not exceed"):
        get_budget("tiny", n_envs=1, horizon=2, val_horizon=8, minibatches=3)
    with pytest.raises(ValueError, match="unknown TrainConfig field 'learning_rate'"):
        get_budget("fast", learning_rate=1.0)
    assert get_budget("tiny", lr=1).lr == 1.0 and isinstance(get_budget("tiny", lr=1).lr, float)


def test_train_flags_are_generated_from_every_field():
    """Every hyperparameter has a flag that parses to the field's type, with the field's doc and range
    in its help; the flag's error is the bound's."""
    parser = build_parser()
    train = parser._subparsers._group_actions[0].choices["train"]
    actions = {a.dest: a for a in train._actions}
    for name, bound, doc in TrainConfig.knobs():
        assert name in actions, name
        assert doc in actions[name].help and bound.describe() in actions[name].help
    args = parser.parse_args(["train", "--scenario", "vdp-2mode", "--out", "x", "--gae-lambda", "0.5",
                              "--est-sample", "yes", "--hidden", "16", "--est-inputs", "bounded"])
    assert (args.gae_lambda, args.est_sample, args.hidden, args.est_inputs) == (0.5, True, 16, "bounded")
    from calm_viz.cli.train import _train_config
    cfg = _train_config(args)
    assert cfg == replace(BUDGETS["fast"], gae_lambda=0.5, est_sample=True, hidden=16, est_inputs="bounded")


@pytest.mark.parametrize("flag, value, message", [
    ("--hidden", "5000", "--hidden must be an integer in 1..4096"),
    ("--gamma", "0", "--gamma must be a finite number in (0, 1]"),
    ("--est-inputs", "xhat", "--est-inputs must be one of auto, age, paper, bounded"),
    ("--est-sample", "2", "--est-sample must be true or false"),
    ("--lr", "nan", "--lr must be a finite number > 0"),
])
def test_bad_hyperparameter_flags_name_the_flag_and_range(flag, value, message, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["train", "--scenario", "vdp-2mode", "--out", "x", flag, value])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_checkpoint_limits_are_the_training_bounds():
    """A network the trainer may build is one a checkpoint may hold, and no larger."""
    from calm_viz.checkpoint import LIMITS
    hidden = {f.name: f.metadata["bound"] for f in fields(TrainConfig)}
    assert LIMITS["hidden"] == hidden["hidden"] and LIMITS["layers"] == hidden["layers"]


def test_bound_takes_numpy_and_torch_scalars_as_the_numbers_they_hold():
    import numpy as np
    import torch
    episodes = Bound(int, 1, 10)
    for value in (np.int64(8), np.int32(8), np.uint8(8), torch.tensor(8), np.array(8), torch.tensor(8, dtype=torch.int16)):
        out = episodes.check("episodes", value)
        assert out == 8 and type(out) is int, value
    unit = Bound(float, 0.0, 1.0)
    for value in (np.float32(0.5), np.float64(0.5), torch.tensor(0.5), np.int64(1)):
        out = unit.check("x", value)
        assert out == value and type(out) is float, value
    assert SEED.check("seed", np.uint32(2 ** 32 - 1)) == 2 ** 32 - 1
    for value, shown in ((np.True_, "True"), (torch.tensor(True), "True"), (np.array([8]), "array([8])"),
                         (torch.tensor([8]), "tensor([8])"), (np.float64(8.0), "8.0"), (np.float32("nan"), "nan")):
        with pytest.raises(ValueError, match=rf"episodes must be an integer in 1\.\.10, got {re.escape(shown)}"):
            episodes.check("episodes", value)
    assert Bound(str).check("s", np.str_("a")) == "a" and plain(np.str_("a")) == "a"
    with pytest.raises(ValueError, match=r"^x must be an integer in 1\.\.10, got array\(\[\[0\], \[0\]\]\)$"):
        episodes.check("x", np.zeros((2, 1), int))  # numpy's repr spans lines: the message does not


def test_bound_names_the_field_for_integers_beyond_float64_and_beyond_str():
    for value in (10 ** 400, 10 ** 5000, -10 ** 400):
        for bound in (LAM, Bound(int, 0, 10)):
            with pytest.raises(ValueError, match=rf"lam must be .*, got a {digit_count(value)}-digit number"):
                bound.check("lam", value)
    assert [digit_count(n) for n in (0, 9, 10, 10 ** 400 - 1, 10 ** 400, -10 ** 39)] == [1, 1, 2, 400, 401, 40]


def test_minus_zero_is_zero():
    import math
    assert math.copysign(1.0, LAM.check("lam", -0.0)) == 1.0 and math.copysign(1.0, LAM.parse("lam", "-0")) == 1.0


def test_check_type_names_the_argument():
    assert check_type("x", 3, int) == 3
    with pytest.raises(TypeError, match="noise must be a GaussianMixture, got NoneType"):
        from calm_viz.noise import GaussianMixture
        check_type("noise", None, GaussianMixture)
