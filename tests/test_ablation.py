"""benchmarks.ablation's statistics on made-up cells: the paired difference, its bootstrap interval and the seed
count, and the report's tables. (The cells themselves are real trainings: python -m benchmarks.ablation.)"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from benchmarks import ablation, common
from lerobot_peract3d.schema import CONDITIONS


def cell(setting: str, row: str, seed: int, successes_per_condition: int, episodes: int = 10) -> dict:
    """A finished cell of the setting's recipe at budget 1, as benchmarks.ablation writes it."""
    ok = [i < successes_per_condition for i in range(episodes)]
    return {"setting": setting, "row": row, "seed": seed, "steps": 2500, "train_seconds": 60.0, "cell_seconds": 90.0,
            "successes": {c: list(ok) for c in CONDITIONS}, "reconstruction_quality": {"reconstruction": "none"},
            "recipe": common.recipe_fields(ablation.cell_recipe(setting, row, 1.0))}


def test_paired_difference_interval_and_seed_count():
    rng = np.random.default_rng(0)
    baseline = np.zeros((3, 60))
    same = common.paired_difference(baseline, baseline, rng)
    assert same["mean_points"] == 0 and same["ci95"] == [0.0, 0.0] and same["seeds_for_5_points"] is None
    better = baseline.copy()
    better[:, :6] = 1  # +10 points on every seed
    res = common.paired_difference(better, baseline, rng)
    assert res["mean_points"] == pytest.approx(10) and res["per_seed_points"] == pytest.approx([10, 10, 10])
    assert 0 < res["ci95"][0] <= 10 <= res["ci95"][1]  # episodes resampled: an interval around the mean
    spread = baseline.copy()
    spread[0, :12], spread[1, :6] = 1, 1  # per seed +20, +10, 0 points: sd 10
    res = common.paired_difference(spread, baseline, rng)
    assert res["per_seed_sd_points"] == pytest.approx(10)
    assert res["seeds_for_5_points"] == math.ceil(((1.959964 + 0.841621) * 10 / 5) ** 2)  # 32
    assert res["ci95"][0] < res["mean_points"] < res["ci95"][1]


def test_summary_pairs_rows_by_seed_and_the_report_shows_every_cell(tmp_path):
    cells = [cell("paper", "PerAct", s, 7) for s in (1000, 1001)]
    cells += [cell("paper", "w/ Masked Reconstruction", s, 8) for s in (1000, 1001, 1002)]  # a seed PerAct lacks
    summary = ablation.summarize(cells, list(CONDITIONS))["paper"]
    assert summary["rows"]["PerAct"]["mean"] == pytest.approx(70)
    assert summary["rows"]["w/ Masked Reconstruction"]["seeds"] == [1000, 1001, 1002]
    paired = summary["paired"]["w/ Masked Reconstruction"]
    assert paired["seeds"] == [1000, 1001] and paired["mean_points"] == pytest.approx(10)
    text = ablation.markdown(cells, {"paper": summary}, list(CONDITIONS), 10)
    assert text.count("| paper |") == len(cells) and "+10.0 points" in text
    ablation.plot({"paper": summary}, tmp_path / "ablation.png")
    assert (tmp_path / "ablation.png").stat().st_size > 1000


def test_reading_follows_the_rule():
    """Partial below 3 seeds of every row; saturated when every row is at 95% or more; otherwise each
    reconstruction row by its interval: above 0 helps, below 0 hurts, across 0 no detectable difference."""
    conditions = list(CONDITIONS)

    def read(per_row: dict[str, list[int]]) -> dict:
        cells = [cell("paper", row, 1000 + i, k) for row, ks in per_row.items() for i, k in enumerate(ks)]
        return ablation.summarize(cells, conditions)["paper"]["reading"]

    assert read({"PerAct": [7, 7], "w/ Full Reconstruction": [7, 7, 7], "w/ Masked Reconstruction": [7, 7, 7]}) \
        == {"status": "partial", "rows": {}}
    assert read({r: [10, 10, 10] for r in ablation.ROWS})["status"] == "saturated"
    res = read({"PerAct": [5, 5, 5], "w/ Full Reconstruction": [5, 5, 5], "w/ Masked Reconstruction": [8, 8, 8]})
    assert res == {"status": "read", "rows": {"w/ Full Reconstruction": "no difference we can detect",
                                              "w/ Masked Reconstruction": "helps"}}
    res = read({"PerAct": [8, 8, 8], "w/ Full Reconstruction": [2, 2, 2], "w/ Masked Reconstruction": [8, 7, 9]})
    assert res["rows"] == {"w/ Full Reconstruction": "hurts", "w/ Masked Reconstruction": "no difference we can detect"}
    summary = {"paper": ablation.summarize([cell("paper", r, 1000, 7) for r in ablation.ROWS], conditions)["paper"]}
    assert "by the rule: partial" in ablation.markdown([], summary, conditions, 10)


