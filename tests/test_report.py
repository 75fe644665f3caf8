"""`modem report`: run discovery, method labels, values at steps, bootstrap CIs, IQM and the
stratified bootstrap, on synthetic run directories."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from modem.cli import main
from modem.errors import ModemUserError
from modem.report import (
    archive_runs,
    bootstrap_ci,
    end_table,
    eval_summary,
    find_runs,
    head_start_table,
    iqm,
    method_labels,
    stratified_iqm_ci,
    suite_table,
    task_table,
    value_at,
    with_bc_policy,
    write_report,
)


def write_rows(path: Path, rows: list[dict], fieldnames: list[str] | None = None) -> None:
    """A CSV log at ``path``: ``fieldnames`` (default: the first row's keys), then ``rows``."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames or list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def make_run(root: Path, name: str, curve: list[tuple[int, float]], *, bc: float | None = None,
             **config) -> Path:  # fmt: skip
    run = root / name
    run.mkdir(parents=True)
    cfg = {"task": "mw-drawer-close", "algo": "modem", "seed": 1, "demos": 5, **config}
    OmegaConf.save(OmegaConf.create(cfg), run / "config.yaml")
    rows = [] if bc is None else [{"step": 0, "phase": "bc", "success": bc, "return": -50.0}]
    rows += [{"step": s, "phase": "interact", "success": v, "return": -100 + 100 * v}
             for s, v in curve]  # fmt: skip
    write_rows(run / "eval.csv", rows, ["step", "phase", "success", "return"])
    return run


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm(np.arange(1, 9)) == pytest.approx(4.5)  # drops 1, 2 and 7, 8
    assert iqm([0.0, 0.0, 0.0, 100.0]) == 0.0  # robust to one outlier
    assert iqm([3.0]) == 3.0


def test_bootstrap_ci_brackets_the_mean_and_shrinks_with_more_seeds():
    rng = np.random.default_rng(0)
    values = np.array([0.2, 0.4, 0.6, 0.8])
    lo, hi = bootstrap_ci(values, rng)
    assert lo < values.mean() < hi and lo >= 0.2 and hi <= 0.8
    wide = np.diff(bootstrap_ci(np.tile(values, 1), rng))[0]
    narrow = np.diff(bootstrap_ci(np.tile(values, 25), rng))[0]
    assert narrow < wide / 3
    assert bootstrap_ci(np.array([0.7]), rng) == (0.7, 0.7)


def test_stratified_bootstrap_resamples_seeds_within_tasks():
    rng = np.random.default_rng(0)
    point, lo, hi = stratified_iqm_ci([np.array([1.0, 1.0]), np.array([0.0, 0.0])], rng)
    assert (point, lo, hi) == (0.5, 0.5, 0.5)  # no spread within a task: no spread at all
    point, lo, hi = stratified_iqm_ci([np.array([0.0, 1.0, 0.5, 0.5])] * 2, rng)
    assert lo < point < hi


def test_values_at_steps_labels_and_the_bc_policy(tmp_path):
    make_run(tmp_path, "m1", [(1000, 0.5), (2000, 1.0)], bc=0.4)
    make_run(tmp_path, "m2", [(1000, 0.7)], bc=0.6, seed=2)  # still running: only step 1000
    make_run(tmp_path, "t1", [(1000, 0.0), (2000, 0.5)], algo="tdmpc", demos=5)
    make_run(tmp_path, "a1", [(1000, 0.9), (2000, 0.9)], oversample=False)
    make_run(tmp_path / "nested", "bc1", [], bc=0.4, algo="bc")  # same BC as m1's phase 1
    runs = find_runs([tmp_path])
    by_path = {r.path.name: r for r in runs if r.algo != "bc-policy"}
    assert value_at(by_path["m1"], 1500) == 0.5 and value_at(by_path["m1"], 2000) == 1.0
    assert value_at(by_path["m2"], 2000) is None  # not reached yet
    labels = {r.path.name: lab for r, lab in zip(runs, method_labels(runs), strict=True)
              if r.algo != "bc-policy"}  # fmt: skip
    assert labels["t1"] == "tdmpc"  # demos do not matter to plain TD-MPC
    assert labels["a1"] == "modem oversample=False" and labels["m1"] == "modem oversample=None"
    # one BC policy per (task, seed): the algo=bc run replaces m1's phase-1 evaluation
    policies = [r for r in runs if r.algo == "bc-policy"]
    assert sorted(r.seed for r in policies) == [1, 2] and len(runs) == 6
    rows = {(r["method"], r["step"]): r for r in task_table(runs, [1000, 2000])}
    assert rows[("bc-policy", 0)]["mean"] == pytest.approx(0.5) and rows[("bc-policy", 0)]["n"] == 2
    assert rows[("modem oversample=None", 1000)]["n"] == 2
    assert rows[("modem oversample=None", 2000)]["n"] == 1
    assert rows[("modem oversample=None", 1000)]["mean"] == pytest.approx(0.6)
    suites = {(r["method"], r["step"]): r for r in suite_table(runs, [2000])}
    assert suites[("tdmpc", 2000)]["iqm"] == 0.5 and suites[("tdmpc", 2000)]["tasks"] == 1


