"""The env as a Gymnasium user meets it (docs/environment.md, "Use the environment"): gym.make with config
options, check_env on an env made by gym.make, vector envs of 4, rgb_array frames and a video
written by RecordVideo.  Real SUMO throughout (libsumo for the first env, TraCI after it)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import imageio_ffmpeg
import numpy as np
import pytest
import tomli_w
import vector_workers
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import RecordVideo

from rpf.common.config import ConfigError, EnvConfig, load_config
from rpf.highway.env import ENV_ID, HighwayEnv
from rpf.highway.render import RENDER_SIZE_PX, FrameRenderer
from rpf.policy.spaces import MASK


def test_gym_make_takes_the_env_config_fields():
    env = gym.make(ENV_ID, n_vehicles=5, v_min=10.0, v_max=30, sensor_range=150.0, max_steps=7)
    try:
        cfg = env.unwrapped.cfg
        assert (cfg.n_vehicles, cfg.v_min, cfg.v_max, cfg.sensor_range, cfg.max_steps) == (5, 10.0, 30.0, 150.0, 7)
        assert cfg.lane_width == EnvConfig().lane_width                  # the rest: the paper's
        obs, info = env.reset(seed=2)
        assert len(info["scenario"].vehicles) == 5 and obs[MASK].sum() <= 5
        assert env.unwrapped.sumo.vehicle.getIDCount() == 6
        steps, term, trunc = 0, False, False
        while not (term or trunc):
            *_, term, trunc, _ = env.step(0)
            steps += 1
        assert steps == 7 if trunc else steps < 7                       # max_steps=7 truncates
    finally:
        env.close()


@pytest.mark.parametrize("options", [{"n_vehicle": 3}, {"n_vehicles": "many"}, {"v_min": True}, {"max_steps": 2.5}])
def test_bad_options_are_refused_as_the_toml_config_refuses_them(options, tmp_path):
    with pytest.raises(ConfigError) as made:
        gym.make(ENV_ID, **options)
    assert f"env.{next(iter(options))}" in str(made.value)
    toml = tmp_path / "run.toml"
    toml.write_text(tomli_w.dumps({"env": options}))
    with pytest.raises(ConfigError) as loaded:    # word for word the error of a TOML file
        load_config(toml)
    assert str(made.value) == str(loaded.value)


@pytest.mark.parametrize("options, words", [
    ({"sensor_range": 0.0}, "env.sensor_range must be > 0, got 0.0"),
    ({"n_vehicles": -1}, "env.n_vehicles must be >= 0, got -1"),
    ({"v_min": 35.0}, "env.v_min (35.0) must be below env.v_max (35.0)"),
    ({"ego_start_speed": 30.0}, "env.ego_start_speed (30.0) must be at most env.ego_v_max (25.0)"),
])
def test_out_of_range_options_are_refused_naming_the_key(options, words):
    with pytest.raises(ConfigError) as err:
        gym.make(ENV_ID, **options)
    assert words in str(err.value)
    with pytest.raises(ConfigError) as err:       # the same check for a config from a TOML file
        HighwayEnv(load_config(None, [f"env.{k}={v}" for k, v in options.items()]).env)
    assert words in str(err.value)


FRESH_MAKE = """
import json, sys
import gymnasium as gym
assert not [m for m in sys.modules if m == "rpf" or m.startswith("rpf.")]
try:
    gym.make("rpf/Highway-v0")
    bare = "made"
except gym.error.NamespaceNotFound as e:
    bare = str(e)