def test_finished_cells_hold_this_budget_and_these_episodes(tmp_path):
    """The report and the resume read the same cells: a cell of another --budget or with fewer episodes is left
    out, so a smoke run's cells never mix with real ones."""
    import argparse
    import json

    def write(name: str, result: dict) -> None:
        folder = tmp_path / "paper" / name / "seed1000"
        folder.mkdir(parents=True)
        (folder / "cell.json").write_text(json.dumps(result))

    write("peract_baseline", cell("paper", "PerAct", 1000, 7))
    write("full_reconstruction", {**cell("paper", "w/ Full Reconstruction", 1000, 7), "steps": 10,
                                  "recipe": common.recipe_fields(ablation.cell_recipe("paper", "w/ Full Reconstruction",
                                                                                      0.004))})
    short = cell("paper", "w/ Masked Reconstruction", 1000, 7, episodes=5)
    write("masked_reconstruction", short)
    args = argparse.Namespace(out=tmp_path, budget=1.0, episodes=10, conditions=list(CONDITIONS), reuse=None,
                              train_arg=[])
    found = [(c["setting"], c["row"]) for c in ablation.finished_cells(args, []) if c["setting"] == "paper"]
    assert found == [("paper", "PerAct")]
    reusable = [row for row in ablation.ROWS
                if ablation.reusable_cell(ablation.Cell("paper", row, 1000), args, []) is not None]
    assert reusable == ["PerAct"]
    assert ablation.reusable_cell(ablation.Cell("paper", "PerAct", 1001), args, []) is None
    args.budget, args.episodes = 0.004, 5
    assert not ablation.is_finished_as_asked(cell("paper", "PerAct", 1000, 7), args)
    short_run = common.recipe_fields(ablation.cell_recipe("paper", "w/ Masked Reconstruction", 0.004))
    assert ablation.is_finished_as_asked({**short, "steps": 10, "recipe": short_run}, args)
    # a cell counts for the training recipe it ran: a candidate's (--train-arg) and the recipe's never stand in for
    # each other
    args.budget, args.episodes = 1.0, 10
    candidate = {**cell("recipe", "PerAct", 1000, 7),
                 "recipe": common.recipe_fields(ablation.cell_recipe("recipe", "PerAct", 1.0, ("aug_finger_m=0.005",)))}
    assert not ablation.is_finished_as_asked(candidate, args)
    args.train_arg = ["aug_finger_m=0.005"]
    assert ablation.is_finished_as_asked(candidate, args)
    assert not ablation.is_finished_as_asked(cell("recipe", "PerAct", 1000, 7), args)
    # a cell of older code, without its recorded recipe, trained the defaults of its time
    old = {k: v for k, v in cell("recipe", "PerAct", 1000, 7).items() if k != "recipe"}
    args.train_arg = []
    assert not ablation.is_finished_as_asked(old, args)  # today's colour transform is another
    args.train_arg = [f"{k}={v}" for k, v in common.OLD_DEFAULTS.items()]
    assert ablation.is_finished_as_asked(old, args)