def test_the_bc_policy_is_labelled_by_the_settings_that_change_it_only(tmp_path):
    """Two MoDem ablations of one seed share one BC policy; a setting of phases 2-3 that tells
    them apart (here mix_draw) must not split the BC level into two methods."""
    make_run(tmp_path, "r1", [(1000, 0.5)], bc=0.4, mix_draw="random")
    make_run(tmp_path, "s1", [(1000, 0.6)], bc=0.4, mix_draw="systematic")
    make_run(tmp_path, "s2", [(1000, 0.6)], bc=0.2, mix_draw="systematic", seed=2)  # seed 2: one
    runs = find_runs([tmp_path])
    labels = set(method_labels(runs))
    assert labels == {"bc-policy", "modem mix_draw=random", "modem mix_draw=systematic"}
    rows = {r["method"]: r for r in task_table(runs, [1000]) if r["step"] == 0}
    assert rows["bc-policy"]["n"] == 2 and rows["bc-policy"]["mean"] == pytest.approx(0.3)


EPYC = {"cpu": "AMD EPYC", "cores": 2, "threads": 1, "torch": "2.13.0+cpu", "device": "cpu"}
XEON = {**EPYC, "cpu": "Intel Xeon"}


def test_a_bc_policy_that_two_machines_evaluated_differently_is_one_per_machine(tmp_path):
    """The same settings and seed on another CPU (torch, thread count) round differently and
    may train another BC policy: the BC row is then one per machine, each labelled by it; the
    same level on both machines, or runs that recorded no machine, stay one BC policy."""
    from modem.runlog import record_machine

    for name, bc, machine in (("e1", 0.55, EPYC), ("x1", 0.65, XEON), ("x2", 0.65, XEON)):
        run = make_run(tmp_path / "runs", name, [(1000, 0.5)], bc=bc, mix_draw=name)
        record_machine(run, machine)
    lines: list[str] = []
    runs = find_runs([tmp_path / "runs"])
    policies = {lab: r for r, lab in zip(runs, method_labels(runs), strict=True)
                if r.algo == "bc-policy"}  # fmt: skip
    assert {lab: r.values[0] for lab, r in policies.items()} == {
        "bc-policy machine=AMD EPYC, 2 cores, 1 thread, torch 2.13.0+cpu": 0.55,
        "bc-policy machine=Intel Xeon, 2 cores, 1 thread, torch 2.13.0+cpu": 0.65,
    }
    plain = [r for r in runs if r.algo != "bc-policy"]
    with_bc_policy(plain, log=lines.append)
    assert lines == ["report: mw-drawer-close seed 1: the BC policy of the same settings "
                     "evaluated differently on different machines (0.55 on AMD EPYC, 2 cores, "
                     "1 thread, torch 2.13.0+cpu; 0.65 on Intel Xeon, 2 cores, 1 thread, torch "
                     "2.13.0+cpu): one bc-policy per machine"]  # fmt: skip
    text = write_report([str(tmp_path / "runs")], tmp_path / "out")
    assert ("machines: Intel Xeon, 2 cores, 1 thread, torch 2.13.0+cpu: 2 runs; "
            "AMD EPYC, 2 cores, 1 thread, torch 2.13.0+cpu: 1 run") in text  # fmt: skip
    # one level on both machines: one BC policy, unlabelled
    same = [replace(r, bc_value=0.65) for r in plain]
    lines.clear()
    assert [r.config.get("machine") for r in with_bc_policy(same, log=lines.append)
            if r.algo == "bc-policy"] == [None] and lines == []  # fmt: skip
    # no machine recorded: one BC policy (the first run's level), the others named
    for r in plain:
        (r.path / "machine.json").unlink()
    unrecorded = [r for r in find_runs([tmp_path / "runs"]) if r.algo == "bc-policy"]
    assert [r.values[0] for r in unrecorded] == [0.55]
    lines.clear()
    with_bc_policy([r for r in find_runs([tmp_path / "runs"]) if r.algo != "bc-policy"],
                   log=lines.append)  # fmt: skip
    assert len(lines) == 1 and "evaluated their BC policy at 0.55" in lines[0]
    assert "0.65" in lines[0] and "the bc-policy row takes the first" in lines[0]


