"""``scripts/refit_conditioned.py``'s arguments and records (its stages are the trainer's, tested in
test_conditioned.py)."""

import importlib.util
import re
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "refit_conditioned.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("refit_conditioned", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_set_takes_conditioned_config_fields_by_their_kinds_and_names_a_bad_one(script, capsys):
    opts = script.build_parser().parse_args(["--tables-only", "--set", "table_seed=2", "tracking-4mode-conditioned",
                                             "--set", "table_settings=600"])
    assert dict(opts.fields) == {"table_seed": 2, "table_settings": 600}
    assert (opts.only, opts.names, opts.save_candidates) == ("tables", ["tracking-4mode-conditioned"], None)
    for argv, message in ((["--set", "seed=2"], r"FIELD a ConditionedConfig field \(.*table_seed.*\); got 'seed=2'"),
                          (["--set"], "expected one argument"),
                          (["--set", "table_seed=two"], r"ConditionedConfig.table_seed must be an integer in 0\.\.\d+, got 'two'"),
                          (["--gate-only", "--tables-only"], "not allowed with argument --gate-only"),
                          (["--save-candidates"], "--save-candidates: expected one argument")):
        with pytest.raises(SystemExit) as exit_:
            script.build_parser().parse_args(argv)
        assert exit_.value.code == 2 and re.search(message, capsys.readouterr().err), argv


def test_set_rejects_an_out_of_range_value_before_any_pair_is_loaded(script, capsys, monkeypatch):
    from calm_viz import pretrained
    monkeypatch.setattr(pretrained, "load_index", lambda: pytest.fail("the index was read before the arguments were checked"))
    with pytest.raises(SystemExit) as exit_:
        script.main(["--set", "table_seed=-1", "--tables-only"])
    assert exit_.value.code == 2 and "ConditionedConfig.table_seed" in capsys.readouterr().err


def test_an_unknown_pair_is_named_with_the_index(script, capsys):
    with pytest.raises(SystemExit) as exit_:
        script.main(["--gate-only", "no-such-pair"])
    assert exit_.value.code == 2 and "no conditioned pair named no-such-pair in" in capsys.readouterr().err


def test_a_stage_run_again_keeps_its_earlier_runs_on_record(script):
    meta = {"table_refit": {"seed": 0, "kept": True}, "gate_refit": {"kept": False}}
    first = script.with_earlier(meta, {"table_refit": {"seed": 2, "kept": False}})
    assert first == {"table_refit": {"seed": 2, "kept": False, "earlier": [{"seed": 0, "kept": True}]}}
    second = script.with_earlier({**meta, **first}, {"table_refit": {"seed": 3, "kept": True}})
    assert second["table_refit"]["earlier"] == [{"seed": 0, "kept": True}, {"seed": 2, "kept": False}]
    fresh = script.with_earlier({}, {"gate_refit": {"kept": True}})  # nothing earlier: the record as it came
    assert fresh == {"gate_refit": {"kept": True}}


def test_each_stage_only_flag_turns_every_other_finishing_stage_off(script):
    from calm_viz.config import ConditionedConfig
    stages = {"refit_rounds", "calibrate_episodes", "table_settings", "gate_rounds"}
    kept = {"gate": "gate_rounds", "tables": "table_settings"}
    for only, fields in script.ONLY.items():
        cfg = ConditionedConfig(**fields)
        assert set(fields) == stages - {kept[only]} and all(getattr(cfg, f) == 0 for f in fields)
        assert getattr(cfg, kept[only]) > 0