def test_an_earlier_reports_cells_are_reused_only_as_that_report_ran_them(tmp_path):
    """--reuse: a finished cell of an earlier report counts when --out lacks it, cut to the episodes asked for;
    a report whose setting ran another recipe is refused."""
    import argparse
    import json

    reported = [cell("recipe", "PerAct", 1000, 7, episodes=20), cell("recipe", "PerAct", 1001, 7, episodes=5)]
    report = {"validation_seed": ablation.VALIDATION_SEED, "cells": reported,
              "settings": {"recipe": json.loads(json.dumps(ablation.SETTINGS["recipe"].__dict__))}}
    path = tmp_path / "report.json"
    path.write_text(json.dumps(report))
    args = argparse.Namespace(out=tmp_path / "out", budget=1.0, episodes=10, conditions=list(CONDITIONS), reuse=path,
                              train_arg=[])
    taken = ablation.reported_cells(args)
    assert [(c["seed"], len(c["successes"]["open_drawer"])) for c in taken] == [(1000, 10)]  # 1001 ran 5 episodes
    assert ablation.reusable_cell(ablation.Cell("recipe", "PerAct", 1000), args, taken) == taken[0]
    assert [c["seed"] for c in ablation.finished_cells(args, taken)] == [1000]
    report["settings"]["recipe"]["steps"] = 3000
    path.write_text(json.dumps(report))
    with pytest.raises(RuntimeError, match="ran setting 'recipe' as"):
        ablation.reported_cells(args)


def test_an_earlier_reports_cells_of_another_recipe_are_left_out_and_said(tmp_path, capsys):
    """--reuse: a report's cell counts only for the training recipe it recorded; the committed cells of older code
    record none and ran the defaults of their time (common.OLD_DEFAULTS), so today's recipe trains them again."""
    import argparse
    import json

    path = tmp_path / "report.json"
    same, other = cell("recipe", "PerAct", 1000, 7), cell("recipe", "w/ Full Reconstruction", 1000, 7)
    other["recipe"] = {**other["recipe"], "aug_color_prob": 0.25}
    old = {k: v for k, v in cell("recipe", "w/ Masked Reconstruction", 1000, 7).items() if k != "recipe"}
    report = {"validation_seed": ablation.VALIDATION_SEED, "cells": [same, other, old],
              "settings": {"recipe": json.loads(json.dumps(ablation.SETTINGS["recipe"].__dict__))}}
    path.write_text(json.dumps(report))
    args = argparse.Namespace(out=tmp_path / "out", budget=1.0, episodes=10, conditions=list(CONDITIONS), reuse=path,
                              train_arg=[])
    assert [c["row"] for c in ablation.reported_cells(args)] == ["PerAct"]
    said = capsys.readouterr().out
    assert "its recipe / w/ Full Reconstruction cells are not this run's" in said
    assert "its recipe / w/ Masked Reconstruction cells are not this run's" in said
    assert ablation.recipe_mismatch(other, 1.0, []) == {"aug_color_prob": 0.25}
    assert set(ablation.recipe_mismatch(old, 1.0, [])) == {"aug_color_mode", "aug_color_cell_min_m", "aug_color_cell_m"}


def test_eta_counts_the_cells_left_jobs_at_a_time():
    # the first of two parallel 30-min cells done, one running and one queued: one more round, not two
    assert ablation.eta_seconds([1800.0], left=2, jobs=2) == 1800.0
    assert ablation.eta_seconds([1200.0, 2400.0], left=3, jobs=2) == 2 * 1800.0
    assert ablation.eta_seconds([1800.0], left=3, jobs=1) == 3 * 1800.0