def test_a_run_records_each_machine_it_ran_on_once(tmp_path):
    import torch

    from modem.runlog import (
        MACHINE_FILE,
        RESULT_FILES,
        machine_label,
        machine_record,
        read_machines,
        record_machine,
    )

    here = machine_record(torch.device("cpu"))
    assert here["threads"] == torch.get_num_threads() and here["torch"] == torch.__version__
    assert here["device"] == "cpu" and here["cpu"] and here["cores"] >= 1
    assert read_machines(tmp_path) == []  # a run made before runs recorded them
    record_machine(tmp_path, EPYC)
    record_machine(tmp_path, EPYC)  # resumed on the same machine: nothing added
    record_machine(tmp_path, XEON)  # resumed on another: added after the first
    assert read_machines(tmp_path) == [EPYC, XEON] and MACHINE_FILE in RESULT_FILES
    assert machine_label({**EPYC, "threads": 2, "device": "NVIDIA H100"}) == (
        "AMD EPYC, 2 cores, 2 threads, torch 2.13.0+cpu, NVIDIA H100"
    )
    (tmp_path / MACHINE_FILE).write_text("[not json")
    assert read_machines(tmp_path) == []  # unreadable: treated as unrecorded


def test_one_metric_per_task_and_no_suite_iqm_mixes_success_and_return(tmp_path):
    """A gym: task is read by success where its env reported one (one run that succeeded makes
    every run of the task read by it); Meta-World always by success, dense reward or not, as
    the end-of-run line reads it; DMControl by return."""
    gym_success = "gym:Pusher-v5"
    make_run(tmp_path, "g1", [(1000, 0.0), (2000, 0.5)], task=gym_success)  # succeeded once
    make_run(tmp_path, "g2", [(1000, 0.0), (2000, 0.0)], task=gym_success, seed=2)
    make_run(tmp_path, "g3", [(1000, 0.0)], task="gym:Hopper-v5")  # never succeeds
    dense_mw = make_run(tmp_path, "d1", [(1000, 0.0)], bc=0.0, reward="dense")
    runs = {r.path.name: r for r in find_runs([tmp_path]) if r.algo != "bc-policy"}
    assert {n: r.metric for n, r in runs.items()} == {
        "g1": "success", "g2": "success", "g3": "return", "d1": "success"}  # fmt: skip
    assert list(runs["g2"].values) == [0.0, 0.0]  # its success, not its return of -100
    assert eval_summary(dense_mw).startswith("eval success: BC policy 0.00")
    suites = {r["suite"] for r in suite_table(list(runs.values()), [1000])}
    assert suites == {"gym (return)", "gym (success)", "metaworld"}


def test_the_default_bc_updates_is_labelled_by_its_value(tmp_path):
    """bc_updates=null trains 2 x demos x episode length BC steps: the label says how many, and
    a run that set that number by hand is the same method."""
    make_run(tmp_path, "d1", [(1000, 0.5)], bc=0.4)  # null: 2 x 5 demos x 100 steps
    make_run(tmp_path, "e1", [(1000, 0.5)], bc=0.4, bc_updates=1000, seed=2)
    make_run(tmp_path, "l1", [(1000, 0.6)], bc=0.5, bc_updates=4000)
    runs = find_runs([tmp_path])
    modem = {lab for lab in method_labels(runs) if lab.startswith("modem")}
    assert modem == {"modem bc_updates=1000", "modem bc_updates=4000"}


def test_write_report_and_cli(tmp_path, capsys):
    make_run(tmp_path / "runs", "m1", [(1000, 0.5), (2000, 1.0)], bc=0.4)
    make_run(tmp_path / "runs", "w1", [(1000, 0.3)], task="walker-run", algo="tdmpc")
    text = write_report([str(tmp_path / "runs")], tmp_path / "out")
    assert "| mw-drawer-close | modem | 2000 | success |" in text
    assert "| walker-run | tdmpc | 1000 | return |" in text  # dense task: return
    assert "Head start" in text and "| mw-drawer-close | modem | 1 | 0.4 |" in text
    for name in ("report.md", "tasks.csv", "suites.csv", "head_start.csv",
                 "curves/mw-drawer-close.png"):  # fmt: skip
        assert (tmp_path / "out" / name).is_file()
    assert main(["report", str(tmp_path / "runs"), f"out={tmp_path / 'o2'}", "steps=[1000]"]) == 0
    assert "report:" in capsys.readouterr().out
    with pytest.raises(ModemUserError, match="no run with evaluations"):
        find_runs([tmp_path / "out"])
    assert main(["report"]) == 2


