"""What ``modem train`` no longer takes, kept so that the runs made with it still read.

A retired setting is listed with the value that meant "off": a saved run with that value reads
as if the setting never existed; one that used it is refused in one line where it would run
again (resume, a sweep continued), and read where it is only looked at (``modem report``,
``modem eval``: ``from_dict(..., retired="drop")``), which then see the run as if it had been
made without it. A retired ``remedies`` bundle keeps its name in report labels (the settings it
stood for are saved one by one in its runs' config.yaml). Their results:
docs/studies/2026-12-23-results-notebook.md, section 5, and (``handover_guard``)
docs/studies/2026-12-24-record-guard.md.
"""

from __future__ import annotations

from typing import Any

_SINCE_49 = "on 2026-12-23 (issue 49: their experiments are over)"

# setting -> (its "off" value, when it was retired)
RETIRED_SETTINGS: dict[str, tuple[Any, str]] = {
    # validation episodes as training data: no room to validate at the quick budget (issue 47)
    "handover_validation_train": (False, "on 2026-12-23, commit 1503708"),
    # the handover rules that compared the controllers' training episodes, and their parts
    "handover_gate": (False, _SINCE_49),
    "handover_evidence": (False, _SINCE_49),
    "handover_bc_all": (False, _SINCE_49),
    "handover_training": ("evidence", _SINCE_49),
    "handover_explore": (0.2, _SINCE_49),
    # validation variants that were no better than remedies=validated-best
    "handover_validation_bc": (0, _SINCE_49),
    "handover_validation_retest": (False, _SINCE_49),
    "mix_draw": ("random", _SINCE_49),
    # MoDem-V2's ensemble of Q heads and the planner's weights over it
    "q_pairs": (1, _SINCE_49),
    "value_min_w": (1.0, _SINCE_49),
    "value_mean_w": (0.0, _SINCE_49),
    "value_std_w": (0.0, _SINCE_49),
    # variants of the BC and value terms
    "ibrl_bootstrap": (True, _SINCE_49),
    "bc_batch": ("demos", _SINCE_49),
    "bc_encoder": (0.0, _SINCE_49),
    "value_clip": (False, _SINCE_49),
    "conservative": (0.0, _SINCE_49),
    # the guard that held evaluation at the BC policy by the training record (remedies=
    # anchored-guard): 3-seed means 0.10-0.15 below BC in real held-out runs (issue 47;
    # docs/studies/2026-12-24-record-guard.md)
    "handover_guard": (0, "on 2026-12-24, the day it was made (issue 47: it fell below BC)"),
    # the encoder held as phase 1 left it: a probe of the pixel critic; its planner stayed
    # below the BC policy as the learned encoder's did (issue 48;
    # docs/studies/2026-12-24-image-study.md)
    "freeze_encoder": (False, "on 2026-12-24, after its one probe run (issue 48)"),
}

_EVIDENCE: dict[str, Any] = {"handover_evidence": True, "bc_noise": 0.05, "handover_bc_all": True}

# bundle -> what it set beside remedies=anchored's settings (config/train.py KNOWN_REMEDIES
# joins them), for the labels of old runs
RETIRED_REMEDIES: dict[str, dict[str, Any]] = {
    "evidence": _EVIDENCE,
    "guarded": {**_EVIDENCE, "handover_training": "clock"},
    "vetted": {"handover_evidence": True, "handover_training": "clock", "handover_explore": 0.0},
    "validated": {"handover_validation": 20},
    "anchored-guard": {"handover_guard": 10},
}


def retired_defaults() -> dict[str, Any]:
    """Each retired setting's "off" value: what a run that does not name it had."""
    return {key: off for key, (off, _) in RETIRED_SETTINGS.items()}


def saved_retired(saved: dict[str, Any]) -> dict[str, Any]:
    """Each retired setting as a saved config has it (its "off" value where it does not name
    it): what tells old runs' methods apart in ``modem report``."""
    return {key: saved.get(key, off) for key, (off, _) in RETIRED_SETTINGS.items()}


def used_retired(saved: dict[str, Any]) -> list[str]:
    """The retired settings a saved config used (at a value other than "off")."""
    return [key for key, (off, _) in RETIRED_SETTINGS.items() if key in saved and saved[key] != off]


def bc_validation_episodes(saved: dict[str, Any]) -> int | None:
    """The frozen BC policy's validation episodes of a saved run, where it validated the BC
    policy on more than the planner's N (None: on N, as every run does now)."""
    return int(saved.get("handover_validation_bc") or 0) or None