def test_libero_paired_difference_pairs_episodes_by_initial_state():
    from benchmarks import libero

    def cell(row, wins, order, seed=1000):
        eps = [{"task_name": "t", "init_state": i, "seed": None, "success": i in wins} for i in order]
        return {"row": row, "seed": seed, "train_seconds": 0.0,
                "steps": {6000: {"eval_seconds": 0.0, "per_task": {"t": eps}}}}

    # the same four initial states, logged in different orders, and both rows win on states 0 and 1: paired by
    # state every difference is 0 (paired by log order they would be -100, -100, +100, +100)
    cells = [cell("masked", {0, 1}, [2, 3, 0, 1]), cell("PerAct", {0, 1}, [0, 1, 2, 3])]
    p = libero.paired(cells)
    assert p["seeds"] == [1000] and p["step"] == "6000"
    assert p["all"]["mean_points"] == 0.0 and p["all"]["ci95"] == [0.0, 0.0]
    assert p["tasks"]["t"]["ci95"] == [0.0, 0.0]
    assert libero.paired(cells[:1]) == {}  # nothing to pair
    assert "per_seed" not in p
    # a second seed where masked wins everything: pooled +50, each seed alone as it is
    two = cells + [cell("masked", {0, 1, 2, 3}, [0, 1, 2, 3], 1001), cell("PerAct", set(), [3, 2, 1, 0], 1001)]
    p = libero.paired(two)
    assert p["seeds"] == [1000, 1001] and p["all"]["mean_points"] == 50.0
    assert p["per_seed"]["1000"]["mean_points"] == 0.0 and p["per_seed"]["1001"]["ci95"] == [100.0, 100.0]
    # any two rows: the pretrained row against masked, on the seeds both have
    three = two + [cell("pretrained", {0, 1, 2}, [1, 0, 3, 2])]
    p = libero.paired(three, "pretrained", "masked")
    assert p["seeds"] == [1000] and p["all"]["mean_points"] == 25.0 and p["tasks"]["t"]["mean_points"] == 25.0
    assert libero.paired(three, "pretrained", "PerAct")["all"]["mean_points"] == 25.0


def test_libero_pretrained_row_needs_its_checkpoint(tmp_path, capsys):
    import pytest

    from benchmarks import libero

    with pytest.raises(SystemExit):
        libero.parse_args(["--rows", "pretrained", "masked"])
    assert "--pretrained" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        libero.parse_args(["--pretrained", str(tmp_path)])
    args = libero.parse_args(["--rows", "pretrained", "--pretrained", str(tmp_path), "--demos", "1", "--steps", "5"])
    assert args.data == Path("data/libero_goal_1demos") and args.pretrained == tmp_path
    assert len(args.tasks) == 10 and args.all_tasks
    # --tasks: the suite's order kept, a name not in the suite refused by name
    args = libero.parse_args(["--demos", "1", "--tasks", "turn_on_the_stove", "open_the_middle_drawer_of_the_cabinet"])
    assert args.tasks == ["open_the_middle_drawer_of_the_cabinet", "turn_on_the_stove"] and not args.all_tasks
    with pytest.raises(SystemExit):
        libero.parse_args(["--demos", "1", "--tasks", "open_the_fridge"])
    assert "open_the_fridge" in capsys.readouterr().err


def test_libero_policy_field_is_a_checked_decoding_change_with_its_own_episodes(capsys):
    from benchmarks import libero

    args = libero.parse_args(["--demos", "1", "--validate", "--policy-field", "inference_shifts=1"])
    assert args.policy_fields == {"inference_shifts": 1}
    assert libero.eval_folder_name(args, 6000) == "validation_1000_006000_inference_shifts1"
    assert libero.parse_args(["--demos", "1"]).policy_fields == {}
    for bad, named in (("voxel_size=20", "voxel_size"), ("inference_shifts=2", "one of (1, 3, 5)")):
        with pytest.raises(SystemExit):
            libero.parse_args(["--demos", "1", "--policy-field", bad])
        assert named in capsys.readouterr().err


def test_libero_train_field_trains_every_row_with_it_in_its_own_cells(capsys):
    from benchmarks import libero

    args = libero.parse_args(["--demos", "1", "--validate", "--train-field", "mask_scope=reconstruction",
                              "--train-field", "augment=false"])
    assert args.train_fields == {"mask_scope": "reconstruction", "augment": False}
    assert libero.training_policy_args(args, "masked") == [
        "reconstruction=masked", "scheduler_decay_steps=6000", "mask_scope=reconstruction", "augment=false"]
    assert libero.cell_folder(args, "masked", 1000).parent.name == "masked_mask_scopereconstruction_augmentFalse"
    plain = libero.parse_args(["--demos", "1"])
    assert plain.train_fields == {} and libero.cell_folder(plain, "PerAct", 1001).parent.name == "PerAct"
    assert libero.training_policy_args(plain, "pretrained")[-1] == "objective=policy"
    for bad, named in (("mask_scope=hidden", "mask_scope must be one of"), ("inference_shifts=1", "--policy-field"),
                       ("reconstruction=none", "set by --rows"), ("scene_bounds=0", "not a scalar field"),
                       ("mask_ratio=most", "of type float"), ("augment=yes", "true or false")):
        with pytest.raises(SystemExit):
            libero.parse_args(["--demos", "1", "--train-field", bad])
        assert named in capsys.readouterr().err