def test_the_head_start_table_measures_each_seed_against_its_own_bc_level(tmp_path):
    make_run(tmp_path, "s1", [(1000, 0.4), (2000, 0.3), (3000, 0.9)], bc=0.4)
    make_run(tmp_path, "s2", [(1000, 0.2), (2000, 0.1), (3000, 0.7)], bc=0.2, seed=2)
    make_run(tmp_path, "s3", [(1000, 0.1), (2000, 0.6)], bc=0.3, seed=3)  # not at 3000 yet
    make_run(tmp_path, "td", [(1000, 0.0)], algo="tdmpc")  # no BC level: not in the table
    (row,) = head_start_table(find_runs([tmp_path]))
    assert (row["task"], row["method"], row["n"]) == ("mw-drawer-close", "modem", 3)
    assert row["bc"] == pytest.approx(0.3)
    assert row["after_phase_2"] == pytest.approx((0.4 + 0.2 + 0.1) / 3)  # first evaluations
    assert row["lowest_step"] == 1000  # 3000 is not reached by every seed
    assert row["lowest_vs_bc"] == pytest.approx(0.7 / 3 - 0.3)
    assert row["end_step"] == 2000 and row["end"] == pytest.approx(1.0 / 3)
    assert row["end_ci_low"] <= row["end"] <= row["end_ci_high"]
    assert row["above_bc"] is False  # the end's CI overlaps the BC's
    make_run(tmp_path / "high", "h1", [(1000, 0.9)], bc=0.1)
    make_run(tmp_path / "high", "h2", [(1000, 0.8)], bc=0.2, seed=2)
    (high,) = head_start_table(find_runs([tmp_path / "high"]))
    assert high["above_bc"] is True and high["lowest_vs_bc"] == pytest.approx(0.7)
    make_run(tmp_path / "one", "o1", [(1000, 0.9)], bc=0.1)
    (one,) = head_start_table(find_runs([tmp_path / "one"]))
    assert one["above_bc"] is None  # one seed: its CI over seeds is a point, no comparison


def test_the_end_table_compares_methods_at_the_last_step_every_run_reached(tmp_path):
    for seed, (m, t, bc) in enumerate([(0.9, 0.0, 0.3), (0.8, 0.1, 0.4), (1.0, 0.0, 0.2)], 1):
        make_run(tmp_path, f"m{seed}", [(1000, 0.5), (2000, m), (3000, 1.0)], bc=bc, seed=seed)
        make_run(tmp_path, f"t{seed}", [(1000, 0.0), (2000, t)], algo="tdmpc", seed=seed)
    make_run(tmp_path, "d1", [(1000, 0.0), (2000, 0.95)], algo="tdmpc-demos")  # one seed
    make_run(tmp_path / "other", "w1", [(500, 0.2)], task="mw-soccer")
    rows = {(r["task"], r["method"]): r for r in end_table(find_runs([tmp_path]))}
    modem = rows[("mw-drawer-close", "modem")]
    # 2000: tdmpc stopped there, so modem's 3000 does not count
    assert modem["end_step"] == 2000 and modem["end"] == pytest.approx(0.9) and modem["n"] == 3
    assert modem["above"] == "bc-policy, tdmpc"  # not tdmpc-demos: one seed, not compared
    assert rows[("mw-drawer-close", "bc-policy")]["end"] == pytest.approx(0.3)
    assert rows[("mw-drawer-close", "bc-policy")]["above"] == "tdmpc"
    assert rows[("mw-drawer-close", "tdmpc")]["above"] == ""
    assert rows[("mw-drawer-close", "tdmpc-demos")]["above"] == ""  # its one seed is the best
    assert rows[("mw-soccer", "modem")]["end_step"] == 500  # each task its own end
    text = write_report([str(tmp_path)], tmp_path / "out")
    assert "| mw-drawer-close | modem | 3 | 2000 | 0.9 |" in text
    assert (tmp_path / "out" / "end.csv").is_file()


