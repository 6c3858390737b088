"""The typed config tree: paper defaults, TOML file, CLI overrides, clear errors; the CLI helper
every process entry uses."""
from __future__ import annotations

import importlib

import pytest

from rpf.common.cli import EXIT_BAD_CONFIG, config_error, config_parser, parse_config
from rpf.common.config import ALGOS, ConfigError, load_config, save_config


def test_defaults_are_the_papers():
    c = load_config()
    assert (c.agent.n_members, c.agent.prior_scale, c.replay.p_add, c.agent.gamma) == (10, 50.0, 0.5, 0.99)
    assert (c.replay.learning_starts, c.replay.capacity, c.agent.lr, c.agent.batch_size) == (50_000, 500_000, 5e-4, 32)
    assert (c.agent.target_update_period, c.agent.huber_delta, c.learner.total_transitions) == (20_000, 10.0, 5_000_000)
    assert c.agent.k == 10 and c.agent.beta == 50.0


def test_an_ensemble_without_a_prior_is_a_valid_config():
    """beta = 0 (bootstrapped DQN ensemble, the prior-scale ablation's arm) is accepted."""
    assert load_config(overrides=["agent.prior_scale=0"]).agent.beta == 0.0


def test_dqn_means_one_member_no_prior():
    c = load_config(overrides=["agent.algo=dqn"])
    assert c.agent.k == 1 and c.agent.beta == 0.0


def test_file_then_overrides_and_round_trip(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('run_dir = "x"\n[agent]\nlr = 0.001\nn_members = 4\n[transport]\nconnect = ["tcp/127.0.0.1:1"]\n')
    c = load_config(f, ["agent.n_members=6", "replay.prefault=false"])
    assert (c.run_dir, c.agent.lr, c.agent.n_members, c.replay.prefault) == ("x", 0.001, 6, False)
    assert c.transport.connect == ["tcp/127.0.0.1:1"]
    out = tmp_path / "resolved.toml"
    save_config(c, out)
    assert load_config(out) == c


@pytest.mark.parametrize("override, needle", [
    ("agent.lr=fast", "agent.lr"), ("agent.nope=1", "agent.nope"), ("agent.n_members=2.5", "agent.n_members"),
    ("replay.prefault=maybe", "replay.prefault"), ("agent.algo=ppo", "agent.algo"), ("novalue", "novalue"),
    ("replay.p_add=0", "replay.p_add"), ("agent=3", "agent"),
    ("seed=-1", "seed must be"),
    ("agent.prior_scale=-1", "agent.prior_scale must be"), ("agent.prior_scale=nan", "agent.prior_scale must be"),
    ("agent.gamma=1.0", "agent.gamma must be"), ("agent.lr=0", "agent.lr must be"),
    ("agent.batch_size=0", "agent.batch_size must be"), ("agent.huber_delta=inf", "agent.huber_delta must be"),
    ("agent.target_update_period=0", "agent.target_update_period must be"),
    ("agent.eps_end=1.5", "agent.eps_end must be"), ("agent.c_v_min=-0.1", "agent.c_v_min must be"),
])
def test_bad_overrides_name_the_key(override, needle):
    with pytest.raises(ConfigError, match=needle):
        load_config(overrides=[override])


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_cli_helper_shorthands_and_bad_config(capsys):
    parser = config_parser("rpf-x", "test")
    parser.add_argument("--algo", choices=ALGOS)
    args, cfg = parse_config(parser, ["--algo", "dqn", "--set", "agent.algo=rpf"],
                             lambda a: [f"agent.algo={a.algo}"] if a.algo else [])
    assert args.algo == "dqn" and cfg.agent.algo == "dqn"               # the shorthand goes last
    args, cfg = parse_config(parser, ["--set", "agent.lr=fast"])
    assert cfg is None and "rpf-x: bad config:" in capsys.readouterr().err
    assert config_error(parser, ConfigError("replay.x is wrong")) == EXIT_BAD_CONFIG == 2
    assert "rpf-x: bad config: replay.x is wrong" in capsys.readouterr().err


@pytest.mark.parametrize("module, prog", [("rpf.deploy.launcher", "rpf-train"),
                                          ("rpf.learner.learner_worker", "rpf-learner"),
                                          ("rpf.replay.service", "rpf-replay")])
def test_each_entry_answers_help_without_starting(module, prog, capsys):
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and f"usage: {prog}" in capsys.readouterr().out


def test_run_id_is_checked():
    assert load_config(None, ["run_id=a1-B_2"]).run_id == "a1-B_2"
    for bad in ("a b", "x" * 65, "ü"):
        with pytest.raises(ConfigError, match="run_id"):
            load_config(None, [f"run_id={bad}"])