def test_libero_against_baseline_pairs_a_cell_with_its_earlier_recording(tmp_path):
    import json

    import pytest

    from benchmarks import libero

    def cell(wins, order, tasks=("a", "b"), seed=1000):
        per_task = {t: [{"task_name": t, "init_state": i, "seed": None, "success": (t, i) in wins} for i in order]
                    for t in tasks}
        return {"row": "masked", "seed": seed, "train_seconds": 0.0,
                "steps": {6000: {"eval_seconds": 0.0, "per_task": per_task}}}

    def report(cells):
        path = tmp_path / "old.json"
        path.write_text(json.dumps({"cells": [{**c, "steps": {str(s): r for s, r in c["steps"].items()}}
                                              for c in cells]}))
        return path

    # task b gains states 0 and 1, logged in another order: +50 on b, 0 on a, +25 over both
    old = report([cell({("a", 0)}, [0, 1, 2, 3])])
    new = [cell({("a", 0), ("b", 0), ("b", 1)}, [3, 1, 2, 0])]
    [b] = libero.against_baseline(new, old)
    assert (b["row"], b["seed"], b["step"]) == ("masked", 1000, "6000")
    assert b["tasks"]["a"]["ci95"] == [0.0, 0.0] and b["tasks"]["b"]["mean_points"] == 50.0
    assert b["all"]["mean_points"] == 25.0
    assert libero.against_baseline([cell(set(), [0, 1, 2, 3], seed=1001)], old) == []  # no such cell: skipped
    with pytest.raises(ValueError, match="other episodes"):
        libero.against_baseline([cell(set(), [0, 1, 2, 4])], old)
    # a partial run (task b alone) pairs on its tasks; a task the baseline lacks is an error
    [b] = libero.against_baseline([cell({("b", 2)}, [0, 1, 2, 3], tasks=("b",))], old)
    assert list(b["tasks"]) == ["b"] and b["all"]["mean_points"] == 25.0
    with pytest.raises(ValueError, match=r"no episodes of \['c'\]"):
        libero.against_baseline([cell(set(), [0, 1, 2, 3], tasks=("a", "c"))], old)
    # two seeds in both runs: also read together; seed 1001 gains b's four states, seed 1000 the two above
    old = report([cell({("a", 0)}, [0, 1, 2, 3]), cell(set(), [0, 1, 2, 3], seed=1001)])
    new = [cell({("a", 0), ("b", 0), ("b", 1)}, [3, 1, 2, 0]),
           cell({("b", i) for i in range(4)}, [0, 1, 2, 3], seed=1001)]
    assert libero.against_baseline_pooled(new[:1], old) == []  # one seed: nothing to pool
    [b] = libero.against_baseline_pooled(new, old)
    assert (b["row"], b["seeds"], b["step"]) == ("masked", [1000, 1001], "6000")
    assert b["tasks"]["b"]["mean_points"] == 75.0 and b["all"]["mean_points"] == 37.5
    assert b["all"]["per_seed_points"] == pytest.approx([25.0, 50.0])
    # a report rewritten with --report-only keeps the recording time the run that recorded wrote
    (tmp_path / "run.json").write_text(json.dumps({"record_seconds": 2159.0}))
    assert libero.earlier_record_seconds(tmp_path / "run") == 2159.0
    assert libero.earlier_record_seconds(tmp_path / "none") == 0.0


def _successes(per_condition: dict[str, int], episodes: int = 10) -> dict[str, list[bool]]:
    return {c: [i < per_condition.get(c, 8) for i in range(episodes)] for c in CONDITIONS}