def test_baselines_and_old_runs_share_one_table(tmp_path):
    """bc-frozen is a constant method of its own; DAPG / FERM curves are methods; settings
    added after a run was made (encoder, ...) take their defaults, so old runs keep their label."""
    make_run(tmp_path, "old", [(1000, 0.5)], bc=0.4)  # config without the newer keys
    make_run(tmp_path, "new", [(1000, 0.7)], bc=0.4, seed=2, encoder="conv", augment=None)
    make_run(tmp_path, "frozen", [], bc=0.3, algo="bc-frozen", encoder="frozen:/x/r3m_18")
    make_run(tmp_path, "dapg", [(0, 0.2), (1000, 0.3)], algo="dapg", obs="state")
    make_run(tmp_path, "ferm", [(0, 0.0), (1000, 0.1)], algo="ferm")
    runs = find_runs([tmp_path])
    labels = set(method_labels(runs))
    assert {"modem", "bc-frozen", "dapg", "ferm", "bc-policy"} <= labels, labels
    rows = {(r["method"], r["step"]): r for r in task_table(runs, [1000])}
    assert rows[("modem", 1000)]["n"] == 2 and rows[("modem", 1000)]["mean"] == pytest.approx(0.6)
    assert rows[("bc-frozen", 0)]["mean"] == pytest.approx(0.3)
    assert rows[("dapg", 1000)]["mean"] == pytest.approx(0.3)


def test_report_takes_sweep_run_dirs_whose_names_hold_equals_signs(tmp_path, capsys):
    run = make_run(tmp_path, "algo=modem,seed=1,task=mw-drawer-close", [(1000, 0.5)])
    assert main(["report", str(run), f"out={tmp_path / 'out'}"]) == 0
    assert "| mw-drawer-close | modem | 1000 |" in capsys.readouterr().out


def test_a_remedies_bundle_is_named_once_in_labels(tmp_path):
    from modem.config.train import KNOWN_REMEDIES as REMEDIES

    bundle = {**REMEDIES["anchored"], "mix_steps": 5000, "steps": 6000, "seed_steps": 1000}
    make_run(tmp_path, "paper", [(1000, 0.0)], steps=6000, seed_steps=1000)
    make_run(tmp_path, "anch", [(1000, 0.4)], remedies="anchored", **bundle)
    make_run(tmp_path, "anch10", [(1000, 0.4)], remedies="anchored", **{**bundle, "bc_weight": 2.5})
    evidence = {**bundle, **REMEDIES["evidence"]}
    make_run(tmp_path, "evid", [(1000, 0.5)], remedies="evidence", **evidence)
    # the evidence bundle's settings given one by one on top of anchored: the same method
    make_run(tmp_path, "by-hand", [(1000, 0.6)], remedies="anchored", **evidence, seed=2)
    # and seed 1 of it again, by hand: the same run as "evid", counted once
    make_run(tmp_path, "evid-again", [(1000, 0.5)], remedies="anchored", **evidence)
    guarded = {**bundle, **REMEDIES["guarded"]}
    make_run(tmp_path, "guard", [(1000, 0.5)], remedies="evidence", **guarded)  # by hand too
    vetted = {**bundle, **REMEDIES["vetted"]}
    make_run(tmp_path, "vet", [(1000, 0.5)], remedies="anchored", **vetted)  # by hand
    # (a validated run's config.yaml holds its test's level: one saved without it predates it)
    best = {**bundle, **REMEDIES["validated-best"], "handover_validation_alpha": 0.2}
    make_run(tmp_path, "best", [(1000, 0.5)], remedies="validated", **best, seed=3)  # by hand
    validated = {**bundle, **REMEDIES["validated"], "handover_validation_alpha": 0.2}
    make_run(tmp_path, "val", [(1000, 0.5)], remedies="validated", **validated, seed=3)
    runs = find_runs([tmp_path])
    labels = {r.path.name: lab for r, lab in zip(runs, method_labels(runs), strict=True)}
    assert "evid-again" not in labels
    assert labels["vet"] == "modem remedies=vetted"
    assert labels["best"] == "modem remedies=validated-best"  # not handover_validation_keep=...
    assert labels["val"] == "modem remedies=validated"
    assert labels["guard"] == "modem remedies=guarded"  # not handover_training=... on the rest
    assert labels["paper"] == "modem remedies=none"
    assert labels["anch"] == "modem remedies=anchored"
    assert labels["anch10"] == "modem bc_weight=2.5 remedies=anchored"
    assert labels["evid"] == labels["by-hand"] == "modem remedies=evidence"
    rows = {(r["method"], r["step"]): r for r in task_table(runs, [1000])}
    assert rows[("modem remedies=evidence", 1000)]["n"] == 2  # one method, two seeds


