"""A task name's suite (modem.suites) and whether it is scored by success, from the name alone."""

from __future__ import annotations

import pytest

from modem.envs.registry import list_tasks, parse_task
from modem.suites import scored_by_success, suite_of


@pytest.mark.parametrize(
    ("task", "suite", "by_success"),
    [
        ("mw-coffee-push", "metaworld", True),
        (" MW-Coffee-Push ", "metaworld", True),
        ("adroit-door", "adroit", True),
        ("dmc-walker-walk", "dmcontrol", False),
        ("gym:MyRobot-v0", "gym", False),
    ],
)
def test_suite_and_scoring_from_the_name(task, suite, by_success):
    assert suite_of(task) == suite
    assert scored_by_success(task) is by_success


def test_every_listed_task_is_in_the_suite_the_registry_parses_it_into():
    checked = 0
    for suite, names in list_tasks().items():
        if isinstance(names, str):  # the suite's package is missing: its install hint
            continue
        for name in names:
            assert suite_of(name) == parse_task(name).suite == suite, name
            checked += 1
    assert checked > 0