def test_seed_robustness_reading_follows_its_rule():
    from benchmarks import seed_robustness as sr

    committed = {1000: _successes({}), 1001: _successes({}), 1002: _successes({})}
    base = {1000: _successes({"small_body": 6}), 1001: _successes({}), 1002: _successes({"small_body": 9})}
    # one episode lifted on the worst seed, nothing lost: interval holds 0, worst seed up, pooled not lower
    lifted = {**base, 1000: _successes({"small_body": 7})}
    per_seed = {s: {"baseline": base[s], "tail_average": lifted[s]} for s in base}
    summary = sr.summarize(per_seed, committed, 10)
    assert summary["reading"] == "no difference we can detect" and summary["adopted"]
    assert summary["totals"] == {"baseline": [46, 48, 49], "tail_average": [47, 48, 49]}
    t = summary["baseline_targets"]
    assert not t["every_condition_at_least_8"] and t["below_8"] == {"small_body": [6, 8, 9]}
    assert t["conditions_lower_than_committed"] == ["small_body"]  # mean 7.67 < 8
    assert summary["tail_average_targets"]["conditions_lower_than_committed"] == []  # mean 8.0
    # the worst seed up but the pooled total down: not adopted
    traded = {1000: _successes({"small_body": 7}), 1001: _successes({"open_drawer": 6}), 1002: base[1002]}
    summary = sr.summarize({s: {"baseline": base[s], "tail_average": traded[s]} for s in base}, committed, 10)
    assert summary["reading"] == "no difference we can detect" and not summary["adopted"]
    # everything lost on every seed: hurts
    worse = {s: _successes({c: 2 for c in CONDITIONS}) for s in base}
    summary = sr.summarize({s: {"baseline": base[s], "tail_average": worse[s]} for s in base}, committed, 10)
    assert summary["reading"] == "hurts" and not summary["adopted"]
    # a seed without its average: partial, nothing read; the markdown says so
    partial = {**per_seed, 1002: {"baseline": base[1002]}}
    summary = sr.summarize(partial, committed, 10)
    assert summary["reading"] == "partial" and "adopted" not in summary
    assert "partial (2 of 3 seeds paired)" in sr.markdown(partial, committed, summary, 10)


def test_seed_robustness_candidate_is_paired_with_the_recipes_tail_average(tmp_path, capsys):
    """--baseline: a candidate's tail averages against the recipe run's, not against its own last checkpoints."""
    import json

    from benchmarks import seed_robustness as sr

    recipe = {s: _successes({"random_color_frames": 5}) for s in (1000, 1001, 1002)}
    own_last = {s: _successes({c: 2 for c in CONDITIONS}) for s in recipe}  # would read "helps" against these
    candidate = {s: _successes({"random_color_frames": 9}) for s in recipe}
    per_seed = {s: {"baseline": own_last[s], "tail_average": candidate[s]} for s in recipe}
    summary = sr.summarize(per_seed, {}, 10, reference=recipe)
    assert summary["totals"] == {"baseline": [45] * 3, "tail_average": [49] * 3}
    assert summary["paired"]["mean_points"] == pytest.approx(100 * 4 / 60)
    assert summary["frame_conditions_paired"]["mean_points"] == pytest.approx(100 * 4 / 30)
    assert summary["reading"] == "helps" and summary["adopted"]
    assert "frame_conditions_paired" not in sr.summarize(per_seed, {}, 10)  # the first candidate's reading
    # a seed the baseline run has not evaluated: partial
    assert sr.summarize(per_seed, {}, 10, reference={1000: recipe[1000]})["reading"] == "partial"
    text = sr.markdown(per_seed, {}, summary, 10, recipe, ["aug_color_mode=recolor"])
    assert "| recipe, tail average (baseline) | 1000 |" in text
    assert "| candidate (aug_color_mode=recolor) tail average | 1000 |" in text
    assert "Candidate's tail average - the recipe's tail average: +6.7 points" in text
    # the overrides a run's cells trained with, and a run that mixes them refused
    for seed, args in ((1000, ["aug_color_mode=recolor"]), (1001, ["aug_color_mode=recolor"])):
        folder = sr.Cell(sr.SETTING, sr.ROW, seed).folder(tmp_path)
        folder.mkdir(parents=True)
        (folder / "cell.json").write_text(json.dumps({"train_args": args}))
    assert sr.train_args(tmp_path, [1000, 1001, 1002]) == ["aug_color_mode=recolor"]
    assert sr.train_args(tmp_path / "none", [1000]) == []
    (sr.Cell(sr.SETTING, sr.ROW, 1001).folder(tmp_path) / "cell.json").write_text(json.dumps({}))
    with pytest.raises(RuntimeError, match="different --train-arg"):
        sr.train_args(tmp_path, [1000, 1001])
    with pytest.raises(SystemExit):
        sr.main(["--out", str(tmp_path), "--baseline", str(tmp_path), "--report-only", "--report", str(tmp_path / "r")])
    assert "is --out: a run paired with itself" in capsys.readouterr().err