def test_a_method_has_one_label_on_every_task(tmp_path):
    """A setting that tells methods apart on one task names them on every task, so that the
    suite table does not split one method in two where a task has only one of them."""
    make_run(tmp_path, "a", [(1000, 0.5)], bc_weight=10.0)
    make_run(tmp_path, "b", [(1000, 0.1)], bc_weight=0.0)
    make_run(tmp_path, "c", [(1000, 0.7)], bc_weight=10.0, task="mw-coffee-push")
    runs = find_runs([tmp_path])
    labels = {r.path.name: lab for r, lab in zip(runs, method_labels(runs), strict=True)
              if r.algo != "bc-policy"}  # fmt: skip
    # b: the default (remedies=none's bc_weight=0), named by the bundle, which does not vary
    assert labels == {"a": "modem bc_weight=10.0", "b": "modem", "c": "modem bc_weight=10.0"}
    suites = {(r["method"], r["step"]): r for r in suite_table(runs, [1000])}
    assert suites[("modem bc_weight=10.0", 1000)]["tasks"] == 2


def test_the_same_run_found_twice_counts_once(tmp_path, capsys):
    """A sweep and its archive given together: each run once, the one that got further kept."""
    sweep, archive = tmp_path / "sweep", tmp_path / "archive"
    make_run(sweep, "seed=1", [(1000, 0.5), (2000, 0.75)], bc=0.4)
    make_run(sweep, "seed=2", [(1000, 0.3)], bc=0.2, seed=2)  # further in the archive
    make_run(archive, "seed=1", [(1000, 0.5), (2000, 0.75)], bc=0.4)
    make_run(archive, "seed=2", [(1000, 0.3), (2000, 0.5)], bc=0.2, seed=2)
    make_run(archive, "other", [(1000, 0.9)], bc=0.2, seed=2, bc_weight=2.0)  # another method
    runs = [r for r in find_runs([sweep, archive]) if r.algo != "bc-policy"]
    assert sorted(r.path.relative_to(tmp_path).as_posix() for r in runs) == [
        "archive/other", "archive/seed=1", "archive/seed=2"]  # fmt: skip
    assert capsys.readouterr().out.count("counted once") == 2
    rows = {(r["method"], r["step"]): r for r in task_table(runs, [2000])}
    assert rows[("modem", 2000)]["n"] == 2 and rows[("modem", 2000)]["mean"] == 0.625


