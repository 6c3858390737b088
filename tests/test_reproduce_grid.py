"""rpf-reproduce's plan, without running anything: the order of the grid, which run goes first when
a grid is run again, and the ports a second run at once gets."""
from __future__ import annotations

import pytest

from rpf.common.config import ConfigError, load_config, save_config
from rpf.deploy.reproduce import build_parser, grid, main, pending, shift_port, train_argv


def _sets(argv: list[str]) -> dict[str, str]:
    return dict(argv[i + 1].split("=", 1) for i, a in enumerate(argv) if a == "--set")


def test_the_grid_is_seed_major_so_both_algorithms_of_seed_0_come_first(tmp_path):
    names = [r.name for r in grid(tmp_path, ["rpf", "dqn"], [0, 1])]
    assert names == ["rpf_seed0", "dqn_seed0", "rpf_seed1", "dqn_seed1"]
    arms = grid(tmp_path, ["rpf"], [0, 1], [("a", ("replay.p_add=1.0",)), ("b", ())])
    assert [r.name for r in arms] == ["rpf_seed0_a", "rpf_seed1_a", "rpf_seed0_b", "rpf_seed1_b"]


def test_started_runs_go_on_before_new_ones_and_finished_runs_are_left_out(tmp_path):
    cfg = load_config(None, ["learner.total_transitions=1000"])
    runs = grid(tmp_path, ["rpf", "dqn"], [0, 1])
    by_name = {r.name: r for r in runs}
    for name in ("rpf_seed1", "dqn_seed0"):                  # started: a run directory with its config
        by_name[name].dir.root.mkdir(parents=True)
        save_config(cfg, by_name[name].dir.config)
    done = by_name["dqn_seed0"].dir
    done.checkpoints.mkdir(parents=True)
    done.checkpoint(1000).write_bytes(b"")                  # reached its total
    assert [r.name for r in pending(runs, cfg)] == ["rpf_seed1", "rpf_seed0", "dqn_seed1"]


def test_a_second_run_at_once_listens_on_the_configured_ports_plus_ten(tmp_path):
    base = load_config(None, ["transport.replay_listen=tcp/127.0.0.1:8100,tcp/[::1]:8101",
                              "transport.learner_listen=tcp/127.0.0.1:8200", "metrics.base_port=9000"])
    r = grid(tmp_path, ["dqn"], [0])[0]
    first, second = _sets(train_argv(r, 0, None, [], base)), _sets(train_argv(r, 1, None, [], base))
    assert "transport.replay_listen" not in first and "metrics.base_port" not in first
    assert second["transport.replay_listen"] == "tcp/127.0.0.1:8110,tcp/[::1]:8111"
    assert second["transport.learner_listen"] == "tcp/127.0.0.1:8210"
    assert second["metrics.base_port"] == "9100"
    assert load_config(None, [f"transport.replay_listen={second['transport.replay_listen']}"]) \
        .transport.replay_listen == ["tcp/127.0.0.1:8110", "tcp/[::1]:8111"]


def test_an_endpoint_without_a_port_is_named():
    assert shift_port("tls/host.example:7447", 20) == "tls/host.example:7467"
    with pytest.raises(ConfigError, match="unix/sock"):
        shift_port("unix/sock", 10)


def test_the_default_grid_is_four_seeds_and_a_negative_benchmark_size_is_refused_by_name(tmp_path, capsys):
    assert build_parser().parse_args([]).seeds == "0,1,2,3"
    assert main(["--root", str(tmp_path / "grid"), "--results-bench", "-1"]) == 2
    assert "--results-bench" in capsys.readouterr().err
    assert not (tmp_path / "grid").exists()                 # refused before anything was made