def test_seed_robustness_failure_analysis_names_the_first_failing_keyframe():
    from benchmarks import seed_robustness as sr

    def episode(success: bool, drawer: str, failure=None, grasp_cm=1.0, height_cm=0.0) -> dict:
        steps = [{"position_cm": 0.5, "height_cm": 0.1, "rotation_deg": 2.0, "gripper_ok": True},
                 {"position_cm": grasp_cm, "height_cm": height_cm, "rotation_deg": 4.0, "gripper_ok": True}]
        return {"success": success, "drawer": drawer, "failure": failure, "steps": steps}

    errors = {"small_body": [episode(True, "top"), episode(False, "top", "step 1 (grasp): position", 3.5, 3.0),
                             episode(False, "bottom", "step 1 (grasp): position", 24.5, -6.04)]}
    baseline = {c: [True, False, True] for c in CONDITIONS}  # lerobot-eval saw episode 2 succeed
    fa = sr.failure_analysis({1000: {"baseline": baseline, "keyframe_errors": errors}})
    a = fa["small_body"]
    assert a["failed"] == 2 and a["episodes"] == 3 and a["failed_per_seed"] == {"1000": 2}
    assert a["first_step_off_tolerance"] == {"step 1 (grasp): position": 2}
    assert a["median_error"]["grasp"]["failed"]["position_cm"] == pytest.approx(14.0)
    assert a["median_error"]["grasp"]["succeeded"] == {"position_cm": 1.0, "rotation_deg": 4.0}
    assert a["failed_by_grasp_error_cm"] == {"3-10": 1, ">= 10": 1}
    assert a["failed_grasp_height_cm"] == [-6.0, 3.0]  # signed, the successful episode left out
    assert a["failed_per_drawer"] == {"bottom": "1/1", "top": "1/2"}
    assert a["matches_lerobot_eval"] == "2/3"
    assert set(fa) == {"small_body"}  # conditions without errors are left out
    per_seed = {1000: {"baseline": baseline, "keyframe_errors": errors}}
    text = sr.markdown(per_seed, {}, sr.summarize(per_seed, {}, 3), 3)
    assert "| small_body | 2/3 | 2 | " in text and "3-10: 1, >= 10: 1 | -6.0, +3.0 |" in text
    older = {1000: {"baseline": baseline, "keyframe_errors": {"small_body": [
        {**e, "steps": [{k: v for k, v in s.items() if k != "height_cm"} for s in e["steps"]]}
        for e in errors["small_body"]]}}}
    assert sr.failure_analysis(older)["small_body"]["failed_grasp_height_cm"] is None  # an analysis before the field


