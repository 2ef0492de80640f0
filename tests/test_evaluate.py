"""The evaluation command on the tiny catch run of test_train.py, its bad inputs, and the config
read back from config.json."""

from __future__ import annotations

import json
import shutil

import pytest
from test_train import (
    TINY_STEPS,
    error_line,
    run_cli,
    snapshot,
    tiny_run,
)

from twister_jax import config as configs
from twister_jax import evaluate
from twister_jax.config import TrainConfig
from twister_jax.train import config_to_dict

pytestmark = pytest.mark.xdist_group("catch-runs")  # with test_train.py's tiny run


@pytest.fixture
def logdir(tmp_path_factory, tmp_path):
    """A copy of the session's tiny run, so that evaluations write into a directory of their own."""
    copy = tmp_path / "run"
    shutil.copytree(tiny_run(tmp_path_factory), copy)
    return copy


def test_cli_evaluates_the_latest_checkpoint(logdir, session_compilation_cache):
    proc = run_cli("evaluate", ["--logdir", str(logdir), "--episodes", "3", "--envs", "1"],
                   session_compilation_cache)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    result = json.loads((logdir / "evaluate.json").read_text())
    assert result["env"] == "builtin:catch" and result["agent_steps"] == TINY_STEPS
    assert result["episodes"] == 3 and len(result["returns"]) == 3
    assert all(r in (-1.0, 1.0) for r in result["returns"])
    assert result["return_mean"] == pytest.approx(sum(result["returns"]) / 3)
    assert f"return {result['return_mean']:.2f} +- {result['return_std']:.2f} over 3 episodes" \
        in proc.stdout
    assert result["video"] == f"videos/evaluate_{TINY_STEPS}.gif"
    assert (logdir / result["video"]).stat().st_size > 0


def test_same_seed_same_returns_and_no_video(logdir, capsys):
    args = ["--logdir", str(logdir), "--episodes", "6", "--envs", "1", "--seed", "3"]
    results = []
    for _ in range(2):
        assert evaluate.main([*args, "--no-video"]) == 0
        results.append(json.loads((logdir / "evaluate.json").read_text()))
    assert results[0] == results[1] and results[0]["seed"] == 3
    assert "video" not in results[0] and not (logdir / "videos").exists()
    assert "human_normalized" not in results[0]  # Atari only
    assert capsys.readouterr().err == ""


def test_help_explains_every_flag(capsys):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.parse_args(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--logdir", "--episodes", "--envs", "--seed", "--video", "--no-video"):
        assert flag in text
    assert text.count("default") >= 4


def _no_checkpoints(logdir):
    shutil.rmtree(logdir / "checkpoints")


def _garbage_config(logdir):
    (logdir / "config.json").write_bytes(b"\x00{not json")


def _unknown_key(logdir):
    config = json.loads((logdir / "config.json").read_text())
    config["agent"]["model"]["colour"] = "red"
    (logdir / "config.json").write_text(json.dumps(config))


def _other_shape(logdir):
    config = json.loads((logdir / "config.json").read_text())
    config["agent"]["model"]["num_bins"] = 101
    (logdir / "config.json").write_text(json.dumps(config))


BAD_INPUTS = {
    "missing logdir": (None, ["--logdir", "{logdir}/nowhere"], "no run directory"),
    "no checkpoint": (_no_checkpoints, ["--logdir", "{logdir}"], "no checkpoint in"),
    "no config": (lambda d: (d / "config.json").unlink(), ["--logdir", "{logdir}"],
                  "cannot read"),
    "unreadable config": (_garbage_config, ["--logdir", "{logdir}"], "is not JSON"),
    "unknown config key": (_unknown_key, ["--logdir", "{logdir}"],
                           "unknown key 'agent.model.colour'"),
    "checkpoint of another shape": (_other_shape, ["--logdir", "{logdir}"],
                                    "does not match"),
    "bad flag value": (None, ["--logdir", "{logdir}", "--episodes", "abc"],
                       "argument --episodes: invalid int value: 'abc'"),
    "zero episodes": (None, ["--logdir", "{logdir}", "--episodes", "0"], "at least 1"),
    "unknown flag": (None, ["--logdir", "{logdir}", "--steps", "3"], "unrecognized arguments"),
    "no --logdir": (None, [], "--logdir"),
}


@pytest.mark.parametrize("damage, args, expected", BAD_INPUTS.values(), ids=BAD_INPUTS.keys())
def test_bad_input_is_refused_untouched(logdir, capsys, damage, args, expected):
    if damage is not None:
        damage(logdir)
    before = snapshot(logdir)
    capsys.readouterr()
    assert evaluate.main([a.format(logdir=logdir) for a in args]) == 2
    assert expected in error_line(capsys.readouterr().err)
    assert snapshot(logdir) == before


def test_cli_refuses_with_exit_code_2(tmp_path, session_compilation_cache):
    proc = run_cli("evaluate", ["--logdir", str(tmp_path / "nowhere")], session_compilation_cache)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "no run directory" in error_line(proc.stderr)


@pytest.mark.parametrize("env", ["atari:pong", "dmc:walker_run", "builtin:catch"])
@pytest.mark.parametrize("preset", sorted(configs.PRESETS))
def test_config_round_trips_through_json(env, preset):
    cfg = configs.PRESETS[preset](env)
    data = json.loads(json.dumps(config_to_dict(cfg)))
    assert isinstance(data["agent"]["model"]["encoder_channels"], list)
    assert evaluate.config_from_dict(TrainConfig, data) == cfg


@pytest.mark.parametrize("path, value, expected", [
    (("agent", "model", "encoder_channels"), [8, "16"], "'agent.model.encoder_channels'"),
    (("agent", "loss", "crop_scale"), [0.25], "should have 2 items"),
    (("agent", "model", "width"), 64.5, "'agent.model.width' should be int"),
    (("agent", "model", "width"), True, "'agent.model.width' should be int"),
    (("agent", "loss", "cpc_weighting"), "cubic", "not one of 'geometric', 'uniform'"),
    (("agent", "optim"), 3, "'agent.optim' should be an object"),
])
def test_config_from_dict_names_a_malformed_key(path, value, expected):
    data = config_to_dict(configs.debug())
    *parents, name = path
    node = data
    for key in parents:
        node = node[key]
    node[name] = value
    with pytest.raises(ValueError, match=expected.replace("(", r"\(")):
        evaluate.config_from_dict(TrainConfig, data)
    del node[name]
    with pytest.raises(ValueError, match=f"missing key '{'.'.join(path)}'"):
        evaluate.config_from_dict(TrainConfig, data)