env = gym.make("rpf.highway.env:rpf/Highway-v0", max_steps=3)
obs, info = env.reset(seed=0)
*_, term, trunc, _ = env.step(1)
made = [env.spec.id, type(env.unwrapped).__module__, obs.shape[0]]
env.close()
again = gym.make("rpf/Highway-v0", max_steps=3)          # registered by the first call now
again.close()
envs = gym.make_vec("rpf.highway.env:rpf/Highway-v0", num_envs=2, vectorization_mode="sync")
n = envs.reset(seed=0)[0].shape
envs.close()
print(json.dumps({"bare": bare, "made": made, "vec": list(n)}))
"""


def test_the_module_id_form_makes_the_env_in_a_fresh_interpreter(tmp_path):
    """docs/environment.md, "Use the environment": Gymnasium 1.x loads no entry-point plugins, so
    in a fresh interpreter that has imported nothing of rpf the bare id is unknown, and
    "rpf.highway.env:rpf/Highway-v0" imports the registering module and makes the env (gym.make
    and gym.make_vec); after it the bare id works in that process."""
    done = subprocess.run([sys.executable, "-c", FRESH_MAKE], capture_output=True, text=True, timeout=240,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert "Namespace rpf not found" in result["bare"], result
    assert result["made"] == [ENV_ID, "rpf.highway.env", 128]
    assert result["vec"] == [2, 128]

def test_check_env_passes_on_an_env_made_by_gym_make():
    """check_env makes further envs from the spec (one per render mode, one to close): they
    run on TraCI next to this one on libsumo."""
    env = gym.make(ENV_ID, n_vehicles=12)
    try:
        check_env(env.unwrapped)
        assert env.unwrapped.backend == "libsumo"
    finally:
        env.close()


def test_vector_envs_of_four_step_the_same_episodes():
    """Four envs on the same seeds and actions give four equal rows, whatever their backends:
    SyncVectorEnv runs libsumo + 3 TraCI in this process; AsyncVectorEnv (in a fresh
    interpreter: tests/vector_workers.py) forks 4 workers, Linux's default, each on libsumo,
    or on TraCI when the forking process holds libsumo; both give the same episodes."""
    envs = gym.vector.SyncVectorEnv([vector_workers.make] * 4)
    try:
        sync = vector_workers.run_vector(envs)
    finally:
        envs.close()
    assert sync["backends"] == ["libsumo", "traci", "traci", "traci"]
    assert sync["same"] and sync["ends"] >= 1                   # random actions end episodes: autoreset ran
    script = Path(vector_workers.__file__)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["four"] == {**sync, "backends": ["libsumo"] * 4}
    assert result["while_held"] == {"backends": ["traci", "traci"], "same_as_parent": True}


def test_rgb_array_frames_and_a_video_by_record_video(tmp_path):
    env = gym.make(ENV_ID, render_mode="rgb_array", max_steps=6)
    w, h = RENDER_SIZE_PX
    before = env.unwrapped.render()                # before reset: the empty road
    assert before.shape == (h, w, 3) and before.dtype == np.uint8
    video = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda episode: True, name_prefix="highway")
    try:
        video.reset(seed=1)
        frames = [video.render()]
        done = False
        while not done:
            *_, term, trunc, _ = video.step(0)
            frames.append(video.render())
            done = term or trunc
    finally:
        video.close()                               # RecordVideo writes at the next reset or at close
    assert all(f.shape == (h, w, 3) and f.dtype == np.uint8 for f in frames)
    assert not np.array_equal(frames[0], frames[-1])           # the traffic moved
    again = FrameRenderer(EnvConfig()).draw(env.unwrapped.frame(), "oneway", "t = 6 s")
    assert np.array_equal(again, frames[-1])                   # render() is render.py's picture
    (path,) = (tmp_path / "videos").glob("highway-episode-0.mp4")
    n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert n_frames == len(frames) == 7                        # the reset and each of 6 steps


def test_render_without_a_render_mode_says_how_to_get_one():
    env = HighwayEnv(EnvConfig())
    try:
        with pytest.raises(RuntimeError, match="render_mode='rgb_array'"):
            env.render()
        with pytest.raises(ValueError, match="render_mode must be None or one of"):
            HighwayEnv(EnvConfig(), render_mode="human")
    finally:
        env.close()


def _doc_section(path: Path, heading: str) -> str:
    """The text of a Markdown section: from the line `heading` to the next heading of its level or
    above (outside code blocks, whose `# comments` are no headings), or to the end of the file."""
    lines = path.read_text().splitlines(keepends=True)
    start = lines.index(heading + "\n")
    level = len(heading) - len(heading.lstrip("#"))
    in_code = False
    for i in range(start + 1, len(lines)):
        line = lines[i]
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and re.match(rf"#{{1,{level}}} ", line):
            return "".join(lines[start:i])
    return "".join(lines[start:])


def test_the_docs_section_runs_and_shows_the_shipped_examples(tmp_path):
    """docs/environment.md "Use the environment": its Python runs as written (in a fresh
    interpreter, as a user's script), and it quotes examples/train_sb3.py, which tests/test_sb3.py
    runs, word for word; docs/evaluation.md "Your own OOD cases" quotes examples/my_cases.toml,
    which tests/test_ood_cases.py runs, word for word."""
    root = Path(__file__).resolve().parents[1]
    section = _doc_section(root / "docs" / "environment.md", "## Use the environment")
    cases = _doc_section(root / "docs" / "evaluation.md", "### Your own OOD cases")
    script = (root / "examples" / "train_sb3.py").read_text()
    assert "```python\n" + script[script.index("import argparse"):] + "```" in section
    assert "```toml\n" + (root / "examples" / "my_cases.toml").read_text() + "```" in cases
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 3
    code = blocks[0] + "envs.close()\n" + blocks[1]     # gym.make, check_env, vector envs; the video
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "videos" / "rl-video-episode-0.mp4").stat().st_size > 0