def test_seed_robustness_checkpoint_spread_within_and_between_seeds():
    from benchmarks import seed_robustness as sr

    def seed_entry(totals_per_step: dict[int, int]) -> dict:  # totals of 60 spread over the conditions
        by_step = {s: {c: [i < (t // 6 + (j < t % 6)) for i in range(10)] for j, c in enumerate(CONDITIONS)}
                   for s, t in totals_per_step.items()}
        return {"baseline": by_step.pop(2500), "checkpoints": by_step}

    per_seed = {1000: seed_entry({1500: 40, 1750: 50, 2000: 45, 2250: 48, 2500: 51}),
                1001: seed_entry({1500: 44, 1750: 44, 2000: 46, 2250: 47, 2500: 47}),
                1002: {"baseline": seed_entry({2500: 55})["baseline"]}}  # its singles not evaluated: left out
    spread = sr.checkpoint_spread(per_seed)
    assert spread["totals"]["1000"] == {"1500": 40, "1750": 50, "2000": 45, "2250": 48, "2500": 51}
    assert "1002" not in spread["totals"] and spread["between_seeds_range"] == {}  # a seed without its singles
    both = {s: per_seed[s] for s in (1000, 1001)}
    spread = sr.checkpoint_spread(both)
    assert spread["within_seed_range"] == {"1000": 11, "1001": 3}
    assert spread["between_seeds_range"] == {"1500": 4, "1750": 6, "2000": 1, "2250": 1, "2500": 4}
    assert sr.checkpoint_spread({1002: per_seed[1002]}) == {}
    del both[1001]["checkpoints"][1500]  # one checkpoint not run: its total is missing, its seed has no range
    spread = sr.checkpoint_spread(both)
    assert "1500" not in spread["totals"]["1001"] and spread["within_seed_range"] == {"1000": 11}
    assert "1500" not in spread["between_seeds_range"] and spread["between_seeds_range"]["2500"] == 4
    text = sr.markdown(both, {}, sr.summarize(both, {}, 10), 10)
    assert "| 1001 | not run | 44 | 46 | 47 | 47 | - |" in text


def test_pretraining_baselines_must_be_the_fine_tunes_recipe(tmp_path):
    """benchmarks.pretraining pairs its fine-tunes with the ablation's committed 3-demo cells: cells of another
    training recipe (the committed ones of the old colour augmentation) are refused, not paired."""
    import json

    from benchmarks import pretraining

    now = [cell("three_demos", r, 1000, 7) for r in pretraining.BASELINES]
    report = {"validation_seed": ablation.VALIDATION_SEED, "cells": now,
              "settings": {"three_demos": json.loads(json.dumps(ablation.SETTINGS["three_demos"].__dict__))}}
    path = tmp_path / "ablation.json"
    path.write_text(json.dumps(report))
    assert [c["row"] for c in pretraining.baseline_cells(path, 10)] == list(pretraining.BASELINES)
    report["cells"] = [{k: v for k, v in c.items() if k != "recipe"} for c in now]  # older code: no recipe recorded
    path.write_text(json.dumps(report))
    with pytest.raises(RuntimeError, match=r"three_demos / .* cell of seed 1000 trained with \{'aug_color_cell_m': 0.1"):
        pretraining.baseline_cells(path, 10)


def test_a_recording_cut_off_part_way_is_never_reused_as_the_finished_dataset(tmp_path):
    """benchmarks.common.record_once: the command writes beside the dataset's folder, which appears only once the
    command finished; a cut-off run's leftovers (a partial dataset, its staging) are cleared and it starts again."""
    import sys

    from conversion.write_path import staging_dir

    writer = ("import pathlib, sys; root = pathlib.Path(sys.argv[-1]); (root / 'meta').mkdir(parents=True); "
              "(root / 'meta' / 'info.json').write_text('{\"total_episodes\": %s}'); sys.exit(%s)")
    root = tmp_path / "data" / "demos"
    with pytest.raises(RuntimeError, match="exit 3"):  # cut off after some episodes: nothing at root
        common.record_once(root, [sys.executable, "-c", writer % (1, 3)], tmp_path / "cut.log")
    assert not root.exists() and (tmp_path / "data" / "demos.recording" / "meta" / "info.json").is_file()
    staging_dir(tmp_path / "data" / "demos.recording").mkdir()
    assert common.record_once(root, [sys.executable, "-c", writer % (10, 0)], tmp_path / "full.log")
    assert json.loads((root / "meta" / "info.json").read_text()) == {"total_episodes": 10}
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["demos"]
    assert not common.record_once(root, [sys.executable, "-c", "raise SystemExit(1)"], tmp_path / "again.log")
    with pytest.raises(RuntimeError, match="without writing a dataset"):
        common.record_once(tmp_path / "other", [sys.executable, "-c", "pass"], tmp_path / "none.log")
