"""Task names, close-match errors, missing suites, and make_env's input checks."""

from __future__ import annotations

import builtins

import pytest

from modem.envs import make_env, parse_task
from modem.envs.registry import list_tasks, suite_reward_type
from modem.errors import ModemUserError, SuiteNotInstalledError


@pytest.mark.parametrize(
    ("name", "suite", "native"),
    [
        ("mw-assembly", "metaworld", "assembly"),
        ("mw-stick-pull", "metaworld", "stick-pull"),
        ("mw-pick-place-wall", "metaworld", "pick-place-wall"),
        ("MW-Assembly", "metaworld", "assembly"),
        ("adroit-door", "adroit", "door"),
        ("walker-run", "dmcontrol", "walker-run"),
        ("cup-catch", "dmcontrol", "cup-catch"),
        ("point-mass-easy", "dmcontrol", "point-mass-easy"),
        ("finger_turn_hard", "dmcontrol", "finger-turn-hard"),
        ("gym:MyRobot-v0", "gym", "MyRobot-v0"),
    ],
)
def test_parse_task(name, suite, native):
    parsed = parse_task(name)
    assert (parsed.suite, parsed.native) == (suite, native)


def test_dmcontrol_names_map_to_domain_and_task():
    from modem.envs.dmcontrol import task_table

    table = task_table()
    assert table["cup-catch"] == ("ball_in_cup", "catch")
    assert table["point-mass-easy"] == ("point_mass", "easy")
    assert table["humanoid-walk"] == ("humanoid", "walk")
    assert len(list_tasks()["dmcontrol"]) == len(table)


@pytest.mark.parametrize(
    ("typo", "suggestion"),
    [
        ("mw-asembly", "mw-assembly"),
        ("mw-stick-pul", "mw-stick-pull"),
        ("adroit-dor", "adroit-door"),
        ("walker-runn", "walker-run"),
        ("quadruped_rn", "quadruped-run"),
    ],
)
def test_unknown_task_lists_close_matches(typo, suggestion):
    with pytest.raises(ModemUserError, match=f"unknown task.*Did you mean: .*{suggestion}"):
        parse_task(typo)


def test_unknown_task_without_close_match_points_to_the_list():
    with pytest.raises(ModemUserError, match="modem envs") as info:
        parse_task("zzzz")
    assert "Did you mean" not in str(info.value)


@pytest.mark.parametrize("bad", ["", "   ", "gym:"])
def test_empty_names(bad):
    with pytest.raises(ModemUserError):
        parse_task(bad)


@pytest.fixture
def without(monkeypatch):
    """Make `import <module>` fail as if the package were not installed."""

    def hide(*prefixes):
        real_import = builtins.__import__

        def fake_import(name, *args, **kwargs):
            if any(name == p or name.startswith(p + ".") for p in prefixes):
                raise ImportError(f"No module named {name!r}")
            return real_import(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", fake_import)

    return hide


def test_missing_metaworld_says_what_to_install(without):
    without("metaworld")
    with pytest.raises(SuiteNotInstalledError, match=r"pip install 'metaworld==3\.1\.1'"):
        parse_task("mw-assembly")
    assert "metaworld" in list_tasks()["metaworld"]  # the listing shows the hint


def test_missing_dm_control_says_what_to_install(without):
    without("dm_control")
    with pytest.raises(SuiteNotInstalledError, match="dm_control"):
        parse_task("walker-run")


def test_missing_gymnasium_robotics_says_what_to_install(without):
    without("gymnasium_robotics")
    with pytest.raises(SuiteNotInstalledError, match="gymnasium-robotics"):
        make_env("adroit-door", obs="state")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"obs": "pixels"}, "obs='pixels' is not allowed"),
        ({"image_size": 8}, "image_size=8 is not allowed"),
        ({"image_size": 64.0}, "image_size=64.0 is not allowed"),
        ({"frame_stack": 0}, "frame_stack=0"),
        ({"action_repeat": -1}, "action_repeat=-1"),
        ({"seed": -1}, "seed=-1"),
        ({"episode_length": 0}, "episode_length=0"),
        ({"reward": "shaped"}, "reward='shaped'"),
        ({"render_quality": "max"}, "render_quality='max'"),
    ],
)
def test_make_env_rejects_bad_values(kwargs, message):
    with pytest.raises(ModemUserError, match=message):
        make_env("walker-run", **kwargs)


def test_episode_length_and_action_repeat_overrides():
    env = make_env("walker-run", obs="state", episode_length=7, action_repeat=4)
    env.reset()
    for i in range(7):
        *_, truncated, info = env.step(env.action_space.sample())
        assert truncated == (i == 6)
    assert info["env_steps"] == 28


@pytest.mark.parametrize("task", ["mw-reach", "adroit-door", "walker-run"])
def test_suite_reward_type_from_the_name_is_the_reward_make_env_gives(task):
    assert suite_reward_type(task) == make_env(task, obs="state").task_spec.reward_type
    assert suite_reward_type("gym:MyRobot-v0") == "dense"