def test_controller_episodes_splits_training_episodes_by_who_acted(tmp_path):
    from modem.report import controller_episodes

    run = make_run(tmp_path, "r", [(1000, 0.5)])
    rows = [  # step, success, bc_episode, bc_action_share (old runs: the share only)
        ("100", "1.0", "", ""), ("200", "1.0", "1.0", "1.0"), ("300", "0.0", "1.0", "1.0"),
        ("400", "1.0", "0.0", "1.0"),  # a planner episode in which IBRL kept every BC action
        ("500", "1.0", "", "0.4"), ("600", "0.0", "", "1.0"),
    ]  # fmt: skip
    with (run / "train.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "phase", "episode_success", "bc_episode", "bc_action_share"])
        writer.writerow(["100", "seed", "1.0", "", ""])  # seeding: not counted
        writer.writerows([(s, "interact", ok, bc, share) for s, ok, bc, share in rows])
    table = controller_episodes(run, 300)
    assert [r["steps"] for r in table] == ["0-300", "300-600"]
    assert (table[0]["bc_success"], table[0]["bc_episodes"]) == (0.5, 2)  # steps 200, 300
    assert table[0]["planner_success"] is None and table[0]["planner_episodes"] == 0
    assert (table[1]["bc_success"], table[1]["bc_episodes"]) == (0.0, 1)  # 600 (by its share)
    assert (table[1]["planner_success"], table[1]["planner_episodes"]) == (1.0, 2)  # 400, 500
    assert table[0]["p_end"] is None  # no handover_p_better logged: not an evidence run


def test_controller_episodes_reports_the_evidence_rules_p_at_each_windows_end(tmp_path):
    from modem.report import controller_episodes

    run = make_run(tmp_path, "r", [(1000, 0.5)])
    with (run / "train.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "phase", "episode_success", "bc_episode", "handover_p_better"])
        writer.writerows([
            ("100", "interact", "1.0", "1.0", ""), ("200", "interact", "0.0", "0.0", "0.3"),
            ("250", "interact", "", "", "0.4"),  # an update row: p logged, no episode
            ("400", "interact", "1.0", "0.0", ""), ("600", "interact", "1.0", "0.0", "0.9"),
        ])  # fmt: skip
    table = controller_episodes(run, 300)
    assert [r["p_end"] for r in table] == [0.4, 0.9]  # the last p at or before 300, 600


def test_archive_copies_finished_runs_results_only_and_keeps_the_layout(tmp_path, capsys):
    from modem.runlog import mark_complete, read_complete

    sweep = tmp_path / "runs" / "sw"
    done = make_run(sweep, "seed=1", [(1000, 0.5)], bc=0.4)
    (done / "train.csv").write_text("step,phase\n0,bc\n")
    (done / "checkpoint.pt").write_bytes(b"weights")
    mark_complete(done, 1000, {"success": 0.5})
    unfinished = make_run(sweep, "seed=2", [(1000, 0.2)], bc=0.4, seed=2)
    (done / ".hydra").mkdir()  # Hydra's own config.yaml in a sweep run: not a run
    (done / ".hydra" / "config.yaml").write_text("task: x\n")
    archived, left_out = archive_runs([sweep], tmp_path / "archive")
    target = tmp_path / "archive" / "sw" / "seed=1"
    assert archived == [target] and left_out == [unfinished.resolve()]
    names = sorted(p.name for p in target.iterdir())
    assert names == ["complete.json", "config.yaml", "eval.csv", "train.csv"]  # no checkpoint
    assert read_complete(target) == {"complete": True, "step": 1000, "last_eval": {"success": 0.5}}
    # the archive reports like the original
    assert "| mw-drawer-close | modem | 1000 | success | 1 | 0.5" in write_report(
        [str(tmp_path / "archive")], tmp_path / "out", [1000]
    )
    assert main(["report", str(sweep), f"out={tmp_path / 'o'}", f"archive={tmp_path / 'a2'}"]) == 0
    out = capsys.readouterr().out
    assert "archive: 1 finished runs' results" in out and "not archived (unfinished)" in out
    # archiving into a folder under the runs again does not archive the archive
    archive_runs([tmp_path / "runs"], tmp_path / "runs" / "archive")
    again, _ = archive_runs([tmp_path / "runs"], tmp_path / "runs" / "archive")
    assert again == [tmp_path / "runs" / "archive" / "runs" / "sw" / "seed=1"]
    (target / "complete.json").write_text("not json")  # a damaged record is not "finished"
    assert read_complete(target) is None


def test_eval_summary_names_bc_the_head_start_the_end_and_who_acted(tmp_path):
    run = make_run(tmp_path, "plain", [(1000, 0.3), (2000, 0.1), (3000, 0.6)], bc=0.4)
    assert eval_summary(run) == (
        "eval success: BC policy 0.40; after phase 2 (step 1000) 0.30; "
        "last (step 3000) 0.60; lowest 0.10 (step 2000); "
        "budget 3000 training + 0 validation = 3000 interaction steps"
    )
    validated = make_run(tmp_path, "validated", [(1000, 0.3), (2000, 0.5)], bc=0.3)
    with (validated / "eval.csv").open() as f:
        rows = list(csv.DictReader(f))
    for row, deployed, kept in zip(rows, ["", "0.0", "1.0"], ["", "nan", "2000"], strict=True):
        row.update(deployed_planner=deployed, deployed_step=kept)
    write_rows(validated / "eval.csv", rows)
    assert ("last (step 2000) 0.50 with the planner of step 2000; lowest 0.30 (step 1000); "
            "budget 2000 training") in eval_summary(validated)  # fmt: skip
    rows[-1].update(deployed_planner="0.0", deployed_step="nan")
    write_rows(validated / "eval.csv", rows)
    assert "last (step 2000) 0.50 with the BC policy;" in eval_summary(validated)
    dense = make_run(tmp_path, "dense", [(1000, 0.0), (2000, 0.0)], task="cartpole-swingup")
    assert eval_summary(dense) == (
        "eval return: after phase 2 (step 1000) -100.00; last (step 2000) -100.00; "
        "lowest -100.00 (step 1000); budget 2000 training + 0 validation = 2000 interaction steps"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert eval_summary(empty) is None


def test_train_refuses_to_overwrite_a_finished_run_without_its_checkpoint(tmp_path):
    from modem.config.train import TrainConfig
    from modem.entry import train
    from modem.runlog import mark_complete

    run = make_run(tmp_path, "done", [(1000, 0.5)])
    mark_complete(run, 1000, {})
    cfg = TrainConfig(task="mw-reach", obs="state", run_dir=str(run))
    with pytest.raises(ModemUserError, match="holds a finished run"):
        train(cfg, frozenset({"task", "obs", "run_dir"}))
    assert (run / "eval.csv").is_file()


ARCHIVE = Path(__file__).resolve().parents[1] / "docs" / "results" / "runs"


def copy_archived(group: str, name: str, dest: Path) -> Path:
    """A copy of an archived run's config.yaml and eval.csv (made before eval.csv counted the
    validation steps)."""
    import shutil

    run = dest / group / name
    run.mkdir(parents=True)
    for file in ("config.yaml", "eval.csv"):
        shutil.copy(ARCHIVE / group / name / file, run / file)
    return run


def test_archived_runs_are_read_with_their_validation_counted(tmp_path, capsys):
    """issue 47: a validated-best run of 6000 training steps validated 20 BC episodes once and 20
    planner episodes at each of its six evaluations (100 steps each): 20000 interaction steps,
    its first evaluation after phase 2 at 1000 + 4000. An anchored run validates nothing."""
    from modem.budget import run_budget

    validated = copy_archived("heldout-keepbest", "seed=3,task=mw-lever-pull", tmp_path)
    anchored = copy_archived("heldout-quick", "seed=3,task=mw-lever-pull", tmp_path)
    budget = run_budget(validated)
    assert [b["validation_steps"] for b in budget] == [0, 4000, 6000, 8000, 10000, 12000, 14000]
    assert [b["eval_steps"] for b in budget] == [2000 * (i + 1) for i in range(7)]
    assert all(b["reconstructed"] for b in budget)
    by_path = {r.path: r for r in find_runs([tmp_path]) if not r.constant}
    assert list(by_path[validated].steps) == [5000, 8000, 11000, 14000, 17000, 20000]
    assert list(by_path[validated].train_steps) == [1000, 2000, 3000, 4000, 5000, 6000]
    assert list(by_path[anchored].steps) == [1000, 2000, 3000, 4000, 5000, 6000]
    train_axis = {r.path: r for r in find_runs([tmp_path], x="train") if not r.constant}
    assert list(train_axis[validated].steps) == [1000, 2000, 3000, 4000, 5000, 6000]
    # at 6000 interaction steps the validated run stands where it stood after phase 2
    assert value_at(by_path[validated], 6000) == by_path[validated].values[0]
    ends = {r["method"]: r for r in end_table(list(by_path.values()))}
    assert {r["end_step"] for r in ends.values()} == {6000}
    heads = {r["method"]: r for r in head_start_table(list(by_path.values()))}
    assert {r["end_step"] for r in heads.values()} == {6000, 20000}
    text = write_report([str(tmp_path)], tmp_path / "out")
    assert "steps: interaction steps (training + validation) (x=interaction)" in text
    assert "| task | method | interaction step |" in text
    assert "end (interaction step)" in text
    assert main(["report", str(tmp_path), f"out={tmp_path / 'out2'}", "x=train"]) == 0
    assert "| task | method | training step |" in capsys.readouterr().out
    with pytest.raises(ModemUserError, match="x='total' is not an axis; use one of interaction"):
        write_report([str(tmp_path)], tmp_path / "out3", x="total")


def test_a_retest_counts_the_kept_planners_validation_too(tmp_path):
    """Archived runs of the retired handover_validation_retest: an evaluation whose row has a
    retest_kept value validated the kept snapshot beside the planner: N more episodes (and
    such a run may have validated the BC policy on more episodes, ``bc_episodes``)."""
    from modem.budget import budget_rows
    from modem.config.train import TrainConfig

    cfg = TrainConfig(handover_validation=20)
    rows = [{"step": "0", "phase": "bc", "episodes": "20"},
            {"step": "1000", "phase": "seed", "episodes": "20", "validation_planner": "0.4",
             "retest_kept": "nan"},
            {"step": "2000", "phase": "interact", "episodes": "20", "validation_planner": "0.5",
             "retest_kept": "0.6"},
            {"step": "3000", "phase": "interact", "episodes": "20", "validation_planner": "0.5",
             "retest_kept": ""}]  # fmt: skip
    budget = budget_rows(rows, cfg, 100, bc_episodes=30)
    assert [b["validation_steps"] for b in budget] == [0, 5000, 9000, 11000]
    assert [b["interaction_steps"] for b in budget] == [0, 6000, 11000, 14000]
    with pytest.raises(ValueError, match="episode length is unknown"):
        budget_rows(rows, cfg, None)
    assert budget_rows(rows[:1], cfg, None)[0]["interaction_steps"] == 0  # nothing validated
